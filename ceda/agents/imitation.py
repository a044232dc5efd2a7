"""``ceda train-imitate``: the token-set CEDA taught by the clairvoyant planner (issue 26).

Still CEDA: one network shared by every drone, trained centrally, each drone choosing from
its own tokens (:mod:`ceda.agents.tokens`), so it flies decentralized like the shipped
one. What changes is the teacher: instead of the world's reward, the decisions of the
``oracle`` (PyVRP over the whole roster, future patients included: the anticipative
solution, as Baty et al. 2023 imitate for the dynamic VRPTW). The network cannot see the
future; imitating a planner that can teaches it where demand is likely to come, which the
reward teaches slowly.

DAgger (Ross et al. 2011): round 0 the oracle flies and the network's choices are
labelled with the oracle's; from round 1 the network flies (a share ``expert_share`` of
the episodes still flown by the oracle) and every state it visits is labelled with what
the oracle would do there, so it learns to recover from its own mistakes. The oracle
plans alongside on the very same world (it re-plans at every event from the state the
network led to). The aggregate of all labelled decisions trains the network each round.

A label is a *set* of choices: the ones whose target is the oracle's
(:func:`ceda.agents.labels.label_sets`).
The loss is the Fenchel–Young loss of the softmax over the legal choices (Shannon
negentropy regularizer), marginalised over the label set:
``logsumexp(q[legal]) − logsumexp(q[label])``; it is 0 only when all the probability is
on choices the oracle would accept.

Data generation is a job kind (``labels``) of the same backends as ``ceda reproduce``:
a local process pool or Ray, with records identical either way (``tests/test_imitation.py``).
Checkpoints are chosen on validation worlds only: the hard suite and ``baseline`` on
validation seeds 100 000+, plus random worlds drawn on their own entropy (never the
random suite's). Training episodes run on seeds ``10^9 + 10^6·seed + 10^3·round + i``.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ceda.agents.checkpoint import load_checkpoint, save_checkpoint
from ceda.agents.labels import M_PAD, P_PAD
from ceda.agents.set_network import SetQNetwork
from ceda.agents.set_policy import SetPolicy, set_payload
from ceda.agents.set_train import VALIDATION, start_from
from ceda.agents.tokens import Tokens
from ceda.agents.worlds import scenario_config
from ceda.config import HARD_SCENARIOS, PAPER_SCENARIOS, EnvConfig, RewardConfig, write_text_atomic
from ceda.errors import ConfigError
from ceda.experiments.definitions import file_digest

# random training / validation worlds: their own entropy, never the random suite's
TRAIN_ENTROPY, VALID_ENTROPY = 0x7A11, 0x7A12


@dataclass
class ImitationConfig:
    seed: int = 0
    rounds: int = 10  # DAgger rounds
    minutes: float = 0.0  # stop after this much wall time (0: no limit)
    jobs_per_round: int = 8  # each a fresh world draw
    episodes_per_job: int = 2
    expert: str = "oracle"
    # who labels the drones the expert leaves idle while patients may come ("": hold)
    fallback: str = "smart_nnpw+relocate"
    # a scheduler whose target is one more choice, "follow the plan" ("": none); it is then
    # the fallback too
    planner: str = ""
    expert_share: float = 0.25  # of the jobs after round 0, still flown by the expert
    init: str = ""  # a token-set checkpoint to start from; "" starts fresh
    d: int = 64
    heads: int = 4
    epochs: int = 3  # passes over the aggregate per round
    max_updates: int = 600  # per round
    batch_size: int = 256
    lr: float = 3e-4
    grad_clip: float = 1.0
    max_rows: int = 200_000  # the aggregate keeps the newest rows
    decide_every: int = 10
    p_hard: float = 0.4  # share of training worlds that are a hard scenario (fresh maps)
    p_paper: float = 0.1  # ... one of the paper's six
    max_patients: int = 48  # random training worlds are redrawn above these (oracle cost)
    max_drones: int = 12
    max_horizon: int = 900
    eval_episodes: int = 4
    eval_seed: int = 100_000
    valid_random: int = 6  # random validation worlds (their own entropy)
    workers: int = 2
    backend: str = "local"

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{f.name} = {v} must be a finite number")
        for name in (
            "rounds",
            "jobs_per_round",
            "episodes_per_job",
            "epochs",
            "batch_size",
            "max_rows",
            "decide_every",
            "eval_episodes",
            "workers",
            "max_updates",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} = {v!r} is out of range [1, inf)")
        for name in ("expert_share", "p_hard", "p_paper"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"{name} = {v} is out of range [0, 1]")
        if self.p_hard + self.p_paper > 1.0:
            raise ConfigError(f"p_hard + p_paper = {self.p_hard + self.p_paper} exceeds 1")
        if self.minutes < 0:
            raise ConfigError(f"minutes = {self.minutes} is out of range [0, inf)")
        if self.valid_random < 0:
            raise ConfigError(f"valid_random = {self.valid_random} is out of range [0, inf)")
        if not 0 < self.max_patients <= M_PAD:
            raise ConfigError(f"max_patients = {self.max_patients} is out of range [1, {M_PAD}]")
        if not 0 < self.max_drones <= P_PAD + 1:
            raise ConfigError(f"max_drones = {self.max_drones} is out of range [1, {P_PAD + 1}]")
        if self.expert not in ("oracle", "pyvrp+relocate", "smart_nnpw+relocate"):
            raise ConfigError(
                f"expert = {self.expert!r} is unknown: choose oracle, pyvrp+relocate or "
                "smart_nnpw+relocate"
            )
        if self.fallback not in ("", "smart_nnpw+relocate", "smart_edf+relocate"):
            raise ConfigError(
                f"fallback = {self.fallback!r} is unknown: choose '', smart_nnpw+relocate "
                "or smart_edf+relocate"
            )
        if self.planner not in ("", "smart_nnpw+relocate", "smart_edf+relocate"):
            raise ConfigError(
                f"planner = {self.planner!r} is unknown: choose '', smart_nnpw+relocate "
                "or smart_edf+relocate"
            )
        if self.backend not in ("local", "ray"):
            raise ConfigError(f"backend = {self.backend!r} is unknown: choose local or ray")


# ---------------------------------------------------------------- worlds


def _random_world(rng: np.random.Generator, cfg: ImitationConfig, reward: RewardConfig):
    from ceda.random_suite import RandomWorlds

    dist = RandomWorlds()
    for _ in range(1000):  # the caps keep the oracle's labels affordable
        f = dist.draw(rng)
        if (
            f["num_patients"] <= cfg.max_patients
            and f["num_drones"] <= cfg.max_drones
            and f["horizon"] <= cfg.max_horizon
        ):
            return EnvConfig(**f, reward=reward)
    raise ConfigError("no random world within the caps in 1000 draws: raise max_* caps")


def training_world(rng: np.random.Generator, cfg: ImitationConfig, reward: RewardConfig):
    """One training world: a hard or paper scenario on fresh maps, else a random world
    (the random suite's ranges, within the caps, drawn on the trainer's generator)."""
    u = rng.random()
    if u < cfg.p_hard:
        name = HARD_SCENARIOS[int(rng.integers(len(HARD_SCENARIOS)))]
        return scenario_config(name, reward, randomize_map=True)
    if u < cfg.p_hard + cfg.p_paper:
        name = PAPER_SCENARIOS[int(rng.integers(len(PAPER_SCENARIOS)))]
        return scenario_config(name, reward, randomize_map=True)
    return _random_world(rng, cfg, reward)


def validation_worlds(cfg: ImitationConfig, reward: RewardConfig) -> dict[str, EnvConfig]:
    """The worlds checkpoints are chosen on: the hard suite and ``baseline`` (played on
    validation seeds) and ``cfg.valid_random`` random worlds on their own entropy."""
    worlds = {name: scenario_config(name, reward) for name in VALIDATION}
    for k in range(cfg.valid_random):
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence((VALID_ENTROPY, k))))
        worlds[f"valid_random_{k}"] = _random_world(rng, cfg, reward)
    return worlds


# ---------------------------------------------------------------- learning


def fy_loss(q: torch.Tensor, legal: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """The Fenchel–Young loss of the softmax over legal choices, marginalised over the
    label set (see the module docstring); mean over rows."""
    neg = torch.finfo(q.dtype).min
    all_ = torch.logsumexp(q.masked_fill(~legal, neg), dim=-1)
    good = torch.logsumexp(q.masked_fill(~(label & legal), neg), dim=-1)
    return (all_ - good).mean()


class Aggregate:
    """The DAgger data set: every labelled decision so far (the newest ``cap`` rows)."""

    def __init__(self, cap: int) -> None:
        self.cap = cap
        self.data: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.data["me"]) if self.data else 0

    def add(self, rows: dict[str, np.ndarray]) -> None:
        if not rows:
            return
        for k, v in rows.items():  # a NaN feature would turn every later loss into NaN
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                raise ValueError(f"labelled rows hold non-finite {k!r} features")
        if not self.data:
            self.data = {k: v.copy() for k, v in rows.items()}
        else:
            self.data = {k: np.concatenate([self.data[k], rows[k]]) for k in self.data}
        if len(self) > self.cap:
            self.data = {k: v[-self.cap :] for k, v in self.data.items()}

    def batches(self, size: int, rng: np.random.Generator, limit: int):
        idx = rng.permutation(len(self))
        for s in range(0, min(len(idx), limit * size), size):
            j = idx[s : s + size]
            yield {k: torch.from_numpy(v[j]) for k, v in self.data.items()}


def _forward(net: SetQNetwork, b: dict[str, torch.Tensor]) -> torch.Tensor:
    return net(*(b[k] for k in Tokens.__dataclass_fields__))


@dataclass
class ImitationCounters:
    rounds_done: int = 0
    rows: int = 0
    updates: int = 0
    episodes: int = 0
    wall_s: float = 0.0
    best_score: float = -math.inf
    best_round: int = -1


def train_imitation(
    cfg: ImitationConfig, out: str | Path, resume: bool = False, quiet: bool = True
) -> ImitationCounters:
    """Train (or continue) a DAgger run in folder ``out``; returns its counters.

    Resumable: ``checkpoint.pt`` holds the network, optimizer, counters and generator;
    the aggregate (``aggregate.npz``, not for committing) is reloaded when present, else
    the resumed run aggregates afresh from its next round."""
    from ceda.experiments.backends import LocalBackend, RayBackend, SerialBackend

    out = Path(out)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = SetQNetwork(cfg.d, cfg.heads, mix=False, plan=bool(cfg.planner))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    c = ImitationCounters()
    agg = Aggregate(cfg.max_rows)
    reward = RewardConfig()
    if resume:
        ck = load_checkpoint(out / "checkpoint.pt")
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        c = ImitationCounters(**ck["counters"])
        rng.bit_generator.state = json.loads(ck["rng"])
        if (out / "aggregate.npz").exists():
            with np.load(out / "aggregate.npz") as z:
                agg.data = {k: z[k] for k in z.files}
    else:
        if cfg.init:
            start_from(net, cfg.init, widen=True)
        out.mkdir(parents=True, exist_ok=True)
        meta = {"init": cfg.init, "sha256_16": file_digest(cfg.init)} if cfg.init else {}
        write_text_atomic(out / "config.json", json.dumps(asdict(cfg) | meta, indent=1) + "\n")
    log = RoundLog(out / "rounds.csv", ROUND_COLUMNS, resume, c.rounds_done)
    # the label jobs are a kind of the backends' own job function (``execute``)
    if cfg.backend == "ray":
        backend: Any = RayBackend(None, cfg.workers)
    elif cfg.workers == 1:
        backend = SerialBackend()
    else:
        backend = LocalBackend(cfg.workers)
    valid = validation_worlds(cfg, reward)
    t0, wall0 = time.perf_counter(), c.wall_s

    def wall() -> float:
        return wall0 + time.perf_counter() - t0

    try:
        if c.rounds_done == 0 and cfg.init and not resume:
            _validate(cfg, net, c, valid, out, log, wall(), {})
        while c.rounds_done < cfg.rounds and not (cfg.minutes and wall() >= 60 * cfg.minutes):
            r = c.rounds_done
            learner = out / "learner.pt"
            save_checkpoint(learner, set_payload(net, _execution(cfg)))
            specs = []
            for j in range(cfg.jobs_per_round):
                world = training_world(rng, cfg, reward)
                expert_flies = r == 0 or rng.random() < cfg.expert_share
                base = 10**9 + 10**6 * cfg.seed + 10**3 * r + cfg.episodes_per_job * j
                specs.append(
                    {
                        "kind": "labels",
                        "env": world.to_dict(),
                        "seeds": [base + i for i in range(cfg.episodes_per_job)],
                        "model": "" if expert_flies else str(learner),
                        "expert": cfg.expert,
                        "fallback": cfg.fallback,
                        "planner": cfg.planner,
                        "decide_every": cfg.decide_every,
                    }
                )
            stats = _collect(backend, specs, agg, c)
            loss = _fit(cfg, net, opt, agg, rng, c)
            c.rounds_done += 1
            stats |= {"loss": loss}
            score = _validate(cfg, net, c, valid, out, log, wall(), stats)
            np.savez(out / "aggregate.tmp.npz", **agg.data)
            (out / "aggregate.tmp.npz").replace(out / "aggregate.npz")
            c.wall_s = wall()
            payload = set_payload(net, {"optimizer": opt.state_dict(), "counters": asdict(c)})
            payload |= {"rng": json.dumps(rng.bit_generator.state), "config": asdict(cfg)}
            payload |= _execution(cfg)
            save_checkpoint(out / "checkpoint.pt", payload)
            if not quiet:
                print(
                    f"round {c.rounds_done} rows {len(agg)} loss {loss:.3f} "
                    f"agree {stats['agree']:.3f} flown_eta {stats['flown_eta']:.3f} "
                    f"valid {score:.3f} (best {c.best_score:.3f}, round {c.best_round})",
                    flush=True,
                )
    finally:
        backend.close()
        log.close()
    c.wall_s = wall()
    return c


def _execution(cfg: ImitationConfig) -> dict[str, Any]:
    """How the network's choices are flown: trained with, saved with, played with."""
    return {"decide_every": cfg.decide_every, "planner": cfg.planner}


