"""The path follower as it was before batching (issue 16, part 4): the reference.

:class:`RefSmartScheduler` and :class:`RefTargetActions` are the smart baselines and the
target executor exactly as they decided up to commit ``5a868c7``: one world at a time
in Python, each world's fields in a :class:`~ceda.planning.hazard.CostField` rebuilt
whenever its hazards move, the give-way, hovering and separation rules as loops over
drones; the smart baselines since with issue 25's fixes (a refresh reserve in the battery
rule, stepping off a patient that spawns underneath, not following a drone out of a hazard),
made in both places. No policy uses them. They are kept, frozen, so that
``tests/test_follower_batched.py`` can check the batched
:class:`~ceda.policies.follower.BatchedFollower` move for move against them, and ``ceda
bench --section follower`` can time both in one process. Change them only to follow a
deliberate change of the follower's behaviour, in both places at once.

``CORNERS`` counts the rare branches the reference took while ``COUNT`` is true (the
tests read it to make sure their worlds reach every corner of the rules).
"""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING

import numpy as np

from ceda.agents.actions import TargetActions
from ceda.env.observation import ObservationLayout
from ceda.env.types import Action, PatientStatus
from ceda.planning.hazard import CostField, energy_field, step_field
from ceda.policies.relocation import hazard_cells, hazard_reserve
from ceda.policies.schedulers import MARGIN, SAFETY

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

LAND = int(Action.LAND)
COUNT = False
CORNERS: Counter[str] = Counter()


class RefFieldCache:
    """Per-world (expected steps, expected energy) fields, rebuilt when hazards move."""

    def __init__(self) -> None:
        self._fields: dict[int, tuple[bytes, CostField, CostField]] = {}

    def forget(self, worlds: np.ndarray | None = None) -> None:
        if worlds is None:
            self._fields.clear()
        else:
            for w in worlds:
                self._fields.pop(int(w), None)

    def get(self, env: VecDroneDeliveryEnv, e: int) -> tuple[CostField, CostField]:
        s, cfg = env.state, env.cfg
        p, h, w = cfg.view_radius, cfg.height, cfg.width
        wind = s.wind[e, p : p + h, p : p + w]
        signal = s.signal[e, p : p + h, p : p + w]
        stamp = wind.tobytes() + signal.tobytes() + np.int64(id(env.graphs[e])).tobytes()
        cached = self._fields.get(e)
        if cached is None or cached[0] != stamp:
            g = env.graphs[e]
            steps = step_field(g, wind, signal, cfg.p_wind, cfg.p_fail)
            energy = energy_field(
                g, wind, signal, cfg.p_wind, cfg.p_fail, cfg.drain_base, cfg.drain_wind
            )
            cached = (stamp, steps, energy)
            self._fields[e] = cached
        return cached[1], cached[2]


