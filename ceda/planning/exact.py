"""Exact solutions of small routing problems (:class:`RoutingProblem`) by enumeration.

Per vehicle, a dynamic programme over (set of patients served, last patient) keeps every
Pareto-optimal (arrival time, excess energy) label, arriving as early as the windows
allow (waiting never helps); a set is *feasible* for the vehicle when some order of it
reaches the vehicle's end in time and within its battery. Vehicles are then combined by
a subset programme: the best total weight over disjoint feasible sets, ties broken by the
shorter summed route duration. Exponential in the number of patients: meant for the
measured optimality gaps (``P <= 10``), never for planning.

The integer units are those of :class:`ceda.planning.hgs.ScaledProblem`, so the exact
value and the solvers' values compare without rounding differences.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ceda.planning.hgs import ScaledProblem
from ceda.planning.routing import TIME_SCALE, RoutingError, RoutingProblem

MAX_PATIENTS = 12  # 2^12 sets × 12 last patients: the enumeration stays a few seconds


@dataclass
class ExactResult:
    """``routes[v]``: the patients of vehicle v in order; ``weight``: the summed penalty
    of the served patients; ``duration``: summed route durations in steps."""

    routes: list[list[int]]
    weight: float
    duration: float


def _vehicle_sets(sc: ScaledProblem, k: int, v: int, p: int) -> dict[int, tuple[int, list[int]]]:
    """Per feasible set (bitmask) of vehicle k: (shortest route duration, that route)."""
    travel, excess = sc.travel, sc.excess
    # labels[(mask, last)]: list of (time, excess, route)
    labels: dict[tuple[int, int], list[tuple[int, int, list[int]]]] = {}
    for j in range(p):
        t = max(int(travel[k, 2 * v + j]), int(sc.open[j]))
        if t <= sc.close[j]:
            labels[(1 << j, j)] = [(t, int(excess[k, 2 * v + j]), [j])]
    best: dict[int, tuple[int, list[int]]] = {}
    if sc.fits(k, [], v):
        best[0] = (sc.used(k, [], v)[0], [])
    for mask in range(1, 1 << p):
        for last in range(p):
            for t, x, route in labels.get((mask, last), []):
                a = 2 * v + last
                end_t = t + int(travel[a, v + k])
                end_x = x + int(excess[a, v + k])
                ok = end_t <= sc.end_by[k] and (
                    end_t + end_x <= sc.capacity[k] if sc.by_time else end_x <= sc.capacity[k]
                )
                if ok and (mask not in best or end_t < best[mask][0]):
                    best[mask] = (end_t, route)
                for j in range(p):
                    if mask >> j & 1:
                        continue
                    nt = max(t + int(travel[a, 2 * v + j]), int(sc.open[j]))
                    if nt > sc.close[j]:
                        continue
                    nx = x + int(excess[a, 2 * v + j])
                    _add_label(labels, (mask | 1 << j, j), (nt, nx, [*route, j]))
    return best


def _add_label(labels: dict, key: tuple[int, int], label: tuple[int, int, list[int]]) -> None:
    """Insert a label unless another dominates it (earlier and with less excess)."""
    bucket = labels.setdefault(key, [])
    t, x, _ = label
    if any(bt <= t and bx <= x for bt, bx, _ in bucket):
        return
    bucket[:] = [b for b in bucket if not (t <= b[0] and x <= b[1])]
    bucket.append(label)


def solve_exact(problem: RoutingProblem) -> ExactResult:
    """The plan of maximum delivered penalty weight (then shortest summed duration)."""
    v, p = problem.num_vehicles, problem.num_patients
    if p > MAX_PATIENTS:
        raise RoutingError(f"{p} patients is too many to enumerate (at most {MAX_PATIENTS})")
    sc = ScaledProblem.of(problem)
    weight = np.asarray(problem.penalty, dtype=np.float64)
    full = (1 << p) - 1
    mask_weight = np.array([sum(weight[j] for j in range(p) if m >> j & 1) for m in range(1 << p)])
    # best[S]: (weight, -duration, routes) using the vehicles so far and patients within S
    best: dict[int, tuple[float, int, list[list[int]]]] = {s: (0.0, 0, []) for s in range(1 << p)}
    for k in range(v):
        sets = _vehicle_sets(sc, k, v, p)
        nxt: dict[int, tuple[float, int, list[list[int]]]] = {}
        for s in range(1 << p):
            cand = (best[s][0], best[s][1], [*best[s][2], []])
            sub = s
            while True:  # every subset T of S this vehicle can serve
                if sub in sets:
                    rest = best[s & ~sub]
                    dur, route = sets[sub]
                    value = (rest[0] + mask_weight[sub], rest[1] - dur, [*rest[2], route])
                    if (value[0], value[1]) > (cand[0], cand[1]):
                        cand = value
                if sub == 0:
                    break
                sub = (sub - 1) & s
            nxt[s] = cand
        best = nxt
    w, neg_dur, routes = best[full]
    return ExactResult(routes=routes, weight=float(w), duration=-neg_dur / TIME_SCALE)
