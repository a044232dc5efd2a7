"""SB3 PPO with parameter sharing on CEDA-set's own choices and information (issue 16).

What a MARL researcher would try first, on the same footing as the token-set CEDA:

* **The same action space.** Each drone's action is one of CEDA-set's ``M + K + 2``
  choices (:class:`~ceda.agents.positions.PositionActions`: serve patient j, hold, fly to
  staging cell k, land), flown by the same batched path follower with the same separation
  rule and battery failsafe. SB3's PPO has no action masking, so an **illegal choice is
  flown as "hold"** (serving a patient that is not active, landing while patients are
  active and the battery is fine); the legal mask is part of the observation and of
  ``infos[agent]["action_mask"]``. ``--algo maskable_ppo`` trains sb3-contrib's
  MaskablePPO (an optional install) instead; SuperSuit's vector env cannot answer its
  ``env_method("action_masks")``, so :class:`MasksFromObs` reads the masks from the
  observations.
* **The same information.** Each drone's observation is its CEDA-set tokens
  (:func:`~ceda.agents.tokens.tokens`, centralized view of the partners) flattened into
  fixed slots: ``me`` (9), every roster patient j in slot j (M × 11, zeros where not
  active), the K staging cells (K × 5), the N − 1 partners in cyclic order ((N − 1) × 7),
  then the legal choices (A, 0/1). Fixed slots mean one network per (M, N).
* **The same decision timing.** One PettingZoo step is one *decision*: the world then runs
  with the choices held until CEDA-set's :class:`~ceda.agents.actions.DecisionClock`
  calls for the next one (an event, or 10 steps), and the reward is the discounted sum
  over the held steps (``decide="every"`` decides at every world step instead). SB3 counts
  one timestep per drone per decision, so the budget is counted in **world-steps** (one
  step of one world with all its drones, the unit of CEDA-set's ``env_steps``) by
  :class:`WorldStepBudget`, which also picks the checkpoint on validation seeds.

    python examples/sb3_positions.py --scenario golden_hour --world-steps 371571 \\
        --seed 0 --out runs/sb3_positions_golden --json docs/results/marl_compare.json

``--diagnose MODEL.zip`` plays a trained model instead (choice kinds, illegal picks, the
permutation probe; ``--held-out NAME`` on a point of CEDA-set's held-out grid with the
same M and N). Results and the reasons: docs/interop.md.

Writes ``OUT/model.zip`` (last), ``OUT/best.zip`` (best on validation seeds 100 000+),
``OUT/validation.csv`` and the results JSON: PPO's greedy episodes on evaluation seeds
(0–99 by default) next to the shipped CEDA-set (``--policy ceda``) and Smart NNPW on the
same seeds, with paired differences.
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import math
import platform
import sys
import time
import warnings
from collections.abc import Sequence
from importlib.metadata import version
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import supersuit as ss
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from ceda.agents.actions import DecisionClock
from ceda.agents.positions import PositionActions
from ceda.agents.tokens import F_ME, F_PARTNER, F_PATIENT, F_STAGE, PartnerView, tokens
from ceda.agents.worlds import HELD_OUT, scenario_config
from ceda.config import EnvConfig, RewardConfig, write_bytes_atomic, write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import mean_ci

# CEDA-set's training reward: the paper's without the shaping toward the nearest patient
# and the clean-cell bonus (the follower flies the paths), plus the abandon charge
TRAIN_REWARD = RewardConfig(shaping=0.0, clean=0.0, abandon=100.0)
DECIDE_EVERY = 10  # CEDA-set's re-decision interval (SetTrainConfig.decide_every)
BOX = 4.0  # tokens are clipped to [-4, 4]
DECIDE_MODES = ("events", "every")
STAGES = len(PositionActions(1, 0.0).points)  # K staging cells

HYPERPARAMS: dict[str, Any] = {
    "n_steps": 128,  # decisions per sub-env (drone) per rollout: 128 x 16 = 2048 samples
    "batch_size": 256,
    "n_epochs": 10,
    "learning_rate": 3e-4,
    "gamma": 0.99,  # per decision (SB3 has no SMDP discount; see docs/interop.md)
    "gae_lambda": 0.95,
    "ent_coef": 0.01,
    "clip_range": 0.2,
    "policy_kwargs": {"net_arch": [256, 256, 128]},  # CEDA's Q-network hidden layers
}


def obs_dim(cfg: EnvConfig) -> int:
    """Length of one drone's flattened observation for ``cfg`` (fixed M, N)."""
    m, n, k = cfg.num_patients, cfg.num_drones, PositionActions(cfg.num_patients, 0.0).k
    return F_ME + m * F_PATIENT + k * F_STAGE + (n - 1) * F_PARTNER + (m + k + 2)


