"""Why imitation of Smart EDF on primitive moves plateaus at a third of the expert (issue 14).

`benchmarks/imitation_probe.py` fits the paper's network (280-256-256-128-5) to Smart EDF
with a training loss of 0.01–0.03 and the fitted policy flies at η 0.34–0.38. A near-zero
loss and a poor policy contradict each other unless the loss is not the held-out error,
the expert's action is not a function of what the network sees, or the errors sit in the
few states that matter. This script measures each, on the `baseline` world:

1. **Held-out accuracy per situation.** Expert episodes on training seeds (10^9 + i) are
   split by episode: the network is fitted on some and scored on others (10^9 + 10^5 + i);
   the same score on (a sample of) its own training states says whether the loss is the
   held-out error. Every airborne drone-step is tagged: ``near_drone`` (another airborne
   drone within Manhattan 2), ``near_obstacle`` (an obstacle or the grid edge next to
   it), ``at_zone`` (within 1 of its landing zone), ``target_change`` (the expert's claim
   changed in the last 3 steps), ``returning`` (the expert's battery/horizon rule has
   fired), ``idle`` (no claim, waiting), ``free`` (none of these).
2. **Hidden state.** How much of the expert's action lives in its memory (claims kept
   between events, the latched return): a *memoryless* expert, the same rules recomputed
   from the current full state each step, labels the same states; its agreement with
   the expert bounds what any predictor of the current state can reach through those
   rules. And a network given the expert's committed target (one-hot claim slot of every
   drone, appended to its observation) is fitted on the same data: the accuracy it gains
   is the share of error due to the missing target. A 4× wider network on the same data
   says whether capacity limits the fit.
3. **DAgger to convergence.** Rounds in which the network flies and the expert labels
   every visited state, for the paper's observation and for the observation with the
   committed target (in that variant the expert's target choice is given at run time and
   the network only flies); each round's greedy η on *validation* seeds (100000 + i; the
   project reports only on evaluation seeds 0..99 and never measures diagnostics there),
   the on-policy action error before the round's fit, and collisions.

The learner flies greedily with legal-action masking (the probe's protocol; every expert
label is legal under the mask, ``expert_legal`` below checks it). Results are written
(atomically) after every stage, so a stopped run keeps what it finished.

    python benchmarks/imitation_ceiling.py [--demos 60] [--rounds 8] [--out FILE.json]

It reads Smart EDF's claims and return flags through private attributes: a measuring
script, not library code.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ceda.agents.dqn import joint_inputs
from ceda.agents.masking import legal_actions, masked
from ceda.agents.network import QNetwork
from ceda.config import EnvConfig, write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.observation import ObservationLayout
from ceda.env.types import Action, PatientStatus
from ceda.experiments.stats import summarize
from ceda.policies.schedulers import SmartScheduler

TAGS = ("free", "near_drone", "near_obstacle", "at_zone", "target_change", "returning", "idle")
KEYS = (
    "eta",
    "delivered",
    "unserved_w3",
    "landed_all",
    "obstacle_collisions",
    "drone_collisions",
    "invalid_landings",
    "steps",
)
DEMO_SEED, HELD_SEED, DAGGER_SEED, VALIDATION_SEED = 10**9, 10**9 + 10**5, 2 * 10**9, 100_000


@dataclass
class Batch:
    """World-steps with an airborne drone: joint inputs are built at fit time."""

    obs: np.ndarray  # float32[T, N, D]
    claim: np.ndarray  # int64[T, N], expert's claimed roster slot, -1 none
    label: np.ndarray  # int64[T, N], expert action
    memoryless: np.ndarray  # int64[T, N], memoryless expert action
    active: np.ndarray  # bool[T, N], airborne (in a world still playing a wanted episode)
    tags: dict[str, np.ndarray]  # bool[T, N] each
    seed: np.ndarray  # int64[T], episode seed of the step
    on_path: np.ndarray  # bool[T, N, 5], moves as good as the expert's (on_path_moves)

    @staticmethod
    def cat(parts: list[Batch]) -> Batch:
        c = np.concatenate
        return Batch(
            c([p.obs for p in parts]),
            c([p.claim for p in parts]),
            c([p.label for p in parts]),
            c([p.memoryless for p in parts]),
            c([p.active for p in parts]),
            {k: c([p.tags[k] for p in parts]) for k in TAGS},
            c([p.seed for p in parts]),
            c([p.on_path for p in parts]),
        )

    def take(self, rows: np.ndarray) -> Batch:
        return Batch(
            self.obs[rows],
            self.claim[rows],
            self.label[rows],
            self.memoryless[rows],
            self.active[rows],
            {k: v[rows] for k, v in self.tags.items()},
            self.seed[rows],
            self.on_path[rows],
        )


def with_claims(obs: np.ndarray, claim: np.ndarray, m: int) -> np.ndarray:
    """Observation with each drone's committed target appended (one-hot slot, M + 1)."""
    onehot = np.zeros((*claim.shape, m + 1), np.float32)
    np.put_along_axis(onehot, np.where(claim >= 0, claim, m)[..., None], 1.0, axis=-1)
    return np.concatenate([obs, onehot], axis=-1)


