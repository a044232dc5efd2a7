"""``pyvrp_msa``, the sample-scenario planner (issue 25, item 2): deterministic and
batch-independent, blind to the roster of patients still to come, the consensus on
hand-made cases, its parameters refused by name, and whole episodes on the hard suite."""

from __future__ import annotations

import numpy as np
import pytest

from ceda import EnvConfig
from ceda.env import PatientStatus, VecDroneDeliveryEnv
from ceda.env.generator import draw_roster
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.planning.routing import RoutingResult
from ceda.planning.scenarios import IDLE, WAIT, consensus, medoid, sample_futures, spawn_steps
from ceda.policies import make_policy
from ceda.policies.msa import ScenarioPlanner
from tests.conftest import clear_patients, place_patient, quiet_config, set_drones

# calibration seeds: never the evaluation seeds 0-99
SEED = 1000


def short(scenario: str, horizon: int = 150) -> EnvConfig:
    return EnvConfig.scenario(scenario, horizon=horizon)


# ---------------------------------------------------------------------- the consensus


def test_consensus_takes_the_most_frequent_first_decision():
    # drone 0: patient 0 in three futures of four; drone 1: waiting in three
    first = np.array([[0, WAIT], [0, WAIT], [1, 1], [0, WAIT]])
    assert consensus(first).tolist() == [0, WAIT]
    # drone 1 also wants patient 0 most, but drone 0 holds it with more votes: drone 1
    # takes its next choice, a patient before waiting on a tie
    first = np.array([[0, 0], [0, 0], [0, 1], [1, WAIT]])
    assert consensus(first).tolist() == [0, 1]
    # a drone whose only choice went to another idles
    first = np.array([[0, 0], [0, 0], [0, IDLE]])
    assert consensus(first).tolist() == [0, IDLE]
    # idling wins when it is what most futures do
    assert consensus(np.array([[IDLE], [IDLE], [2]])).tolist() == [IDLE]


def test_medoid_is_the_most_central_sampled_cell():
    w = 10
    cells = np.array([0 * w + 0, 5 * w + 5, 6 * w + 5, 5 * w + 6])
    assert medoid(cells, w) == 5 * w + 5


def canned(routes: list[list[list[int]]]):
    """A stand-in for the planner's solve that returns the given routes, one future each."""
    calls = iter(routes)

    def solve(problem, vehicles, patients, previous):
        r = next(calls)
        v = len(vehicles)
        return RoutingResult(r, [[] for _ in r], [], [True] * v, True, 1e-4)

    return solve


def one_drone_world() -> VecDroneDeliveryEnv:
    cfg = quiet_config(
        num_drones=1, landing_zones=((0, 0),), num_patients=3, n_init=1, spawn_interval=20
    )
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    clear_patients(env)
    place_patient(env, 0, 9, 0)
    set_drones(env, (0, 0))
    return env


@pytest.mark.parametrize(
    ("routes", "waits"),
    [
        ([[[1]], [[1, 0]], [[0]]], True),  # a sampled patient first in two futures of three
        ([[[0]], [[0, 1]], [[1]]], False),  # the active patient first in two of three
    ],
)
def test_the_policy_commits_to_the_consensus(monkeypatch, routes, waits):
    env = one_drone_world()
    policy = ScenarioPlanner(futures=3)
    policy.reset(env)
    monkeypatch.setattr(policy, "_solve", canned(routes))
    policy.act(env.observations, env)
    spawn, futures = policy.sample(env, 0)
    assert spawn.tolist() == [20, 40]  # the public schedule, within 2 x T_max
    if waits:
        # the medoid of the two sampled first patients (a tie: the first of them)
        assert policy.wait_cells(0) == [int(futures.cells[0, 0])]
        assert policy.routes(0) == [[]]
    else:
        assert policy.wait_cells(0) == [-1]
        assert policy.routes(0) == [[0]]


# ---------------------------------------------------------------------- sampling


def test_the_public_spawn_schedule_is_the_generators():
    for name in ("golden_hour", "surge", "incident_clusters", "sparse_patients"):
        cfg = EnvConfig.scenario(name)
        env = VecDroneDeliveryEnv(1, cfg, seed=SEED, autoreset=False)
        roster = draw_roster(cfg, env.graphs[0].obstacles, np.random.default_rng(0))
        expected = spawn_steps(cfg.num_patients, cfg.n_init, cfg.spawn_interval)
        assert roster["spawn_step"].tolist() == expected.tolist(), name


