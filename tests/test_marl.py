"""The TorchRL env and the BenchMARL task (skipped, with the reason, where the ``[marl]``
extra is absent; the drivers under them are tested in tests/test_marl_drivers.py)."""

from __future__ import annotations

import numpy as np
import pytest

from ceda.agents.worlds import scenario_config
from ceda.config import RewardConfig
from ceda.env.core import VecDroneDeliveryEnv

REWARD = RewardConfig(shaping=0.0, clean=0.0, abandon=100.0)
SMALL = scenario_config("small", REWARD)

pytest.importorskip(
    "torchrl", reason="the [marl] extra is not installed: pip install -e '.[marl]'"
)
import torch  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from ceda.experiments.evaluate import run_episodes  # noqa: E402
from ceda.marl.policy import LibraryPolicy  # noqa: E402
from ceda.marl.torchrl_env import CedaTorchEnv  # noqa: E402


@pytest.mark.parametrize("space", ["choice", "primitive"])
def test_the_torchrl_env_passes_torchrl_s_own_spec_check(space):
    check_env_specs(CedaTorchEnv(SMALL, num_envs=3, action_space=space, seed=0))


def test_a_primitive_rollout_is_the_batched_core_s_step_for_step():
    cfg = scenario_config("golden_hour", REWARD)
    b, n = 3, cfg.num_drones
    env = CedaTorchEnv(cfg, num_envs=b, action_space="primitive", seed=40)
    core = VecDroneDeliveryEnv(b, cfg, seed=[40, 41, 42], autoreset=False)
    td = env.reset()
    np.testing.assert_array_equal(td["agents", "observation"].numpy(), core.observations)
    rng = np.random.default_rng(1)
    for _ in range(80):
        act = rng.integers(0, 5, (b, n))
        td["agents", "action"] = torch.from_numpy(act)
        out = env.step(td)["next"]
        res = core.step(act)
        np.testing.assert_array_equal(out["agents", "observation"].numpy(), res.obs)
        np.testing.assert_array_equal(out["agents", "reward"].numpy()[..., 0], res.reward)
        np.testing.assert_array_equal(out["terminated"].numpy()[:, 0], res.terminated)
        np.testing.assert_array_equal(out["truncated"].numpy()[:, 0], res.truncated)
        assert (out["world_steps"].numpy() == 1).all()
        td = out