class PositionDriver:
    """CEDA-set's choice machinery without its network, for all worlds of a batched env:
    the choice space, the decision clock, the held choices and the flat observation."""

    def __init__(self, cfg: EnvConfig, decide: str = "events") -> None:
        if decide not in DECIDE_MODES:
            raise CedaError(f"decide = {decide!r} is unknown: choose one of {DECIDE_MODES}")
        self.cfg, self.decide = cfg, decide
        self.space = PositionActions(cfg.num_patients, cfg.low_battery / cfg.battery_capacity)
        self.clock = DecisionClock(DECIDE_EVERY if decide == "events" else 1)
        self.choice = np.zeros((0, 0), np.int64)

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        if self.choice.shape != (env.num_envs, env.num_drones):
            self.choice = np.full((env.num_envs, env.num_drones), self.space.hold, np.int64)
            worlds = None
        self.space.reset(env, worlds)
        self.clock.reset(worlds)
        w = np.arange(env.num_envs) if worlds is None else np.asarray(worlds, np.int64)
        self.choice[w] = self.space.hold

    def due(self, env: VecDroneDeliveryEnv) -> tuple[np.ndarray, np.ndarray]:
        """(worlds that decide now ``bool[B]``, legal choices ``bool[B, N, A]``); call once
        per world step, before the step (it ages the clock)."""
        legal = self.space.legal(env)
        return self.clock.due(legal), legal

    def observe(self, env: VecDroneDeliveryEnv, legal: np.ndarray) -> np.ndarray:
        """``float32[B, N, D]``: every drone's tokens (partners as they are, with their
        current choices) flattened into fixed slots, then its legal choices."""
        self.space.sync(env)
        t = tokens(env, self.space, PartnerView.truth(env, self.choice))
        b, n = legal.shape[:2]
        parts = [t.me, t.patients, t.stages, t.partners, legal.astype(np.float32)]
        flat = np.concatenate([p.reshape(b, n, -1) for p in parts], axis=2)
        return np.clip(flat, -BOX, BOX, out=flat)

    def commit(self, decided: np.ndarray, choice: np.ndarray, legal: np.ndarray) -> None:
        """Hold ``choice`` (``int64[B, N]``) in the worlds that ``decided``; an illegal
        choice is flown as "hold" (PPO has no masking)."""
        c = np.asarray(choice, np.int64)
        ok = np.take_along_axis(legal, np.clip(c, 0, self.space.n - 1)[..., None], -1)[..., 0]
        c = np.where(ok & (c >= 0) & (c < self.space.n), c, self.space.hold)
        self.choice = self.clock.hold(decided, c)

    def moves(self, env: VecDroneDeliveryEnv, decided: np.ndarray) -> np.ndarray:
        return self.space.to_moves(self.choice, env, decided)


