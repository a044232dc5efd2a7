"""Section 3: triage fairness by weight class."""

from __future__ import annotations

from ceda.experiments import figures
from ceda.experiments.definitions import REFERENCE_SCENARIO
from ceda.experiments.report.common import (
    LAST_TRAINING,
    Report,
    baseline_policies,
    cell,
    md_table,
    summary,
    summary_header,
    summary_row,
    write_csv,
)


def section_triage(rep: Report) -> None:
    plan = rep.plan
    rep.md.append("## 3. Triage fairness\n")
    policies = baseline_policies(plan)
    evaluation = {
        p: summary(rep.records("baselines", REFERENCE_SCENARIO, p))
        for p in policies
        if rep.records("baselines", REFERENCE_SCENARIO, p)
    }
    if not evaluation and "training" not in rep.tables:
        rep.md.append("Not drawn: neither the baseline experiment nor a training run ran.\n")
        return
    ep = rep.tables.get("training")
    rep.figure(
        "triage_fairness",
        lambda s: figures.triage_fairness(
            ep,
            evaluation,
            s,
            rep.tables.get("training_window", 1),
            LAST_TRAINING,
            REFERENCE_SCENARIO,
        ),
        "triage fairness by weight class",
    )
    rows = []
    for p, s in evaluation.items():
        rows.append(
            [p]
            + [cell(s, f"delivered_w{c}", 2) for c in (1, 2, 3)]
            + [cell(s, f"unserved_w{c}", 2) for c in (1, 2, 3)]
            + [cell(s, "jain_fairness", 3)]
        )
    if rows:
        rep.md.append(
            f"Per class on `{REFERENCE_SCENARIO}` ({rep.n} episodes; a patient's class is its "
            "weight at delivery, expiry or episode end, SPEC §5):\n"
        )
        rep.md.append(
            md_table(
                [
                    "policy",
                    "del. W1",
                    "del. W2",
                    "del. W3",
                    "uns. W1",
                    "uns. W2",
                    "uns. W3",
                    "Jain",
                ],
                rows,
            )
        )
    rep.md.append(
        "Numbers: `triage_classes.csv`"
        + (", `training_summary.csv`" if ep is not None else "")
        + ".\n"
    )
    keys = [f"{k}_w{c}" for k in ("delivered", "unserved") for c in (1, 2, 3)] + ["jain_fairness"]
    rep.add(
        write_csv(
            rep.out / "triage_classes.csv",
            ["scenario", "policy", "episodes", *summary_header(keys)],
            [
                [REFERENCE_SCENARIO, p, s["eta"]["n"], *summary_row(s, keys)]
                for p, s in evaluation.items()
            ],
        )
    )
