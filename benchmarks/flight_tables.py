"""The tables of docs/flight.md, rendered from the committed results (no flying here).

Run: ``python benchmarks/flight_tables.py sweep docs/results/flight_kinematic/flight.json``
(a ``ceda fly --sweep`` result; ``--bound`` columns when it has them) or
``python benchmarks/flight_tables.py candidates
docs/results/flight_kinematic/pacing_candidates.json [NAME ...]`` (what
``benchmarks/flight_pacing.py`` measured, one row per candidate and condition).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def _range(st: dict[str, Any], digits: int) -> str:
    if st.get("mean") is None:
        return "n/a"
    return f"{st['mean']:.{digits}f} [{st['min']:.{digits}f}, {st['max']:.{digits}f}]"


def sweep(path: Path) -> str:
    doc = json.loads(path.read_text())
    bounds = doc.get("tracking_bound") or {}
    head = [
        "condition",
        "delivery rate",
        "η",
        "high-acuity rate",
        "collisions / episode",
        "tracking mean (m)",
        "tracking max (m)",
        "held",
        "world: all landed",
        "vehicles down",
        "min 3-D separation (m)",
    ]
    late = any(
        (c["summary"].get("tracking_max_after_start_m") or {}).get("max") is not None
        for c in doc["conditions"].values()
    )
    if late:  # the largest error once 20 world steps were executed (the start apart)
        head.insert(7, "max after step 20 (m)")
    if bounds:
        head.append("bound on mean (m)")
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, cond in doc["conditions"].items():
        s = cond["summary"]
        cells = [
            name if name != "battery" else "battery (35 %)",
            _range(s["delivery_rate"], 3),
            _range(s["eta"], 3),
            _range(s["high_acuity_rate"], 3),
            f"{s['collisions']['mean']:g}",
            _range(s["tracking_mean_m"], 2),
            f"{s['tracking_max_m']['max']:.2f}",
            f"{s['held']['mean']:.2f}" if s.get("held", {}).get("mean") is not None else "0.00",
            f"{s['landed_all']['mean']:.2f}",
            f"{s['vehicles_landed']['mean']:.2f}",
            f"{s['min_separation_m']['min']:.2f}",
        ]
        if late:
            after = (s.get("tracking_max_after_start_m") or {}).get("max")
            cells.insert(7, f"{after:.2f}" if after is not None else "—")
        if bounds:
            b = bounds.get(name, {})
            cells.append(f"{b['mean_dual_m']:.2f} (best found {b['mean_primal_m']:.2f})")
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def candidates(path: Path, names: list[str]) -> str:
    doc = json.loads(path.read_text())["candidates"]
    names = names or list(doc)
    # the largest error after the world's first 20 steps, where the candidates have it
    late = any(
        "tracking_max_after_start_m" in r for n in names for r in doc[n]["conditions"].values()
    )
    head = ["candidate", "condition", "seeds", "mean (m)", "max (m)", "p99 (m)", "> 3 m", "held"]
    if late:
        head.insert(5, "max after step 20 (m)")
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in names:
        c = doc[name]
        seeds = f"{c['seeds'][0]}–{c['seeds'][-1]}"
        for cond, r in c["conditions"].items():
            after = r.get("tracking_max_after_start_m")
            extra = (f"{after:.2f} | " if after is not None else "— | ") if late else ""
            rows.append(
                f"| {name} | {cond} | {seeds} | {r['tracking_mean_m']:.2f} | "
                f"{r['tracking_max_m']:.2f} | {extra}{r['tracking_p99_m']:.2f} | "
                f"{r['excursions_over_3m']} | {r['held']:.2f} |"
            )
    return "\n".join(rows)


def main(argv: list[str]) -> None:
    kind, path, *rest = argv
    print(sweep(Path(path)) if kind == "sweep" else candidates(Path(path), rest))


if __name__ == "__main__":
    main(sys.argv[1:])
