"""The routing problem of :mod:`ceda.planning.routing` solved with PyVRP (iterated local
search over the HGS neighbourhoods of the EURO-NeurIPS 2022 VRPTW winner's lineage).

The same :class:`RoutingProblem` snapshot maps onto PyVRP directly:

* one depot per vehicle start (the drone's cell) and one per vehicle end (its landing
  zone), one vehicle type per drone (``num_available=1``), the shift starting now
  (``start_late=0``) and ending by ``end_by`` (``tw_late``);
* every patient an optional client (``required=False``) whose **prize** is its drop penalty
  (weight), with a hard **time window** ``[open, close]`` (a drone arriving early hovers
  until it opens: how a future patient's spawn enters);
* durations are the expected steps, distances each arc's expected energy; the objective
  is the uncollected prize (a prize unit per unit of weight, above all routes' durations
  together) plus each route's duration up to its last patient, waiting included. Routes
  are *open* in the objective (**decided here**): a rolling plan is revised long before
  a drone flies home, and charging the way home made the planner prefer patients near
  home (measured: η 0.697 against 0.736 on a surge world, equal on ``sparse_patients``).
  The way home stays a constraint: in the battery (distance), and through the horizon,
  which becomes each patient's latest arrival from which some drone still gets home.

PyVRP's own ``release_time`` holds a vehicle at its *depot* until every client on its route
is released; a drone that is already airborne may instead fly to a future patient early
and wait there, so spawn steps enter as the opening of the window (**decided here**).

Battery. An airborne drone drains ``drain_per_step`` per step, waiting included, plus
each arc's excess over the base drain; in units where a time unit drains one energy unit,
a route may use ``duration + excess <= capacity``, which PyVRP cannot state as one
constraint. Its distance of an arc is the arc's whole expected energy, and each vehicle
gets ``max_distance = capacity`` and ``shift_duration = capacity``: two consequences of
the budget, and together exact for a route that never waits (the online planners' routes
never wait: their patients are all active). A route that overdraws through waiting for a
window gets its vehicle's shift shortened by the overdraft, and the problem is solved
again, warm-started from the last routes (``BATTERY_ROUNDS`` solves at most). Each round's
routes, cut at the first patient they cannot afford, form a plan; the best is returned. So
every returned route keeps the battery as the OR-Tools model does.

Search budget (:class:`HGSSettings`): at most ``max_iterations`` iterations, stopping
after ``patience`` iterations without improvement, with a fixed seed: work, never wall
time, so the result depends on the problem (and the warm start) only. ``time_limit_ms``
is a failsafe (seconds, far above any measured solve): a solve that reaches it is reported
as timed out (``failsafe``), and the caller keeps its previous plan.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from ceda.planning.routing import TIME_SCALE, RoutingError, RoutingProblem, RoutingResult

PRIZE_UNIT = 10**5  # least prize per unit of weight (raised above all routes' durations)
_FAR = 10**6  # steps standing in for an unreachable cell
BATTERY_ROUNDS = 2  # solves: the relaxation, then one with the overdrawing shifts shortened
_HUGE = 2**40  # "no limit" for PyVRP's integer fields (below its MAX_VALUE)


@dataclass(frozen=True)
class HGSSettings:
    """PyVRP's search budget: ``max_iterations`` and ``patience`` (iterations without
    improvement) stop the search deterministically; ``time_limit_ms`` is the wall-clock
    failsafe of the search loop; ``seed`` fixes its random stream."""

    max_iterations: int = 200
    patience: int = 50
    time_limit_ms: float = 10_000.0
    seed: int = 0
    penalty: float = 10.0  # per unit of time warp or excess distance, in prize units
    # steps to spare that earn a bonus (0: off, the default). Measured on calibration seeds
    # 1000-1009 with 5 steps: oracle η +0.024 on golden_hour, -0.004 on surge, -0.027 on
    # blackout (pyvrp +0.015 / -0.004 / -0.014): no clear gain, so off
    slack: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.slack, (int, float)) or not 0 <= self.slack < 1e6:
            raise RoutingError(f"slack = {self.slack!r} must be a number of steps >= 0")
        for name in ("max_iterations", "patience", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise RoutingError(f"{name} = {value!r} must be an integer >= 0")
        limit = self.time_limit_ms
        if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not limit > 0:
            raise RoutingError(f"time_limit_ms = {limit!r} must be a number > 0")
        if not math.isfinite(limit):
            raise RoutingError(f"time_limit_ms = {limit!r} must be finite")
        pen = self.penalty
        if isinstance(pen, bool) or not isinstance(pen, (int, float)) or not 0 < pen < 1e3:
            raise RoutingError(f"penalty = {pen!r} must be a number in (0, 1000)")


class _Budget:
    """PyVRP stopping criterion: iterations, patience, and the wall-clock failsafe (which
    records that it fired)."""

    def __init__(self, settings: HGSSettings) -> None:
        self.settings = settings
        self.iterations = 0
        self.stale = 0
        self.best: int | None = None
        self.timed_out = False
        self.deadline = time.perf_counter() + settings.time_limit_ms / 1000.0

    def __call__(self, best_cost: int) -> bool:
        if self.best is None or best_cost < self.best:
            self.best, self.stale = best_cost, 0
        else:
            self.stale += 1
        self.iterations += 1
        if time.perf_counter() > self.deadline:
            self.timed_out = True
            return True
        s = self.settings
        return self.iterations > s.max_iterations or self.stale > s.patience


def _scaled(values: np.ndarray, scale: float) -> np.ndarray:
    """Non-negative integer costs, rounded up (so a plan never looks cheaper than it is)."""
    v = np.where(np.isfinite(values), values, _FAR)
    return np.ceil(np.clip(v, 0.0, _FAR) * scale - 1e-9).astype(np.int64)


@dataclass
class ScaledProblem:
    """The problem in PyVRP's integer units (time units; energy in time-drain units)."""

    travel: np.ndarray
    excess: np.ndarray
    capacity: np.ndarray
    end_by: np.ndarray
    open: np.ndarray
    close: np.ndarray
    prize: np.ndarray
    by_time: bool
    prize_unit: int

    @classmethod
    def of(cls, problem: RoutingProblem) -> ScaledProblem:
        by_time = problem.drain_per_step > 0
        energy_scale = TIME_SCALE / problem.drain_per_step if by_time else 100.0
        travel = _scaled(problem.travel, TIME_SCALE)
        energy = _scaled(problem.energy, energy_scale)
        excess = np.maximum(energy - travel, 0) if by_time else energy
        end_by = np.floor(np.maximum(problem.end_by, 0.0) * TIME_SCALE).astype(np.int64)
        # one unit of weight outweighs every route's duration and every slack bonus together
        unit = max(PRIZE_UNIT, 2 * int(np.minimum(end_by, _FAR * TIME_SCALE).sum()) + 1)
        return cls(
            travel=travel,
            excess=excess,
            capacity=np.floor(np.maximum(problem.capacity, 0.0) * energy_scale).astype(np.int64),
            end_by=end_by,
            open=np.ceil(np.maximum(problem.open, 0.0) * TIME_SCALE - 1e-9).astype(np.int64),
            close=np.floor(np.minimum(problem.close, _FAR) * TIME_SCALE + 1e-9).astype(np.int64),
            prize=np.round(np.asarray(problem.penalty, np.float64) * unit).astype(np.int64),
            by_time=by_time,
            prize_unit=unit,
        )

    def used(self, k: int, route: list[int], v: int) -> tuple[int, int, int]:
        """(duration, excess, wait) of vehicle k flying ``route`` (patients), arriving as
        early as the windows allow."""
        t = excess = wait = 0
        at = k
        for j in route:
            node = 2 * v + j
            t += int(self.travel[at, node])
            if t < self.open[j]:
                wait += int(self.open[j]) - t
                t = int(self.open[j])
            excess += int(self.excess[at, node])
            at = node
        t += int(self.travel[at, v + k])
        excess += int(self.excess[at, v + k])
        return t, excess, wait

    def latest(self, j: int, use: list[int], v: int) -> int:
        """The latest arrival at patient j that its window and some vehicle's way home
        before its end time allow."""
        home = max(int(self.end_by[k] - self.travel[2 * v + j, v + k]) for k in use) if use else -1
        return min(int(self.close[j]), home)

    def overdraft(self, k: int, route: list[int], v: int) -> int:
        """How far the route's battery use (duration + excess) exceeds the capacity."""
        t, excess, _ = self.used(k, route, v)
        return t + excess - int(self.capacity[k])

    def score(self, routes: list[list[int]], use: list[int]) -> tuple[int, int]:
        """(collected prize, minus summed duration) of routes of vehicles ``use``: higher
        is better, as PyVRP's objective."""
        v = len(self.capacity)
        prize = sum(int(self.prize[j]) for route in routes for j in route)
        duration = sum(self.used(k, route, v)[0] for k, route in zip(use, routes))
        return prize, -duration

    def fits(self, k: int, route: list[int], v: int) -> bool:
        t, excess, _ = self.used(k, route, v)
        ok_time = t <= self.end_by[k]
        if self.by_time:
            return ok_time and t + excess <= self.capacity[k]
        return ok_time and excess <= self.capacity[k]


