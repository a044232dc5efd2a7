"""The paper's "smart" scheduling baselines (§5.6): claim-based assignment, hazard-aware
paths and a battery-aware return-and-land rule, differing only in the priority rule.

Every step, per world: a drone whose remaining battery no longer covers the way home
(expected energy along the hazard-aware path × ``safety`` + ``margin`` + the reserve a
hazard refresh may add to that way, :func:`~ceda.policies.relocation.hazard_reserve`), or
whose way home no longer fits before the horizon, commits to returning and lands on
arrival. The other airborne drones claim patients greedily, best (drone, patient) pair
first under the rule, so no two drones chase one patient; a pair is feasible only if the
drone can reach the patient and still get home. A drone left without a claim hovers by
its landing zone while patients are still to come, and goes home to land once none are;
with ``relocate`` (:mod:`ceda.policies.relocation`) it waits on the cell its rule matches
it to instead. A patient that spawns under its drone is served by stepping off and back
(landing there would be invalid); no drone follows another out of a wind or low-signal
cell, whose move may fail.
Every world decides at once (:class:`ceda.policies.follower.BatchedFollower`); the
per-world functions below (``FieldCache``, ``drive``, ``must_return``) fly the ``vrp``
planners' routes.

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
from ceda.policies.follower import BatchedFollower
from ceda.policies.relocation import (
    DEFAULT_RELOCATE,
    Relocator,
    check_relocate,
    hazard_reserve,
    relocated_name,
    wait_costs,
)

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

RULES = ("edf", "nnpw", "slf", "pds")
# the battery rule's reserve: expected energy (and steps) home × SAFETY + MARGIN units
SAFETY, MARGIN = 1.2, 2.0


def priority(rule: str, cost: np.ndarray, timer: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Key of each (drone, patient) pair, ``float64[..., N, P]`` from costs ``[..., N, P]``
    and patients' timers and weights ``[..., P]`` (leading axes: worlds); lower is served
    first."""
    big = 1e6
    timer, weight = timer[..., None, :], weight[..., None, :]
    if rule == "edf":
        return timer * big + cost
    if rule == "nnpw":
        return -weight / (cost + 1.0)
    if rule == "slf":
        # a patient's laxity counts from its nearest drone; that drone serves it
        lax = timer - np.min(cost, axis=-2, initial=np.inf, keepdims=True)
        order = np.where(lax >= 0, lax, big - lax)
        return order * big + cost
    if rule == "pds":
        return -weight * big * big + timer * big + cost
    raise ValueError(f"rule {rule!r} is unknown: choose one of {', '.join(RULES)}")


def greedy_claims(key: np.ndarray) -> np.ndarray:
    """Exclusive assignment from a key matrix ``[..., N, P]`` (inf = infeasible; leading
    axes: independent worlds): the best remaining pair first. Returns the patient column
    of each drone, -1 if none, ``int64[..., N]``."""
    key = np.array(key, dtype=np.float64)  # a copy: claimed rows and columns are struck
    lead, (n, p) = key.shape[:-2], key.shape[-2:]
    k = int(np.prod(lead, dtype=np.int64))
    key = key.reshape(k, n, p)
    out = np.full((k, n), -1, dtype=np.int64)
    worlds = np.arange(k)
    for _ in range(min(n, p)):
        i, c = np.divmod(np.argmin(key.reshape(k, -1), axis=1), p)
        ok = np.isfinite(key[worlds, i, c])  # once a world's best is inf it stays inf
        if not ok.any():
            break
        w, i, c = worlds[ok], i[ok], c[ok]
        out[w, i] = c
        key[w, i, :] = np.inf
        key[w, :, c] = np.inf
    return out.reshape(*lead, n)


