"""What every report section shares: the summaries, number formats, markdown and CSV tables,
the figure hook (:class:`Report`) and the paper's reported values.
"""

from __future__ import annotations

import csv
import io
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import write_text_atomic
from ceda.experiments.definitions import BASELINE_POLICIES, Job, Plan
from ceda.experiments.stats import summarize

Summary = dict[str, dict[str, float]]


LAST_TRAINING = 1000  # "the final 1,000 episodes" of the paper's training figures


# headline metrics of the markdown tables (every metric is in the CSVs)
HEADLINE = (
    ("eta", "η"),
    ("delivered", "delivered"),
    ("landed_all", "all landed"),
    ("unserved_w3", "W3 unserved"),
    ("obstacle_collisions", "obst. coll."),
    ("drone_collisions", "drone coll."),
    ("steps", "steps"),
)


# The paper's reported numbers (SPEC §7 and paper §5.2–§5.8), next to which ours stand.
PAPER: dict[str, str] = {
    "ceda_eta": "0.74–0.81 (0.82 in training)",
    "ceda_delivered": "6.27–6.59 of 8",
    "ceda_landed": "0.50–0.64",
    "ceda_w3": "1.11–1.56",
    "ceda_collisions": "near zero",
    "smart_eta": "0.47–0.57",
    "smart_delivered": "4.0–5.0",
    "smart_w3": "2.0–4.5",
    "naive_eta": "0.12–0.15",
    "naive_delivered": "1.3–1.6",
    "naive_w3": "6.3–6.6",
    "naive_landed": "near zero",
    "stress_eta_light_base": "0.70–0.73",
    "stress_eta_heavy": "0.26–0.33",
    "stress_eta_pfail_effect": "≤ 0.09",
    "stress_landed_heavy": "0.74 → 0.64",
    "stress_w3_light_base": "1.21–1.66",
    "stress_w3_heavy": "5.26–5.58",
    "abl_full_delivered": "6.6",
    "abl_full_landed": "0.63",
    "abl_triage_delivered": "4.2",
    "abl_triage_w3": "3.75",
    "abl_timers_w3": "≈ 3.1",
    "abl_battery_landed": "≈ 0.11",
    "abl_net_hazard_eta": "≈ −10 %",
    "train_eta": "0.80–0.85",
    "train_landed": "> 0.90",
    "train_steps": "450–500",
    "train_battery": "52–58",
    "train_delivered_class": "2.61 / 1.10 / 3.31",
    "train_unserved_class": "0.00 / 0.02 / 0.96",
    "train_hist": "51.3 % / 20.9 % / 14.1 %",
    "kw_w1_w2": "p > 0.05",
}


def with_derived(records: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Records plus ``battery_mean`` (mean over drones; the ablation's battery panel)."""
    out = []
    for r in records:
        r = dict(r)
        b = [v for v in r.get("battery", []) if v is not None]
        r["battery_mean"] = float(np.mean(b)) if b else math.nan
        out.append(r)
    return out


def summary(records: Sequence[Mapping[str, Any]]) -> Summary:
    return summarize(with_derived(records)) if records else {}


def fmt(v: float | None, digits: int = 3) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:.{digits}f}"


def cell(s: Mapping[str, Mapping[str, float]], key: str, digits: int = 3) -> str:
    m = s.get(key)
    if not m or m.get("mean") is None or not math.isfinite(m["mean"]):
        return "n/a"
    half = max(m["mean"] - m["ci95_low"], m["ci95_high"] - m["mean"])
    return f"{m['mean']:.{digits}f} ± {half:.{digits}f}"


def mean_of(s: Mapping[str, Mapping[str, float]] | None, key: str) -> float:
    if not s or key not in s or s[key].get("mean") is None:
        return math.nan
    return float(s[key]["mean"])


def span(values: Iterable[float], digits: int = 2) -> str:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "n/a"
    lo, hi = min(v), max(v)
    return (
        f"{lo:.{digits}f}" if abs(hi - lo) < 10 ** (-digits) else f"{lo:.{digits}f}–{hi:.{digits}f}"
    )


def md_table(header: Sequence[str], rows: Iterable[Sequence[Any]], align: str = "") -> str:
    rows = [[str(c) for c in r] for r in rows]
    marks = [":---" if i == 0 else "---:" for i in range(len(header))]
    if align:
        marks = [{"l": ":---", "r": "---:", "c": ":---:"}[a] for a in align]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(marks) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(
            ["" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v for v in r]
        )
    write_text_atomic(path, buf.getvalue())
    return path


def summary_columns(summaries: Iterable[Summary]) -> list[str]:
    keys: list[str] = []
    for s in summaries:
        for k in s:
            if k not in keys:
                keys.append(k)
    return keys


def summary_row(s: Summary, keys: Sequence[str]) -> list[Any]:
    row: list[Any] = []
    for k in keys:
        m = s.get(k, {})
        row += [m.get("mean"), m.get("ci95_low"), m.get("ci95_high")]
    return row


def summary_header(keys: Sequence[str]) -> list[str]:
    out = []
    for k in keys:
        out += [k, f"{k}_ci95_low", f"{k}_ci95_high"]
    return out


def flat_record(r: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in r.items():
        if isinstance(v, list):
            for i, x in enumerate(v):
                out[f"{k}_{i}"] = x
        else:
            out[k] = v
    return out


@dataclass
class Report:
    plan: Plan
    out: Path
    groups: dict[tuple[str, str, str], list[dict[str, Any]]]
    files: list[Path] = field(default_factory=list)
    md: list[str] = field(default_factory=list)
    tables: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.plan.options.episodes_per_job

    def records(self, experiment: str, scenario: str, policy: str) -> list[dict[str, Any]]:
        return self.groups.get((experiment, scenario, policy), [])

    def add(self, paths: Path | Sequence[Path]) -> None:
        self.files += [paths] if isinstance(paths, Path) else list(paths)

    def figure(self, stem: str, make: Callable[[Path], list[Path]], alt: str) -> None:
        self.add(make(self.out / stem))
        self.md.append(f"![{alt}]({stem}.png)\n\n([SVG]({stem}.svg))\n")


def records_of(plan_jobs: Sequence[Job], results: Mapping[str, dict[str, Any]]) -> dict:
    """Per (experiment, scenario, policy label): the records of its chunks in seed order."""
    out: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for job in sorted(plan_jobs, key=lambda j: (j.group, j.seeds)):
        res = results.get(job.key)
        if res is not None and "records" in res:
            out[job.group].extend(res["records"])
    return dict(out)


def baseline_policies(plan: Plan) -> list[str]:
    labels = [plan.learned.ref(m).label for m in plan.learned.modes] if plan.learned else []
    return labels + list(BASELINE_POLICIES)
