"""The drivers under the MARL-library interop (NumPy only: no extra needed), and the
world's pause and the decision clock they rely on."""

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