def _collect(backend: Any, specs: list[dict], agg: Aggregate, c: ImitationCounters) -> dict:
    """Run the round's label jobs; add their rows in job order (whatever order they end)."""
    results: list[dict[str, Any] | None] = [None] * len(specs)
    for o in backend.run(specs):
        if o.error is not None:
            raise RuntimeError(f"label job {o.index} failed: {o.error}")
        results[o.index] = o.result
    agree, etas, learner_etas = [], [], []
    rows = [res["rows"] for res in results if res is not None and res["rows"]]
    if rows:  # one concatenation a round, in job order (not one copy of the aggregate a job)
        agg.add({k: np.concatenate([r[k] for r in rows]) for k in rows[0]})
    for spec, res in zip(specs, results, strict=True):
        assert res is not None
        c.rows += len(res["agree"])
        c.episodes += len(res["records"])
        if spec["model"]:
            agree.append(res["agree"])
            learner_etas += [r["eta"] for r in res["records"]]
        etas += [r["eta"] for r in res["records"]]
    a = np.concatenate(agree) if agree else np.zeros(0, bool)
    return {
        "agree": float(a.mean()) if a.size else math.nan,
        "flown_eta": float(np.mean(etas)),
        "learner_eta": float(np.mean(learner_etas)) if learner_etas else math.nan,
        "rows": len(agg),
    }


