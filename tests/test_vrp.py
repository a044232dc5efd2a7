"""The routing planners: hand-built states pinning their decisions, solver settings, every
scenario, and the ordering of all policies on the baseline scenario."""

from __future__ import annotations

import numpy as np
import pytest

from ceda import EnvConfig
from ceda.config import PAPER_SCENARIOS
from ceda.env import Action, PatientStatus, VecDroneDeliveryEnv
from ceda.env.types import ACTION_DELTAS
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.planning.routing import RoutingError, RoutingProblem, SolverSettings, solve
from ceda.policies import make_policy
from ceda.policies import vrp as vrp_module
from ceda.policies.vrp import RollingHorizonVRP, wait_cell
from tests.conftest import clear_patients, place_patient, quiet_config, set_drones, set_zone


def world(num_drones: int = 1, **overrides) -> VecDroneDeliveryEnv:
    zones = ((0, 0), (9, 9))[:num_drones]
    cfg = quiet_config(num_patients=3, num_drones=num_drones, landing_zones=zones, **overrides)
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    clear_patients(env)
    return env


def place_future(env: VecDroneDeliveryEnv, j: int, x: int, y: int, spawn: int, weight: int = 1):
    """A pending roster patient that spawns at ``spawn`` (flat survival curve)."""
    s = env.state
    s.status[0, j] = PatientStatus.PENDING
    s.roster.cell[0, j] = (x, y)
    s.roster.triage[0, j] = weight
    s.roster.spawn_step[0, j] = spawn
    s.roster.decay_a[0, j] = 0.0
    s.roster.decay_b[0, j] = 50.0


def first_actions(name: str, env: VecDroneDeliveryEnv) -> tuple[RollingHorizonVRP, np.ndarray]:
    policy = make_policy(name)
    policy.reset(env)
    return policy, policy.act(env.observations, env)


def run_to_end(policy, env: VecDroneDeliveryEnv, steps: int = 1000) -> dict:
    policy.reset(env)
    obs = env.observations
    for _ in range(steps):
        res = env.step(policy.act(obs, env))
        obs = res.obs
        if res.info["episode_done"][0]:
            return res.info["metrics"][0]
    raise AssertionError("the episode did not end")


# ---------------------------------------------------------------------- hand-built states


@pytest.mark.parametrize(("heavy", "move"), [(1, Action.LEFT), (0, Action.RIGHT)])
def test_vrp_serves_the_heavier_patient_when_only_one_fits(heavy, move):
    env = world()
    place_patient(env, 0, 9, 5, weight=3 if heavy == 0 else 1, timer=6)  # 4 steps east
    place_patient(env, 1, 1, 5, weight=3 if heavy == 1 else 1, timer=6)  # 4 steps west
    set_drones(env, (5, 5))
    policy, act = first_actions("vrp", env)
    assert policy.routes() == [[heavy]]  # the other one can no longer be reached in time
    assert act[0, 0] == int(move)


def test_vrp_serves_the_earlier_deadline_first_even_over_a_heavier_patient():
    env = world()
    place_patient(env, 0, 9, 5, weight=1, timer=5)  # east, 4 steps, almost out of time
    place_patient(env, 1, 5, 9, weight=3, timer=200)  # north, 4 steps, plenty of time
    set_drones(env, (5, 5))
    policy, act = first_actions("vrp", env)
    assert policy.routes() == [[0, 1]]  # both, the deadline first
    assert act[0, 0] == int(Action.RIGHT)
    smart = make_policy("pds")  # priority first loses the urgent patient
    smart.reset(env)
    assert smart.act(env.observations, env)[0, 0] == int(Action.UP)


def test_vrp_drops_a_patient_it_cannot_reach_in_time():
    env = world()
    place_patient(env, 0, 8, 8, weight=3, timer=5)  # 16 steps away, 5 steps left
    place_patient(env, 1, 3, 3, weight=1, timer=100)
    policy, act = first_actions("vrp", env)
    assert policy.routes() == [[1]]
    assert act[0, 0] in (int(Action.UP), int(Action.RIGHT))


