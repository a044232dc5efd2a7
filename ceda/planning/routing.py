"""Vehicle routing with time windows, drop penalties and a battery budget (OR-Tools).

One :class:`RoutingProblem` is a snapshot of one world: each vehicle (airborne drone)
starts at its own node and ends at its own node (its landing zone); every other node is a
patient that may be visited once, inside its time window, or dropped for a penalty.
Times are in expected steps from now, energy in battery units; both are scaled to integers
for the solver (``TIME_SCALE`` units per step).

Search budgets (:class:`SolverSettings`) count work, never wall time, so a plan depends on
the problem only, whatever else the machine runs:

* ``"first"``: the first solution only (``PATH_CHEAPEST_ARC``);
* ``"descent"`` (default): the first solution improved by greedy local search until no move
  improves it, or until ``solution_limit`` solutions (a cap the planners' problems never
  reach: at most 56 in 16 598 solves measured in ``docs/baselines.md``);
* ``"gls"``: guided local search, which never stops by itself: ``solution_limit`` ends it.

``time_limit_ms`` is a failsafe only: seconds, far above any measured solve; a solve it
stops is marked (:attr:`RoutingResult.failsafe`) and the planners count it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from ortools.constraint_solver import pywrapcp, routing_enums_pb2

from ceda.errors import CedaError

TIME_SCALE = 10  # solver time units per step
PENALTY_UNIT = 10**7  # drop penalty per unit of weight: above any route's time cost
SEARCHES = ("first", "descent", "gls")
FAIL_TIMEOUT = "ROUTING_FAIL_TIMEOUT"  # the time limit fired before any plan
_FAR = 10**6  # steps standing in for an unreachable cell


class RoutingError(CedaError, ValueError):
    """A routing problem or solver setting is malformed."""


@dataclass(frozen=True)
class SolverSettings:
    """How hard the solver searches: ``search`` and ``solution_limit`` are the work budget,
    ``time_limit_ms`` the wall-clock failsafe (see the module docstring)."""

    search: str = "descent"
    solution_limit: int = 1000
    time_limit_ms: float = 10_000.0
    first_solution: str = "PATH_CHEAPEST_ARC"

    def __post_init__(self) -> None:
        if self.search not in SEARCHES:
            raise RoutingError(f"search = {self.search!r} is unknown: choose one of {SEARCHES}")
        sols = self.solution_limit
        if isinstance(sols, bool) or not isinstance(sols, int) or sols < 1:
            raise RoutingError(f"solution_limit = {sols!r} must be an integer >= 1")
        limit = self.time_limit_ms
        if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not limit > 0:
            raise RoutingError(f"time_limit_ms = {limit!r} must be a number > 0")
        if not math.isfinite(limit):
            raise RoutingError(f"time_limit_ms = {limit!r} must be finite")
        if not hasattr(routing_enums_pb2.FirstSolutionStrategy, self.first_solution):
            raise RoutingError(
                f"first_solution = {self.first_solution!r} is not an OR-Tools "
                "FirstSolutionStrategy (e.g. PATH_CHEAPEST_ARC)"
            )

    def parameters(self) -> pywrapcp.DefaultRoutingSearchParameters:
        """The OR-Tools search parameters these settings stand for."""
        params = pywrapcp.DefaultRoutingSearchParameters()
        params.first_solution_strategy = getattr(
            routing_enums_pb2.FirstSolutionStrategy, self.first_solution
        )
        meta = routing_enums_pb2.LocalSearchMetaheuristic
        if self.search == "first":
            params.solution_limit = 1
        else:
            params.solution_limit = self.solution_limit
            params.local_search_metaheuristic = (
                meta.GREEDY_DESCENT if self.search == "descent" else meta.GUIDED_LOCAL_SEARCH
            )
        failsafe = max(1, round(self.time_limit_ms * 1000))
        params.time_limit.FromMicroseconds(failsafe)
        # OR-Tools also bounds each neighbourhood's sub-search in wall time (100 ms by
        # default): under load that would change the plan, so it gets the failsafe too
        params.lns_time_limit.FromMicroseconds(failsafe)
        return params

    @property
    def solutions(self) -> int:
        """The solution count at which the work budget stops the search."""
        return 1 if self.search == "first" else self.solution_limit


@dataclass(frozen=True)
class RoutingProblem:
    """Nodes ``0..V-1`` are the vehicles' starts, ``V..2V-1`` their ends, the rest patients.

    ``travel[i, j]`` / ``energy[i, j]``: expected steps / battery from node i to node j
    (inf where unreachable; arcs into a start node are never used). Per patient p (node
    ``2V + p``): window ``[open[p], close[p]]`` of arrival times, drop ``penalty[p]`` (in
    units of weight) and ``lateness[p]``, the cost per step of arriving later. Per vehicle:
    ``capacity`` (battery it may spend) and ``end_by`` (latest arrival at its end).
    ``drain_per_step``: battery an airborne drone drains per step whatever it does (waiting
    for a window to open included); see :func:`solve` for how it enters the budget.
    """

    travel: np.ndarray
    energy: np.ndarray
    capacity: np.ndarray
    end_by: np.ndarray
    open: np.ndarray
    close: np.ndarray
    penalty: np.ndarray
    lateness: np.ndarray
    drain_per_step: float = 0.0

    def __post_init__(self) -> None:
        v = len(self.capacity)
        n = 2 * v + len(self.open)
        if v < 1:
            raise RoutingError("a routing problem needs at least one vehicle")
        if self.travel.shape != (n, n) or self.energy.shape != (n, n):
            raise RoutingError(
                f"travel {self.travel.shape} and energy {self.energy.shape} must be "
                f"({n}, {n}) for {v} vehicles and {len(self.open)} patients"
            )
        if len(self.end_by) != v:
            raise RoutingError(f"end_by must have one entry per vehicle ({v})")
        for name in ("close", "penalty", "lateness"):
            if len(getattr(self, name)) != len(self.open):
                raise RoutingError(f"{name} must have one entry per patient ({len(self.open)})")
        if np.isnan(self.travel).any() or np.isnan(self.energy).any():
            raise RoutingError("travel and energy must not contain NaN")
        if not self.drain_per_step >= 0:
            raise RoutingError(f"drain_per_step = {self.drain_per_step!r} must be >= 0")

    @property
    def num_vehicles(self) -> int:
        return len(self.capacity)

    @property
    def num_patients(self) -> int:
        return len(self.open)


@dataclass
class RoutingResult:
    """``routes[v]``: the patients (0-based, in visiting order) of vehicle v; ``arrival[v]``
    their planned arrival times in steps; ``dropped``: patients no route visits;
    ``feasible[v]``: whether vehicle v could even go straight to its end (if not, it got
    no route); ``solve_s``: wall time of the solver call alone; ``failsafe``: the wall-clock
    failsafe stopped the search (the plan, if any, then depends on timing)."""

    routes: list[list[int]]
    arrival: list[list[float]]
    dropped: list[int]
    feasible: list[bool]
    found: bool
    solve_s: float
    objective: int = 0
    status: str = ""  # OR-Tools' RoutingSearchStatus name, "" when no solve was needed
    failsafe: bool = False

    @classmethod
    def empty(cls, vehicles: int, patients: int, feasible: list[bool]) -> RoutingResult:
        """No route for anyone, every patient dropped (before or without a solve)."""
        return cls(
            routes=[[] for _ in range(vehicles)],
            arrival=[[] for _ in range(vehicles)],
            dropped=list(range(patients)),
            feasible=feasible,
            found=True,
            solve_s=0.0,
        )


def _scaled(values: np.ndarray, scale: float) -> np.ndarray:
    """Non-negative integer costs, rounded up (so a plan never looks cheaper than it is)."""
    v = np.where(np.isfinite(values), values, _FAR)
    return np.ceil(np.clip(v, 0.0, _FAR) * scale - 1e-9).astype(np.int64)


def solve(problem: RoutingProblem, settings: SolverSettings | None = None) -> RoutingResult:
    """Plan routes that maximize the delivered penalty weight, then minimize time (travel
    plus lateness). Patients whose window cannot hold are dropped without a solve.

    Battery: with ``drain_per_step`` d > 0 a route's energy is counted as d × (its end time,
    waiting included) plus, per arc, what the arc's energy exceeds d × its travel time by
    (never less than the arc's own energy). Energy is scaled so that one time unit drains
    one energy unit, and each vehicle gets one linear constraint on its end cumuls: a
    per-node link between waiting and energy made the search much slower.
    """
    settings = settings or SolverSettings()
    v, p = problem.num_vehicles, problem.num_patients
    by_time = problem.drain_per_step > 0
    energy_scale = TIME_SCALE / problem.drain_per_step if by_time else 100.0
    travel = _scaled(problem.travel, TIME_SCALE)
    energy = _scaled(problem.energy, energy_scale)
    if by_time:
        energy = np.maximum(energy - travel, 0)  # the part the time term does not cover
    end_by = np.floor(np.maximum(problem.end_by, 0.0) * TIME_SCALE).astype(np.int64)
    capacity = np.floor(np.maximum(problem.capacity, 0.0) * energy_scale).astype(np.int64)
    open_t = np.ceil(np.maximum(problem.open, 0.0) * TIME_SCALE - 1e-9).astype(np.int64)
    close_t = np.floor(np.minimum(problem.close, _FAR) * TIME_SCALE + 1e-9).astype(np.int64)
    # a vehicle that cannot even fly straight home gets no route (its battery or horizon
    # rule sends it home); the solver would otherwise find no solution at all
    direct = (
        energy[np.arange(v), v + np.arange(v)] + by_time * travel[np.arange(v), v + np.arange(v)]
    )
    feasible = [bool(travel[k, v + k] <= end_by[k] and direct[k] <= capacity[k]) for k in range(v)]
    use = [k for k in range(v) if feasible[k]]
    served = [j for j in range(p) if open_t[j] <= close_t[j]]
    result = RoutingResult.empty(v, p, feasible)
    if not use or not served:
        return result
    # the solver sees feasible vehicles and possible patients only, renumbered
    u = len(use)
    keep = [*use, *(v + k for k in use), *(2 * v + j for j in served)]
    travel = travel[np.ix_(keep, keep)]
    energy = energy[np.ix_(keep, keep)]
    travel[:, :u] = 0  # nothing enters a start node
    energy[:, :u] = 0
    manager = pywrapcp.RoutingIndexManager(len(keep), u, list(range(u)), list(range(u, 2 * u)))
    routing = pywrapcp.RoutingModel(manager)
    time_cb = routing.RegisterTransitMatrix(travel.tolist())
    energy_cb = routing.RegisterTransitMatrix(energy.tolist())
    routing.SetArcCostEvaluatorOfAllVehicles(time_cb)
    horizon = int(max(end_by[use].max(), close_t[served].max(), 1))
    wait_max = int(min(open_t[served].max(), horizon))
    routing.AddDimension(time_cb, wait_max, horizon, True, "time")
    time_dim = routing.GetDimensionOrDie("time")
    cap = [int(capacity[k]) for k in use]
    routing.AddDimensionWithVehicleCapacity(energy_cb, 0, cap, True, "energy")
    energy_dim = routing.GetDimensionOrDie("energy")
    for node, j in enumerate(served, start=2 * u):
        index = manager.NodeToIndex(node)
        time_dim.CumulVar(index).SetRange(int(open_t[j]), int(min(close_t[j], horizon)))
        routing.AddDisjunction([index], round(float(problem.penalty[j]) * PENALTY_UNIT))
        if problem.lateness[j] > 0:
            time_dim.SetCumulVarSoftUpperBound(index, 0, round(float(problem.lateness[j])))
    solver = routing.solver()
    for r, k in enumerate(use):
        end = routing.End(r)
        time_dim.CumulVar(end).SetRange(0, int(end_by[k]))
        if by_time:  # every step airborne drains, waiting included
            solver.Add(energy_dim.CumulVar(end) + time_dim.CumulVar(end) <= cap[r])
    params = settings.parameters()
    t0 = time.perf_counter()
    solution = routing.SolveWithParameters(params)
    result.solve_s = time.perf_counter() - t0
    result.status = routing_enums_pb2.RoutingSearchStatus.Value.Name(routing.status())
    # the status does not say which limit stopped the search (guided local search stopped
    # by the clock reports success): the work budget stops at its solution count, never
    # before the first solution; otherwise a solve as long as the failsafe counts as its
    # (a natural end right at the limit too: counted, never missed)
    budget = result.status != FAIL_TIMEOUT and solver.Solutions() >= settings.solutions
    result.failsafe = not budget and result.solve_s >= settings.time_limit_ms / 1000.0
    if solution is None:
        result.found = False
        return result
    visited: set[int] = set()
    for r, k in enumerate(use):
        index = solution.Value(routing.NextVar(routing.Start(r)))
        while not routing.IsEnd(index):
            j = served[manager.IndexToNode(index) - 2 * u]
            result.routes[k].append(j)
            result.arrival[k].append(solution.Min(time_dim.CumulVar(index)) / TIME_SCALE)
            visited.add(j)
            index = solution.Value(routing.NextVar(index))
    result.dropped = [j for j in range(p) if j not in visited]
    result.objective = int(solution.ObjectiveValue())
    return result
