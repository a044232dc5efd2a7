"""The DAgger runs' validation scores per round, as the markdown table of docs/ceda-plan.md
(from the committed ``rounds.csv`` of ``docs/results/training/imitate_v*``).

    python benchmarks/imitation_rounds.py
"""

from __future__ import annotations

import csv
from pathlib import Path

RUNS = Path(__file__).resolve().parents[1] / "docs" / "results" / "training"
NAMES = {"imitate_v1": "oracle alone", "imitate_v2": "+ fallback", "imitate_v3": "+ plan token"}


def rows(run: str) -> list[dict[str, str]]:
    with (RUNS / run / "rounds.csv").open() as fh:
        return list(csv.DictReader(fh))


def main() -> None:
    runs = {run: rows(run) for run in NAMES}
    n = max(len(r) for r in runs.values())
    print("| round | " + " | ".join(f"`{r}` ({NAMES[r]})" for r in runs) + " |")
    print("|---:|" + "---:|" * len(runs))
    for i in range(n):
        cells = []
        for r in runs.values():
            if i >= len(r):
                cells.append("")
                continue
            score, agree = float(r[i]["score"]), r[i]["agree"]
            mark = "**" if r[i]["best"] == "1" else ""
            cells.append(f"{mark}{score:.3f}{mark}" + (f" ({float(agree):.2f})" if agree else ""))
        print(f"| {i} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
