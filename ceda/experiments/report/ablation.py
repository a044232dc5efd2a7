"""Section 6: the awareness ablation (one feature group zeroed)."""

from __future__ import annotations

from ceda.experiments import figures
from ceda.experiments.definitions import REFERENCE_SCENARIO
from ceda.experiments.report.common import (
    Report,
    cell,
    md_table,
    mean_of,
    summary,
    summary_columns,
    summary_header,
    summary_row,
    write_csv,
)


def section_ablation(rep: Report) -> None:
    plan = rep.plan
    rep.md.append("## 6. Awareness ablation\n")
    jobs = plan.jobs_of("ablation")
    if not jobs:
        rep.md.append(
            "Not run: "
            + ("`--only`." if not plan.selected("ablation") else "it needs a learned policy.")
            + "\n"
        )
        return
    learned = plan.learned
    assert learned is not None
    conds = {}
    for g in ("none", *learned.groups):
        label = learned.ref(ablate=[g]).label
        name = "full" if g == "none" else f"no {g}"
        conds[name] = summary(rep.records("ablation", REFERENCE_SCENARIO, label))
    rep.tables["ablation"] = conds
    rep.md.append(
        f"The same network on `{REFERENCE_SCENARIO}`, one feature group zeroed in every "
        f"drone's input at evaluation ({rep.n} episodes each; centralized execution). "
        + (
            "Groups (token features, docs/ceda-set.md): `network` = what partners report "
            "(their tokens, claims and the partner terms of patients and stages), `battery` = "
            "own and partners' battery, `triage` = patient weight and survival, `timers` = "
            "patient timer and slack. The token network has no `hazard` group: hazards reach "
            "it only through its hazard-aware step counts.\n"
            if learned.any_fleet
            else "Groups: `network` = low-signal window, `hazard` = wind window, `battery`, "
            "`triage` = patient weights, `timers` = patient timers.\n"
        )
    )
    rep.figure(
        "ablation",
        lambda st: figures.ablation_bars(conds, st, rep.n),
        "awareness ablation",
    )
    keys = summary_columns(conds.values())
    full_eta = mean_of(conds.get("full"), "eta")
    rep.add(
        write_csv(
            rep.out / "ablation.csv",
            ["condition", "episodes", "eta_change_vs_full", *summary_header(keys)],
            [
                [c, s.get("eta", {}).get("n"), mean_of(s, "eta") - full_eta, *summary_row(s, keys)]
                for c, s in conds.items()
            ],
        )
    )
    rep.md.append(
        md_table(
            ["condition", "η", "all landed", "delivered", "battery", "W3 unserved"],
            [
                [
                    c,
                    cell(s, "eta"),
                    cell(s, "landed_all", 2),
                    cell(s, "delivered", 2),
                    cell(s, "battery_mean", 1),
                    cell(s, "unserved_w3", 2),
                ]
                for c, s in conds.items()
            ],
        )
    )
    rep.md.append("Numbers: `ablation.csv`.\n")
