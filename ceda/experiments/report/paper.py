"""Section 10: the paper's numbers beside ours."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from ceda.config import PAPER_SCENARIOS
from ceda.experiments.definitions import STRESS_LOADS, STRESS_P_FAIL
from ceda.experiments.report.common import (
    PAPER,
    Report,
    Summary,
    fmt,
    md_table,
    mean_of,
    span,
    write_csv,
)


def _range_over(
    table: Mapping[tuple[str, str], Summary], pols: Sequence[str], key: str
) -> list[float]:
    return [mean_of(table.get((s, p)), key) for s in PAPER_SCENARIOS for p in pols]


def section_paper(rep: Report) -> None:
    plan = rep.plan
    rep.md.append("## 10. The paper's numbers side by side\n")
    rows: list[list[str]] = []
    learned = plan.learned.ref().label if plan.learned else None
    if b := rep.tables.get("baselines"):
        rows += _baseline_rows(b, learned)
    if g := rep.tables.get("stress"):
        rows += _stress_rows(g[plan.primary.label], plan.primary.label)
    if a := rep.tables.get("ablation"):
        rows += _ablation_rows(a, learned or "CEDA")
    if last := rep.tables.get("training_last"):
        rows += _training_rows(last, rep.tables["training_hist"])
    header = ["experiment", "quantity", "paper", "ours: policy", "ours"]
    rep.add(write_csv(rep.out / "paper_comparison.csv", header, rows))
    if not rows:
        rep.md.append("Nothing to compare: no experiment with a paper counterpart ran.\n")
        return
    rep.md.append(
        "Ranges are min–max over the scenarios (or grid cells) of the per-scenario means. "
        "The paper's numbers are quoted from SPEC §7 and the paper's §5 text; its CEDA was "
        "trained for 12 000 episodes on a GPU, so compare against a checkpoint of similar "
        "training.\n"
    )
    rep.md.append(md_table(header, rows, "lllll"))


# (quantity, PAPER key, metric) of the learned policy's baseline rows
_CEDA_ROWS = (
    ("CEDA η (six scenarios)", "ceda_eta", "eta"),
    ("CEDA delivered", "ceda_delivered", "delivered"),
    ("CEDA all landed", "ceda_landed", "landed_all"),
    ("CEDA W3 unserved", "ceda_w3", "unserved_w3"),
)
# (quantity, PAPER key, policies, metric) of the heuristics' baseline rows
_HEURISTIC_ROWS = (
    ("Smart EDF / NNPW η", "smart_eta", ("smart_edf", "smart_nnpw"), "eta"),
    ("Smart EDF / NNPW delivered", "smart_delivered", ("smart_edf", "smart_nnpw"), "delivered"),
    ("Smart EDF / NNPW W3 unserved", "smart_w3", ("smart_edf", "smart_nnpw"), "unserved_w3"),
    ("Naive NNPW η", "naive_eta", ("naive_nnpw",), "eta"),
    ("Naive NNPW delivered", "naive_delivered", ("naive_nnpw",), "delivered"),
    ("Naive NNPW W3 unserved", "naive_w3", ("naive_nnpw",), "unserved_w3"),
    ("Naive NNPW all landed", "naive_landed", ("naive_nnpw",), "landed_all"),
)


def _baseline_rows(b: Mapping[tuple[str, str], Summary], learned: str | None) -> list[list[str]]:
    """Ranges over the six scenarios of the learned policy's and the heuristics' means."""
    rows: list[list[str]] = []
    if learned:
        rows += [
            ["baselines", quantity, PAPER[key], learned, span(_range_over(b, [learned], metric))]
            for quantity, key, metric in _CEDA_ROWS
        ]
        collisions = [
            mean_of(b.get((s, learned)), "obstacle_collisions")
            + mean_of(b.get((s, learned)), "drone_collisions")
            for s in PAPER_SCENARIOS
        ]
        rows.append(
            [
                "baselines",
                "CEDA collisions (obstacle + drone)",
                PAPER["ceda_collisions"],
                learned,
                span(collisions),
            ]
        )
    rows += [
        ["baselines", quantity, PAPER[key], ", ".join(pols), span(_range_over(b, pols, metric))]
        for quantity, key, pols, metric in _HEURISTIC_ROWS
    ]
    return rows


def _stress_rows(grid: Mapping[tuple[str, float], Summary], p: str) -> list[list[str]]:
    """The primary policy's stress grid: row ranges, the p_fail effect, the heavy row."""

    def row_vals(loads: Sequence[str], key: str) -> list[float]:
        return [mean_of(grid.get((ld, pf)), key) for ld in loads for pf in STRESS_P_FAIL]

    effect = [
        max(row_vals([ld], "eta")) - min(row_vals([ld], "eta"))
        for _, ld in STRESS_LOADS
        if all(math.isfinite(v) for v in row_vals([ld], "eta"))
    ]
    heavy = STRESS_LOADS[-1][1]
    return [
        [
            "stress",
            "η, light and baseline rows",
            PAPER["stress_eta_light_base"],
            p,
            span(row_vals(["light_load", "baseline"], "eta")),
        ],
        [
            "stress",
            "η, heavy row",
            PAPER["stress_eta_heavy"],
            p,
            span(row_vals([heavy], "eta")),
        ],
        [
            "stress",
            "largest η change along a row (p_fail 0 → 0.6)",
            PAPER["stress_eta_pfail_effect"],
            p,
            span([max(effect)] if effect else []),
        ],
        [
            "stress",
            "landing rate, heavy row, p_fail 0.0 → 0.6",
            PAPER["stress_landed_heavy"],
            p,
            " → ".join(
                fmt(mean_of(grid.get((heavy, pf)), "landed_all"), 2)
                for pf in (STRESS_P_FAIL[0], STRESS_P_FAIL[-1])
            ),
        ],
        [
            "stress",
            "W3 unserved, light and baseline rows",
            PAPER["stress_w3_light_base"],
            p,
            span(row_vals(["light_load", "baseline"], "unserved_w3")),
        ],
        [
            "stress",
            "W3 unserved, heavy row",
            PAPER["stress_w3_heavy"],
            p,
            span(row_vals([heavy], "unserved_w3")),
        ],
    ]


