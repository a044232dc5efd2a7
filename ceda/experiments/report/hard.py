"""Section 11: the hard suite (beyond the paper; docs/benchmark.md): every policy on every
hard scenario, the best online policy and the oracle's margin over it."""

from __future__ import annotations

from ceda.config import HARD_SCENARIOS
from ceda.experiments.definitions import HARD_POLICIES, calibration
from ceda.experiments.report.common import (
    Report,
    cell,
    md_table,
    summary,
    summary_columns,
    summary_header,
    summary_row,
    write_csv,
)


def section_hard(rep: Report) -> None:
    plan = rep.plan
    rep.md.append("## 11. The hard suite (beyond the paper)\n")
    if not plan.selected("hard"):
        rep.md.append("Not run (`--only`).\n")
        return
    learned = [plan.learned.ref().label] if plan.learned else []
    policies = [
        p
        for p in [*learned, *HARD_POLICIES]
        if any(rep.records("hard", s, p) for s in HARD_SCENARIOS)
    ]
    table = {
        (s, p): summary(rep.records("hard", s, p))
        for s in HARD_SCENARIOS
        for p in policies
        if rep.records("hard", s, p)
    }
    cal = {
        s: calibration({p: {"episodes": rep.records("hard", s, p)} for p in HARD_POLICIES})
        for s in HARD_SCENARIOS
    }
    rep.tables["hard"] = {"summaries": table, "calibration": cal}
    keys = summary_columns(table.values())
    rep.add(
        write_csv(
            rep.out / "hard_suite.csv",
            ["scenario", "policy", "episodes", *summary_header(keys)],
            [
                [s, p, t.get("eta", {}).get("n"), *summary_row(t, keys)]
                for (s, p), t in table.items()
            ],
        )
    )
    rep.md.append(
        "Worlds the planners do not solve (`ceda.config.SUITES['hard']`): short timers, "
        "overload, clustered incidents, a wide map with short batteries, heavy command "
        f"loss. η (mean ± 95 % CI half-width), {rep.n} episodes per cell; the last rows "
        "are the best online policy (of naive_nnpw, smart_edf, smart_nnpw, slf, pds, vrp, "
        "pyvrp) and the oracle's margin over it on the same episodes (paired).\n"
    )
    rows = [
        [p, *(cell(table[(s, p)], "eta") if (s, p) in table else "–" for s in HARD_SCENARIOS)]
        for p in policies
    ]
    if all(cal[s] is not None for s in HARD_SCENARIOS):
        rows.append(["best online", *(cal[s]["best_online"] for s in HARD_SCENARIOS)])
        rows.append(["oracle − best online", *(_gap(cal[s]["gap"]) for s in HARD_SCENARIOS)])
    rep.md.append(md_table(["policy", *HARD_SCENARIOS], rows))
    rep.md.append("Numbers: `hard_suite.csv` (every metric), `episodes.csv` (every episode).\n")


def _gap(s: dict) -> str:
    return f"{s['mean']:.3f} ± {(s['ci95_high'] - s['ci95_low']) / 2:.3f}"