class SmartScheduler:
    """Claim-based, hazard-aware, battery-aware scheduler with a priority rule, decided
    for all worlds at once (:class:`ceda.policies.follower.BatchedFollower`).
    ``relocate``: where a drone without a claim waits (:mod:`ceda.policies.relocation`;
    ``"none"``, by its landing zone, is the paper's baselines' behaviour)."""

    def __init__(
        self, rule: str, safety: float = SAFETY, margin: float = MARGIN, relocate: str = "none"
    ) -> None:
        if rule not in RULES:
            raise ValueError(f"rule {rule!r} is unknown: choose one of {', '.join(RULES)}")
        self.rule = rule
        self.relocate = check_relocate(relocate)
        self.name = relocated_name(f"smart_{rule}" if rule in ("edf", "nnpw") else rule, relocate)
        self.safety = safety
        self.margin = margin
        self._reloc = None if relocate == "none" else Relocator(relocate)
        self._follower = BatchedFollower()
        self._returning = np.zeros((0, 0), dtype=bool)
        self._claims = np.zeros((0, 0), dtype=np.int64)  # roster index per drone, -1 none
        # the event each world last decided at (status, returning); claims are kept while
        # it stays the same
        self._seen = np.zeros(0, dtype=bool)
        self._event_status = np.zeros((0, 0), dtype=np.int8)
        self._event_returning = np.zeros((0, 0), dtype=bool)

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        b, n = env.num_envs, env.num_drones
        if worlds is None or self._returning.shape != (b, n):
            self._returning = np.zeros((b, n), dtype=bool)
            self._claims = np.full((b, n), -1, dtype=np.int64)
            self._follower.forget()
            self._seen = np.zeros(b, dtype=bool)
            if self._reloc is not None:  # the waiting cells are extra target slots
                self._reloc.reset(env)
                self._follower = BatchedFollower(extra=self._reloc.k)
        else:
            worlds = np.asarray(worlds, dtype=np.int64)
            self._returning[worlds] = False
            self._claims[worlds] = -1
            self._follower.forget(worlds)
            self._seen[worlds] = False
            if self._reloc is not None:
                self._reloc.reset(env, worlds)

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        s, cfg = env.state, env.cfg
        b, n = s.pos.shape[:2]
        if self._returning.shape != (b, n):
            self.reset(env)
        f = self._follower
        if self._reloc is not None:
            self._reloc.update(env)
            f.extra_cells = self._reloc.cells
        f.sync(env)
        here = s.pos[..., 1] * cfg.width + s.pos[..., 0]
        airborne = ~s.landed
        # every drone keeps a reserve for a hazard refresh on its way home (issue 25, 3c)
        reserve = self.margin + hazard_reserve(cfg)
        self._returning |= f.must_return(env, here, ~self._returning, self.safety, reserve)
        status = s.status
        active = status == PatientStatus.ACTIVE
        free = airborne & ~self._returning
        # claims are kept between events (spawn, delivery, expiry) so that a drone does
        # not dither between targets whose keys change as it moves
        keep = self._seen.copy()
        if keep.any():
            keep &= (status == self._event_status).all(axis=1)
            keep &= (self._returning == self._event_returning).all(axis=1)
        self._seen[:] = True
        self._event_status, self._event_returning = status.copy(), self._returning.copy()
        claimed = np.where(keep[:, None] & free, self._claims, -1)  # roster index, -1 none
        todo = ~keep & active.any(axis=1) & free.any(axis=1)
        if todo.any():
            worlds = np.flatnonzero(todo)
            claimed[worlds] = self._claim(env, worlds, here, active[worlds], free[worlds])
        self._claims = claimed
        has = claimed >= 0
        slot = np.where(has, n + claimed, np.arange(n))
        cell = f.slot_cells[np.arange(b)[:, None], slot]
        pending = (status == PatientStatus.PENDING).any(axis=1)
        idle = free & ~has & (pending | active.any(axis=1))[:, None]
        go = np.zeros_like(idle)
        if self._reloc is not None:
            go = self._wait(env, here, idle)
            slot = np.where(go, n + status.shape[1] + self._reloc.target, slot)
            cell = np.where(go, f.slot_cells[np.arange(b)[:, None], slot], cell)
        # a patient may spawn under its drone (or under a waiting drone): it steps off and
        # back, as the planners do, rather than "landing" there, an invalid landing (3b)
        keep = go | (has & (here == cell))
        # none follows a drone out of a wind or low-signal cell: its move may fail, which
        # the world counts as a collision for both (3a)
        stay = f.in_hazard(here) & airborne
        nbr = f.neighbours(here)
        return f.drive(here, slot, cell, idle & ~go, airborne, nbr, keep=keep, may_stay=stay)

    def _wait(self, env: VecDroneDeliveryEnv, here: np.ndarray, idle: np.ndarray) -> np.ndarray:
        """``bool[B, N]``: idle drones that wait on a matched cell (re-matched at events,
        :class:`~ceda.policies.relocation.Relocator`), costs from the follower's fields."""
        r, f, s = self._reloc, self._follower, env.state
        assert r is not None
        due = r.due(env, idle)
        if due.any():
            worlds = np.flatnonzero(due)
            n, k, w = here.shape[1], r.k, len(worlds)
            first = n + s.status.shape[1]  # the waiting cells' slots follow the patients'
            wi, slots = np.repeat(worlds, k), first + np.tile(np.arange(k), w)
            wd, zones = np.repeat(worlds, n), np.tile(np.arange(n), w)
            go, back = {}, {}
            for kind in ("steps", "energy"):  # drone -> cell, and cell -> the drone's zone
                go[kind] = f.values(kind, wi, slots, here[wi]).reshape(w, k, n).transpose(0, 2, 1)
                back[kind] = f.values(kind, wd, zones, r.cells[wd]).reshape(w, n, k)
            reserve = self.margin + hazard_reserve(env.cfg)
            for i, e in enumerate(worlds.tolist()):
                cost = wait_costs(
                    go["steps"][i],
                    go["energy"][i],
                    back["steps"][i],
                    back["energy"][i],
                    s.battery[e],
                    int(s.t[e]),
                    env.cfg.horizon,
                    self.safety,
                    reserve,
                )
                drones = np.flatnonzero(idle[e])
                r.assign(e, drones, cost[drones])
        return r.waiting(idle)

    def _claim(
        self,
        env: VecDroneDeliveryEnv,
        worlds: np.ndarray,
        here: np.ndarray,
        active: np.ndarray,
        free: np.ndarray,
    ) -> np.ndarray:
        """New claims (roster index per drone, -1 none) of ``worlds`` [K]: feasible pairs
        (reachable, battery and horizon allow the trip and the way home), best key first.

        The expected steps to each active patient are read exactly (they make the key);
        the battery and horizon tests read the exact energy and the exact way home only
        where breadth-first bounds on them cannot settle the test."""
        s, f, horizon = env.state, self._follower, env.cfg.horizon
        k, (n, m) = len(worlds), (here.shape[1], active.shape[1])
        hk, pc = here[worlds], f.slot_cells[worlds, n : n + m]  # [K, N], [K, M]
        pk, pj = np.nonzero(active)
        cost = np.full((k, n, m), np.inf)
        cost[pk, :, pj] = f.values("steps", worlds[pk], n + pj, hk[pk])
        battery, t = s.battery[worlds][:, :, None], s.t[worlds][:, None, None]
        safety, margin = self.safety, self.margin + hazard_reserve(env.cfg)

        def fits(go: np.ndarray, back: np.ndarray) -> np.ndarray:  # [K, N, M]
            return go + safety * back + margin < battery

        def in_time(home_steps: np.ndarray, sel: slice | np.ndarray = slice(None)):
            return t[sel] + cost[sel] + safety * home_steps.max(axis=1)[:, None, None] < horizon

        base = free[:, :, None] & active[:, None, :] & np.isfinite(cost)
        drones = np.arange(n)[None, :, None]
        # breadth-first from the patients' cells (the world keeps those fields anyway)
        go_lo, go_hi = f.cost_bounds("energy", f.hops(worlds, pc, hk).transpose(0, 2, 1))
        back_lo, back_hi = f.cost_bounds(
            "energy", f.hops_home(worlds[:, None, None], drones, pc[:, None, :])
        )
        home_lo, home_hi = f.cost_bounds("steps", f.hops_home(worlds[:, None], drones[..., 0], hk))
        if safety >= 0.0:  # both tests are then monotone in the costs
            trip, trip_maybe = fits(go_hi, back_hi), fits(go_lo, back_lo)
            time, time_maybe = in_time(home_hi), in_time(home_lo)
        else:
            trip, trip_maybe = np.zeros_like(base), np.ones_like(base)
            time, time_maybe = trip.copy(), trip_maybe.copy()
        # exact values only where they can still change a pair's answer
        ask = base & ~trip & trip_maybe & time_maybe
        if ask.any():
            ki, di, pi = np.nonzero(ask)
            go = f.values("energy", worlds[ki], n + pi, hk[ki, di])
            back = f.values("energy", worlds[ki], di, pc[ki, pi])
            trip[ki, di, pi] = go + safety * back + margin < battery[ki, di, 0]
        redo = (base & ~time & time_maybe & trip).any(axis=(1, 2))
        if redo.any():
            wk = np.flatnonzero(redo)
            wi, di = np.repeat(worlds[wk], n), np.tile(np.arange(n), len(wk))
            home_steps = f.values("steps", wi, di, hk[wk].reshape(-1)).reshape(len(wk), n)
            time[wk] = in_time(home_steps, wk)
        key = priority(self.rule, cost, s.timer[worlds], s.weight[worlds])
        return greedy_claims(np.where(base & trip & time, key, np.inf))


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
    stay = np.zeros(n, bool) if may_stay is None else may_stay
    # drone 0 has the way, except that it too does not follow a drone that may stay
    for j in range(0 if stay.any() else 1, n):
        if not airborne[j] or act[j] == int(Action.LAND):
            continue
        nxt = next_cells(env, e, here, act)
        others = [i for i in range(n) if i != j and airborne[i]]

        def clashes(cell: int, j: int = j, nxt: np.ndarray = nxt, others: list = others) -> bool:
            return any(
                cell == nxt[i] or (cell == here[i] and (nxt[i] == here[j] or stay[i]))
                for i in others
            )

        if not clashes(int(nxt[j])):
            continue
        if j == 0 and not any(nxt[0] == here[i] and stay[i] for i in others):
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
    # idle drones wait on matched cells (the default rule; ``relocate=`` picks another)
    register(f"{_name}+relocate", reads="spawn")(
        lambda rule=_rule, **kw: SmartScheduler(rule, **{"relocate": DEFAULT_RELOCATE, **kw})
    )
