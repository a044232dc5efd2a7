"""A BenchMARL callback that counts world steps, logs the learning curve and ends a run at
a world-step budget (a module of its own: BenchMARL pickles its callbacks)."""

from __future__ import annotations

import math
import time

import numpy as np
from benchmarl.experiment.callback import Callback


class BudgetReached(Exception):
    """Raised after the training step that brought the run to its budget."""


class WorldStepBudget(Callback):
    def __init__(self, budget: int) -> None:
        super().__init__()
        self.budget, self.world_steps, self.seen = budget, 0, 0
        self.curve: list[dict[str, float]] = []
        self.t0 = time.perf_counter()

    def on_batch_collected(self, batch) -> None:
        self.world_steps += int(batch.get(("next", "world_steps")).sum())
        recs = list(self.experiment.collector.env.base_env.episode_records().values())
        new, self.seen = recs[self.seen :], len(recs)
        self.curve.append(
            {
                "frames": int(self.experiment.total_frames),
                "world_steps": self.world_steps,
                "episodes": len(recs),
                # the training episodes that ended in this batch (exploring actions)
                "train_eta": float(np.mean([r["eta"] for r in new])) if new else math.nan,
                "mean_return": float(self.experiment.mean_return),
                "wall_s": round(time.perf_counter() - self.t0, 1),
            }
        )

    def on_train_end(self, training_td, group: str) -> None:
        if self.world_steps >= self.budget:
            raise BudgetReached