class Learner:
    """The network flying greedily with legal-action masking (the probe's protocol);
    with ``use_claims`` the expert's current claims are appended to its input."""

    def __init__(self, net: QNetwork, layout: ObservationLayout, use_claims: bool) -> None:
        self.net, self.layout, self.use_claims = net, layout, use_claims

    def act(self, obs: np.ndarray, claim: np.ndarray, m: int) -> np.ndarray:
        x = with_claims(obs, claim, m) if self.use_claims else obs
        with torch.no_grad():
            q = self.net(joint_inputs(torch.from_numpy(x)))
        legal = torch.from_numpy(legal_actions(obs, self.layout))
        return masked(q, legal).argmax(-1).numpy()


def tag_steps(
    env: VecDroneDeliveryEnv, expert: SmartScheduler, changed: np.ndarray, active: np.ndarray
) -> dict[str, np.ndarray]:
    """The situation tags of every drone-step (``active``: the drone-steps that count)."""
    s, cfg = env.state, env.cfg
    p = cfg.view_radius
    pos = s.pos
    d = np.abs(pos[:, :, None, :] - pos[:, None, :, :]).sum(-1)  # [B, N, N]
    n = pos.shape[1]
    other = active[:, None, :] & ~np.eye(n, dtype=bool)[None]
    near_drone = (np.where(other, d, 10**6).min(-1) <= 2) & active
    bi = np.arange(len(pos))[:, None]
    x, y = pos[..., 0] + p, pos[..., 1] + p
    grid = s.obstacles  # padded with obstacles by the view radius: the edge counts
    near_obstacle = (
        grid[bi, y + 1, x] | grid[bi, y - 1, x] | grid[bi, y, x + 1] | grid[bi, y, x - 1]
    ) & active
    at_zone = (np.abs(pos - env.zones[None]).sum(-1) <= 1) & active
    returning = expert._returning.copy() & active
    idle = (expert._claims < 0) & active & ~returning & ~at_zone
    tags = {
        "near_drone": near_drone,
        "near_obstacle": near_obstacle,
        "at_zone": at_zone,
        "target_change": changed & active,
        "returning": returning,
        "idle": idle,
    }
    any_tag = np.zeros_like(active)
    for v in tags.values():
        any_tag |= v
    tags["free"] = active & ~any_tag
    return tags


def memoryless_actions(
    expert: SmartScheduler, obs: np.ndarray, env: VecDroneDeliveryEnv
) -> np.ndarray:
    """The expert's rules from the current state alone: no kept claims, no latched return.
    The follower is shared: it holds only caches of fields that are functions of the
    state (its give-way order is the fixed drone order), so sharing changes nothing."""
    fresh = SmartScheduler("edf")
    fresh._follower = expert._follower
    fresh._returning = np.zeros_like(expert._returning)
    fresh._claims = np.full_like(expert._claims, -1)
    fresh._seen = np.zeros(len(expert._returning), dtype=bool)
    return fresh.act(obs, env)


