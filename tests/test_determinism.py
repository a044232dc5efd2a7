"""Same seed, same episode, bit for bit; batched worlds equal single worlds."""

from __future__ import annotations

import numpy as np

from ceda import EnvConfig, VecDroneDeliveryEnv
from ceda.env import parallel_env


def rollout(env: VecDroneDeliveryEnv, actions: np.ndarray) -> list[tuple]:
    out = []
    for a in actions:
        r = env.step(a)
        out.append((r.obs, r.reward, r.terminated, r.truncated, env.state.pos.copy()))
    return out


def test_same_seed_same_episode_bit_for_bit():
    cfg = EnvConfig(horizon=300)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, size=(350, 3, 2))
    a = rollout(VecDroneDeliveryEnv(3, cfg, seed=11), actions)
    b = rollout(VecDroneDeliveryEnv(3, cfg, seed=11), actions)
    c = rollout(VecDroneDeliveryEnv(3, cfg, seed=12), actions)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            assert np.array_equal(u, v)
    assert any(not np.array_equal(x[0], z[0]) for x, z in zip(a, c))


def test_batched_worlds_equal_single_worlds_step_by_step():
    cfg = EnvConfig(horizon=200, randomize_map=False)
    seeds = [5, 17, 99, 2024]
    rng = np.random.default_rng(1)
    actions = rng.integers(0, 5, size=(260, len(seeds), 2))
    batched = VecDroneDeliveryEnv(len(seeds), cfg, seed=seeds)
    singles = [VecDroneDeliveryEnv(1, cfg, seed=[s]) for s in seeds]
    np.testing.assert_array_equal(
        batched.observations, np.concatenate([e.observations for e in singles])
    )
    for k in range(len(actions)):
        rb = batched.step(actions[k])
        for i, env in enumerate(singles):
            rs = env.step(actions[k, i : i + 1])
            assert np.array_equal(rb.obs[i], rs.obs[0]), (k, i)
            assert np.array_equal(rb.reward[i], rs.reward[0]), (k, i)
            assert rb.terminated[i] == rs.terminated[0] and rb.truncated[i] == rs.truncated[0]
            if rb.info["metrics"][i] is not None:
                assert rb.info["metrics"][i] == rs.info["metrics"][0]


def test_randomized_maps_are_seeded():
    cfg = EnvConfig(randomize_map=True, num_obstacles=150)
    a = VecDroneDeliveryEnv(2, cfg, seed=4)
    b = VecDroneDeliveryEnv(2, cfg, seed=4)
    np.testing.assert_array_equal(a.state.obstacles, b.state.obstacles)
    assert not np.array_equal(a.state.obstacles[0], a.state.obstacles[1])


def test_pettingzoo_matches_core():
    cfg = EnvConfig(horizon=120)
    pz = parallel_env(cfg)
    obs, _ = pz.reset(seed=8)
    core = VecDroneDeliveryEnv(1, cfg, seed=[8])
    np.testing.assert_array_equal(obs["drone_0"], core.observations[0, 0])
    rng = np.random.default_rng(2)
    while pz.agents:
        a = rng.integers(0, 5, size=2)
        o, r, *_ = pz.step({"drone_0": int(a[0]), "drone_1": int(a[1])})
        res = core.step(a[None])
        final = res.info.get("final_obs", res.obs)
        np.testing.assert_array_equal(o["drone_1"], final[0, 1])
        assert r["drone_0"] == float(res.reward[0, 0])
