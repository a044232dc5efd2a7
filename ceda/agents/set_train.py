"""``ceda train-set``: the token-set CEDA over a distribution of worlds (issue 16).

Still CEDA: centralized training, one network shared by every drone, a replay buffer of
every drone's transitions, learned from the world's reward by Double DQN. Each round draws
a world (:class:`~ceda.agents.worlds.WorldDistribution`) and plays ``num_envs`` episodes
of it together in the batched core on training seeds ``10^9 + 10^6·seed + 10^3·round + i``.
Choices are held between events (:class:`~ceda.agents.actions.DecisionClock`): a stored
transition runs from one decision of a drone to its next (SMDP Q-learning: the reward
summed with discount over the held steps, bootstrapped with ``γ^k``), so the buffer holds
decisions, padded to ``M_MAX`` patients and ``N_MAX`` drones. Greedy evaluations run on
validation seeds 100 000+ of the hard suite and ``baseline``; the best is ``best.pt``.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F

from ceda.agents.checkpoint import (
    CheckpointError,
    differences,
    load_checkpoint,
    save_checkpoint,
)
from ceda.agents.set_network import SetQNetwork
from ceda.agents.set_policy import SetPolicy, set_payload, set_sizes
from ceda.agents.tokens import F_ME, F_PARTNER, F_PATIENT, F_STAGE, Tokens
from ceda.agents.training_log import open_log
from ceda.agents.worlds import WorldDistribution, scenario_config
from ceda.config import HARD_SCENARIOS, RewardConfig, write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.errors import ConfigError
from ceda.experiments.definitions import file_digest
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize

M_MAX, N_MAX, K = 32, 8, 5
A_MAX = M_MAX + K + 2


@dataclass
class SetTrainConfig:
    seed: int = 0
    rounds: int = 400  # world draws, num_envs episodes each
    minutes: float = 0.0  # stop after this much training wall time (0: no limit)
    # a checkpoint (no evaluation) at the end of the first round this long after the last
    # one, so a kill loses minutes, not the eval_every rounds between evaluations
    checkpoint_minutes: float = 2.0
    num_envs: int = 16
    d: int = 64
    heads: int = 4
    mix: bool = False  # the token transformer block: measured 3x the update cost
    buffer_size: int = 150_000  # decision transitions
    batch_size: int = 256
    learning_starts: int = 2_000
    updates_per_row: float = 0.125  # gradient updates per stored decision transition
    gamma: float = 0.99
    lr: float = 3e-4
    grad_clip: float = 1.0
    target_every: int = 250  # updates between hard target copies
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.4  # of the rounds (or of the minutes, if nearer)
    decide_every: int = 10
    calm_stages: bool = False  # staging and hold cells avoid wind (PositionActions)
    home_waits: bool = False  # "land" while patients are to come waits by the zone
    eval_every: int = 20  # rounds
    eval_episodes: int = 4  # per validation scenario
    eval_seed: int = 100_000
    threads: int = 1
    # a token-set checkpoint whose weights start the run (fine-tuning); "" starts fresh
    init: str = ""
    distribution: WorldDistribution = field(default_factory=WorldDistribution)
    # the training reward: the paper's terms without the shaping toward the nearest
    # patient and the clean-cell bonus (the executor flies the paths), plus the abandon
    # charge that closes the early-landing loophole (docs/model-card.md)
    reward: RewardConfig = field(
        default_factory=lambda: RewardConfig(shaping=0.0, clean=0.0, abandon=100.0)
    )

    def __post_init__(self) -> None:
        for f in fields(self):  # NaN passes every range check below: refuse it by name
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                hint = " (0: no limit)" if f.name == "minutes" else ""
                raise ConfigError(f"{f.name} = {v} must be a finite number{hint}")
        for name, lo in (("rounds", 1), ("num_envs", 1), ("batch_size", 1), ("eval_every", 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or v < lo:
                raise ConfigError(f"{name} = {v!r} is out of range [{lo}, inf)")
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"gamma = {self.gamma} is out of range (0, 1]")
        if self.minutes < 0:
            raise ConfigError(f"minutes = {self.minutes} is out of range [0, inf)")
        if self.checkpoint_minutes <= 0:
            raise ConfigError(
                f"checkpoint_minutes = {self.checkpoint_minutes} is out of range (0, inf)"
            )
        for name in ("eps_start", "eps_end"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"{name} = {v} is out of range [0, 1]")
        if self.eval_episodes < 1:
            raise ConfigError(f"eval_episodes = {self.eval_episodes} is out of range [1, inf)")


class TokenReplay:
    """Decision transitions, padded to ``M_MAX`` patients and ``N_MAX − 1`` partners."""

    SHAPES: ClassVar[dict[str, tuple[tuple[int, ...], Any]]] = {
        "me": ((F_ME,), np.float32),
        "patients": ((M_MAX, F_PATIENT), np.float32),
        "patient_mask": ((M_MAX,), bool),
        "stages": ((K, F_STAGE), np.float32),
        "partners": ((N_MAX - 1, F_PARTNER), np.float32),
        "partner_mask": ((N_MAX - 1,), bool),
        "legal": ((A_MAX,), bool),
    }

    def __init__(self, capacity: int) -> None:
        self.capacity, self.size, self.at = capacity, 0, 0
        self.obs = {k: np.zeros((capacity, *s), t) for k, (s, t) in self.SHAPES.items()}
        self.nxt = {k: np.zeros((capacity, *s), t) for k, (s, t) in self.SHAPES.items()}
        self.action = np.zeros(capacity, np.int64)
        self.ret = np.zeros(capacity, np.float32)
        self.discount = np.zeros(capacity, np.float32)  # γ^k, 0 at a terminal

    def add(self, obs: dict, action: np.ndarray, ret: np.ndarray, disc: np.ndarray, nxt: dict):
        k = len(action)
        idx = (self.at + np.arange(k)) % self.capacity
        for name in self.SHAPES:
            self.obs[name][idx] = obs[name]
            self.nxt[name][idx] = nxt[name]
        self.action[idx], self.ret[idx], self.discount[idx] = action, ret, disc
        self.at = (self.at + k) % self.capacity
        self.size = min(self.size + k, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        i = rng.integers(0, self.size, n)
        out = {f"o_{k}": torch.from_numpy(v[i]) for k, v in self.obs.items()}
        out |= {f"n_{k}": torch.from_numpy(v[i]) for k, v in self.nxt.items()}
        out |= {
            "action": torch.from_numpy(self.action[i]),
            "ret": torch.from_numpy(self.ret[i]),
            "discount": torch.from_numpy(self.discount[i]),
        }
        return out


def padded(t: Tokens, legal: np.ndarray) -> dict[str, np.ndarray]:
    """Every drone's tokens and legal choices ``[B, N, ...]``, padded to the buffer's shapes."""
    b, n, m = t.patients.shape[:3]
    p = t.partners.shape[2]
    out = {k: np.zeros((b, n, *s), ty) for k, (s, ty) in TokenReplay.SHAPES.items()}
    out["me"][:] = t.me
    out["patients"][:, :, :m] = t.patients
    out["patient_mask"][:, :, :m] = t.patient_mask
    out["stages"][:] = t.stages
    out["partners"][:, :, :p] = t.partners
    out["partner_mask"][:, :, :p] = t.partner_mask
    out["legal"][:, :, :m] = legal[..., :m]
    out["legal"][:, :, M_MAX:] = legal[..., m:]
    return out


def pad_action(a: np.ndarray, m: int) -> np.ndarray:
    return np.where(a < m, a, a + (M_MAX - m))


def q_of(net: SetQNetwork, b: dict[str, torch.Tensor], pre: str) -> torch.Tensor:
    return net(*(b[f"{pre}_{k}"] for k in Tokens.__dataclass_fields__))


def update(
    net: SetQNetwork, target: SetQNetwork, opt: torch.optim.Optimizer, b: dict, cfg
) -> float:
    """One Double DQN step on a batch of decision transitions (Huber loss)."""
    q = q_of(net, b, "o").gather(1, b["action"][:, None])[:, 0]
    with torch.no_grad():
        nxt = q_of(net, b, "n").masked_fill(~b["n_legal"], -torch.inf).argmax(1, keepdim=True)
        y = b["ret"] + b["discount"] * q_of(target, b, "n").gather(1, nxt)[:, 0]
    loss = F.smooth_l1_loss(q, y)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
    opt.step()
    return float(loss.detach())


class OpenDecisions:
    """Each drone's decision in flight: its tokens, choice and discounted reward so far."""

    def __init__(self, b: int, n: int, m: int, gamma: float) -> None:
        self.open = np.zeros((b, n), bool)
        self.ret = np.zeros((b, n), np.float64)
        self.disc = np.ones((b, n), np.float64)
        self.action = np.zeros((b, n), np.int64)
        self.rows = {k: np.zeros((b, n, *sh), ty) for k, (sh, ty) in TokenReplay.SHAPES.items()}
        self.m, self.gamma = m, gamma

    def close(self, where: np.ndarray, buf: TokenReplay, nxt: dict | None, terminal: bool) -> int:
        """Store the open decisions ``where`` (``bool[B, N]``) that end now; ``nxt``: the
        padded rows ``[B, N, ...]`` they bootstrap from (ignored when ``terminal``)."""
        sel = where & self.open
        if not sel.any():
            return 0
        w, d = np.nonzero(sel)
        obs = {k: v[w, d] for k, v in self.rows.items()}
        if terminal or nxt is None:
            disc = np.zeros(len(w))
            after = {k: np.zeros_like(v) for k, v in obs.items()}
        else:
            disc = self.disc[w, d]
            after = {k: v[w, d] for k, v in nxt.items()}
        buf.add(obs, pad_action(self.action[w, d], self.m), self.ret[w, d], disc, after)
        self.open[w, d] = False
        return len(w)

    def start(self, where: np.ndarray, rows: dict[str, np.ndarray], action: np.ndarray) -> None:
        """Open decisions for drones ``where`` with their padded rows ``[B, N, ...]``."""
        w, d = np.nonzero(where)
        for k, v in rows.items():
            self.rows[k][w, d] = v[w, d]
        self.open[w, d] = True
        self.ret[w, d] = 0.0
        self.disc[w, d] = 1.0
        self.action[w, d] = action[w, d]

    def accrue(self, reward: np.ndarray, live: np.ndarray) -> None:
        on = live[:, None] & self.open
        self.ret += np.where(on, self.disc * reward, 0.0)
        self.disc = np.where(on, self.disc * self.gamma, self.disc)


