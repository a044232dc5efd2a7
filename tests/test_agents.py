"""The CEDA learner pinned piece by piece: targets, masks, schedules, buffers, resume."""

from __future__ import annotations

import csv
import itertools

import numpy as np
import pytest
import torch
from torch import nn

from ceda import EnvConfig
from ceda.agents import CedaPolicy, CheckpointError, QNetwork, TrainConfig, load_preset
from ceda.agents.checkpoint import load_checkpoint
from ceda.agents.dqn import joint_inputs, masked_loss, td_targets
from ceda.agents.replay import JointReplayBuffer, NStepFolder
from ceda.agents.schedules import epsilon, learning_rate
from ceda.agents.train import train
from ceda.env import VecDroneDeliveryEnv
from ceda.env.observation import joint_observations
from ceda.errors import ConfigError
from tests.conftest import quiet_config, set_drones, set_zone


class Fixed(nn.Module):
    """A 'network' returning fixed Q-values whatever the input."""

    def __init__(self, q: list[list[list[float]]]) -> None:
        super().__init__()
        self.q = torch.tensor(q)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.q


def test_td_target_plain_and_double_on_a_hand_built_batch():
    # one sample, two drones, three actions
    online = Fixed([[[1.0, 5.0, 2.0], [0.0, 1.0, 9.0]]])
    target = Fixed([[[3.0, 4.0, 7.0], [2.0, 6.0, 1.0]]])
    nxt = torch.zeros(1, 2, 4)
    r = torch.tensor([[1.0, -2.0]])
    done = torch.tensor([[False, False]])
    disc = torch.tensor([0.9])
    y = td_targets(online, target, nxt, r, done, disc, double=False)
    assert y[0].tolist() == pytest.approx([1 + 0.9 * 7.0, -2 + 0.9 * 6.0])
    # Double DQN: the target's value at the online argmax (actions 1 and 2)
    y = td_targets(online, target, nxt, r, done, disc, double=True)
    assert y[0].tolist() == pytest.approx([1 + 0.9 * 4.0, -2 + 0.9 * 1.0])
    # a done drone does not bootstrap
    y = td_targets(online, target, nxt, r, torch.tensor([[False, True]]), disc, double=False)
    assert y[0].tolist() == pytest.approx([1 + 0.9 * 7.0, -2.0])


def test_landed_drone_term_leaves_the_loss():
    q = torch.tensor([[1.0, 10.0]], requires_grad=True)
    y = torch.tensor([[3.0, -50.0]])
    active = torch.tensor([[True, False]])
    loss = masked_loss(q, y, active, "mse")
    assert float(loss.detach()) == pytest.approx(4.0)  # (3 - 1)^2 only
    loss.backward()
    assert q.grad is not None and q.grad[0, 1] == 0.0
    both = masked_loss(q.detach(), y, torch.ones(1, 2, dtype=torch.bool), "mse")
    assert float(both) == pytest.approx(4.0 + 60.0**2)
    assert float(masked_loss(q.detach(), y, active, "huber")) == pytest.approx(1.5)


def test_epsilon_schedule_end_points():
    total = 1000
    assert epsilon(0, total, 1.0, 0.05, 0.95) == 1.0
    assert epsilon(950, total, 1.0, 0.05, 0.95) == pytest.approx(0.05)
    assert epsilon(999, total, 1.0, 0.05, 0.95) == 0.05
    mid = epsilon(475, total, 1.0, 0.05, 0.95)
    assert mid == pytest.approx(0.05**0.5)  # exponential: the geometric mean half-way
    vals = [epsilon(e, total, 1.0, 0.05, 0.95) for e in range(total)]
    assert all(a >= b for a, b in itertools.pairwise(vals))