def solve_hgs(
    problem: RoutingProblem,
    settings: HGSSettings | None = None,
    initial: list[list[int]] | None = None,
) -> RoutingResult:
    """Plan routes with PyVRP (see the module docstring). ``initial``: a warm start, per
    vehicle its patients in order (what no longer fits is repaired by the search).

    ``result.status`` is ``"ok"``, ``"timeout"`` (the failsafe fired: ``failsafe`` is
    True, ``found`` False and the routes empty, so the caller keeps its previous plan) or
    ``""`` when no solve was needed."""
    settings = settings or HGSSettings()
    v, p = problem.num_vehicles, problem.num_patients
    sc = ScaledProblem.of(problem)
    feasible = [sc.fits(k, [], v) for k in range(v)]
    use = [k for k in range(v) if feasible[k]]
    served = [j for j in range(p) if sc.open[j] <= sc.latest(j, use, v)]
    result = RoutingResult.empty(v, p, feasible)
    if not use or not served:
        return result
    model = _Model(sc, use, served, v, settings.slack)
    warm = None
    if initial is not None:
        slot = {j: c for c, j in enumerate(served)}
        warm = [[slot[j] for j in initial[k] if j in slot] for k in use]
    t0 = time.perf_counter()
    # energy <= capacity implies distance (arc energy) <= capacity and duration <=
    # capacity: both are imposed, exact for routes that never wait. A route that overdraws
    # through waiting gets its vehicle's shift shortened by the overdraft and the problem
    # is solved again, warm. Each round's routes, tails cut until they fit, are a plan:
    # the best is kept.
    shift = np.array([int(sc.capacity[k]) for k in use], dtype=np.int64)
    best: tuple[tuple[int, int], list[list[int]]] | None = None
    routes = model.solve(settings, warm, shift)
    for round_ in range(BATTERY_ROUNDS):
        if routes is None:
            result.failsafe = True  # an earlier round's plan is kept: which, timing decided
            break
        plan = [[served[c] for c in routes[r]] for r in range(len(use))]
        over = np.array([max(sc.overdraft(k, plan[r], v), 0) for r, k in enumerate(use)])
        fitted = [_cut(sc, k, plan[r], v) for r, k in enumerate(use)]
        score = sc.score(fitted, use)
        if best is None or score > best[0]:
            best = (score, fitted)
        if not over.any() or round_ == BATTERY_ROUNDS - 1:
            break
        shift = shift - over
        routes = model.solve(settings, routes, shift)
    result.solve_s = time.perf_counter() - t0
    if best is None:
        result.found = False
        result.status = "timeout"
        return result
    result.status = "ok"
    visited: set[int] = set()
    for r, k in enumerate(use):
        result.routes[k] = best[1][r]
        result.arrival[k] = _arrivals(sc, k, best[1][r], v)
        visited.update(best[1][r])
    result.dropped = [j for j in range(p) if j not in visited]
    result.objective = int(sum(sc.prize[j] for j in result.dropped))
    return result