VALIDATION = (*HARD_SCENARIOS, "baseline")


@dataclass
class SetCounters:
    rounds_done: int = 0
    episodes: int = 0
    env_steps: int = 0
    rows: int = 0
    updates: int = 0
    update_debt: float = 0.0
    best_score: float = -math.inf
    best_round: int = -1
    wall_s: float = 0.0


def train_set(cfg: SetTrainConfig, out: str | Path, resume: bool = False, quiet: bool = True):
    """Train (or continue) a token-set CEDA run in folder ``out``; returns its counters."""
    out = Path(out)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = SetQNetwork(cfg.d, cfg.heads, cfg.mix)
    target = copy.deepcopy(net)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    buf = TokenReplay(cfg.buffer_size)
    c = SetCounters()
    if resume:
        ck = load_checkpoint(out / "checkpoint.pt")
        net.load_state_dict(ck["model"])
        target.load_state_dict(ck["target"])
        opt.load_state_dict(ck["optimizer"])
        c = SetCounters(**ck["counters"])
        rng.bit_generator.state = json.loads(ck["rng"])
    else:
        init = None
        if cfg.init:  # loaded before the folder is made: a refused --init leaves nothing
            start_from(net, cfg.init)
            target.load_state_dict(net.state_dict())
            # the path may later hold another network: keep what it held
            init = {"init": cfg.init, "sha256_16": file_digest(cfg.init)}
        out.mkdir(parents=True, exist_ok=True)
        if init is not None:
            write_text_atomic(out / "init.json", json.dumps(init) + "\n")
        write_text_atomic(out / "config.json", json.dumps(asdict(cfg), indent=1) + "\n")
    # on a resume, the logs are cut back to what the checkpoint covers (the rounds after
    # it are played again)
    log = _Log(out, c if resume else None)
    t0, wall0 = time.perf_counter(), c.wall_s
    last_checkpoint = t0
    policy = SetPolicy(net, seed=cfg.seed, **_execution(cfg))

    def wall() -> float:
        return wall0 + time.perf_counter() - t0

    def progress() -> float:
        done = c.rounds_done / cfg.rounds
        if cfg.minutes:
            done = max(done, wall() / (60 * cfg.minutes))
        return min(done, 1.0)

    def budget_left() -> bool:
        return c.rounds_done < cfg.rounds and not (cfg.minutes and wall() >= 60 * cfg.minutes)

    def checkpoint() -> None:
        nonlocal last_checkpoint
        c.wall_s = wall()
        payload = set_payload(net, {"target": target.state_dict()})
        payload |= {"optimizer": opt.state_dict(), "counters": asdict(c)}
        payload |= {"rng": json.dumps(rng.bit_generator.state), "config": asdict(cfg)}
        payload |= _execution(cfg)
        save_checkpoint(out / "checkpoint.pt", payload)
        last_checkpoint = time.perf_counter()

    if cfg.init and not resume:  # round 0: the starting network's validation score
        _evaluate(cfg, net, c, log, out, wall())
    while budget_left():
        frac = min(progress() / cfg.eps_fraction, 1.0)
        eps = cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)
        world = cfg.distribution.sample(rng, cfg.reward)
        seeds = [10**9 + 10**6 * cfg.seed + 10**3 * c.rounds_done + i for i in range(cfg.num_envs)]
        loss = play_round(cfg, world, seeds, policy, target, opt, buf, c, rng, eps)
        c.rounds_done += 1
        first = c.episodes - len(loss["records"])
        for i, (w, rec) in enumerate(loss["records"]):
            log.episode(c, first + i, seeds[w], world, rec, eps, loss["loss"], wall())
        if c.rounds_done % cfg.eval_every == 0 or not budget_left():
            # evaluate, then checkpoint (also where the wall-time budget ends)
            _evaluate(cfg, net, c, log, out, wall())
            checkpoint()
        elif time.perf_counter() - last_checkpoint >= 60 * cfg.checkpoint_minutes:
            checkpoint()
        if not quiet:
            eta = np.mean([r["eta"] for _, r in loss["records"]])
            print(
                f"round {c.rounds_done} eps {eps:.2f} rows {c.rows} updates {c.updates} "
                f"loss {loss['loss']:.3f} eta {eta:.3f}",
                flush=True,
            )
    log.close()
    c.wall_s = wall()
    return c


