"""Choices that include positioning, for any M and N (issue 16; beyond the paper).

Per drone, ``A = M + K + 2`` choices: ``j < M`` serve roster patient j (legal while it is
active); ``M`` hold the current cell; ``M + 1 + k`` fly to staging cell k and hold there;
``M + 1 + K`` go home and land (legal only while no patient is active or the battery is
below ``b_low``; flown as "hold" while patients are still to come, as the smart baselines
do). The staging cells are the free cells nearest to ``K = 5`` fixed points of the map
(its centre and the centres of its quarters), found once per map. With ``calm`` on, a
drone waits at the free calm cell nearest its staging or hold cell instead, looked up
again after every hazard refresh (the wind zones move onto the paths drones need, so a
waiting drone draws them): waiting in wind drains three times the battery (SPEC §1), the
measured reason the shipped network ran short before the last patient of
``sparse_patients`` (docs/ceda-set.md). With ``home_waits`` on, "land" chosen while
patients are still to come flies home and hovers by the own zone (how the routing
planners wait) instead of holding the current cell. Both are off by default: the shipped
``ceda`` was trained without them.

Moves come from the smart baselines' hazard-aware path follower
(:class:`~ceda.policies.follower.BatchedFollower`, the staging cells and each drone's
hold cell as extra target slots), then its separation rule, so no two drones can collide;
a drone holding a cell steps between it and a free neighbour. The failsafe of
:class:`~ceda.agents.actions.TargetActions` sits under every choice: a drone whose
battery or the horizon no longer covers the way home flies home and lands.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.ndimage import distance_transform_cdt

from ceda.agents.actions import checked_choices
from ceda.env.types import PatientStatus
from ceda.errors import CedaError
from ceda.policies.follower import BatchedFollower
from ceda.policies.relocation import STAGING_POINTS, staging_cells
from ceda.policies.schedulers import MARGIN, SAFETY

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

_ACTIVE = int(PatientStatus.ACTIVE)
_PENDING = int(PatientStatus.PENDING)


def nearest_calm(calm: np.ndarray) -> np.ndarray:
    """``int64[H·W]``: for each flat cell, itself if ``calm`` (``bool[H, W]``) holds there,
    else a calm cell nearest in Manhattan distance; every cell itself if none is calm."""
    h, w = calm.shape
    if not calm.any():
        return np.arange(h * w, dtype=np.int64)
    _, (iy, ix) = distance_transform_cdt(~calm, metric="taxicab", return_indices=True)
    return (iy * w + ix).reshape(-1).astype(np.int64)


class PositionActions:
    """Serve a patient, hold, fly to a staging cell, or land (see the module docstring)."""

    def __init__(
        self,
        num_patients: int,
        low_battery: float,
        points: tuple[tuple[float, float], ...] = STAGING_POINTS,
        calm: bool = False,
        home_waits: bool = False,
        planner: str = "",
    ) -> None:
        """``low_battery``: ``b_low`` as a fraction of the capacity; ``calm``: staging and
        hold cells avoid wind cells; ``home_waits``: a refused landing waits by the zone;
        ``planner``: a scheduler (``smart_nnpw+relocate``) whose target for each drone is
        one more choice, "follow the plan", just before "land" (see :meth:`plan_cells`)."""
        self.m, self.k = num_patients, len(points)
        self.planner_name = planner
        self.planner = None
        if planner:
            from ceda.policies.base import make_policy

            self.planner = make_policy(planner)
            if not hasattr(self.planner, "_claims"):
                raise CedaError(f"planner {planner!r} is not a claim-based scheduler")
        extra = 1 if planner else 0
        self.n = self.m + self.k + 2 + extra
        self.hold, self.land = self.m, self.m + self.k + 1 + extra
        self.plan = self.m + self.k + 1 if planner else -1
        self.plan_cell = np.zeros((0, 0), np.int64)  # [B, N] the plan's target per drone
        self.plan_patient = np.zeros((0, 0), np.int64)  # [B, N] its patient, -1 none
        self._planned_at: tuple[int, bytes] | None = None
        self.points, self.calm, self.home_waits = points, calm, home_waits
        self.low_battery = low_battery
        self.follower: BatchedFollower | None = None
        self.returning = np.zeros((0, 0), dtype=bool)  # [B, N] forced home (failsafe)
        self.anchor = np.zeros((0, 0), np.int64)  # [B, N] the cell a holding drone keeps
        self.stages = np.zeros((0, 0), np.int64)  # [B, K] flat staging cells
        self._stage_of: dict[int, np.ndarray] = {}  # per map (id of its GridGraph)
        self._calm_table = np.zeros((0, 0), np.int64)  # [B, H·W] (calm: nearest calm cell)
        self._calm_of_centres = np.zeros((0, 0, 2), np.int64)  # [B, Zw, 2] it was made for
        self._calm_stale = np.zeros(0, bool)  # [B] reset since (a new map, maybe no zones)

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        b, n = env.num_envs, env.num_drones
        if self.planner is not None:
            full = worlds is None or self.returning.shape != (b, n)
            self.planner.reset(env, None if full else worlds)
            self._planned_at = None
        if self.follower is None or self.returning.shape != (b, n) or worlds is None:
            # extra target slots: the stages, each drone's hold cell, each drone's plan cell
            self.follower = BatchedFollower(extra=self.k + (2 if self.planner else 1) * n)
            self.plan_cell = np.zeros((b, n), np.int64)
            self.plan_patient = np.full((b, n), -1, np.int64)
            self.returning = np.zeros((b, n), dtype=bool)
            self.anchor = np.zeros((b, n), np.int64)
            self.stages = np.zeros((b, self.k), np.int64)
            worlds = np.arange(b)
        w = np.asarray(worlds, np.int64).reshape(-1)
        self.follower.forget(w)  # a reset world may have a new map
        self.returning[w] = False
        if len(self._calm_stale) == b:  # a reset world may have a new map
            self._calm_stale[w] = True
        for e in w.tolist():
            self.stages[e] = self._stages(env, e)
        self.anchor[w] = self._here(env)[w]

    @staticmethod
    def _grid(env: VecDroneDeliveryEnv, padded: np.ndarray, e: int) -> np.ndarray:
        """``bool[H, W]``: world ``e``'s map layer ``padded`` without its padding."""
        r, h, w = env.cfg.view_radius, env.cfg.height, env.cfg.width
        return padded[e, r : r + h, r : r + w]

    def _calm(self, env: VecDroneDeliveryEnv, e: int) -> np.ndarray:
        """``bool[H, W]``: world ``e``'s free cells outside every wind zone."""
        s = env.state
        return ~self._grid(env, s.obstacles, e) & ~self._grid(env, s.wind, e)

    def _stages(self, env: VecDroneDeliveryEnv, e: int) -> np.ndarray:
        graph = env.graphs[e]
        cells = self._stage_of.get(id(graph))
        if cells is None:
            if len(self._stage_of) > 64:
                self._stage_of.clear()
            free = ~self._grid(env, env.state.obstacles, e)
            cells = self._stage_of[id(graph)] = staging_cells(free, self.points)
        return cells

    def sync(self, env: VecDroneDeliveryEnv) -> None:
        """Bring the follower up to date (its extra slots: staging cells, hold cells)."""
        if self.follower is None or self.returning.shape != env.state.landed.shape:
            self.reset(env)
        assert self.follower is not None
        cells = np.concatenate([self.stages, self.anchor], axis=1)
        if self.calm:
            cells = self._calm_of(env)[np.arange(len(cells))[:, None], cells]
        if self.planner is not None:
            self.plan_cells(env)
            cells = np.concatenate([cells, self.plan_cell], axis=1)
        self.follower.extra_cells = cells
        self.follower.sync(env)

    def effective(self, choice: np.ndarray) -> np.ndarray:
        """``choice`` with "follow the plan" read as the plan's patient where it has one
        (what partners are told: the patient is taken)."""
        if self.planner is None or self.plan_patient.shape != choice.shape:
            return choice
        return np.where((choice == self.plan) & (self.plan_patient >= 0), self.plan_patient, choice)

    def plan_cells(self, env: VecDroneDeliveryEnv) -> None:
        """Step the planner once per world step (it keeps its claims between events) and
        read its target for each drone: its claimed patient's cell, else its waiting cell,
        else the drone's landing zone (it waits there, or lands when nothing is to come)."""
        p = self.planner
        assert p is not None
        key = (id(env), env.state.t.tobytes() + env.state.status.tobytes())
        if key == self._planned_at:
            return
        self._planned_at = key
        p.act(None, env)
        s, w = env.state, env.cfg.width
        b = s.landed.shape[0]
        zone = env.zones[:, 1] * w + env.zones[:, 0]  # [N]
        claim = p._claims
        ok = (claim >= 0) & ~p._returning
        pc = s.roster.cell[np.arange(b)[:, None], np.maximum(claim, 0)]
        cell = np.where(ok, pc[..., 1] * w + pc[..., 0], zone[None, :])
        r = p._reloc
        if r is not None:
            wait = ~ok & ~p._returning & (r.target >= 0)
            rc = r.cells[np.arange(b)[:, None], np.maximum(r.target, 0)]
            cell = np.where(wait, rc, cell)
        self.plan_cell = cell.astype(np.int64)
        self.plan_patient = np.where(ok, claim, -1)

    def _calm_of(self, env: VecDroneDeliveryEnv) -> np.ndarray:
        """``int64[B, H·W]`` nearest calm cells, redone where the world moved its wind
        zones since the last look (or the world was reset)."""
        centres, cells = env.state.wind_centres, env.cfg.height * env.cfg.width
        if self._calm_table.shape != (env.num_envs, cells) or (
            self._calm_of_centres.shape != centres.shape
        ):
            self._calm_table = np.zeros((env.num_envs, cells), np.int64)
            self._calm_stale = np.ones(env.num_envs, bool)
        else:
            self._calm_stale |= (centres != self._calm_of_centres).any(axis=(1, 2))
        for e in np.flatnonzero(self._calm_stale).tolist():
            self._calm_table[e] = nearest_calm(self._calm(env, e))
        self._calm_of_centres, self._calm_stale[:] = centres.copy(), False
        return self._calm_table

    @staticmethod
    def _here(env: VecDroneDeliveryEnv) -> np.ndarray:
        pos = env.state.pos
        return pos[..., 1] * env.cfg.width + pos[..., 0]

    def legal(self, env: VecDroneDeliveryEnv) -> np.ndarray:
        """``bool[B, N, A]`` legal choices, read from the world (what every drone's own
        observation shows: the roster's timers and its own battery)."""
        s = env.state
        b, n = s.landed.shape
        legal = np.ones((b, n, self.n), dtype=bool)
        active = s.status == _ACTIVE
        legal[..., : self.m] = active[:, None, :]
        low = s.battery < self.low_battery * env.cfg.battery_capacity
        legal[..., self.land] = ~active.any(axis=1)[:, None] | low
        return legal

    def to_moves(
        self, choice: np.ndarray, env: VecDroneDeliveryEnv, decided: np.ndarray
    ) -> np.ndarray:
        """Moves ``int64[B, N]`` for choices ``int64[B, N]``; ``decided`` (``bool[B]``):
        the worlds whose choices are new this step (a new hold keeps the current cell)."""
        s = env.state
        choice = checked_choices("position", choice, s.landed.shape, self.n)
        if self.follower is None or self.returning.shape != s.landed.shape:
            self.reset(env)
        assert self.follower is not None
        f, b, n, m = self.follower, *choice.shape, self.m
        here = self._here(env)
        self.anchor = np.where(decided[:, None], here, self.anchor)  # held from the decision
        self.sync(env)
        airborne = ~s.landed
        self.returning |= f.must_return(env, here, ~self.returning, SAFETY, MARGIN)
        pending = (s.status == _PENDING).any(axis=1)
        plan_wait = np.zeros_like(choice, dtype=bool)
        if self.planner is not None:
            # "follow the plan": its patient, else its waiting cell, else home (hover
            # there while patients may come, land when none will)
            plan = choice == self.plan
            has = plan & (self.plan_patient >= 0)
            choice = np.where(has, self.plan_patient, choice)
            zone = self.plan_cell == f.slot_cells[:, :n]
            home = plan & ~has & zone
            plan_wait = plan & ~has & ~zone
            choice = np.where(home, self.land, choice)
            wait_home_plan = home & pending[:, None]
        else:
            wait_home_plan = np.zeros_like(plan_wait)
        slot = np.minimum(choice, m - 1)
        active = s.status[np.arange(b)[:, None], slot] == _ACTIVE
        serve = (choice < m) & active & ~self.returning
        land = self.returning | ((choice == self.land) & ~pending[:, None])
        wait_home = (choice == self.land) & ~land & (self.home_waits | wait_home_plan)
        stage = (choice > m) & (choice < m + 1 + self.k) & ~land
        plan_wait &= ~land
        # target slots of the follower: own zone i, patient N + j, stage N + M + k,
        # own cell at the last decision N + M + K + i (a served patient or a refused land
        # holds there too), the plan's waiting cell N + M + K + N + i
        hold_slot = n + m + self.k + np.arange(n)[None, :]
        target = np.where(serve, n + slot, np.where(stage, n + m + choice - m - 1, hold_slot))
        target = np.where(plan_wait, hold_slot + n, target)
        target = np.where(land | wait_home, np.arange(n)[None, :], target)
        cell = f.slot_cells[np.arange(b)[:, None], target]
        nbr = f.neighbours(here)
        act = f.drive(here, target, cell, wait_home, airborne, nbr)
        # arrived at a stage or hold cell: keep it by stepping to a free neighbour and back
        keep = ~serve & ~land & ~wait_home & (here == cell) & airborne
        if keep.any():
            act = f.step_off(here, keep, act, nbr)
        return f.separate(here, target, act, airborne, nbr)
