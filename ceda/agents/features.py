"""What the Q-network reads beyond the paper's observation (``TrainConfig.obs_features``).

``none`` (the paper, SPEC §3): the network reads the world's observation as it is.

``guidance`` (beyond the paper, the ``guided`` preset, primitive moves only): appended
after the paper's ``D`` floats, per drone,

* for each roster slot ``j < M`` and then the own landing zone, the first move of the
  hazard-aware shortest path there (the smart baselines' path,
  :meth:`ceda.policies.follower.BatchedFollower.first_moves`) as a one-hot over
  ``UP DOWN LEFT RIGHT LAND`` (``LAND``: on the cell, or no way there); all zeros for a
  slot whose patient is not active: ``5 · (M + 1)`` floats;
* the drone's own previous action, one-hot over the five actions (zeros at the start).

Why: fitting the paper's network to Smart EDF reaches a near-zero loss and still flies at
a third of the expert, because the expert's move depends on what the 5 × 5 window cannot
show (the way around obstacles to a far patient) and on its own committed target
(docs/model-card.md, "Why imitation plateaus"). The first moves give the route; the
previous action gives the commitment. In decentralized execution a partner's extras
arrive in its message with the rest of its observation, so a drone also reads the
partner's route options and last move, possibly stale, never fresher than the paper's.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ceda.env.types import NUM_ACTIONS, PatientStatus
from ceda.errors import CedaError
from ceda.policies.follower import BatchedFollower

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

OBS_FEATURES = ("none", "guidance")


def extra_dim(name: str, num_patients: int) -> int:
    """Floats appended per drone by features ``name``."""
    if name == "none":
        return 0
    if name == "guidance":
        return NUM_ACTIONS * (num_patients + 1) + NUM_ACTIONS
    raise CedaError(f"obs_features {name!r} is unknown: choose one of {', '.join(OBS_FEATURES)}")


class GuidanceFeatures:
    """Route one-hots and the previous action for every drone of every world; keeps the
    previous actions (``record``) between steps, so one instance follows one batch."""

    def __init__(self, num_patients: int) -> None:
        self.m = num_patients
        self.dim = extra_dim("guidance", num_patients)
        self._follower = BatchedFollower()
        self._prev = np.full((0, 0), -1, np.int64)  # [B, N], -1: no action yet

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        self._follower.forget(worlds)  # a reset world may have a new map
        shape = (env.num_envs, env.num_drones)
        if worlds is None or self._prev.shape != shape:
            self._prev = np.full(shape, -1, np.int64)
        else:
            self._prev[np.asarray(worlds, np.int64)] = -1

    def record(self, actions: np.ndarray) -> None:
        """The primitive actions just sent to the world, ``int64[B, N]``."""
        self._prev = np.asarray(actions, np.int64).copy()

    def augment(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        """``float32[B, N, D + dim]``: ``obs`` (the world's, ``[B, N, D]``) and the extras."""
        s, w = env.state, env.cfg.width
        b, n = s.landed.shape
        if self._prev.shape != (b, n):
            self.reset(env)
        f = self._follower
        f.sync(env)
        here = s.pos[..., 1] * w + s.pos[..., 0]
        nbr = f.neighbours(here)
        out = np.zeros((b, n, self.m + 2, NUM_ACTIONS), np.float32)
        bi, di = np.arange(b)[:, None], np.arange(n)[None, :]
        for j in range(self.m + 1):
            if j < self.m:
                slot = np.full((b, n), n + j, np.int64)
                active = np.broadcast_to((s.status[:, j] == PatientStatus.ACTIVE)[:, None], (b, n))
            else:  # the own landing zone
                slot = np.broadcast_to(np.arange(n, dtype=np.int64), (b, n)).copy()
                active = np.ones((b, n), bool)
            cell = f.slot_cells[bi, slot]
            move = f.first_moves(here, slot, cell, nbr, active)
            out[bi, di, j, move] = active
        prev = self._prev
        out[bi, di, self.m + 1, np.maximum(prev, 0)] = prev >= 0
        return np.concatenate([obs, out.reshape(b, n, self.dim)], axis=-1)


def make_features(name: str, num_patients: int) -> GuidanceFeatures | None:
    """The features object for ``name`` (None for ``none``)."""
    if extra_dim(name, num_patients) == 0:
        return None
    return GuidanceFeatures(num_patients)
