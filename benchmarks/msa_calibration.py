"""``pyvrp_msa`` on calibration seeds (issue 25, item 2): the number of sampled futures K,
the discount of a sampled patient's prize and the PyVRP iterations per future, chosen
against plain ``pyvrp`` on the same seeds of the hard suite; then the decision time per
tick. The evaluation seeds 0-99 are never used here.

    .venv/bin/python benchmarks/msa_calibration.py --episodes 4 --seed 1000 \\
        --json docs/results/msa_calibration.json

The grid is a coordinate search (a full product is too slow for the 2-core machine): the
discounts at the first K and iterations listed, then the Ks at the best discount, then
the iterations at the best (K, discount). Every setting plays the same ``--episodes``
seeds of every hard scenario; the best mean η over all those episodes wins (ties: the
cheaper K × iterations). A few episodes per setting cannot separate close settings, so
``--confirm`` replays the search's pick, the ``--finalists`` and ``pyvrp`` on that many
seeds per scenario (calibration seeds too), and the final choice is the best of those
(ties: the cheaper). Timing: each hard scenario and a wide_area world with 8 drones, one
world at a time (a flight tick), for every confirmed setting: the wall time of every
``act`` call, and of the calls with a decision point (a re-plan: sampling, K solves,
consensus). Times are wall times on whatever else the machine runs.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from ceda.config import HARD_SCENARIOS, EnvConfig, write_text_atomic
from ceda.experiments.evaluate import run_episodes
from ceda.policies import make_policy

EVALUATION_SEEDS = range(0, 100)  # the reported seeds: never calibrate on them
TICK_MS = 250.0  # the 4 Hz flight coordinator


def half_width(x: np.ndarray) -> float:
    """95 % Student-t CI half-width of the mean of ``x``."""
    if len(x) < 2:
        return 0.0
    return float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x)))


def play(name: str, kwargs: dict[str, Any], episodes: int, seed: int) -> dict[str, Any]:
    """Every hard scenario, ``episodes`` seeds each: η per episode and the planner's cost."""
    out: dict[str, Any] = {"policy": name, **kwargs, "scenarios": {}}
    for scenario in HARD_SCENARIOS:
        policy = make_policy(name, **kwargs)
        t0 = time.perf_counter()
        records = run_episodes(policy, EnvConfig.scenario(scenario), episodes, seed)
        st = policy.stats()
        out["scenarios"][scenario] = {
            "eta": [r["eta"] for r in records],
            "eta_mean": float(np.mean([r["eta"] for r in records])),
            "drone_collisions": int(sum(r["drone_collisions"] for r in records)),
            "obstacle_collisions": int(sum(r["obstacle_collisions"] for r in records)),
            "failsafe": st["failsafe"],
            "fallbacks": st["fallbacks"],
            "solves": st["solves"],
            "plan_ms_mean": st["plan_ms_mean"],
            "plan_ms_max": st["plan_ms_max"],
            "seconds": time.perf_counter() - t0,
        }
    etas = np.concatenate([v["eta"] for v in out["scenarios"].values()])
    out["eta_mean"] = float(etas.mean())
    return out


def versus(row: dict[str, Any], base: dict[str, Any]) -> None:
    """Add the paired difference to ``base`` (same seeds), per scenario and overall."""
    diffs = []
    for scenario, v in row["scenarios"].items():
        d = np.asarray(v["eta"]) - np.asarray(base["scenarios"][scenario]["eta"])
        v["diff_vs_pyvrp"], v["diff_ci"] = float(d.mean()), half_width(d)
        diffs.append(d)
    d = np.concatenate(diffs)
    row["diff_vs_pyvrp"], row["diff_ci"] = float(d.mean()), half_width(d)


def report(row: dict[str, Any]) -> None:
    per = " ".join(f"{s}={v['eta_mean']:.3f}" for s, v in row["scenarios"].items())
    diff = f" diff {row['diff_vs_pyvrp']:+.3f} ± {row['diff_ci']:.3f}" if "diff_ci" in row else ""
    keys = ("futures", "discount", "iterations")
    setting = " ".join(f"{k}={row[k]}" for k in keys if k in row)
    print(f"{row['policy']} {setting}: η {row['eta_mean']:.3f}{diff} | {per}", flush=True)


def search(args: argparse.Namespace, base: dict[str, Any]) -> tuple[dict[str, Any], list]:
    """The coordinate search of the module docstring: (best setting, every row)."""
    rows: dict[tuple[int, float, int], dict[str, Any]] = {}

    def run(k: int, disc: float, it: int) -> dict[str, Any]:
        if (k, disc, it) not in rows:
            kw = {"futures": k, "discount": disc, "iterations": it}
            row = play("pyvrp_msa", kw, args.episodes, args.seed)
            versus(row, base)
            report(row)
            rows[(k, disc, it)] = row
        return rows[(k, disc, it)]

    def best(cands: list[tuple[int, float, int]]) -> tuple[int, float, int]:
        return max(cands, key=lambda c: (round(run(*c)["eta_mean"], 4), -c[0] * c[2]))

    ks, discs, its = args.futures, args.discounts, args.iterations
    disc = best([(ks[0], d, its[0]) for d in discs])[1]
    k = best([(k, disc, its[0]) for k in ks])[0]
    it = best([(k, disc, i) for i in its])[2]
    return {"futures": k, "discount": disc, "iterations": it}, list(rows.values())