def home_costs(
    steps_f: CostField, energy_f: CostField, zone_cells: np.ndarray, here: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    n = len(here)
    return (
        steps_f.fields(zone_cells)[np.arange(n), here],
        energy_f.fields(zone_cells)[np.arange(n), here],
    )


def must_return(
    env: VecDroneDeliveryEnv,
    e: int,
    home_steps: np.ndarray,
    home_energy: np.ndarray,
    safety: float,
    margin: float,
) -> np.ndarray:
    s = env.state
    reserve = safety * home_energy + margin
    late = s.t[e] + safety * home_steps + 2 >= env.cfg.horizon
    if COUNT:
        air = ~s.landed[e]
        CORNERS["return_battery"] += int((air & (s.battery[e] <= reserve) & ~late).sum())
        CORNERS["return_late"] += int((air & late).sum())
    return ~s.landed[e] & ((s.battery[e] <= reserve) | late)


def next_cells(env: VecDroneDeliveryEnv, e: int, here: np.ndarray, act: np.ndarray) -> np.ndarray:
    nbr = env.graphs[e].neighbors[here]
    moving = act < LAND
    nxt = np.where(moving, nbr[np.arange(len(here)), np.minimum(act, 3)], here)
    return np.where(nxt < env.graphs[e].size, nxt, here)


def drive(
    env: VecDroneDeliveryEnv,
    e: int,
    field: CostField,
    here: np.ndarray,
    target: np.ndarray,
    hover: np.ndarray,
    airborne: np.ndarray,
    keep: np.ndarray | None = None,
    may_stay: np.ndarray | None = None,
) -> np.ndarray:
    moves = field.first_moves(here, target)
    act = np.where(moves >= 0, moves, LAND)
    for i in np.flatnonzero(hover):
        act[i] = hover_move(env, e, i, here[i], target[i])
    if keep is not None:
        for i in np.flatnonzero(keep & (here == target)):
            act[i] = step_off(env, e, i, here[i], calm=True)
    return avoid_drones(env, e, field, here, target, act, airborne, may_stay)


def avoid_drones(
    env: VecDroneDeliveryEnv,
    e: int,
    field: CostField,
    here: np.ndarray,
    target: np.ndarray,
    act: np.ndarray,
    airborne: np.ndarray,
    may_stay: np.ndarray | None = None,
) -> np.ndarray:
    act = act.copy()
    n = len(here)
    graph = env.graphs[e]
    stay = np.zeros(n, bool) if may_stay is None else may_stay
    for j in range(0 if stay.any() else 1, n):
        if not airborne[j] or act[j] == LAND:
            continue
        nxt = next_cells(env, e, here, act)
        others = [i for i in range(n) if i != j and airborne[i]]

        def clashes(
            cell: int, j: int = j, nxt: np.ndarray = nxt, others: list = others, st=stay
        ) -> bool:
            return any(
                cell == nxt[i] or (cell == here[i] and (nxt[i] == here[j] or st[i])) for i in others
            )

        if not clashes(int(nxt[j])):
            continue
        if j == 0 and not any(nxt[0] == here[i] and stay[i] for i in others):
            continue  # drone 0 has the way, but does not follow a drone that may stay
        if COUNT and not clashes(int(nxt[j]), st=np.zeros(n, bool)):
            CORNERS["give_way_hazard"] += 1
        f = field.fields(np.array([target[j]]))[0]
        options = []
        for k, cell in enumerate(graph.neighbors[here[j]]):
            if cell < graph.size and not clashes(int(cell)):
                options.append((field.enter[cell] + f[cell], k))
        if options:
            if COUNT:
                CORNERS["give_way"] += 1
            act[j] = min(options)[1]
    return act


def hover_move(env: VecDroneDeliveryEnv, e: int, i: int, here: int, zone: int) -> int:
    graph = env.graphs[e]
    if here != zone:
        move = int(graph.first_moves(np.array([here]), np.array([zone]))[0])
        return move if move >= 0 else LAND
    if COUNT:
        CORNERS["step_off"] += 1
    return step_off(env, e, i, here)


def step_off(env: VecDroneDeliveryEnv, e: int, i: int, here: int, calm: bool = False) -> int:
    """The first free neighbour no other drone is on; ``calm``: outside the hazards where
    there is one."""
    graph = env.graphs[e]
    nbr = graph.neighbors[here]
    other = env.state.pos[e][np.arange(env.num_drones) != i]
    taken = set((other[:, 1] * env.cfg.width + other[:, 0]).tolist())
    options = [k for k, cell in enumerate(nbr) if cell < graph.size and int(cell) not in taken]
    if calm:
        if COUNT:
            CORNERS["step_off_calm"] += 1
        hazard = hazard_cells(env, e)
        clean = [k for k in options if not hazard[nbr[k]]]
        options = clean or options
    return options[0] if options else LAND


def separate(
    env: VecDroneDeliveryEnv,
    e: int,
    field: CostField,
    here: np.ndarray,
    target: np.ndarray,
    act: np.ndarray,
    airborne: np.ndarray,
) -> np.ndarray:
    act = act.copy()
    graph = env.graphs[e]
    nxt = next_cells(env, e, here, act)
    for j in np.flatnonzero(airborne):
        others = [i for i in np.flatnonzero(airborne) if i != j]
        banned = {int(here[i]) for i in others} | {int(nxt[i]) for i in others if i < j}
        if int(nxt[j]) not in banned:
            continue
        if COUNT:
            CORNERS["separate"] += 1
        f = field.fields(np.array([target[j]]))[0]
        options = [
            (field.enter[cell] + f[cell], k)
            for k, cell in enumerate(graph.neighbors[here[j]])
            if cell < graph.size and int(cell) not in banned
        ]
        act[j] = min(options)[1] if options else LAND
        nxt[j] = next_cells(env, e, here[j : j + 1], act[j : j + 1])[0]
    return act


def priority(rule: str, cost: np.ndarray, timer: np.ndarray, weight: np.ndarray) -> np.ndarray:
    big = 1e6
    if rule == "edf":
        return timer[None, :] * big + cost
    if rule == "nnpw":
        return -weight[None, :] / (cost + 1.0)
    if rule == "slf":
        lax = timer - np.min(cost, axis=0, initial=np.inf)
        order = np.where(lax >= 0, lax, big - lax)
        return order[None, :] * big + cost
    return -weight[None, :] * big * big + timer[None, :] * big + cost


def greedy_claims(key: np.ndarray) -> np.ndarray:
    key = key.astype(np.float64, copy=True)
    out = np.full(key.shape[0], -1, dtype=np.int64)
    for _ in range(min(key.shape)):
        flat = int(np.argmin(key))
        i, p = divmod(flat, key.shape[1])
        if not np.isfinite(key[i, p]):
            break
        out[i] = p
        key[i, :] = np.inf
        key[:, p] = np.inf
    return out


class RefSmartScheduler:
    """``SmartScheduler(rule)`` before batching."""

    def __init__(self, rule: str, safety: float = SAFETY, margin: float = MARGIN) -> None:
        self.rule, self.safety, self.margin = rule, safety, margin
        self.name = f"ref_{rule}"
        self._fields = RefFieldCache()
        self._returning = np.zeros((0, 0), dtype=bool)
        self._claims = np.zeros((0, 0), dtype=np.int64)
        self._events: dict[int, bytes] = {}

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        if worlds is None or self._returning.shape != (env.num_envs, env.num_drones):
            self._returning = np.zeros((env.num_envs, env.num_drones), dtype=bool)
            self._claims = np.full((env.num_envs, env.num_drones), -1, dtype=np.int64)
            self._fields.forget()
            self._events.clear()
        else:
            self._returning[worlds] = False
            self._claims[worlds] = -1
            self._fields.forget(worlds)
            for w in worlds:
                self._events.pop(int(w), None)

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        s, cfg = env.state, env.cfg
        b, n = s.pos.shape[:2]
        if self._returning.shape != (b, n):
            self.reset(env)
        w = cfg.width
        actions = np.full((b, n), LAND, dtype=np.int64)
        zone_cells = env.zones[:, 1] * w + env.zones[:, 0]
        for e in range(b):
            steps_f, energy_f = self._fields.get(env, e)
            here = s.pos[e, :, 1] * w + s.pos[e, :, 0]
            airborne = ~s.landed[e]
            home_steps, home_energy = home_costs(steps_f, energy_f, zone_cells, here)
            reserve = self.margin + hazard_reserve(cfg)
            self._returning[e] |= must_return(env, e, home_steps, home_energy, self.safety, reserve)
            target = zone_cells.copy()
            active = np.flatnonzero(s.status[e] == PatientStatus.ACTIVE)
            free = airborne & ~self._returning[e]
            event = s.status[e].tobytes() + self._returning[e].tobytes()
            keep = self._events.get(e) == event
            self._events[e] = event
            claimed = np.full(n, -1)
            if keep:
                claimed = np.where(free, self._claims[e], -1)
            elif active.size and free.any():
                cells = s.roster.cell[e, active]
                pc = cells[:, 1] * w + cells[:, 0]
                cost = steps_f.fields(pc)[:, here].T
                go = energy_f.fields(pc)[:, here].T
                back = energy_f.fields(zone_cells)[:, pc]
                feasible = (
                    free[:, None]
                    & np.isfinite(cost)
                    & (go + self.safety * back + reserve < s.battery[e][:, None])
                    & (s.t[e] + cost + self.safety * home_steps.max() < cfg.horizon)
                )
                key = priority(self.rule, cost, s.timer[e, active], s.weight[e, active])
                column = greedy_claims(np.where(feasible, key, np.inf))
                claimed = np.where(column >= 0, active[np.maximum(column, 0)], -1)
            self._claims[e] = claimed
            has = claimed >= 0
            cells = s.roster.cell[e, claimed[has]]
            target[has] = cells[:, 1] * w + cells[:, 0]
            pending = (s.status[e] == PatientStatus.PENDING).any()
            idle = free & (claimed < 0) & (pending | (active.size > 0))
            keep = has & (here == target)
            stay = hazard_cells(env, e)[here] & airborne
            actions[e] = drive(env, e, steps_f, here, target, idle, airborne, keep, stay)
        return actions


class RefTargetActions(TargetActions):
    """``TargetActions`` before batching (its legality is shared, not copied)."""

    def __init__(self, layout: ObservationLayout, low_battery: float = 0.2) -> None:
        super().__init__(layout, low_battery)
        self._ref_fields = RefFieldCache()

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        super().reset(env, worlds)
        self._ref_fields.forget(worlds)

    def to_moves(self, choice: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        s, w = env.state, env.cfg.width
        choice = np.asarray(choice, dtype=np.int64)
        if self._returning.shape != s.landed.shape:
            self.reset(env)
        zone_cells = env.zones[:, 1] * w + env.zones[:, 0]
        actions = np.empty_like(choice)
        slot = np.minimum(choice, self.m - 1)
        for e in range(choice.shape[0]):
            steps_f, energy_f = self._ref_fields.get(env, e)
            here = s.pos[e, :, 1] * w + s.pos[e, :, 0]
            home_steps, home_energy = home_costs(steps_f, energy_f, zone_cells, here)
            self._returning[e] |= must_return(env, e, home_steps, home_energy, SAFETY, MARGIN)
            cells = s.roster.cell[e, slot[e]]
            to_patient = (choice[e] < self.m) & (s.status[e, slot[e]] == PatientStatus.ACTIVE)
            to_patient &= ~self._returning[e]
            pending = bool((s.status[e] == PatientStatus.PENDING).any())
            land = self._returning[e] | ((choice[e] == self.land) & ~pending)
            if COUNT:
                CORNERS["land_waits"] += int(((choice[e] == self.land) & pending & ~land).sum())
            target = np.where(to_patient, cells[:, 1] * w + cells[:, 0], zone_cells)
            hover = ~to_patient & ~land
            act = drive(env, e, steps_f, here, target, hover, ~s.landed[e])
            actions[e] = separate(env, e, steps_f, here, target, act, ~s.landed[e])
        return actions
