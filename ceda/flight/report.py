"""Flying conditions × episodes, aggregating them, and the JSON and figures of `ceda fly`."""

from __future__ import annotations

import asyncio
import io
import json
import math
import platform
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import EnvConfig, write_bytes_atomic, write_text_atomic
from ceda.flight.backends import FlightBackend
from ceda.flight.conditions import Condition
from ceda.flight.coordinator import Coordinator, EpisodeLog, FlightConfig
from ceda.policies.base import Policy

# per-condition metrics: (key in the episode summary, how episodes combine)
HEADLINE = (
    "delivery_rate",
    "eta",
    "high_acuity_rate",
    "collisions",
    "tracking_mean_m",
    "tracking_max_m",
)
_AGGREGATED = (
    *HEADLINE,
    "delivered",
    "unserved",
    "unserved_w3",
    "landed_all",  # the world's: every drone did LAND on its own zone (SPEC §5)
    "vehicles_landed",  # the vehicles': share physically on the ground and disarmed
    "invalid_landings",
    "obstacle_collisions",
    "drone_collisions",
    "steps",
    "ticks",
    "min_separation_m",
    "overruns",
    "wait_ticks",
    "held",  # share of the ticks the world was held (pacing)
    "tracking_max_after_start_m",  # the largest error once 20 world steps were executed
    "flight_s",
    "wall_s",
)


async def fly_conditions(
    backend: FlightBackend,
    policy: Policy,
    env_config: EnvConfig,
    conditions: Sequence[Condition],
    flight: FlightConfig,
    episodes: int,
    seed: int = 0,
    on_episode: Callable[[Condition, int, EpisodeLog], None] | None = None,
    results: dict[str, list[EpisodeLog]] | None = None,
    stop: Callable[[], bool] | None = None,
) -> dict[str, list[EpisodeLog]]:
    """Fly ``episodes`` episodes (seeds ``seed + i``) of every condition (``stop``: see
    :class:`~ceda.flight.coordinator.Coordinator`).

    The backend is connected once and closed at the end. An aborted episode (a failsafe)
    ends the run: the vehicles were commanded down wherever they were. ``results`` (filled
    as the run goes, the interrupted episode included) lets a caller report what an
    interrupted run had done.
    """
    results = {} if results is None else results
    try:
        await backend.connect()  # inside: a half-made connection is closed too
        for cond in conditions:
            coord = Coordinator(backend, policy, env_config, cond, flight, stop=stop)
            logs: list[EpisodeLog] = []
            results[cond.name] = logs
            for i in range(episodes):
                try:
                    log = await coord.run_episode(seed + i)
                except (asyncio.CancelledError, KeyboardInterrupt):
                    if coord.log is not None:
                        logs.append(coord.log)  # interrupted: the landing is logged in it
                    raise
                logs.append(log)
                if on_episode is not None:
                    on_episode(cond, i, log)
                if log.aborted is not None:
                    return results
    finally:
        await backend.close()
    return results


# ---------------------------------------------------------------------- aggregation


def _stats(values: Sequence[Any], how: str = "mean") -> dict[str, Any]:
    x = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not x:
        return {"mean": None, "min": None, "max": None, "n": 0}
    out = {"mean": float(np.mean(x)), "min": float(min(x)), "max": float(max(x)), "n": len(x)}
    if how == "max":
        out["value"] = out["max"]
    elif how == "min":
        out["value"] = out["min"]
    else:
        out["value"] = out["mean"]
    return out


def condition_summary(logs: Sequence[EpisodeLog]) -> dict[str, Any]:
    """Mean over episodes of each metric, with the full range (min, max) over episodes.

    ``tracking_mean_m`` averages the per-episode means (every episode counts the same, as
    in paper §6); ``tracking_max_m`` is reported with ``value`` = the largest error of any
    episode; ``min_separation_m`` with ``value`` = the closest approach of any episode.
    """
    eps = [log.summary() for log in logs]
    out: dict[str, Any] = {"episodes": len(eps)}
    for key in _AGGREGATED:
        how = (
            "max"
            if key in ("tracking_max_m", "tracking_max_after_start_m")
            else "min"
            if key == "min_separation_m"
            else "mean"
        )
        out[key] = _stats([e.get(key) for e in eps], how)
    pooled = np.concatenate([log.error_array().ravel() for log in logs]) if logs else np.zeros(0)
    pooled = pooled[np.isfinite(pooled)]
    out["tracking_pooled_mean_m"] = float(pooled.mean()) if pooled.size else None
    out["aborted"] = [e["aborted"] for e in eps if e["aborted"]]
    return out


