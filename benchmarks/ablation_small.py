"""Measure each addition of the ``improved`` preset on its own (issue 4, "Presets").

Every variant trains for the same number of episodes on the same small world (the
learning test's, without its reward changes) and is evaluated greedily on seeds 0..19.
Variants: the paper preset, the improved preset, and the improved preset with one
addition switched back to the paper's choice. Results go to
``docs/results/ablation_small.json``; ``docs/training.md`` quotes them.

    python benchmarks/ablation_small.py [--episodes 250] [--seeds 0 1] [--only NAME ...]
    python benchmarks/ablation_small.py --only random   # re-measure the random floor alone
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ceda.agents import CedaPolicy, load_preset
from ceda.agents.train import train
from ceda.config import write_text_atomic
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize
from ceda.policies import make_policy

# round 1 measured the first draft of the improved preset (n_step 3, dueling, cosine lr,
# updates_per_step 0.25, landed drones unmasked): docs/results/ablation_small_round1.json
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "paper": ("paper", []),
    "improved": ("improved", []),
    "improved + n_step 3": ("improved", ["n_step=3"]),
    "improved - double_dqn": ("improved", ["double_dqn=false"]),
    "improved - huber": ("improved", ["loss=mse"]),
    "improved + dueling": ("improved", ["dueling=true"]),
    "improved - 8 envs": ("improved", ["num_envs=1"]),
    "improved with utd 1 (paper)": ("improved", ["updates_per_step=1.0"]),
    "improved - abandon reward": ("improved", ["env.reward.abandon=0"]),
}
KEYS = ("eta", "delivered", "landed_all", "unserved_w3", "obstacle_collisions")


def print_table(results: dict) -> None:
    print(
        "| variant | η (mean of seeds) | η per seed | delivered | landed_all | obstacle coll. |"
        " updates | wall s |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for name, r in results.items():
        if name == "random":
            print(
                f"| random policy | {r['eta']:.3f} | | {r['delivered']:.2f} | "
                f"{r['landed_all']:.2f} | {r['obstacle_collisions']:.2f} | | |"
            )
            continue
        seeds = r["per_seed"]
        per = ", ".join(f"{x['eta']:.2f}" for x in seeds)
        upd = sum(x["updates"] for x in seeds) / len(seeds)
        wall = sum(x["wall_s"] for x in seeds) / len(seeds)
        print(
            f"| {name} | {r['eta']:.3f} | {per} | {r['delivered']:.2f} | "
            f"{r['landed_all']:.2f} | {r['obstacle_collisions']:.2f} | {upd:.0f} | {wall:.0f} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=250)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--out", default="docs/results/ablation_small.json")
    ap.add_argument("--runs", default="runs/ablation")
    ap.add_argument("--table", action="store_true", help="print the saved results as markdown")
    args = ap.parse_args()
    out = Path(args.out)
    if args.table:
        print_table(json.loads(out.read_text()))
        return
    results = json.loads(out.read_text()) if out.exists() else {}
    base = load_preset("paper", scenario="small")
    rnd = summarize(run_episodes(make_policy("random"), base.env, 20, seed=0))
    results["random"] = {k: rnd[k]["mean"] for k in KEYS}
    write_text_atomic(out, json.dumps(results, indent=1))  # `--only random`: the floor alone
    for name, (preset, extra) in VARIANTS.items():
        if args.only and name not in args.only:
            continue
        per_seed = []
        for seed in args.seeds:
            cfg = load_preset(
                preset,
                scenario="small",
                overrides=[
                    *extra,
                    f"episodes={args.episodes}",
                    f"seed={seed}",
                    "eval_every=0",
                    "checkpoint_every=100000",
                    "save_replay=false",
                ],
            )
            folder = Path(args.runs) / f"{name.replace(' ', '')}_s{seed}"
            t0 = time.perf_counter()
            res = train(cfg, folder, show_progress=False)
            wall = time.perf_counter() - t0
            pol = CedaPolicy.from_checkpoint(folder / "checkpoint.pt", cfg.env)
            s = summarize(run_episodes(pol, cfg.env, 20, seed=0))
            row = {k: s[k]["mean"] for k in KEYS}
            row.update(
                seed=seed,
                wall_s=wall,
                env_steps=res.counters.env_steps,
                updates=res.counters.updates,
            )
            per_seed.append(row)
            print(name, row, flush=True)
        results[name] = {
            "overrides": [f"--preset {preset}", *extra],
            "episodes": args.episodes,
            "seeds": args.seeds,
            "per_seed": per_seed,
            **{k: sum(r[k] for r in per_seed) / len(per_seed) for k in KEYS},
        }
        write_text_atomic(out, json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
