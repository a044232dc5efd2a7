"""Section 4: every policy on the six paper scenarios."""

from __future__ import annotations

from ceda.config import PAPER_SCENARIOS
from ceda.experiments import figures
from ceda.experiments.report.common import (
    HEADLINE,
    Report,
    baseline_policies,
    cell,
    fmt,
    md_table,
    mean_of,
    summary,
    summary_columns,
    summary_header,
    summary_row,
    write_csv,
)


def section_baselines(rep: Report) -> None:
    plan = rep.plan
    rep.md.append("## 4. Baseline comparison\n")
    if not plan.selected("baselines"):
        rep.md.append("Not run (`--only`).\n")
        return
    policies = baseline_policies(plan)
    table = {
        (s, p): summary(rep.records("baselines", s, p)) for s in PAPER_SCENARIOS for p in policies
    }
    rep.tables["baselines"] = table
    rep.figure(
        "baselines_comparison",
        lambda st: figures.baseline_bars(table, PAPER_SCENARIOS, policies, st, rep.n),
        "every policy on the six scenarios",
    )
    keys = summary_columns(table.values())
    rep.add(
        write_csv(
            rep.out / "baselines.csv",
            ["scenario", "policy", "episodes", *summary_header(keys)],
            [
                [s, p, table[(s, p)].get("eta", {}).get("n"), *summary_row(table[(s, p)], keys)]
                for s in PAPER_SCENARIOS
                for p in policies
            ],
        )
    )
    for key, title in HEADLINE[:4]:
        rep.md.append(f"**{title}** (mean ± 95 % CI half-width, {rep.n} episodes)\n")
        rep.md.append(
            md_table(
                ["policy", *PAPER_SCENARIOS],
                [[p, *(cell(table[(s, p)], key, 2) for s in PAPER_SCENARIOS)] for p in policies],
            )
        )
    rep.md.append("**collisions per episode (obstacle / drone) and invalid landings**\n")
    rep.md.append(
        md_table(
            ["policy", *PAPER_SCENARIOS],
            [
                [
                    p,
                    *(
                        " / ".join(
                            fmt(mean_of(table[(s, p)], k), 2)
                            for k in ("obstacle_collisions", "drone_collisions", "invalid_landings")
                        )
                        for s in PAPER_SCENARIOS
                    ),
                ]
                for p in policies
            ],
        )
    )
    rep.md.append("Numbers: `baselines.csv` (every metric), `episodes.csv` (every episode).\n")