def on_path_moves(
    expert: SmartScheduler, env: VecDroneDeliveryEnv, label: np.ndarray, active: np.ndarray
) -> np.ndarray:
    """``bool[B, N, 5]``: the expert's move and, for a drone flying to a target (its
    claimed patient, or its own zone when returning or when nothing is left to serve), every
    other move onto a cheapest hazard-aware path there. The expert's first-move rule takes
    one of those (ties by action order), so predicting another is a harmless disagreement;
    a hovering or landing drone has only the expert's move."""
    s, cfg, f = env.state, env.cfg, expert._follower
    b, n = label.shape
    here = s.pos[..., 1] * cfg.width + s.pos[..., 0]
    has = expert._claims >= 0
    slot = np.where(has, n + expert._claims, np.arange(n))
    to_come = ((s.status == PatientStatus.PENDING) | (s.status == PatientStatus.ACTIVE)).any(1)
    hover = ~has & ~expert._returning & to_come[:, None]
    fly = active & ~hover & (label != Action.LAND)
    good = np.zeros((b, n, 5), dtype=bool)
    np.put_along_axis(good, label[..., None], True, axis=-1)
    if fly.any():
        wi, di = np.nonzero(fly)
        cells = f.neighbours(here)[wi, di]  # [K, 4], the blocked sentinel where blocked
        total = f.enter[wi[:, None], cells] + f.values("steps", wi, slot[wi, di], cells)
        best = total.min(axis=1, keepdims=True)
        good[wi, di, :4] |= np.isfinite(total) & (total <= best + 1e-9 * np.abs(best))
    return good


class Recorder:
    """Labels and tags every world-step of a :func:`collect` run."""

    def __init__(self, b: int, n: int, label_memoryless: bool) -> None:
        self.label_memoryless = label_memoryless
        self.since_change = np.full((b, n), 10**6)
        self.parts: list[dict[str, Any]] = []

    def label(
        self,
        expert: SmartScheduler,
        obs: np.ndarray,
        env: VecDroneDeliveryEnv,
        live: np.ndarray,
        seed_of: np.ndarray,
    ) -> np.ndarray:
        before = expert._claims.copy()
        label = expert.act(obs, env)
        free_label = memoryless_actions(expert, obs, env) if self.label_memoryless else label
        self.since_change = np.where(expert._claims != before, 0, self.since_change + 1)
        active = ~env.state.landed & live[:, None]
        self.parts.append(
            dict(
                obs=obs.copy(),
                claim=expert._claims.copy(),
                label=label,
                memoryless=free_label,
                active=active,
                tags=tag_steps(env, expert, self.since_change < 3, active),
                seed=seed_of.copy(),
                on_path=on_path_moves(expert, env, label, active),
            )
        )
        return label

    def batch(self) -> Batch:
        """World-steps -> rows; only the rows with a counted airborne drone are kept."""
        cat = np.concatenate
        q = self.parts
        b = Batch(
            cat([p["obs"] for p in q]),
            cat([p["claim"] for p in q]),
            cat([p["label"] for p in q]),
            cat([p["memoryless"] for p in q]),
            cat([p["active"] for p in q]),
            {k: cat([p["tags"][k] for p in q]) for k in TAGS},
            cat([p["seed"] for p in q]),
            cat([p["on_path"] for p in q]),
        )
        return b.take(np.flatnonzero(b.active.any(-1)))


