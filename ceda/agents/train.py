"""``ceda train``: the CEDA training loop (paper Algorithm 1), readable top to bottom.

B worlds (``num_envs``; the paper uses one) step together in the batched core. Every
world-step is folded into the joint replay buffer (n-step when asked); ``updates_per_step``
gradient updates follow per collected world-step once ``learning_starts`` transitions are
stored. ε decays per finished episode; the target network is hard-copied every K finished
episodes. Training episode e uses environment seed ``10^9 + 10^6·seed + e`` (never an
evaluation seed), so a resumed run meets exactly the episodes it would have met.

Run folder: ``config.yaml``, ``episodes.csv`` (one row per finished episode: SPEC §5
metrics, reward components, loss, ε, lr, throughput), ``eval.csv`` (greedy evaluations on
fixed seeds), ``checkpoint.pt`` + ``replay.npz`` (the latest state, for ``--resume``),
``best.pt`` (the best greedy evaluation so far), ``tb/`` (TensorBoard, when installed).
"""

from __future__ import annotations

import copy
import csv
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
from ceda.agents.masking import masked
from ceda.agents.network import QNetwork
from ceda.agents.policy import CedaPolicy
from ceda.agents.replay import DecisionFolder, JointReplayBuffer, NStepFolder
from ceda.agents.schedules import epsilon_at, learning_rate
from ceda.config import write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.metrics import METRIC_KEYS
from ceda.env.observation import ObservationLayout, joint_observations
from ceda.env.reward import REWARD_TERMS
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize

EVAL_KEYS = ("eta", "delivered", "unserved_w3", "landed_all", "objective", "drone_collisions")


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


def env_layout(cfg: TrainConfig) -> ObservationLayout:
    return ObservationLayout.from_config(cfg.env)


def training_progress(cfg: TrainConfig, c: Counters) -> float:
    """Fraction of training done: of the episodes, or of the step budget if that is nearer."""
    done = c.episodes_done / cfg.episodes
    if cfg.max_env_steps:
        done = max(done, c.env_steps / cfg.max_env_steps)
    return min(done, 1.0)


def build_network(cfg: TrainConfig) -> QNetwork:
    return QNetwork(cfg.env.num_drones * cfg.env.obs_dim, cfg.hidden, outputs(cfg), cfg.dueling)


def outputs(cfg: TrainConfig) -> int:
    return num_outputs(cfg.action_space, cfg.env.num_patients)


def run_signature(cfg: TrainConfig) -> dict[str, Any]:
    return signature(cfg.env, cfg.hidden, cfg.dueling, outputs(cfg))


def episode_columns(n: int) -> list[str]:
    metrics: list[str] = []
    for k in METRIC_KEYS:
        metrics += [f"{k}_{i}" for i in range(n)] if k in ("landed", "battery") else [k]
    return [
        "episode",
        "seed",
        "env_steps",
        "updates",
        "epsilon",
        "lr",
        "loss",
        "q_mean",
        "reward",
        *(f"r_{t}" for t in REWARD_TERMS),
        *metrics,
        "env_steps_per_s",
        "updates_per_s",
        "wall_s",
    ]


class RunLog:
    """CSV files (and TensorBoard when installed) of one run folder."""

    def __init__(self, out: Path, num_drones: int, resume_at: int | None) -> None:
        self.episode_cols = episode_columns(num_drones)
        self.eval_cols = [
            "episode",
            "env_steps",
            "updates",
            "train_wall_s",
            *(f"{k}_{s}" for k in EVAL_KEYS for s in ("mean", "ci95_low", "ci95_high")),
        ]
        self.episodes = self._open(out / "episodes.csv", self.episode_cols, resume_at)
        self.evals = self._open(out / "eval.csv", self.eval_cols, resume_at, by_count=False)
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"), purge_step=resume_at)
        except Exception:  # tensorboard is optional
            self.tb = None

    @staticmethod
    def _open(
        path: Path, cols: list[str], resume_at: int | None, by_count: bool = True
    ) -> tuple[Any, csv.DictWriter]:
        kept: list[dict[str, str]] = []
        if resume_at is not None and path.exists():
            # drop rows written after the checkpoint (the resumed run redoes that work):
            # episode rows are in finish order, so the checkpoint's rows are the first
            # `episodes_done`; evaluation rows carry the count they were made at
            with path.open(newline="") as fh:
                rows = list(csv.DictReader(fh))
            if by_count:
                kept = rows[:resume_at]
            else:
                kept = [r for r in rows if int(r["episode"]) <= resume_at]
        fh = path.open("w", newline="")
        writer = csv.DictWriter(fh, fieldnames=cols)
        writer.writeheader()
        writer.writerows(kept)
        fh.flush()
        return fh, writer

    def episode(self, row: dict[str, Any]) -> None:
        fh, writer = self.episodes
        writer.writerow(row)
        fh.flush()
        if self.tb is not None:
            for k in ("reward", "eta", "delivered", "landed_all", "loss", "epsilon"):
                v = row.get(k)
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(f"train/{k}", v, row["episode"])

    def evaluation(self, row: dict[str, Any]) -> None:
        fh, writer = self.evals
        writer.writerow(row)
        fh.flush()
        if self.tb is not None:
            for k in EVAL_KEYS:
                v = row.get(f"{k}_mean")
                if isinstance(v, float) and math.isfinite(v):
                    self.tb.add_scalar(f"eval/{k}", v, row["episode"])

    def close(self) -> None:
        for fh, _ in (self.episodes, self.evals):
            fh.close()
        if self.tb is not None:
            self.tb.close()


