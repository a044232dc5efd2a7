"""write_report: every section in order, then episodes.csv and report.md."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ceda.config import write_text_atomic
from ceda.experiments.definitions import Job, Plan
from ceda.experiments.report.ablation import section_ablation
from ceda.experiments.report.baselines import section_baselines
from ceda.experiments.report.common import Report, flat_record, records_of, write_csv
from ceda.experiments.report.fleet import section_fleet
from ceda.experiments.report.hard import section_hard
from ceda.experiments.report.paper import section_paper
from ceda.experiments.report.run_info import section_setup
from ceda.experiments.report.stats import section_stats
from ceda.experiments.report.stress import section_stress
from ceda.experiments.report.training import section_training
from ceda.experiments.report.trajectory import section_trajectory
from ceda.experiments.report.triage import section_triage


def write_report(
    plan: Plan,
    results: Mapping[str, dict[str, Any]],
    traj: Job | None,
    log: Any,
    out: Path,
    backend: str = "",
    command: str = "",
) -> list[Path]:
    """Write every table, figure and ``report.md`` into ``out``; return the paths."""
    rep = Report(plan, Path(out), records_of(plan.jobs, results))
    section_setup(rep, log, backend, command)
    if plan.selected("curves"):
        section_training(rep)
    else:
        rep.md.append("## 1. Training curves\n\nNot run (`--only`).\n")
        rep.md.append("## 2. Efficiency and battery\n\nNot run (`--only`).\n")
    section_triage(rep)
    section_baselines(rep)
    section_stress(rep)
    section_ablation(rep)
    section_trajectory(rep, traj, results)
    section_fleet(rep)
    section_stats(rep)
    section_paper(rep)
    section_hard(rep)
    # every episode behind every table, one row each
    rows, cols = [], ["experiment", "scenario", "policy", "episode_seed"]
    for job in sorted(plan.jobs, key=lambda j: (j.group, j.seeds)):
        res = results.get(job.key)
        if not res or "records" not in res:
            continue
        for i, r in enumerate(res["records"]):
            flat = flat_record(r)
            for k in flat:
                if k not in cols:
                    cols.append(k)
            rows.append(
                {
                    "experiment": job.experiment,
                    "scenario": job.scenario,
                    "policy": job.policy.label,
                    "episode_seed": job.seeds[0] + i,
                    **flat,
                }
            )
    rep.add(write_csv(out / "episodes.csv", cols, [[r.get(c) for c in cols] for r in rows]))
    listing = sorted({p.name for p in rep.files})
    rep.md.append("## Files\n\n" + "\n".join(f"- [`{n}`]({n})" for n in listing) + "\n")
    write_text_atomic(out / "report.md", "\n".join(rep.md))
    rep.add(out / "report.md")
    return rep.files
