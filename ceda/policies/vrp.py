"""Rolling-horizon routing planners: ``vrp`` (OR-Tools) and ``pyvrp`` (PyVRP) on what the
drones can see, and ``oracle`` (the whole roster on PyVRP: an upper reference).

Per world, a plan is a route per airborne drone: the patients it serves in order, then its
own landing zone. The plan is re-solved every ``replan_every`` steps, when the hazards move
and at every event (a spawn, delivery or expiry, a drone turning home or landing) as a
vehicle routing problem with time windows (:mod:`ceda.planning.routing`, solved by
OR-Tools there or by PyVRP in :mod:`ceda.planning.hgs`): nodes are each drone's cell
(start), the patients and each drone's landing zone (end); travel times and battery use
come from the hazard-aware expected-step and expected-energy fields, so routes avoid walls
and price hazards; a patient's window closes when its timer would run out; dropping a
patient costs its current weight (the oracle: the weight it will have at expiry); a route
must end at the landing zone within the battery (the way home counted ``safety`` ×
expected + ``margin`` + the hazard-refresh reserve, as the schedulers' battery rule) and
before the horizon.

``vrp`` and ``pyvrp`` read only active patients (and, from the public configuration, how
many are still to come, not where or when). ``oracle`` also reads the pending roster
(spawn steps, cells, triage, survival parameters): a future patient is a node whose window
opens at its spawn step, so a drone may fly there early and hover. It plays the same world
under the same rules; the roster is all it knows that the others do not.

Between solves each drone flies to the first patient of its route still to serve with the
schedulers' machinery (hazard-aware first moves, give-way, hovering, battery rule). A drone
with no route waits near its landing zone while patients may still come, else lands; with
``relocate`` (:mod:`ceda.policies.relocation`) it waits on the cell its rule matches it to.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ceda.env.types import Action, PatientStatus
from ceda.errors import CedaError
from ceda.planning.hgs import HGSSettings, solve_hgs
from ceda.planning.routing import TIME_SCALE, RoutingProblem, RoutingResult, SolverSettings, solve
from ceda.policies.base import register
from ceda.policies.relocation import (
    DEFAULT_RELOCATE,
    Relocator,
    check_relocate,
    hazard_reserve,
    relocated_name,
    wait_cell,
    wait_costs,
)
from ceda.policies.relocation import hazard_cells as _hazard_cells
from ceda.policies.schedulers import MARGIN, SAFETY, FieldCache, drive, home_costs, must_return

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

SOLVERS = ("ortools", "pyvrp")
PRIZES = ("current", "expiry")


class RollingHorizonVRP:
    """Re-solves a VRP with time windows, priority drop penalties and a battery budget.

    ``replan_every``: steps between scheduled re-solves (events and hazard moves re-solve
    at once); ``search`` / ``solution_limit``: the OR-Tools work budget and
    ``time_limit_ms`` its wall-clock failsafe (:class:`SolverSettings`); ``lateness``: cost
    per step of delay per unit of weight (serves heavy patients early; OR-Tools only);
    ``safety`` / ``margin``: the battery rule of the schedulers; ``clairvoyant``: read the
    pending roster (``oracle``); ``solver``: ``"ortools"`` or ``"pyvrp"``
    (:mod:`ceda.planning.hgs`, budget ``hgs``); ``prize``: what dropping a patient costs,
    ``"current"`` (its weight now) or ``"expiry"`` (the weight it will have when its timer
    runs out or the episode ends, from its survival parameters: what η loses if nobody
    serves it); ``relocate``: where a drone without a route waits
    (:mod:`ceda.policies.relocation`; ``"none"``, by its landing zone, is the planners'
    behaviour).

    A solve that fails (an exception, no solution) or times out keeps the previous plan
    and is counted (``stats()``: ``failed``, ``timeouts``, ``fallbacks``); never a crash.
    Every firing of a wall-clock failsafe (OR-Tools or PyVRP, with or without a plan) is
    counted per episode too (:meth:`episode_stats`): an episode with none is a function of
    its seed alone, whatever the machine's load.
    """

    def __init__(
        self,
        clairvoyant: bool = False,
        replan_every: int = 10,
        search: str = SolverSettings.search,
        solution_limit: int = SolverSettings.solution_limit,
        time_limit_ms: float = SolverSettings.time_limit_ms,
        lateness: float = 1.0,
        safety: float = SAFETY,
        margin: float = MARGIN,
        solver: str = "ortools",
        hgs: HGSSettings | None = None,
        prize: str = "current",
        name: str | None = None,
        relocate: str = "none",
    ) -> None:
        if isinstance(replan_every, bool) or not isinstance(replan_every, int) or replan_every < 1:
            raise CedaError(f"replan_every = {replan_every!r} must be an integer >= 1")
        for field, value, low in (("lateness", lateness, 0.0), ("margin", margin, 0.0)):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
                raise CedaError(f"{field} = {value!r} must be a finite number >= {low}")
        if not isinstance(safety, (int, float)) or not math.isfinite(safety) or safety < 1.0:
            raise CedaError(f"safety = {safety!r} must be a finite number >= 1")
        if solver not in SOLVERS:
            raise CedaError(f"solver = {solver!r} is unknown: choose one of {', '.join(SOLVERS)}")
        if prize not in PRIZES:
            raise CedaError(f"prize = {prize!r} is unknown: choose one of {', '.join(PRIZES)}")
        self.settings = SolverSettings(
            search=search, solution_limit=solution_limit, time_limit_ms=time_limit_ms
        )
        self.hgs = hgs or HGSSettings()
        self.solver = solver
        self.prize = prize
        self.clairvoyant = clairvoyant
        self.relocate = check_relocate(relocate)
        self._reloc = None if relocate == "none" else Relocator(relocate)
        self.name = name or relocated_name("oracle" if clairvoyant else "vrp", relocate)
        self.replan_every = replan_every
        self.lateness = float(lateness)
        self.safety = float(safety)
        self.margin = float(margin)
        self.solve_times: list[float] = []  # seconds, one per solver call
        self.plan_times: list[float] = []  # seconds, one per re-plan (fields, model, solve)
        self.decisions = 0  # world-steps with an airborne drone
        self.failed = 0  # solves that raised or found no solution (the plan was kept)
        self.timeouts = 0  # solves the failsafe stopped with no plan (the plan was kept)
        self.fallbacks = 0  # re-plans that kept the previous plan (failed + timeouts)
        self.limit_hits = 0  # solves the failsafe stopped with a plan (timing-dependent)
        # per world, this episode: solver calls and failsafe firings (episode_stats)
        self._episode_solves = np.zeros(0, dtype=np.int64)
        self._episode_failsafe = np.zeros(0, dtype=np.int64)
        self._fields = FieldCache()
        # per world: the hazard map's steps field and the wait cells computed under it
        self._waits: dict[int, tuple[Any, dict[int, int]]] = {}
        self._routes: list[list[list[int]]] = []  # per world, per drone: roster indices
        self._stamp: list[bytes | None] = []
        self._hazards: list[Any] = []  # per world: the steps field the last plan used
        self._solved_at = np.zeros(0, dtype=np.int64)
        self._returning = np.zeros((0, 0), dtype=bool)

    # ------------------------------------------------------------------ interface

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        b, n = env.num_envs, env.num_drones
        if worlds is None or self._returning.shape != (b, n):
            self._returning = np.zeros((b, n), dtype=bool)
            self._routes = [[[] for _ in range(n)] for _ in range(b)]
            self._stamp = [None] * b
            self._hazards = [None] * b
            self._solved_at = np.zeros(b, dtype=np.int64)
            self._episode_solves = np.zeros(b, dtype=np.int64)
            self._episode_failsafe = np.zeros(b, dtype=np.int64)
            self._fields.forget()
            self._waits.clear()
            self.solve_times, self.plan_times = [], []
            self.decisions = self.failed = self.limit_hits = self.timeouts = self.fallbacks = 0
            if self._reloc is not None:
                self._reloc.reset(env)
            return
        if self._reloc is not None:
            self._reloc.reset(env, worlds)
        self._fields.forget(worlds)
        for w in np.asarray(worlds).reshape(-1):
            self._waits.pop(int(w), None)
        for w in np.asarray(worlds).reshape(-1):
            self._returning[w] = False
            self._routes[w] = [[] for _ in range(n)]
            self._stamp[w] = None
            self._hazards[w] = None
            self._episode_solves[w] = self._episode_failsafe[w] = 0

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        s, cfg = env.state, env.cfg
        b, n = s.pos.shape[:2]
        if self._returning.shape != (b, n):
            self.reset(env)
        w = cfg.width
        zone_cells = env.zones[:, 1] * w + env.zones[:, 0]
        actions = np.full((b, n), int(Action.LAND), dtype=np.int64)  # landed: ignored
        if self._reloc is not None:
            self._reloc.update(env)
        for e in range(b):
            airborne = ~s.landed[e]
            if not airborne.any():
                continue
            self.decisions += 1
            steps_f, energy_f = self._fields.get(env, e)
            here = s.pos[e, :, 1] * w + s.pos[e, :, 0]
            home_steps, home_energy = home_costs(steps_f, energy_f, zone_cells, here)
            # every drone keeps a reserve for a hazard refresh on its way home (issue 25)
            margin = self.margin + hazard_reserve(cfg)
            self._returning[e] |= must_return(env, e, home_steps, home_energy, self.safety, margin)
            stamp = s.status[e].tobytes() + self._returning[e].tobytes() + s.landed[e].tobytes()
            # re-plan at every event, when the hazards move, and every replan_every steps
            if (
                stamp != self._stamp[e]
                or steps_f is not self._hazards[e]
                or s.t[e] - self._solved_at[e] >= self.replan_every
            ):
                self._plan(env, e, steps_f, energy_f, here, zone_cells)
                self._stamp[e] = stamp
                self._hazards[e] = steps_f
                self._solved_at[e] = s.t[e]
            actions[e] = self._execute(env, e, steps_f, here, zone_cells, airborne)
        return actions

    def routes(self, world: int = 0) -> list[list[int]]:
        """The current plan of a world: per drone, the roster indices still to serve."""
        return [list(r) for r in self._routes[world]]

    def episode_stats(self, world: int) -> dict[str, int]:
        """Counts of world ``world``'s episode so far (read before the world restarts):
        ``planner_solves`` (solver calls) and ``planner_failsafe`` (solves a wall-clock
        failsafe stopped: 0 in every benchmark, else the episode depended on timing).
        Flat integers, so they can join the episode's SPEC §5 record."""
        return {
            "planner_solves": int(self._episode_solves[world]),
            "planner_failsafe": int(self._episode_failsafe[world]),
        }

    def stats(self) -> dict[str, Any]:
        """Solver cost since the last full reset: per solve and per decision (world-step)."""
        solves = np.asarray(self.solve_times, dtype=np.float64)
        plans = np.asarray(self.plan_times, dtype=np.float64)

        def ms(x: np.ndarray, f: Any) -> float:
            return float(f(x)) * 1000.0 if x.size else 0.0

        return {
            "solver": self.solver,
            "solves": int(solves.size),
            "failed": self.failed,
            "timeouts": self.timeouts,
            "fallbacks": self.fallbacks,
            "limit_hits": self.limit_hits,
            "failsafe": self.limit_hits + self.timeouts,
            "decisions": self.decisions,
            "solve_ms_mean": ms(solves, np.mean),
            "solve_ms_p95": ms(solves, lambda x: np.percentile(x, 95)),
            "solve_ms_max": ms(solves, np.max),
            "plan_ms_mean": ms(plans, np.mean),
            "plan_ms_max": ms(plans, np.max),
            "plan_ms_per_decision": float(plans.sum()) * 1000.0 / max(self.decisions, 1),
            "search": self.settings.search,
            "solution_limit": self.settings.solution_limit,
            "time_limit_ms": self.settings.time_limit_ms,
            "replan_every": self.replan_every,
        }

    # ------------------------------------------------------------------ planning

    def _candidates(self, env: VecDroneDeliveryEnv, e: int) -> np.ndarray:
        """Roster indices the planner may route to: active, plus pending for the oracle."""
        status = env.state.status[e]
        ok = status == PatientStatus.ACTIVE
        if self.clairvoyant:
            ok |= (status == PatientStatus.PENDING) & (
                env.state.roster.spawn_step[e] < env.cfg.horizon
            )
        return np.flatnonzero(ok)

    def _plan(
        self,
        env: VecDroneDeliveryEnv,
        e: int,
        steps_f: Any,
        energy_f: Any,
        here: np.ndarray,
        zone_cells: np.ndarray,
    ) -> None:
        t0 = time.perf_counter()
        s, n = env.state, env.num_drones
        vehicles = np.flatnonzero(~s.landed[e] & ~self._returning[e])
        patients = self._candidates(env, e)
        previous = self._routes[e]
        self._routes[e] = [[] for _ in range(n)]
        if vehicles.size == 0 or patients.size == 0:
            return
        problem = self._problem(env, e, steps_f, energy_f, here, zone_cells, vehicles, patients)
        try:
            result = self._solve(problem, vehicles, patients, previous)
        except Exception:  # a solver bug must not end an evaluation: keep the plan
            result = None
        if result is not None and result.solve_s > 0:
            self.solve_times.append(result.solve_s)  # every solver call, whatever it found
            self._episode_solves[e] += 1
        failsafe = result is not None and result.failsafe
        self._episode_failsafe[e] += failsafe
        if result is None or not result.found:
            self.fallbacks += 1
            if failsafe:
                self.timeouts += 1
            else:
                self.failed += 1
            self._routes[e] = previous
            self.plan_times.append(time.perf_counter() - t0)
            return
        self.limit_hits += failsafe
        for k, d in enumerate(vehicles):
            self._routes[e][d] = [int(patients[j]) for j in result.routes[k]]
        self.plan_times.append(time.perf_counter() - t0)

    def _solve(
        self,
        problem: RoutingProblem,
        vehicles: np.ndarray,
        patients: np.ndarray,
        previous: list[list[int]],
    ) -> RoutingResult:
        if self.solver == "ortools":
            return solve(problem, self.settings)
        # warm start: each drone's previous route, in this problem's patient numbering
        local = {int(p): j for j, p in enumerate(patients)}
        warm = [[local[p] for p in previous[d] if p in local] for d in vehicles]
        return solve_hgs(problem, self.hgs, warm)

    def _problem(
        self,
        env: VecDroneDeliveryEnv,
        e: int,
        steps_f: Any,
        energy_f: Any,
        here: np.ndarray,
        zone_cells: np.ndarray,
        vehicles: np.ndarray,
        patients: np.ndarray,
    ) -> RoutingProblem:
        """The routing snapshot of world e: airborne, not returning ``vehicles`` and the
        candidate ``patients`` (roster indices)."""
        s, cfg = env.state, env.cfg
        w = cfg.width
        cells = s.roster.cell[e, patients]
        pcells = cells[:, 1] * w + cells[:, 0]
        v = len(vehicles)
        nodes = np.concatenate([here[vehicles], zone_cells[vehicles], pcells])
        # fields towards ends and patients (arcs into start nodes are never used)
        targets = nodes[v:]
        travel = np.zeros((len(nodes), len(nodes)))
        energy = np.zeros_like(travel)
        travel[:, v:] = steps_f.fields(targets)[:, nodes].T
        energy[:, v:] = energy_f.fields(targets)[:, nodes].T
        # the way home is counted with the battery rule's safety factor
        travel[:, v : 2 * v] *= self.safety
        energy[:, v : 2 * v] *= self.safety
        t = int(s.t[e])
        pending = s.status[e, patients] == PatientStatus.PENDING
        spawn = s.roster.spawn_step[e, patients]
        # delivery on the k-th step from now needs the patient active at its start and
        # its timer not yet run out: 1 + (spawn - t) <= k <= t_rem
        open_ = np.where(pending, spawn - t + 1, 0).astype(np.float64)
        close = np.where(pending, spawn - t + cfg.t_max, s.timer[e, patients]).astype(np.float64)
        weight = s.weight[e, patients].astype(np.float64)
        penalty = expiry_weight(env, e, patients) if self.prize == "expiry" else weight
        capacity = s.battery[e, vehicles] - self.margin - hazard_reserve(cfg)
        end_by = np.full(v, cfg.horizon - t - 2 - 1.0 / TIME_SCALE)  # strictly before
        if cfg.drain_base > 0:  # an airborne drone drains while it waits too: the battery
            # also bounds the route's duration, waits for release times included
            end_by = np.minimum(end_by, np.maximum(capacity, 0.0) / cfg.drain_base)
        return RoutingProblem(
            travel=travel,
            energy=energy,
            capacity=capacity,
            end_by=end_by,
            open=open_,
            close=close,
            penalty=penalty,
            lateness=weight * self.lateness,
            drain_per_step=cfg.drain_base,
        )

    # ------------------------------------------------------------------ execution

    def _wait_anchor(self, e: int, d: int) -> int:
        """A flat cell drone ``d`` of world ``e`` waits by when it has no route, or -1 for
        its landing zone (and the ``relocate`` rule): a sample-scenario planner's consensus
        cell (:mod:`ceda.policies.msa`)."""
        return -1

    def _execute(
        self,
        env: VecDroneDeliveryEnv,
        e: int,
        steps_f: Any,
        here: np.ndarray,
        zone_cells: np.ndarray,
        airborne: np.ndarray,
    ) -> np.ndarray:
        s, w = env.state, env.cfg.width
        n = env.num_drones
        status = s.status[e]
        hazard = _hazard_cells(env, e)
        cached = self._waits.get(e)
        if cached is None or cached[0] is not steps_f:  # the hazards moved
            cached = (steps_f, {})
            self._waits[e] = cached
        waits = cached[1]
        target = zone_cells.copy()
        hover = np.zeros(n, dtype=bool)
        idle = np.zeros(n, dtype=bool)  # no route while patients may still come
        seen = int((status != PatientStatus.PENDING).sum())
        # how many patients are still to come is public (the configuration's M); where and
        # when they spawn is not, unless clairvoyant
        to_come = seen < env.num_patients
        waiting_work = to_come or bool((status == PatientStatus.ACTIVE).any())
        servable = {int(PatientStatus.ACTIVE)}
        if self.clairvoyant:
            servable.add(int(PatientStatus.PENDING))
        for d in range(n):
            if not airborne[d] or self._returning[e, d]:
                continue
            route = [j for j in self._routes[e][d] if status[j] in servable]
            self._routes[e][d] = route
            if route and status[route[0]] == PatientStatus.ACTIVE:
                x, y = s.roster.cell[e, route[0]]
                target[d] = y * w + x
                # on the cell of a patient that has just appeared: step off and back
                hover[d] = here[d] == target[d]
            elif route or waiting_work:
                # early for a future patient, or nothing to do yet: hover near the patient
                # (or the planner's own waiting cell, else the landing zone) on a clean
                # cell, where waiting drains least
                own = -1 if route else self._wait_anchor(e, d)
                x, y = s.roster.cell[e, route[0]] if route else env.zones[d]
                anchor = own if own >= 0 else int(y * w + x)
                if anchor not in waits:
                    waits[anchor] = wait_cell(env, e, anchor, hazard)
                target[d] = waits[anchor]
                hover[d] = here[d] == target[d]
                idle[d] = not route and own < 0
        if self._reloc is not None:
            self._wait(env, e, steps_f, here, zone_cells, idle, target, hover)
        # a drone in a hazard may fail to move: the others do not follow it into its cell
        may_stay = hazard[here] & airborne
        return drive(
            env, e, steps_f, here, target, hover, airborne, avoid=hazard, may_stay=may_stay
        )

    def _wait(
        self,
        env: VecDroneDeliveryEnv,
        e: int,
        steps_f: Any,
        here: np.ndarray,
        zone_cells: np.ndarray,
        idle: np.ndarray,
        target: np.ndarray,
        hover: np.ndarray,
    ) -> None:
        """Idle drones of world e wait on their matched cells (re-matched at events):
        ``target`` and ``hover`` are updated in place."""
        r, s = self._reloc, env.state
        assert r is not None
        if r.due_world(env, e, idle):
            energy_f = self._fields.get(env, e)[1]
            cells = r.cells[e]
            cost = wait_costs(
                steps_f.fields(cells)[:, here].T,
                energy_f.fields(cells)[:, here].T,
                steps_f.fields(zone_cells)[:, cells],
                energy_f.fields(zone_cells)[:, cells],
                s.battery[e],
                int(s.t[e]),
                env.cfg.horizon,
                self.safety,
                self.margin + hazard_reserve(env.cfg),
            )
            drones = np.flatnonzero(idle)
            r.assign(e, drones, cost[drones])
        go = idle & (r.target[e] >= 0)
        target[go] = r.cells[e, r.target[e, go]]
        hover[go] = here[go] == target[go]


