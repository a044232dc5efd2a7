"""The multirotor model against recorded PX4 SITL responses (calibration and its check).

A recording (``px4-sitl/`` in the project's shared data: PX4 1.17-alpha, SIH quad-X,
offboard position setpoints through MAVSDK, 50 Hz telemetry) holds nine experiments: 2 m
and 10 m position steps and 4 Hz "tick" staircases of 2 m cells with and without velocity
feed-forward (straight, L-turn, zig-zag, stop-and-go). :func:`replay` streams an
experiment's recorded setpoints through :class:`~ceda.flight.vehicle.SimMultirotor`,
started from the recorded state at the first setpoint change, and :func:`metrics`
measures the model's response exactly as the recording's ``summary.json`` measured PX4's
(error mean / p95 / max, dead time, rise time, overshoot, peak speed, steady lag, ...).

The compact form the tests use (``tests/data/px4_sih_responses.json``) is made from a
recording by ``python -m ceda.flight.calibration --recording DIR --extract FILE``; the
comparison table of docs/flight.md by ``python -m ceda.flight.calibration --data FILE``;
``--fit`` grid-searches the two fitted parameters (response delay, tilt time constant).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import write_text_atomic
from ceda.errors import CedaError
from ceda.flight.vehicle import MultirotorParams, SimMultirotor

TICK_S = 0.25  # the recording's tick (4 Hz)
HEIGHT_M = 5.0  # the recording flew 5 m above its ground reading
SETTLE_M = 0.3  # the recording's settle band

# the metrics compared, per kind of experiment: (key, what it is, unit)
STEP_METRICS = (
    ("err_mean", "error mean", "m"),
    ("err_p95", "error p95", "m"),
    ("delay_10", "dead time to 10 %", "s"),
    ("rise", "rise 10-90 %", "s"),
    ("overshoot", "overshoot", "m"),
    ("peak_speed", "peak speed", "m/s"),
)
TICK_METRICS = (
    ("err_mean", "error mean", "m"),
    ("err_max", "error max", "m"),
    ("lag", "steady lag", "m"),
    ("speed_last", "mean speed last 10 ticks", "m/s"),
    ("peak_speed", "peak speed", "m/s"),
    ("overshoot", "overshoot past final sp", "m"),
)
# what summary.json calls them
_SUMMARY_KEYS = {
    "step": {
        "err_mean": ("moving_err", "mean"),
        "err_p95": ("moving_err", "p95"),
        "err_max": ("moving_err", "max"),
        "delay_10": ("delay_to_10pct_s",),
        "rise": ("rise_time_s",),
        "overshoot": ("overshoot_m",),
        "peak_speed": ("peak_speed",),
    },
    "ticks": {
        "err_mean": ("moving_err", "mean"),
        "err_p95": ("moving_err", "p95"),
        "err_max": ("moving_err", "max"),
        "lag": ("steady_lag_m",),
        "speed_last": ("mean_speed_last10ticks",),
        "peak_speed": ("peak_speed",),
        "overshoot": ("final_overshoot_m",),
        "hold_err": ("hold_after_err", "mean"),
    },
}


@dataclass(frozen=True)
class Experiment:
    """One recorded experiment, from its first setpoint change to its end."""

    name: str
    kind: str  # "step" | "ticks"
    t_move: float
    t_move_end: float
    t_end: float
    setpoints: np.ndarray  # [K, 5] t, sp_n, sp_e, ff_vn, ff_ve (ff 0 where none was sent)
    start: tuple[float, float, float, float]  # measured n, e, vn, ve at the first change
    recorded: dict[str, float | None]  # PX4's metrics (summary.json)
    # [S, 7] t, sp_n, sp_e, n, e, vn, ve as measured (the layout of :func:`replay`)
    measured: np.ndarray | None = None


# ---------------------------------------------------------------------- recordings


def _floats(row: Mapping[str, str], keys: Sequence[str]) -> list[float]:
    out = []
    for k in keys:
        try:
            out.append(float(row[k]))
        except (KeyError, ValueError):
            out.append(math.nan)
    return out


def _recorded(summary: Mapping[str, Any], kind: str) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for key, path in _SUMMARY_KEYS[kind].items():
        v: Any = summary
        for p in path:
            v = v.get(p) if isinstance(v, Mapping) else None
        out[key] = None if v is None else float(v)
    return out


def load_recording(folder: str | Path) -> list[Experiment]:
    """The experiments of a recording folder (``trace.csv``, ``events.csv``, ``meta.json``,
    ``summary.json``), with the measured trajectory at full rate."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "meta.json").read_text())
        summary = json.loads((folder / "summary.json").read_text())
        with (folder / "events.csv").open() as f:
            events = list(csv.DictReader(f))
        with (folder / "trace.csv").open() as f:
            trace = list(csv.DictReader(f))
    except (OSError, ValueError) as exc:
        raise CedaError(f"recording {str(folder)!r} is not readable: {exc}") from None
    cols = ("t", "sp_n", "sp_e", "n", "e", "vn", "ve")
    experiments = []
    for ex in meta["experiments"]:
        name = ex["name"]
        if ex.get("t_move") is None or name not in summary:
            continue
        rows = [r for r in events if r["experiment"] == name and r["phase"] != "return"]
        sp = np.array([_floats(r, ("t", "sp_n", "sp_e", "ff_vn", "ff_ve")) for r in rows])
        sp[:, 3:] = np.nan_to_num(sp[:, 3:], nan=0.0)
        moving = sp[sp[:, 0] >= ex["t_move"] - 0.05]
        kind = "ticks" if "n_ticks" in summary[name] else "step"
        meas = np.array([_floats(r, cols) for r in trace if r["experiment"] == name])
        meas = meas[np.argsort(meas[:, 0], kind="stable")]
        t0 = float(moving[0, 0])
        start = tuple(float(np.interp(t0, meas[:, 0], meas[:, k])) for k in range(3, 7))
        keep = (meas[:, 0] >= t0 - 1e-9) & (meas[:, 0] <= ex["t_end"] + 1e-9)
        experiments.append(
            Experiment(
                name,
                kind,
                float(ex["t_move"]),
                float(ex["t_move_end"]),
                float(ex["t_end"]),
                moving,
                start,  # type: ignore[arg-type]
                _recorded(summary[name], kind),
                meas[keep],
            )
        )
    return experiments