def _ablation_rows(a: Mapping[str, Summary], lab: str) -> list[list[str]]:
    """The ablation conditions' means and the η change of the network and hazard ones."""
    full_eta = mean_of(a.get("full"), "eta")

    def rel(cond: str) -> str:
        v = mean_of(a.get(cond), "eta")
        if not (math.isfinite(v) and math.isfinite(full_eta) and full_eta > 0):
            return "n/a"
        return f"{100 * (v / full_eta - 1):+.0f} %"

    return [
        *(
            ["ablation", label, PAPER[key], lab, fmt(mean_of(a.get(variant), metric), 2)]
            for label, key, variant, metric in (
                ("full model: delivered", "abl_full_delivered", "full", "delivered"),
                ("full model: all landed", "abl_full_landed", "full", "landed_all"),
                ("no triage: delivered", "abl_triage_delivered", "no triage", "delivered"),
                ("no triage: W3 unserved", "abl_triage_w3", "no triage", "unserved_w3"),
                ("no timers: W3 unserved", "abl_timers_w3", "no timers", "unserved_w3"),
                ("no battery: all landed", "abl_battery_landed", "no battery", "landed_all"),
            )
        ),
        [
            "ablation",
            "no network / no hazard: η vs full",
            PAPER["abl_net_hazard_eta"],
            lab,
            f"{rel('no network')} / {rel('no hazard')}",
        ],
    ]


def _training_rows(last: Mapping[str, float], hist: Sequence[float]) -> list[list[str]]:
    """The training run's last episodes."""
    return [
        ["training", "η (last episodes)", PAPER["train_eta"], "run", fmt(last["eta"], 2)],
        ["training", "all landed", PAPER["train_landed"], "run", fmt(last["landed_all"], 2)],
        ["training", "steps", PAPER["train_steps"], "run", fmt(last["steps"], 0)],
        [
            "training",
            "delivered W1 / W2 / W3",
            PAPER["train_delivered_class"],
            "run",
            " / ".join(fmt(last[f"delivered_w{c}"], 2) for c in (1, 2, 3)),
        ],
        [
            "training",
            "unserved W1 / W2 / W3",
            PAPER["train_unserved_class"],
            "run",
            " / ".join(fmt(last[f"unserved_w{c}"], 2) for c in (1, 2, 3)),
        ],
        [
            "training",
            "episodes with 8 / 7 / 6 deliveries",
            PAPER["train_hist"],
            "run",
            " / ".join(f"{100 * hist[k]:.1f} %" for k in (8, 7, 6)),
        ],
    ]
