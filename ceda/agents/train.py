"""``ceda train``: the CEDA training loop (paper Algorithm 1), readable top to bottom.

B worlds (``num_envs``; the paper uses one) step together in the batched core. Every
world-step is folded into the joint replay buffer (n-step when asked); ``updates_per_step``
gradient updates follow per collected world-step once ``learning_starts`` transitions are
stored. ε decays per finished episode; the target network is hard-copied every K finished
episodes. Training episode e uses environment seed ``10^9 + 10^6·seed + e`` (never an
evaluation seed), so a resumed run meets exactly the episodes it would have met.

:func:`train` is the loop; its phases are :class:`Worlds` (acting and collecting),
:class:`Learner` (networks, replay, updates, checkpoints) and :class:`RunBook` (what is
due when an episode ends: logs, target copies, evaluations, checkpoints).

Run folder: ``config.yaml``, ``episodes.csv`` (one row per finished episode: SPEC §5
metrics, reward components, loss, ε, lr, throughput), ``eval.csv`` (greedy evaluations on
validation seeds), ``checkpoint.pt`` + ``replay.npz`` (the latest state, for ``--resume``),
``best.pt`` (the best greedy evaluation so far), ``tb/`` (TensorBoard, when installed).
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from ceda.agents.actions import DecisionClock, make_action_space, num_outputs
from ceda.agents.checkpoint import (
    CheckpointError,
    check_signature,
    load_checkpoint,
    save_checkpoint,
    signature,
)
from ceda.agents.config import TrainConfig
from ceda.agents.dqn import update
from ceda.agents.features import make_features
from ceda.agents.masking import masked
from ceda.agents.network import QNetwork
from ceda.agents.policy import CedaPolicy
from ceda.agents.replay import DecisionFolder, JointReplayBuffer, NStepFolder
from ceda.agents.schedules import epsilon_at, learning_rate
from ceda.agents.training_log import EVAL_KEYS, Progress, TrainingLog, episode_row
from ceda.config import write_text_atomic
from ceda.env.core import StepResult, VecDroneDeliveryEnv
from ceda.env.observation import joint_observations
from ceda.env.reward import REWARD_TERMS
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize


def train_seed(cfg: TrainConfig, episode: int) -> int:
    return 10**9 + 10**6 * cfg.seed + episode


@dataclass
class Counters:
    """Where training stands (saved in every checkpoint)."""

    episodes_done: int = 0  # finished episodes
    next_episode: int = 0  # episode ids handed to worlds
    env_steps: int = 0  # world-steps collected
    updates: int = 0
    update_debt: float = 0.0  # fractional updates owed (updates_per_step < 1)
    best_eta: float = -math.inf
    best_episode: int = -1
    wall_s: float = 0.0  # training wall time before this process
    eval_s: float = 0.0  # of which spent in greedy evaluations


@dataclass
class TrainResult:
    out: Path
    counters: Counters
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    target_copies: list[int] = field(default_factory=list)  # episodes_done at each copy


def training_progress(cfg: TrainConfig, c: Counters) -> float:
    """Fraction of training done: of the episodes, or of the step budget if that is nearer."""
    done = c.episodes_done / cfg.episodes
    if cfg.max_env_steps:
        done = max(done, c.env_steps / cfg.max_env_steps)
    return min(done, 1.0)


def build_network(cfg: TrainConfig) -> QNetwork:
    return QNetwork(cfg.env.num_drones * cfg.obs_dim, cfg.hidden, outputs(cfg), cfg.dueling)


def outputs(cfg: TrainConfig) -> int:
    return num_outputs(cfg.action_space, cfg.env.num_patients)


def run_signature(cfg: TrainConfig) -> dict[str, Any]:
    return signature(cfg.env, cfg.hidden, cfg.dueling, outputs(cfg), cfg.obs_features)


def train(
    cfg: TrainConfig,
    out: str | Path,
    resume: bool = False,
    show_progress: bool = True,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    stop_after: int | None = None,
) -> TrainResult:
    """Train (or, with ``resume``, continue) a run in folder ``out``.

    ``stop_after`` ends this call after that many more finished episodes (a checkpoint is
    written first), which tests use to simulate an interrupted run.
    """
    torch.set_num_threads(cfg.threads)
    learner = Learner(cfg, Path(out), resume)
    c = learner.c
    worlds = Worlds(cfg, c)
    book = RunBook(learner, stop_after, show_progress, on_episode)
    try:
        while book.more_to_do():
            eps = epsilon_at(
                training_progress(cfg, c), cfg.eps_start, cfg.eps_end, cfg.eps_fraction
            )
            actions, decided = worlds.act(learner, eps)  # ε-greedy, one forward pass
            res = worlds.step(actions, decided, learner.buffer)  # joint transitions stored
            c.env_steps += cfg.num_envs
            learner.learn(worlds.space.legal_torch)  # updates_per_step per world-step
            finished = np.flatnonzero(res.terminated | res.truncated)
            for w in finished:
                if not book.episode_ended(worlds, res, int(w), eps):
                    break  # episodes beyond the budget finished in the same step
            worlds.restart(finished, c)
        book.step_budget_spent()
    except KeyboardInterrupt:
        learner.checkpoint(book.wall())  # Ctrl-C keeps the work done so far
        raise
    finally:
        book.close()
    c.wall_s = book.wall()
    return book.result


class Learner:
    """The learning side: online and target networks, optimizer, joint replay buffer,
    counters and RNG, fresh or restored from the run folder's last checkpoint."""

    def __init__(self, cfg: TrainConfig, out: Path, resume: bool) -> None:
        self.cfg, self.out, self.resume = cfg, out, resume
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.online = build_network(cfg)
        self.target = build_network(cfg)
        self.target.load_state_dict(self.online.state_dict())
        # fused Adam: 9–11 % faster per update on this CPU (benchmarks/learner_micro.py)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr, fused=True)
        self.buffer = JointReplayBuffer(cfg.buffer_size, cfg.env.num_drones, cfg.obs_dim)
        self.c = Counters()
        self.losses: deque[float] = deque(maxlen=1000)
        self.qs: deque[float] = deque(maxlen=1000)
        if resume:
            self._restore()
        else:
            out.mkdir(parents=True, exist_ok=True)
            write_text_atomic(out / "config.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False))

    def _restore(self) -> None:
        ckpt = load_checkpoint(self.out / "checkpoint.pt")
        check_signature(ckpt, run_signature(self.cfg), self.out / "checkpoint.pt")
        self.online.load_state_dict(ckpt["model"])
        self.target.load_state_dict(ckpt["target"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.c = Counters(**ckpt["counters"])
        self.rng.bit_generator.state = json.loads(ckpt["rng"]["numpy"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        # episodes in flight at the checkpoint are abandoned: new ones take fresh ids
        # (c.next_episode), so no id (and no seed) is ever played twice
        if (self.out / "replay.npz").exists():
            self.buffer.load(self.out / "replay.npz")

    def learn(self, legal_fn: Callable[[torch.Tensor], torch.Tensor | None]) -> None:
        """``updates_per_step`` updates per world-step just collected (fractions carry over);
        ``legal_fn`` masks the bootstrap's max to legal choices."""
        cfg, c = self.cfg, self.c
        if len(self.buffer) < max(cfg.learning_starts, cfg.batch_size):
            return
        c.update_debt += cfg.num_envs * cfg.updates_per_step
        lr = learning_rate(cfg.lr_schedule, cfg.lr, cfg.lr_final, training_progress(cfg, c))
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        while c.update_debt >= 1.0:
            stats = update(
                self.online,
                self.target,
                self.optimizer,
                self.buffer.sample(cfg.batch_size, self.rng),
                double=cfg.double_dqn,
                loss_kind=cfg.loss,
                grad_clip=cfg.grad_clip,
                legal_fn=legal_fn,
            )
            self.losses.append(stats["loss"])
            self.qs.append(stats["q_mean"])
            c.updates += 1
            c.update_debt -= 1.0

    def sync_target(self) -> None:
        """The hard target copy (paper Algorithm 1: every K finished episodes)."""
        self.target.load_state_dict(self.online.state_dict())

    def payload(self, optimizer: bool = True) -> dict[str, Any]:
        """The checkpoint; ``optimizer=False`` leaves out what only a resume needs."""
        p: dict[str, Any] = {
            "config": json.dumps(self.cfg.to_dict()),
            "signature": run_signature(self.cfg),
            "model": self.online.state_dict(),
        }
        if optimizer:
            p["target"] = self.target.state_dict()
            p["optimizer"] = self.optimizer.state_dict()
        p["counters"] = dict(vars(self.c))
        p["rng"] = {
            "numpy": json.dumps(self.rng.bit_generator.state),
            "torch": torch.get_rng_state(),
        }
        return p

    def checkpoint(self, wall: float) -> None:
        self.c.wall_s = wall
        save_checkpoint(self.out / "checkpoint.pt", self.payload())
        if self.cfg.save_replay:
            self.buffer.save(self.out / "replay.npz")


class Worlds:
    """B worlds (``num_envs``), each playing one training episode id at a time, with what
    turns the network's choices into moves and the steps into replay transitions."""

    def __init__(self, cfg: TrainConfig, c: Counters) -> None:
        b, n, d = cfg.num_envs, cfg.env.num_drones, cfg.obs_dim
        self.cfg = cfg
        self.space = make_action_space(
            cfg.action_space, cfg.env, cfg.mask_actions, cfg.give_way, cfg.no_reversal
        )
        # target choices are held between events and learned over the steps they were
        # held (ceda/agents/actions.py DecisionClock); primitive moves are decided every step
        self.clock = DecisionClock(cfg.decide_every) if cfg.action_space == "targets" else None
        self.folder: NStepFolder | DecisionFolder = (
            NStepFolder(cfg.n_step, cfg.gamma, b, n, d)
            if self.clock is None
            else DecisionFolder(cfg.gamma, b, n, d)
        )
        self.env = VecDroneDeliveryEnv(b, cfg.env, seed=0, autoreset=False)
        self.episode_of = np.arange(c.next_episode, c.next_episode + b)
        c.next_episode += b
        seeds = [train_seed(cfg, int(e)) for e in self.episode_of]
        self.features = make_features(cfg.obs_features, cfg.env.num_patients)
        self.obs = self._read(self.env.reset_worlds(list(range(b)), seeds))
        self.space.reset(self.env)
        self.hold = ExplorationHold(b, n, cfg.explore_hold)
        self.reward = np.zeros((b, n), np.float64)  # this episode's so far, per drone
        self.terms = {t: np.zeros(b, np.float64) for t in REWARD_TERMS}

    def act(self, learner: Learner, eps: float) -> tuple[np.ndarray, np.ndarray | None]:
        """ε-greedy choices ``int64[B, N]`` for every drone of every world, and (targets)
        which worlds decided now."""
        cfg, rng, space = self.cfg, learner.rng, self.space
        b, n = cfg.num_envs, cfg.env.num_drones
        with torch.no_grad():
            q = learner.online(torch.from_numpy(joint_observations(self.obs)))
        legal = space.legal(self.obs)
        if legal is not None:
            q = masked(q, torch.from_numpy(legal))
        actions = q.argmax(-1).numpy().astype(np.int64)
        explore = rng.random((b, n)) < eps
        if legal is not None:  # uniform over the legal actions
            noise = np.where(legal, rng.random((b, n, space.n)), -1.0)
            random_actions = noise.argmax(-1)
        else:
            random_actions = rng.integers(0, space.n, (b, n))
        if cfg.explore_hold > 1.0:  # keep a held exploratory choice while it is legal
            random_actions, explore = self.hold.choose(random_actions, explore, legal, rng)
        actions = np.where(explore, random_actions, actions)
        if self.clock is None:
            return actions, None
        assert legal is not None
        decided = self.clock.due(legal)  # only worlds at a decision point take new choices
        return self.clock.hold(decided, actions), decided

    def step(
        self, actions: np.ndarray, decided: np.ndarray | None, buffer: JointReplayBuffer
    ) -> StepResult:
        """Step every world and fold the joint transitions into the buffer."""
        cfg, env = self.cfg, self.env
        active = ~env.state.landed if cfg.mask_landed else np.ones(actions.shape, bool)
        moves = self.space.to_moves(actions, env)
        res = env.step(moves)
        if self.features is not None:
            self.features.record(moves)
            res = res._replace(obs=self._read(res.obs))
        terminated, ended = res.terminated, res.terminated | res.truncated
        done = terminated[:, None] | (env.state.landed & cfg.mask_landed)  # no bootstrap
        step = (self.obs, actions, res.reward, res.obs, done, active, terminated, ended)
        if isinstance(self.folder, DecisionFolder):
            ready = self.folder.push(*step, decided=decided)
        else:
            ready = self.folder.push(*step)
        if ready:
            buffer.add(**ready)
        self.reward += res.reward
        for t in REWARD_TERMS:
            self.terms[t] += res.info["reward_terms"][t].sum(axis=1)
        self.obs = res.obs
        return res

    def _read(self, obs: np.ndarray) -> np.ndarray:
        """What the network reads: the world's observations and the features' extras."""
        return obs if self.features is None else self.features.augment(obs, self.env)

    def restart(self, finished: np.ndarray, c: Counters) -> None:
        """Finished worlds start the next episode ids."""
        if not finished.size:
            return
        self.reward[finished] = 0.0
        for t in REWARD_TERMS:
            self.terms[t][finished] = 0.0
        self.episode_of[finished] = np.arange(c.next_episode, c.next_episode + finished.size)
        c.next_episode += finished.size
        seeds = [train_seed(self.cfg, int(e)) for e in self.episode_of[finished]]
        obs = self.env.reset_worlds(finished.tolist(), seeds)
        if self.features is not None:
            self.features.reset(self.env, finished)
        self.obs = self._read(obs)  # the other worlds' extras are recomputed unchanged
        self.space.reset(self.env, finished)
        self.hold.left[finished] = 0
        if self.clock is not None:
            self.clock.reset(finished)


class RunBook:
    """The run's bookkeeping at episode ends: the logs, target copies, greedy evaluations,
    checkpoints, the stopping rule and the training wall clock."""

    def __init__(
        self,
        learner: Learner,
        stop_after: int | None,
        show_progress: bool,
        on_episode: Callable[[dict[str, Any]], None] | None,
    ) -> None:
        cfg, c = learner.cfg, learner.c
        self.cfg, self.c, self.learner, self.on_episode = cfg, c, learner, on_episode
        self.log = TrainingLog(
            learner.out, cfg.env.num_drones, c.episodes_done if learner.resume else None
        )
        self.result = TrainResult(learner.out, c)
        self.stop_at = None if stop_after is None else c.episodes_done + stop_after
        self.recent: deque[dict[str, Any]] = deque(maxlen=100)
        self.t0, self.wall0 = time.perf_counter(), c.wall_s
        self.rate_t, self.rate_steps, self.rate_updates = self.t0, c.env_steps, c.updates
        self.sps = self.ups = math.nan  # env-steps/s and updates/s over the last second+
        self.progress = Progress(show_progress, cfg.episodes, c.episodes_done)

    def wall(self) -> float:
        return self.wall0 + time.perf_counter() - self.t0

    def more_to_do(self) -> bool:
        c, budget = self.c, self.cfg.max_env_steps or math.inf
        return (
            c.episodes_done < self.cfg.episodes
            and c.env_steps < budget
            and (self.stop_at is None or c.episodes_done < self.stop_at)
        )

    def episode_ended(self, worlds: Worlds, res: StepResult, w: int, eps: float) -> bool:
        """Log world ``w``'s finished episode and do what is due; False past the budget."""
        cfg, c, learner = self.cfg, self.c, self.learner
        if c.episodes_done >= cfg.episodes or c.episodes_done == self.stop_at:
            return False
        c.episodes_done += 1
        now = time.perf_counter()
        if now - self.rate_t > 1.0:
            self.sps = (c.env_steps - self.rate_steps) / (now - self.rate_t)
            self.ups = (c.updates - self.rate_updates) / (now - self.rate_t)
            self.rate_t, self.rate_steps, self.rate_updates = now, c.env_steps, c.updates
        episode = int(worlds.episode_of[w])
        row = episode_row(
            episode,
            train_seed(cfg, episode),
            c.env_steps,
            c.updates,
            eps,
            learner.optimizer,
            learner.losses,
            learner.qs,
            worlds.reward[w],
            worlds.terms,
            w,
            res.info["metrics"][w],
            self.sps,
            self.ups,
            self.wall0 + now - self.t0,
        )
        self.log.episode(row)
        self.recent.append(row)
        if self.on_episode is not None:
            self.on_episode(row)
        self.progress.advance(self.recent)
        last = c.episodes_done == cfg.episodes
        if c.episodes_done % cfg.target_update_episodes == 0:
            learner.sync_target()
            self.result.target_copies.append(c.episodes_done)
        if (cfg.eval_every and c.episodes_done % cfg.eval_every == 0) or last:
            self.evaluate()
        if c.episodes_done % cfg.checkpoint_every == 0 or last or c.episodes_done == self.stop_at:
            learner.checkpoint(self.wall())
        return True

    def step_budget_spent(self) -> None:
        """A run stopped by ``max_env_steps`` evaluates and checkpoints where it stopped."""
        c = self.c
        if c.episodes_done < self.cfg.episodes and c.episodes_done != self.stop_at:
            if c.env_steps >= (self.cfg.max_env_steps or math.inf):
                self.evaluate()
            self.learner.checkpoint(self.wall())

    def evaluate(self) -> None:
        """A greedy evaluation on validation seeds; the best one so far is ``best.pt``."""
        c, learner, wall = self.c, self.learner, self.wall()
        t0 = time.perf_counter()
        summary = evaluate_greedy(learner.online, self.cfg)
        c.eval_s += time.perf_counter() - t0
        row: dict[str, Any] = {
            "episode": c.episodes_done,
            "env_steps": c.env_steps,
            "updates": c.updates,
            # training time so far, evaluations excluded (time-to-quality reads this)
            "train_wall_s": wall - c.eval_s,
        }
        for k in EVAL_KEYS:
            for s in ("mean", "ci95_low", "ci95_high"):
                row[f"{k}_{s}"] = summary[k][s]
        self.log.evaluation(row)
        self.result.evaluations.append(row)
        eta = summary["eta"]["mean"]
        if math.isfinite(eta) and eta > c.best_eta:
            c.best_eta, c.best_episode = eta, c.episodes_done
            save_checkpoint(learner.out / "best.pt", learner.payload(optimizer=False))

    def close(self) -> None:
        self.progress.close()
        self.log.close()


def evaluate_greedy(net: QNetwork, cfg: TrainConfig) -> dict[str, dict[str, float]]:
    policy = CedaPolicy(
        copy.deepcopy(net),
        mask_actions=cfg.mask_actions,
        give_way=cfg.give_way,
        no_reversal=cfg.no_reversal,
        action_space=cfg.action_space,
        decide_every=cfg.decide_every,
        obs_features=cfg.obs_features,
    )
    records = run_episodes(
        policy, cfg.env, cfg.eval_episodes, seed=cfg.eval_seed, num_envs=min(8, cfg.eval_episodes)
    )
    return summarize(records)


class ExplorationHold:
    """Temporally extended ε-greedy: an exploratory choice lasts a geometric number of
    steps (mean ``mean``) unless it turns illegal; greedy steps in between are not taken
    while a hold runs. Holds end with their episode (so a checkpoint, written at an
    episode's end, never has to store one for a single world)."""

    def __init__(self, num_envs: int, num_drones: int, mean: float) -> None:
        self.p = 1.0 / mean
        self.left = np.zeros((num_envs, num_drones), np.int64)
        self.choice = np.zeros((num_envs, num_drones), np.int64)

    def choose(
        self,
        random_actions: np.ndarray,
        explore: np.ndarray,
        legal: np.ndarray | None,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray]:
        held = self.left > 0
        if legal is not None:
            held &= np.take_along_axis(legal, self.choice[..., None], axis=-1)[..., 0]
        start = explore & ~held
        self.choice = np.where(start, random_actions, self.choice)
        self.left = np.where(start, rng.geometric(self.p, self.left.shape), self.left * held)
        explore = held | start
        self.left = np.maximum(self.left - explore, 0)
        return self.choice.copy(), explore


def load_run_config(out: str | Path) -> TrainConfig:
    """The config of an existing run folder (from its latest checkpoint)."""
    path = Path(out) / "checkpoint.pt"
    if not path.exists():
        raise CheckpointError(f"cannot resume: {str(path)!r} does not exist")
    return TrainConfig.from_dict(load_checkpoint(path)["config"])


__all__ = ["Counters", "TrainResult", "load_run_config", "train"]
