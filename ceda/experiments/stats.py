"""Aggregation of per-episode records: means with 95 % Student-t confidence intervals."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats


def mean_ci(values: Sequence[float], level: float = 0.95) -> dict[str, float]:
    """Mean and two-sided ``level`` CI of the finite values (NaN entries are skipped)."""
    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": math.nan, "ci95_low": math.nan, "ci95_high": math.nan, "n": 0}
    mean = float(x.mean())
    if x.size == 1:
        return {"mean": mean, "ci95_low": mean, "ci95_high": mean, "n": 1}
    half = float(stats.t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return {"mean": mean, "ci95_low": mean - half, "ci95_high": mean + half, "n": int(x.size)}


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per-metric summary; list-valued metrics (per drone) also get ``name[i]`` entries."""
    if not records:
        return {}
    out: dict[str, dict[str, float]] = {}
    for key, first in records[0].items():
        if isinstance(first, list):
            for i in range(len(first)):
                out[f"{key}[{i}]"] = mean_ci([r[key][i] for r in records])
        else:
            out[key] = mean_ci([r[key] for r in records])
    return out
