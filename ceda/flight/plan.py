"""Where each drone will fly next: the cells ahead on its current path (path-aware setpoints).

A two-level policy (target choices, docs/model-card.md) decides *where* a drone goes, and
its executor flies the hazard-aware shortest path there one cell per world step
(:mod:`ceda.planning.hazard`). The flight coordinator reads the same decision and
predicts the next cells of that path, so the vehicles can be led along it instead of
chasing one cell at a time. The prediction uses only what the world shows (the decision,
the roster's cells, the hazards) and never touches the policy's state; where it cannot
know (a policy of primitive moves, a drone holding near its zone, an unexpected move),
it falls back to "the drone stays where the world put it", which is what a cell-by-cell
setpoint assumes anyway.

Decision meaning (``M`` patient slots): ``k < M`` flies to patient ``k`` while that
patient is active; ``M`` waits near the own landing zone; ``M + 1`` goes home to land.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ceda.env.types import PatientStatus
from ceda.planning.hazard import CostField, step_field

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv


@dataclass
class Plan:
    """Where the follower flies each drone: its flat target cell (-1: nothing to predict),
    whether it waits (breadth first to the target, then off it and back: the zone rule of
    target choices), and whether it keeps the target once there (the cost-aware path to
    it, then off it and back: a held or staging cell of position choices)."""

    target: np.ndarray  # int64[N]
    waiting: np.ndarray  # bool[N]
    keep: np.ndarray  # bool[N]


def position_plan(env: VecDroneDeliveryEnv, decision: Any, space: Any) -> Plan | None:
    """The plan of token-set choices (:class:`~ceda.agents.positions.PositionActions`
    ``space``, read after it turned the decision into moves): serve patient ``j`` while it
    is active, hold the cell held since the decision, fly to staging cell ``k`` and keep it,
    land (held while patients are still to come), and the failsafe's return home."""
    s, n = env.state, env.num_drones
    d = np.asarray(decision, dtype=np.int64).reshape(-1)
    m, k = space.m, space.k
    if d.shape[0] != n or d.min(initial=0) < 0 or d.max(initial=0) >= space.n:
        return None
    if space.anchor.shape != (1, n) or space.stages.shape[0] != 1:
        return None
    w = env.cfg.width
    zones = env.zones[:, 1] * w + env.zones[:, 0]
    follow = np.zeros(n, dtype=bool)
    if getattr(space, "planner", None) is not None:  # "follow the plan", as to_moves reads it
        plan = d == space.plan
        has = plan & (space.plan_patient[0] >= 0)
        d = np.where(has, space.plan_patient[0], d)
        home = plan & ~has & (space.plan_cell[0] == zones)
        d = np.where(home, space.land, d)
        follow = plan & ~has & ~home
    slot = np.minimum(d, m - 1)
    returning = space.returning[0].astype(bool)
    serve = (d < m) & (s.status[0, slot] == PatientStatus.ACTIVE) & ~returning
    pending = bool((s.status[0] == PatientStatus.PENDING).any())
    land = returning | ((d == space.land) & (not pending))
    stage = (d > m) & (d < m + 1 + k) & ~land
    patient = s.roster.cell[0, slot]
    stage_cell = space.stages[0, np.clip(d - m - 1, 0, k - 1)]
    target = np.where(
        serve,
        patient[:, 1] * w + patient[:, 0],
        np.where(stage, stage_cell, space.anchor[0]),
    )
    if follow.any():
        target = np.where(follow & ~land, space.plan_cell[0], target)
    target = np.where(land, zones, target).astype(np.int64)
    target = np.where(s.landed[0], -1, target)
    return Plan(target, np.zeros(n, dtype=bool), ~serve & ~land)