def test_vrp_keeps_the_way_home_within_the_battery():
    env = world()
    set_drones(env, (4, 0))
    env.state.battery[0, 0] = 3.2
    place_patient(env, 0, 9, 9, weight=3, timer=200)  # there and home would empty it
    place_patient(env, 1, 6, 0, weight=1, timer=200)  # 2 steps away, 6 back: fits
    policy, _ = first_actions("vrp", env)
    assert policy.routes() == [[1]]
    rec = run_to_end(policy, env)
    assert rec["delivered"] == 1 and rec["landed_all"] == 1.0
    assert rec["battery"][0] > 0
    assert env.state.status[0, 0] != PatientStatus.DELIVERED


@pytest.mark.parametrize("drain", [0.1, 0.0])
def test_a_route_lasts_no_longer_than_the_battery_keeps_a_drone_airborne(drain):
    # a drone drains while it waits for a patient's release too: the battery bounds the
    # route's duration as well as the energy of its moves (none where nothing drains)
    from ceda.planning.routing import TIME_SCALE
    from ceda.policies.relocation import hazard_reserve
    from ceda.policies.schedulers import MARGIN

    cfg = EnvConfig.scenario("wide_area", drain_base=drain)
    env = VecDroneDeliveryEnv(1, cfg, seed=1000, autoreset=False)
    policy = make_policy("oracle")
    policy.reset(env)
    env.state.battery[0, 0] = 10.0
    w, n = cfg.width, cfg.num_drones
    here = env.state.pos[0, :, 1] * w + env.state.pos[0, :, 0]
    zones = env.zones[:, 1] * w + env.zones[:, 0]
    steps_f, energy_f = policy._fields.get(env, 0)
    patients = policy._candidates(env, 0)
    problem = policy._problem(env, 0, steps_f, energy_f, here, zones, np.arange(n), patients)
    capacity = env.state.battery[0] - MARGIN - hazard_reserve(cfg)
    np.testing.assert_allclose(problem.capacity, capacity)
    by_horizon = cfg.horizon - 2 - 1.0 / TIME_SCALE
    life = capacity / drain if drain else np.full(n, np.inf)
    np.testing.assert_allclose(problem.end_by, np.minimum(by_horizon, life))
    assert problem.end_by[0] < problem.end_by[1] if drain else problem.end_by[0] == by_horizon


def test_vrp_does_not_read_pending_patients_but_the_oracle_does():
    moves = {}
    for name in ("vrp", "oracle"):
        for far in ((9, 0), (0, 9)):
            env = world(num_drones=2)
            place_patient(env, 0, 5, 5, weight=2, timer=200)
            place_future(env, 1, *far, spawn=60)
            policy = make_policy(name)
            policy.reset(env)
            trail = []
            for _ in range(20):
                env.step(policy.act(env.observations, env))
                trail.append(env.state.pos[0].tolist())
            moves[name, far] = trail
    assert moves["vrp", (9, 0)] == moves["vrp", (0, 9)]
    assert moves["oracle", (9, 0)] != moves["oracle", (0, 9)]


def test_oracle_waits_at_a_future_patient_and_serves_it_on_arrival():
    delivered = {}
    for name in ("vrp", "oracle"):
        env = world(horizon=120)
        place_future(env, 0, 7, 7, spawn=30, weight=2)
        rec = run_to_end(make_policy(name), env)
        assert rec["delivered"] == 1 and rec["landed_all"] == 1.0
        assert rec["invalid_landings"] == 0 and rec["obstacle_collisions"] == 0
        delivered[name] = int(env.state.delivered_step[0, 0])
    assert delivered["oracle"] <= 30 + 2  # pre-positioned: within two steps of the spawn
    assert delivered["vrp"] >= 30 + 14  # flies out only once the patient appears


