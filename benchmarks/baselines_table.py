"""Render the tables of docs/baselines.md from the evaluation JSON files (no number is
typed by hand): ``docs/results/suite_paper.json`` written by ``ceda evaluate --suite paper
--compare ... --json`` and ``docs/results/solve_times_paper.json`` written by
``benchmarks/vrp_solve_times.py --suite paper``.

    .venv/bin/python benchmarks/baselines_table.py > /tmp/tables.md
"""

from __future__ import annotations

import json
from pathlib import Path

from ceda.config import PAPER_SCENARIOS

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def _m(summary: dict, key: str, digits: int = 2, ci: bool = False) -> str:
    s = summary[key]
    text = f"{s['mean']:.{digits}f}"
    if ci:
        text += f" ± {(s['ci95_high'] - s['ci95_low']) / 2:.{digits}f}"
    return text


def main() -> None:
    suite = json.loads((RESULTS / "suite_paper.json").read_text())
    data = {sc: {"results": suite["results"][sc]} for sc in PAPER_SCENARIOS}
    names = suite["policies"]
    print("| policy | " + " | ".join(PAPER_SCENARIOS) + " |")
    print("|---|" + "---:|" * len(PAPER_SCENARIOS))
    for n in names:
        row = [_m(data[sc]["results"][n]["summary"], "eta", 3) for sc in PAPER_SCENARIOS]
        print(f"| {n} | " + " | ".join(row) + " |")
    print()
    for sc in PAPER_SCENARIOS:
        print(f"#### {sc}\n")
        print(
            "| policy | η | delivered / spawned | landed_all | W3 unserved | obstacle coll. "
            "| drone coll. | invalid landings | mean latency | steps |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for n in names:
            s = data[sc]["results"][n]["summary"]
            cells = [
                _m(s, "eta", 3, ci=True),
                f"{_m(s, 'delivered')} / {_m(s, 'spawned')}",
                _m(s, "landed_all"),
                _m(s, "unserved_w3"),
                _m(s, "obstacle_collisions"),
                _m(s, "drone_collisions"),
                _m(s, "invalid_landings"),
                _m(s, "mean_latency", 1),
                _m(s, "steps", 0),
            ]
            print(f"| {n} | " + " | ".join(cells) + " |")
        print()
    # ranges over the six scenarios, for the comparison with the paper
    print("| policy | η | delivered | landed_all | W3 unserved |")
    print("|---|---:|---:|---:|---:|")
    for n in names:
        row = []
        for key, digits in (("eta", 3), ("delivered", 2), ("landed_all", 2), ("unserved_w3", 2)):
            values = [data[sc]["results"][n]["summary"][key]["mean"] for sc in PAPER_SCENARIOS]
            row.append(f"{min(values):.{digits}f}–{max(values):.{digits}f}")
        print(f"| {n} | " + " | ".join(row) + " |")
    print()
    solve = json.loads((RESULTS / "solve_times_paper.json").read_text())["results"]
    print(
        "| scenario | planner | η (replay) | solves | mean solve ms | p95 solve ms | max solve ms "
        "| planning ms per decision | fallbacks | failsafe |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for sc in PAPER_SCENARIOS:
        for n in ("vrp", "pyvrp", "oracle"):
            st = solve[sc][n]
            print(
                f"| {sc} | {n} | {st['eta_mean']:.3f} | {st['solves']} | "
                f"{st['solve_ms_mean']:.2f} | {st['solve_ms_p95']:.2f} | "
                f"{st['solve_ms_max']:.1f} | {st['plan_ms_per_decision']:.2f} | "
                f"{st['fallbacks']} | {st.get('failsafe', '')} |"
            )


if __name__ == "__main__":
    main()
