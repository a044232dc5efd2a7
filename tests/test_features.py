"""The ``guidance`` observation extras (ceda/agents/features.py) and the ``guided`` preset."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ceda.agents import CedaPolicy, CheckpointError, TrainConfig, load_preset
from ceda.agents.checkpoint import check_signature, load_checkpoint, signature
from ceda.agents.features import GuidanceFeatures, extra_dim
from ceda.agents.replay import JointReplayBuffer
from ceda.agents.train import train
from ceda.env import VecDroneDeliveryEnv
from ceda.env.types import NUM_ACTIONS, Action, PatientStatus
from ceda.errors import ConfigError
from ceda.experiments.evaluate import run_episodes
from tests.conftest import quiet_config
from tests.test_agents import tiny

STEP = {Action.UP: (0, 1), Action.DOWN: (0, -1), Action.LEFT: (-1, 0), Action.RIGHT: (1, 0)}


def hops(free: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """Breadth-first hop distance to ``goal`` over free cells ``free[y, x]``."""
    h, w = free.shape
    d = np.full((h, w), np.iinfo(np.int64).max, np.int64)
    d[goal[1], goal[0]] = 0
    q = deque([goal])
    while q:
        x, y = q.popleft()
        for dx, dy in STEP.values():
            nx, ny = x + dx, y + dy
            if 0 <= nx < w and 0 <= ny < h and free[ny, nx] and d[ny, nx] > d[y, x] + 1:
                d[ny, nx] = d[y, x] + 1
                q.append((nx, ny))
    return d


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), steps=st.integers(0, 30))
def test_guidance_one_hots_are_first_moves_of_shortest_paths(seed, steps):
    """No hazards: the expected-steps field is the hop distance, so every flagged move
    must lower the hop distance to its target by one; inactive slots read all zeros."""
    cfg = quiet_config(width=12, height=12, num_obstacles=20, num_patients=4, n_init=3)
    env = VecDroneDeliveryEnv(2, cfg, seed=seed)
    feats = GuidanceFeatures(cfg.num_patients)
    feats.reset(env)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        a = rng.integers(0, 4, (2, 2))
        env.step(a)
        feats.record(a)
    obs = env.observations
    x = feats.augment(obs, env)
    m, d = cfg.num_patients, cfg.obs_dim
    assert x.shape == (2, 2, d + extra_dim("guidance", m))
    np.testing.assert_array_equal(x[..., :d], obs)  # the paper's floats untouched
    s, r = env.state, cfg.view_radius
    for b in range(2):
        free = ~s.obstacles[b, r : r + cfg.height, r : r + cfg.width]
        for i in range(2):
            px, py = s.pos[b, i]
            blocks = x[b, i, d:].reshape(m + 2, NUM_ACTIONS)
            for j in range(m + 1):
                if j < m and s.status[b, j] != PatientStatus.ACTIVE:
                    assert not blocks[j].any()
                    continue
                goal = tuple(s.roster.cell[b, j]) if j < m else tuple(cfg.landing_zones[i])
                dist = hops(free, goal)
                assert blocks[j].sum() == 1
                move = int(np.argmax(blocks[j]))
                if move == Action.LAND:  # on the cell, or no way there
                    assert (px, py) == goal or dist[py, px] == np.iinfo(np.int64).max
                else:
                    dx, dy = STEP[Action(move)]
                    assert dist[py + dy, px + dx] == dist[py, px] - 1
            prev = blocks[m + 1]
            if steps:
                assert prev.sum() == 1 and int(np.argmax(prev)) == a[b, i]
            else:
                assert not prev.any()


def test_reset_forgets_the_previous_action_of_the_reset_worlds_only():
    cfg = quiet_config(num_patients=2, n_init=1)
    env = VecDroneDeliveryEnv(2, cfg, seed=0, autoreset=False)
    feats = GuidanceFeatures(2)
    feats.reset(env)
    a = np.array([[Action.UP, Action.LEFT], [Action.RIGHT, Action.DOWN]])
    env.step(a)
    feats.record(a)
    obs = env.reset_worlds([1], [7])
    feats.reset(env, np.array([1]))
    prev = feats.augment(obs, env)[..., -NUM_ACTIONS:]
    np.testing.assert_array_equal(prev[0].argmax(-1), a[0])
    assert not prev[1].any()


def guided_tiny(**over) -> TrainConfig:
    guided = dict(preset="guided", episodes=4, num_envs=2, mask_actions=True)
    return tiny(**{**guided, "obs_features": "guidance", **over})


def test_guided_training_stores_the_extras_and_its_checkpoint_plays(tmp_path):
    cfg = guided_tiny()
    res = train(cfg, tmp_path / "run", show_progress=False)
    assert res.counters.updates > 0
    assert cfg.obs_dim == cfg.env.obs_dim + 5 * 3 + 5
    buf = JointReplayBuffer(cfg.buffer_size, 2, cfg.obs_dim)
    buf.load(tmp_path / "run" / "replay.npz")
    k = len(buf)
    prev = buf.obs[:k, :, -NUM_ACTIONS:]
    nxt_prev = buf.next_obs[:k, :, -NUM_ACTIONS:]
    # the next observation carries the action just taken (masking never picks LAND off
    # the zone, so the stored choice is the move sent)
    np.testing.assert_array_equal(nxt_prev.argmax(-1), buf.action[:k])
    assert prev.sum(-1).max() == 1.0
    path = tmp_path / "run" / "checkpoint.pt"
    for execution in ("centralized", "decentralized"):
        policy = CedaPolicy.from_checkpoint(path, cfg.env, execution=execution)
        recs = run_episodes(policy, cfg.env, 2, seed=0)
        assert len(recs) == 2
    # a guided network does not load as a plain one, and the message says why
    plain = signature(cfg.env, tuple(cfg.hidden), cfg.dueling)
    with pytest.raises(CheckpointError, match="obs_features: checkpoint has 'guidance'"):
        check_signature(load_checkpoint(path), plain, path)


def test_guided_preset_is_the_improved_learner_with_masking_and_guidance():
    g, imp = load_preset("guided"), load_preset("improved")
    assert g.obs_features == "guidance" and g.mask_actions and g.action_space == "primitive"
    for f in ("double_dqn", "loss", "num_envs", "hidden", "lr", "batch_size", "gamma"):
        assert getattr(g, f) == getattr(imp, f), f
    assert g.env.reward.abandon == imp.env.reward.abandon
    assert load_preset("paper").obs_features == "none"  # the paper's stays SPEC §6


def test_obs_features_errors_name_the_field():
    with pytest.raises(ConfigError, match="obs_features = 'route' is unknown"):
        TrainConfig(obs_features="route")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="obs_features = guidance applies to action_space"):
        TrainConfig(obs_features="guidance", action_space="targets")


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_give_way_mask_rules_out_collisions_of_two_drones(seed):
    """Any choice among the legal actions, move failures in wind and low signal included:
    two drones never collide, and numpy and torch masks agree."""
    import torch

    from ceda.agents.actions import make_action_space

    cfg = quiet_config(
        width=8,
        height=8,
        landing_zones=((0, 0), (7, 7)),
        num_obstacles=10,
        num_wind_zones=2,
        num_signal_zones=2,
        p_wind=0.5,
    )
    space = make_action_space("primitive", cfg, mask_actions=True, give_way=True)
    env = VecDroneDeliveryEnv(4, cfg, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(150):
        obs = env.observations
        legal = space.legal(obs)
        torch_legal = space.legal_torch(torch.from_numpy(obs))
        np.testing.assert_array_equal(legal, torch_legal.numpy())
        assert legal.any(-1).all()
        choice = np.where(legal, rng.random(legal.shape), -1.0).argmax(-1)
        env.step(choice)
    assert env.state.drone_collisions.sum() == 0
    assert env.state.obstacle_collisions.sum() == 0


def test_without_give_way_random_legal_moves_do_collide():
    """The same walk with the obstacle mask only: the rule above is what prevents them."""
    from ceda.agents.actions import make_action_space

    cfg = quiet_config(width=6, height=6, landing_zones=((0, 0), (5, 5)), num_obstacles=4)
    space = make_action_space("primitive", cfg, mask_actions=True)
    env = VecDroneDeliveryEnv(4, cfg, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(300):
        legal = space.legal(env.observations)
        env.step(np.where(legal, rng.random(legal.shape), -1.0).argmax(-1))
    assert env.state.drone_collisions.sum() > 0


def test_give_way_needs_the_mask():
    with pytest.raises(ConfigError, match="give_way = true needs mask_actions = true"):
        TrainConfig(give_way=True)


def test_no_reversal_training_never_undoes_a_move_unless_forced(tmp_path):
    from ceda.agents.actions import make_action_space

    cfg = guided_tiny(give_way=True, no_reversal=True)
    train(cfg, tmp_path / "run", show_progress=False)
    buf = JointReplayBuffer(cfg.buffer_size, 2, cfg.obs_dim)
    buf.load(tmp_path / "run" / "replay.npz")
    k = len(buf)
    prev = buf.obs[:k, :, -NUM_ACTIONS:]
    back = {Action.UP: Action.DOWN, Action.DOWN: Action.UP, Action.LEFT: Action.RIGHT}
    back[Action.RIGHT] = Action.LEFT
    legal = make_action_space("primitive", cfg.env, True, True, True).legal(buf.obs[:k])
    had = prev.sum(-1) > 0
    undo = np.zeros_like(had)
    for a, r in back.items():
        undo |= (prev.argmax(-1) == a) & (buf.action[:k] == r) & had
    active = buf.active[:k]
    assert (active & had).sum() > 20
    # an undo happens only where it was the one legal move left
    assert (legal[undo & active].sum(-1) == 1).all()
    with pytest.raises(ConfigError, match="no_reversal = true needs mask_actions"):
        TrainConfig(no_reversal=True)
