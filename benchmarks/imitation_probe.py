"""Can the paper's network, on primitive moves, even represent a good policy? (issue 6)

DQN on primitive moves stays near η 0.1 on ``baseline`` after hours (docs/model-card.md).
This probe asks whether the limit is exploration (the reward is found too rarely) or the
action space itself: it skips exploration entirely and fits the paper's network
(280-256-256-128-5) to the actions of Smart EDF (η 1.00 on ``baseline``), by behaviour
cloning on its episodes and then DAgger rounds (the learner flies, Smart EDF labels the
states it visits). Each round is evaluated greedily (legal-action masking on) on seeds
0..19. If even supervised imitation with an expert on every visited state plateaus far
below the expert, the network cannot route on primitive moves from its observation
(the 5 × 5 window hides the obstacle blobs it must fly around), and no amount of DQN
exploration will fix that.

    python benchmarks/imitation_probe.py [--demos 80] [--rounds 4] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from ceda.agents.dqn import joint_inputs
from ceda.agents.network import QNetwork
from ceda.agents.policy import CedaPolicy
from ceda.config import EnvConfig, write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize
from ceda.policies import make_policy

KEYS = ("eta", "delivered", "unserved_w3", "landed_all", "obstacle_collisions", "drone_collisions")


def collect(
    cfg: EnvConfig, learner: CedaPolicy | None, episodes: int, seed0: int, worlds: int = 8
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """States visited by the learner (or the expert when None), labelled by Smart EDF."""
    expert = make_policy("smart_edf")
    env = VecDroneDeliveryEnv(worlds, cfg, seed=[seed0 + i for i in range(worlds)], autoreset=False)
    expert.reset(env)
    if learner is not None:
        learner.reset(env)
    obs, done, nxt, etas = env.observations, 0, worlds, []
    states, labels, active = [], [], []
    while done < episodes:
        label = expert.act(obs, env)
        states.append(obs)
        labels.append(label)
        active.append(~env.state.landed)
        res = env.step(label if learner is None else learner.act(obs, env))
        obs = res.obs
        fin = np.flatnonzero(res.info["episode_done"])
        if fin.size:
            etas += [res.info["metrics"][w]["eta"] for w in fin]
            done += fin.size
            obs = env.reset_worlds(fin.tolist(), [seed0 + nxt + k for k in range(fin.size)])
            nxt += fin.size
            expert.reset(env, fin)
            if learner is not None:
                learner.reset(env, fin)
    cat = np.concatenate
    return cat(states), cat(labels), cat(active), float(np.mean(etas))


def fit(
    net: QNetwork, opt: torch.optim.Optimizer, data: list, steps: int, g: torch.Generator
) -> float:
    obs = torch.from_numpy(np.concatenate([d[0] for d in data]))
    act = torch.from_numpy(np.concatenate([d[1] for d in data]))
    active = torch.from_numpy(np.concatenate([d[2] for d in data])).float()
    loss = torch.zeros(())
    for _ in range(steps):
        idx = torch.randint(0, len(obs), (256,), generator=g)
        logits = net(joint_inputs(obs[idx]))
        ce = torch.nn.functional.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), act[idx].reshape(-1), reduction="none"
        )
        loss = (ce * active[idx].reshape(-1)).sum() / active[idx].sum().clamp(min=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=80, help="Smart EDF episodes to clone")
    ap.add_argument("--rounds", type=int, default=4, help="DAgger rounds")
    ap.add_argument("--round-episodes", type=int, default=24)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("docs/results/imitation_probe.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = EnvConfig.scenario("baseline")
    net = QNetwork(cfg.num_drones * cfg.obs_dim, (256, 256, 128), 5, False)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    data = [collect(cfg, None, args.demos, 10**9)]
    rows = []

    def evaluate(name: str, loss: float, visited_eta: float) -> None:
        s = summarize(run_episodes(CedaPolicy(net, mask_actions=True), cfg, args.eval_episodes))
        row = {
            "stage": name,
            "states": int(sum(len(d[0]) for d in data)),
            "train_loss": loss,
            "eta_while_collecting": visited_eta,
            **{k: s[k]["mean"] for k in KEYS},
            "wall_s": time.perf_counter() - t0,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)

    evaluate("behaviour cloning", fit(net, opt, data, 6000, g), data[0][3])
    for r in range(args.rounds):
        learner = CedaPolicy(net, mask_actions=True)
        data.append(collect(cfg, learner, args.round_episodes, 2 * 10**9 + 1000 * r))
        evaluate(f"DAgger round {r + 1}", fit(net, opt, data, 4000, g), data[-1][3])
    result = {
        "command": "python benchmarks/imitation_probe.py",
        "expert": "smart_edf",
        "demo_seeds": f"10^9 .. 10^9+{args.demos - 1}",
        "eval_seeds": f"0..{args.eval_episodes - 1}",
        "network": "280-256-256-128-5 (the paper's), greedy, legal-action masking on",
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
