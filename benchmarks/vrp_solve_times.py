"""Solver cost of the routing planners (``vrp``, ``pyvrp``, ``oracle``) on a suite.

``ceda evaluate`` records episode metrics only; this replays the same seeded episodes
(episode i uses seed + i, whatever the batch) and writes each planner's ``stats()``: solves,
wall time per solve (mean, p95, max), re-plans (model building and solving together, per
re-plan and per decision), fallbacks to the previous plan (failed or timed-out solves) and
OR-Tools time-limit hits. The mean η is written too, to check that the replay matches the
evaluation's JSON.

    .venv/bin/python benchmarks/vrp_solve_times.py --suite paper --episodes 20 --seed 0 \\
        --json docs/results/solve_times_paper.json
    .venv/bin/python benchmarks/vrp_solve_times.py --suite hard --episodes 20 --seed 0 \\
        --json docs/results/solve_times_hard.json

One process, one thread; the times are wall times on whatever else the machine runs.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from ceda.config import SUITES, EnvConfig, write_text_atomic
from ceda.experiments.evaluate import run_episodes
from ceda.policies import make_policy


def measure(name: str, cfg: EnvConfig, episodes: int, seed: int, num_envs: int) -> dict:
    policy = make_policy(name)
    t0 = time.perf_counter()
    records = run_episodes(policy, cfg, episodes, seed, num_envs)
    stats = policy.stats()
    plans = np.asarray(policy.plan_times, dtype=np.float64) * 1000.0
    stats["plans"] = int(plans.size)
    stats["plan_ms_p95"] = float(np.percentile(plans, 95)) if plans.size else 0.0
    stats["wall_s"] = time.perf_counter() - t0
    stats["eta_mean"] = float(np.mean([r["eta"] for r in records]))
    return stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="paper", choices=sorted(SUITES))
    parser.add_argument("--policies", default="vrp,pyvrp,oracle")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    out: dict = {
        "command": (
            f"benchmarks/vrp_solve_times.py --suite {args.suite} --policies {args.policies} "
            f"--episodes {args.episodes} --seed {args.seed}"
        ),
        "suite": args.suite,
        "episodes": args.episodes,
        "seed": args.seed,
        "machine": f"{platform.processor() or platform.machine()}, {platform.python_version()}",
        "results": {},
    }
    for scenario in SUITES[args.suite]:
        cfg = EnvConfig.scenario(scenario)
        for name in args.policies.split(","):
            stats = measure(name, cfg, args.episodes, args.seed, args.num_envs)
            out["results"].setdefault(scenario, {})[name] = stats
            print(
                f"{scenario:20s} {name:7s} eta {stats['eta_mean']:.4f}  solves {stats['solves']}"
                f"  mean {stats['solve_ms_mean']:.2f}  p95 {stats['solve_ms_p95']:.2f}"
                f"  max {stats['solve_ms_max']:.1f} ms  fallbacks {stats['fallbacks']}"
                f"  ({stats['wall_s']:.0f} s)",
                flush=True,
            )
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(out, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