def expiry_weight(env: VecDroneDeliveryEnv, e: int, patients: np.ndarray) -> np.ndarray:
    """The weight each roster patient of world e will have if nobody serves it: its
    weight at the last step it is alive (when its timer runs out) or at the horizon, from
    its survival curve and thresholds (SPEC §1: weights only escalate). What η loses when
    the patient goes unserved."""
    s, cfg = env.state, env.cfg
    r = s.roster
    spawn = r.spawn_step[e, patients]
    pending = s.status[e, patients] == PatientStatus.PENDING
    # steps since spawn at the last weight update before expiry: a pending patient will
    # spawn with the full timer; an active one has ``timer`` steps left
    last = np.where(pending, cfg.t_max - 1, s.t[e] - spawn + s.timer[e, patients] - 1)
    elapsed = np.minimum(last, cfg.horizon - spawn).astype(np.float64)
    x = np.clip(r.decay_a[e, patients] * elapsed - r.decay_b[e, patients], -700, 700)
    surv = 1.0 / (1.0 + np.exp(x))
    crit, ser = r.theta_critical[e, patients], r.theta_serious[e, patients]
    level = np.where(surv < crit, 3, np.where(surv < ser, 2, 1))
    now = np.where(pending, r.triage[e, patients], s.weight[e, patients])
    return np.maximum(level, now).astype(np.float64)


