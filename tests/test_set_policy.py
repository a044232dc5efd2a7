"""The token-set CEDA (issue 16): positioning choices, tokens, the set network, training."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ceda.agents.checkpoint import CheckpointError
from ceda.agents.positions import PositionActions, staging_cells
from ceda.agents.set_network import SetQNetwork
from ceda.agents.set_policy import SetPolicy
from ceda.agents.set_train import SetTrainConfig, train_set
from ceda.agents.worlds import HELD_OUT, WorldDistribution
from ceda.config import EnvConfig, RewardConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.errors import CedaError, ConfigError
from ceda.experiments.evaluate import run_episodes
from tests.conftest import quiet_config


def small(**over) -> EnvConfig:
    base = dict(
        width=14,
        height=14,
        num_obstacles=12,
        num_patients=5,
        n_init=3,
        spawn_interval=15,
        t_max=40,
        horizon=120,
        start_cells=None,
        num_signal_zones=1,
        num_wind_zones=1,
        landing_zones=None,
    )
    return quiet_config(**{**base, **over})


def test_staging_cells_are_the_free_cells_nearest_the_points():
    free = np.ones((9, 9), bool)
    free[4, 4] = False  # the centre is blocked: its nearest free cell wins the tie by index
    cells = staging_cells(free, ((0.5, 0.5), (0.0, 0.0), (1.0, 1.0)))
    assert cells[1] == 0 and cells[2] == 80
    assert free.reshape(-1)[cells[0]] and abs(cells[0] // 9 - 4) + abs(cells[0] % 9 - 4) == 1


def _tokens(b, m, k, p, g):
    return (
        torch.randn(b, 9, generator=g),
        torch.randn(b, m, 11, generator=g),
        torch.rand(b, m, generator=g) > 0.3,
        torch.randn(b, k, 5, generator=g),
        torch.randn(b, p, 7, generator=g),
        torch.ones(b, p, dtype=torch.bool),
    )


@pytest.mark.parametrize("mix", [True, False])
def test_set_network_is_equivariant_over_patients_and_invariant_over_partners(mix):
    torch.manual_seed(0)
    net = SetQNetwork(d=16, heads=2, mix=mix).eval()
    g = torch.Generator().manual_seed(1)
    me, pt, pm, st, pa, pam = _tokens(3, 6, 5, 3, g)
    pm[:, 0] = True
    q = net(me, pt, pm, st, pa, pam)
    assert q.shape == (3, 6 + 5 + 2)
    perm = torch.tensor([3, 1, 5, 0, 2, 4])
    q_perm = net(me, pt[:, perm], pm[:, perm], st, pa, pam)
    torch.testing.assert_close(q_perm[:, :6], q[:, :6][:, perm], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(q_perm[:, 6:], q[:, 6:], atol=1e-5, rtol=1e-5)
    q_part = net(me, pt, pm, st, pa[:, [2, 0, 1]], pam)
    torch.testing.assert_close(q_part, q, atol=1e-5, rtol=1e-5)
    # a masked (padding) patient changes nothing else
    pt2 = pt.clone()
    pt2[~pm] = 99.0
    q_pad = net(me, pt2, pm, st, pa, pam)
    torch.testing.assert_close(q_pad[:, 6:], q[:, 6:], atol=1e-5, rtol=1e-5)
    # other sizes fit the same weights
    assert net(*_tokens(2, 20, 5, 7, g)).shape == (2, 27)


@pytest.mark.parametrize(("n", "m"), [(1, 4), (3, 6), (5, 9)])
def test_any_fleet_and_roster_fly_without_collisions(n, m):
    cfg = small(num_drones=n, num_patients=m)
    torch.manual_seed(n)
    policy = SetPolicy(SetQNetwork(d=16, heads=2), epsilon=0.5, seed=n)
    recs = run_episodes(policy, cfg, 3, seed=100_000, num_envs=3)
    assert all(r["drone_collisions"] == 0 for r in recs)
    assert all(0.0 <= r["eta"] <= 1.0 for r in recs if r["eta"] is not None)


def test_same_seed_same_episode_and_decentralized_equals_centralized_without_loss():
    cfg = small(num_drones=3, p_fail=0.0)
    torch.manual_seed(0)
    net = SetQNetwork(d=16, heads=2)
    a = run_episodes(SetPolicy(net), cfg, 2, seed=7, num_envs=2)
    b = run_episodes(SetPolicy(net), cfg, 2, seed=7, num_envs=2)
    c = run_episodes(SetPolicy(net, execution="decentralized"), cfg, 2, seed=7, num_envs=2)
    assert a == b == c


def test_decentralized_partners_go_stale_under_message_loss():
    cfg = small(num_drones=2, p_fail=1.0, num_signal_zones=3, signal_radius=6)
    env = VecDroneDeliveryEnv(1, cfg, seed=3, autoreset=False)
    env.reset(seed=3)
    policy = SetPolicy(SetQNetwork(d=16, heads=2), execution="decentralized")
    policy.reset(env)
    briefed = env.state.pos[0, 1, 1] * cfg.width + env.state.pos[0, 1, 0]
    for _ in range(30):
        env.step(policy.act(env.observations, env))
    # every message was lost: drone 0 still knows drone 1 where the briefing left it
    assert policy.messages_lost == policy.messages_sent > 0
    assert policy.view is not None and policy.view.cell[0, 0, 1] == briefed
    assert policy.view.cell[0, 1, 1] == env.state.pos[0, 1, 1] * cfg.width + env.state.pos[0, 1, 0]


def test_hold_keeps_the_cell_and_a_stage_is_reached():
    cfg = small(
        num_drones=1,
        landing_zones=((0, 0),),
        num_obstacles=0,
        n_init=0,
        spawn_interval=10_000,
        num_signal_zones=0,
        num_wind_zones=0,
        horizon=60,
    )
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    env.reset(seed=0)
    space = PositionActions(cfg.num_patients, 0.2)
    space.reset(env)
    stage = space.m + 1  # the centre's staging cell
    decided = np.array([True])
    for _ in range(30):
        env.step(space.to_moves(np.array([[stage]]), env, decided))
        decided = np.array([False])
    cell = env.state.pos[0, 0, 1] * cfg.width + env.state.pos[0, 0, 0]
    target = space.stages[0, 0]
    assert (
        abs(cell // cfg.width - target // cfg.width) + abs(cell % cfg.width - target % cfg.width)
        <= 1
    )
    anchor = cell
    env.step(space.to_moves(np.array([[space.hold]]), env, np.array([True])))
    for _ in range(10):
        env.step(space.to_moves(np.array([[space.hold]]), env, np.array([False])))
        c = env.state.pos[0, 0, 1] * cfg.width + env.state.pos[0, 0, 0]
        assert (
            abs(c // cfg.width - anchor // cfg.width) + abs(c % cfg.width - anchor % cfg.width) <= 1
        )
    assert not env.state.landed[0, 0]


def test_bad_choices_and_bad_config_name_the_value():
    cfg = small()
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    env.reset(seed=0)
    space = PositionActions(cfg.num_patients, 0.2)
    space.reset(env)
    with pytest.raises(CedaError, match=r"in \[0, 11\].*range \[0, 99\]"):
        space.to_moves(np.array([[0, 99]]), env, np.array([True]))
    with pytest.raises(ConfigError, match="num_envs = 0"):
        SetTrainConfig(num_envs=0)
    with pytest.raises(CedaError, match="ablation group 'colour'"):
        SetPolicy(SetQNetwork(d=16, heads=2), ablate=["colour"])


def test_world_distribution_is_seeded_and_held_out_grid_lies_outside_it():
    d = WorldDistribution()
    r = RewardConfig()
    a = [d.sample(np.random.default_rng(5), r) for _ in range(1)]
    b = [d.sample(np.random.default_rng(5), r) for _ in range(1)]
    assert a == b
    ranges = {
        "t_max": d.t_max,
        "spawn_interval": d.spawn_interval,
        "p_fail": d.p_fail,
        "num_drones": d.num_drones,
        "width": d.size,
    }
    for name, (_, fields) in HELD_OUT.items():
        outside = [
            k for k, v in fields.items() if k in ranges and not ranges[k][0] <= v <= ranges[k][1]
        ]
        assert outside, f"{name} changes nothing outside the training ranges"


def tiny_set_config() -> SetTrainConfig:
    """A token-set run of two 2-episode rounds on 12-14 cell worlds (seconds)."""
    dist = WorldDistribution(
        num_drones=(2, 2),
        num_patients=(4, 5),
        size=(12, 14),
        n_init=(2, 3),
        spawn_interval=(10, 20),
        t_max=(30, 40),
        p_paper=0.0,
    )
    return SetTrainConfig(
        rounds=2,
        num_envs=2,
        d=16,
        heads=2,
        learning_starts=16,
        batch_size=16,
        buffer_size=500,
        eval_every=2,
        eval_episodes=1,
        distribution=dist,
    )


def test_train_set_runs_logs_checkpoints_and_resumes(tmp_path):
    cfg = tiny_set_config()
    import ceda.agents.set_train as st

    st.VALIDATION = ("baseline",)
    try:
        c = train_set(cfg, tmp_path / "run")
        assert c.rounds_done == 2 and c.rows > 0 and c.updates > 0
        rows = list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
        assert len(rows) == 4 and {int(r["round"]) for r in rows} == {1, 2}
        policy = SetPolicy.from_checkpoint(tmp_path / "run" / "best.pt")
        assert policy.net.d == 16
        # --policy PATH takes it for any world, in both execution modes
        from ceda.policies.resolve import resolve_policy

        other = resolve_policy(
            str(tmp_path / "run" / "best.pt"), small(num_drones=3), "decentralized"
        )
        assert isinstance(other, SetPolicy) and other.execution == "decentralized"
        recs = run_episodes(other, small(num_drones=3), 1, seed=0, num_envs=1)
        assert recs[0]["drone_collisions"] == 0
        json.loads((tmp_path / "run" / "config.json").read_text())
        c2 = train_set(
            cfg.__class__(**{**cfg.__dict__, "rounds": 3}), tmp_path / "run", resume=True
        )
        assert c2.rounds_done == 3 and c2.updates > c.updates
        # a fine-tuning run starts from best.pt, scores it at round 0 and keeps its digest
        from ceda.experiments.definitions import file_digest

        best = tmp_path / "run" / "best.pt"
        fine = cfg.__class__(**{**cfg.__dict__, "rounds": 1, "init": str(best)})
        train_set(fine, tmp_path / "fine")
        init = json.loads((tmp_path / "fine" / "init.json").read_text())
        assert init == {"init": str(best), "sha256_16": file_digest(best)}
        evals = list(csv.DictReader((tmp_path / "fine" / "eval.csv").open()))
        assert [int(r["round"]) for r in evals] == [0, 1]
    finally:
        st.VALIDATION = (*st.HARD_SCENARIOS, "baseline")
    with pytest.raises(CheckpointError, match="not a token-set"):
        from ceda.agents.checkpoint import save_checkpoint

        save_checkpoint(tmp_path / "other.pt", {"model": {}, "config": {}, "signature": {}})
        SetPolicy.from_checkpoint(tmp_path / "other.pt")


def test_v2_worlds_cover_overload_and_calm_and_keep_v1_draws():
    from ceda.agents.worlds import DISTRIBUTIONS

    r = RewardConfig()
    v1 = [WorldDistribution().sample(np.random.default_rng(7), r) for _ in range(3)]
    assert v1 == [DISTRIBUTIONS["v1"].sample(np.random.default_rng(7), r) for _ in range(3)]
    rng = np.random.default_rng(0)
    worlds = [DISTRIBUTIONS["v2"].sample(rng, r) for _ in range(600)]
    load = np.array([w.spawn_interval * w.num_drones for w in worlds])
    assert (load <= 20).any()  # surge's load (a spawn every 10 steps for 2 drones)
    assert sum(w.spawn_interval >= 100 and w.t_max >= 200 for w in worlds) >= 10
    # no drawn world reaches a held-out value on the field that point changes
    for name, (_, fields) in HELD_OUT.items():
        hit = [
            w
            for w in worlds
            if all(getattr(w, k) == v for k, v in fields.items() if k != "num_obstacles")
        ]
        assert not hit, name


def test_a_saved_set_config_is_read_back_whole(tmp_path):
    import dataclasses
    import json

    from ceda.agents.worlds import DISTRIBUTIONS
    from ceda.config import from_dict

    cfg = SetTrainConfig(minutes=5.0, distribution=DISTRIBUTIONS["v2"])
    path = tmp_path / "config.json"
    path.write_text(json.dumps(dataclasses.asdict(cfg)))
    assert from_dict(SetTrainConfig, json.loads(path.read_text())) == cfg


def test_train_set_names_an_unknown_world_distribution(tmp_path):
    from typer.testing import CliRunner

    from ceda.cli.main import app

    result = CliRunner().invoke(app, ["train-set", "--out", str(tmp_path / "r"), "--worlds", "v9"])
    assert result.exit_code == 2
    assert "--worlds 'v9' is unknown: choose one of v1, v2, v3" in result.output


def test_init_starts_a_run_from_a_checkpoint_and_a_misfit_names_the_size(tmp_path):
    from ceda.agents.checkpoint import save_checkpoint
    from ceda.agents.set_policy import set_payload
    from ceda.agents.set_train import start_from

    torch.manual_seed(3)
    donor = SetQNetwork(16, 2, False)
    save_checkpoint(tmp_path / "donor.pt", set_payload(donor, {}))
    net = SetQNetwork(16, 2, False)
    assert not torch.equal(net.state_dict()["me.0.weight"], donor.state_dict()["me.0.weight"])
    start_from(net, tmp_path / "donor.pt")
    for k, v in donor.state_dict().items():
        assert torch.equal(net.state_dict()[k], v), k
    with pytest.raises(CheckpointError, match="d: checkpoint has 16, config needs 32"):
        start_from(SetQNetwork(32, 2, False), tmp_path / "donor.pt")
    save_checkpoint(tmp_path / "other.pt", {"model": {}, "config": {}, "signature": {}})
    with pytest.raises(CheckpointError, match="not a token-set"):
        start_from(net, tmp_path / "other.pt")
    with pytest.raises(ConfigError, match=r"eps_start = 1.5 is out of range \[0, 1\]"):
        SetTrainConfig(eps_start=1.5)


def test_v3_worlds_add_overload_and_no_calm_worlds():
    from ceda.agents.worlds import DISTRIBUTIONS

    r = RewardConfig()
    rng = np.random.default_rng(1)
    worlds = [DISTRIBUTIONS["v3"].sample(rng, r) for _ in range(400)]
    load = np.array([w.spawn_interval * w.num_drones for w in worlds])
    assert (load <= 30).mean() > 0.2 and (load <= 20).any()
    # the only slow-spawn worlds are the paper's own (8 patients, t_max 250): no calm ones
    slow = [w for w in worlds if w.spawn_interval >= 60]
    assert slow and all(w.num_patients == 8 and w.t_max == 250 for w in slow)
    for name, (_, fields) in HELD_OUT.items():  # the held-out grid stays unseen
        hit = [
            w
            for w in worlds
            if all(getattr(w, k) == v for k, v in fields.items() if k != "num_obstacles")
        ]
        assert not hit, name


@settings(max_examples=60, deadline=None)
@given(st.integers(3, 9), st.integers(3, 9), st.integers(0, 2**31 - 1), st.floats(0.0, 0.9))
def test_nearest_calm_is_a_calm_cell_at_the_least_manhattan_distance(h, w, seed, p):
    from ceda.agents.positions import nearest_calm

    calm = np.random.default_rng(seed).random((h, w)) > p
    out = nearest_calm(calm)
    ys, xs = np.divmod(np.arange(h * w), w)
    if not calm.any():
        assert (out == np.arange(h * w)).all()
        return
    cy, cx = np.nonzero(calm)
    best = (np.abs(xs[:, None] - cx[None]) + np.abs(ys[:, None] - cy[None])).min(1)
    oy, ox = np.divmod(out, w)
    assert calm.reshape(-1)[out].all()
    assert ((np.abs(ox - xs) + np.abs(oy - ys)) == best).all()


def test_calm_stages_wait_out_of_the_wind_and_the_checkpoint_says_so(tmp_path):
    cfg = small(num_drones=2, num_wind_zones=2, wind_radius=2, horizon=90)
    net = SetQNetwork(d=16, heads=2)
    policy = SetPolicy(net, calm_stages=True)
    env = VecDroneDeliveryEnv(3, cfg, seed=[3, 4, 5], autoreset=False)
    policy.reset(env)
    r, waited = cfg.view_radius, 0
    obs = env.observations
    for _ in range(80):
        moves = policy.act(obs, env)
        space = policy.space
        assert space is not None and space.follower is not None
        s = env.state
        wind = s.wind[:, r : r + cfg.height, r : r + cfg.width].reshape(3, -1)
        calm = ~wind & ~s.obstacles[:, r : r + cfg.height, r : r + cfg.width].reshape(3, -1)
        cells = space.follower.extra_cells
        # every staging and hold cell the follower flies to is calm where the map has one
        assert np.take_along_axis(calm, cells, 1)[calm.any(1)].all()
        waited += int((policy.choice >= cfg.num_patients).sum())
        obs = env.step(moves).obs
    assert waited > 0
    # off by default, and a trained checkpoint carries the setting it was trained with
    assert not SetPolicy(net).calm_stages
    from ceda.agents.checkpoint import save_checkpoint
    from ceda.agents.set_policy import set_payload

    save_checkpoint(tmp_path / "c.pt", set_payload(net, {"calm_stages": True, "home_waits": True}))
    loaded = SetPolicy.from_checkpoint(tmp_path / "c.pt")
    assert loaded.calm_stages and loaded.home_waits
    save_checkpoint(tmp_path / "p.pt", set_payload(net, {}))
    plain = SetPolicy.from_checkpoint(tmp_path / "p.pt")
    assert not plain.calm_stages and not plain.home_waits


@pytest.mark.parametrize("home_waits", [False, True])
def test_a_refused_landing_holds_here_or_waits_by_the_zone(home_waits):
    cfg = small(
        num_drones=1,
        landing_zones=((0, 0),),
        num_obstacles=0,
        n_init=0,
        spawn_interval=10_000,  # patients always still to come: "land" is refused
        num_signal_zones=0,
        num_wind_zones=0,
        horizon=80,
    )
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    env.reset(seed=0)
    space = PositionActions(cfg.num_patients, 0.2, home_waits=home_waits)
    space.reset(env)
    start = env.state.pos[0, 0].copy()
    decided = np.array([True])
    for _ in range(40):
        env.step(space.to_moves(np.array([[space.land]]), env, decided))
        decided = np.array([False])
    assert not env.state.landed[0, 0]
    pos = env.state.pos[0, 0]
    if home_waits:
        assert abs(pos[0]) + abs(pos[1]) <= 1  # hovering by the zone at (0, 0)
    else:
        assert abs(pos[0] - start[0]) + abs(pos[1] - start[1]) <= 1  # kept its cell
