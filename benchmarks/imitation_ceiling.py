"""Why imitation of Smart EDF on primitive moves plateaus at a third of the expert (issue 14).

`benchmarks/imitation_probe.py` fits the paper's network (280-256-256-128-5) to Smart EDF
with a training loss of 0.01–0.03 and the fitted policy flies at η 0.34–0.38. A near-zero
loss and a poor policy contradict each other unless the loss is not the held-out error,
the expert's action is not a function of what the network sees, or the errors sit in the
few states that matter. This script measures each, on the `baseline` world:

1. **Held-out accuracy per situation.** Expert episodes on training seeds (10^9 + i) are
   split by episode: the network is fitted on some and scored on others. Every airborne
   drone-step is tagged: ``near_drone`` (another airborne drone within Manhattan 2),
   ``near_obstacle`` (an obstacle or the grid edge next to it), ``at_zone`` (within 1 of its
   landing zone), ``target_change`` (the expert's claim changed in the last 3 steps),
   ``returning`` (the expert's battery/horizon rule has fired), ``idle`` (no claim, waiting),
   ``free`` (none of these).
2. **Hidden state.** How much of the expert's action lives in its memory (claims kept
   between events, the latched return): a *memoryless* expert, the same rules recomputed
   from the current full state each step, labels the same states; its agreement with
   the expert bounds what any predictor of the current state can reach through those
   rules. And a network given the expert's committed target (one-hot claim slot of every
   drone, appended to its observation) is fitted on the same data: the accuracy it gains
   is the share of error due to the missing target.
3. **DAgger to convergence.** Rounds in which the network flies and the expert labels
   every visited state, for the paper's observation and for the observation with the
   committed target (in that variant the expert's target choice is given at run time and
   the network only flies); each round's greedy η on evaluation seeds 0..19, the on-policy
   action error before the round's fit, and collisions.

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

import numpy as np
import torch

from ceda.agents.dqn import joint_inputs
from ceda.agents.masking import legal_actions, masked
from ceda.agents.network import QNetwork
from ceda.config import EnvConfig, write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.observation import ObservationLayout
from ceda.experiments.stats import summarize
from ceda.policies.schedulers import SmartScheduler

TAGS = ("free", "near_drone", "near_obstacle", "at_zone", "target_change", "returning", "idle")
KEYS = ("eta", "delivered", "unserved_w3", "landed_all", "obstacle_collisions", "drone_collisions")


@dataclass
class Batch:
    """Airborne drone-steps of some episodes: joint inputs are built at fit time."""

    obs: np.ndarray  # float32[T, N, D]
    claim: np.ndarray  # int64[T, N], expert's claimed roster slot, -1 none
    label: np.ndarray  # int64[T, N], expert action
    memoryless: np.ndarray  # int64[T, N], memoryless expert action
    active: np.ndarray  # bool[T, N], airborne
    tags: dict[str, np.ndarray]  # bool[T, N] each
    episode: np.ndarray  # int64[T], episode id of the step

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
            c([p.episode for p in parts]),
        )

    def take(self, rows: np.ndarray) -> Batch:
        return Batch(
            self.obs[rows],
            self.claim[rows],
            self.label[rows],
            self.memoryless[rows],
            self.active[rows],
            {k: v[rows] for k, v in self.tags.items()},
            self.episode[rows],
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


def tag_steps(env: VecDroneDeliveryEnv, expert: SmartScheduler, changed: np.ndarray) -> dict:
    s, cfg = env.state, env.cfg
    p = cfg.view_radius
    pos, airborne = s.pos, ~s.landed
    d = np.abs(pos[:, :, None, :] - pos[:, None, :, :]).sum(-1)  # [B, N, N]
    n = pos.shape[1]
    other = airborne[:, None, :] & ~np.eye(n, dtype=bool)[None]
    near_drone = (np.where(other, d, 10**6).min(-1) <= 2) & airborne
    bi = np.arange(len(pos))[:, None]
    x, y = pos[..., 0] + p, pos[..., 1] + p
    grid = s.obstacles
    near_obstacle = (
        grid[bi, y + 1, x] | grid[bi, y - 1, x] | grid[bi, y, x + 1] | grid[bi, y, x - 1]
    ) & airborne
    at_zone = (np.abs(pos - env.zones[None]).sum(-1) <= 1) & airborne
    returning = expert._returning.copy() & airborne
    idle = (expert._claims < 0) & airborne & ~returning & ~at_zone
    tags = {
        "near_drone": near_drone,
        "near_obstacle": near_obstacle,
        "at_zone": at_zone,
        "target_change": changed & airborne,
        "returning": returning,
        "idle": idle,
    }
    any_tag = np.zeros_like(airborne)
    for v in tags.values():
        any_tag |= v
    tags["free"] = airborne & ~any_tag
    return tags


def memoryless_actions(expert: SmartScheduler, obs: np.ndarray, env: VecDroneDeliveryEnv):
    """The expert's rules from the current state alone: no kept claims, no latched return
    (the hazard fields are shared, they are a function of the state)."""
    fresh = SmartScheduler("edf")
    fresh._follower = expert._follower
    fresh._returning = np.zeros_like(expert._returning)
    fresh._claims = np.full_like(expert._claims, -1)
    fresh._seen = np.zeros(len(expert._returning), dtype=bool)
    return fresh.act(obs, env)


def collect(
    cfg: EnvConfig,
    learner: Learner | None,
    episodes: int,
    seed0: int,
    worlds: int = 8,
    label_memoryless: bool = True,
) -> tuple[Batch, list[dict]]:
    """Episodes flown by the expert (``learner`` None) or the learner; the expert labels
    every state (and, for a claims learner, provides the committed target)."""
    expert = SmartScheduler("edf")
    seeds = [seed0 + i for i in range(worlds)]
    env = VecDroneDeliveryEnv(worlds, cfg, seed=seeds, autoreset=False)
    expert.reset(env)
    episode_of = np.arange(worlds)
    nxt = worlds
    since_change = np.full((worlds, cfg.num_drones), 10**6)
    obs = env.observations
    parts: list[dict] = []
    metrics: list[dict] = []
    while len(metrics) < episodes:
        before = expert._claims.copy()
        label = expert.act(obs, env)
        free_label = memoryless_actions(expert, obs, env) if label_memoryless else label
        changed_now = expert._claims != before
        since_change = np.where(changed_now, 0, since_change + 1)
        tags = tag_steps(env, expert, since_change < 3)
        claim = expert._claims.copy()
        parts.append(
            dict(
                obs=obs.copy(),
                claim=claim,
                label=label,
                memoryless=free_label,
                active=~env.state.landed,
                tags=tags,
                episode=episode_of.copy(),
            )
        )
        act = label if learner is None else learner.act(obs, claim, cfg.num_patients)
        res = env.step(act)
        obs = res.obs
        fin = np.flatnonzero(res.info["episode_done"])
        if fin.size:
            metrics += [res.info["metrics"][w] for w in fin]
            new = [seed0 + nxt + k for k in range(fin.size)]
            obs = env.reset_worlds(fin.tolist(), new)
            episode_of[fin] = np.arange(nxt, nxt + fin.size)
            nxt += fin.size
            expert.reset(env, fin)
            since_change[fin] = 10**6
    # world-steps -> rows (T = steps × worlds), keep rows with an airborne drone
    cat = np.concatenate
    batch = Batch(
        cat([q["obs"] for q in parts]),
        cat([q["claim"] for q in parts]),
        cat([q["label"] for q in parts]),
        cat([q["memoryless"] for q in parts]),
        cat([q["active"] for q in parts]),
        {k: cat([q["tags"][k] for q in parts]) for k in TAGS},
        cat([q["episode"] for q in parts]) + seed0,
    )
    keep = batch.active.any(-1)
    return batch.take(np.flatnonzero(keep)), metrics[:episodes]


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
    act = torch.from_numpy(b.label)
    active = torch.from_numpy(b.active).float()
    loss = torch.zeros(())
    for _ in range(steps):
        idx = torch.randint(0, len(x), (256,), generator=g)
        logits = net(x[idx])
        ce = torch.nn.functional.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), act[idx].reshape(-1), reduction="none"
        )
        loss = (ce * active[idx].reshape(-1)).sum() / active[idx].sum().clamp(min=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach())


def accuracy(net: QNetwork, x: torch.Tensor, b: Batch, layout: ObservationLayout) -> dict:
    """Greedy (masked) agreement with the expert per tag, over airborne drone-steps; also
    the memoryless expert's agreement and each tag's share of the steps."""
    with torch.no_grad():
        q = net(x)
    legal = torch.from_numpy(legal_actions(b.obs, layout))
    pred = masked(q, legal).argmax(-1).numpy()
    out: dict[str, dict[str, float]] = {}
    for name in ("all", *TAGS):
        sel = b.active if name == "all" else b.tags[name] & b.active
        k = int(sel.sum())
        out[name] = {
            "share": k / max(int(b.active.sum()), 1),
            "net": float((pred == b.label)[sel].mean()) if k else float("nan"),
            "memoryless_expert": (
                float((b.memoryless == b.label)[sel].mean()) if k else float("nan")
            ),
        }
    return out


def summary(metrics: list[dict]) -> dict[str, float]:
    s = summarize(metrics)
    return {k: s[k]["mean"] for k in KEYS}


def run_variant(cfg: EnvConfig, use_claims: bool, demos: Batch, held: Batch, args) -> dict:
    m = cfg.num_patients
    layout = ObservationLayout.from_config(cfg)
    d = cfg.obs_dim + (m + 1 if use_claims else 0)
    torch.manual_seed(0)
    net = QNetwork(cfg.num_drones * d, (256, 256, 128), 5, False)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    data = demos
    x_held = inputs(held, use_claims, m)
    rows = []
    t0 = time.perf_counter()
    loss = fit(net, opt, inputs(data, use_claims, m), data, args.bc_steps, g)
    learner = Learner(net, layout, use_claims)
    for r in range(args.rounds + 1):
        # evaluation on seeds 0..E-1 (the learner flies, the expert only supplies claims)
        _, ev = collect(cfg, learner, args.eval_episodes, 0, label_memoryless=False)
        row = {
            "round": r,
            "stage": "behaviour cloning" if r == 0 else f"DAgger round {r}",
            "train_states": len(data.obs),
            "train_loss": loss,
            "held_out_expert_states": accuracy(net, x_held, held, layout),
            **summary(ev),
            "wall_s": time.perf_counter() - t0,
        }
        if r == args.rounds:
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "held_out_expert_states"}))
            break
        visited, _ = collect(cfg, learner, args.round_episodes, 2 * 10**9 + 1000 * r)
        # the on-policy error: how often the learner's own states get a label it disagrees with
        row["on_policy_states"] = accuracy(net, inputs(visited, use_claims, m), visited, layout)
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if not isinstance(v, dict)}), flush=True)
        data = Batch.cat([data, visited])
        loss = fit(net, opt, inputs(data, use_claims, m), data, args.dagger_steps, g)
    return {"observation": "paper + committed target" if use_claims else "paper", "rows": rows}


def capacity_check(cfg: EnvConfig, demos: Batch, held: Batch, steps: int) -> dict:
    """A 4× wider network on the same data: if held-out accuracy does not rise, capacity is
    not what limits the fit."""
    layout = ObservationLayout.from_config(cfg)
    torch.manual_seed(0)
    net = QNetwork(cfg.num_drones * cfg.obs_dim, (1024, 1024, 512), 5, False)
    opt = torch.optim.Adam(net.parameters(), lr=5e-4)
    g = torch.Generator().manual_seed(0)
    loss = fit(net, opt, inputs(demos, False, 0), demos, steps, g)
    return {
        "hidden": [1024, 1024, 512],
        "train_loss": loss,
        "held_out": accuracy(net, inputs(held, False, 0), held, layout),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=60, help="expert episodes to fit on")
    ap.add_argument("--held-out", type=int, default=16, help="expert episodes to score on")
    ap.add_argument("--rounds", type=int, default=8, help="DAgger rounds")
    ap.add_argument("--round-episodes", type=int, default=16)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--bc-steps", type=int, default=6000)
    ap.add_argument("--dagger-steps", type=int, default=3000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("docs/results/imitation_ceiling.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = EnvConfig.scenario("baseline")
    t0 = time.perf_counter()
    demos, demo_metrics = collect(cfg, None, args.demos, 10**9)
    held, _ = collect(cfg, None, args.held_out, 10**9 + 10**5)
    wall = time.perf_counter() - t0
    print(f"collected {len(demos.obs)} + {len(held.obs)} states in {wall:.0f} s")
    result = {
        "command": "python benchmarks/imitation_ceiling.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out"),
        "expert": "smart_edf",
        "expert_eta_on_demos": summary(demo_metrics)["eta"],
        "seeds": {
            "demos": f"10^9 .. 10^9+{args.demos - 1}",
            "held_out": f"10^9+10^5 .. +{args.held_out - 1}",
            "dagger_rounds": "2·10^9 + 1000·r + i",
            "evaluation": f"0..{args.eval_episodes - 1}",
        },
        "capacity_check": capacity_check(cfg, demos, held, args.bc_steps),
        "variants": [run_variant(cfg, c, demos, held, args) for c in (False, True)],
        "wall_s": time.perf_counter() - t0,
    }
    write_text_atomic(args.out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