def evaluate_greedy(net: QNetwork, cfg: TrainConfig) -> dict[str, dict[str, float]]:
    policy = CedaPolicy(
        copy.deepcopy(net),
        mask_actions=cfg.mask_actions,
        action_space=cfg.action_space,
        decide_every=cfg.decide_every,
    )
    records = run_episodes(
        policy, cfg.env, cfg.eval_episodes, seed=cfg.eval_seed, num_envs=min(8, cfg.eval_episodes)
    )
    return summarize(records)


def _payload(
    cfg: TrainConfig,
    online: QNetwork,
    target: QNetwork,
    optimizer: torch.optim.Optimizer,
    c: Counters,
    rng: np.random.Generator,
) -> dict[str, Any]:
    return {
        "config": json.dumps(cfg.to_dict()),
        "signature": run_signature(cfg),
        "model": online.state_dict(),
        "target": target.state_dict(),
        "optimizer": optimizer.state_dict(),
        "counters": dict(vars(c)),
        "rng": {"numpy": json.dumps(rng.bit_generator.state), "torch": torch.get_rng_state()},
    }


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
    out = Path(out)
    torch.set_num_threads(cfg.threads)
    b, n = cfg.num_envs, cfg.env.num_drones

    # ---- networks, optimizer, buffer, counters (fresh or from the last checkpoint)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    online = build_network(cfg)
    target = build_network(cfg)
    target.load_state_dict(online.state_dict())
    # fused Adam: 9–11 % faster per update on this CPU (benchmarks/learner_micro.py)
    optimizer = torch.optim.Adam(online.parameters(), lr=cfg.lr, fused=True)
    buffer = JointReplayBuffer(cfg.buffer_size, n, cfg.env.obs_dim)
    c = Counters()
    if resume:
        ckpt = load_checkpoint(out / "checkpoint.pt")
        check_signature(ckpt, run_signature(cfg), out / "checkpoint.pt")
        online.load_state_dict(ckpt["model"])
        target.load_state_dict(ckpt["target"])
        optimizer.load_state_dict(ckpt["optimizer"])
        c = Counters(**ckpt["counters"])
        rng.bit_generator.state = json.loads(ckpt["rng"]["numpy"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        # episodes in flight at the checkpoint are abandoned: new ones take fresh ids
        # (c.next_episode), so no id (and no seed) is ever played twice
        if (out / "replay.npz").exists():
            buffer.load(out / "replay.npz")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "config.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    log = RunLog(out, n, c.episodes_done if resume else None)
    result = TrainResult(out, c)
    space = make_action_space(cfg.action_space, cfg.env, cfg.mask_actions)
    # target choices are held between events and learned over the steps they were held
    # (ceda/agents/actions.py DecisionClock); primitive moves are decided every step
    clock = DecisionClock(cfg.decide_every) if cfg.action_space == "targets" else None
    if clock is None:
        folder: NStepFolder | DecisionFolder = NStepFolder(
            cfg.n_step, cfg.gamma, b, n, cfg.env.obs_dim
        )
    else:
        folder = DecisionFolder(cfg.gamma, b, n, cfg.env.obs_dim)

    def evaluate_now() -> None:
        wall = wall0 + time.perf_counter() - t0
        _evaluate(cfg, online, target, optimizer, c, rng, log, result, out, wall)

    def checkpoint() -> None:
        c.wall_s = wall0 + (time.perf_counter() - t0)
        save_checkpoint(out / "checkpoint.pt", _payload(cfg, online, target, optimizer, c, rng))
        if cfg.save_replay:
            buffer.save(out / "replay.npz")

    # ---- worlds: each plays one episode id at a time
    env = VecDroneDeliveryEnv(b, cfg.env, seed=0, autoreset=False)
    episode_of = np.arange(c.next_episode, c.next_episode + b)
    c.next_episode += b
    obs = env.reset_worlds(list(range(b)), [train_seed(cfg, int(e)) for e in episode_of])
    space.reset(env)
    hold = ExplorationHold(b, n, cfg.explore_hold)
    ep_reward = np.zeros((b, n), np.float64)
    ep_terms = {t: np.zeros(b, np.float64) for t in REWARD_TERMS}
    losses: deque[float] = deque(maxlen=1000)
    qs: deque[float] = deque(maxlen=1000)
    recent: deque[dict[str, Any]] = deque(maxlen=100)
    t0, wall0 = time.perf_counter(), c.wall_s
    rate_t, rate_steps, rate_updates = t0, c.env_steps, c.updates
    sps = ups = math.nan  # env-steps/s and updates/s over the last second or more
    stop_at = None if stop_after is None else c.episodes_done + stop_after

    progress = _progress(show_progress, cfg.episodes, c.episodes_done)
    try:
        budget = cfg.max_env_steps or math.inf
        while (
            c.episodes_done < cfg.episodes
            and c.env_steps < budget
            and (stop_at is None or c.episodes_done < stop_at)
        ):
            # ---- act: ε-greedy for every drone of every world in one forward pass
            frac = training_progress(cfg, c)
            eps = epsilon_at(frac, cfg.eps_start, cfg.eps_end, cfg.eps_fraction)
            with torch.no_grad():
                q = online(torch.from_numpy(joint_observations(obs)))
            legal = space.legal(obs)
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
                random_actions, explore = hold.choose(random_actions, explore, legal, rng)
            actions = np.where(explore, random_actions, actions)
            if clock is not None:  # only worlds at a decision point take the new choices
                assert legal is not None
                decided = clock.due(legal)
                actions = clock.hold(decided, actions)

            # ---- step the worlds and store the joint transitions
            active = ~env.state.landed if cfg.mask_landed else np.ones((b, n), bool)
            res = env.step(space.to_moves(actions, env))
            terminated, ended = res.terminated, res.terminated | res.truncated
            done = terminated[:, None] | (env.state.landed & cfg.mask_landed)  # no bootstrap
            step = (obs, actions, res.reward, res.obs, done, active, terminated, ended)
            if isinstance(folder, DecisionFolder):
                ready = folder.push(*step, decided=decided)
            else:
                ready = folder.push(*step)
            if ready:
                buffer.add(**ready)
            c.env_steps += b
            ep_reward += res.reward
            for t in REWARD_TERMS:
                ep_terms[t] += res.info["reward_terms"][t].sum(axis=1)

            # ---- learn: updates_per_step updates per collected world-step
            if len(buffer) >= max(cfg.learning_starts, cfg.batch_size):
                c.update_debt += b * cfg.updates_per_step
                lr = learning_rate(cfg.lr_schedule, cfg.lr, cfg.lr_final, training_progress(cfg, c))
                for group in optimizer.param_groups:
                    group["lr"] = lr
                while c.update_debt >= 1.0:
                    stats = update(
                        online,
                        target,
                        optimizer,
                        buffer.sample(cfg.batch_size, rng),
                        double=cfg.double_dqn,
                        loss_kind=cfg.loss,
                        grad_clip=cfg.grad_clip,
                        legal_fn=space.legal_torch,
                    )
                    losses.append(stats["loss"])
                    qs.append(stats["q_mean"])
                    c.updates += 1
                    c.update_debt -= 1.0

            # ---- finished episodes: log, copy target, evaluate, checkpoint, restart
            obs = res.obs
            finished = np.flatnonzero(ended)
            for w in finished:
                if c.episodes_done >= cfg.episodes or c.episodes_done == stop_at:
                    break  # episodes beyond the budget finished in the same step
                c.episodes_done += 1
                now = time.perf_counter()
                if now - rate_t > 1.0:
                    sps = (c.env_steps - rate_steps) / (now - rate_t)
                    ups = (c.updates - rate_updates) / (now - rate_t)
                    rate_t, rate_steps, rate_updates = now, c.env_steps, c.updates
                rec = res.info["metrics"][w]
                row = _episode_row(
                    int(episode_of[w]),
                    train_seed(cfg, int(episode_of[w])),
                    c,
                    eps,
                    optimizer,
                    losses,
                    qs,
                    ep_reward[w],
                    ep_terms,
                    w,
                    rec,
                    sps,
                    ups,
                    wall0 + now - t0,
                )
                log.episode(row)
                recent.append(row)
                if on_episode is not None:
                    on_episode(row)
                progress.advance(recent)
                if c.episodes_done % cfg.target_update_episodes == 0:
                    target.load_state_dict(online.state_dict())
                    result.target_copies.append(c.episodes_done)
                if (cfg.eval_every and c.episodes_done % cfg.eval_every == 0) or (
                    c.episodes_done == cfg.episodes
                ):
                    evaluate_now()
                if (
                    c.episodes_done % cfg.checkpoint_every == 0
                    or c.episodes_done == cfg.episodes
                    or c.episodes_done == stop_at
                ):
                    checkpoint()
            if finished.size:
                ep_reward[finished] = 0.0
                for t in REWARD_TERMS:
                    ep_terms[t][finished] = 0.0
                episode_of[finished] = np.arange(c.next_episode, c.next_episode + finished.size)
                c.next_episode += finished.size
                obs = env.reset_worlds(
                    finished.tolist(), [train_seed(cfg, int(e)) for e in episode_of[finished]]
                )
                space.reset(env, finished)
                hold.left[finished] = 0
                if clock is not None:
                    clock.reset(finished)
        if c.episodes_done < cfg.episodes and c.episodes_done != stop_at:  # step budget
            if c.env_steps >= budget:
                evaluate_now()
            checkpoint()
    except KeyboardInterrupt:
        checkpoint()  # Ctrl-C keeps the work done so far
        raise
    finally:
        progress.close()
        log.close()
    c.wall_s = wall0 + (time.perf_counter() - t0)
    return result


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


def _episode_row(
    episode: int,
    seed: int,
    c: Counters,
    eps: float,
    optimizer: torch.optim.Optimizer,
    losses: deque[float],
    qs: deque[float],
    reward: np.ndarray,
    terms: dict[str, np.ndarray],
    w: int,
    rec: dict[str, Any],
    sps: float,
    ups: float,
    wall: float,
) -> dict[str, Any]:
    row: dict[str, Any] = {
        "episode": episode,
        "seed": seed,
        "env_steps": c.env_steps,
        "updates": c.updates,
        "epsilon": eps,
        "lr": optimizer.param_groups[0]["lr"],
        "loss": float(np.mean(losses)) if losses else math.nan,
        "q_mean": float(np.mean(qs)) if qs else math.nan,
        "reward": float(reward.sum()),
        **{f"r_{t}": float(terms[t][w]) for t in REWARD_TERMS},
        "env_steps_per_s": sps,
        "updates_per_s": ups,
        "wall_s": wall,
    }
    losses.clear()
    qs.clear()
    for k, v in rec.items():
        if isinstance(v, list):
            row.update({f"{k}_{i}": x for i, x in enumerate(v)})
        else:
            row[k] = v
    return row


def _evaluate(
    cfg: TrainConfig,
    online: QNetwork,
    target: QNetwork,
    optimizer: torch.optim.Optimizer,
    c: Counters,
    rng: np.random.Generator,
    log: RunLog,
    result: TrainResult,
    out: Path,
    wall: float,
) -> None:
    t0 = time.perf_counter()
    summary = evaluate_greedy(online, cfg)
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
    log.evaluation(row)
    result.evaluations.append(row)
    eta = summary["eta"]["mean"]
    if math.isfinite(eta) and eta > c.best_eta:
        c.best_eta, c.best_episode = eta, c.episodes_done
        payload = _payload(cfg, online, target, optimizer, c, rng)
        del payload["optimizer"], payload["target"]
        save_checkpoint(out / "best.pt", payload)


class _progress:
    """A rich progress bar with live means of the last 100 episodes (or nothing)."""

    def __init__(self, show: bool, total: int, done: int) -> None:
        self.bar = None
        if not show:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(
            TextColumn("train"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[stats]}"),
        )
        self.task = self.bar.add_task("train", total=total, completed=done, stats="")
        self.bar.start()

    def advance(self, recent: deque[dict[str, Any]]) -> None:
        if self.bar is None:
            return

        def mean(k: str) -> float:
            vals = [r[k] for r in recent if r.get(k) is not None]
            return float(np.mean(vals)) if vals else math.nan

        stats = (
            f"R {mean('reward'):8.1f}  η {mean('eta'):.2f}  delivered {mean('delivered'):.2f}"
            f"  landed {mean('landed_all'):.2f}  ε {recent[-1]['epsilon']:.3f}"
        )
        self.bar.update(self.task, advance=1, stats=stats)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def load_run_config(out: str | Path) -> TrainConfig:
    """The config of an existing run folder (from its latest checkpoint)."""
    path = Path(out) / "checkpoint.pt"
    if not path.exists():
        raise CheckpointError(f"cannot resume: {str(path)!r} does not exist")
    return TrainConfig.from_dict(load_checkpoint(path)["config"])


__all__ = ["Counters", "TrainResult", "load_run_config", "train"]
