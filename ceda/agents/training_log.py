"""What a training run writes down: the CSV files of its folder, TensorBoard, a progress bar.

``episodes.csv``: one row per finished episode (SPEC §5 metrics, reward components, loss,
ε, lr, throughput); ``eval.csv``: one row per greedy evaluation on validation seeds.
"""

from __future__ import annotations

import csv
import io
import math
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ceda.config import write_text_atomic
from ceda.env.metrics import METRIC_KEYS
from ceda.env.reward import REWARD_TERMS

EVAL_KEYS = ("eta", "delivered", "unserved_w3", "landed_all", "objective", "drone_collisions")


def episode_columns(n: int) -> list[str]:
    metrics: list[str] = []
    for k in METRIC_KEYS:
        metrics += [f"{k}_{i}" for i in range(n)] if k in ("landed", "battery") else [k]
    return [
        "episode",
        "seed",
        "env_steps",
        "updates",
        "epsilon",
        "lr",
        "loss",
        "q_mean",
        "reward",
        *(f"r_{t}" for t in REWARD_TERMS),
        *metrics,
        "env_steps_per_s",
        "updates_per_s",
        "wall_s",
    ]


def open_log(
    path: Path, cols: Sequence[str], resume_at: int | None, key: str | None = None
) -> tuple[Any, csv.DictWriter]:
    """Open a run's CSV log for appending rows, header first.

    On a resume (``resume_at`` given) only the rows the checkpoint covers are kept: the
    first ``resume_at`` rows, or with ``key`` the rows whose ``key`` column is at most
    ``resume_at``. The resumed run redoes the rest, so a row written after the checkpoint
    (a ``kill -9`` between the two) would otherwise appear twice. The kept rows are
    rewritten atomically: a kill during the rewrite leaves the old file whole.
    """
    kept: list[dict[str, str]] = []
    if resume_at is not None and path.exists():
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        if key is None:
            kept = rows[:resume_at]
        else:
            kept = [r for r in rows if r.get(key, "").isdigit() and int(r[key]) <= resume_at]
    text = io.StringIO()
    # a log written before a column was added keeps its rows, the new column empty
    writer = csv.DictWriter(text, fieldnames=list(cols), restval="", extrasaction="ignore")
    writer.writeheader()
    writer.writerows(kept)
    write_text_atomic(path, text.getvalue())
    fh = path.open("a", newline="")
    return fh, csv.DictWriter(fh, fieldnames=list(cols))


class TrainingLog:
    """CSV files (and TensorBoard when installed) of one run folder."""

    def __init__(self, out: Path, num_drones: int, resume_at: int | None) -> None:
        self.episode_cols = episode_columns(num_drones)
        self.eval_cols = [
            "episode",
            "env_steps",
            "updates",
            "train_wall_s",
            *(f"{k}_{s}" for k in EVAL_KEYS for s in ("mean", "ci95_low", "ci95_high")),
        ]
        # episode rows are in finish order, so the checkpoint's are the first
        # `episodes_done`; evaluation rows carry the count they were made at
        self.episodes = open_log(out / "episodes.csv", self.episode_cols, resume_at)
        self.evals = open_log(out / "eval.csv", self.eval_cols, resume_at, key="episode")
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"), purge_step=resume_at)
        except Exception:  # tensorboard is optional
            self.tb = None

    def episode(self, row: dict[str, Any]) -> None:
        fh, writer = self.episodes
        writer.writerow(row)
        fh.flush()
        if self.tb is not None:
            for k in ("reward", "eta", "delivered", "landed_all", "loss", "epsilon"):
                v = row.get(k)
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(f"train/{k}", v, row["episode"])

    def evaluation(self, row: dict[str, Any]) -> None:
        fh, writer = self.evals
        writer.writerow(row)
        fh.flush()
        if self.tb is not None:
            for k in EVAL_KEYS:
                v = row.get(f"{k}_mean")
                if isinstance(v, float) and math.isfinite(v):
                    self.tb.add_scalar(f"eval/{k}", v, row["episode"])

    def close(self) -> None:
        for fh, _ in (self.episodes, self.evals):
            fh.close()
        if self.tb is not None:
            self.tb.close()


def episode_row(
    episode: int,
    seed: int,
    env_steps: int,
    updates: int,
    eps: float,
    optimizer: torch.optim.Optimizer,
    losses: deque[float],
    qs: deque[float],
    reward: np.ndarray,
    terms: dict[str, np.ndarray],
    w: int,
    rec: dict[str, Any],
    sps: float,
    ups: float,
    wall: float,
) -> dict[str, Any]:
    row: dict[str, Any] = {
        "episode": episode,
        "seed": seed,
        "env_steps": env_steps,
        "updates": updates,
        "epsilon": eps,
        "lr": optimizer.param_groups[0]["lr"],
        "loss": float(np.mean(losses)) if losses else math.nan,
        "q_mean": float(np.mean(qs)) if qs else math.nan,
        "reward": float(reward.sum()),
        **{f"r_{t}": float(terms[t][w]) for t in REWARD_TERMS},
        "env_steps_per_s": sps,
        "updates_per_s": ups,
        "wall_s": wall,
    }
    losses.clear()
    qs.clear()
    for k, v in rec.items():
        if isinstance(v, list):
            row.update({f"{k}_{i}": x for i, x in enumerate(v)})
        else:
            row[k] = v
    return row


class Progress:
    """A rich progress bar with live means of the last 100 episodes (or nothing)."""

    def __init__(self, show: bool, total: int, done: int) -> None:
        self.bar = None
        if not show:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(
            TextColumn("train"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[stats]}"),
        )
        self.task = self.bar.add_task("train", total=total, completed=done, stats="")
        self.bar.start()

    def advance(self, recent: deque[dict[str, Any]]) -> None:
        if self.bar is None:
            return

        def mean(k: str) -> float:
            vals = [r[k] for r in recent if r.get(k) is not None]
            return float(np.mean(vals)) if vals else math.nan

        stats = (
            f"R {mean('reward'):8.1f}  η {mean('eta'):.2f}  delivered {mean('delivered'):.2f}"
            f"  landed {mean('landed_all'):.2f}  ε {recent[-1]['epsilon']:.3f}"
        )
        self.bar.update(self.task, advance=1, stats=stats)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