def tracking_curve(logs: Sequence[EpisodeLog]) -> dict[str, list[float | None]]:
    """Per tick: mean over episodes of the episode's mean error over its tracked drones,
    and the range (min, max) over episodes; episodes that already ended are left out."""
    per_ep = []
    for log in logs:
        e = log.error_array()
        with np.errstate(all="ignore"):
            tracked = np.isfinite(e)
            counts = tracked.sum(axis=1)
            sums = np.where(tracked, e, 0.0).sum(axis=1)
            per_ep.append(np.where(counts > 0, sums / np.maximum(counts, 1), np.nan))
    if not per_ep:
        return {"mean": [], "low": [], "high": [], "episodes": []}
    t = max(len(p) for p in per_ep)
    grid = np.full((len(per_ep), t), np.nan)
    for k, p in enumerate(per_ep):
        grid[k, : len(p)] = p

    def col(fn: Callable[..., np.ndarray]) -> list[float | None]:
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN ticks stay NaN
                v = fn(grid, axis=0)
        return [None if not np.isfinite(x) else round(float(x), 3) for x in v]

    return {
        "mean": col(np.nanmean),
        "low": col(np.nanmin),
        "high": col(np.nanmax),
        "episodes": [int(np.isfinite(grid[:, i]).sum()) for i in range(t)],
    }


