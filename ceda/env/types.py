"""Typed state of B worlds stepped together.

Shapes use ``B`` worlds, ``N`` drones, ``M`` roster patients, an ``H × W`` grid and a
view radius ``r``. Positions are integer cells ``(x, y)``; battery is in battery units.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Action(IntEnum):
    UP = 0  # y + 1 (north)
    DOWN = 1  # y - 1
    LEFT = 2  # x - 1 (west)
    RIGHT = 3  # x + 1
    LAND = 4


NUM_ACTIONS = len(Action)

# (dx, dy) of each action; LAND does not move
ACTION_DELTAS = np.array([[0, 1], [0, -1], [-1, 0], [1, 0], [0, 0]], dtype=np.int64)


class PatientStatus(IntEnum):
    PENDING = 0  # in the roster, not spawned yet
    ACTIVE = 1
    DELIVERED = 2
    EXPIRED = 3


@dataclass
class Roster:
    """The whole episode's patients, drawn at reset and revealed when they spawn."""

    spawn_step: np.ndarray  # int64[B, M]
    cell: np.ndarray  # int64[B, M, 2]  (x, y)
    triage: np.ndarray  # int64[B, M]   initial weight in {1, 2, 3}
    decay_a: np.ndarray  # float64[B, M]
    decay_b: np.ndarray  # float64[B, M]
    theta_serious: np.ndarray  # float64[B, M]
    theta_critical: np.ndarray  # float64[B, M]

    def take(self, worlds: np.ndarray) -> Roster:
        return Roster(**{f.name: getattr(self, f.name)[worlds] for f in dataclasses.fields(self)})


@dataclass
class WorldState:
    """Everything that defines B worlds at one step (the public state planners may read)."""

    t: np.ndarray  # int64[B], steps taken in the episode
    key: np.ndarray  # uint64[B], the episode's key for counter-based draws
    obstacles: np.ndarray  # bool[B, H + 2r, W + 2r], padded with True (off-grid)
    wind: np.ndarray  # bool[B, H + 2r, W + 2r], padded with False
    signal: np.ndarray  # bool[B, H + 2r, W + 2r], padded with False
    wind_centres: np.ndarray  # int64[B, Zw, 2]
    signal_centres: np.ndarray  # int64[B, Zs, 2]
    pos: np.ndarray  # int64[B, N, 2]
    battery: np.ndarray  # float64[B, N]
    landed: np.ndarray  # bool[B, N]
    roster: Roster
    status: np.ndarray  # int8[B, M], PatientStatus
    timer: np.ndarray  # int64[B, M], t_rem (0 once delivered or expired)
    weight: np.ndarray  # int64[B, M], current weight in {1, 2, 3}
    value: np.ndarray  # float64[B, M], running min of w * t_rem / T_max (monotone rule)
    survival: np.ndarray  # float64[B, M], S_i(t)
    delivered_step: np.ndarray  # int64[B, M], -1 until delivered
    delivered_survival: np.ndarray  # float64[B, M]
    dist_prev: np.ndarray  # int64[B, N], D_{t-1} of the shaping term
    obstacle_collisions: np.ndarray  # int64[B]
    drone_collisions: np.ndarray  # int64[B]
    invalid_landings: np.ndarray  # int64[B]

    def take(self, worlds: np.ndarray) -> WorldState:
        """A copy holding only the given worlds (in that order)."""
        data = {
            f.name: getattr(self, f.name)[worlds]
            for f in dataclasses.fields(self)
            if f.name != "roster"
        }
        return WorldState(roster=self.roster.take(worlds), **data)

    @property
    def num_envs(self) -> int:
        return int(self.t.shape[0])