def test_learning_rate_schedules():
    assert learning_rate("constant", 1e-3, 0.1, 0.7) == 1e-3
    assert learning_rate("linear", 1e-3, 0.1, 1.0) == pytest.approx(1e-4)
    assert learning_rate("cosine", 1e-3, 0.1, 0.0) == pytest.approx(1e-3)
    assert learning_rate("cosine", 1e-3, 0.1, 0.5) == pytest.approx(5.5e-4)
    with pytest.raises(ValueError, match="warm"):
        learning_rate("warm", 1e-3, 0.1, 0.5)


def _fields(k: int, start: int, n: int = 2, d: int = 3) -> dict[str, np.ndarray]:
    ids = np.arange(start, start + k, dtype=np.float32)
    return {
        "obs": np.broadcast_to(ids[:, None, None], (k, n, d)).copy(),
        "action": np.zeros((k, n), np.int64),
        "reward": np.broadcast_to(ids[:, None], (k, n)).copy(),
        "next_obs": np.zeros((k, n, d), np.float32),
        "done": np.zeros((k, n), bool),
        "active": np.ones((k, n), bool),
        "discount": np.full(k, 0.99, np.float32),
        "terminal": np.zeros(k, bool),
    }


def test_replay_buffer_wraps_around_and_round_trips(tmp_path):
    buf = JointReplayBuffer(5, 2, 3)
    buf.add(**_fields(3, 0))
    buf.add(**_fields(4, 3))  # 7 transitions into 5 slots
    assert len(buf) == 5 and buf.pos == 2
    assert sorted(buf.reward[:, 0].tolist()) == [2, 3, 4, 5, 6]  # the oldest two are gone
    assert buf.reward[0, 0] == 5 and buf.reward[1, 0] == 6  # overwritten in order
    batch = buf.sample(64, np.random.default_rng(0))
    assert set(batch.reward[:, 0].tolist()) <= {2, 3, 4, 5, 6}
    buf.save(tmp_path / "r.npz")
    other = JointReplayBuffer(5, 2, 3)
    other.load(tmp_path / "r.npz")
    assert len(other) == 5 and other.reward[: other.size, 0].tolist() == [2, 3, 4, 5, 6]
    with pytest.raises(Exception, match="shape"):
        JointReplayBuffer(5, 3, 3).load(tmp_path / "r.npz")


def test_n_step_folding_stops_at_a_drone_done_and_flushes_the_tail():
    g = 0.5
    folder = NStepFolder(3, g, num_envs=1, num_drones=2, obs_dim=1)
    none = np.zeros((1, 2), bool)

    def push(t, r, done=none, end=False):
        return folder.push(
            np.full((1, 2, 1), t, np.float32),
            np.zeros((1, 2), np.int64),
            np.asarray([r], np.float32),
            np.full((1, 2, 1), t + 1, np.float32),
            done,
            np.ones((1, 2), bool),
            np.asarray([end]),
            np.asarray([end]),
        )

    assert push(0, [1, 1]) == {} and push(1, [2, 2], np.array([[False, True]])) == {}
    out = push(2, [4, 4])
    # from step 0: drone 0 sums 1 + .5*2 + .25*4; drone 1 stops after its done step
    assert out["reward"].tolist() == [[3.0, 2.0]]
    assert out["done"].tolist() == [[False, True]]
    assert out["discount"].tolist() == [0.125] and out["next_obs"][0, 0, 0] == 3
    out = push(3, [8, 8], end=True)  # episode ends: steps 1, 2, 3 flush (3, 2, 1 long)
    assert out["obs"][:, 0, 0].tolist() == [1, 2, 3]
    assert out["reward"][:, 0].tolist() == [2 + 2 + 2, 4 + 4, 8]
    assert out["discount"].tolist() == [0.125, 0.25, 0.5]
    assert out["terminal"].all()
    assert push(4, [1, 1]) == {}  # a new episode starts empty


