"""Stable-Baselines3 + SuperSuit parameter sharing (examples/sb3_parameter_sharing.py)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("supersuit")

import torch
from gymnasium import spaces
from stable_baselines3 import DQN, PPO

import ceda
from ceda import EnvConfig
from ceda.env import METRIC_KEYS
from ceda.env.types import Action

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sb3_parameter_sharing.py"


def _load_example():
    spec = importlib.util.spec_from_file_location("sb3_parameter_sharing", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


ex = _load_example()

SMALL = EnvConfig(
    width=12,
    height=12,
    num_obstacles=6,
    num_patients=2,
    n_init=2,
    horizon=60,
    landing_zones=((1, 1), (10, 10)),
    num_wind_zones=1,
    num_signal_zones=1,
)
SMALL_SET = [
    "env.width=12",
    "env.height=12",
    "env.num_obstacles=6",
    "env.num_patients=2",
    "env.n_init=2",
    "env.horizon=60",
    "env.landing_zones=[[1, 1], [10, 10]]",
]


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_vec_env_has_one_env_per_drone_and_copy():
    vec = ex.make_vec_env(SMALL, copies=3, seed=0)
    assert vec.num_envs == SMALL.num_drones * 3
    assert vec.observation_space.shape == (SMALL.obs_dim,)
    assert vec.action_space == spaces.Discrete(5)
    obs = vec.reset()
    assert obs.shape == (6, SMALL.obs_dim) and obs.dtype == np.float32
    # copies are different worlds (own episode seeds), not clones of one
    assert not np.array_equal(obs[0], obs[2])


def test_landed_drones_stay_so_no_black_death_is_needed():
    # drone 0 lands at once (it starts on its zone here) while drone 1 keeps flying until
    # the horizon: SuperSuit raises if an agent leaves early, and the truncation must reach
    # SB3 as a timeout
    vec = ex.make_vec_env(SMALL.replace(start_cells="zones"), copies=1, seed=0)
    vec.reset()
    done = np.zeros(2, bool)
    for t in range(SMALL.horizon):
        obs, _, done, infos = vec.step(np.array([Action.LAND, Action.UP if t % 2 else 3]))
        if done.any():
            break
    assert t == SMALL.horizon - 1 and done.all()
    assert obs.shape == (2, SMALL.obs_dim)  # already the next episode's first observation
    assert obs[0, 3] == 0.0  # the new episode's drone 0 is airborne again
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (SMALL.obs_dim,)
        assert info["metrics"]["landed"][0] == 1.0
    assert infos[0]["terminal_observation"][3] == 1.0  # landed flag of drone 0


def test_terminated_episode_is_not_a_timeout():
    # all drones (on their zones here) land on the step the horizon is reached: a true
    # terminal, through which SB3 must not bootstrap
    vec = ex.make_vec_env(SMALL.replace(horizon=1, start_cells="zones"), copies=1, seed=0)
    vec.reset()
    _, rewards, done, infos = vec.step(np.array([Action.LAND, Action.LAND]))
    assert done.all() and all(i["TimeLimit.truncated"] is False for i in infos)
    assert rewards.min() > 50  # the landing bonus


def test_training_episodes_are_reproducible():
    def rollout(seed: int) -> np.ndarray:
        vec = ex.make_vec_env(SMALL, copies=2, seed=seed)
        rng = np.random.default_rng(0)
        out = [vec.reset()]
        for _ in range(2 * SMALL.horizon):  # crosses episode boundaries (seed=None resets)
            out.append(vec.step(rng.integers(0, 5, size=4))[0])
        return np.stack(out)

    a, b = rollout(1), rollout(1)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, rollout(2))


@pytest.mark.parametrize("algo", ["dqn", "ppo"])
def test_learn_save_load_predict(algo: str, tmp_path: Path):
    small = {
        "ppo": {"n_steps": 32, "batch_size": 64, "n_epochs": 1},
        "dqn": {"learning_starts": 64, "buffer_size": 1000, "batch_size": 32},
    }[algo]
    model, stats = ex.train(algo, SMALL, 256, seed=0, copies=2, hyperparams=small, verbose=False)
    assert stats["drone_steps"] >= 256 and stats["drone_steps_per_s"] > 0
    path = tmp_path / "model.zip"
    ex.save_model(model, path)
    assert [p.name for p in tmp_path.iterdir()] == ["model.zip"]  # no temporary left over
    loaded = {"dqn": DQN, "ppo": PPO}[algo].load(path, device="cpu")
    env = ceda.parallel_env(SMALL)
    obs, _ = env.reset(seed=0)
    batch = np.stack([obs[a] for a in env.agents])
    actions, _ = loaded.predict(batch, deterministic=True)
    assert actions.shape == (2,) and np.issubdtype(actions.dtype, np.integer)
    assert ((actions >= 0) & (actions < 5)).all()
    # the loaded model acts exactly like the trained one
    assert np.array_equal(actions, model.predict(batch, deterministic=True)[0])
    records = ex.evaluate(loaded, SMALL, seeds=[0, 1])
    assert len(records) == 2 and all(tuple(r) == METRIC_KEYS for r in records)


def test_script_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    argv = ["--algo", "dqn", "--timesteps", "200", "--eval-episodes", "2", "--copies", "1"]
    for s in SMALL_SET:
        argv += ["--set", s]
    result = ex.main([*argv, "--seed", "3", "--out", str(tmp_path)])
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "config.yaml",
        "model.zip",
        "results.json",
    ]
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["eval_seeds"] == [0, 1] and saved["num_envs"] == 2
    assert saved["config"]["width"] == 12 and saved["train_seed"] == 3
    for key in ("eta", "delivered", "landed_all"):
        assert 0 <= saved["summary"][key]["mean"] <= SMALL.num_patients
    assert saved["summary"] == json.loads(json.dumps(result["summary"]))
    assert EnvConfig.load_yaml(tmp_path / "config.yaml") == EnvConfig.from_dict(saved["config"])
    assert "landed_all" in capsys.readouterr().out
