"""Render the tables of docs/benchmark.md from the committed suite JSON (no number is
typed by hand): ``docs/results/suite_hard.json`` written by ``ceda evaluate --suite hard``
(and, for the strong-baseline comparison, ``docs/results/suite_paper.json`` and the
solve-time files of ``benchmarks/vrp_solve_times.py``).

    .venv/bin/python benchmarks/suite_table.py                  # the hard-suite tables
    .venv/bin/python benchmarks/suite_table.py --section planners
    .venv/bin/python benchmarks/suite_table.py --section gap    # benchmarks/oracle_gap.py
    .venv/bin/python benchmarks/suite_table.py --section versus --policy ceda  # paired
    .venv/bin/python benchmarks/suite_table.py --section versus --policy P \\
        --extra suite_hard_P.json   # P evaluated later on the same seeds, joined in
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ceda.experiments.stats import mean_ci

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def ci(s: dict, digits: int = 3) -> str:
    if s["mean"] is None:
        return "n/a"
    return f"{s['mean']:.{digits}f} ± {(s['ci95_high'] - s['ci95_low']) / 2:.{digits}f}"


def load(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def scenario_table(doc: dict) -> list[str]:
    """One row per scenario: what it is (M, N, map, timers) and its calibration."""
    lines = [
        "| scenario | N | M | map | T_max | best online | η best online | η oracle "
        "| oracle − best online (paired 95 % CI) | η random | η random_targets |",
        "|---|---:|---:|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for s in doc["scenarios"]:
        c, cal = doc["configs"][s], doc["calibration"][s]
        floors = cal["floors"]
        lines.append(
            f"| `{s}` | {c['num_drones']} | {c['num_patients']} | {c['width']} × {c['height']} "
            f"| {c['t_max']} | {cal['best_online']} | {cal['best_online_eta']:.3f} "
            f"| {cal['oracle_eta']:.3f} | {ci(cal['gap'])} "
            f"| {floors.get('random', float('nan')):.3f} "
            f"| {floors.get('random_targets', float('nan')):.3f} |"
        )
    return lines


def eta_table(doc: dict) -> list[str]:
    """Every policy on every scenario: η mean ± 95 % CI (the best online in bold)."""
    scen = doc["scenarios"]
    lines = ["| policy | " + " | ".join(f"`{s}`" for s in scen) + " |"]
    lines.append("|---|" + "---:|" * len(scen))
    for name in doc["policies"]:
        cells = []
        for s in scen:
            text = ci(doc["results"][s][name]["summary"]["eta"])
            cells.append(f"**{text}**" if doc["calibration"][s]["best_online"] == name else text)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append(
        "| oracle − best online | "
        + " | ".join(ci(doc["calibration"][s]["gap"]) for s in scen)
        + " |"
    )
    return lines


def versus_table(doc: dict, name: str) -> list[str]:
    """``name`` against each scenario's best online policy and the oracle: η and the
    paired per-episode differences (same seeds), mean ± 95 % CI."""
    lines = [
        f"| scenario | η {name} | best online | η best online | {name} − best online "
        f"(paired 95 % CI) | oracle − {name} | gap closed |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    closed = []
    for s in doc["scenarios"]:
        res, best = doc["results"][s], doc["calibration"][s]["best_online"]

        def etas(p: str, res: dict = res) -> list[float]:
            return [r["eta"] for r in res[p]["episodes"]]

        ours = etas(name)
        diff = mean_ci([a - b for a, b in zip(ours, etas(best), strict=True)])
        up = mean_ci([a - b for a, b in zip(etas("oracle"), ours, strict=True)])
        half = (diff["ci95_high"] - diff["ci95_low"]) / 2
        # the share of the gap from the best online policy to the oracle closed (< 0: below)
        gap = doc["calibration"][s]["gap"]["mean"]
        closed.append(diff["mean"] / gap if gap >= 0.01 else float("nan"))  # no gap to close
        lines.append(
            f"| `{s}` | {ci(res[name]['summary']['eta'])} | {best} "
            f"| {ci(res[best]['summary']['eta'])} | {diff['mean']:+.3f} ± {half:.3f} "
            f"| {ci(up)} | {'n/a' if closed[-1] != closed[-1] else f'{closed[-1]:+.0%}'} |"
        )
    real = [c for c in closed if c == c]
    if real:
        lines.append(f"| mean | | | | | | {sum(real) / len(real):+.0%} |")
    return lines


def join(doc: dict, extra: dict) -> dict:
    """``doc`` with the policies of ``extra`` (a run on the same scenarios and seeds)."""
    if extra["seeds"] != doc["seeds"] or extra["scenarios"] != doc["scenarios"]:
        raise SystemExit(
            f"--extra ran scenarios {extra['scenarios']} on seeds {extra['seeds']}, "
            f"not {doc['scenarios']} on {doc['seeds']}: the pairing needs the same"
        )
    for s in doc["scenarios"]:
        doc["results"][s] |= extra["results"][s]
    return doc


def detail_table(doc: dict, metrics: tuple[str, ...]) -> list[str]:
    """Per scenario, a few more SPEC §5 metrics of every policy (means)."""
    lines = []
    for s in doc["scenarios"]:
        lines += [f"#### {s}", "", "| policy | " + " | ".join(metrics) + " |"]
        lines.append("|---|" + "---:|" * len(metrics))
        for name in doc["policies"]:
            summ = doc["results"][s][name]["summary"]
            cells = [
                f"{summ[m]['mean']:.2f}" if summ[m]["mean"] is not None else "n/a" for m in metrics
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def planners_table() -> list[str]:
    """``vrp`` against ``pyvrp`` (and the oracle) on both suites: η and solve times."""
    lines = [
        "| suite | scenario | planner | η (evaluate, ± 95 % CI) | solves | mean ms | p95 ms "
        "| max ms | fallbacks | failsafe |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for suite in ("paper", "hard"):
        doc = load(f"suite_{suite}.json")
        times = load(f"solve_times_{suite}.json")["results"]
        for s in doc["scenarios"]:
            for name in ("vrp", "pyvrp", "oracle"):
                if name not in doc["results"][s]:
                    continue
                t = times.get(s, {}).get(name)
                eta = ci(doc["results"][s][name]["summary"]["eta"])
                if t is None:
                    lines.append(f"| {suite} | {s} | {name} | {eta} | | | | | | |")
                    continue
                lines.append(
                    f"| {suite} | {s} | {name} | {eta} | {t['solves']} | {t['solve_ms_mean']:.1f} "
                    f"| {t['solve_ms_p95']:.1f} | {t['solve_ms_max']:.0f} | {t['fallbacks']} "
                    f"| {t.get('failsafe', '')} |"
                )
    return lines


def gap_table() -> list[str]:
    doc = load("oracle_gap.json")
    lines = [
        "| N | M | instances | optimum η | oracle η | gap (± 95 % CI) | max gap | oracle optimal "
        "| scripted plan reaches the optimum |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for key, r in doc["episodes"].items():
        n, m = key[1:].split("_M")
        lines.append(
            f"| {n} | {m} | {r['instances']} | {r['optimum_eta']:.3f} | {r['oracle_eta']:.3f} "
            f"| {ci(r['gap'])} | {r['gap_max']:.3f} | {r['oracle_optimal']} "
            f"| {r['follower_reaches_optimum']} |"
        )
    lines += [
        "",
        "| N | M | instances | exact weight | PyVRP gap | PyVRP optimal | OR-Tools gap "
        "| OR-Tools optimal | PyVRP ms | OR-Tools ms |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for key, r in doc["plans"].items():
        n, m = key[1:].split("_M")
        lines.append(
            f"| {n} | {m} | {r['instances']} | {r['exact_weight']:.2f} | {ci(r['pyvrp_gap'], 2)} "
            f"| {r['pyvrp_optimal']} | {ci(r['ortools_gap'], 2)} | {r['ortools_optimal']} "
            f"| {r['pyvrp_ms_mean']:.1f} | {r['ortools_ms_mean']:.1f} |"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", default="hard", choices=("hard", "planners", "gap", "versus"))
    parser.add_argument("--policy", default="ceda", help="with --section versus")
    parser.add_argument("--json", default="suite_hard.json", help="file under docs/results/")
    parser.add_argument("--extra", help="another run's JSON under docs/results/ to join in")
    args = parser.parse_args()
    if args.section == "planners":
        lines = planners_table()
    elif args.section == "gap":
        lines = gap_table()
    elif args.section == "versus":
        doc = load(args.json)
        if args.extra:
            doc = join(doc, load(args.extra))
        lines = versus_table(doc, args.policy)
    else:
        doc = load(args.json)
        metrics = ("delivered", "unserved_w3", "landed_all", "mean_latency", "steps")
        lines = [
            *scenario_table(doc),
            "",
            *eta_table(doc),
            "",
            *detail_table(doc, metrics),
        ]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