def test_one_step_folding_is_the_plain_transition():
    folder = NStepFolder(1, 0.99, num_envs=2, num_drones=2, obs_dim=1)
    out = folder.push(
        np.zeros((2, 2, 1), np.float32),
        np.ones((2, 2), np.int64),
        np.asarray([[1, 2], [3, 4]], np.float32),
        np.ones((2, 2, 1), np.float32),
        np.zeros((2, 2), bool),
        np.ones((2, 2), bool),
        np.asarray([False, True]),
        np.asarray([False, True]),
    )
    assert out["reward"].tolist() == [[1, 2], [3, 4]]
    assert out["discount"] == pytest.approx([0.99, 0.99])


@pytest.mark.parametrize("n", [2, 3])
def test_joint_input_is_cyclic_for_every_drone(n):
    obs = np.arange(2 * n * 3, dtype=np.float32).reshape(2, n, 3)
    x = joint_observations(obs)
    assert x.shape == (2, n, n * 3)
    for i in range(n):
        expect = np.concatenate([obs[:, (i + k) % n] for k in range(n)], axis=1)
        np.testing.assert_array_equal(x[:, i], expect)
    np.testing.assert_array_equal(joint_inputs(torch.from_numpy(obs)).numpy(), x)


def test_paper_network_shape():
    cfg = load_preset("paper")
    assert cfg.env.num_drones * cfg.env.obs_dim == 280
    net = QNetwork(280, cfg.hidden, 5)
    shapes = [tuple(p.shape) for p in net.parameters()]
    assert shapes == [(256, 280), (256,), (256, 256), (256,), (128, 256), (128,), (5, 128), (5,)]
    assert (cfg.batch_size, cfg.lr, cfg.gamma, cfg.buffer_size) == (128, 1e-4, 0.99, 50_000)
    assert (cfg.num_envs, cfg.updates_per_step, cfg.episodes, cfg.env.horizon) == (
        1,
        1.0,
        12_000,
        800,
    )
    assert cfg.mask_landed and not cfg.double_dqn and cfg.loss == "mse" and cfg.n_step == 1


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match=r"gamma = 1.5 .*\[0, 1\]"):
        TrainConfig(gamma=1.5)
    with pytest.raises(ConfigError, match="unknown config key 'lrr'"):
        load_preset("paper", overrides=["lrr=1"])
    with pytest.raises(ConfigError, match="preset 'fast' is unknown"):
        load_preset("fast")
    assert load_preset("improved", overrides=["lr=1e-3"]).lr == 1e-3


def tiny(**over) -> TrainConfig:
    env = quiet_config(num_patients=2, n_init=2, horizon=12, num_obstacles=4).to_dict()
    base = dict(
        episodes=6,
        batch_size=8,
        learning_starts=8,
        buffer_size=500,
        hidden=[16],
        eval_every=0,
        eval_episodes=2,
        checkpoint_every=2,
        target_update_episodes=3,
        env=env,
    )
    base.update(over)
    return TrainConfig.from_dict(base)


def test_target_copied_every_k_episodes_and_landed_terms_masked(tmp_path):
    cfg = tiny(episodes=7)
    res = train(cfg, tmp_path / "run", show_progress=False)
    assert res.target_copies == [3, 6]
    assert res.counters.episodes_done == 7 and res.counters.updates > 0
    rows = list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
    assert [int(r["episode"]) for r in rows] == list(range(7))
    # paper masking: a transition whose drone was landed at its start is inactive
    from ceda.agents.replay import JointReplayBuffer

    buf = JointReplayBuffer(cfg.buffer_size, 2, cfg.env.obs_dim)
    buf.load(tmp_path / "run" / "replay.npz")
    landed = buf.obs[: len(buf), :, 3] == 1.0
    np.testing.assert_array_equal(buf.active[: len(buf)], ~landed)


