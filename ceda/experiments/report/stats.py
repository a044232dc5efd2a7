"""Section 9: Kruskal–Wallis by weight class and Mann–Whitney U on η."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ceda.config import PAPER_SCENARIOS
from ceda.experiments.report.common import (
    LAST_TRAINING,
    PAPER,
    Report,
    baseline_policies,
    fmt,
    md_table,
    write_csv,
)
from ceda.experiments.stats_tests import class_unserved_rates, holm, kruskal_test, mann_whitney


def section_stats(rep: Report) -> None:
    plan = rep.plan
    rep.md.append("## 9. Statistical tests\n")
    if not plan.selected("stats"):
        rep.md.append("Not run (`--only`).\n")
        return
    primary = plan.primary.label
    _kruskal_wallis(rep, primary)
    _mann_whitney(rep, primary)
    rep.md.append("Numbers: `stats_kruskal.csv`, `stats_mannwhitney.csv`.\n")


def _kruskal_wallis(rep: Report, primary: str) -> None:
    """Unserved rates by weight class: the primary policy per scenario, pooled, and the
    training run's last episodes."""
    kw_rows = []
    sources: list[tuple[str, list[dict[str, Any]]]] = [
        (f"{primary} on {s}", rep.records("baselines", s, primary)) for s in PAPER_SCENARIOS
    ]
    pooled = [r for s in PAPER_SCENARIOS for r in rep.records("baselines", s, primary)]
    sources.append((f"{primary}, six scenarios pooled", pooled))
    ep = rep.tables.get("training")
    if ep is not None:
        tail = min(LAST_TRAINING, int(ep["episode"].size))
        recs = [
            {k: float(ep[k][-tail:][i]) for k in ep if k.startswith(("delivered_w", "unserved_w"))}
            for i in range(tail)
        ]
        sources.append((f"training, last {tail} episodes", recs))
    for name, recs in sources:
        rates = class_unserved_rates(recs)
        all3 = kruskal_test({f"W{c}": rates[c] for c in (1, 2, 3)})
        w12 = kruskal_test({"W1": rates[1], "W2": rates[2]})
        kw_rows.append(
            [
                name,
                *(f"{np.mean(rates[c]):.3f}" if rates[c] else "n/a" for c in (1, 2, 3)),
                fmt(all3["H"]),
                fmt(all3["p"], 4),
                fmt(w12["H"]),
                fmt(w12["p"], 4),
                "; ".join(x for x in (all3["note"], w12["note"]) if x),
            ]
        )
    header = [
        "data",
        "rate W1",
        "rate W2",
        "rate W3",
        "H (3 classes)",
        "p (3 classes)",
        "H (W1 vs W2)",
        "p (W1 vs W2)",
        "note",
    ]
    rep.add(write_csv(rep.out / "stats_kruskal.csv", header, kw_rows))
    rep.md.append(
        "**Kruskal–Wallis on per-episode unserved rates by weight class** (rate = unserved / "
        "(delivered + unserved) of the class in that episode; episodes without a patient "
        "of a class leave that class out). The paper reports W1 vs W2 "
        f"{PAPER['kw_w1_w2']} (statistically equivalent starvation prevention).\n"
    )
    rep.md.append(md_table(header, kw_rows))


def _mann_whitney(rep: Report, primary: str) -> None:
    """The primary policy against every other on per-episode η, Holm over the family."""
    others = [p for p in baseline_policies(rep.plan) if p != primary]
    tests = []
    for s in PAPER_SCENARIOS:
        x = [r["eta"] for r in rep.records("baselines", s, primary)]
        for p in others:
            y = [r["eta"] for r in rep.records("baselines", s, p)]
            if x and y:
                tests.append((s, p, mann_whitney(x, y)))
    adjusted = holm([t["p"] for _, _, t in tests])
    mw_rows = [
        [
            s,
            primary,
            p,
            fmt(t["median_x"]),
            fmt(t["median_y"]),
            fmt(t["U"], 1),
            fmt(t["p"], 4),
            fmt(a, 4),
            ("yes" if a < 0.05 else "no") if math.isfinite(a) else "n/a",
            fmt(t["effect"], 2),
            t["note"],
        ]
        for (s, p, t), a in zip(tests, adjusted)
    ]
    header = [
        "scenario",
        "policy x",
        "policy y",
        "median η x",
        "median η y",
        "U",
        "p",
        "p (Holm)",
        "p_Holm < 0.05",
        "rank-biserial",
        "note",
    ]
    rep.add(write_csv(rep.out / "stats_mannwhitney.csv", header, mw_rows))
    family = sum(1 for a in adjusted if math.isfinite(a))
    rep.md.append(
        f"**Mann–Whitney U (two-sided) on per-episode η: {primary} against each other "
        f"policy**, Holm-corrected over the whole family of {family} testable comparisons "
        "(pairs whose values are all identical have no test and are not counted). "
        "Rank-biserial > 0: the first policy's η tends to be higher.\n"
    )
    rep.md.append(md_table(header, mw_rows))