def to_compact(experiments: Iterable[Experiment], every: int = 5) -> dict[str, Any]:
    """A small JSON-able form: setpoints, start state, PX4's metrics, and every
    ``every``-th measured sample (10 Hz of the 50 Hz telemetry)."""
    out: dict[str, Any] = {
        "_source": "PX4 1.17.0-alpha1 SITL, SIH quad-X, MAVSDK offboard position setpoints "
        "(px4-sitl/ recording: README.md there); made by python -m ceda.flight.calibration",
        "experiments": [],
    }
    for ex in experiments:
        meas = None
        if ex.measured is not None:
            meas = [[round(float(v), 4) for v in row] for row in ex.measured[::every]]
        out["experiments"].append(
            {
                "name": ex.name,
                "kind": ex.kind,
                "t_move": ex.t_move,
                "t_move_end": ex.t_move_end,
                "t_end": ex.t_end,
                "setpoints": [[round(float(v), 4) for v in row] for row in ex.setpoints],
                "start": [round(v, 4) for v in ex.start],
                "recorded": ex.recorded,
                "measured": meas,
            }
        )
    return out


def load_compact(path: str | Path) -> list[Experiment]:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CedaError(f"calibration data {str(path)!r} is not readable: {exc}") from None
    return [
        Experiment(
            d["name"],
            d["kind"],
            d["t_move"],
            d["t_move_end"],
            d["t_end"],
            np.asarray(d["setpoints"], dtype=float),
            tuple(d["start"]),  # type: ignore[arg-type]
            d["recorded"],
            None if d.get("measured") is None else np.asarray(d["measured"], dtype=float),
        )
        for d in data["experiments"]
    ]


# ---------------------------------------------------------------------- replay


