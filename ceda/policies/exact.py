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

:func:`episode_optimum` applies it to a whole episode of a deterministic world (no hazard,
no decay) with the roster known: the best η any policy can reach there, the yardstick of
the oracle's measured optimality gap (``benchmarks/oracle_gap.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ceda.planning.grid import UNREACHABLE
from ceda.planning.hgs import ScaledProblem
from ceda.planning.routing import TIME_SCALE, RoutingError, RoutingProblem

if TYPE_CHECKING:
    from ceda.config import EnvConfig
    from ceda.env.core import VecDroneDeliveryEnv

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


# --------------------------------------------------------------------------- episodes


def deterministic(cfg: EnvConfig) -> bool:
    """Whether episodes of ``cfg`` are deterministic given their roster and flat in
    weight, so that :func:`episode_optimum` is the true best η: no hazard zone (no move
    failure) and no decay (``decay_rate_scale = 0``: every weight stays its triage, as
    every survival stays above 1/(1+e^-b) > θ_serious for the published ranges)."""
    flat = cfg.decay_rate_scale == 0 and min(r[0] for r in cfg.decay_b) >= 1.0
    flat &= cfg.theta_serious[1] < 1.0 / (1.0 + math.exp(-min(r[0] for r in cfg.decay_b)))
    return cfg.num_wind_zones == 0 and cfg.num_signal_zones == 0 and flat


def episode_problem(env: VecDroneDeliveryEnv, e: int = 0) -> RoutingProblem:
    """World e at its start as one routing problem over its whole roster, in the world's
    own timing: each drone starts on its cell, moves one cell a step along shortest paths
    and may wait anywhere (an invalid LAND stays put); a patient spawning at ``s`` can be
    served on steps ``s + 1 .. s + T_max`` (those active at t = 0: ``1 .. T_max``), never
    after the horizon; drones need not fly home (η does not ask it), and the battery
    (``battery / drain_base`` airborne steps) binds only if shorter than the horizon.
    Drone-drone collisions are ignored: a relaxation, so the value bounds every policy."""
    s, cfg = env.state, env.cfg
    if not deterministic(cfg):
        raise RoutingError("episode_problem needs a deterministic world (see deterministic())")
    w, n, m = cfg.width, env.num_drones, env.num_patients
    cells = s.roster.cell[e]
    pcells = cells[:, 1] * w + cells[:, 0]
    here = s.pos[e, :, 1] * w + s.pos[e, :, 0]
    nodes = np.concatenate([here, here, pcells])  # the end nodes are free (travel 0)
    fields = env.graphs[e].distance_fields(pcells)  # [M, cells]
    travel = np.zeros((2 * n + m, 2 * n + m))
    travel[:, 2 * n :] = fields[:, nodes].T.astype(np.float64)
    travel[travel >= UNREACHABLE] = np.inf
    spawn = s.roster.spawn_step[e].astype(np.float64)
    active = spawn <= 0
    open_ = np.where(active, 0.0, spawn + 1)
    close = np.minimum(np.where(active, s.timer[e], spawn + cfg.t_max), cfg.horizon)
    steps = float(np.floor(s.battery[e].min() / cfg.drain_base)) if cfg.drain_base else np.inf
    return RoutingProblem(
        travel=travel,
        energy=np.zeros_like(travel),
        capacity=np.full(n, 1.0),
        end_by=np.full(n, min(float(cfg.horizon), steps - 1)),
        open=open_,
        close=close.astype(np.float64),
        penalty=s.roster.triage[e].astype(np.float64),
        lateness=np.zeros(m),
    )


def episode_optimum(env: VecDroneDeliveryEnv, e: int = 0) -> tuple[float, ExactResult]:
    """The best η any policy can reach in deterministic world e (just reset), and the
    plan that reaches it (per drone, roster indices in order)."""
    problem = episode_problem(env, e)
    best = solve_exact(problem)
    return best.weight / float(problem.penalty.sum()), best


class PlanFollower:
    """Flies fixed plans (per world, per drone, roster indices in order): along shortest
    paths to the next patient, waiting on its cell (an invalid LAND) until it appears, on
    to the next once it is served or gone; home to land when the plan is done. What checks
    that :func:`episode_optimum`'s timing is the world's (drones may still collide, which
    the optimum ignores)."""

    name = "plan"

    def __init__(self, plans: dict[int, list[list[int]]]) -> None:
        self.plans = {w: [list(r) for r in p] for w, p in plans.items()}

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        pass

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        from ceda.env.types import Action, PatientStatus

        s, w = env.state, env.cfg.width
        act = np.full((env.num_envs, env.num_drones), int(Action.LAND), dtype=np.int64)
        for e, plan in self.plans.items():
            for d, route in enumerate(plan):
                while route and s.status[e, route[0]] > PatientStatus.ACTIVE:
                    route.pop(0)  # served or expired: the next one
                # the next patient, or (plan done) home to land, out of the others' way
                x, y = s.roster.cell[e, route[0]] if route else env.zones[d]
                here = s.pos[e, d, 1] * w + s.pos[e, d, 0]
                move = env.graphs[e].first_moves(np.array([here]), np.array([y * w + x]))[0]
                if move >= 0:
                    act[e, d] = int(move)
        return act
