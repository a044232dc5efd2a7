"""Target choices (``action_space = "targets"``): legality, flying them, training on them."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from ceda.agents import CedaPolicy, CheckpointError, TrainConfig
from ceda.agents.actions import TargetActions, make_action_space, num_outputs
from ceda.agents.checkpoint import check_signature, load_checkpoint
from ceda.agents.replay import JointReplayBuffer
from ceda.agents.train import ExplorationHold, run_signature, train
from ceda.env import VecDroneDeliveryEnv
from ceda.env.observation import ObservationLayout
from ceda.env.types import Action, PatientStatus
from ceda.errors import CedaError, ConfigError
from tests.conftest import clear_patients, place_patient, quiet_config
from tests.test_agents import tiny


def quiet_env(**over) -> VecDroneDeliveryEnv:
    env = VecDroneDeliveryEnv(1, quiet_config(**over), seed=0, autoreset=False)
    clear_patients(env)
    return env


def test_a_patient_slot_is_legal_exactly_while_its_patient_is_active():
    env = VecDroneDeliveryEnv(4, quiet_config(num_patients=4, n_init=2, spawn_interval=5), seed=3)
    space = TargetActions(env.layout)
    assert space.n == num_outputs("targets", 4) == 6
    obs = env.observations
    for _ in range(30):
        legal = space.legal(obs)
        active = env.state.status == PatientStatus.ACTIVE  # [B, M]
        np.testing.assert_array_equal(legal[..., :4], np.repeat(active[:, None], 2, axis=1))
        assert legal[..., 4].all()  # wait is always legal
        # land: only with no patient waiting (the batteries are full here)
        np.testing.assert_array_equal(legal[..., 5], ~legal[..., :4].any(-1))
        torch.testing.assert_close(
            space.legal_torch(torch.from_numpy(obs)), torch.from_numpy(legal)
        )
        obs = env.step(space.to_moves(np.full((4, 2), 5), env)).obs


def test_land_turns_legal_when_the_battery_runs_low_with_patients_waiting():
    env = quiet_env()
    place_patient(env, 0, 6, 3)
    env.state.battery[0] = (50.0, 10.0)  # b_low is 20
    env.step(np.array([[int(Action.UP), int(Action.UP)]]))
    legal = TargetActions(env.layout, low_battery=0.2).legal(env.observations)
    assert legal[0, :, 0].all()  # the patient is active
    assert legal[0, :, 3].tolist() == [False, True]  # only the low drone may land


def test_the_failsafe_sends_a_drone_home_whatever_the_network_chooses():
    env = quiet_env()
    place_patient(env, 0, 9, 0)  # east, away from drone 0's zone at (0, 0)
    env.state.status[0, 1] = PatientStatus.EXPIRED
    space = TargetActions(env.layout)
    space.reset(env)
    for _ in range(5):
        env.step(space.to_moves(np.array([[0, space.wait]]), env))
    assert env.state.pos[0, 0].tolist() == [5, 0]
    env.state.battery[0, 0] = 1.5  # no longer covers 5 steps home with the reserve
    for _ in range(8):
        res = env.step(space.to_moves(np.array([[0, space.wait]]), env))
        if res.terminated[0] or env.state.landed[0, 0]:
            break
    assert env.state.landed[0, 0] and env.state.pos[0, 0].tolist() == [0, 0]
    assert env.state.status[0, 0] == PatientStatus.ACTIVE  # abandoned: the battery ruled


def test_choosing_a_patient_flies_the_shortest_way_and_delivers():
    env = quiet_env()
    place_patient(env, 0, 6, 3)
    space = TargetActions(env.layout)
    space.reset(env)
    choice = np.array([[0, space.wait]])
    for step in range(1, 20):  # noqa: B007 - read after the loop
        env.step(space.to_moves(choice, env))
        if env.state.status[0, 0] == PatientStatus.DELIVERED:
            break
    assert step == 6 + 3  # Manhattan distance from (0, 0): no obstacles, no hazards
    assert env.state.drone_collisions[0] == 0


def test_wait_hovers_by_the_zone_and_land_lands_there():
    env = quiet_env()
    space = TargetActions(env.layout)
    space.reset(env)
    zones = env.zones
    for _ in range(12):
        env.step(space.to_moves(np.array([[space.wait, space.wait]]), env))
        far = np.abs(env.state.pos[0] - zones).sum(axis=1)
        assert (far <= 1).all() and not env.state.landed.any()
    # patients still to come: "land" is flown as "wait"
    for _ in range(4):
        env.step(space.to_moves(np.array([[space.land, space.land]]), env))
    assert not env.state.landed.any()
    env.state.status[0] = PatientStatus.EXPIRED  # none to come: "land" lands
    for _ in range(3):
        res = env.step(space.to_moves(np.array([[space.land, space.land]]), env))
        if res.terminated[0]:
            break
    assert env.state.landed[0].all()
    assert (env.state.pos[0] == zones).all() and env.state.invalid_landings[0] == 0


def test_two_drones_sent_to_one_patient_never_collide():
    env = quiet_env(landing_zones=((0, 5), (9, 5)))
    place_patient(env, 0, 5, 5)
    space = TargetActions(env.layout)
    space.reset(env)
    for _ in range(12):  # slot 0 stays chosen after the delivery: flown as "wait"
        env.step(space.to_moves(np.array([[0, 0]]), env))
    assert env.state.status[0, 0] == PatientStatus.DELIVERED
    assert env.state.drone_collisions[0] == 0 and env.state.invalid_landings[0] == 0
    far = np.abs(env.state.pos[0] - env.zones).sum(axis=1)
    assert (far <= 1).all()  # both went back to wait by their zones


def test_bad_target_choices_are_refused_by_name():
    env = quiet_env()
    space = TargetActions(env.layout)
    with pytest.raises(CedaError, match=r"in \[0, 3\].*range \[0, 7\]"):
        space.to_moves(np.array([[0, 7]]), env)
    with pytest.raises(CedaError, match="action_space 'moves' is unknown"):
        make_action_space("moves", env.cfg)


def test_config_refuses_unknown_action_spaces_and_mask_with_targets():
    with pytest.raises(ConfigError, match="action_space = 'moves' is unknown"):
        TrainConfig(action_space="moves")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="mask_actions = true applies to action_space"):
        TrainConfig(action_space="targets", mask_actions=True)
    with pytest.raises(ConfigError, match=r"explore_hold = 0.5 is out of range"):
        TrainConfig(explore_hold=0.5)


def test_an_exploration_hold_repeats_its_choice_until_it_turns_illegal():
    rng = np.random.default_rng(0)
    hold = ExplorationHold(1, 2, mean=1000.0)
    legal = np.ones((1, 2, 4), dtype=bool)
    first, explore = hold.choose(np.array([[1, 2]]), np.array([[True, False]]), legal, rng)
    assert explore.tolist() == [[True, False]] and first[0, 0] == 1
    for _ in range(5):  # held whatever the new draws say, even on greedy steps
        again, explore = hold.choose(np.array([[3, 3]]), np.array([[False, False]]), legal, rng)
        assert again[0, 0] == 1 and explore.tolist() == [[True, False]]
    legal[0, 0, 1] = False  # the held target is gone: the hold ends
    _, explore = hold.choose(np.array([[3, 3]]), np.array([[False, False]]), legal, rng)
    assert explore.tolist() == [[False, False]]


def tiny_targets(**over) -> TrainConfig:
    """The learner tests' tiny run (tests/test_agents.py), on target choices."""
    env = quiet_config(num_patients=2, n_init=2, horizon=30, num_obstacles=4).to_dict()
    return tiny(action_space="targets", explore_hold=5.0, episodes=4, env=env, **over)


