"""Section 5: the cross-layer stress grid (p_fail × application load)."""

from __future__ import annotations

from ceda.experiments import figures
from ceda.experiments.definitions import STRESS_LOADS, STRESS_P_FAIL, stress_label, stress_policies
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


def section_stress(rep: Report) -> None:
    plan = rep.plan
    rep.md.append("## 5. Cross-layer stress\n")
    if not plan.selected("stress"):
        rep.md.append("Not run (`--only`).\n")
        return
    pols = [r.label for r in stress_policies(plan.primary)]
    grids = {
        p: {
            (load, pf): summary(rep.records("stress", stress_label(load, pf), p))
            for _, load in STRESS_LOADS
            for pf in STRESS_P_FAIL
        }
        for p in pols
    }
    rep.tables["stress"] = grids
    rep.md.append(
        f"p_fail ∈ {{{', '.join(f'{p:.1f}' for p in STRESS_P_FAIL)}}} (columns) × application "
        "load (rows: light = sparse patients + slow decay, baseline, heavy = dense patients + "
        f"fast decay), {rep.n} episodes per cell; heatmaps for {', '.join(pols)}.\n"
    )
    rep.figure(
        "stress_heatmaps",
        lambda st: figures.stress_heatmaps(grids, STRESS_LOADS, STRESS_P_FAIL, st),
        "cross-layer stress heatmaps",
    )
    keys = summary_columns(s for g in grids.values() for s in g.values())
    rep.add(
        write_csv(
            rep.out / "stress.csv",
            ["policy", "load", "p_fail", "episodes", *summary_header(keys)],
            [
                [
                    p,
                    load,
                    pf,
                    grids[p][(load, pf)].get("eta", {}).get("n"),
                    *summary_row(grids[p][(load, pf)], keys),
                ]
                for p in pols
                for _, load in STRESS_LOADS
                for pf in STRESS_P_FAIL
            ],
        )
    )
    for p in pols:
        for key, title in (
            ("eta", "η"),
            ("landed_all", "landing rate"),
            ("unserved_w3", "W3 unserved"),
        ):
            rep.md.append(f"**{p}: {title}**\n")
            rep.md.append(
                md_table(
                    ["load \\ p_fail", *(f"{pf:.1f}" for pf in STRESS_P_FAIL)],
                    [
                        [name, *(cell(grids[p][(load, pf)], key, 2) for pf in STRESS_P_FAIL)]
                        for name, load in STRESS_LOADS
                    ],
                )
            )
    rep.md.append("Numbers: `stress.csv`.\n")
