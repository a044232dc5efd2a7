"""Where idle drones wait: every relocation rule (``none``, ``stages``, ``kcentres``,
``demand``; :mod:`ceda.policies.relocation`) with the policies that take it, on the hard
suite, on calibration seeds (issue 25, item 1). The default rule of the ``+relocate``
variants is chosen from this table; the evaluation seeds 0-99 are never used here.

    .venv/bin/python benchmarks/relocation_calibration.py --episodes 20 --seed 1000 \\
        --json docs/results/relocation_calibration.json
    .venv/bin/python benchmarks/relocation_calibration.py \\
        --table docs/results/relocation_calibration.json   # the table of docs/baselines.md

Per (scenario, policy, rule): mean η with its 95 % Student-t CI half-width, the mean paired
difference to ``none`` with its CI, collisions (obstacle and inter-drone, per episode),
invalid landings, episodes that ended with an empty battery, the share of episodes in
which every drone landed, and the matchings per episode; then the mean η of each rule
over every (scenario, policy) and the rule with the highest.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from ceda.config import HARD_SCENARIOS, EnvConfig
from ceda.experiments.evaluate import run_episodes
from ceda.policies import make_policy
from ceda.policies.relocation import RELOCATE

EVALUATION_SEEDS = range(0, 100)  # the reported seeds: never calibrate on them


def half_width(x: np.ndarray) -> float:
    """95 % Student-t CI half-width of the mean of ``x``."""
    if len(x) < 2:
        return 0.0
    return float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x)))


def measure(policy: str, rule: str, scenario: str, episodes: int, seed: int) -> dict[str, Any]:
    cfg = EnvConfig.scenario(scenario)
    p = make_policy(policy, relocate=rule)
    t0 = time.perf_counter()
    records = run_episodes(p, cfg, episodes, seed)
    seconds = time.perf_counter() - t0
    eta = np.array([r["eta"] for r in records])
    return {
        "policy": p.name,
        "eta": eta.tolist(),
        "eta_mean": float(eta.mean()),
        "eta_ci": half_width(eta),
        "obstacle_collisions": float(np.mean([r["obstacle_collisions"] for r in records])),
        "drone_collisions": float(np.mean([r["drone_collisions"] for r in records])),
        "invalid_landings": float(np.mean([r["invalid_landings"] for r in records])),
        "empty_batteries": int(sum(min(r["battery"]) <= 0.0 for r in records)),
        "landed_all": float(np.mean([r["landed_all"] for r in records])),
        "delivered": float(np.mean([r["delivered"] for r in records])),
        "seconds": seconds,
        # the Relocator counts its matchings over the run
        "matches_per_episode": p._reloc.total / episodes if rule != "none" else 0.0,
    }


def table(path: Path) -> str:
    """The markdown table of docs/baselines.md from a JSON this script wrote."""
    data = json.loads(path.read_text())
    rows = [
        "| scenario | policy | rule | η (± 95 % CI) | η − none (paired) | collisions | "
        "invalid landings | empty batteries | all landed | matchings / episode |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in data["results"]:
        rows.append(
            f"| {r['scenario']} | {r['base']} | {r['rule']} | {r['eta_mean']:.3f} ± "
            f"{r['eta_ci']:.3f} | {r.get('eta_vs_none', 0.0):+.3f} ± "
            f"{r.get('eta_vs_none_ci', 0.0):.3f} | "
            f"{r['obstacle_collisions'] + r['drone_collisions']:.2f} | "
            f"{r['invalid_landings']:.2f} | {r['empty_batteries']} | {r['landed_all']:.2f} | "
            f"{r['matches_per_episode']:.1f} |"
        )
    means = " · ".join(f"{k} {v:.3f}" for k, v in data["mean_eta_per_rule"].items())
    rows.append("")
    rows.append(f"Mean η over every (scenario, policy): {means}; best rule: {data['best_rule']}.")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default=",".join(HARD_SCENARIOS))
    parser.add_argument("--policies", default="smart_nnpw,pyvrp")
    parser.add_argument("--rules", default=",".join(RELOCATE))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--table", type=Path, default=None, help="print the table of a JSON")
    args = parser.parse_args()
    if args.table is not None:
        print(table(args.table))
        return
    if set(range(args.seed, args.seed + args.episodes)) & set(EVALUATION_SEEDS):
        parser.error(
            f"seeds {args.seed}..{args.seed + args.episodes - 1} overlap the "
            "evaluation seeds 0-99: calibrate on others (1000 on)"
        )
    rules, policies = args.rules.split(","), args.policies.split(",")
    out: dict[str, Any] = {
        "command": "python benchmarks/relocation_calibration.py " + " ".join(sys.argv[1:]),
        "episodes": args.episodes,
        "seed": args.seed,
        "results": [],
    }
    for scenario in args.scenarios.split(","):
        for policy in policies:
            base = None
            for rule in rules:
                r = measure(policy, rule, scenario, args.episodes, args.seed)
                r.update(scenario=scenario, base=policy, rule=rule)
                if rule == "none":
                    base = np.array(r["eta"])
                if base is not None:
                    diff = np.array(r["eta"]) - base
                    r["eta_vs_none"], r["eta_vs_none_ci"] = float(diff.mean()), half_width(diff)
                out["results"].append(r)
                coll = r["obstacle_collisions"] + r["drone_collisions"]
                print(
                    f"{scenario:18s} {r['policy']:22s} eta {r['eta_mean']:.3f} "
                    f"± {r['eta_ci']:.3f} coll {coll:.2f} "
                    f"invalid {r['invalid_landings']:.2f} empty {r['empty_batteries']} "
                    f"{r['seconds']:.0f}s",
                    flush=True,
                )
    means = {
        rule: float(np.mean([r["eta_mean"] for r in out["results"] if r["rule"] == rule]))
        for rule in rules
    }
    out["mean_eta_per_rule"] = means
    out["best_rule"] = max((m, rule) for rule, m in means.items() if rule != "none")[1]
    print("mean η per rule:", {k: round(v, 4) for k, v in means.items()}, "best:", out["best_rule"])
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