class PositionsParallelEnv(ParallelEnv):
    """PettingZoo ``ParallelEnv`` of one world whose agents choose CEDA-set's choices.

    A step takes every drone's choice, flies the world until the next decision (or one
    world step with ``decide="every"``) and returns each drone's discounted reward over
    those steps. A landed drone stays among ``agents`` until the episode ends, as in
    :class:`ceda.env.pettingzoo_env.DroneDeliveryEnv`. ``infos[agent]``: ``action_mask``
    (legal choices now), ``world_steps`` (flown by this step), ``TimeLimit.truncated``
    (for SB3's bootstrap through the horizon) and, at the end, ``metrics``. ``reset`` with
    ``seed=None`` draws the next episode seed from a generator keyed by ``(key, the last
    reset seed)`` (SuperSuit resets finished worlds with ``seed=None``).
    """

    metadata: ClassVar[dict[str, Any]] = {"name": "ceda_positions_v0", "is_parallelizable": True}

    def __init__(
        self, config: EnvConfig, decide: str = "events", gamma: float = 0.99, key: int = 0
    ) -> None:
        self.config, self.gamma, self._key = config, gamma, key
        self.driver = PositionDriver(config, decide)
        self.core = VecDroneDeliveryEnv(1, config, seed=0, autoreset=False)
        self.possible_agents = [f"drone_{i}" for i in range(config.num_drones)]
        self.agents: list[str] = []
        d, a = obs_dim(config), self.driver.space.n
        self._obs_space = spaces.Box(-BOX, BOX, shape=(d,), dtype=np.float32)
        self._act_space = spaces.Discrete(a)
        self._rng: np.random.Generator | None = None
        self._legal = np.ones((1, config.num_drones, a), bool)
        self.render_mode = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def _observe(self) -> dict[str, np.ndarray]:
        flat = self.driver.observe(self.core, self._legal)[0]
        return {a: flat[i] for i, a in enumerate(self.possible_agents)}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self._rng = np.random.default_rng([self._key, int(seed)])
        if self._rng is None:
            self._rng = np.random.default_rng([self._key])
        # training episodes: 62-bit seeds, disjoint in practice from evaluation (0-99) and
        # validation (100 000+) seeds; a seeded reset plays episode `seed` itself
        episode = int(seed) if seed is not None else int(self._rng.integers(1 << 40, 1 << 62))
        self.core.reset(seed=[episode])
        self.driver.reset(self.core)
        _, self._legal = self.driver.due(self.core)  # the first step always decides
        self.agents = list(self.possible_agents)
        mask = self._legal[0].astype(np.int8)
        return self._observe(), {a: {"action_mask": mask[i]} for i, a in enumerate(self.agents)}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise CedaError("step() called on a finished episode: call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise CedaError(f"no action given for {missing}: every live agent needs one")
        choice = np.array([[int(actions[a]) for a in self.possible_agents]], np.int64)
        self.driver.commit(np.ones(1, bool), choice, self._legal)
        n = self.config.num_drones
        ret, disc, flown, decided = np.zeros(n), 1.0, 0, np.ones(1, bool)
        while True:
            res = self.core.step(self.driver.moves(self.core, decided))
            ret += disc * res.reward[0]
            disc *= self.gamma
            flown += 1
            if res.info["episode_done"][0]:
                break
            decided, self._legal = self.driver.due(self.core)
            if decided[0]:
                break
        terminated, truncated = bool(res.terminated[0]), bool(res.truncated[0])
        obs = self._observe()
        mask = self._legal[0].astype(np.int8)
        infos: dict[str, dict] = {}
        for i, a in enumerate(self.possible_agents):
            infos[a] = {
                "action_mask": mask[i],
                "world_steps": flown,
                "TimeLimit.truncated": truncated and not terminated,
            }
            if res.info["metrics"][0] is not None:
                infos[a]["metrics"] = res.info["metrics"][0]
        rewards = {a: float(ret[i]) for i, a in enumerate(self.possible_agents)}
        terms = dict.fromkeys(self.possible_agents, terminated)
        truncs = dict.fromkeys(self.possible_agents, truncated)
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def close(self) -> None:
        pass


class SB3PositionPolicy:
    """A trained SB3 model as a :class:`~ceda.policies.base.Policy` on any batched env of
    its (M, N): greedy (deterministic) choices at the same decisions as the wrapper."""

    def __init__(self, model: Any, cfg: EnvConfig, decide: str = "events", name: str = "ppo"):
        self.model, self.name = model, name
        self.driver = PositionDriver(cfg, decide)
        want = obs_dim(cfg)
        got = model.observation_space.shape[0]
        if got != want:
            raise CedaError(
                f"the model's observation has {got} floats but this world needs {want} "
                f"(num_patients = {cfg.num_patients}, num_drones = {cfg.num_drones}): "
                "fixed slots fit one (M, N) only"
            )

        self.record = False  # keep the observations and picks of airborne drones
        self.seen: list[np.ndarray] = []
        self.picks: list[np.ndarray] = []
        self.illegal = 0  # picks flown as "hold"

    @property
    def clock(self) -> DecisionClock:
        return self.driver.clock

    @property
    def choice(self) -> np.ndarray:
        return self.driver.choice

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        self.driver.reset(env, worlds)

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        decided, legal = self.driver.due(env)
        choice = self.driver.choice.copy()
        if decided.any():
            w = np.flatnonzero(decided)
            flat = self.driver.observe(env, legal)[w]
            pick = greedy(self.model, flat.reshape(-1, flat.shape[-1]))
            choice[w] = np.asarray(pick, np.int64).reshape(len(w), -1)
            air = ~env.state.landed[w]
            ok = np.take_along_axis(legal[w], choice[w][..., None], -1)[..., 0]
            self.illegal += int((~ok & air).sum())
            if self.record:
                self.seen.append(flat[air])
                self.picks.append(choice[w][air])
        self.driver.commit(decided, choice, legal)
        return self.driver.moves(env, decided)


class ChoiceCounter:
    """Counts the kinds of choice (serve, hold, stage, land) airborne drones make at their
    decisions, for any policy with a ``clock`` (DecisionClock) and held ``choice``."""

    def __init__(self, policy: Any, m: int, k: int) -> None:
        self.policy, self.name, self.m, self.k = policy, policy.name, m, k
        self.kinds = dict.fromkeys(("serve", "hold", "stage", "land"), 0)
        self.switched = 0  # decisions that replaced a different held choice

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        self.policy.reset(env, worlds)

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        air = ~env.state.landed.copy()
        held = np.array(self.policy.choice, copy=True)
        moves = self.policy.act(obs, env)
        now = (self.policy.clock.age == 1)[:, None] & air  # decided now
        c = self.policy.choice[now]
        if held.shape == self.policy.choice.shape:
            self.switched += int((held[now] != c).sum())
        m, k = self.m, self.k
        for name, hit in (
            ("serve", c < m),
            ("hold", c == m),
            ("stage", (c > m) & (c <= m + k)),
            ("land", c == m + k + 1),
        ):
            self.kinds[name] += int(hit.sum())
        return moves


def permutation_probe(
    model: Any, cfg: EnvConfig, seen: np.ndarray, picks: np.ndarray, seed: int = 0
) -> dict[str, float]:
    """How often the fixed-slot policy changes its mind when only the order of the roster
    slots changes (the same patients, relabelled): the share of decisions whose chosen
    patient (mapped back) or choice kind differs. A permutation-equivariant network (the
    token-set CEDA) scores 0 by construction."""
    m = cfg.num_patients
    a = m + 7
    rng = np.random.default_rng(seed)
    perm = np.stack([rng.permutation(m) for _ in range(len(seen))])  # slot i <- patient perm[i]
    x = seen.copy()
    p0 = F_ME
    pat = x[:, p0 : p0 + m * F_PATIENT].reshape(len(x), m, F_PATIENT)
    x[:, p0 : p0 + m * F_PATIENT] = np.take_along_axis(pat, perm[..., None], 1).reshape(len(x), -1)
    legal = x[:, -a:]
    legal[:, :m] = np.take_along_axis(legal[:, :m], perm, 1)
    new = greedy(model, x)
    back = np.where(new < m, perm[np.arange(len(x)), np.minimum(new, m - 1)], new)
    serve = picks < m
    return {
        "decisions": len(x),
        "changed": float(np.mean(back != picks)),
        "changed_when_serving": float(np.mean(back[serve] != picks[serve])) if serve.any() else 0.0,
    }


def greedy(model: Any, x: np.ndarray) -> np.ndarray:
    """Deterministic choices for flat observations ``x`` (``[K, D]``); a maskable model
    gets the legal choices (the observation's last ``A`` floats) as its mask."""
    if getattr(model, "masked", False) or type(model).__name__ == "MaskablePPO":
        a = int(model.action_space.n)
        pick, _ = model.predict(x, deterministic=True, action_masks=x[:, -a:] > 0.5)
    else:
        pick, _ = model.predict(x, deterministic=True)
    return np.asarray(pick, np.int64)


class MasksFromObs(VecEnvWrapper):
    """Answers MaskablePPO's ``env_method("action_masks")`` from the last observations
    (their last ``A`` floats are the legal choices), which SuperSuit's vector env cannot."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.a = int(venv.action_space.n)
        self.last: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        self.last = self.venv.reset()
        return self.last

    def step_wait(self) -> tuple:
        obs, rewards, dones, infos = self.venv.step_wait()
        self.last = obs  # after a done: already the next episode's first observation
        return obs, rewards, dones, infos

    def has_attr(self, attr_name: str) -> bool:
        return attr_name == "action_masks" or self.venv.has_attr(attr_name)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kw: Any) -> list:
        if method_name != "action_masks":
            return self.venv.env_method(method_name, *args, indices=indices, **kw)
        assert self.last is not None, "reset() first"
        return list(self.last[:, -self.a :] > 0.5)


def algo_class(algo: str) -> type:
    """``ppo`` (SB3) or ``maskable_ppo`` (sb3-contrib, optional: imported on demand)."""
    if algo == "ppo":
        return PPO
    try:
        from sb3_contrib import MaskablePPO
    except ImportError:
        raise CedaError("--algo maskable_ppo needs sb3-contrib: pip install sb3-contrib") from None
    return MaskablePPO


def make_vec_env(
    config: EnvConfig, copies: int, seed: int, decide: str = "events", gamma: float = 0.99
) -> VecEnv:
    """SB3 VecEnv of ``copies`` worlds x ``num_drones`` drones sharing one policy."""
    par = PositionsParallelEnv(config, decide=decide, gamma=gamma, key=seed)
    vec = ss.pettingzoo_env_to_vec_env_v1(par)
    vec = ss.concat_vec_envs_v1(vec, copies, num_cpus=0, base_class="stable_baselines3")
    vec.venv.reset(seed=0)  # copy i: reset seed i, keyed by `seed` (see sb3_parameter_sharing)
    return vec


class WorldStepBudget(BaseCallback):
    """Stops training at ``budget`` world-steps and evaluates the greedy policy on
    ``val_episodes`` validation episodes (seeds ``val_seed`` …) every ``val_every``
    world-steps; the best mean η is saved as ``out/best.zip``."""

    def __init__(
        self,
        budget: int,
        num_drones: int,
        cfg: EnvConfig,
        decide: str,
        out: Path,
        val_every: int,
        val_episodes: int,
        val_seed: int,
        verbose: bool = True,
    ):
        super().__init__()
        self.budget, self.n, self.cfg, self.decide, self.out = budget, num_drones, cfg, decide, out
        self.val_every, self.val_episodes, self.val_seed = val_every, val_episodes, val_seed
        self.world_steps, self.next_val, self.start = 0, val_every, time.perf_counter()
        self.rows: list[dict[str, float]] = []
        self.best_eta, self.best_at = -math.inf, -1
        self.loud = verbose

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        self.world_steps += sum(int(i.get("world_steps", 0)) for i in infos) // self.n
        if self.world_steps >= self.next_val or self.world_steps >= self.budget:
            self.validate()
            self.next_val += self.val_every
        return self.world_steps < self.budget

    def validate(self) -> None:
        policy = SB3PositionPolicy(self.model, self.cfg, self.decide)
        recs = run_episodes(
            policy, self.cfg, self.val_episodes, seed=self.val_seed, num_envs=self.val_episodes
        )
        eta = float(np.mean([r["eta"] for r in recs]))
        wall = time.perf_counter() - self.start
        row = {
            "world_steps": self.world_steps,
            "drone_decisions": int(self.num_timesteps),
            "wall_s": round(wall, 1),
            "val_eta": eta,
            "val_delivered": float(np.mean([r["delivered"] for r in recs])),
        }
        self.rows.append(row)
        if eta > self.best_eta:
            self.best_eta, self.best_at = eta, self.world_steps
            save_model(self.model, self.out / "best.zip")
        lines = (
            ",".join(row)
            + "\n"
            + "".join(",".join(str(v) for v in r.values()) + "\n" for r in self.rows)
        )
        write_text_atomic(self.out / "validation.csv", lines)
        if self.loud:
            print(
                f"  {self.world_steps:>7} world-steps {wall:6.0f} s  "
                f"{self.world_steps / wall:5.0f} /s  val eta {eta:.3f}",
                flush=True,
            )


def save_model(model: Any, path: Path) -> None:
    """Save atomically: never a torn zip."""
    buf = io.BytesIO()
    model.save(buf)
    write_bytes_atomic(path, buf.getvalue())


def train(
    cfg: EnvConfig,
    args: argparse.Namespace,
    verbose: bool = True,
    hyperparams: dict[str, Any] | None = None,
) -> tuple[PPO, WorldStepBudget]:
    """PPO with parameter sharing for ``args.world_steps`` world-steps (seed ``args.seed``)."""
    set_random_seed(args.seed)  # Python, NumPy, torch; SB3's seed= would call vec.seed()
    kw = {**HYPERPARAMS, **(hyperparams or {})}
    vec = make_vec_env(cfg, args.copies, args.seed, args.decide, kw["gamma"])
    warnings.filterwarnings("ignore", message="The `render_mode` attribute is not defined")
    cls = algo_class(getattr(args, "algo", "ppo"))
    if cls is not PPO:
        vec = MasksFromObs(vec)
    vec = VecNormalize(vec, norm_obs=False, norm_reward=True, gamma=kw["gamma"])
    model = cls("MlpPolicy", vec, verbose=0, device="cpu", **kw)
    args.out.mkdir(parents=True, exist_ok=True)
    cb = WorldStepBudget(
        args.world_steps,
        cfg.num_drones,
        cfg,
        args.decide,
        args.out,
        args.val_every,
        args.val_episodes,
        args.val_seed,
        verbose,
    )
    model.learn(total_timesteps=10**12, callback=cb)  # the callback ends it on world-steps
    vec.close()
    save_model(model, args.out / "model.zip")
    return model, cb


def paired(a: Sequence[dict], b: Sequence[dict], key: str = "eta") -> dict[str, float]:
    return mean_ci([x[key] - y[key] for x, y in zip(a, b)])


def summary(records: Sequence[dict]) -> dict[str, dict[str, float]]:
    keys = ("eta", "delivered", "spawned", "landed_all", "drone_collisions", "steps")
    return {k: mean_ci([float(r[k]) for r in records]) for k in keys}


def evaluate_all(cfg: EnvConfig, model: Any, args: argparse.Namespace) -> dict[str, Any]:
    """PPO, the shipped CEDA-set and Smart NNPW on the same evaluation seeds."""
    from ceda.policies.resolve import resolve_policy

    n, s0 = args.eval_episodes, args.eval_seed
    recs = {"ppo": run_episodes(SB3PositionPolicy(model, cfg, args.decide), cfg, n, s0, 25)}
    for name in args.compare:
        recs[name] = run_episodes(resolve_policy(name, cfg), cfg, n, s0, 25)
    out: dict[str, Any] = {k: {"summary": summary(v)} for k, v in recs.items()}
    for name in args.compare:
        out["ppo"][f"minus_{name}"] = paired(recs["ppo"], recs[name])
    out["ppo"]["episodes"] = [
        {k: r[k] for k in ("eta", "delivered", "spawned")} for r in recs["ppo"]
    ]
    return out


def diagnose(cfg: EnvConfig, model: Any, args: argparse.Namespace) -> dict[str, Any]:
    """What each policy chooses on the evaluation seeds (kinds of choice, illegal picks,
    decisions per episode) and the fixed-slot policy's permutation probe."""
    from ceda.policies.resolve import resolve_policy

    n, s0, m, k = args.eval_episodes, args.eval_seed, cfg.num_patients, STAGES
    ppo = SB3PositionPolicy(model, cfg, args.decide)
    ppo.record = True
    policies = {"ppo": ChoiceCounter(ppo, m, k)}
    policies |= {c: ChoiceCounter(resolve_policy(c, cfg), m, k) for c in args.compare}
    out: dict[str, Any] = {}
    etas: dict[str, list[float]] = {}
    for name, pol in policies.items():
        plan = not hasattr(pol.policy, "clock")  # a planner: no held choices to count
        recs = run_episodes(pol.policy if plan else pol, cfg, n, s0, 25)
        etas[name] = [r["eta"] for r in recs]
        out[name] = {"eta": mean_ci(etas[name])}
        if name != "ppo":
            out["ppo"][f"minus_{name}"] = mean_ci(np.subtract(etas["ppo"], etas[name]))
        if plan:
            continue
        made = sum(pol.kinds.values())
        out[name] |= {
            "drone_decisions_per_episode": made / n,  # airborne drones at decisions
            "world_steps_per_episode": float(np.mean([r["steps"] for r in recs])),
            "choice_share": {c: v / made for c, v in pol.kinds.items()},
            "switch_share": pol.switched / made,
        }
    out["ppo"]["illegal_share"] = ppo.illegal / sum(policies["ppo"].kinds.values())
    seen, picks = np.concatenate(ppo.seen), np.concatenate(ppo.picks)
    out["ppo"]["permutation_probe"] = permutation_probe(model, cfg, seen, picks)
    return out


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="golden_hour")
    p.add_argument(
        "--held-out",
        choices=sorted(HELD_OUT),
        default=None,
        help="with --diagnose: play this point of CEDA-set's held-out grid instead",
    )
    p.add_argument(
        "--world-steps",
        type=int,
        default=371_571,
        help="training budget in world-steps (CEDA-set set_v1 to its best.pt)",
    )
    p.add_argument("--decide", choices=DECIDE_MODES, default="events")
    p.add_argument(
        "--algo",
        choices=("ppo", "maskable_ppo"),
        default="ppo",
        help="maskable_ppo: sb3-contrib's MaskablePPO, illegal choices masked",
    )
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--copies", type=int, default=8, help="world copies in the VecEnv")
    p.add_argument("--val-every", type=int, default=30_000, help="world-steps between checks")
    p.add_argument("--val-episodes", type=int, default=10)
    p.add_argument("--val-seed", type=int, default=100_000)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument(
        "--compare",
        default="ceda,smart_nnpw",
        help="policies evaluated on the same seeds ('' for none)",
    )
    p.add_argument("--out", type=Path, default=Path("runs/sb3_positions"))
    p.add_argument("--json", type=Path, default=None, help="results file (OUT/results.json)")
    p.add_argument(
        "--diagnose",
        type=Path,
        default=None,
        metavar="MODEL.zip",
        help="no training: what MODEL and --compare choose on the evaluation seeds",
    )
    args = p.parse_args(argv)
    for name in ("world_steps", "copies", "val_every", "val_episodes", "eval_episodes"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} = {getattr(args, name)} must be >= 1")
    if args.held_out and args.diagnose is None:
        p.error("--held-out evaluates a trained model: give --diagnose MODEL.zip")
    args.compare = [c for c in args.compare.split(",") if c]
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    cli = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(cli)
    torch.set_num_threads(1)
    cfg = scenario_config(args.scenario, TRAIN_REWARD)
    if args.held_out:  # a point of CEDA-set's generalization grid (same M and N only)
        base, changed = HELD_OUT[args.held_out]
        cfg = scenario_config(base, TRAIN_REWARD, **changed)
    if args.diagnose is not None:
        model = algo_class(args.algo).load(args.diagnose, device="cpu")
        found = diagnose(cfg, model, args)
        world = args.held_out or args.scenario
        found = {"command": " ".join(["python", "examples/sb3_positions.py", *cli]), **found}
        found |= {"world": world, "config": cfg.to_dict()}
        path = args.json or args.diagnose.with_suffix(".diagnosis.json")
        write_text_atomic(path, json.dumps(found, indent=1) + "\n")
        print(json.dumps(found, indent=1))
        return found
    print(
        f"PPO on {args.scenario}: {cfg.num_drones} drones shared, obs {obs_dim(cfg)}, "
        f"{cfg.num_patients + 7} choices, {args.world_steps} world-steps, seed {args.seed}"
    )
    t0 = time.perf_counter()
    model, cb = train(cfg, args)
    wall = time.perf_counter() - t0
    best = algo_class(args.algo).load(args.out / "best.zip", device="cpu")
    result = {
        "command": " ".join(["python", "examples/sb3_positions.py", *cli]),
        "scenario": args.scenario,
        "decide": args.decide,
        "algo": args.algo,
        "train_seed": args.seed,
        "copies": args.copies,
        "hyperparams": HYPERPARAMS,
        "training": {
            "world_steps": cb.world_steps,
            "drone_decisions": int(model.num_timesteps),
            "wall_s": wall,
            "world_steps_per_s": cb.world_steps / wall,
            "best_at_world_steps": cb.best_at,
            "best_val_eta": cb.best_eta,
            "validation": cb.rows,
            "val_seeds": [args.val_seed, args.val_seed + args.val_episodes - 1],
        },
        "eval_seeds": [args.eval_seed, args.eval_seed + args.eval_episodes - 1],
        "results": evaluate_all(cfg, best, args),
        "config": copy.deepcopy(cfg.to_dict()),
        "versions": {
            "python": platform.python_version(),
            **{
                m: version(m)
                for m in (
                    "stable_baselines3",
                    "supersuit",
                    "pettingzoo",
                    "gymnasium",
                    "torch",
                    "numpy",
                )
            },
        },
    }
    path = args.json or args.out / "results.json"
    write_text_atomic(path, json.dumps(result, indent=1, default=float) + "\n")
    for name, r in result["results"].items():
        e = r["summary"]["eta"]
        print(f"  {name:<12} eta {e['mean']:.3f} [{e['ci95_low']:.3f}, {e['ci95_high']:.3f}]")
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
