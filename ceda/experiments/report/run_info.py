"""The report's head: the command, scale, seeds, policy, backend and jobs."""

from __future__ import annotations

import platform
import time
from typing import Any

from ceda.experiments.report.common import Report, md_table


def section_setup(rep: Report, log: Any, backend: str, command: str) -> None:
    plan, opts = rep.plan, rep.plan.options
    learned = plan.learned
    lp = "none" if learned is None else f"`{learned.spec}` (from {learned.source}"
    if learned is not None:
        lp += f", sha256 {learned.digest})" if learned.digest else ")"
    scale = (
        f"**quick run**: {rep.n} episodes per (experiment, scenario, policy) — wide "
        "confidence intervals, a smoke test of the pipeline, not a result"
        if opts.quick
        else f"{rep.n} episodes per (experiment, scenario, policy)"
    )
    rows = [
        ("command", f"`{command}`" if command else "(library call)"),
        ("scale", scale),
        (
            "episodes",
            f"seeds {opts.seed}..{opts.seed + rep.n - 1}: episode i uses seed "
            f"{opts.seed} + i for every policy",
        ),
        (
            "full episodes",
            "yes (scenario horizons)"
            if not opts.overrides
            else f"**no: `--set {' '.join(opts.overrides)}`**",
        ),
        ("learned policy", lp),
        ("training run", f"`{opts.run}`" if opts.run else "none"),
        ("backend", backend),
        (
            "jobs",
            f"{log.summary()} (cache {rep.out / 'jobs'})",
        ),
        ("wall time (jobs)", f"{log.wall_s:.1f} s; job time summed {log.job_wall_s:.1f} s"),
        ("written", time.strftime("%Y-%m-%d %H:%M:%S") + f" on {platform.node() or 'host'}"),
    ]
    rep.md.append("# CEDA reproduction report\n")
    rep.md.append(
        "The paper's evaluation (SPEC §7, paper §5) from one command. Every figure has a "
        "CSV beside it with the numbers it shows; means come with 95 % Student-t "
        "confidence intervals (± half-width).\n"
    )
    rep.md.append(md_table(["", ""], rows, "ll"))
    if plan.notes:
        rep.md.append("**Notes**\n\n" + "\n".join(f"- {n}" for n in plan.notes) + "\n")
    sections = [
        "1. Training curves",
        "2. Efficiency and battery",
        "3. Triage fairness",
        "4. Baseline comparison",
        "5. Cross-layer stress",
        "6. Awareness ablation",
        "7. Representative episode",
        "8. Fleet scaling",
        "9. Statistical tests",
        "10. The paper's numbers side by side",
    ]
    rep.md.append("Sections: " + "; ".join(sections) + ".\n")
