"""The paper's "smart" scheduling baselines (§5.6): claim-based assignment, hazard-aware
paths and a battery-aware return-and-land rule, differing only in the priority rule.

Every step, per world: a drone whose remaining battery no longer covers the way home
(expected energy along the hazard-aware path × ``safety`` + ``margin``), or whose way home
no longer fits before the horizon, commits to returning and lands on arrival. The other
airborne drones claim patients greedily, best (drone, patient) pair first under the rule,
so no two drones chase one patient; a pair is feasible only if the drone can reach the
patient and still get home. A drone left without a claim waits near its idle point while
patients are still to come, and goes home to land once none are.

Rules (lower key is better):
``edf``  earliest deadline: ``(t_rem, cost)``;
``nnpw`` nearest neighbour with priority weighting: ``-w / (cost + 1)``;
``slf``  smallest laxity ``t_rem - cost`` (from the nearest drone) first, late patients
         (negative laxity) last, each served by its nearest drone;
``pds``  priority, then deadline: ``(-w, t_rem, cost)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ceda.env.types import Action, PatientStatus
from ceda.planning.hazard import CostField, energy_field, step_field
from ceda.policies.base import register

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

RULES = ("edf", "nnpw", "slf", "pds")
# the battery rule's reserve: expected energy (and steps) home × SAFETY + MARGIN units
SAFETY, MARGIN = 1.2, 2.0


def priority(rule: str, cost: np.ndarray, timer: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Key of each (drone, patient) pair, ``float64[N, P]``; lower is served first."""
    big = 1e6
    if rule == "edf":
        return timer[None, :] * big + cost
    if rule == "nnpw":
        return -weight[None, :] / (cost + 1.0)
    if rule == "slf":
        # a patient's laxity counts from its nearest drone; that drone serves it
        lax = timer - np.min(cost, axis=0, initial=np.inf)
        order = np.where(lax >= 0, lax, big - lax)
        return order[None, :] * big + cost
    if rule == "pds":
        return -weight[None, :] * big * big + timer[None, :] * big + cost
    raise ValueError(f"rule {rule!r} is unknown: choose one of {', '.join(RULES)}")


def greedy_claims(key: np.ndarray) -> np.ndarray:
    """Exclusive assignment from a key matrix ``[N, P]`` (inf = infeasible): the best
    remaining pair first. Returns the patient column of each drone, -1 if none."""
    key = key.astype(np.float64, copy=True)
    n = key.shape[0]
    out = np.full(n, -1, dtype=np.int64)
    for _ in range(min(key.shape)):
        flat = int(np.argmin(key))
        i, p = divmod(flat, key.shape[1])
        if not np.isfinite(key[i, p]):
            break
        out[i] = p
        key[i, :] = np.inf
        key[:, p] = np.inf
    return out