def replay(ex: Experiment, params: MultirotorParams | None = None) -> np.ndarray:
    """The model's response to the recorded setpoints: ``[S, 7]`` rows of t, sp_n, sp_e,
    n, e, vn, ve every integration step, from the first setpoint change to the end."""
    p = params or MultirotorParams()
    v = SimMultirotor(p)
    n0, e0, vn0, ve0 = ex.start
    v.place(n0, e0, HEIGHT_M, vn0, ve0)
    sp = ex.setpoints
    t0 = float(sp[0, 0])
    # the hold setpoint before the first change: where the vehicle was told to be
    rows = []
    k = 0
    steps = round((ex.t_end - t0) / p.dt)
    sp_n, sp_e = n0, e0
    for s in range(steps + 1):
        t = t0 + s * p.dt
        while k < len(sp) and sp[k, 0] <= t + 1e-9:
            sp_n, sp_e = float(sp[k, 1]), float(sp[k, 2])
            v.set_offboard_setpoint(
                (sp_n, sp_e, v.ground_down - HEIGHT_M), (float(sp[k, 3]), float(sp[k, 4]), 0.0)
            )
            k += 1
        rows.append((t, sp_n, sp_e, v.n, v.e, v.vn, v.ve))
        v.refresh_offboard_setpoint()
        v.step(p.dt)
    return np.asarray(rows)


# ---------------------------------------------------------------------- metrics


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else math.nan


def metrics(ex: Experiment, trace: np.ndarray) -> dict[str, float | None]:
    """The recording's metrics (its ``summary.json`` ``_notes``) of a trace ``[S, 7]``
    (t, sp_n, sp_e, n, e, vn, ve)."""
    t, spn, spe, n, e, vn, ve = (trace[:, k] for k in range(7))
    err = np.hypot(n - spn, e - spe)
    speed = np.hypot(vn, ve)
    if ex.kind == "step":
        return _step_metrics(ex, t, spn, spe, n, e, err, speed)
    return _tick_metrics(ex, t, spn, spe, n, e, err, speed)


def _step_metrics(ex, t, spn, spe, n, e, err, speed) -> dict[str, float | None]:
    t0 = float(ex.setpoints[0, 0])
    final = ex.setpoints[-1, 1:3]
    p0 = np.array([n[0], e[0]])
    d = final - p0
    size = float(np.hypot(*d))
    u = d / size
    along = (n - p0[0]) * u[0] + (e - p0[1]) * u[1]
    frac = along / size
    after = t >= t0 - 1e-9

    def first(level: float) -> float:
        idx = np.flatnonzero(after & (frac >= level))
        return float(t[idx[0]] - t0) if idx.size else math.nan

    t10, t90 = first(0.1), first(0.9)
    within = err < SETTLE_M
    out_idx = np.flatnonzero(~within)
    settle = None
    if out_idx.size == 0 or out_idx[-1] < len(t) - 1:
        settle = float(t[out_idx[-1] + 1] - t0) if out_idx.size else 0.0
    return {
        "err_mean": float(err.mean()),
        "err_p95": _pct(err, 95),
        "err_max": float(err.max()),
        "delay_10": t10,
        "rise": t90 - t10,
        "overshoot": float(max(0.0, (along - size).max())),
        "peak_speed": float(speed.max()),
        "settle": settle,
    }


def _tick_metrics(ex, t, spn, spe, n, e, err, speed) -> dict[str, float | None]:
    moving = t <= ex.t_move_end + 1e-9
    last10 = moving & (t >= ex.t_move_end - 10 * TICK_S - 1e-9)
    hold = t > ex.t_move_end + 1e-9
    final = ex.setpoints[-1, 1:3]
    # the final leg's direction: from the last setpoint that differs from the final one
    diff = np.flatnonzero(np.hypot(*(ex.setpoints[:, 1:3] - final).T) > 1e-6)
    prev = ex.setpoints[diff[-1], 1:3] if diff.size else ex.setpoints[0, 1:3]
    u = (final - prev) / max(float(np.hypot(*(final - prev))), 1e-9)
    beyond = (n[hold] - final[0]) * u[0] + (e[hold] - final[1]) * u[1]
    return {
        "err_mean": float(err[moving].mean()),
        "err_p95": _pct(err[moving], 95),
        "err_max": float(err[moving].max()),
        "lag": float(err[last10].mean()),
        "speed_last": float(speed[last10].mean()),
        "peak_speed": float(speed.max()),
        "overshoot": float(max(0.0, beyond.max())) if beyond.size else 0.0,
        "hold_err": float(err[hold].mean()) if hold.any() else math.nan,
    }