class _Model:
    """The PyVRP data of one problem (feasible vehicles ``use``, possible patients
    ``served``, renumbered: starts, ends, then clients)."""

    def __init__(
        self, sc: ScaledProblem, use: list[int], served: list[int], v: int, slack: float = 0.0
    ) -> None:
        from pyvrp import Client, ClientGroup, Depot, Location

        self.sc, self.use, u = sc, use, len(use)
        keep = [*use, *(v + k for k in use), *(2 * v + j for j in served)]
        self.dur = sc.travel[np.ix_(keep, keep)]
        # arc energy in time-drain units: the base drain of its duration plus the excess
        energy = sc.excess + sc.travel if sc.by_time else sc.excess
        self.dist = energy[np.ix_(keep, keep)]
        for m in (self.dur, self.dist):
            m[:, :u] = 0  # nothing enters a start node
            np.fill_diagonal(m, 0)
        # open routes: the way home costs nothing in the objective (a rolling plan is
        # revised long before the drone flies home); it stays in the battery (distance) and
        # the horizon becomes each patient's latest arrival that still gets some drone home
        home = self.dur[:, u : 2 * u].copy()
        self.dur[:, u : 2 * u] = 0
        latest = (sc.end_by[use][None, :] - home[2 * u :]).max(axis=1)
        late = [int(min(sc.close[j], latest[c])) for c, j in enumerate(served)]
        self.clients = [
            Client(
                location=2 * u + c,
                tw_early=int(sc.open[j]),
                tw_late=late[c],
                prize=int(sc.prize[j]),
                required=False,
            )
            for c, j in enumerate(served)
        ]
        # slack: a second, mutually exclusive copy of each patient whose window closes
        # ``slack`` steps earlier earns a small bonus, so among plans of equal weight the
        # search prefers arriving with time to spare (expected steps are expectations)
        self.base = list(range(len(served)))  # client -> its patient's first client
        self.groups = []
        margin = round(slack * TIME_SCALE)
        weight = sum(int(sc.prize[j]) for j in served) or 1
        if margin > 0:
            for c, j in enumerate(served):
                if late[c] - margin < sc.open[j]:
                    continue
                bonus = sc.prize_unit * int(sc.prize[j]) // (2 * weight)
                self.base.append(c)
                self.clients.append(
                    Client(
                        location=2 * u + c,
                        tw_early=int(sc.open[j]),
                        tw_late=late[c] - margin,
                        prize=int(sc.prize[j]) + bonus,
                        required=False,
                        group=len(self.groups),
                    )
                )
                self.groups.append(ClientGroup([c, len(self.clients) - 1], required=False))
        for g, group in enumerate(self.groups):
            self.clients[group.clients[0]] = _with_group(self.clients[group.clients[0]], g)
        self.locations = [Location(0.0, 0.0) for _ in keep]  # unused: matrices are given
        self.depots = [Depot(location=i) for i in range(2 * u)]

    def solve(
        self, settings: HGSSettings, warm: list[list[int]] | None, shift: np.ndarray
    ) -> list[list[int]] | None:
        """Client routes per used vehicle, or None when the failsafe fired. ``shift``:
        per vehicle the longest route duration allowed (time units, waiting included)."""
        from pyvrp import ProblemData, Route, Solution, VehicleType
        from pyvrp import solve as pyvrp_solve
        from pyvrp.exceptions import PenaltyBoundWarning

        sc, u = self.sc, len(self.use)
        types = [
            VehicleType(
                num_available=1,
                start_depot=r,
                end_depot=u + r,
                tw_late=int(sc.end_by[k]),
                start_late=0,
                shift_duration=max(int(shift[r]), 0) if sc.by_time else _HUGE,
                max_distance=int(sc.capacity[k]),
                unit_distance_cost=0,
                unit_duration_cost=1,
            )
            for r, k in enumerate(self.use)
        ]
        data = ProblemData(
            self.locations,
            self.clients,
            self.depots,
            types,
            [self.dist],
            [self.dur],
            self.groups,
        )
        initial = None
        if warm is not None and any(warm):
            initial = Solution(data, [Route(data, w, r) for r, w in enumerate(warm) if w])
        budget = _Budget(settings)
        with warnings.catch_warnings():
            # the penalties are fixed (min = max), so "a penalty reached its maximum" is
            # always true and says nothing
            warnings.simplefilter("ignore", PenaltyBoundWarning)
            res = pyvrp_solve(
                data,
                budget,
                seed=settings.seed,
                collect_stats=False,
                params=_params(settings, self.sc.prize_unit),
                initial_solution=initial,
            )
        if budget.timed_out:
            return None
        routes: list[list[int]] = [[] for _ in range(u)]
        if res.best.is_feasible():
            for route in res.best.routes():
                visits = [self.base[a.idx] for a in route.schedule()[1:-1]]
                routes[route.vehicle_type()] = visits
        return routes