class PathPredictor:
    """Predicts up to ``horizon`` cells ahead for every drone of a B = 1 world."""

    def __init__(self, horizon: int = 8) -> None:
        self.horizon = int(horizon)
        self._stamp: bytes | None = None
        self._field: CostField | None = None

    def _costs(self, env: VecDroneDeliveryEnv) -> CostField:
        s, cfg = env.state, env.cfg
        p, h, w = cfg.view_radius, cfg.height, cfg.width
        wind = s.wind[0, p : p + h, p : p + w]
        signal = s.signal[0, p : p + h, p : p + w]
        stamp = wind.tobytes() + signal.tobytes() + np.int64(id(env.graphs[0])).tobytes()
        if self._field is None or stamp != self._stamp:
            self._field = step_field(env.graphs[0], wind, signal, cfg.p_wind, cfg.p_fail)
            self._stamp = stamp
        return self._field

    def targets(
        self, env: VecDroneDeliveryEnv, decision: Any, moves: np.ndarray | None = None
    ) -> np.ndarray | None:
        """Flat target cell per drone (-1: no path to predict), or None for a policy whose
        decisions are not target choices. A drone that waits gets its own zone as the
        target (it flies there, then steps off and back: :meth:`predict`), and so does one
        the executor's battery failsafe sends home (:meth:`returning`)."""
        s, cfg = env.state, env.cfg
        m = cfg.num_patients
        d = np.asarray(decision, dtype=np.int64).reshape(-1)
        if d.shape[0] != env.num_drones or d.min(initial=0) < 0 or d.max(initial=0) > m + 1:
            return None
        w = cfg.width
        zones = env.zones[:, 1] * w + env.zones[:, 0]
        home = self.returning(env, d, moves)
        out = np.full(env.num_drones, -1, np.int64)
        for i, k in enumerate(d):
            if s.landed[0, i]:
                continue
            if k < m and s.status[0, k] == PatientStatus.ACTIVE and not home[i]:
                cell = s.roster.cell[0, k]
                out[i] = int(cell[1]) * w + int(cell[0])
            else:  # home to land, the battery failsafe's return, or waiting by the zone
                out[i] = zones[i]
        return out

    def target_plan(
        self, env: VecDroneDeliveryEnv, decision: Any, moves: np.ndarray | None = None
    ) -> Plan | None:
        """The plan of target choices (:meth:`targets`, :meth:`_waiting`)."""
        target = self.targets(env, decision, moves)
        if target is None:
            return None
        waiting = self._waiting(env, decision, moves) & (target >= 0)
        return Plan(target, waiting, np.zeros_like(waiting))

    def returning(
        self, env: VecDroneDeliveryEnv, decision: np.ndarray, moves: np.ndarray | None
    ) -> np.ndarray:
        """Drones flying home whatever they chose (the executor's battery failsafe, which
        only the executor knows): with the executor's pending ``moves`` (``[1, N]``), those
        whose move is a best first step home but not one towards the chosen patient;
        without them, those below ``low_battery``."""
        s, cfg = env.state, env.cfg
        n, m, w = env.num_drones, cfg.num_patients, cfg.width
        if moves is None:
            return s.battery[0] < cfg.low_battery
        out = np.zeros(n, dtype=bool)
        here = s.pos[0, :, 1] * w + s.pos[0, :, 0]
        zones = env.zones[:, 1] * w + env.zones[:, 0]
        for i in range(n):
            k, a = int(decision[i]), int(moves.reshape(-1)[i])
            if s.landed[0, i] or k >= m or a > 3 or s.status[0, k] != PatientStatus.ACTIVE:
                continue
            cell = s.roster.cell[0, k]
            patient = int(cell[1]) * w + int(cell[0])
            out[i] = a in self._best_moves(env, int(here[i]), int(zones[i])) and a not in (
                self._best_moves(env, int(here[i]), patient)
            )
        return out

    def _best_moves(self, env: VecDroneDeliveryEnv, cell: int, target: int) -> set[int]:
        """The moves out of ``cell`` on a cheapest way to ``target``."""
        graph, field = env.graphs[0], self._costs(env)
        nbr = graph.neighbors[cell]
        f = field.fields(np.array([target]))[0]
        cost = np.array(
            [field.enter[c] + f[c] if c < graph.size else np.inf for c in nbr], dtype=float
        )
        if not np.isfinite(cost).any():
            return set()
        return {int(j) for j in np.flatnonzero(cost <= cost.min() + 1e-9)}

    def _waiting(
        self, env: VecDroneDeliveryEnv, decision: Any, moves: np.ndarray | None = None
    ) -> np.ndarray:
        """Drones the executor flies as "wait": the choice itself, a patient that is not
        active, or "land" while patients are still to come (not when the battery forces
        the drone home)."""
        s, m = env.state, env.cfg.num_patients
        d = np.asarray(decision, dtype=np.int64).reshape(-1)
        slot = np.minimum(d, m - 1)
        inactive = (d < m) & (s.status[0, slot] != PatientStatus.ACTIVE)
        pending = bool((s.status[0] == PatientStatus.PENDING).any())
        wait = (d == m) | inactive | ((d == m + 1) & pending)
        return wait & ~self.returning(env, d, moves)

    def predict(
        self,
        env: VecDroneDeliveryEnv,
        decision: Any,
        two_level: bool,
        start: np.ndarray | None = None,
        moves: np.ndarray | None = None,
        plan: Plan | None = None,
    ) -> np.ndarray:
        """``int64[N, horizon + 1, 2]`` cells ``(x, y)``: where each drone is now (or
        ``start``, e.g. the cells the world's pending move takes the drones to), then the
        cells ahead (repeating the last one where the path ends or is unknown). A drone
        that waits on its zone alternates between the zone and the cell it steps off to,
        as the executor flies it. ``plan``: the follower's targets when the decisions are
        not target choices (:func:`position_plan`)."""
        s, cfg = env.state, env.cfg
        n, w = env.num_drones, cfg.width
        here = s.pos[0, :, 1] * w + s.pos[0, :, 0]
        if start is not None:
            here = start[:, 1] * w + start[:, 0]
        cells = np.repeat(here[:, None], self.horizon + 1, axis=1)
        if plan is None and two_level:
            plan = self.target_plan(env, decision, moves)
        if plan is not None and (plan.target >= 0).any():
            airborne = ~s.landed[0]
            cur = here.copy()
            for k in range(1, self.horizon + 1):
                cur = self._step(env, cur, plan, airborne)
                cells[:, k] = cur
        out = np.stack([cells % w, cells // w], axis=-1)
        return out.reshape(n, self.horizon + 1, 2)

    def _step(
        self,
        env: VecDroneDeliveryEnv,
        cur: np.ndarray,
        plan: Plan,
        airborne: np.ndarray,
    ) -> np.ndarray:
        """One world step of every drone as the executor flies it: the cheapest move
        towards the target (waiting: the breadth-first way to the zone, then off it onto
        the first free neighbour and back; keeping: the cheapest way, then off and back),
        then the separation rule: no drone moves into another airborne drone's cell, nor
        into a cell an earlier drone moves into; it takes its cheapest other move, or
        stays."""
        target, waiting = plan.target, plan.waiting
        waiting_at = waiting | plan.keep
        graph = env.graphs[0]
        nbr, size = graph.neighbors, graph.size
        field = self._costs(env)
        go = (target >= 0) & ~waiting & (cur != target)
        costs = np.full((len(cur), 4), np.inf)
        if go.any():
            f = field.fields(target[go])
            cells = nbr[cur[go]]
            rows = np.arange(len(cells))[:, None]
            enter = np.where(cells < size, field.enter[np.minimum(cells, size - 1)], np.inf)
            costs[go] = enter + f[rows, cells]
        nxt = cur.copy()
        for i in range(len(cur)):
            others = [j for j in range(len(cur)) if j != i and airborne[j]]
            banned = {int(cur[j]) for j in others} | {int(nxt[j]) for j in others if j < i}
            options = nbr[cur[i]]
            if waiting_at[i] and cur[i] == target[i]:  # step off onto a free cell
                free = [int(c) for c in options if c < size and int(c) not in banned]
                nxt[i] = free[0] if free else cur[i]
            elif waiting[i]:  # back to the zone, breadth first (the executor's hover rule)
                move = graph.first_moves(cur[i : i + 1], target[i : i + 1])[0]
                cand = int(options[move]) if move >= 0 else int(cur[i])
                nxt[i] = cand if cand < size and cand not in banned else cur[i]
            elif go[i]:
                for m in np.argsort(costs[i], kind="stable"):
                    c = int(options[m])
                    if np.isfinite(costs[i, m]) and c not in banned:
                        nxt[i] = c
                        break
        return nxt
