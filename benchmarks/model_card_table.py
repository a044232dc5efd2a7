"""Render the evaluation tables of docs/model-card.md from the JSON files that
``ceda evaluate`` wrote (no number is typed by hand):

    P=ceda,ceda-targets,random_targets,naive_nnpw,smart_edf,smart_nnpw,slf,pds,vrp,oracle
    for s in baseline high_network_stress fast_decay slow_decay dense_patients sparse_patients; do
      ceda evaluate --compare $P \\
        --execution both --scenario $s --episodes 100 --seed 0 \\
        --json docs/results/model_card_$s.json
    done
    .venv/bin/python benchmarks/model_card_table.py > /tmp/tables.md

The last table is paired: every policy played the same seeds, so CEDA's per-episode η minus
another policy's on the same episode has a far tighter interval than two separate means.
The first policy of ``--compare`` is the one the targets and the paired table are about.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import stats

from ceda.config import PAPER_SCENARIOS

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
# the targets on `baseline` (paper SPEC §7 and beyond)
TARGETS = (
    ("eta", ">=", 0.82),
    ("delivered", ">=", 6.6),
    ("unserved_w3", "<=", 1.1),
    ("landed_all", ">=", 0.64),
    ("obstacle_collisions", "<=", 0.05),
    ("drone_collisions", "<=", 0.05),
)


def ci(s: dict, key: str, digits: int = 3) -> str:
    v = s[key]
    half = (v["ci95_high"] - v["ci95_low"]) / 2
    return f"{v['mean']:.{digits}f} ± {half:.{digits}f}"


def paired(data: dict, learned: str, names: list[str]) -> None:
    """CEDA's η minus each other policy's, episode by episode (same seeds): mean ± 95 %
    Student-t half-width, and the two-sided Wilcoxon signed-rank p (ties to 0 dropped)."""
    others = [n for n in names if n.split(":")[0] != learned.split(":")[0]]
    print(
        f"paired η difference, {learned} minus each policy (same 100 episodes; mean ± 95% CI "
        "half-width, Wilcoxon signed-rank p):\n"
    )
    print("| minus | " + " | ".join(PAPER_SCENARIOS) + " |")
    print("|---|" + "---:|" * len(PAPER_SCENARIOS))
    for n in others:
        row = []
        for sc in PAPER_SCENARIOS:
            res = data[sc]["results"]
            a = np.array([e["eta"] for e in res[learned]["episodes"]])
            d = a - np.array([e["eta"] for e in res[n]["episodes"]])
            half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
            p = stats.wilcoxon(d).pvalue if np.any(d != 0) else 1.0
            row.append(f"{d.mean():+.3f} ± {half:.3f} (p {p:.2g})")
        print(f"| {n} | " + " | ".join(row) + " |")
    print()


def main() -> None:
    data = {
        sc: json.loads((RESULTS / f"model_card_{sc}.json").read_text()) for sc in PAPER_SCENARIOS
    }
    names = list(data[PAPER_SCENARIOS[0]]["results"])
    base = data["baseline"]["results"]
    learned = names[0]
    print("| target on baseline | required | CEDA | met |")
    print("|---|---:|---:|:---:|")
    for key, op, bound in TARGETS:
        mean = base[learned]["summary"][key]["mean"]
        ok = mean >= bound if op == ">=" else mean <= bound
        print(f"| {key} | {op} {bound:g} | {mean:.3f} | {'yes' if ok else 'no'} |")
    print()
    print("η (mean ± 95% CI half-width, 100 episodes, seeds 0–99):\n")
    print("| policy | " + " | ".join(PAPER_SCENARIOS) + " |")
    print("|---|" + "---:|" * len(PAPER_SCENARIOS))
    for n in names:
        row = [ci(data[sc]["results"][n]["summary"], "eta") for sc in PAPER_SCENARIOS]
        print(f"| {n} | " + " | ".join(row) + " |")
    print()
    for sc in PAPER_SCENARIOS:
        print(f"#### {sc}\n")
        print(
            "| policy | η | delivered / spawned | W3 unserved | landed_all | obstacle coll. "
            "| drone coll. | invalid landings | battery left (mean) |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        for n in names:
            s = data[sc]["results"][n]["summary"]
            cells = [
                ci(s, "eta"),
                f"{s['delivered']['mean']:.2f} / {s['spawned']['mean']:.2f}",
                ci(s, "unserved_w3", 2),
                f"{s['landed_all']['mean']:.2f}",
                f"{s['obstacle_collisions']['mean']:.2f}",
                f"{s['drone_collisions']['mean']:.2f}",
                f"{s['invalid_landings']['mean']:.2f}",
                f"{(s['battery[0]']['mean'] + s['battery[1]']['mean']) / 2:.1f}",
            ]
            print(f"| {n} | " + " | ".join(cells) + " |")
        print()
    paired(data, learned, names)


if __name__ == "__main__":
    main()
