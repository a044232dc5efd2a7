"""The PyVRP planner, the rebuilt oracle and the exact enumeration (issue 15): hand-made
instances with known best plans, agreement with exhaustive search, the fallback when a
solve fails or times out, and determinism."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ceda import EnvConfig
from ceda.env import Action, PatientStatus, VecDroneDeliveryEnv
from ceda.experiments.evaluate import run_episodes
from ceda.planning import hgs as hgs_module
from ceda.planning.hgs import HGSSettings, ScaledProblem, solve_hgs
from ceda.planning.routing import RoutingError, RoutingProblem
from ceda.policies import make_policy
from ceda.policies import vrp as vrp_module
from ceda.policies.exact import solve_exact
from ceda.policies.vrp import expiry_weight
from tests.conftest import clear_patients, place_patient, quiet_config, set_drones


def world(num_drones: int = 1, **overrides) -> VecDroneDeliveryEnv:
    zones = ((0, 0), (9, 9))[:num_drones]
    cfg = quiet_config(num_patients=3, num_drones=num_drones, landing_zones=zones, **overrides)
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    clear_patients(env)
    return env


def line_problem(**overrides) -> RoutingProblem:
    """One vehicle on a line: start x=5, end x=0, patients at x=9 and x=1."""
    xs = np.array([5, 0, 9, 1], dtype=float)
    d = np.abs(xs[:, None] - xs[None, :])
    base = dict(
        travel=d,
        energy=d * 0.1,
        capacity=np.array([100.0]),
        end_by=np.array([100.0]),
        open=np.zeros(2),
        close=np.array([50.0, 50.0]),
        penalty=np.array([1.0, 1.0]),
        lateness=np.zeros(2),
        drain_per_step=0.1,
    )
    base.update(overrides)
    return RoutingProblem(**base)


def random_problem(rng: np.random.Generator, v: int, p: int) -> RoutingProblem:
    """Manhattan points, noisy travel, windows some of which open later, tight battery."""
    n = 2 * v + p
    pts = rng.integers(0, 30, size=(n, 2))
    d = np.abs(pts[:, None, :] - pts[None, :, :]).sum(-1).astype(float)
    travel = d * rng.uniform(1.0, 1.3, size=d.shape)
    energy = travel * 0.1 + rng.uniform(0, 0.5, size=d.shape) * (d > 0)
    open_ = np.where(rng.random(p) < 0.4, rng.integers(0, 40, p), 0).astype(float)
    return RoutingProblem(
        travel=travel,
        energy=energy,
        capacity=np.full(v, rng.uniform(5, 15)),
        end_by=np.full(v, 150.0),
        open=open_,
        close=open_ + rng.integers(10, 60, p),
        penalty=rng.integers(1, 4, p).astype(float),
        lateness=np.zeros(p),
        drain_per_step=0.1,
    )


def served_weight(problem: RoutingProblem, routes: list[list[int]]) -> float:
    return float(sum(problem.penalty[j] for r in routes for j in r))


# ---------------------------------------------------------------------- the solvers


def test_known_best_plan_on_a_line():
    # x=1 closes at 6: only "x=1 first, then x=9" serves both (the other order is late)
    problem = line_problem(close=np.array([50.0, 6.0]), penalty=np.array([1.0, 3.0]))
    res = solve_hgs(problem)
    assert res.found and res.status == "ok" and res.routes == [[1, 0]] and res.dropped == []
    assert res.arrival == [[4.0, 12.0]]
    exact = solve_exact(problem)
    assert exact.routes == [[1, 0]] and exact.weight == 4.0


def test_battery_and_waiting_are_kept():
    # a window opening at 30: waiting drains 0.1 a step; 2.5 units cannot afford it
    late = dict(open=np.array([30.0, 0.0]), close=np.array([80.0, 50.0]))
    assert solve_hgs(line_problem(capacity=np.array([5.0]), **late)).arrival == [[4.0, 30.0]]
    assert solve_hgs(line_problem(capacity=np.array([2.5]), **late)).routes == [[1]]
    assert solve_exact(line_problem(capacity=np.array([2.5]), **late)).routes == [[1]]
    # the way home (0.9 from x=9 and back at least 1.3 in all) does not fit 1.0
    res = solve_hgs(line_problem(capacity=np.array([1.0]), penalty=np.array([3.0, 1.0])))
    assert res.routes == [[1]]


def test_a_vehicle_that_cannot_get_home_gets_no_route():
    res = solve_hgs(line_problem(capacity=np.array([0.2])))
    assert res.feasible == [False] and res.routes == [[]] and res.dropped == [0, 1]


def brute_force(problem: RoutingProblem) -> float:
    """Best served weight of one vehicle over every ordered subset (scaled units)."""
    sc = ScaledProblem.of(problem)
    best = 0.0
    p = problem.num_patients
    for r in range(1, p + 1):
        for order in itertools.permutations(range(p), r):
            t, at, ok = 0, 0, True
            for j in order:
                t = max(t + int(sc.travel[at, 2 + j]), int(sc.open[j]))
                ok &= t <= sc.close[j]
                at = 2 + j
            if ok and sc.fits(0, list(order), 1):
                best = max(best, served_weight(problem, [list(order)]))
    return best


def test_exact_enumeration_matches_brute_force_and_bounds_both_solvers():
    from ceda.planning.routing import solve

    rng = np.random.default_rng(11)
    gaps = []
    for i in range(12):
        v = 1 + i % 2
        problem = random_problem(rng, v, 5)
        exact = solve_exact(problem)
        assert exact.weight == served_weight(problem, exact.routes)
        if v == 1:
            assert exact.weight == brute_force(problem)
        sc = ScaledProblem.of(problem)
        assert all(sc.fits(k, r, v) for k, r in enumerate(exact.routes))
        for res in (solve_hgs(problem), solve(problem)):
            assert served_weight(problem, res.routes) <= exact.weight
            assert all(sc.fits(k, r, v) for k, r in enumerate(res.routes) if r)
        gaps.append(exact.weight - served_weight(problem, solve_hgs(problem).routes))
    assert np.mean(gaps) <= 0.25  # PyVRP is near-exact here (measured in benchmarks/)


def test_exact_refuses_large_problems():
    rng = np.random.default_rng(0)
    with pytest.raises(RoutingError, match="too many to enumerate"):
        solve_exact(random_problem(rng, 1, 13))


@pytest.mark.parametrize(
    "kwargs", [dict(max_iterations=-1), dict(time_limit_ms=0), dict(penalty=0.0), dict(seed=1.5)]
)
def test_bad_pyvrp_settings_are_refused_by_name(kwargs):
    with pytest.raises(RoutingError, match=next(iter(kwargs))):
        HGSSettings(**kwargs)


def test_a_solve_past_the_failsafe_is_reported_as_a_timeout():
    res = solve_hgs(line_problem(), HGSSettings(time_limit_ms=1e-6))
    assert not res.found and res.status == "timeout" and res.routes == [[]] and res.failsafe
    assert not solve_hgs(line_problem()).failsafe
    assert HGSSettings().time_limit_ms >= 1000  # a failsafe, not a budget


# ---------------------------------------------------------------------- the policies


@pytest.mark.parametrize(("heavy", "move"), [(1, Action.LEFT), (0, Action.RIGHT)])
def test_pyvrp_serves_the_heavier_patient_when_only_one_fits(heavy, move):
    env = world()
    place_patient(env, 0, 9, 5, weight=3 if heavy == 0 else 1, timer=6)  # 4 steps east
    place_patient(env, 1, 1, 5, weight=3 if heavy == 1 else 1, timer=6)  # 4 steps west
    set_drones(env, (5, 5))
    policy = make_policy("pyvrp")
    policy.reset(env)
    act = policy.act(env.observations, env)
    assert policy.routes() == [[heavy]]
    assert act[0, 0] == int(move)


def test_the_oracle_prices_a_patient_by_the_weight_it_will_reach():
    """Only one of two patients fits: one is Urgent now and stays so, the other Stable
    now but it decays to Critical before its timer runs out. ``pyvrp`` serves the
    heavier-now one; the oracle, reading survival parameters, the one η would lose more."""
    choice = {}
    for name in ("pyvrp", "oracle"):
        env = world(t_max=6)
        place_patient(env, 0, 9, 5, weight=2, timer=6)  # flat curve: weight 2 at expiry
        place_patient(env, 1, 1, 5, weight=1, timer=6)
        s = env.state
        s.roster.decay_a[0, 1], s.roster.decay_b[0, 1] = 2.0, 1.0  # S(5) ~ 1e-4: weight 3
        s.roster.theta_serious[0, :], s.roster.theta_critical[0, :] = 0.5, 0.2
        set_drones(env, (5, 5))
        assert list(expiry_weight(env, 0, np.array([0, 1]))) == [2.0, 3.0]
        policy = make_policy(name)
        policy.reset(env)
        policy.act(env.observations, env)
        choice[name] = policy.routes()
    assert choice == {"pyvrp": [[0]], "oracle": [[1]]}


def place_future(env: VecDroneDeliveryEnv, j: int, x: int, y: int, spawn: int, weight: int = 1):
    s = env.state
    s.status[0, j] = PatientStatus.PENDING
    s.roster.cell[0, j] = (x, y)
    s.roster.triage[0, j] = weight
    s.roster.spawn_step[0, j] = spawn
    s.roster.decay_a[0, j] = 0.0
    s.roster.decay_b[0, j] = 50.0


def test_the_oracle_is_waiting_where_a_patient_it_cannot_otherwise_reach_appears():
    """A patient 18 steps from home appears at step 30 with a 10-step timer: no online
    planner can reach it after it appears; the oracle is there when it does."""
    delivered = {}
    for name in ("vrp", "pyvrp", "oracle"):
        env = world(horizon=120, t_max=10)
        place_future(env, 0, 9, 9, spawn=30, weight=3)
        policy = make_policy(name)
        policy.reset(env)
        obs = env.observations
        for _ in range(120):
            res = env.step(policy.act(obs, env))
            obs = res.obs
            if res.info["episode_done"][0]:
                break
        delivered[name] = int(env.state.status[0, 0]) == PatientStatus.DELIVERED
        assert res.info["metrics"][0]["landed_all"] == 1.0
    assert delivered == {"vrp": False, "pyvrp": False, "oracle": True}


def _planned(env: VecDroneDeliveryEnv, **kwargs):
    place_patient(env, 0, 9, 5, weight=2, timer=100)
    place_patient(env, 1, 5, 9, weight=1, timer=100)
    set_drones(env, (5, 5))
    policy = make_policy("pyvrp", **kwargs)
    policy.reset(env)
    policy.act(env.observations, env)
    return policy


def test_a_timed_out_solve_keeps_the_previous_plan_and_is_counted():
    env = world()
    policy = _planned(env)
    plan = policy.routes()
    assert sorted(plan[0]) == [0, 1]
    policy.hgs = HGSSettings(time_limit_ms=1e-6)  # every solve from now on times out
    place_patient(env, 2, 1, 1, weight=3, timer=100)  # an event: a re-plan is due
    act = policy.act(env.observations, env)
    assert policy.routes() == plan  # the old plan, still flown
    first = plan[0][0]
    want = Action.RIGHT if first == 0 else Action.UP
    assert act[0, 0] == int(want)
    stats = policy.stats()
    assert (stats["timeouts"], stats["fallbacks"], stats["failed"]) == (1, 1, 0)
    assert stats["failsafe"] == 1 and policy.episode_stats(0)["planner_failsafe"] == 1


def test_a_failing_solver_keeps_the_previous_plan_and_is_counted(monkeypatch):
    env = world()
    policy = _planned(env)
    plan = policy.routes()

    def broken(*args, **kwargs):
        raise RuntimeError("solver bug")

    monkeypatch.setattr(vrp_module, "solve_hgs", broken)
    place_patient(env, 2, 1, 1, weight=3, timer=100)
    policy.act(env.observations, env)  # no exception escapes
    assert policy.routes() == plan
    assert policy.stats()["failed"] == 1 and policy.stats()["fallbacks"] == 1


def test_solve_times_are_recorded_with_their_percentiles():
    env = world(horizon=60)
    place_patient(env, 0, 9, 5, weight=2, timer=50)
    policy = make_policy("pyvrp")
    records = run_episodes(policy, env.cfg, episodes=1)
    stats = policy.stats()
    assert stats["solver"] == "pyvrp" and stats["solves"] == len(policy.solve_times)
    assert records[0]["steps"] <= 60
    if stats["solves"]:
        assert stats["solve_ms_max"] >= stats["solve_ms_p95"] >= 0


def test_pyvrp_and_the_oracle_are_deterministic_whatever_the_batch():
    cfg = EnvConfig.scenario("golden_hour", horizon=120)
    for name in ("pyvrp", "oracle"):
        one = run_episodes(make_policy(name), cfg, episodes=2, seed=3, num_envs=1)
        two = run_episodes(make_policy(name), cfg, episodes=2, seed=3, num_envs=2)
        assert one == two, name


def test_unknown_solver_or_prize_is_refused():
    from ceda.errors import CedaError
    from ceda.policies.vrp import RollingHorizonVRP

    with pytest.raises(CedaError, match="solver = 'gurobi' is unknown"):
        RollingHorizonVRP(solver="gurobi")
    with pytest.raises(CedaError, match="prize = 'max' is unknown"):
        RollingHorizonVRP(prize="max")


def test_hgs_module_states_its_pin():
    # the planners' results are pinned to this PyVRP release (pyproject.toml)
    from importlib.metadata import version

    assert version("pyvrp") == "0.14.1"
    assert hgs_module.PRIZE_UNIT >= 10**5


def test_the_episode_optimum_is_reached_by_its_plan_and_bounds_the_oracle():
    """In a deterministic world the enumeration's best η is flown exactly by a scripted
    follower (so its timing is the world's), and no policy exceeds it."""
    from ceda.policies.exact import PlanFollower, deterministic, episode_optimum

    cfg = EnvConfig(
        width=12,
        height=12,
        num_obstacles=8,
        num_drones=1,
        num_patients=5,
        n_init=2,
        spawn_interval=10,
        t_max=12,
        horizon=80,
        num_wind_zones=0,
        num_signal_zones=0,
        decay_rate_scale=0.0,
    )
    assert deterministic(cfg) and not deterministic(EnvConfig())
    for seed in range(3):
        env = VecDroneDeliveryEnv(1, cfg, seed=[seed], autoreset=False)
        best, plan = episode_optimum(env)
        assert 0.0 < best <= 1.0
        follow = run_episodes(PlanFollower({0: plan.routes}), cfg, 1, seed=seed, num_envs=1)
        assert follow[0]["eta"] == pytest.approx(best)
        for name in ("oracle", "pyvrp", "smart_edf"):
            assert run_episodes(make_policy(name), cfg, 1, seed=seed)[0]["eta"] <= best + 1e-9


def test_slack_prefers_the_plan_with_time_to_spare():
    """One drone at x=5, patients at x=7 (A) and x=0 (B, closing at step 10), home x=0.
    A then B is shorter (B at step 9, 1 to spare); B then A arrives everywhere with at
    least 5 to spare. ``slack=2`` must choose the second, no slack the first."""
    xs = np.array([5, 0, 7, 0], dtype=float)
    d = np.abs(xs[:, None] - xs[None, :])
    problem = line_problem(
        travel=d, energy=d * 0.1, close=np.array([20.0, 10.0]), penalty=np.array([1.0, 1.0])
    )
    assert solve_hgs(problem).routes == [[0, 1]]
    res = solve_hgs(problem, HGSSettings(slack=2.0))
    assert res.routes == [[1, 0]] and res.arrival == [[5.0, 12.0]]
    with pytest.raises(RoutingError, match="slack"):
        HGSSettings(slack=-1.0)
