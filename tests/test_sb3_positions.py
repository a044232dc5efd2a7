"""SB3 PPO on CEDA-set's choices and tokens (examples/sb3_positions.py): the PettingZoo
wrapper, its decision timing, illegal choices, and a few PPO steps."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("supersuit")

import torch
from pettingzoo.test import parallel_api_test
from stable_baselines3 import PPO

from ceda import EnvConfig
from ceda.agents.tokens import F_ME, F_PATIENT, PartnerView, tokens
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sb3_positions.py"


def _load_example():
    spec = importlib.util.spec_from_file_location("sb3_positions", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


ex = _load_example()
SMALL = EnvConfig.scenario("small").replace(
    horizon=60, num_patients=3, n_init=2, reward=ex.TRAIN_REWARD
)
TINY_PPO = {"n_steps": 16, "batch_size": 32, "n_epochs": 1}


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _play(env, seed: int, pick) -> tuple[list[np.ndarray], dict]:
    obs, infos = env.reset(seed=seed)
    seen = [np.stack([obs[a] for a in env.possible_agents])]
    while env.agents:
        obs, _, _, _, infos = env.step({a: pick(a, infos[a]) for a in env.agents})
        seen.append(np.stack([obs[a] for a in env.possible_agents]))
    return seen, infos


@pytest.mark.parametrize("decide", ["events", "every"])
def test_parallel_api(decide: str):
    parallel_api_test(ex.PositionsParallelEnv(SMALL, decide=decide), num_cycles=100)


def test_spaces_and_observation_layout():
    env = ex.PositionsParallelEnv(SMALL)
    m, a = SMALL.num_patients, SMALL.num_patients + 7
    assert env.action_space("drone_0").n == a
    assert env.observation_space("drone_1").shape == (ex.obs_dim(SMALL),)
    obs, infos = env.reset(seed=3)
    d = env.driver
    t = tokens(env.core, d.space, PartnerView.truth(env.core, d.choice))
    for i, agent in enumerate(env.possible_agents):
        o = obs[agent]
        assert np.allclose(o[:F_ME], t.me[0, i])
        patients = o[F_ME : F_ME + m * F_PATIENT].reshape(m, F_PATIENT)
        assert np.allclose(patients, np.clip(t.patients[0, i], -4, 4))  # slot j = patient j
        assert np.array_equal(o[-a:], infos[agent]["action_mask"])  # the legal choices last
        # active patients are legal targets, inactive ones are not
        assert np.array_equal(o[-a:][:m].astype(bool), t.patient_mask[0, i])


def test_one_step_flies_to_the_next_decision():
    env = ex.PositionsParallelEnv(SMALL)
    flown = []

    def hold(agent: str, info: dict) -> int:
        if agent == "drone_0" and "world_steps" in info:
            flown.append(info["world_steps"])
        return SMALL.num_patients  # hold

    _, infos = _play(env, 0, hold)
    flown.append(infos["drone_0"]["world_steps"])
    assert all(1 <= k <= ex.DECIDE_EVERY for k in flown)
    assert sum(flown) == infos["drone_0"]["metrics"]["steps"]
    assert max(flown) == ex.DECIDE_EVERY  # held choices last up to the clock's interval


def test_every_mode_decides_every_world_step():
    env = ex.PositionsParallelEnv(SMALL, decide="every")
    env.reset(seed=0)
    _, _, _, _, infos = env.step(dict.fromkeys(env.agents, SMALL.num_patients))
    assert infos["drone_0"]["world_steps"] == 1


def test_illegal_choices_fly_as_hold():
    m = SMALL.num_patients

    def illegal(agent: str, info: dict) -> int:
        mask = info["action_mask"]
        bad = np.flatnonzero(mask == 0)
        return int(bad[0]) if len(bad) else m  # an inactive patient or a refused landing

    a, ia = _play(ex.PositionsParallelEnv(SMALL), 5, illegal)
    b, ib = _play(ex.PositionsParallelEnv(SMALL), 5, lambda agent, info: m)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert ia["drone_0"]["metrics"] == ib["drone_0"]["metrics"]


def test_wrapper_and_batched_policy_play_the_same_episodes():
    model = PPO("MlpPolicy", ex.make_vec_env(SMALL, 1, seed=0), device="cpu", seed=None)
    env = ex.PositionsParallelEnv(SMALL)
    one = []
    for s in (0, 1, 2):
        obs, _ = env.reset(seed=s)
        infos: dict = {}
        while env.agents:
            batch = np.stack([obs[a] for a in env.possible_agents])
            act, _ = model.predict(batch, deterministic=True)
            obs, _, _, _, infos = env.step(dict(zip(env.possible_agents, act.tolist())))
        one.append(infos["drone_0"]["metrics"])
    # two batched worlds, the third episode on a reset world
    assert run_episodes(ex.SB3PositionPolicy(model, SMALL), SMALL, 3, 0, 2) == one


def test_fixed_slots_fit_one_world_only():
    model = PPO("MlpPolicy", ex.make_vec_env(SMALL, 1, seed=0), device="cpu")
    with pytest.raises(CedaError, match="num_patients = 4"):
        ex.SB3PositionPolicy(model, SMALL.replace(num_patients=4))


def test_ppo_trains_on_a_world_step_budget(tmp_path: Path):
    args = argparse.Namespace(
        world_steps=300,
        seed=0,
        copies=2,
        decide="events",
        out=tmp_path,
        val_every=150,
        val_episodes=2,
        val_seed=100_000,
    )
    model, cb = ex.train(SMALL, args, verbose=False, hyperparams=TINY_PPO)
    assert 300 <= cb.world_steps < 300 + 2 * ex.DECIDE_EVERY * 2  # stops at the budget
    assert model.num_timesteps > 64  # at least one rollout of 2 copies x 2 drones x 16
    assert cb.rows[0]["world_steps"] >= 150 and len(cb.rows) >= 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.zip", "model.zip", "validation.csv"]
    best = PPO.load(tmp_path / "best.zip", device="cpu")
    recs = run_episodes(ex.SB3PositionPolicy(best, SMALL), SMALL, 2, 100_000, 2)
    assert max(r["eta"] for r in recs) <= 1.0
    assert np.isclose(np.mean([r["eta"] for r in recs]), cb.best_eta)  # best.zip is the best


class _SlotModel:
    """A stand-in for an SB3 model: serve the active patient with the largest score of its
    own features (equivariant: it follows the patient, not the slot), or, with ``first``, the
    first active slot (tied to the slot order); hold when none is active."""

    def __init__(self, cfg: EnvConfig, first: bool) -> None:
        from gymnasium import spaces

        self.m, self.first = cfg.num_patients, first
        self.observation_space = spaces.Box(-4, 4, (ex.obs_dim(cfg),))

    def predict(self, x: np.ndarray, deterministic: bool = True):
        m = self.m
        legal = x[:, -(m + 7) :][:, :m] > 0
        pat = x[:, F_ME : F_ME + m * F_PATIENT].reshape(len(x), m, F_PATIENT)
        own = pat[..., :5] @ np.array([1.0, 0.37, -2.1, 5.3, 0.71])  # no ties in practice
        score = -np.arange(m)[None].repeat(len(x), 0) if self.first else own
        pick = np.where(legal, score, -np.inf).argmax(1)
        return np.where(legal.any(1), pick, m), None


def test_choice_counter_and_permutation_probe():
    cfg = SMALL.replace(num_patients=4, n_init=4)
    ppo = ex.SB3PositionPolicy(_SlotModel(cfg, first=False), cfg)
    ppo.record = True
    counter = ex.ChoiceCounter(ppo, cfg.num_patients, ex.STAGES)
    run_episodes(counter, cfg, 2, 0, 2)
    seen, picks = np.concatenate(ppo.seen), np.concatenate(ppo.picks)
    assert sum(counter.kinds.values()) == len(picks) > 0
    assert 0 < counter.switched <= len(picks)
    assert counter.kinds["serve"] == int((picks < cfg.num_patients).sum()) > 0
    assert ppo.illegal == 0  # it only picks legal slots or hold
    follows = ex.permutation_probe(ppo.model, cfg, seen, picks)
    assert follows["changed"] == 0.0 and follows["decisions"] == len(picks)
    # the same decisions, judged by a slot-order policy: relabelling changes its choice
    slot = _SlotModel(cfg, first=True)
    first, _ = slot.predict(seen)
    assert ex.permutation_probe(slot, cfg, seen, first)["changed_when_serving"] > 0.2


def test_maskable_ppo_only_picks_legal_choices(tmp_path: Path):
    pytest.importorskip("sb3_contrib")
    args = argparse.Namespace(
        world_steps=200,
        seed=0,
        copies=2,
        decide="events",
        out=tmp_path,
        val_every=200,
        val_episodes=2,
        val_seed=100_000,
        algo="maskable_ppo",
    )
    model, cb = ex.train(SMALL, args, verbose=False, hyperparams=TINY_PPO)
    assert type(model).__name__ == "MaskablePPO" and cb.world_steps >= 200
    policy = ex.SB3PositionPolicy(model, SMALL)
    run_episodes(policy, SMALL, 2, 0, 2)
    assert policy.illegal == 0  # masked in training and in greedy play
    loaded = ex.algo_class("maskable_ppo").load(tmp_path / "best.zip", device="cpu")
    assert type(loaded).__name__ == "MaskablePPO"


def test_unmasked_ppo_picks_illegal_choices_that_fly_as_hold():
    model = PPO("MlpPolicy", ex.make_vec_env(SMALL, 1, seed=0), device="cpu")
    policy = ex.SB3PositionPolicy(model, SMALL)
    recs = run_episodes(policy, SMALL, 2, 0, 2)
    assert policy.illegal > 0 and all(r["drone_collisions"] == 0 for r in recs)
