"""Candidate designs of a hard scenario against the strongest online policies and the
oracle, on calibration seeds (never the reported ones): how the hard suite was redesigned
on 2026-12-22 (issue 25, item 4; docs/benchmark.md, "How the suite was designed").

Each candidate is a scenario plus ``--set``-style overrides; every policy plays the same
episodes (seed ``--seed + i``); the margin is the oracle's paired per-episode η difference
over the best online policy, with its 95 % CI.

    python benchmarks/hard_redesign.py --episodes 20 --seed 1000 \\
        --candidate golden_hour: --candidate golden_hour:t_max=25 \\
        --json docs/results/hard_redesign.json

``--oracle-variants`` plays, on each candidate, the oracle with other settings instead
(:data:`ORACLE_VARIANTS`: a longer search, more frequent re-plans, idle drones on the
demand rule's cells), to see whether the reference itself can be made stronger.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ceda import EnvConfig
from ceda.config import apply_overrides, write_text_atomic
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import mean_ci
from ceda.planning.hgs import HGSSettings
from ceda.policies import make_policy

ONLINE = ("smart_nnpw+relocate", "smart_edf+relocate", "pyvrp+relocate", "pyvrp_msa")
ORACLE_VARIANTS: dict[str, dict] = {
    "oracle": {},
    "oracle[search 1000/250]": {"hgs": HGSSettings(max_iterations=1000, patience=250)},
    "oracle[replan 3]": {"replan_every": 3},
    "oracle[relocate demand]": {"relocate": "demand"},
}


def candidate(spec: str) -> tuple[str, list[str], EnvConfig]:
    """``SCENARIO:key=value,key=value`` -> (scenario, overrides, config)."""
    scenario, _, rest = spec.partition(":")
    overrides = [f"env.{kv}" for kv in rest.split(",") if kv]
    cfg = apply_overrides(EnvConfig.scenario(scenario), overrides, prefix="env")
    return scenario, overrides, cfg


def measure(spec: str, policies: tuple[str, ...], episodes: int, seed: int) -> dict:
    scenario, overrides, cfg = candidate(spec)
    etas, rows = {}, {}
    for name in (*policies, "oracle"):
        t0 = time.perf_counter()
        records = run_episodes(make_policy(name), cfg, episodes, seed=seed, num_envs=4)
        etas[name] = np.array([r["eta"] for r in records])
        rows[name] = {
            "eta_mean": float(etas[name].mean()),
            "collisions": sum(r["drone_collisions"] + r["obstacle_collisions"] for r in records),
            "invalid_landings": sum(r["invalid_landings"] for r in records),
            "empty_batteries": sum(min(r["battery"]) <= 0 for r in records),
            "seconds": time.perf_counter() - t0,
        }
    best = max(policies, key=lambda n: etas[n].mean())
    gap = mean_ci(list(etas["oracle"] - etas[best]))
    ci = f"[{gap['ci95_low']:.3f}, {gap['ci95_high']:.3f}]"
    print(f"{spec}: best {best} {etas[best].mean():.3f}, oracle {etas['oracle'].mean():.3f}, "
          f"margin {gap['mean']:.3f} {ci}", flush=True)  # fmt: skip
    return {"scenario": scenario, "overrides": overrides, "policies": rows,
            "best_online": best, "margin": gap}  # fmt: skip


def oracle_variants(spec: str, episodes: int, seed: int) -> dict:
    """η of each :data:`ORACLE_VARIANTS` entry on one candidate (same episodes)."""
    _, overrides, cfg = candidate(spec)
    out = {}
    for label, kwargs in ORACLE_VARIANTS.items():
        records = run_episodes(make_policy("oracle", **kwargs), cfg, episodes, seed=seed)
        out[label] = float(np.mean([r["eta"] for r in records]))
        print(f"{spec}: {label} {out[label]:.3f}", flush=True)
    return {"candidate": spec, "overrides": overrides, "eta": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--candidate", action="append", required=True, help="SCENARIO:k=v,...")
    ap.add_argument("--policies", default=",".join(ONLINE))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--oracle-variants", action="store_true", help="the oracle's settings")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.seed < 1000:
        sys.exit(f"--seed {args.seed}: designs are chosen on calibration seeds (>= 1000)")
    policies = tuple(args.policies.split(","))
    if args.oracle_variants:
        results = [oracle_variants(c, args.episodes, args.seed) for c in args.candidate]
    else:
        results = [measure(c, policies, args.episodes, args.seed) for c in args.candidate]
    if args.json:
        doc = {"command": " ".join(["python", *sys.argv]), "episodes": args.episodes,
               "seed": args.seed, "results": results}  # fmt: skip
        write_text_atomic(args.json, json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
