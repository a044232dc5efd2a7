"""Sections 1 and 2: training curves, efficiency and battery (from a run's episodes.csv)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ceda.experiments import figures
from ceda.experiments.definitions import REFERENCE_SCENARIO
from ceda.experiments.report.common import LAST_TRAINING, PAPER, Report, fmt, md_table, write_csv


def section_training(rep: Report) -> None:
    opts = rep.plan.options
    rep.md.append("## 1. Training curves\n")
    if opts.run is None:
        rep.md.append("Not drawn: no `--run RUN_DIR` was given.\n")
        rep.md.append("## 2. Efficiency and battery\n\nNot drawn: no `--run RUN_DIR`.\n")
        return
    from ceda.experiments.curves import read_csv

    ep = read_csv(opts.run / "episodes.csv")
    n = int(ep["episode"].size)
    window = 100 if n >= 2000 else max(1, n // 20)
    rep.tables["training"] = ep
    rep.tables["training_window"] = window
    low = _low_battery(opts)
    rep.md.append(
        f"From `{opts.run}/episodes.csv` ({n} finished episodes; lines are "
        f"{window}-episode trailing means over the faint per-episode values; the paper "
        "uses 100).\n"
    )
    rep.figure(
        "training_curves",
        lambda s: figures.training_curves(ep, s, window),
        "training curves: reward, landing rates, patients",
    )
    tail = min(LAST_TRAINING, n)
    last = {k: v[-tail:] for k, v in ep.items()}

    def m(key: str) -> float:
        v = last.get(key)
        return float(np.nanmean(v)) if v is not None and np.isfinite(v).any() else math.nan

    delivered = last["delivered"][np.isfinite(last["delivered"])].astype(int)
    hist = np.bincount(delivered, minlength=9) / max(1, delivered.size)
    rows = [
        ("reward", m("reward")),
        ("eta", m("eta")),
        ("delivered", m("delivered")),
        ("unserved", m("unserved")),
        ("spawned", m("spawned")),
        ("landed_all", m("landed_all")),
        ("steps", m("steps")),
        *[(f"battery_{i}", m(f"battery_{i}")) for i in range(8) if f"battery_{i}" in last],
        *[(f"delivered_w{c}", m(f"delivered_w{c}")) for c in (1, 2, 3)],
        *[(f"unserved_w{c}", m(f"unserved_w{c}")) for c in (1, 2, 3)],
    ]
    rep.add(write_csv(rep.out / "training_summary.csv", ["metric", f"mean_last_{tail}"], rows))
    rep.add(
        write_csv(
            rep.out / "delivery_histogram.csv",
            ["delivered", "share"],
            [(k, float(h)) for k, h in enumerate(hist)],
        )
    )
    rep.tables["training_last"] = dict(rows)
    rep.tables["training_hist"] = hist
    rep.md.append(
        md_table(
            [f"last {tail} training episodes", "ours", "paper (last 1 000 of 12 000)"],
            [
                ("η", fmt(m("eta")), PAPER["train_eta"]),
                ("all drones landed", fmt(m("landed_all")), PAPER["train_landed"]),
                ("steps", fmt(m("steps"), 1), PAPER["train_steps"]),
                (
                    "battery at the end (per drone)",
                    " / ".join(
                        fmt(m(f"battery_{i}"), 1) for i in range(8) if f"battery_{i}" in last
                    ),
                    PAPER["train_battery"],
                ),
                (
                    "delivered W1 / W2 / W3",
                    " / ".join(fmt(m(f"delivered_w{c}"), 2) for c in (1, 2, 3)),
                    PAPER["train_delivered_class"],
                ),
                (
                    "unserved W1 / W2 / W3",
                    " / ".join(fmt(m(f"unserved_w{c}"), 2) for c in (1, 2, 3)),
                    PAPER["train_unserved_class"],
                ),
                (
                    "episodes with 8 / 7 / 6 deliveries",
                    " / ".join(f"{100 * hist[k]:.1f} %" for k in (8, 7, 6)),
                    PAPER["train_hist"],
                ),
            ],
            "lrr",
        )
    )
    rep.md.append("## 2. Efficiency and battery\n")
    rep.figure(
        "efficiency_battery",
        lambda s: figures.efficiency_battery(ep, s, window, low, LAST_TRAINING),
        "steps, battery, delivery distribution",
    )
    rep.md.append(
        "Numbers: `training_summary.csv`, `delivery_histogram.csv` (the run's own "
        "`episodes.csv` has every episode).\n"
    )


def _low_battery(opts: Any) -> float:
    from ceda.experiments.definitions import scenario_config

    return scenario_config(REFERENCE_SCENARIO, opts.overrides).low_battery
