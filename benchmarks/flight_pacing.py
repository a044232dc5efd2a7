"""How well do the vehicles keep up with the world? Candidates for ``ceda fly``'s pacing and
setpoints, measured on the calibrated built-in model (issue 18).

Run: ``python benchmarks/flight_pacing.py --candidate NAME='{"field": value, ...}' ...
[--conditions nominal,hazard] [--seeds 100000-100002] [--out FILE.json]``.

Each candidate is a set of :class:`~ceda.flight.FlightConfig` overrides; ``NAME`` alone
names one of :data:`PRESETS`. Every candidate flies the same conditions and seeds with the
shipped CEDA policy (``--policy``), on the kinematic backend (deterministic per seed). Per
condition it reports the tracking error (mean of the episode means, the largest of any
episode, the 99th percentile of all samples, the number of excursions above 3 m and what
preceded each), the share of ticks the world was held (and why), and the checks the issue
asks for (vehicles physically landed, no collisions). Design on validation seeds (100000+),
report on evaluation seeds (``ceda fly --sweep --seed 0``). Results are merged into
``--out`` by candidate name, with the command that produced them.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import math
import sys
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ceda.cli.common import build_env_config
from ceda.config import write_text_atomic
from ceda.flight import Coordinator, EpisodeLog, FlightConfig, KinematicBackend, parse_condition
from ceda.policies.resolve import resolve_policy

# the candidates measured on the way to the default (docs/flight.md, "Pacing")
PRESETS: dict[str, dict[str, Any]] = {
    "hold-cell": {"pacing": "hold", "setpoints": "cell"},  # the earlier default
    "fixed-cell": {"pacing": "fixed", "setpoints": "cell"},  # the earlier fixed 4 Hz
    "fixed-path": {"pacing": "fixed", "setpoints": "path"},
    "hold-path": {"pacing": "hold", "setpoints": "path"},
    "paced": {},  # the default
}
EXCURSION_M = 3.0
START_STEPS = 20  # "after the start": once the world has taken this many steps


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = (int(x) for x in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(x) for x in text.split(",")]


def excursion_causes(log: EpisodeLog, threshold: float = EXCURSION_M) -> Counter[str]:
    """What the world did before each excursion of a drone's error above ``threshold``:
    a move that failed ("stall"), a turn or a reversal of its path, the first steps of the
    episode ("start"), or none of these ("straight")."""
    a = log.arrays()
    err, cells, step = a["error"], a["cells"], a["env_step"]
    stepped = np.diff(np.concatenate([[0], step])) > 0
    out: Counter[str] = Counter()
    for i in range(err.shape[1]):
        over = np.nan_to_num(err[:, i]) > threshold
        for t in np.flatnonzero(over & ~np.concatenate([[False], over[:-1]])):
            seq = cells[np.flatnonzero(stepped[: t + 1])[-8:], i]
            moves = [tuple(m) for m in np.diff(seq, axis=0)]
            causes = set()
            if step[t] < 12:
                causes.add("start")
            if any(m == (0, 0) for m in moves[-4:]):
                causes.add("stall")
            turns = [m for m in moves[-5:] if m != (0, 0)]
            if any(p == (-q[0], -q[1]) for p, q in itertools.pairwise(turns)):
                causes.add("reverse")
            elif len(set(turns)) > 1:
                causes.add("turn")
            out["+".join(sorted(causes)) or "straight"] += 1
    return out


def stop_overshoot(speed: float) -> float:
    """The calibrated model flying north at ``speed`` m/s (steady: its integrator carries
    the drag), told to stop where it is: how far beyond it it comes to rest."""
    from ceda.flight.vehicle import SimMultirotor

    v = SimMultirotor()
    v.place(0.0, 0.0, 5.0, vn=speed)
    v.set_offboard_setpoint((0.0, 0.0, v.ground_down - 5.0))
    far = 0.0
    for _ in range(400):  # 8 s at 50 Hz
        v.advance(0.02)
        v.refresh_offboard_setpoint()
        far = max(far, v.n)
    return far


def start_gap(speed: float, tick_s: float = 0.25) -> float:
    """The calibrated model at rest when a world sets off at ``speed`` m/s in a straight
    line (a fixed 4 Hz world's start): the largest gap at the tick ends when the vehicle
    is commanded full thrust along the line from the first instant (a velocity setpoint
    beyond its top speed with a saturating feed-forward), which no setpoint can beat: the
    position of a vehicle whose tilt is at the limit all the way is the farthest it can be
    at every instant. The point mass without PX4's response reaches
    :func:`~ceda.flight.bound.surprise_bounds`' ``start``."""
    from ceda.flight.vehicle import SimMultirotor

    v = SimMultirotor()
    v.place(0.0, 0.0, 5.0)
    worst, t = 0.0, 0.0
    while t < 8.0:
        v.set_offboard_setpoint(None, (v.p.max_speed_xy, 0.0, 0.0), acc=(2 * v.p.max_accel_xy, 0.0))
        v.advance(tick_s)
        t += tick_s
        worst = max(worst, speed * t - v.n)
    return worst


def held_in_wind(
    push: float, gust_std: float, seconds: float, seed: int = 0, spike: float = 0.0
) -> dict[str, float]:
    """The calibrated model holding a position setpoint (as a held drone does) in the
    kinematic backend's wind: a steady ``push`` (m/s², one direction) plus the backend's
    Ornstein–Uhlenbeck gusts of ``gust_std`` per axis, for ``seconds``. With ``spike``, one
    setpoint 1 s in carries that much acceleration feed-forward for 0.06 s (what the paced
    world's pace cap used to send). How far it is pushed off, and its velocity integrator."""
    from ceda.flight.backends import WindModel
    from ceda.flight.vehicle import SimMultirotor

    rng = np.random.default_rng(seed)
    v = SimMultirotor()
    v.place(0.0, 0.0, 5.0)
    hold = (0.0, 0.0, v.ground_down - 5.0)
    v.set_offboard_setpoint(hold)
    tau, h = WindModel().gust_tau_s, v.p.dt
    gust = rng.normal(0.0, gust_std, 2)
    way = np.array([math.cos(0.7), math.sin(0.7)])
    off, integ = [], []
    for k in range(int(seconds / h)):
        decay = math.exp(-h / tau)
        gust = gust * decay + rng.standard_normal(2) * gust_std * math.sqrt(1 - decay * decay)
        if spike and k == int(1.0 / h):
            v.set_offboard_setpoint(hold, acc=(0.0, -spike))
        elif spike and k == int(1.0 / h) + 3:
            v.set_offboard_setpoint(hold)
        d = push * way + gust
        v.step(h, (float(d[0]), float(d[1])))
        v.refresh_offboard_setpoint()
        off.append(math.hypot(v.n, v.e))
        integ.append(math.hypot(v._in, v._ie))
    o = np.array(off)
    return {
        "mean_m": round(float(o.mean()), 3),
        "p99_m": round(float(np.percentile(o, 99)), 3),
        "max_m": round(float(o.max()), 3),
        "integrator_max_m_s2": round(float(max(integ)), 3),
    }


def path_surprises(conditions: list[str], seeds: list[int], policy: str) -> dict[str, Any]:
    """How often a moving drone's path changes under it (no flying: the world and the
    policy only). At each world step the pilot's prediction of the step after next is
    compared with the move the world will then take; a difference (failed moves aside)
    is a surprise, counted by what preceded it: a new decision after a delivery, after a
    patient appeared or expired, after the hazards moved, at the policy's own decision
    period, or none of these."""
    from ceda.env.core import VecDroneDeliveryEnv
    from ceda.flight.pilot import Pilot

    base = build_env_config("baseline", None)
    causes: Counter[str] = Counter()
    steps = 0
    for condition in conditions:
        cfg = parse_condition([condition]).apply(base)
        pol = resolve_policy(policy, cfg)
        for seed in seeds:
            env = VecDroneDeliveryEnv(1, cfg, seed=[seed], autoreset=False)
            pol.reset(env)
            pilot = Pilot(pol, cfg.num_drones, 0, 10)
            pilot.prepare(env.observations, env)
            ahead, chosen, cells = pilot.ahead(env, hedge=False), pilot.chosen, env.state.pos[0]
            while True:
                before = env.state.status[0].copy()
                res = env.step(pilot.consume())
                if res.info["episode_done"][0]:
                    break
                now = env.state.status[0]
                pilot.prepare(res.obs, env)
                new = pilot.ahead(env, hedge=False)
                refresh = int(env.state.t[0]) % cfg.hazard_refresh in (0, 1)
                for i in np.flatnonzero(~env.state.landed[0]):
                    steps += 1
                    moved = (env.state.pos[0, i] != cells[i]).any()
                    if not moved or (new[i, 0] == ahead[i, 1]).all():
                        continue
                    if pilot.chosen[i] == chosen[i]:
                        causes["hazard refresh" if refresh else "other"] += 1
                    elif ((before == 1) & (now == 2)).any():
                        causes["decision after a delivery"] += 1
                    elif ((before == 0) & (now == 1)).any():
                        causes["decision after a patient appeared"] += 1
                    elif ((before == 1) & (now == 3)).any():
                        causes["decision after an expiry"] += 1
                    else:
                        causes["decision (refresh or period)"] += 1
                ahead, chosen, cells = new, pilot.chosen.copy(), env.state.pos[0].copy()
    return {
        "drone_steps": steps,
        "per_1000": {k: round(1000 * v / steps, 2) for k, v in causes.most_common()},
    }


def reaction_delay(
    delays: list[int], seeds: list[int], policy: str, condition: str = "nominal"
) -> dict[str, Any]:
    """What a lookahead of ``k`` steps costs the task where events come from outside (a
    real patient report): the world then learns of them ``k`` steps late, measured as the
    world stepped without vehicles with its decisions applied ``k`` steps late (the delay
    condition's queue, :class:`~ceda.flight.pilot.Pilot`), in ``condition``'s world (its
    own delay aside), per ``k``."""
    from ceda.env.core import VecDroneDeliveryEnv
    from ceda.flight.pilot import Pilot

    cfg = parse_condition([condition]).apply(build_env_config("baseline", None))
    out: dict[str, Any] = {}
    for k in delays:
        pol = resolve_policy(policy, cfg)
        recs = []
        for seed in seeds:
            env = VecDroneDeliveryEnv(1, cfg, seed=[seed], autoreset=False)
            pol.reset(env)
            pilot = Pilot(pol, cfg.num_drones, k, 2)
            obs = env.observations
            while True:
                pilot.prepare(obs, env)
                if not pilot.ready:
                    continue  # the queue fills: the world waits (the delay condition)
                res = env.step(pilot.consume())
                obs = res.obs
                if res.info["episode_done"][0]:
                    recs.append(res.info["metrics"][0])
                    break
        eta = np.array([r["eta"] for r in recs], dtype=float)
        high = np.array([r["high_acuity_rate"] for r in recs], dtype=float)  # None -> nan
        out[str(k)] = {
            "eta": round(float(eta.mean()), 4),
            "eta_ci95": round(float(1.96 * eta.std(ddof=1) / np.sqrt(len(eta))), 4),
            "delivery_rate": round(float(np.mean([r["utilization"] for r in recs])), 4),
            "high_acuity_rate": round(float(np.nanmean(high)), 4),
        }
        print(f"{condition}: reaction delay {k}: {out[str(k)]}", flush=True)
    return out


def fly(overrides: dict[str, Any], condition: str, seeds: list[int], policy: str) -> dict:
    cfg = build_env_config("baseline", None)
    fc = FlightConfig(**overrides)
    cond = parse_condition([condition])
    pol = resolve_policy(policy, cond.apply(cfg))
    backend = KinematicBackend(fc.grid, cfg.zones)
    coord = Coordinator(backend, pol, cfg, cond, fc)
    means, maxes, held, samples, causes = [], [], [], [], Counter()
    late = []  # the largest error once the world has taken START_STEPS steps
    early = []  # ... and before
    checks = {"vehicles_landed": [], "collisions": 0, "aborted": 0, "eta": []}
    why: Counter[str] = Counter()
    ticks = 0
    for seed in seeds:
        log = asyncio.run(coord.run_episode(seed))
        s = log.summary()
        means.append(s["tracking_mean_m"])
        maxes.append(s["tracking_max_m"])
        held.append(log.wait_ticks / max(1, log.ticks))
        err = log.error_array()
        samples.append(err[np.isfinite(err)])
        steps = log.arrays()["env_step"]
        after = err[steps >= START_STEPS]
        late.append(float(np.nanmax(after)) if np.isfinite(after).any() else 0.0)
        first = err[steps < START_STEPS]
        early.append(float(np.nanmax(first)) if np.isfinite(first).any() else 0.0)
        causes += excursion_causes(log)
        why.update(log.held_why)
        ticks += log.ticks
        checks["vehicles_landed"].append(s["vehicles_landed"])
        checks["collisions"] += int(s["collisions"])
        checks["aborted"] += int(log.aborted is not None)
        checks["eta"].append(s["eta"])
    pooled = np.concatenate(samples)
    return {
        "tracking_mean_m": float(np.mean(means)),
        "tracking_max_m": float(np.max(maxes)),
        "tracking_p99_m": float(np.percentile(pooled, 99)),
        "tracking_max_after_start_m": float(np.max(late)),
        "tracking_max_start_m": float(np.max(early)),
        "excursions_over_3m": int((pooled > EXCURSION_M).sum()),
        "held": float(np.mean(held)),
        "held_why": {k: round(v / ticks, 4) for k, v in sorted(why.items())},
        "excursion_causes": dict(causes.most_common()),
        "vehicles_landed_all": bool(all(v == 1.0 for v in checks["vehicles_landed"])),
        "collisions": checks["collisions"],
        "aborted": checks["aborted"],
        "eta": float(np.mean(checks["eta"])),
        "per_episode": {
            "seed": seeds,
            "tracking_mean_m": [round(x, 3) for x in means],
            "tracking_max_m": [round(x, 3) for x in maxes],
            "tracking_max_start_m": [round(x, 3) for x in early],
            "held": [round(x, 3) for x in held],
        },
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--candidate", action="append", default=[], help="NAME or NAME=JSON")
    ap.add_argument("--conditions", default="nominal,hazard")
    ap.add_argument("--seeds", default="100000-100002")
    ap.add_argument("--policy", default="ceda")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--stops", action="store_true", help="Also measure stopping overshoots.")
    ap.add_argument("--surprises", action="store_true", help="Also count path changes.")
    ap.add_argument(
        "--hold", action="store_true", help="Also measure a held vehicle's drift in the wind."
    )
    ap.add_argument(
        "--reaction-delays",
        default=None,
        help="Comma-separated k: the unflown world's eta with decisions k steps late "
        "(what a lookahead of k costs with events from outside), on --seeds.",
    )
    args = ap.parse_args(argv)
    seeds = _seeds(args.seeds)
    doc: dict[str, Any] = {}
    if args.out is not None and args.out.exists():
        doc = json.loads(args.out.read_text())
    doc.setdefault("candidates", {})
    if args.stops:
        from ceda.flight.bound import stop_distance, surprise_bounds

        rows = {}
        for speed in (4.0, 5.0, 6.0, 7.0, 8.0):
            rows[f"{speed:g}"] = {
                "model_overshoot_m": round(stop_overshoot(speed), 3),
                "model_start_gap_m": round(start_gap(speed), 3),
                "braking_bound_m": round(stop_distance(speed), 3),
                **{f"fixed_{k}_bound_m": round(x, 3) for k, x in surprise_bounds(speed).items()},
            }
            print(f"{speed:g} m/s: {rows[f'{speed:g}']}")
        doc["surprises"] = rows
    if args.hold:
        wind = {
            "push_1.5_step_20s": held_in_wind(1.5, 0.0, 20.0),
            "push_3.0_step_20s": held_in_wind(3.0, 0.0, 20.0),
            "push_1.5_gusts_1.0_2000s": held_in_wind(1.5, 1.0, 2000.0, seed=1),
            "no_wind_ff_spike_529_10s": held_in_wind(0.0, 0.0, 10.0, spike=529.0),
        }
        for k, v in wind.items():
            print(f"held in wind: {k}: {v}")
        doc["held_in_wind"] = wind
    if args.surprises:
        doc["path_surprises"] = {
            "conditions": args.conditions.split(","),
            "seeds": seeds,
            **path_surprises(args.conditions.split(","), seeds, args.policy),
        }
        print(doc["path_surprises"])
    if args.reaction_delays:
        ks = [int(x) for x in args.reaction_delays.split(",")]
        doc.setdefault("reaction_delay", {})
        for cond in args.conditions.split(","):
            if cond == "delay":
                continue  # the delay condition is this measurement with k = 3
            doc["reaction_delay"][cond] = {
                "policy": args.policy,
                "seeds": seeds,
                "delays": reaction_delay(ks, seeds, args.policy, cond),
            }
    if args.out is not None and (args.stops or args.surprises or args.reaction_delays or args.hold):
        write_text_atomic(args.out, json.dumps(doc, indent=1) + "\n")
    for spec in args.candidate:
        name, _, text = spec.partition("=")
        overrides = json.loads(text) if text else PRESETS[name]
        t0 = time.perf_counter()
        full = asdict(FlightConfig(**overrides))  # what the overrides meant at the time
        result: dict[str, Any] = {
            "overrides": overrides,
            "config": full,
            "seeds": seeds,
            "policy": args.policy,
            "conditions": {},
        }
        for cond in args.conditions.split(","):
            r = fly(overrides, cond, seeds, args.policy)
            result["conditions"][cond] = r
            print(
                f"{name:>24} {cond:>8}: mean {r['tracking_mean_m']:.2f} max "
                f"{r['tracking_max_m']:.2f} p99 {r['tracking_p99_m']:.2f} >3m "
                f"{r['excursions_over_3m']:>3} held {r['held']:.3f} {r['held_why']} "
                f"{r['excursion_causes']}",
                flush=True,
            )
        result["wall_s"] = round(time.perf_counter() - t0, 1)
        result["command"] = "python benchmarks/flight_pacing.py " + " ".join(
            a if " " not in a else repr(a) for a in (argv if argv is not None else sys.argv[1:])
        )
        doc["candidates"][name] = result
        if args.out is not None:
            write_text_atomic(args.out, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