@register("vrp")
def _vrp(**kwargs: Any) -> RollingHorizonVRP:
    return RollingHorizonVRP(clairvoyant=False, **kwargs)


@register("pyvrp")
def _pyvrp(**kwargs: Any) -> RollingHorizonVRP:
    name = relocated_name("pyvrp", kwargs.get("relocate", "none"))
    return RollingHorizonVRP(clairvoyant=False, solver="pyvrp", name=name, **kwargs)


@register("vrp+relocate", reads="spawn")
def _vrp_relocate(**kwargs: Any) -> RollingHorizonVRP:
    """``vrp`` whose idle drones wait on matched cells (the default rule)."""
    return _vrp(**{"relocate": DEFAULT_RELOCATE, **kwargs})


@register("pyvrp+relocate", reads="spawn")
def _pyvrp_relocate(**kwargs: Any) -> RollingHorizonVRP:
    """``pyvrp`` whose idle drones wait on matched cells (the default rule)."""
    return _pyvrp(**{"relocate": DEFAULT_RELOCATE, **kwargs})


@register("oracle", reads="roster")
def _oracle(**kwargs: Any) -> RollingHorizonVRP:
    """The clairvoyant upper reference: the whole roster, on PyVRP with the online budget;
    dropping a patient costs the weight it will have at expiry."""
    kwargs = {"solver": "pyvrp", "prize": "expiry", **kwargs}
    return RollingHorizonVRP(clairvoyant=True, name="oracle", **kwargs)


@register("oracle_ortools", reads="roster")
def _oracle_ortools(**kwargs: Any) -> RollingHorizonVRP:
    """The earlier oracle (OR-Tools, current weights), kept to measure the rebuild."""
    return RollingHorizonVRP(clairvoyant=True, name="oracle_ortools", **kwargs)