def test_resume_continues_counter_schedule_and_matches_an_uninterrupted_run(tmp_path):
    cfg = tiny(episodes=6, eps_fraction=1.0)
    whole = train(cfg, tmp_path / "whole", show_progress=False)
    part = train(cfg, tmp_path / "part", show_progress=False, stop_after=4)
    assert part.counters.episodes_done == 4
    rest = train(cfg, tmp_path / "part", resume=True, show_progress=False)
    assert rest.counters.episodes_done == 6
    rows = list(csv.DictReader((tmp_path / "part" / "episodes.csv").open()))
    assert [int(r["episode"]) for r in rows] == list(range(6))
    assert float(rows[4]["epsilon"]) == pytest.approx(epsilon(4, 6, 1.0, 0.05, 1.0))
    a = load_checkpoint(tmp_path / "whole" / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "part" / "checkpoint.pt")
    assert a["counters"]["updates"] == b["counters"]["updates"] == whole.counters.updates
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0)


def test_checkpoint_errors_say_what_is_wrong(tmp_path):
    cfg = tiny(episodes=2)
    train(cfg, tmp_path / "run", show_progress=False)
    path = tmp_path / "run" / "checkpoint.pt"
    other = cfg.env.replace(num_patients=3)
    with pytest.raises(CheckpointError, match="num_patients: checkpoint has 2, config needs 3"):
        CedaPolicy.from_checkpoint(path, other)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        CedaPolicy.from_checkpoint(bad)

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "ceda-dqn", "x": Evil()}, evil)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(evil)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "none.pt")
    with pytest.raises(CheckpointError, match="is a folder, not a file"):
        load_checkpoint(tmp_path / "run")
    text = tmp_path / "notes.pt"
    text.write_text("e1")  # the unpickler would report just the byte 'e': 101
    with pytest.raises(CheckpointError, match=r"is not a checkpoint \(not a file torch.save"):
        load_checkpoint(text)


def _signal_world(p_fail: float) -> tuple[VecDroneDeliveryEnv, EnvConfig]:
    cfg = quiet_config(p_fail=p_fail, num_patients=2, n_init=2, hazard_refresh=10_000)
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    for x in range(10):
        for y in range(10):
            set_zone(env, "signal", x, y)
    return env, cfg


def test_decentralized_equals_centralized_when_no_message_is_lost():
    env, cfg = _signal_world(0.0)
    torch.manual_seed(0)
    net = QNetwork(2 * cfg.obs_dim, (32,), 5)
    cen, dec = CedaPolicy(net), CedaPolicy(net, execution="decentralized")
    dec.reset(env)
    obs = env.observations
    for _ in range(10):
        a = cen.act(obs, env)
        np.testing.assert_array_equal(a, dec.act(obs, env))
        obs = env.step(a).obs
    assert dec.messages_lost == 0 and dec.messages_sent == 20


def test_decentralized_partner_input_goes_stale_when_messages_are_lost():
    env, cfg = _signal_world(1.0)  # everywhere low signal, every message lost
    net = QNetwork(2 * cfg.obs_dim, (32,), 5)
    dec = CedaPolicy(net, execution="decentralized")
    dec.reset(env)
    first = env.observations.copy()
    set_drones(env, (3, 3), (6, 6))
    env.step(np.array([[0, 0]]))
    obs = env.observations
    x = dec.joint(obs, env)
    d = cfg.obs_dim
    np.testing.assert_array_equal(x[0, 0, :d], obs[0, 0])  # own observation is fresh
    np.testing.assert_array_equal(x[0, 0, d:], first[0, 1])  # partner's is the first one
    assert dec.messages_lost == 2


def test_message_loss_is_reproducible_and_near_p_fail():
    lost = []
    for _ in range(2):
        env, cfg = _signal_world(0.3)
        dec = CedaPolicy(QNetwork(2 * cfg.obs_dim, (8,), 5), execution="decentralized")
        dec.reset(env)
        obs = env.observations
        for _ in range(200):
            obs = env.step(dec.act(obs, env)).obs
            if env.state.landed.all():
                break
        lost.append((dec.messages_lost, dec.messages_sent))
    assert lost[0] == lost[1]
    assert abs(lost[0][0] / lost[0][1] - 0.3) < 0.1


