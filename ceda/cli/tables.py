"""Terminal tables of episode metrics."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from rich.console import Console
from rich.table import Table

# the columns a comparison table shows first (SPEC §5 keys)
HEADLINE = (
    "eta",
    "delivered",
    "unserved",
    "unserved_w3",
    "high_acuity_rate",
    "landed_all",
    "obstacle_collisions",
    "drone_collisions",
    "steps",
)


def fmt(summary: Mapping[str, float]) -> str:
    mean, lo, hi = summary["mean"], summary["ci95_low"], summary["ci95_high"]
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.3f} ± {(hi - lo) / 2:.3f}"


def comparison_table(
    summaries: Mapping[str, Mapping[str, Mapping[str, float]]],
    metrics: Sequence[str] = HEADLINE,
    title: str = "",
) -> Table:
    """Rows are policies, columns metrics, cells ``mean ± 95 % CI half-width``."""
    table = Table(title=title)
    table.add_column("policy", style="bold")
    for m in metrics:
        table.add_column(m, justify="right")
    for name, summary in summaries.items():
        table.add_row(name, *(fmt(summary[m]) if m in summary else "n/a" for m in metrics))
    return table


def metric_table(summary: Mapping[str, Mapping[str, float]], title: str = "") -> Table:
    """One policy: a row per metric with mean and CI."""
    table = Table(title=title)
    for col in ("metric", "mean", "95% CI"):
        table.add_column(col, justify="right" if col != "metric" else "left")
    for key, s in summary.items():
        if math.isnan(s["mean"]):
            table.add_row(key, "n/a", "")
        else:
            table.add_row(key, f"{s['mean']:.3f}", f"[{s['ci95_low']:.3f}, {s['ci95_high']:.3f}]")
    return table


def print_table(table: Table) -> None:
    Console(width=200).print(table)