def _clean(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return _clean(value.item())
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _versions() -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {"python": platform.python_version()}
    for pkg in ("ceda", "numpy", "mavsdk", "pymavlink"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def results_payload(
    results: Mapping[str, Sequence[EpisodeLog]],
    conditions: Sequence[Condition],
    meta: Mapping[str, Any],
    env_config: EnvConfig,
    flight: FlightConfig,
) -> dict[str, Any]:
    by_name = {c.name: c for c in conditions}
    payload: dict[str, Any] = {
        **meta,
        "flight": asdict(flight),
        "env": env_config.to_dict(),
        "versions": _versions(),
        "conditions": {},
    }
    for name, logs in results.items():
        cond = by_name[name]
        payload["conditions"][name] = {
            "overrides": dict(cond.overrides),
            "delay": cond.delay,
            "summary": condition_summary(logs),
            "episodes": [log.summary() for log in logs],
            "events": [log.events for log in logs],
            "tracking_curve": tracking_curve(logs),
        }
    return _clean(payload)


_NUMBER_LIST = re.compile(r"\[\s*((?:-?[0-9.eE+-]+|null)(?:,\s*(?:-?[0-9.eE+-]+|null))*)\s*\]")


def write_json(path: Path, payload: Mapping[str, Any]) -> Path:
    text = json.dumps(payload, indent=1, allow_nan=False)
    # lists of numbers on one line each: the per-tick curves stay readable and small
    text = _NUMBER_LIST.sub(lambda m: "[" + ", ".join(re.split(r",\s*", m.group(1))) + "]", text)
    write_text_atomic(path, text)
    return path


def write_trajectories(path: Path, results: Mapping[str, Sequence[EpisodeLog]]) -> Path:
    arrays: dict[str, np.ndarray] = {}
    for name, logs in results.items():
        for k, log in enumerate(logs):
            for key, arr in log.arrays().items():
                arrays[f"{name}/{k}/{key}"] = arr
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    write_bytes_atomic(path, buf.getvalue())
    return path


def _save_figure(fig: Any, path: Path) -> None:
    """PNG written atomically: an interrupted run never leaves a torn figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    write_bytes_atomic(path, buf.getvalue())


def tracking_bounds(
    results: Mapping[str, Sequence[EpisodeLog]], env_config: EnvConfig, flight: FlightConfig
) -> dict[str, dict[str, Any]]:
    """Per condition: the lower bound on the mean tracking error for the cells each
    episode flew (:mod:`ceda.flight.bound`), averaged over episodes like the tracking."""
    from ceda.flight.bound import episode_bound

    grid = flight.grid
    out = {}
    for name, logs in results.items():
        duals, primals = [], []
        for log in logs:
            a = log.arrays()
            if not len(a["intended"]):
                continue
            start = grid.cell_to_ne(np.asarray(env_config.starts))
            b = episode_bound(start, a["intended"], np.isfinite(a["error"]), flight.tick_s)
            duals.append(b.mean_dual)
            primals.append(b.mean_primal)
        out[name] = {
            "mean_dual_m": float(np.mean(duals)) if duals else None,
            "mean_primal_m": float(np.mean(primals)) if primals else None,
            "episodes": len(duals),
        }
    return out


# ---------------------------------------------------------------------- figures

_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _panels(n: int) -> tuple[int, int]:
    return (1, n) if n <= 2 else (2, math.ceil(n / 2))


def plot_trajectories(
    results: Mapping[str, Sequence[EpisodeLog]],
    env_config: EnvConfig,
    flight: FlightConfig,
    path: Path,
    obstacles: np.ndarray | None = None,
) -> Path:
    """Actual (solid) vs intended (dashed) paths of every drone, first episode of each
    condition, in grid-frame metres (east right, north up)."""
    plt = _plt()
    names = [n for n, logs in results.items() if logs]
    rows, cols = _panels(max(1, len(names)))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 5.0 * rows), squeeze=False)
    grid = flight.grid
    w, h = env_config.width, env_config.height
    s = grid.cell_size_m
    for ax, name in zip(axes.flat, names):
        log = results[name][0]
        a = log.arrays()
        if obstacles is not None:
            ys, xs = np.nonzero(obstacles)
            ne = grid.cell_to_ne(np.stack([xs, ys], -1))
            ax.scatter(ne[:, 1], ne[:, 0], s=6, marker="s", color="0.75", lw=0, label="obstacle")
        for i in range(log.num_drones):
            c = _COLOURS[i % len(_COLOURS)]
            intended = a["intended"][:, i]
            actual = a["actual"][:, i]
            ax.plot(intended[:, 1], intended[:, 0], "--", color=c, lw=1.0, alpha=0.8)
            ax.plot(actual[:, 1], actual[:, 0], "-", color=c, lw=1.2, label=f"drone {i}")
            zone = grid.cell_to_ne(np.asarray(env_config.zones[i]))
            ax.plot(zone[1], zone[0], marker="s", ms=8, mfc="none", mec=c, mew=1.5)
        summ = log.summary()
        tm, tx = summ["tracking_mean_m"], summ["tracking_max_m"]
        err = f"tracking {tm:.2f} / {tx:.2f} m" if tm is not None else "no tracking"
        ax.set_title(f"{name} (seed {log.seed}): {err}", fontsize=10)
        ax.set_xlim(grid.origin_east_m - s, grid.origin_east_m + w * s)
        ax.set_ylim(grid.origin_north_m - s, grid.origin_north_m + h * s)
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.legend(loc="upper left", fontsize=8)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    # two short lines: a one-panel figure is only ~5 in wide (the title was cut there)
    fig.suptitle("Actual (solid) vs intended (dashed) paths\nsquares: landing zones", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    _save_figure(fig, path)
    plt.close(fig)
    return path


def plot_tracking(
    results: Mapping[str, Sequence[EpisodeLog]], flight: FlightConfig, path: Path
) -> Path:
    """Tracking error over the episode: mean over episodes and the range as a band."""
    plt = _plt()
    names = [n for n, logs in results.items() if logs]
    rows, cols = _panels(max(1, len(names)))
    fig, axes = plt.subplots(
        rows, cols, figsize=(5.2 * cols, 3.4 * rows), squeeze=False, sharey=True
    )
    for ax, name in zip(axes.flat, names):
        curve = tracking_curve(results[name])
        t = np.arange(1, len(curve["mean"]) + 1)
        mean = np.array([np.nan if v is None else v for v in curve["mean"]], dtype=float)
        lo = np.array([np.nan if v is None else v for v in curve["low"]], dtype=float)
        hi = np.array([np.nan if v is None else v for v in curve["high"]], dtype=float)
        ax.fill_between(t, lo, hi, color="tab:blue", alpha=0.25, lw=0, label="range")
        ax.plot(t, mean, color="navy", lw=1.0, label="mean")
        ax.set_title(f"{name} ({len(results[name])} episodes)", fontsize=10)
        ax.set_xlabel(f"tick ({flight.tick_hz:g} Hz)")
        ax.set_ylabel("tracking error (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    _save_figure(fig, path)
    plt.close(fig)
    return path


def plot_conditions(results: Mapping[str, Sequence[EpisodeLog]], path: Path) -> Path:
    """Paper §6 bar chart: delivery rate, η and high-acuity rate per condition, averaged
    over episodes, error bars the full range over episodes."""
    plt = _plt()
    names = [n for n, logs in results.items() if logs]
    metrics = (
        ("delivery_rate", "delivery rate"),
        ("eta", "η"),
        ("high_acuity_rate", "high acuity"),
    )
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(names) + 2), 3.6))
    width = 0.8 / len(metrics)
    x = np.arange(len(names))
    for k, (key, label) in enumerate(metrics):
        means, lows, highs = [], [], []
        for name in names:
            st = condition_summary(results[name])[key]
            m = np.nan if st["mean"] is None else st["mean"]
            means.append(m)
            lows.append(0.0 if st["min"] is None else m - st["min"])
            highs.append(0.0 if st["max"] is None else st["max"] - m)
        ax.bar(
            x + (k - 1) * width,
            means,
            width,
            yerr=[lows, highs],
            capsize=3,
            label=label,
            color=_COLOURS[k + 2],
        )
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("rate")
    n_ep = max((len(results[n]) for n in names), default=0)
    ax.set_title(f"Per condition, mean over {n_ep} episodes (bars: full range)", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=len(metrics))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    _save_figure(fig, path)
    plt.close(fig)
    return path


def write_figures(
    results: Mapping[str, Sequence[EpisodeLog]],
    env_config: EnvConfig,
    flight: FlightConfig,
    folder: Path,
    obstacles: np.ndarray | None = None,
) -> list[Path]:
    return [
        plot_trajectories(
            results, env_config, flight, folder / "flight_trajectories.png", obstacles
        ),
        plot_tracking(results, flight, folder / "flight_tracking_error.png"),
        plot_conditions(results, folder / "flight_conditions.png"),
    ]