def timed(name: str, kwargs: dict[str, Any], cfg: EnvConfig, episodes: int, seed: int) -> dict:
    """One world at a time: the wall time of every act call (a tick), split by whether
    the tick held a decision point (the planner re-planned)."""
    policy = make_policy(name, **kwargs)
    act = policy.act
    ticks: list[float] = []
    decision: list[bool] = []

    def timed_act(obs: np.ndarray, env: Any) -> np.ndarray:
        before = len(policy.plan_times)
        t0 = time.perf_counter()
        a = act(obs, env)
        ticks.append((time.perf_counter() - t0) * 1000.0)
        decision.append(len(policy.plan_times) > before)
        return a

    policy.act = timed_act  # type: ignore[method-assign]
    records = run_episodes(policy, cfg, episodes, seed, num_envs=1)
    t, d = np.asarray(ticks), np.asarray(decision)
    at = t[d] if d.any() else np.zeros(1)
    return {
        "policy": policy.name,
        "num_drones": cfg.num_drones,
        "eta_mean": float(np.mean([r["eta"] for r in records])),
        "ticks": int(t.size),
        "decision_ticks": int(d.sum()),
        "tick_ms_mean": float(t.mean()),
        "tick_ms_max": float(t.max()),
        "decision_ms_mean": float(at.mean()),
        "decision_ms_p95": float(np.percentile(at, 95)),
        "decision_ms_max": float(at.max()),
        "ticks_over_250ms": int((t > TICK_MS).sum()),
    }


def timing(settings: list[dict[str, Any]], episodes: int, seed: int) -> list[dict[str, Any]]:
    worlds = [(s, EnvConfig.scenario(s)) for s in HARD_SCENARIOS]
    worlds.append(("wide_area_n8", EnvConfig.scenario("wide_area", num_drones=8)))
    rows = []
    for label, cfg in worlds:
        for name, kw in (("pyvrp", {}), *(("pyvrp_msa", c) for c in settings)):
            row = {"world": label, **kw, **timed(name, kw, cfg, episodes, seed)}
            print(
                f"{label} {row['policy']} {kw} N={row['num_drones']}: tick"
                f" {row['tick_ms_mean']:.1f} / {row['tick_ms_max']:.1f} ms, decision"
                f" {row['decision_ms_mean']:.1f} / {row['decision_ms_max']:.1f} ms,"
                f" over 250 ms {row['ticks_over_250ms']}",
                flush=True,
            )
            rows.append(row)
    return rows


def confirm(args: argparse.Namespace, picked: dict[str, Any]) -> dict[str, Any]:
    """The search's pick and the finalists against ``pyvrp`` on ``--confirm`` seeds per
    scenario; ``chosen`` is the best of them (ties: the cheaper K × iterations)."""
    base = play("pyvrp", {}, args.confirm, args.seed)
    report(base)
    settings = [picked, *(f for f in args.finalists if f != picked)]
    rows = []
    for kw in settings:
        row = play("pyvrp_msa", kw, args.confirm, args.seed)
        versus(row, base)
        report(row)
        rows.append(row)
    best = max(rows, key=lambda r: (round(r["eta_mean"], 4), -r["futures"] * r["iterations"]))
    chosen = {k: best[k] for k in ("futures", "discount", "iterations")}
    seeds = [args.seed, args.seed + args.confirm - 1]
    return {"seeds": seeds, "pyvrp": base, "settings": rows, "chosen": chosen}


def finalists(text: str) -> list[dict[str, Any]]:
    """``K:discount:iterations,...``"""
    out = []
    for item in text.split(","):
        k, disc, it = item.split(":")
        out.append({"futures": int(k), "discount": float(disc), "iterations": int(it)})
    return out


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


def ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--futures", type=ints, default=[8, 4, 16])
    parser.add_argument("--discounts", type=floats, default=[0.5, 0.25, 1.0])
    parser.add_argument("--iterations", type=ints, default=[100, 25, 200])
    parser.add_argument("--episodes", type=int, default=4, help="seeds per scenario")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--confirm", type=int, default=20, help="seeds per scenario, 0: skip")
    parser.add_argument("--finalists", type=finalists, default=finalists("8:0.25:100"))
    parser.add_argument("--timing-episodes", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    span = max(args.episodes, args.confirm, args.timing_episodes)
    if set(range(args.seed, args.seed + span)) & set(EVALUATION_SEEDS):
        parser.error(f"seeds {args.seed}..{args.seed + span - 1} overlap the evaluation seeds")
    base = play("pyvrp", {}, args.episodes, args.seed)
    report(base)
    picked, grid = search(args, base)
    print(f"search: {picked}", flush=True)
    out: dict[str, Any] = {
        "command": "benchmarks/msa_calibration.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.node()} ({platform.processor() or platform.machine()})",
        "seeds": [args.seed, args.seed + args.episodes - 1],
        "pyvrp": base,
        "grid": grid,
        "search": picked,
        "chosen": picked,
    }
    timed_settings = [picked]
    if args.confirm:
        out["confirm"] = confirm(args, picked)
        out["chosen"] = out["confirm"]["chosen"]
        keys = ("futures", "discount", "iterations")
        timed_settings = [{k: r[k] for k in keys} for r in out["confirm"]["settings"]]
    print(f"chosen: {out['chosen']}", flush=True)
    out["timing"] = timing(timed_settings, args.timing_episodes, args.seed)
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
