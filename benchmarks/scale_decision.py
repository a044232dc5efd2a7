"""Scale (issue 26, part 3): at N = 16, M = 128 on a 128 × 128 map, η of each policy over
whole episodes and the wall time of one decision for the whole fleet (the policy's ``act``
on a step where any drone decides), against the 4 Hz flight tick's 250 ms.

    python benchmarks/scale_decision.py \\
        --policies ceda-plan,ceda,smart_nnpw+relocate,pyvrp,pyvrp+relocate --episodes 2 \\
        --json docs/results/scale_decision.json

The world is ``baseline`` with ``num_drones=16, num_patients=128, width=height=128``,
obstacles at the paper's density, and what lets the whole roster arrive and be reached
(``baseline``'s spawn every 75 steps would bring 14 of the 128 patients in its 800 steps,
and η counts all 128): a spawn every 6 steps, a horizon of 1 100 steps and batteries of
300 (a crossing of the map and back); timers of 60 steps (hard-suite-like: with
``baseline``'s 250 every policy serves everyone, η 1.000). One world at a time (B = 1),
single-threaded torch, as a ground station would run it. A "decision step" of a learned
policy is one where its decision clock fires for any drone (an event, or every
``decide_every`` steps); a planner has no clock, so every step of it is timed.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from ceda.config import EnvConfig, write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.policies.resolve import resolve_policy


def world() -> EnvConfig:
    base = EnvConfig.scenario("baseline")
    density = base.num_obstacles / (base.width * base.height)
    return EnvConfig.scenario(
        "baseline",
        num_drones=16,
        num_patients=128,
        width=128,
        height=128,
        num_obstacles=int(density * 128 * 128),
        spawn_interval=6,
        t_max=60,
        horizon=1100,
        battery_capacity=300.0,
    )


def run(name: str, episodes: int, seed: int) -> dict:
    cfg = world()
    etas, decision_ms, step_ms = [], [], []
    for ep in range(episodes):
        env = VecDroneDeliveryEnv(1, cfg, seed=[seed + ep], autoreset=False)
        policy = resolve_policy(name, cfg)
        policy.reset(env)
        obs = env.observations
        clock = getattr(policy, "clock", None)
        while True:
            t0 = time.perf_counter()
            moves = policy.act(obs, env)
            ms = (time.perf_counter() - t0) * 1000.0
            step_ms.append(ms)
            decided = clock is None or bool((clock.age == 1).any())  # age 1: just decided
            if decided:
                decision_ms.append(ms)
            res = env.step(moves)
            obs = res.obs
            if res.terminated[0] or res.truncated[0]:
                etas.append(float(res.info["metrics"][0]["eta"]))
                break
    d = np.asarray(decision_ms)
    return {
        "eta": etas,
        "eta_mean": float(np.mean(etas)),
        "decisions": int(d.size),
        "decision_ms_median": float(np.median(d)),
        "decision_ms_p95": float(np.percentile(d, 95)),
        "decision_ms_max": float(d.max()),
        "step_ms_mean": float(np.mean(step_ms)),
        "episode_s": float(np.sum(step_ms) / 1000.0 / episodes),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", default="ceda-plan,ceda,smart_nnpw+relocate,pyvrp")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {"world": world().to_dict(), "seed": args.seed, "episodes": args.episodes}
    out["policies"] = {}
    for name in args.policies.split(","):
        r = out["policies"][name] = run(name, args.episodes, args.seed)
        print(
            f"{name:24s} eta {r['eta_mean']:.3f}  decision ms median {r['decision_ms_median']:.1f}"
            f" p95 {r['decision_ms_p95']:.1f} max {r['decision_ms_max']:.1f}"
            f"  ({r['decisions']} decisions, {r['episode_s']:.1f} s/episode)",
            flush=True,
        )
    if args.json:
        write_text_atomic(args.json, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