def test_an_idle_drone_hovers_outside_the_hazards_at_home():
    env = world()
    for x in range(2):
        for y in range(2):
            set_zone(env, "wind", x, y)
    hazard = vrp_module._hazard_cells(env, 0)
    assert wait_cell(env, 0, 0, hazard) == 2  # (2, 0): nearest clean cell, lowest index
    policy = make_policy("vrp")
    policy.reset(env)
    cells = []
    for _ in range(12):
        env.step(policy.act(env.observations, env))
        cells.append(tuple(env.state.pos[0, 0]))
    assert not env.state.landed[0, 0]  # patients are still to come: it waits
    assert all(x >= 2 or y >= 2 for x, y in cells[3:])  # out of the wind after 3 steps


# ---------------------------------------------------------------------- the routing model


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
        lateness=np.array([1.0, 1.0]),
    )
    base.update(overrides)
    return RoutingProblem(**base)


def test_routing_serves_everyone_when_it_can():
    res = solve(line_problem())
    assert res.found and res.dropped == []
    # the far patient first: 13 steps of travel and 16 of summed lateness, against 21 + 16
    assert res.routes == [[0, 1]] and res.arrival == [[4.0, 12.0]]


def test_routing_respects_windows_battery_and_waiting():
    assert solve(line_problem(close=np.array([3.0, 50.0]))).routes == [[1]]  # too late for 0
    res = solve(line_problem(capacity=np.array([1.0]), penalty=np.array([3.0, 1.0])))
    assert res.routes == [[1]]  # x=9 and home again needs 1.3 battery units
    # a window opening at 30: waiting drains 0.1 a step, which 2.5 units cannot afford
    late = dict(open=np.array([30.0, 0.0]), close=np.array([80.0, 50.0]), drain_per_step=0.1)
    assert solve(line_problem(capacity=np.array([5.0]), **late)).arrival == [[4.0, 30.0]]
    assert solve(line_problem(capacity=np.array([2.5]), **late)).routes == [[1]]


def test_routing_vehicle_that_cannot_get_home_gets_no_route():
    res = solve(line_problem(capacity=np.array([0.2])))  # 5 steps home need 0.5
    assert res.feasible == [False] and res.routes == [[]] and res.dropped == [0, 1]


@pytest.mark.parametrize("search", ["first", "descent", "gls"])
def test_solver_settings_count_work_and_keep_time_as_a_failsafe(search):
    settings = SolverSettings(search=search, solution_limit=7, time_limit_ms=2000)
    params = settings.parameters()
    assert params.solution_limit == (1 if search == "first" else 7) == settings.solutions
    # both wall-clock limits are the failsafe (OR-Tools' 100 ms neighbourhood limit too)
    assert params.time_limit.ToMilliseconds() == params.lns_time_limit.ToMilliseconds() == 2000
    res = solve(line_problem(), settings)
    assert res.found and not res.failsafe


def test_the_work_budget_stops_the_search_and_the_failsafe_is_told_apart():
    # guided local search never stops by itself: either the budget or the clock stops it
    problem = line_problem()
    budget = solve(problem, SolverSettings(search="gls", solution_limit=3))
    assert budget.found and not budget.failsafe
    timed = solve(problem, SolverSettings(search="gls", solution_limit=10**9, time_limit_ms=5))
    assert timed.found and timed.failsafe and timed.solve_s >= 0.005
    assert SolverSettings().time_limit_ms >= 1000  # a failsafe, not a budget


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(time_limit_ms=-5),
        dict(time_limit_ms=0),
        dict(time_limit_ms=float("nan")),
        dict(solution_limit=0),
        dict(solution_limit=2.5),
        dict(search="tabu"),
        dict(replan_every=0),
        dict(safety=0.5),
        dict(margin=-1.0),
        dict(lateness=float("inf")),
    ],
)
def test_bad_planner_settings_are_refused_by_name(kwargs):
    name = next(iter(kwargs))
    with pytest.raises((CedaError, ValueError), match=name):
        make_policy("vrp", **kwargs)