def test_samples_are_deterministic_and_follow_the_layout():
    w, h = 20, 20
    allowed = np.ones(h * w, dtype=bool)
    allowed[:w] = False  # the bottom row is taken
    args = (allowed, np.zeros(0, np.int64), (6, 50), np.array([0.2, 0.3, 0.5]), w)
    a = sample_futures(7, (1, 2), *args)
    b = sample_futures(7, (1, 2), *args)
    c = sample_futures(7, (1, 3), *args)
    assert (a.cells == b.cells).all() and (a.triage == b.triage).all()
    assert not (a.cells == c.cells).all()
    assert allowed[a.cells].all() and set(np.unique(a.triage)) <= {1, 2, 3}
    # clusters, every site seen (three groups of two seen patients): all samples lie within
    # the cluster radius of a seen patient
    seen = np.array([2 * w + 2, 3 * w + 3, 2 * w + 16, 3 * w + 15, 16 * w + 9, 17 * w + 9])
    near = sample_futures(7, (1, 2), allowed, seen, (6, 50), np.ones(3) / 3, w, (3, 2))
    ys, xs = np.divmod(near.cells, w)
    sy, sx = np.divmod(seen, w)
    cheb = np.maximum(abs(ys[..., None] - sy), abs(xs[..., None] - sx)).min(axis=-1)
    assert (cheb <= 2).all()


# ---------------------------------------------------------------------- the policy


@pytest.mark.parametrize(
    "kwargs",
    [
        {"futures": 0},
        {"futures": 2.5},
        {"discount": 1.5},
        {"discount": float("nan")},
        {"discount": True},
        {"iterations": 0},
        {"lookahead": -1},
        {"seed": -1},
        {"solver": "ortools"},
        {"hgs": None},
    ],
)
def test_bad_parameters_are_refused_by_name(kwargs):
    (name,) = kwargs
    with pytest.raises(CedaError, match=name):
        make_policy("pyvrp_msa", **kwargs)


def test_records_are_deterministic_and_independent_of_the_batch():
    cfg = short("golden_hour")
    runs = [
        run_episodes(make_policy("pyvrp_msa"), cfg, 4, seed=SEED, num_envs=b) for b in (4, 4, 1)
    ]
    assert runs[0] == runs[1] == runs[2]
    assert all(r["planner_solves"] > 0 and r["planner_failsafe"] == 0 for r in runs[0])


def _moved_roster(env: VecDroneDeliveryEnv) -> None:
    """Move every pending patient of world 0 to another free cell (and change its triage)."""
    s, w = env.state, env.cfg.width
    pending = np.flatnonzero(s.status[0] == PatientStatus.PENDING)
    taken = set((s.roster.cell[0, :, 1] * w + s.roster.cell[0, :, 0]).tolist())
    taken |= {y * w + x for x, y in (*env.cfg.zones, *env.cfg.starts)}
    free = [c for c in np.flatnonzero(~env.graphs[0].obstacles.reshape(-1)) if c not in taken]
    picks = np.random.default_rng(1).choice(free, size=len(pending), replace=False)
    s.roster.cell[0, pending] = np.stack([picks % w, picks // w], axis=-1)
    s.roster.triage[0, pending] = 4 - s.roster.triage[0, pending]


@pytest.mark.parametrize("scenario", ["golden_hour", "incident_clusters"])
def test_decisions_do_not_read_the_patients_still_to_come(scenario):
    cfg = short(scenario)
    first_spawn = int(spawn_steps(cfg.num_patients, cfg.n_init, cfg.spawn_interval)[cfg.n_init])
    for name, blind in (("pyvrp_msa", True), ("oracle", False)):
        worlds = [VecDroneDeliveryEnv(1, cfg, seed=SEED, autoreset=False) for _ in range(2)]
        _moved_roster(worlds[1])
        assert not (worlds[0].state.roster.cell == worlds[1].state.roster.cell).all()
        policies = [make_policy(name) for _ in worlds]
        for p, env in zip(policies, worlds):
            p.reset(env)
        same = True
        for _ in range(first_spawn):
            acts = [p.act(env.observations, env) for p, env in zip(policies, worlds)]
            same &= bool((acts[0] == acts[1]).all())
            for env, a in zip(worlds, acts):
                env.step(a)
        # the oracle, which reads the roster, tells the two apart: the test can see a leak
        assert same == blind, name


def test_no_collisions_and_complete_episodes_on_the_hard_suite():
    for name in ("incident_clusters", "wide_area"):
        cfg = EnvConfig.scenario(name)
        records = run_episodes(make_policy("pyvrp_msa"), cfg, 2, seed=SEED, num_envs=2)
        for r in records:
            assert r["drone_collisions"] == 0 and r["obstacle_collisions"] == 0, name
            assert r["invalid_landings"] == 0 and r["planner_failsafe"] == 0, name
            assert r["landed_all"] == 1.0 and r["delivered"] > 0, name