# ---------------------------------------------------------------------- comparison


def compare(
    experiments: Sequence[Experiment], params: MultirotorParams | None = None
) -> list[dict[str, Any]]:
    """Per experiment and metric: PX4's value, the model's, and the difference."""
    rows = []
    for ex in experiments:
        model = metrics(ex, replay(ex, params))
        keys = STEP_METRICS if ex.kind == "step" else TICK_METRICS
        for key, label, unit in keys:
            px4 = ex.recorded.get(key)
            sim = model.get(key)
            rows.append(
                {
                    "experiment": ex.name,
                    "metric": key,
                    "label": label,
                    "unit": unit,
                    "px4": px4,
                    "model": sim,
                    "diff": None if px4 is None or sim is None else sim - px4,
                }
            )
    return rows


def fit_score(experiments: Sequence[Experiment], params: MultirotorParams) -> float:
    """What the fit minimises: the sum of squared differences of every compared metric,
    each in units of 0.25 (m, s, m/s): about PX4's own repeatability (its hover wander is
    0.35 m on average; its two 2 m steps differ by 0.58 s in rise time)."""
    scale = {"m": 0.25, "s": 0.25, "m/s": 0.25}
    total = 0.0
    for row in compare(experiments, params):
        if row["diff"] is not None and math.isfinite(row["diff"]):
            total += (row["diff"] / scale[row["unit"]]) ** 2
    return total


def fit(
    experiments: Sequence[Experiment],
    delays: Sequence[float],
    taus: Sequence[float],
    base: MultirotorParams | None = None,
) -> tuple[MultirotorParams, list[tuple[float, float, float]]]:
    """Grid search of (response delay, tilt time constant); everything else is PX4's."""
    base = base or MultirotorParams()
    scores = []
    for d in delays:
        for tau in taus:
            p = replace(base, response_delay_s=float(d), tilt_tau_s=float(tau))
            scores.append((fit_score(experiments, p), float(d), float(tau)))
    best = min(scores)
    return replace(base, response_delay_s=best[1], tilt_tau_s=best[2]), scores


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table: experiment, metric, PX4, model, difference."""
    lines = ["| experiment | metric | PX4 | model | model − PX4 |", "|---|---|---|---|---|"]
    for r in rows:

        def num(v: float | None, r: Mapping[str, Any] = r) -> str:
            return "—" if v is None or not math.isfinite(v) else f"{v:.2f}"

        lines.append(
            f"| {r['experiment']} | {r['label']} ({r['unit']}) | {num(r['px4'])} | "
            f"{num(r['model'])} | {num(r['diff'])} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m ceda.flight.calibration",
        description="Compare (or fit) the multirotor model with recorded PX4 SITL responses.",
    )
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--recording", type=Path, help="a px4-sitl/ recording folder")
    src.add_argument("--data", type=Path, help="the compact JSON (tests/data/...)")
    ap.add_argument("--extract", type=Path, help="write the compact JSON of --recording here")
    ap.add_argument("--fit", action="store_true", help="grid-search delay and tilt lag")
    args = ap.parse_args(argv)
    exps = load_recording(args.recording) if args.recording else load_compact(args.data)
    if args.extract:
        if not args.recording:
            ap.error("--extract needs --recording")
        write_text_atomic(args.extract, json.dumps(to_compact(exps), indent=None) + "\n")
        print(f"wrote {args.extract}")
    params = MultirotorParams()
    if args.fit:
        params, scores = fit(exps, np.arange(0.0, 0.161, 0.02), np.arange(0.10, 0.401, 0.025))
        for s, d, tau in sorted(scores)[:8]:
            print(f"delay {d:.2f} s, tilt tau {tau:.2f} s: score {s:.2f}")
    print(
        f"model: response delay {params.response_delay_s:.2f} s, "
        f"tilt tau {params.tilt_tau_s:.2f} s, drag {params.drag_per_s:g} /s"
    )
    print(format_table(compare(exps, params)))


if __name__ == "__main__":  # pragma: no cover
    main()
