"""Section 8: fleet scaling over N drones."""

from __future__ import annotations

from ceda.experiments import figures
from ceda.experiments.definitions import FLEET_POLICIES, FLEET_SCENARIOS, FLEET_SIZES, fleet_label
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


def section_fleet(rep: Report) -> None:
    plan = rep.plan
    rep.md.append("## 8. Fleet scaling\n")
    if not plan.selected("fleet"):
        rep.md.append("Not run (`--only`).\n")
        return
    pols = (["CEDA (centralized)"] if plan.fleet_learned else []) + list(FLEET_POLICIES)
    table = {}
    for n in FLEET_SIZES:
        for s in FLEET_SCENARIOS:
            for p in pols:
                recs = rep.records("fleet", fleet_label(s, n), p)
                if recs:
                    table[(s, p, n)] = summary(recs)
    rep.tables["fleet"] = table
    rep.md.append(
        f"N ∈ {{{', '.join(map(str, FLEET_SIZES))}}} drones (landing zones at the default "
        f"corners), {rep.n} episodes per point; CEDA for N = "
        f"{', '.join(map(str, sorted(plan.fleet_learned))) or 'none'}.\n"
    )
    rep.figure(
        "fleet_scaling",
        lambda st: figures.fleet_scaling(table, FLEET_SCENARIOS, pols, FLEET_SIZES, st),
        "fleet scaling",
    )
    keys = summary_columns(table.values())
    rep.add(
        write_csv(
            rep.out / "fleet.csv",
            ["scenario", "num_drones", "policy", "episodes", *summary_header(keys)],
            [
                [s, n, p, t.get("eta", {}).get("n"), *summary_row(t, keys)]
                for (s, p, n), t in table.items()
            ],
        )
    )
    rep.md.append(
        md_table(
            ["scenario", "N", "policy", "η", "delivered", "all landed", "W3 unserved", "steps"],
            [
                [
                    s,
                    n,
                    p,
                    cell(t, "eta"),
                    cell(t, "delivered", 2),
                    cell(t, "landed_all", 2),
                    cell(t, "unserved_w3", 2),
                    cell(t, "steps", 0),
                ]
                for (s, p, n), t in sorted(table.items(), key=lambda kv: (kv[0][0], kv[0][2]))
            ],
        )
    )
    rep.md.append("Numbers: `fleet.csv`.\n")
