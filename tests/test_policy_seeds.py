"""Policies that draw give the same episode record for the same episode seed, whatever the
batch: how many worlds play side by side, where in the batch an episode lands, how many
workers the evaluation harness runs and how it cuts the episodes into jobs."""

from __future__ import annotations

import numpy as np
import pytest

from ceda import EnvConfig, VecDroneDeliveryEnv
from ceda.errors import CedaError
from ceda.experiments.backends import make_backend
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.suite import SuiteRun, run_suite
from ceda.policies import make_policy
from ceda.policies.base import episode_uniform

DRAWING = ("random", "random_targets")
SCENARIO = "golden_hour"  # random_targets re-decides often there: many draws per episode
HORIZON = 120  # short episodes: random ones otherwise run to the horizon


def config() -> EnvConfig:
    return EnvConfig.scenario(SCENARIO, horizon=HORIZON)


@pytest.mark.parametrize("name", DRAWING)
def test_one_world_or_eight_give_the_same_records(name):
    cfg = config()
    one = run_episodes(make_policy(name), cfg, 8, seed=3, num_envs=1)
    eight = run_episodes(make_policy(name), cfg, 8, seed=3, num_envs=8)
    assert one == eight
    # the same episodes in other batch positions, among other episodes, restarted worlds
    shifted = run_episodes(make_policy(name), cfg, 11, seed=0, num_envs=3)
    assert shifted[3:] == one
    assert any(r != one[0] for r in one)  # the episodes do differ from each other


@pytest.mark.parametrize("name", DRAWING)
def test_the_policy_seed_changes_the_draws(name):
    cfg = config()
    a = run_episodes(make_policy(name), cfg, 4, seed=3, num_envs=4)
    b = run_episodes(make_policy(name, seed=1), cfg, 4, seed=3, num_envs=4)
    assert a != b


def test_draws_depend_on_the_world_its_step_and_the_seed_only():
    cfg = config()
    env = VecDroneDeliveryEnv(3, cfg, seed=[5, 6, 5], autoreset=False)
    u = episode_uniform(env, 0, (2, 4))
    assert u.shape == (3, 2, 4) and ((u >= 0) & (u < 1)).all()
    np.testing.assert_array_equal(u[0], u[2])  # same episode seed, same step
    assert not np.array_equal(u[0], u[1])
    assert not np.array_equal(u[0], episode_uniform(env, 1, (2, 4))[0])
    env.step(np.zeros((3, cfg.num_drones), dtype=np.int64))
    assert not np.array_equal(u, episode_uniform(env, 0, (2, 4)))  # a new step, new draws
    single = VecDroneDeliveryEnv(1, cfg, seed=[6], autoreset=False)
    np.testing.assert_array_equal(episode_uniform(single, 0, (2, 4))[0], u[1])


@pytest.mark.parametrize("seed", [-1, 1.5, True])
def test_bad_policy_seeds_are_refused(seed):
    for name in DRAWING:
        with pytest.raises(CedaError, match="seed"):
            make_policy(name, seed=seed)


def test_one_worker_or_two_give_the_same_records():
    def records(workers: int, chunk: int, num_envs: int) -> dict:
        run = SuiteRun(
            suite="seeds",
            scenarios=(SCENARIO,),
            policies=DRAWING,
            episodes=4,
            seed=2,
            num_envs=num_envs,
            chunk=chunk,
            overrides=(f"env.horizon={HORIZON}",),
        )
        backend = make_backend("local", workers)
        try:
            doc = run_suite(run, backend, cache=None)
        finally:
            backend.close()
        return {name: doc["results"][SCENARIO][name]["episodes"] for name in DRAWING}

    # one job of 4 worlds in this process against 4 one-world jobs on two workers
    serial = records(workers=1, chunk=4, num_envs=4)
    assert serial == records(workers=2, chunk=1, num_envs=1)
    assert all(len(serial[name]) == 4 for name in DRAWING)