def collect(
    cfg: EnvConfig,
    learner: Learner | None,
    episodes: int,
    seed0: int,
    worlds: int = 8,
    label_memoryless: bool = True,
) -> tuple[Batch, list[dict[str, Any]]]:
    """Episodes on seeds ``seed0 .. seed0 + episodes - 1`` exactly (as ``run_episodes``
    plays them), flown by the expert (``learner`` None) or the learner; the expert labels
    every state (and, for a claims learner, provides the committed target). Metrics come
    in seed order; a world with no wanted episode left is held and adds no states."""
    b = min(worlds, episodes)
    expert = SmartScheduler("edf")
    env = VecDroneDeliveryEnv(b, cfg, seed=[seed0 + i for i in range(b)], autoreset=False)
    expert.reset(env)
    episode_of = np.arange(b)
    live = np.ones(b, dtype=bool)
    nxt = b
    rec = Recorder(b, cfg.num_drones, label_memoryless)
    records: dict[int, dict[str, Any]] = {}
    obs = env.observations
    while len(records) < episodes:
        label = rec.label(expert, obs, env, live, seed0 + episode_of)
        act = label if learner is None else learner.act(obs, expert._claims, cfg.num_patients)
        res = env.step(act)
        obs = res.obs
        restart, seeds = [], []
        for w in np.flatnonzero(res.info["episode_done"]).tolist():
            records[int(episode_of[w])] = res.info["metrics"][w]
            if nxt < episodes:
                episode_of[w] = nxt
                restart.append(w)
                seeds.append(seed0 + nxt)
                nxt += 1
            else:
                live[w] = False
        if restart:
            obs = env.reset_worlds(restart, seeds)
            expert.reset(env, np.asarray(restart))
            rec.since_change[restart] = 10**6
    return rec.batch(), [records[i] for i in range(episodes)]


def inputs(b: Batch, use_claims: bool, m: int) -> torch.Tensor:
    x = with_claims(b.obs, b.claim, m) if use_claims else b.obs
    return joint_inputs(torch.from_numpy(x))


