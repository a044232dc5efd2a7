"""``pyvrp_msa``: the multiple scenario approach with consensus (Bent & Van Hentenryck
2004) on the ``pyvrp`` rolling-horizon planner.

At each decision point of a world (the ``pyvrp`` planner's: a spawn, delivery or expiry, a
drone turning home or landing, a hazard move, and every ``replan_every`` steps) it

1. samples ``futures`` futures of the patients still to come from the public spawn
   process (:mod:`ceda.planning.scenarios`): how many remain and when they spawn (the
   configuration's M, ``n_init`` and spawn interval), where (uniform over the cells a
   patient may spawn on, or, for the ``clusters`` layout, the empirical distribution of the
   patients seen so far, smoothed by the public cluster radius, mixed with the uniform one
   for sites not seen yet) and their triage (the configuration's triage distribution);
   only patients spawning within ``lookahead`` steps are sampled;
2. solves each future as the prize-collecting VRPTW of ``pyvrp``
   (:func:`ceda.planning.hgs.solve_hgs`), the active patients priced at their current
   weight and a sampled patient at ``discount`` × its sampled triage, its window opening
   one step after its spawn (the release time: a drone may fly there early and hover);
3. commits each drone to the consensus first decision over the futures
   (:func:`ceda.planning.scenarios.consensus`): an active patient, *wait* (its first
   client is a sampled patient) or *idle* (no client).

A drone whose consensus is *wait* flies to, and hovers near, the medoid of the sampled
patients that were its first client in the futures that voted *wait* (**decided here**: a
cell a patient may spawn on, central to where the futures put the next demand for this
drone; the clean cell nearest to it, as every planner's hover cell). An idle drone waits
near its landing zone while patients may still come, as ``pyvrp``'s. Between decision
points drones follow their decision with the ``pyvrp`` planner's machinery.

It reads the current state (active patients, drones, batteries, hazards), the cells of the
patients already seen, and the public configuration; never the roster of patients still to
come. Samples are counter-based draws keyed by the episode key, the policy's ``seed`` and
how many patients have been seen (not the step: the futures stay the same between spawns,
so drones do not dither between decision points), and each solve has a work budget
(``iterations``), so decisions are deterministic and independent of batching.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ceda.env.types import PatientStatus
from ceda.errors import CedaError
from ceda.planning.hgs import HGSSettings
from ceda.planning.routing import RoutingProblem, RoutingResult
from ceda.planning.scenarios import IDLE, WAIT, Futures, consensus, medoid, sample_futures
from ceda.planning.scenarios import spawn_steps as public_spawn_steps
from ceda.policies.base import STREAM_POLICY, check_seed, register
from ceda.policies.relocation import relocated_name
from ceda.policies.vrp import RollingHorizonVRP

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

# chosen on calibration seeds 1000-1019 (benchmarks/msa_calibration.py, docs/baselines.md)
FUTURES = 2
DISCOUNT = 0.25
ITERATIONS = 10
_OWN = ("solver", "clairvoyant", "hgs", "name", "prize")  # fixed by this planner


class ScenarioPlanner(RollingHorizonVRP):
    """``pyvrp`` with sampled futures and a consensus first decision (module docstring).

    ``futures``: K sampled futures per decision point; ``discount``: the prize of a sampled
    patient per unit of its triage weight, in [0, 1] (0: futures only break ties, 1: a
    sampled patient counts as a seen one); ``iterations``: PyVRP iterations per future
    (patience a quarter of it, the ratio of ``pyvrp``'s 200 / 50); ``lookahead``: sample
    the patients spawning within this many steps (None: 2 × T_max); ``seed``: the sample
    stream. Other keyword arguments go to :class:`RollingHorizonVRP`."""

    def __init__(
        self,
        futures: int = FUTURES,
        discount: float = DISCOUNT,
        iterations: int = ITERATIONS,
        lookahead: int | None = None,
        seed: int = 0,
        **kwargs: Any,
    ) -> None:
        for field, value in (("futures", futures), ("iterations", iterations)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise CedaError(f"{field} = {value!r} must be an integer >= 1")
        if (
            isinstance(discount, bool)
            or not isinstance(discount, (int, float))
            or not math.isfinite(discount)
            or not 0.0 <= discount <= 1.0
        ):
            raise CedaError(f"discount = {discount!r} must be a number in [0, 1]")
        if lookahead is not None and (
            isinstance(lookahead, bool) or not isinstance(lookahead, int) or lookahead < 0
        ):
            raise CedaError(f"lookahead = {lookahead!r} must be an integer >= 0 or None")
        fixed = sorted(set(kwargs) & set(_OWN))
        if fixed:
            raise CedaError(f"pyvrp_msa fixes {', '.join(fixed)}: it cannot be passed")
        hgs = HGSSettings(max_iterations=iterations, patience=max(iterations // 4, 1))
        name = relocated_name("pyvrp_msa", kwargs.get("relocate", "none"))
        super().__init__(solver="pyvrp", hgs=hgs, name=name, **kwargs)
        self.futures = futures
        self.discount = float(discount)
        self.iterations = iterations
        self.lookahead = lookahead
        self.seed = check_seed(seed)
        self._wait_at = np.zeros((0, 0), dtype=np.int64)  # per world, drone: cell or -1

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        full = worlds is None or self._wait_at.shape != (env.num_envs, env.num_drones)
        super().reset(env, worlds)
        if full:
            self._wait_at = np.full((env.num_envs, env.num_drones), -1, dtype=np.int64)
        else:
            self._wait_at[np.asarray(worlds).reshape(-1)] = -1

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "futures": self.futures,
            "discount": self.discount,
            "iterations": self.iterations,
            "lookahead": self.lookahead,
        }

    def wait_cells(self, world: int = 0) -> list[int]:
        """Per drone of a world: the cell its consensus waits at (flat), or -1."""
        return [int(c) for c in self._wait_at[world]]

    # ------------------------------------------------------------------ planning

    def sample(self, env: VecDroneDeliveryEnv, e: int) -> tuple[np.ndarray, Futures]:
        """The spawn steps of the patients still to come within the lookahead (public:
        the configuration's schedule) and K sampled futures of them."""
        s, cfg = env.state, env.cfg
        w = cfg.width
        seen = s.status[e] != PatientStatus.PENDING
        n_seen = int(seen.sum())
        spawn = public_spawn_steps(cfg.num_patients, cfg.n_init, cfg.spawn_interval)[n_seen:]
        ahead = 2 * cfg.t_max if self.lookahead is None else self.lookahead
        spawn = spawn[(spawn < cfg.horizon) & (spawn - s.t[e] <= ahead)]
        allowed = ~env.graphs[e].obstacles.reshape(-1)
        for x, y in (*cfg.zones, *cfg.starts):
            allowed[y * w + x] = False
        seen_cells = s.roster.cell[e, seen]
        seen_flat = seen_cells[:, 1] * w + seen_cells[:, 0]
        allowed[seen_flat] = False
        clusters = (
            (cfg.num_clusters, cfg.cluster_radius) if cfg.spawn_layout == "clusters" else None
        )
        futures = sample_futures(
            int(s.key[e]),
            (STREAM_POLICY, self.seed, n_seen),
            allowed,
            seen_flat,
            (self.futures, len(spawn)),
            np.asarray(cfg.triage_probs),
            w,
            clusters,
        )
        return spawn, futures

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
        s, cfg, n = env.state, env.cfg, env.num_drones
        vehicles = np.flatnonzero(~s.landed[e] & ~self._returning[e])
        patients = self._candidates(env, e)
        previous, previous_wait = self._routes[e], self._wait_at[e].copy()
        self._routes[e] = [[] for _ in range(n)]
        self._wait_at[e] = -1
        spawn, futures = self.sample(env, e)
        if vehicles.size == 0 or patients.size + spawn.size == 0:
            return
        base = self._problem(env, e, steps_f, energy_f, here, zone_cells, vehicles, patients)
        cells = s.roster.cell[e, patients]
        nodes = np.concatenate(
            [here[vehicles], zone_cells[vehicles], cells[:, 1] * cfg.width + cells[:, 0]]
        )
        # a sampled patient is servable from the step after its spawn until its timer ends
        ahead = spawn - int(s.t[e])
        windows = (ahead + 1.0, ahead + float(cfg.t_max))
        p = patients.size
        firsts, plans = [], []
        for k in range(self.futures if spawn.size else 1):  # no future: one solve is all
            problem = self._future(
                base, nodes, len(vehicles), (steps_f, energy_f), futures, k, windows
            )
            result = self._attempt(e, problem, vehicles, patients, previous)
            if result is not None:
                firsts.append([_first(route, p) for route in result.routes])
                plans.append(result.routes)
        if not plans:  # every future failed: keep the previous decisions
            self.fallbacks += 1
            self._routes[e], self._wait_at[e] = previous, previous_wait
            self.plan_times.append(time.perf_counter() - t0)
            return
        first = np.asarray(firsts, dtype=np.int64)
        decided = consensus(first)
        # a patient once per plan (the warm start of the next decision): the consensus
        # first patients, then each route's tail, first come first kept
        used = {int(x) for x in decided if x >= 0}
        for r, (d, x) in enumerate(zip(vehicles, decided)):
            voters = np.flatnonzero(first[:, r] == x)
            if x >= 0:  # the active part of the first agreeing future's route
                tail = [j for j in plans[voters[0]][r][1:] if j < p and j not in used]
                used.update(tail)
                self._routes[e][d] = [int(patients[j]) for j in (x, *tail)]
            elif x == WAIT:
                sampled = [futures.cells[k, plans[k][r][0] - p] for k in voters]
                self._wait_at[e, d] = medoid(np.asarray(sampled), cfg.width)
        self.plan_times.append(time.perf_counter() - t0)

    def _future(
        self,
        base: RoutingProblem,
        nodes: np.ndarray,
        v: int,
        fields: tuple[Any, Any],
        futures: Futures,
        k: int,
        windows: tuple[np.ndarray, np.ndarray],
    ) -> RoutingProblem:
        """The routing problem of the active patients (``base``, its node cells ``nodes``,
        ``v`` vehicles) with future k's patients appended: their ``windows`` (open, close)
        and the discounted prize of their triage."""
        cells = futures.cells[k]
        n0, f = len(nodes), len(cells)
        every = np.concatenate([nodes, cells])
        mats = []
        for field, known in zip(fields, (base.travel, base.energy)):
            m = np.zeros((n0 + f, n0 + f))
            m[:n0, :n0] = known
            m[:, n0:] = field.fields(cells)[:, every].T  # into the sampled patients
            m[n0:, v:n0] = field.fields(nodes[v:])[:, cells].T  # from them to the rest
            m[n0:, v : 2 * v] *= self.safety  # the way home, as the battery rule counts it
            mats.append(m)
        return RoutingProblem(
            travel=mats[0],
            energy=mats[1],
            capacity=base.capacity,
            end_by=base.end_by,
            open=np.concatenate([base.open, windows[0]]),
            close=np.concatenate([base.close, windows[1]]),
            penalty=np.concatenate([base.penalty, self.discount * futures.triage[k]]),
            lateness=np.concatenate([base.lateness, np.zeros(f)]),
            drain_per_step=base.drain_per_step,
        )

    def _attempt(
        self,
        e: int,
        problem: RoutingProblem,
        vehicles: np.ndarray,
        patients: np.ndarray,
        previous: list[list[int]],
    ) -> RoutingResult | None:
        """One future's solve, warm-started from the previous routes, counted as
        ``pyvrp``'s solves are; None when it failed or the failsafe fired before a plan."""
        try:
            result = self._solve(problem, vehicles, patients, previous)
        except Exception:  # a solver bug must not end an evaluation: drop this future
            self.failed += 1
            return None
        if result.solve_s > 0:
            self.solve_times.append(result.solve_s)
            self._episode_solves[e] += 1
        self._episode_failsafe[e] += result.failsafe
        if not result.found:
            if result.failsafe:
                self.timeouts += 1
            else:
                self.failed += 1
            return None
        self.limit_hits += result.failsafe
        return result

    # ------------------------------------------------------------------ execution

    def _wait_anchor(self, e: int, d: int) -> int:
        """A *wait* drone hovers near its consensus cell (``pyvrp``'s execution otherwise;
        an idle one, with no consensus cell, follows ``relocate`` when one is given)."""
        return int(self._wait_at[e, d])


def _first(route: list[int], p: int) -> int:
    """A route's first decision: its first patient when active (index < p), else
    :data:`WAIT` (a sampled patient) or :data:`IDLE` (no patient)."""
    if not route:
        return IDLE
    return route[0] if route[0] < p else WAIT


@register("pyvrp_msa", reads="spawn")
def _pyvrp_msa(**kwargs: Any) -> ScenarioPlanner:
    return ScenarioPlanner(**kwargs)