def _execution(cfg: SetTrainConfig) -> dict[str, Any]:
    """How the network's choices are flown: trained with, saved with, played with."""
    return {
        "decide_every": cfg.decide_every,
        "calm_stages": cfg.calm_stages,
        "home_waits": cfg.home_waits,
    }


def start_from(net: SetQNetwork, path: str | Path, widen: bool = False) -> None:
    """Load the weights of token-set checkpoint ``path`` into ``net`` (same sizes).
    ``widen``: a network without the plan token may start one with it (the plan's kind
    code starts as the stages', so the plan token starts as one more stage)."""
    data = load_checkpoint(path)
    sizes = set_sizes(data, path)
    state = data["model"]
    if widen and net.plan and not sizes["plan"]:
        sizes["plan"] = True
        state = dict(state)
        state["kind"] = torch.cat([state["kind"], state["kind"][1:2]], dim=0)
    mine = {"d": net.d, "heads": net.heads, "mix": net.mix, "plan": net.plan}
    diff = differences(mine, sizes)
    if diff:
        raise CheckpointError(f"--init {str(path)!r} does not fit this run: " + "; ".join(diff))
    net.load_state_dict(state)


def play_round(cfg, world, seeds, policy, target, opt, buf, c, rng, eps) -> dict[str, Any]:
    """One round: ``num_envs`` episodes of ``world`` played together, every decision
    transition stored, updates made as rows arrive. ``records``: ``(world index, SPEC §5
    metrics)`` in the order the episodes ended."""
    env = VecDroneDeliveryEnv(len(seeds), world, seed=0, autoreset=False)
    env.reset_worlds(list(range(len(seeds))), seeds)
    policy.reset(env)
    policy.net.train()
    b, n, m = len(seeds), world.num_drones, world.num_patients
    open_ = OpenDecisions(b, n, m, cfg.gamma)
    live = np.ones(b, bool)
    records: list[dict[str, Any]] = []
    losses: list[float] = []
    seen = c.rows  # rows already paid for in updates
    while live.any():
        choice, decided, t, legal = policy.decide(env, eps)
        if t is not None:
            rows = padded(t, legal)
            due = decided[:, None] & live[:, None]
            c.rows += open_.close(due, buf, rows, terminal=False)
            open_.start(due & ~env.state.landed, rows, choice)
        res = env.step(policy.execute(choice, decided, env))
        open_.accrue(res.reward, live)
        ended = (res.terminated | res.truncated) & live
        c.rows += open_.close(env.state.landed & live[:, None], buf, None, terminal=True)
        c.rows += open_.close(np.repeat(ended[:, None], n, 1), buf, None, terminal=True)
        c.env_steps += int(live.sum())
        for w in np.flatnonzero(ended):
            records.append((int(w), res.info["metrics"][w]))
        live &= ~ended
        if buf.size >= max(cfg.learning_starts, cfg.batch_size):
            c.update_debt += cfg.updates_per_row * (c.rows - seen)
            while c.update_debt >= 1.0:
                losses.append(update(policy.net, target, opt, buf.sample(cfg.batch_size, rng), cfg))
                c.updates += 1
                c.update_debt -= 1.0
                if c.updates % cfg.target_every == 0:
                    target.load_state_dict(policy.net.state_dict())
        seen = c.rows
    c.episodes += len(records)
    policy.net.eval()
    return {"records": records, "loss": float(np.mean(losses)) if losses else math.nan}