def test_training_on_target_choices_stores_only_legal_choices_and_reloads(tmp_path):
    cfg = tiny_targets()
    res = train(cfg, tmp_path / "run", show_progress=False)
    assert res.counters.updates > 0
    buf = JointReplayBuffer(cfg.buffer_size, 2, cfg.env.obs_dim)
    buf.load(tmp_path / "run" / "replay.npz")
    k = len(buf)
    space = TargetActions(ObservationLayout.from_config(cfg.env))
    legal = space.legal(buf.obs[:k])
    chosen = np.take_along_axis(legal, buf.action[:k, :, None], axis=2)[..., 0]
    assert chosen[buf.active[:k]].all()
    assert buf.action[:k].max() < space.n
    rows = list(csv.DictReader((tmp_path / "run" / "episodes.csv").open()))
    assert all(float(r["obstacle_collisions"]) == 0 for r in rows)
    # the checkpoint knows its action space: the policy flies target choices again
    pol = CedaPolicy.from_checkpoint(tmp_path / "run" / "best.pt", cfg.env)
    assert pol.action_space == "targets"
    env = VecDroneDeliveryEnv(2, cfg.env, seed=0, autoreset=False)
    pol.reset(env)
    actions = pol.act(env.observations, env)
    assert actions.shape == (2, 2) and actions.max() <= int(Action.LAND)
    # a primitive-action world cannot take it: the outputs differ
    primitive = cfg.replace(action_space="primitive")
    with pytest.raises(CheckpointError, match="num_actions: checkpoint has 4, config needs 5"):
        check_signature(
            load_checkpoint(tmp_path / "run" / "best.pt"),
            run_signature(primitive),
            tmp_path / "run" / "best.pt",
        )


def test_random_target_choices_never_collide_even_where_moves_fail():
    # a crowded small world with wind and low-signal zones: moves fail at random, drones
    # meet often, and random legal targets send them across each other's paths
    cfg = quiet_config(
        width=8, height=8, num_obstacles=6, num_drones=3, landing_zones=((0, 0), (7, 7), (0, 7)),
        num_patients=3, n_init=3, spawn_interval=20, num_wind_zones=2, num_signal_zones=2,
        p_wind=0.5, p_fail=0.5, horizon=60,
    )  # fmt: skip
    env = VecDroneDeliveryEnv(8, cfg, seed=11)
    space = TargetActions(env.layout)
    space.reset(env)
    rng = np.random.default_rng(0)
    collisions = moved = 0
    for _ in range(240):
        legal = space.legal(env.observations)
        choice = np.where(legal, rng.random(legal.shape), -1.0).argmax(-1)
        before = env.state.pos.copy()
        res = env.step(space.to_moves(choice, env))
        moved += int((env.state.pos != before).any(-1).sum())
        ended = np.flatnonzero(res.terminated | res.truncated)
        collisions += sum(res.info["metrics"][w]["drone_collisions"] for w in ended)
        space.reset(env, ended)
    assert collisions == 0
    assert moved > 1000  # the drones did fly