def _fit(cfg, net, opt, agg: Aggregate, rng, c: ImitationCounters) -> float:
    net.train()
    losses = []
    per_epoch = max(1, cfg.max_updates // cfg.epochs)
    for _ in range(cfg.epochs):
        for b in agg.batches(cfg.batch_size, rng, per_epoch):
            loss = fy_loss(_forward(net, b), b["legal"], b["label"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            losses.append(float(loss.detach()))
            c.updates += 1
    net.eval()
    return float(np.mean(losses)) if losses else math.nan


def _validate(
    cfg, net, c, valid: dict[str, EnvConfig], out: Path, log, wall: float, stats
) -> float:
    """Greedy η on every validation world; the mean picks ``best.pt``."""
    from ceda.experiments.evaluate import run_episodes
    from ceda.experiments.stats import summarize

    scores = {}
    for name, world in valid.items():
        policy = SetPolicy(copy.deepcopy(net), **_execution(cfg))
        recs = run_episodes(
            policy, world, cfg.eval_episodes, seed=cfg.eval_seed, num_envs=cfg.eval_episodes
        )
        scores[name] = summarize(recs)["eta"]["mean"]
    score = float(np.mean(list(scores.values())))
    best = score > c.best_score
    if best:
        c.best_score, c.best_round = score, c.rounds_done
        payload = set_payload(net, {"counters": asdict(c), **_execution(cfg)})
        save_checkpoint(out / "best.pt", payload)
    row = {
        "round": c.rounds_done,
        "wall_s": round(wall, 1),
        "rows": c.rows,
        "updates": c.updates,
        "score": score,
        "best": int(best),
    }
    row |= {k: stats.get(k, math.nan) for k in ("loss", "agree", "flown_eta", "learner_eta")}
    row |= scores
    log.write(row)
    return score


ROUND_COLUMNS = (
    "round",
    "wall_s",
    "rows",
    "updates",
    "loss",
    "agree",
    "flown_eta",
    "learner_eta",
    "score",
    "best",
)


class RoundLog:
    """``rounds.csv``, cut back on a resume to the rounds the checkpoint covers."""

    def __init__(self, path: Path, columns: tuple[str, ...], resume: bool, done: int) -> None:
        self.path, self.columns = path, columns
        self.header: list[str] | None = None
        self.lines: list[str] = []
        if resume and path.exists():
            text = path.read_text().splitlines()
            if text:
                self.header = text[0].split(",")
                self.lines = [x for x in text[1:] if int(x.split(",")[0]) <= done]

    def write(self, row: dict[str, Any]) -> None:
        if self.header is None:
            self.header = list(self.columns) + [k for k in row if k not in self.columns]
        self.lines.append(",".join(_fmt(row.get(k, "")) for k in self.header))
        write_text_atomic(self.path, "\n".join([",".join(self.header), *self.lines]) + "\n")

    def close(self) -> None:
        pass


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.5g}"
    return str(v)