def _params(settings: HGSSettings, unit: int) -> Any:
    """PyVRP's solver parameters: the penalty per unit of time warp or excess distance
    fixed at ``settings.penalty`` prize units of ``unit`` (one unit of weight), so that the
    search rarely trades a constraint for a prize (the adaptive default did, and then
    found no feasible plan)."""
    from pyvrp import PenaltyParams, SolveParams

    pen = float(settings.penalty) * unit
    return SolveParams(penalty=PenaltyParams(min_penalty=pen, max_penalty=pen))


def _with_group(client: Any, group: int) -> Any:
    """A copy of a PyVRP client in ``group``."""
    from pyvrp import Client

    return Client(
        location=client.location,
        tw_early=client.tw_early,
        tw_late=client.tw_late,
        prize=client.prize,
        required=False,
        group=group,
    )


def _cut(sc: ScaledProblem, k: int, route: list[int], v: int) -> list[int]:
    """The route without the last patients it cannot afford (battery or end time)."""
    while route and not sc.fits(k, route, v):
        route = route[:-1]
    return route


def _arrivals(sc: ScaledProblem, k: int, route: list[int], v: int) -> list[float]:
    """Planned arrival (service start) times in steps, waiting for windows included."""
    out = []
    t, at = 0, k
    for j in route:
        t = max(t + int(sc.travel[at, 2 * v + j]), int(sc.open[j]))
        out.append(t / TIME_SCALE)
        at = 2 * v + j
    return out