def _evaluate(cfg, net, c, log, out, wall) -> None:
    """Greedy η on validation seeds of every validation scenario; the mean picks best.pt."""
    scores: dict[str, float] = {}
    for name in VALIDATION:
        world = scenario_config(name, cfg.reward)
        policy = SetPolicy(copy.deepcopy(net), **_execution(cfg))
        recs = run_episodes(
            policy, world, cfg.eval_episodes, seed=cfg.eval_seed, num_envs=cfg.eval_episodes
        )
        scores[name] = summarize(recs)["eta"]["mean"]
    score = float(np.mean(list(scores.values())))
    log.evaluation(c, scores, score, wall)
    if score > c.best_score:
        c.best_score, c.best_round = score, c.rounds_done
        payload = set_payload(net, {"counters": asdict(c), **_execution(cfg)})
        save_checkpoint(out / "best.pt", payload)


class _Log:
    EPISODE = (
        "round",
        "episode",
        "seed",
        "num_drones",
        "num_patients",
        "width",
        "t_max",
        "spawn_interval",
        "p_fail",
        "spawn_layout",
        "eta",
        "delivered",
        "spawned",
        "drone_collisions",
        "landed_all",
        "epsilon",
        "loss",
        "rows",
        "updates",
        "env_steps",
        "wall_s",
    )

    def __init__(self, out: Path, resumed: SetCounters | None) -> None:
        # episode rows are written round by round, so the checkpoint's are the first
        # `episodes`; evaluation rows carry the round they were made at
        at = None if resumed is None else resumed.episodes
        self.ep_fh, self.ep = open_log(out / "episodes.csv", self.EPISODE, at)
        at = None if resumed is None else resumed.rounds_done
        cols = ["round", "updates", "wall_s", "score", *VALIDATION]
        self.ev_fh, self.ev = open_log(out / "eval.csv", cols, at, key="round")

    def episode(self, c: SetCounters, episode: int, seed: int, world, rec, eps, loss, wall):
        """One finished episode; ``episode`` numbers the run's episodes from 0 in the
        order they ended, ``seed`` is its training seed."""
        self.ep.writerow(
            {
                "round": c.rounds_done,
                "episode": episode,
                "seed": seed,
                "num_drones": world.num_drones,
                "num_patients": world.num_patients,
                "width": world.width,
                "t_max": world.t_max,
                "spawn_interval": world.spawn_interval,
                "p_fail": round(world.p_fail, 3),
                "spawn_layout": world.spawn_layout,
                "eta": rec["eta"],
                "delivered": rec["delivered"],
                "spawned": rec["spawned"],
                "drone_collisions": rec["drone_collisions"],
                "landed_all": rec["landed_all"],
                "epsilon": round(eps, 4),
                "loss": loss,
                "rows": c.rows,
                "updates": c.updates,
                "env_steps": c.env_steps,
                "wall_s": round(wall, 1),
            }
        )
        self.ep_fh.flush()

    def evaluation(self, c: SetCounters, scores: dict[str, float], score: float, wall) -> None:
        self.ev.writerow(
            {
                "round": c.rounds_done,
                "updates": c.updates,
                "wall_s": round(wall, 1),
                "score": score,
                **scores,
            }
        )
        self.ev_fh.flush()

    def close(self) -> None:
        self.ep_fh.close()
        self.ev_fh.close()
