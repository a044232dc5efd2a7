"""What the Q-network's outputs mean: the paper's primitive moves, or target choices.

``primitive`` (SPEC §6, the paper): five outputs, ``UP DOWN LEFT RIGHT LAND``, sent to the
world as they are; with ``mask_actions`` the moves the own obstacle view shows blocked and
``LAND`` away from the own zone are illegal (:mod:`ceda.agents.masking`).

``targets`` (beyond the paper, ``TrainConfig.action_space = "targets"``): ``M + 2``
outputs per drone, re-chosen every step. Output ``k < M`` flies towards patient slot ``k``
(legal while that slot's patient is active, i.e. its observed timer is above 0); ``M``
goes to the own landing zone and waits there without landing; ``M + 1`` goes home and
lands on arrival, legal only while no patient is active in the observation or the own
battery is below ``b_low`` (the rule every smart baseline follows: never abandon a
waiting patient unless the battery forces it). A slot whose patient is not active is
flown as ``M`` (wait), and so is ``M + 1`` while patients are still to come.

The world still receives primitive moves: each choice becomes the first move of the
hazard-aware shortest path the smart baselines fly (:func:`ceda.policies.schedulers.drive`,
computed for all worlds at once by :class:`ceda.policies.follower.BatchedFollower`), then
a separation rule (:meth:`~ceda.policies.follower.BatchedFollower.separate`) makes sure no
two drones can collide. Under every choice sits the failsafe the smart baselines use: a
drone whose battery no longer covers the way home (× 1.2, + 2 units) or whose way home no
longer fits before the horizon flies home and lands, whatever the network chooses (an
autopilot's low-battery return-to-launch). So the network learns which patient to serve,
when to wait and when to land, and not grid path finding around 200 obstacle cells from a
5 × 5 window, which measured as the bottleneck of primitive moves (docs/model-card.md,
"Why target choices").
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from ceda.agents.masking import (
    give_way,
    legal_actions,
    legal_actions_torch,
    neighbour_slots,
    no_reversal,
)
from ceda.config import EnvConfig
from ceda.env.observation import ObservationLayout
from ceda.env.types import NUM_ACTIONS, PatientStatus
from ceda.errors import CedaError
from ceda.policies.follower import BatchedFollower
from ceda.policies.schedulers import MARGIN, SAFETY

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

ACTION_SPACES = ("primitive", "targets")


class ActionSpace(Protocol):
    n: int  # network outputs per drone

    def legal(self, obs: np.ndarray) -> np.ndarray | None:
        """``bool[..., n]`` legal choices from observations ``[..., D]``, or None (all)."""

    def legal_torch(self, obs: torch.Tensor) -> torch.Tensor | None: ...

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None: ...

    def to_moves(self, choice: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        """Choices ``int64[B, N]`` -> the world's actions ``int64[B, N]``."""