class SmartScheduler:
    """Claim-based, hazard-aware, battery-aware scheduler with a priority rule."""

    def __init__(self, rule: str, safety: float = SAFETY, margin: float = MARGIN) -> None:
        if rule not in RULES:
            raise ValueError(f"rule {rule!r} is unknown: choose one of {', '.join(RULES)}")
        self.rule = rule
        self.name = f"smart_{rule}" if rule in ("edf", "nnpw") else rule
        self.safety = safety
        self.margin = margin
        self._fields = FieldCache()
        self._returning = np.zeros((0, 0), dtype=bool)
        self._claims = np.zeros((0, 0), dtype=np.int64)  # roster index per drone, -1 none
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
        actions = np.full((b, n), int(Action.LAND), dtype=np.int64)
        zone_cells = env.zones[:, 1] * w + env.zones[:, 0]
        for e in range(b):
            steps_f, energy_f = self._fields.get(env, e)
            here = s.pos[e, :, 1] * w + s.pos[e, :, 0]
            airborne = ~s.landed[e]
            home_steps, home_energy = home_costs(steps_f, energy_f, zone_cells, here)
            self._returning[e] |= must_return(
                env, e, home_steps, home_energy, self.safety, self.margin
            )
            target = zone_cells.copy()
            active = np.flatnonzero(s.status[e] == PatientStatus.ACTIVE)
            free = airborne & ~self._returning[e]
            # claims are kept between events (spawn, delivery, expiry) so that a drone does
            # not dither between targets whose keys change as it moves
            event = s.status[e].tobytes() + self._returning[e].tobytes()
            keep = self._events.get(e) == event
            self._events[e] = event
            claimed = np.full(n, -1)  # roster index of each drone's claim, -1 for none
            if keep:
                claimed = np.where(free, self._claims[e], -1)
            elif active.size and free.any():
                cells = s.roster.cell[e, active]
                pc = cells[:, 1] * w + cells[:, 0]
                cost = steps_f.fields(pc)[:, here].T  # [N, P]
                go = energy_f.fields(pc)[:, here].T
                back = energy_f.fields(zone_cells)[:, pc]  # [N, P] energy home from p
                feasible = (
                    free[:, None]
                    & np.isfinite(cost)
                    & (go + self.safety * back + self.margin < s.battery[e][:, None])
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
            actions[e] = drive(env, e, steps_f, here, target, idle, airborne)
        return actions


class FieldCache:
    """Per-world (expected steps, expected energy) fields, rebuilt when hazards move."""

    def __init__(self) -> None:
        self._fields: dict[int, tuple[bytes, CostField, CostField]] = {}

    def forget(self, worlds: np.ndarray | None = None) -> None:
        """Drop the fields of ``worlds`` (all worlds when None)."""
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
    """(expected steps, expected energy) from each drone's cell to its own landing zone."""
    n = len(here)
    home_steps = steps_f.fields(zone_cells)[np.arange(n), here]
    home_energy = energy_f.fields(zone_cells)[np.arange(n), here]
    return home_steps, home_energy


def must_return(
    env: VecDroneDeliveryEnv,
    e: int,
    home_steps: np.ndarray,
    home_energy: np.ndarray,
    safety: float,
    margin: float,
) -> np.ndarray:
    """The battery rule: airborne drones whose battery no longer covers the way home
    (``safety`` × expected energy + ``margin``) or whose way home no longer fits before
    the horizon."""
    s = env.state
    reserve = safety * home_energy + margin
    late = s.t[e] + safety * home_steps + 2 >= env.cfg.horizon
    return ~s.landed[e] & ((s.battery[e] <= reserve) | late)


def drive(
    env: VecDroneDeliveryEnv,
    e: int,
    field: CostField,
    here: np.ndarray,
    target: np.ndarray,
    hover: np.ndarray,
    airborne: np.ndarray,
    avoid: np.ndarray | None = None,
    may_stay: np.ndarray | None = None,
) -> np.ndarray:
    """Actions of world e's drones: the hazard-aware first move towards each target (LAND
    on arrival), hovering near the target where ``hover``, then giving way to each other.
    ``avoid`` (bool per flat cell): cells a hovering drone does not step off into when it
    has a choice; ``may_stay``: see :func:`_avoid_drones`."""
    moves = field.first_moves(here, target)
    act = np.where(moves >= 0, moves, int(Action.LAND))
    for i in np.flatnonzero(hover):
        act[i] = _hover(env, e, i, here[i], target[i], avoid)
    return _avoid_drones(env, e, field, here, target, act, airborne, may_stay)


def next_cells(env: VecDroneDeliveryEnv, e: int, here: np.ndarray, act: np.ndarray) -> np.ndarray:
    nbr = env.graphs[e].neighbors[here]  # [N, 4]
    moving = act < int(Action.LAND)
    nxt = np.where(moving, nbr[np.arange(len(here)), np.minimum(act, 3)], here)
    return np.where(nxt < env.graphs[e].size, nxt, here)


def _avoid_drones(
    env: VecDroneDeliveryEnv,
    e: int,
    field: CostField,
    here: np.ndarray,
    target: np.ndarray,
    act: np.ndarray,
    airborne: np.ndarray,
    may_stay: np.ndarray | None = None,
) -> np.ndarray:
    """Give way: where two airborne drones would meet in a cell or swap, the later one
    takes its best move that clashes with nobody (the world would block both).
    ``may_stay`` (bool per drone): drones whose move may fail; following one into the
    cell it leaves then counts as a clash too."""
    act = act.copy()
    n = len(here)
    graph = env.graphs[e]
    for j in range(1, n):
        if not airborne[j] or act[j] == int(Action.LAND):
            continue
        nxt = next_cells(env, e, here, act)
        others = [i for i in range(n) if i != j and airborne[i]]

        def clashes(cell: int, j: int = j, nxt: np.ndarray = nxt, others: list = others) -> bool:
            return any(
                cell == nxt[i]
                or (
                    cell == here[i]
                    and (nxt[i] == here[j] or (may_stay is not None and may_stay[i]))
                )
                for i in others
            )

        if not clashes(int(nxt[j])):
            continue
        f = field.fields(np.array([target[j]]))[0]
        options = []
        for k, cell in enumerate(graph.neighbors[here[j]]):
            if cell < graph.size and not clashes(int(cell)):
                options.append((field.enter[cell] + f[cell], k))
        if options:
            act[j] = min(options)[1]
    return act


def _hover(
    env: VecDroneDeliveryEnv,
    e: int,
    i: int,
    here: int,
    zone: int,
    avoid: np.ndarray | None = None,
) -> int:
    """Wait near the landing zone without landing: step off it (onto a cell outside
    ``avoid`` where there is one), then back."""
    graph = env.graphs[e]
    if here != zone:
        move = int(graph.first_moves(np.array([here]), np.array([zone]))[0])
        return move if move >= 0 else int(Action.LAND)
    nbr = graph.neighbors[here]
    other = env.state.pos[e][np.arange(env.num_drones) != i]
    taken = set((other[:, 1] * env.cfg.width + other[:, 0]).tolist())
    options = [k for k, cell in enumerate(nbr) if cell < graph.size and int(cell) not in taken]
    if avoid is not None:
        options = [k for k in options if not avoid[nbr[k]]] or options
    return options[0] if options else int(Action.LAND)


for _rule in RULES:
    _name = f"smart_{_rule}" if _rule in ("edf", "nnpw") else _rule
    register(_name)(lambda rule=_rule, **kw: SmartScheduler(rule, **kw))