def test_a_decision_held_for_k_steps_is_one_transition_with_discount_gamma_k():
    from ceda.agents.replay import DecisionFolder

    g = 0.9
    f = DecisionFolder(g, num_envs=1, num_drones=2, obs_dim=1)
    obs = [np.full((1, 2, 1), float(t), np.float32) for t in range(6)]
    r = [np.array([[1.0, 2.0]]) * (t + 1) for t in range(5)]
    no = np.zeros((1, 2), bool)
    act = np.array([[3, 4]])
    out = []
    for t, decided in enumerate([True, False, False, True, False]):
        end = np.array([t == 4])
        ready = f.push(obs[t], act + t, r[t], obs[t + 1], no, ~no, np.array([t == 4]), end,
                       decided=np.array([decided]))  # fmt: skip
        out.append(ready)
    first = out[3]  # closed when the world decided again at t = 3
    assert first["action"].tolist() == [[3, 4]]
    np.testing.assert_allclose(first["reward"][0], [1 + g * 2 + g**2 * 3, 2 + g * 4 + g**2 * 6])
    assert first["discount"][0] == pytest.approx(g**3) and first["next_obs"][0, 0, 0] == 3.0
    assert not first["done"].any() and not first["terminal"][0]
    last = out[4]  # the episode's end closes the one pending since t = 3, terminal
    assert last["action"].tolist() == [[6, 7]] and last["discount"][0] == pytest.approx(g**2)
    np.testing.assert_allclose(last["reward"][0], [4 + g * 5, 8 + g * 10])
    assert last["terminal"][0] and last["next_obs"][0, 0, 0] == 5.0
    assert all(not o for o in out[:3])


def test_deciding_every_step_folds_like_one_step_transitions():
    from ceda.agents.replay import DecisionFolder, NStepFolder

    # the same transitions; a decision's closes one step later (at the next decision)
    rng = np.random.default_rng(1)
    a, b = DecisionFolder(0.99, 3, 2, 4), NStepFolder(1, 0.99, 3, 2, 4)
    xs, ys = [], []
    for t in range(12):
        o, o2 = rng.random((3, 2, 4), np.float32), rng.random((3, 2, 4), np.float32)
        act, r = rng.integers(0, 5, (3, 2)), rng.random((3, 2))
        done, active = rng.random((3, 2)) < 0.1, rng.random((3, 2)) < 0.9
        end = (rng.random(3) < 0.2) | (t == 11)
        term = end & (rng.random(3) < 0.5)  # a termination ends the episode
        # the next step's observation is this one's next_obs (as in the trainer)
        xs.append(a.push(o, act, r, o2, done, active, term, end, decided=np.ones(3, bool)))
        ys.append(b.push(o, act, r, o2, done, active, term, end))

    def cat(parts: list, key: str) -> np.ndarray:
        return np.concatenate([p[key] for p in parts if p])

    kx, ky = np.argsort(cat(xs, "reward")[:, 0]), np.argsort(cat(ys, "reward")[:, 0])
    for k in ("obs", "action", "reward", "done", "active", "discount", "terminal"):
        np.testing.assert_allclose(cat(xs, k)[kx], cat(ys, k)[ky], rtol=1e-6)


def test_the_decision_clock_decides_on_events_and_holds_otherwise():
    from ceda.agents.actions import DecisionClock

    clock = DecisionClock(every=3)
    legal = np.ones((2, 2, 4), bool)
    assert clock.due(legal).tolist() == [True, True]  # the first step
    assert clock.hold(np.array([True, True]), np.array([[1, 2], [3, 0]])).tolist() == [
        [1, 2], [3, 0],
    ]  # fmt: skip
    assert clock.due(legal).tolist() == [False, False]
    held = clock.hold(np.array([False, False]), np.zeros((2, 2), np.int64))
    assert held.tolist() == [[1, 2], [3, 0]]  # kept
    legal[1, 0, 0] = False  # world 1: a patient left (not the held one)
    assert clock.due(legal).tolist() == [False, True]
    assert clock.due(legal).tolist() == [True, False]  # world 0: 3 steps since it decided
    legal[0, 0, 1] = False  # world 0's held choice 1 turned illegal
    due = clock.due(legal)
    assert due[0]
    clock.hold(due, np.array([[0, 2], [3, 0]]))  # world 0 picks a legal choice
    clock.reset(np.array([1]))
    assert clock.due(legal).tolist() == [False, True]  # a restarted world decides