def test_env_step_budget_stops_training_with_a_final_evaluation(tmp_path):
    cfg = tiny(episodes=1000, max_env_steps=50, num_envs=2)
    res = train(cfg, tmp_path / "run", show_progress=False)
    assert 50 <= res.counters.env_steps < 50 + 2
    assert res.evaluations and res.evaluations[-1]["env_steps"] == res.counters.env_steps
    assert (tmp_path / "run" / "checkpoint.pt").exists()
    rows = list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
    # ε follows the step budget (1000 episodes would keep it near 1): ~0.05 at 95 % of 50
    assert float(rows[-1]["epsilon"]) < 0.2


def test_resume_with_several_worlds_never_replays_an_episode(tmp_path):
    cfg = tiny(episodes=9, num_envs=3, checkpoint_every=100)
    train(cfg, tmp_path / "run", show_progress=False, stop_after=4)
    res = train(cfg, tmp_path / "run", resume=True, show_progress=False)
    assert res.counters.episodes_done == 9
    rows = list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
    ids = [int(r["episode"]) for r in rows]
    assert len(rows) == 9 and len(set(ids)) == 9  # in-flight episodes were abandoned
    assert len({r["seed"] for r in rows}) == 9


def test_legal_actions_read_the_own_obstacle_view_and_landing_zone():
    from ceda.agents.masking import legal_actions
    from ceda.env.types import Action
    from tests.conftest import set_obstacle

    env = VecDroneDeliveryEnv(1, quiet_config(), seed=0, autoreset=False)
    set_obstacle(env, 1, 0)  # east of drone 0's landing zone (0, 0)
    set_drones(env, (0, 0), (5, 5))
    obs = env._builder.build(env.state, env._obs)  # observations of the hand-set state
    legal = legal_actions(obs, env.layout)
    # drone 0 on its zone in the corner: only UP and LAND
    assert legal[0, 0].tolist() == [True, False, False, False, True]
    # drone 1 in the open, away from its zone: every move, no LAND
    assert legal[0, 1].tolist() == [True, True, True, True, False]
    res = env.step(np.array([[Action.RIGHT, Action.LAND]]))
    assert res.info["reward_terms"]["crash"][0, 0] < 0  # the mask is right: RIGHT was blocked


def test_masked_td_target_takes_the_max_over_legal_actions_only():
    online = Fixed([[[1.0, 5.0, 2.0], [0.0, 1.0, 9.0]]])
    target = Fixed([[[3.0, 4.0, 7.0], [2.0, 6.0, 1.0]]])
    legal = torch.tensor([[[True, True, False], [True, False, True]]])
    args = (torch.zeros(1, 2, 4), torch.zeros(1, 2), torch.zeros(1, 2, dtype=torch.bool))
    y = td_targets(online, target, *args, torch.tensor([1.0]), double=False, legal=legal)
    assert y[0].tolist() == [4.0, 2.0]
    y = td_targets(online, target, *args, torch.tensor([1.0]), double=True, legal=legal)
    assert y[0].tolist() == [4.0, 1.0]  # online argmax among legal: actions 1 and 2


def test_training_with_action_masking_never_stores_an_illegal_action(tmp_path):
    from ceda.agents.masking import legal_actions
    from ceda.env.observation import ObservationLayout

    cfg = tiny(episodes=4, mask_actions=True, env={**tiny().env.to_dict(), "num_obstacles": 12})
    res = train(cfg, tmp_path / "run", show_progress=False)
    assert res.counters.updates > 0
    buf = JointReplayBuffer(cfg.buffer_size, 2, cfg.env.obs_dim)
    buf.load(tmp_path / "run" / "replay.npz")
    k = len(buf)
    legal = legal_actions(buf.obs[:k], ObservationLayout.from_config(cfg.env))
    chosen = np.take_along_axis(legal, buf.action[:k, :, None], axis=2)[..., 0]
    assert chosen[buf.active[:k]].all()
    rows = list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
    assert all(float(r["obstacle_collisions"]) == 0 for r in rows)
    assert all(float(r["invalid_landings"]) == 0 for r in rows)
