"""Job functions of ``ceda reproduce`` and multi-seed ``ceda train``.

Every job is one top-level function of plain data (a dict of config dicts, policy spec
strings and integers) returning plain data (JSON-safe dicts and lists), so the same job
runs unchanged in this process, in a ``ProcessPoolExecutor`` worker or as a Ray task, and
its result can be cached as JSON. Heavy imports happen inside the functions: a worker
that only trains never imports the replay code, and a spawned worker starts quickly.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Mapping
from typing import Any

# the kinds of job :func:`execute` dispatches on
KINDS = ("episodes", "trace", "train", "labels")


def plain(value: Any) -> Any:
    """A JSON-safe copy: NumPy scalars become Python numbers, NaN/inf become ``None``,
    tuples become lists (so a cached result reads back equal to a fresh one)."""
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        with contextlib.suppress(TypeError, ValueError):
            value = value.item()  # NumPy scalar or 0-d array
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def single_thread() -> None:
    """One intra-op thread per job: jobs already run one per core, and a single thread
    keeps the network's float reductions in one fixed order, so a job gives the same
    numbers in this process, in a pool worker and in a Ray worker."""
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def worker_init() -> None:
    """``ProcessPoolExecutor`` initializer: cap BLAS/OpenMP threads before NumPy loads
    (several single-threaded workers beat oversubscribed multi-threaded ones)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def episodes_job(spec: Mapping[str, Any]) -> dict[str, Any]:
    """Seeded episodes of one policy: ``spec`` holds ``env`` (an EnvConfig dict),
    ``policy`` (a registered name or checkpoint path), ``execution``, ``ablate``,
    ``episodes``, ``seed`` and ``num_envs``. Returns the SPEC §5 records in episode order."""
    from ceda.config import EnvConfig
    from ceda.experiments.evaluate import run_episodes
    from ceda.policies.resolve import resolve_policy

    single_thread()
    t0 = time.perf_counter()
    cfg = EnvConfig.from_dict(spec["env"])
    policy = resolve_policy(
        spec["policy"], cfg, spec.get("execution", "centralized"), tuple(spec.get("ablate", ()))
    )
    records = run_episodes(
        policy, cfg, int(spec["episodes"]), seed=int(spec["seed"]), num_envs=int(spec["num_envs"])
    )
    return {"records": plain(records), "wall_s": time.perf_counter() - t0}


def trace_job(spec: Mapping[str, Any]) -> dict[str, Any]:
    """One recorded episode (``ceda.replay.trace``) for the trajectory figure: ``env``,
    ``policy``, ``seed``, ``scenario``. Returns the trace as a dict."""
    from ceda.config import EnvConfig
    from ceda.replay.trace import record_episode

    single_thread()
    t0 = time.perf_counter()
    cfg = EnvConfig.from_dict(spec["env"])
    trace = record_episode(spec["policy"], cfg, int(spec["seed"]), scenario=spec.get("scenario"))
    return {"trace": plain(trace.to_dict()), "wall_s": time.perf_counter() - t0}


def train_job(spec: Mapping[str, Any]) -> dict[str, Any]:
    """One training run: ``config`` (a TrainConfig dict), ``out`` (the run folder) and
    ``resume``. Returns the run's final counters."""
    from ceda.agents.config import TrainConfig
    from ceda.agents.train import train

    cfg = TrainConfig.from_dict(dict(spec["config"]))
    result = train(cfg, spec["out"], resume=bool(spec.get("resume", False)), show_progress=False)
    return {"out": str(spec["out"]), "seed": cfg.seed, "counters": plain(vars(result.counters))}


def execute(spec: Mapping[str, Any]) -> dict[str, Any]:
    """Run the job ``spec`` describes (``spec["kind"]`` picks the function)."""
    kind = spec.get("kind")
    if kind == "episodes":
        return episodes_job(spec)
    if kind == "trace":
        return trace_job(spec)
    if kind == "train":
        return train_job(spec)
    if kind == "labels":  # ``ceda train-imitate``'s labelled episodes (NumPy results)
        from ceda.agents.labels import labels_job

        return labels_job(dict(spec))
    raise ValueError(f"job kind {kind!r} is unknown: choose one of {', '.join(KINDS)}")
