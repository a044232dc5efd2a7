"""The world for MARL libraries: the drivers (always), the TorchRL env and the BenchMARL task
(skipped, with the reason, where the ``[marl]`` extra is absent)."""

from __future__ import annotations

import numpy as np
import pytest

from ceda.agents.actions import DecisionClock
from ceda.agents.worlds import scenario_config
from ceda.config import EnvConfig, RewardConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.errors import CedaError
from ceda.marl.drivers import ChoiceDriver, make_driver

REWARD = RewardConfig(shaping=0.0, clean=0.0, abandon=100.0)
SMALL = scenario_config("small", REWARD)


def _state(env: VecDroneDeliveryEnv, w: int) -> dict[str, np.ndarray]:
    s = env.state
    return {f: np.copy(getattr(s, f)[w]) for f in ("t", "pos", "battery", "status", "timer")}


def test_a_paused_world_stays_as_it_was_and_the_others_step_as_without_the_pause():
    cfg = EnvConfig()
    rng = np.random.default_rng(0)
    a, b = (VecDroneDeliveryEnv(3, cfg, seed=[5, 6, 7], autoreset=False) for _ in range(2))
    for t in range(60):
        act = rng.integers(0, 5, (3, cfg.num_drones))
        pause = np.array([False, t % 3 == 0, False])
        before = _state(a, 1)
        ra, rb = a.step(act, pause=pause), b.step(act)
        if pause[1]:
            after = _state(a, 1)
            assert all(np.array_equal(before[k], after[k]) for k in before)
            assert (ra.reward[1] == 0).all()
        for w in (0, 2):
            np.testing.assert_array_equal(ra.obs[w], rb.obs[w])
            np.testing.assert_array_equal(ra.reward[w], rb.reward[w])
    # the paused world fell behind by the paused steps, and only by them
    assert a.state.t[1] == a.state.t[0] - 20


def test_pause_of_the_wrong_shape_is_refused_by_name():
    env = VecDroneDeliveryEnv(2, EnvConfig(), seed=0)
    with pytest.raises(CedaError, match=r"pause must be bool\[2\]"):
        env.step(np.zeros((2, 2), np.int64), pause=np.zeros(3, bool))


def test_a_clock_that_is_not_live_neither_ages_nor_decides():
    clock = DecisionClock(3)
    legal = np.ones((2, 1, 4), bool)
    assert clock.due(legal).all()
    live = np.array([True, False])
    for _ in range(5):
        due = clock.due(legal, live)
        assert not due[1]
    assert clock.age[1] == 1  # as it was after the first decision
    changed = legal.copy()
    changed[1, 0, 2] = False
    assert not clock.due(changed, live)[1]  # a paused world's change waits for it to run
    assert clock.due(changed, np.array([True, True]))[1]


def test_the_choice_driver_flies_an_illegal_choice_as_hold_and_counts_it():
    env = VecDroneDeliveryEnv(2, SMALL, seed=[3, 4], autoreset=False)
    d = ChoiceDriver(SMALL)
    d.reset(env)
    d.begin(env, np.ones(2, bool))
    _, legal = d.observe(env)
    bad = np.where(~legal[0, 0])[0]
    assert len(bad), "some choice is illegal at the start (the land choice, patients waiting)"
    choice = np.full((2, SMALL.num_drones), d.space.hold, np.int64)
    choice[0, 0] = bad[0]
    d.advance(env, choice, np.ones(2, bool))
    assert d.illegal == 1
    assert d.choice[0, 0] == d.space.hold


def test_the_choice_driver_refuses_choices_out_of_range_by_name():
    env = VecDroneDeliveryEnv(1, SMALL, seed=0, autoreset=False)
    d = make_driver(SMALL, "choice")
    d.reset(env)
    with pytest.raises(CedaError, match=r"choices must be int64\[1, 2\] in \[0, "):
        d.advance(env, np.full((1, 2), 99), np.ones(1, bool))
    with pytest.raises(CedaError, match="action_space = 'moves' is unknown"):
        make_driver(SMALL, "moves")


# ------------------------------------------------------------------ with the extra

torch = pytest.importorskip("torch")
torchrl = pytest.importorskip(
    "torchrl", reason="the [marl] extra is not installed: pip install -e '.[marl]'"
)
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
@pytest.mark.parametrize("algorithm", ["mappo", "qmix"])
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
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Task: ceda/baseline" in res.stdout
    assert "action_space: primitive" in res.stdout
    assert list(tmp_path.glob("ippo_baseline_mlp_*")), "BenchMARL wrote no experiment folder"
    bad = subprocess.run([*cmd[:3], "algorithm=ippo", "task=ceda/baseline", "task.reward=gold"],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert bad.returncode != 0
    assert "reward = 'gold': choose one of ['ceda', 'paper']" in bad.stderr