class PrimitiveActions:
    """The paper's five actions, optionally masked by the own observation."""

    def __init__(
        self,
        layout: ObservationLayout,
        mask: bool = False,
        give_way: tuple[int, int] | None = None,
        no_reversal: bool = False,
    ) -> None:
        """``give_way``: the grid's ``(width, height)`` to add the give-way rule
        (:func:`ceda.agents.masking.give_way`; needs ``mask``), or None;
        ``no_reversal``: never undo the previous move (:func:`ceda.agents.masking.
        no_reversal`; the observations must end with the ``guidance`` extras)."""
        self.n = NUM_ACTIONS
        self.layout, self.mask, self.give_way = layout, mask, give_way
        self.no_reversal = no_reversal
        self._slots = torch.from_numpy(neighbour_slots(layout))

    def legal(self, obs: np.ndarray) -> np.ndarray | None:
        if not self.mask:
            return None
        legal = legal_actions(obs, self.layout)
        if self.give_way is not None:
            legal = give_way(legal, obs, *self.give_way)
        if self.no_reversal:
            legal = no_reversal(legal, obs[..., -NUM_ACTIONS:])
        return legal

    def legal_torch(self, obs: torch.Tensor) -> torch.Tensor | None:
        if not self.mask:
            return None
        if self.give_way is None and not self.no_reversal:
            return legal_actions_torch(obs, self._slots)
        # the drone-order rules live once, in NumPy: a replay batch is CPU memory, so the
        # round trip shares it and costs microseconds per update
        return torch.from_numpy(self.legal(obs.numpy()))

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        pass

    def to_moves(self, choice: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        return choice


class TargetActions:
    """Patient slots, wait at home, land at home (see the module docstring)."""

    def __init__(self, layout: ObservationLayout, low_battery: float = 0.2) -> None:
        """``low_battery``: ``b_low`` as a fraction of the capacity (the observed scale)."""
        self.low_battery = low_battery
        self._battery = int(layout.groups["battery"][0])
        self.m = layout.num_patients
        self.n = self.m + 2
        self.wait, self.land = self.m, self.m + 1
        self._timers = np.asarray(layout.groups["timers"])
        self._timers_t = torch.from_numpy(self._timers.copy())
        self._follower = BatchedFollower()  # paths for all worlds at once
        self._returning = np.zeros((0, 0), dtype=bool)  # [B, N] forced home (failsafe)

    def legal(self, obs: np.ndarray) -> np.ndarray:
        legal = np.ones((*obs.shape[:-1], self.n), dtype=bool)
        legal[..., : self.m] = obs[..., self._timers] > 0.0
        legal[..., self.land] = ~legal[..., : self.m].any(-1) | (
            obs[..., self._battery] < self.low_battery
        )
        return legal

    def legal_torch(self, obs: torch.Tensor) -> torch.Tensor:
        patients = obs[..., self._timers_t] > 0.0
        wait = torch.ones((*obs.shape[:-1], 1), dtype=torch.bool)
        land = ~patients.any(-1, keepdim=True) | (
            obs[..., self._battery : self._battery + 1] < self.low_battery
        )
        return torch.cat([patients, wait, land], dim=-1)

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        self._follower.forget(worlds)  # a reset world may have a new map
        shape = (env.num_envs, env.num_drones)
        if worlds is None or self._returning.shape != shape:
            self._returning = np.zeros(shape, dtype=bool)
        else:
            self._returning[np.asarray(worlds)] = False

    def to_moves(self, choice: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        s, w = env.state, env.cfg.width
        choice = checked_choices("target", choice, s.landed.shape, self.n)
        if self._returning.shape != s.landed.shape:
            self.reset(env)
        b, n = choice.shape
        f = self._follower
        f.sync(env)
        here = s.pos[..., 1] * w + s.pos[..., 0]
        airborne = ~s.landed
        # the failsafe return (an autopilot's low-battery RTL, and the mission's end):
        # the smart baselines' rule, sticky once it fires
        self._returning |= f.must_return(env, here, ~self._returning, SAFETY, MARGIN)
        slot = np.minimum(choice, self.m - 1)
        # a slot whose patient is not active (never legal, but a caller may send it)
        # is flown as "wait": no drone parks on a served patient's cell
        active = s.status[np.arange(b)[:, None], slot] == PatientStatus.ACTIVE
        to_patient = (choice < self.m) & active & ~self._returning
        # "land" while patients are still to come is flown as "wait" (the dispatcher
        # knows the roster's size, as the smart baselines do), unless forced home
        pending = (s.status == PatientStatus.PENDING).any(axis=1)
        land = self._returning | ((choice == self.land) & ~pending[:, None])
        target = np.where(to_patient, n + slot, np.arange(n))  # the follower's field slots
        cell = f.slot_cells[np.arange(b)[:, None], target]
        hover = ~to_patient & ~land
        nbr = f.neighbours(here)
        act = f.drive(here, target, cell, hover, airborne, nbr)
        # separation: no airborne drone moves into another's cell, nor into a cell an
        # earlier drone moves into, so no two can end in one cell or swap, whatever moves
        # fail; a drone breaking it takes its cheapest other move, or stays put (LAND
        # away from its zone: an invalid landing, never a collision)
        return f.separate(here, target, act, airborne, nbr)


def checked_choices(kind: str, choice: np.ndarray, shape: tuple[int, ...], n: int) -> np.ndarray:
    """``choice`` as ``int64[shape]`` in ``[0, n)``, or a CedaError naming what it got."""
    choice = np.asarray(choice, dtype=np.int64)
    lo, hi = choice.min(initial=0), choice.max(initial=0)
    if choice.shape != shape or lo < 0 or hi >= n:
        raise CedaError(
            f"{kind} choices must be int64{list(shape)} in [0, {n - 1}], "
            f"got shape {list(choice.shape)} and range [{lo}, {hi}]"
        )
    return choice


def make_action_space(
    name: str,
    env: EnvConfig,
    mask_actions: bool = False,
    give_way: bool = False,
    no_reversal: bool = False,
) -> PrimitiveActions | TargetActions:
    layout = ObservationLayout.from_config(env)
    if name == "primitive":
        grid = (env.width, env.height) if give_way else None
        return PrimitiveActions(layout, mask_actions, grid, no_reversal)
    if name == "targets":
        return TargetActions(layout, env.low_battery / env.battery_capacity)
    raise CedaError(f"action_space {name!r} is unknown: choose one of {', '.join(ACTION_SPACES)}")


def num_outputs(name: str, num_patients: int) -> int:
    """Network outputs per drone for an action space."""
    return num_patients + 2 if name == "targets" else NUM_ACTIONS


class DecisionClock:
    """When target choices are (re)made: at events, not every step.

    A world decides at its first step, whenever the legal choices of any of its drones
    change (a patient spawns, is delivered or expires; a drone lands), and at least every
    ``every`` steps; in between every drone keeps its choice. Re-deciding every step
    makes a greedy network dither between targets of nearly equal value (measured: a
    choice switched on 51 % of steps and η fell below random held choices), and it is
    the commitment that gives choices values far enough apart to learn (SMDP Q-learning
    over options, Sutton, Precup & Singh 1999; ``ceda.agents.replay.DecisionFolder``).
    """

    def __init__(self, every: int = 25) -> None:
        if every < 1:
            raise CedaError(f"decision interval = {every} must be >= 1 step")
        self.every = every
        self.legal: np.ndarray | None = None  # [B, N, A] at the last step
        self.age = np.zeros(0, dtype=np.int64)  # steps since each world decided
        self.choice = np.zeros((0, 0), dtype=np.int64)

    def reset(self, worlds: np.ndarray | None = None) -> None:
        """Worlds that restart decide at their next step (all worlds when None)."""
        if worlds is None:
            self.legal = None
        elif self.legal is not None:
            self.age[np.asarray(worlds)] = self.every  # forces a decision

    def due(self, legal: np.ndarray, live: np.ndarray | None = None) -> np.ndarray:
        """``bool[B]``: the worlds that decide now (``legal``: ``bool[B, N, A]``).
        ``live`` (``bool[B]``): the worlds that stepped since the last call; the others
        (paused) keep their clocks and do not decide."""
        b, n = legal.shape[:2]
        if self.legal is None or self.legal.shape != legal.shape:
            self.age = np.full(b, self.every, dtype=np.int64)
            self.choice = np.zeros((b, n), dtype=np.int64)
            self.legal = legal.copy()
        changed = (legal != self.legal).any(axis=(1, 2))
        due = changed | (self.age >= self.every)
        # a held choice that turned illegal always forces a new decision
        held = np.take_along_axis(legal, self.choice[..., None], axis=-1)[..., 0]
        due |= ~held.all(axis=1)
        if live is None:
            live = np.ones(b, dtype=bool)
        due &= live
        self.legal = np.where(live[:, None, None], legal, self.legal)
        self.age = np.where(due, 1, np.where(live, self.age + 1, self.age))
        return due

    def hold(self, due: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """The choices to fly: ``fresh`` where ``due``, the held ones elsewhere."""
        self.choice = np.where(due[:, None], fresh, self.choice)
        return self.choice.copy()