def test_bad_routing_problems_are_refused():
    with pytest.raises(RoutingError, match="travel"):
        line_problem(travel=np.zeros((3, 3)))
    with pytest.raises(RoutingError, match="close"):
        line_problem(close=np.zeros(3))


def test_every_solve_is_timed_and_given_the_budget(monkeypatch):
    seen = []

    def spy(problem, settings=None):
        seen.append(settings)
        return solve(problem, settings)

    monkeypatch.setattr(vrp_module, "solve", spy)
    policy = make_policy("oracle_ortools", solution_limit=50, time_limit_ms=5000)
    records = run_episodes(policy, EnvConfig(horizon=60), episodes=1)
    steps = records[0]["steps"]  # the drones fly home from their start cells and land
    assert 50 <= steps <= 60
    stats = policy.stats()
    assert stats["solves"] == len(policy.solve_times) == len(seen) > 0
    assert all(s.parameters().solution_limit == 50 for s in seen)
    assert all(s.parameters().time_limit.ToMilliseconds() == 5000 for s in seen)
    assert all(t > 0 for t in policy.solve_times)
    assert stats["solve_ms_max"] >= stats["solve_ms_mean"] > 0
    assert stats["decisions"] == steps and stats["failed"] == stats["failsafe"] == 0


# ---------------------------------------------------------------------- whole episodes


def test_planners_are_deterministic_whatever_the_batch():
    cfg = EnvConfig(horizon=150)
    for name in ("vrp", "oracle"):
        one = run_episodes(make_policy(name), cfg, episodes=3, seed=5, num_envs=1)
        three = run_episodes(make_policy(name), cfg, episodes=3, seed=5, num_envs=3)
        assert one == three, name


@pytest.mark.parametrize("scenario", PAPER_SCENARIOS)
def test_planners_never_move_into_obstacles_or_off_the_grid(scenario):
    cfg = EnvConfig.scenario(scenario, horizon=150)
    for name in ("vrp", "oracle"):
        env = VecDroneDeliveryEnv(2, cfg, seed=[0, 1], autoreset=False)
        policy = make_policy(name)
        policy.reset(env)
        obs = env.observations
        p = cfg.view_radius
        done = np.zeros(2, dtype=bool)
        for _ in range(cfg.horizon):
            act = policy.act(obs, env)
            s = env.state
            moving = ~s.landed & (act < int(Action.LAND))
            dest = s.pos + ACTION_DELTAS[act]
            blocked = s.obstacles[np.arange(2)[:, None], dest[..., 1] + p, dest[..., 0] + p]
            assert not (moving & blocked).any(), (name, int(s.t[0]))
            res = env.step(act)
            obs = res.obs
            done |= res.info["episode_done"]
            if done.all():
                break
        for e in range(2):
            assert env.state.obstacle_collisions[e] == 0


@pytest.mark.slow
def test_policy_ordering_on_the_baseline():
    """Issue 3: smart baselines beat naive NNPW, the oracle is the practical ceiling, and
    no heuristic or planner flies into an obstacle (50 seeded episodes each). The oracle is
    an upper reference, not a bound (docs/benchmark.md): on seed 18 it plans both of the
    last patients onto one drone with four steps to spare, the drone's moves run late and
    a patient expires (η 0.997 over the 50 against 1.000 for the schedulers)."""
    cfg = EnvConfig.scenario("baseline")
    names = ("random", "naive_nnpw", "smart_edf", "smart_nnpw", "slf", "pds", "vrp", "oracle")
    records = {n: run_episodes(make_policy(n), cfg, 50, seed=0, num_envs=50) for n in names}
    eta = {n: float(np.mean([r["eta"] for r in recs])) for n, recs in records.items()}
    assert eta["smart_edf"] > eta["naive_nnpw"]
    assert eta["smart_nnpw"] > eta["naive_nnpw"]
    for n in names:
        assert eta["oracle"] >= eta[n] - 0.01, (n, eta)
        if n != "random":
            assert all(r["obstacle_collisions"] == 0 for r in records[n]), n
