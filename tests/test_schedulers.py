"""Hand-built states pinning the scheduling baselines' decisions."""

from __future__ import annotations

import numpy as np
import pytest

from ceda import EnvConfig
from ceda.config import PAPER_SCENARIOS
from ceda.env import Action, VecDroneDeliveryEnv
from ceda.experiments.evaluate import run_episodes
from ceda.policies import available, make_policy
from ceda.policies.schedulers import greedy_claims, priority
from tests.conftest import clear_patients, place_patient, quiet_config, set_drones


def world(**overrides) -> VecDroneDeliveryEnv:
    env = VecDroneDeliveryEnv(1, quiet_config(num_patients=3, **overrides), seed=0, autoreset=False)
    clear_patients(env)
    return env


def test_greedy_claims_are_exclusive():
    key = np.array([[1.0, 2.0, 3.0], [0.5, 9.0, 9.0], [np.inf, np.inf, np.inf]])
    claims = greedy_claims(key)
    assert claims.tolist() == [1, 0, -1]


def test_edf_key_prefers_earliest_deadline_then_nearest_drone():
    cost = np.array([[5.0, 1.0], [2.0, 8.0]])
    key = priority("edf", cost, timer=np.array([30, 100]), weight=np.array([1, 3]))
    assert greedy_claims(key).tolist() == [1, 0]  # patient 0 (deadline 30) to drone 1 (nearer)
    key = priority("pds", cost, timer=np.array([30, 100]), weight=np.array([1, 3]))
    assert greedy_claims(key).tolist() == [1, 0]  # weight 3 first: patient 1 to drone 0


@pytest.mark.parametrize("name", ["smart_edf", "smart_nnpw", "slf", "pds"])
def test_two_drones_never_chase_one_patient(name):
    env = world()
    place_patient(env, 0, 5, 5, weight=3, timer=200)
    place_patient(env, 1, 8, 2, weight=1, timer=150)
    set_drones(env, (4, 4), (6, 6))
    policy = make_policy(name)
    policy.reset(env)
    policy.act(env.observations, env)
    claims = policy._claims[0]
    assert sorted(claims.tolist()) == [0, 1]


def test_edf_goes_for_the_earliest_deadline():
    env = world(num_drones=1, landing_zones=((0, 0),))
    place_patient(env, 0, 9, 5, weight=1, timer=40)  # east, urgent deadline
    place_patient(env, 1, 5, 9, weight=3, timer=200)  # north
    set_drones(env, (5, 5))
    edf = make_policy("smart_edf")
    edf.reset(env)
    assert edf.act(env.observations, env)[0, 0] == int(Action.RIGHT)
    pds = make_policy("pds")
    pds.reset(env)
    assert pds.act(env.observations, env)[0, 0] == int(Action.UP)  # priority first


def test_battery_rule_returns_in_time_on_a_long_trip():
    cfg = EnvConfig(num_drones=1, landing_zones=((2, 2),), initial_battery=0.12)
    env = VecDroneDeliveryEnv(1, cfg, seed=3, autoreset=False)
    policy = make_policy("smart_edf")
    policy.reset(env)
    obs = env.observations
    for _ in range(cfg.horizon):
        res = env.step(policy.act(obs, env))
        obs = res.obs
        if res.info["episode_done"][0]:
            break
    rec = res.info["metrics"][0]
    assert rec["landed_all"] == 1.0 and rec["battery"][0] > 0


@pytest.mark.parametrize("scenario", PAPER_SCENARIOS)
def test_every_policy_runs_every_scenario_without_blocked_moves(scenario):
    cfg = EnvConfig.scenario(scenario, horizon=120)
    for name in available():
        records = run_episodes(make_policy(name), cfg, episodes=2, seed=0, num_envs=2)
        assert len(records) == 2
        if name != "random":
            assert all(r["obstacle_collisions"] == 0 for r in records), name