class _Hashy(torch.nn.Module):
    """A deterministic, observation-dependent choice: the legal choice with the largest
    pseudo-random score of the observation (so a replay diverges if any input does)."""

    def forward(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        a = mask.shape[-1]
        score = torch.sin(obs.double().sum(-1, keepdim=True) * torch.arange(1, a + 1) * 7.3)
        return score.masked_fill(~mask, -2.0).argmax(-1)


def _module() -> TensorDictModule:
    return TensorDictModule(
        _Hashy(),
        in_keys=[("agents", "observation"), ("agents", "action_mask")],
        out_keys=[("agents", "action")],
    )


@pytest.mark.parametrize("scenario", ["incident_clusters", "small"])
def test_a_choice_rollout_plays_the_episodes_a_library_policy_plays_in_run_episodes(scenario):
    """The TorchRL env (one step per decision, worlds paused while others fly) and
    LibraryPolicy under run_episodes (every world one step at a time) make the same
    decisions at the same world steps: the episode records are identical."""
    cfg = scenario_config(scenario, REWARD)
    b = 3
    env = CedaTorchEnv(cfg, num_envs=b, action_space="choice", seed=70)
    module = _module()
    td = env.reset()
    steps = np.zeros(b, np.int64)
    over = np.zeros(b, bool)
    while not over.all():
        td = module(td)
        out = env.step(td)["next"]
        steps += np.where(over, 0, out["world_steps"].numpy()[:, 0])
        over |= out["done"].numpy()[:, 0]
        td = out
    assert env.illegal_choices == 0
    got = env.episode_records()
    want = run_episodes(LibraryPolicy(module, cfg, "choice"), cfg, b, seed=70, num_envs=b)
    for i, rec in enumerate(want):
        assert got[70 + i] == rec
        assert steps[i] == rec["steps"]  # world_steps counts the world's own steps


def test_worlds_that_end_are_reset_with_the_next_episode_seeds():
    env = CedaTorchEnv(SMALL, num_envs=2, action_space="choice", seed=10)
    td = env.rollout(400, policy=_module(), break_when_any_done=False)
    seeds = sorted(env.episode_records())
    assert len(seeds) >= 3
    assert seeds == list(range(10, 10 + len(seeds)))
    assert td["next", "done"].sum() == len(seeds)


def test_the_benchmarl_task_trains_on_the_training_namespace_only():
    pytest.importorskip("benchmarl", reason="the [marl] extra is not installed")
    from ceda.errors import ConfigError
    from ceda.marl.benchmarl_task import TRAINING_SEEDS, CedaTask, task_config

    task = CedaTask.GOLDEN_HOUR.get_from_yaml()
    env = task.get_env_fun(num_envs=2, continuous_actions=False, seed=3, device="cpu")()
    env.reset()
    np.testing.assert_array_equal(env.episode_seeds, TRAINING_SEEDS + 3 * 10**6 + np.arange(2))
    assert task.max_steps(env) == env.config.horizon
    with pytest.raises(ConfigError, match=r"task field\(s\) \['scenaro'\] are unknown"):
        task_config({"scenaro": "baseline"})
    with pytest.raises(ConfigError, match="scenario = 'nowhere' is unknown"):
        CedaTask.BASELINE.get_task({"scenario": "nowhere"})


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["mappo", "qmix", "vdn"])
def test_a_tiny_benchmarl_run_completes_and_its_policy_plays_the_world(algorithm, tmp_path):
    pytest.importorskip("benchmarl", reason="the [marl] extra is not installed")
    from benchmarl.algorithms import algorithm_config_registry
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from ceda.marl.benchmarl_task import CedaTask

    ec = ExperimentConfig.get_from_yaml()
    ec.loggers, ec.render, ec.evaluation, ec.create_json = [], False, False, False
    ec.save_folder = str(tmp_path)
    ec.max_n_frames = 400
    ec.on_policy_collected_frames_per_batch = ec.off_policy_collected_frames_per_batch = 200
    ec.on_policy_n_envs_per_worker = ec.off_policy_n_envs_per_worker = 4
    ec.on_policy_minibatch_size, ec.on_policy_n_minibatch_iters = 100, 1
    ec.off_policy_n_optimizer_steps, ec.off_policy_train_batch_size = 2, 32
    task = CedaTask.BASELINE.get_task({"scenario": "small"})
    exp = Experiment(
        task=task,
        algorithm_config=algorithm_config_registry[algorithm].get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=ec,
    )
    exp.run()
    assert exp.total_frames == 400
    policy = LibraryPolicy(exp.policy, SMALL, "choice")
    recs = run_episodes(policy, SMALL, 2, seed=0, num_envs=2)
    assert all(0.0 <= r["eta"] <= 1.0 for r in recs)
    assert policy.driver.illegal == 0  # the masked actor never picks an illegal choice


def test_library_policy_input_is_a_tensordict_of_the_group():
    seen = {}

    def spy(obs, mask):
        seen["shape"] = tuple(obs.shape), tuple(mask.shape)
        return mask.float().argmax(-1)

    mod = TensorDictModule(
        spy,
        in_keys=[("agents", "observation"), ("agents", "action_mask")],
        out_keys=[("agents", "action")],
    )
    policy = LibraryPolicy(mod, SMALL, "choice")
    env = VecDroneDeliveryEnv(2, SMALL, seed=[0, 1], autoreset=False)
    policy.reset(env)
    policy.act(env.observations, env)
    d = policy.driver
    assert seen["shape"] == ((2, 2, d.obs_dim), (2, 2, d.n_actions))


@pytest.mark.slow
def test_benchmarl_s_hydra_command_line_runs_a_ceda_task(tmp_path):
    """The documented entry point (docs/interop.md), with BenchMARL's own overrides."""
    pytest.importorskip("benchmarl", reason="the [marl] extra is not installed")
    import subprocess
    import sys

    cmd = [
        sys.executable, "-m", "ceda.marl.run", "algorithm=ippo", "task=ceda/baseline",
        "task.scenario=small", "task.action_space=primitive", "experiment.max_n_frames=200",
        "experiment.on_policy_collected_frames_per_batch=100",
        "experiment.on_policy_n_envs_per_worker=2", "experiment.on_policy_minibatch_size=50",
        "experiment.on_policy_n_minibatch_iters=1", "experiment.evaluation=false",
        f"experiment.save_folder={tmp_path}", f"hydra.run.dir={tmp_path}/hydra",
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Task: ceda/baseline" in res.stdout
    assert "action_space: primitive" in res.stdout
    assert list(tmp_path.glob("ippo_baseline_mlp_*")), "BenchMARL wrote no experiment folder"
    bad_cmd = [*cmd[:3], "algorithm=ippo", "task=ceda/baseline", "task.reward=gold",
               f"hydra.run.dir={tmp_path}/hydra_bad"]  # fmt: skip
    bad = subprocess.run(bad_cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert bad.returncode != 0
    assert "reward = 'gold': choose one of ['ceda', 'paper']" in bad.stderr