def fit(
    net: QNetwork,
    opt: torch.optim.Optimizer,
    x: torch.Tensor,
    b: Batch,
    steps: int,
    g: torch.Generator,
) -> float:
    """Masked cross-entropy on minibatches of 256 world-steps; returns the mean loss of
    the last 200 minibatches (one minibatch's loss is too noisy to compare)."""
    act = torch.from_numpy(b.label)
    active = torch.from_numpy(b.active).float()
    tail: list[float] = []
    for i in range(steps):
        idx = torch.randint(0, len(x), (256,), generator=g)
        logits = net(x[idx])
        ce = torch.nn.functional.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), act[idx].reshape(-1), reduction="none"
        )
        loss = (ce * active[idx].reshape(-1)).sum() / active[idx].sum().clamp(min=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= steps - 200:
            tail.append(float(loss.detach()))
    return float(np.mean(tail)) if tail else float("nan")


def accuracy(
    net: QNetwork, x: torch.Tensor, b: Batch, layout: ObservationLayout
) -> dict[str, dict[str, float]]:
    """Agreement with the expert per tag over counted airborne drone-steps: the greedy
    masked prediction (``net``, how the learner flies) and unmasked (``net_unmasked``),
    the memoryless expert, and the share of expert labels the mask allows; ``net_on_path``
    also counts a prediction onto another cheapest path to the expert's target as right
    (:func:`on_path_moves`); also each tag's share of the steps."""
    with torch.no_grad():
        q = torch.cat([net(x[i : i + 8192]) for i in range(0, len(x), 8192)])
    legal_np = legal_actions(b.obs, layout)
    pred = masked(q, torch.from_numpy(legal_np)).argmax(-1).numpy()
    raw = q.argmax(-1).numpy()
    legal = np.take_along_axis(legal_np, b.label[..., None], -1)[..., 0]
    total = max(int(b.active.sum()), 1)
    out: dict[str, dict[str, float]] = {}
    for name in ("all", *TAGS):
        sel = b.active if name == "all" else b.tags[name] & b.active
        k = int(sel.sum())

        def agree(a: np.ndarray, sel: np.ndarray = sel, k: int = k) -> float:
            return float(a[sel].mean()) if k else float("nan")

        out[name] = {
            "steps": k,
            "share": k / total,
            "net": agree(pred == b.label),
            "net_unmasked": agree(raw == b.label),
            "net_on_path": agree(np.take_along_axis(b.on_path, pred[..., None], -1)[..., 0]),
            "memoryless_expert": agree(b.memoryless == b.label),
            "expert_legal": agree(legal),
        }
    return out


def train_accuracy(
    net: QNetwork, x: torch.Tensor, b: Batch, layout: ObservationLayout, limit: int = 20_000
) -> dict[str, dict[str, float]]:
    """:func:`accuracy` on (an evenly spaced sample of) the training states."""
    rows = np.linspace(0, len(x) - 1, min(limit, len(x))).astype(np.int64)
    return accuracy(net, x[torch.from_numpy(rows)], b.take(rows), layout)


def summary(metrics: list[dict[str, Any]]) -> dict[str, float]:
    """Episode means; the share of episodes with any drone collision too (a deadlock of
    two drones pushing into each other adds hundreds to one episode's count)."""
    s = summarize(metrics)
    out = {k: s[k]["mean"] for k in KEYS if k in s}
    out["episodes_with_drone_collision"] = float(
        np.mean([m["drone_collisions"] > 0 for m in metrics])
    )
    return out


def scalars(row: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in row.items() if not isinstance(v, dict)}


class Report:
    """The result document, rewritten atomically after every stage."""

    def __init__(self, path: Path, doc: dict[str, Any]) -> None:
        self.path, self.doc, self.t0 = path, doc, time.perf_counter()

    def save(self, stage: str) -> None:
        self.doc["completed"] = stage
        self.doc["wall_s"] = time.perf_counter() - self.t0
        write_text_atomic(self.path, json.dumps(self.doc, indent=2) + "\n")
        print(f"[{self.doc['wall_s']:.0f} s] {stage}: wrote {self.path}", flush=True)


def run_variant(
    cfg: EnvConfig, use_claims: bool, demos: Batch, held: Batch, args, report: Report
) -> None:
    """Behaviour cloning, then ``args.rounds`` DAgger rounds; one row per fit, saved as
    it comes."""
    m = cfg.num_patients
    layout = ObservationLayout.from_config(cfg)
    d = cfg.obs_dim + (m + 1 if use_claims else 0)
    torch.manual_seed(0)
    net = QNetwork(cfg.num_drones * d, (256, 256, 128), 5, False)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    data = demos
    x_held = inputs(held, use_claims, m)
    name = "paper + committed target" if use_claims else "paper"
    rows: list[dict[str, Any]] = []
    report.doc["variants"].append({"observation": name, "rows": rows})
    t0 = time.perf_counter()
    x = inputs(data, use_claims, m)
    loss = fit(net, opt, x, data, args.bc_steps, g)
    learner = Learner(net, layout, use_claims)
    for r in range(args.rounds + 1):
        # validation seeds: the learner flies, the expert only supplies claims
        _, ev = collect(cfg, learner, args.eval_episodes, args.eval_seed, label_memoryless=False)
        row: dict[str, Any] = {
            "round": r,
            "stage": "behaviour cloning" if r == 0 else f"DAgger round {r}",
            "train_states": len(data.obs),
            "train_loss": loss,
            "train_states_accuracy": train_accuracy(net, x, data, layout),
            "held_out_expert_states": accuracy(net, x_held, held, layout),
            **summary(ev),
        }
        rows.append(row)
        if r < args.rounds:
            visited, _ = collect(cfg, learner, args.round_episodes, DAGGER_SEED + 1000 * r)
            # the on-policy error: how often the learner's own states get a label it
            # disagrees with, before it is fitted on them
            row["on_policy_states"] = accuracy(net, inputs(visited, use_claims, m), visited, layout)
        row["wall_s"] = time.perf_counter() - t0
        report.save(f"{name}: {row['stage']}")
        print(json.dumps(scalars(row)), flush=True)
        if r == args.rounds:
            break
        data = Batch.cat([data, visited])
        x = inputs(data, use_claims, m)
        loss = fit(net, opt, x, data, args.dagger_steps, g)


def capacity_check(cfg: EnvConfig, demos: Batch, held: Batch, steps: int) -> dict[str, Any]:
    """A 4× wider network on the same data: if held-out accuracy does not rise, capacity is
    not what limits the fit."""
    layout = ObservationLayout.from_config(cfg)
    torch.manual_seed(0)
    net = QNetwork(cfg.num_drones * cfg.obs_dim, (1024, 1024, 512), 5, False)
    opt = torch.optim.Adam(net.parameters(), lr=5e-4)
    g = torch.Generator().manual_seed(0)
    x = inputs(demos, False, 0)
    loss = fit(net, opt, x, demos, steps, g)
    return {
        "hidden": [1024, 1024, 512],
        "lr": 5e-4,
        "steps": steps,
        "train_loss": loss,
        "train_states_accuracy": train_accuracy(net, x, demos, layout),
        "held_out": accuracy(net, inputs(held, False, 0), held, layout),
    }


def parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--demos", type=int, default=60, help="expert episodes to fit on")
    ap.add_argument("--held-out", type=int, default=16, help="expert episodes to score on")
    ap.add_argument("--rounds", type=int, default=8, help="DAgger rounds")
    ap.add_argument("--round-episodes", type=int, default=16)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=VALIDATION_SEED)
    ap.add_argument("--bc-steps", type=int, default=6000)
    ap.add_argument("--dagger-steps", type=int, default=3000)
    ap.add_argument("--capacity-steps", type=int, default=None, help="default: --bc-steps")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("docs/results/imitation_ceiling.json"))
    args = ap.parse_args()
    if args.eval_seed < VALIDATION_SEED:
        ap.error(f"--eval-seed {args.eval_seed}: diagnostics run on validation seeds >= 100000")
    for k in ("demos", "held_out", "round_episodes", "eval_episodes", "bc_steps"):
        if getattr(args, k) < 1:
            ap.error(f"--{k.replace('_', '-')} {getattr(args, k)} must be >= 1")
    if args.demos > HELD_SEED - DEMO_SEED or args.round_episodes > 1000:
        ap.error("--demos must be <= 100000 and --round-episodes <= 1000 (seed ranges)")
    return args


