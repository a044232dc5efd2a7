"""Learning curves of a ``ceda train-set`` run (docs/ceda-set.md).

Left: greedy η on validation seeds per validation scenario against training wall time,
with the best online planner's η on the evaluation seeds as a dashed reference
(``docs/results/suite_hard.json``). Right: training-episode η (rolling mean over 64
episodes) and ε against the round.

    python benchmarks/set_curves.py runs/set_v1 --out docs/figures/set_curves.png
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ceda.config import HARD_SCENARIOS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--out", default="docs/figures/set_curves.png")
    a = ap.parse_args()
    run = Path(a.run)
    ev = list(csv.DictReader((run / "eval.csv").open()))
    ep = list(csv.DictReader((run / "episodes.csv").open()))
    suite = json.loads(Path("docs/results/suite_hard.json").read_text())["results"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.2))
    minutes = [float(r["wall_s"]) / 60 for r in ev]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for c, s in zip(colors, (*HARD_SCENARIOS, "baseline"), strict=False):
        left.plot(minutes, [float(r[s]) for r in ev], marker="o", ms=3, color=c, label=s)
        if s in suite:
            best = max((v["summary"]["eta"]["mean"] for p, v in suite[s].items() if p != "oracle"))
            left.axhline(best, color=c, ls="--", lw=0.8)
    left.set(
        xlabel="training wall time (min)",
        ylabel="greedy η (validation seeds)",
        title="validation η; dashed: best online planner (evaluation seeds)",
        ylim=(0, 1.02),
    )
    left.legend(fontsize=7, loc="lower right")
    eta = np.array([float(r["eta"]) if r["eta"] not in ("", "None") else np.nan for r in ep])
    k = 64
    roll = np.array([np.nanmean(eta[max(0, i - k + 1) : i + 1]) for i in range(len(eta))])
    x = np.arange(len(eta))
    right.plot(x, roll, label=f"training η (mean of {k})")
    right.plot(x, [float(r["epsilon"]) for r in ep], label="ε", color="grey", lw=0.8)
    right.set(xlabel="training episode", ylim=(0, 1.02), title="training episodes (random worlds)")
    right.legend(fontsize=8)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
