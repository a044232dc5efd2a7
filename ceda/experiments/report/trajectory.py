"""Section 7: the representative episode (figure, positions, events)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ceda.experiments import figures
from ceda.experiments.definitions import REFERENCE_SCENARIO, Job
from ceda.experiments.report.common import Report, fmt, md_table, write_csv


def section_trajectory(rep: Report, traj: Job | None, results: Mapping[str, Any]) -> None:
    rep.md.append("## 7. Representative episode\n")
    if traj is None or traj.key not in results:
        rep.md.append("Not drawn (`--only`).\n")
        return
    trace = results[traj.key]["trace"]
    rule = traj.spec.get("rule", "")
    caption = (
        f"{traj.policy.label} on {REFERENCE_SCENARIO}, seed {trace['seed']}: {rule}. Paths darken "
        "with time (square: start, diamond: end); shading: accumulated wind (orange) and "
        "low-signal (purple) coverage; stars: deliveries; circles: patients by class "
        "(hollow: unserved)."
    )
    rep.figure(
        "trajectory",
        lambda st: figures.trajectory(trace, st, caption, traj.policy.label),
        "trajectory",
    )
    rep.md.append(caption + "\n")
    m = trace["metrics"]
    rep.md.append(
        md_table(
            ["delivered", "η", "all landed", "steps", "battery", "W3 unserved", "collisions"],
            [
                [
                    f"{m['delivered']} / {len(trace['roster']['triage'])}",
                    fmt(m["eta"]),
                    "yes" if m["landed_all"] else "no",
                    m["steps"],
                    " / ".join(fmt(b, 1) for b in m["battery"]),
                    m["unserved_w3"],
                    m["obstacle_collisions"] + m["drone_collisions"],
                ]
            ],
        )
    )
    rows = []
    for f in trace["frames"]:
        for d, (x, y) in enumerate(f["pos"]):
            rows.append([f["t"], d, x, y, f["battery"][d], int(f["landed"][d])])
    rep.add(
        write_csv(rep.out / "trajectory.csv", ["t", "drone", "x", "y", "battery", "landed"], rows)
    )
    events = []
    for f in trace["frames"]:
        for j, d in f["delivered"]:
            events.append([f["t"], "delivered", j, d, *trace["roster"]["cell"][j], f["weight"][j]])
        for j in f["expired"]:
            events.append([f["t"], "expired", j, "", *trace["roster"]["cell"][j], f["weight"][j]])
        for j in f["spawned"]:
            events.append([f["t"], "spawned", j, "", *trace["roster"]["cell"][j], f["weight"][j]])
    rep.add(
        write_csv(
            rep.out / "trajectory_events.csv",
            ["t", "event", "patient", "drone", "x", "y", "weight"],
            events,
        )
    )
    rep.md.append("Numbers: `trajectory.csv` (positions per step), `trajectory_events.csv`.\n")