def main() -> None:
    args = parse()
    torch.set_num_threads(args.threads)
    cfg = EnvConfig.scenario("baseline")
    e = args.eval_episodes
    report = Report(
        args.out,
        {
            "command": "python benchmarks/imitation_ceiling.py "
            + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()),
            "scenario": "baseline",
            "expert": "smart_edf",
            "network": "280-256-256-128-5 (the paper's), greedy, legal-action masking on",
            "seeds": {
                "demos": f"{DEMO_SEED} .. {DEMO_SEED + args.demos - 1}",
                "held_out": f"{HELD_SEED} .. {HELD_SEED + args.held_out - 1}",
                "dagger_round_r": f"{DAGGER_SEED} + 1000·r + (0 .. {args.round_episodes - 1})",
                "validation": f"{args.eval_seed} .. {args.eval_seed + e - 1}",
            },
            "variants": [],
        },
    )
    demos, demo_metrics = collect(cfg, None, args.demos, DEMO_SEED)
    held, _ = collect(cfg, None, args.held_out, HELD_SEED)
    _, expert_val = collect(cfg, None, e, args.eval_seed, label_memoryless=False)
    report.doc["expert_on_demos"] = summary(demo_metrics)
    report.doc["expert_on_validation"] = summary(expert_val)
    report.doc["data"] = {"demo_states": len(demos.obs), "held_out_states": len(held.obs)}
    report.save("expert data")
    for use_claims in (False, True):
        run_variant(cfg, use_claims, demos, held, args, report)
    steps = args.capacity_steps or args.bc_steps
    report.doc["capacity_check"] = capacity_check(cfg, demos, held, steps)
    report.save("capacity check")


if __name__ == "__main__":
    main()
