"""The random suite's 60 worlds, and which of their parameters lie outside every range the
shipped ``ceda`` trained on (issue 26, part 2).

Run: ``python benchmarks/random_suite_table.py [--json docs/results/random_suite_worlds.json]``.
The training ranges are those of the shipped network's distributions, ``v1`` (``set_v1``)
and ``v3`` (``set_v3_ft``): each range of :class:`~ceda.agents.worlds.WorldDistribution`,
the overload worlds' fleets and intervals, and the values of the paper's six scenarios
(20 % of rounds); wind zones were never varied (3 of radius 2).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ceda.agents.worlds import DISTRIBUTIONS
from ceda.config import PAPER_SCENARIOS, EnvConfig, write_text_atomic
from ceda.random_suite import NAMES, K, world_fields

Interval = tuple[float, float]
# the parameters that set a world's scale and load: a world with one of these outside every
# training range is "out of scale", reported apart from those that differ only in hazards,
# batteries, the start roster or the map's density
CORE = ("num_drones", "num_patients", "size", "t_max", "spawn_interval")


def training_ranges() -> dict[str, list[Interval]]:
    """Per parameter, the intervals (and single values) any training world took."""
    out: dict[str, list[Interval]] = {}

    def add(name: str, lo: float, hi: float | None = None) -> None:
        iv = (float(lo), float(lo if hi is None else hi))
        if iv not in out.setdefault(name, []):
            out[name].append(iv)

    for dist in (DISTRIBUTIONS["v1"], DISTRIBUTIONS["v3"]):
        for f in ("num_drones", "num_patients", "n_init", "spawn_interval", "t_max", "p_fail"):
            add(f, *getattr(dist, f))
        add("size", *dist.size)
        add("obstacle_density", *dist.obstacle_density)
        add("battery_capacity", *dist.battery_capacity)
        add("num_signal_zones", *dist.num_signal_zones)
        add("signal_radius", *dist.signal_radius)
        add("num_clusters", *dist.num_clusters)
        add("cluster_radius", *dist.cluster_radius)
        if dist.p_overload and dist.overload_drones is not None:
            add("num_drones", *dist.overload_drones)
            add("spawn_interval", dist.spawn_interval[0], dist.spawn_interval[1])
    for name in PAPER_SCENARIOS:
        c = EnvConfig.scenario(name)
        values = _params(c.to_dict())
        for f, v in values.items():
            add(f, v)
    add("num_wind_zones", 3)
    add("wind_radius", 2)
    return out


def _params(fields: dict[str, Any]) -> dict[str, float]:
    c = EnvConfig(**{k: v for k, v in fields.items() if k != "reward"})
    p = {
        "num_drones": c.num_drones,
        "num_patients": c.num_patients,
        "n_init": c.n_init,
        "spawn_interval": c.spawn_interval,
        "t_max": c.t_max,
        "p_fail": c.p_fail,
        "size": max(c.width, c.height),
        "obstacle_density": round(c.num_obstacles / (c.width * c.height), 3),
        "battery_capacity": c.battery_capacity,
        "num_signal_zones": c.num_signal_zones,
        "signal_radius": c.signal_radius,
        "num_wind_zones": c.num_wind_zones,
        "wind_radius": c.wind_radius,
    }
    if c.spawn_layout == "clusters":
        p |= {"num_clusters": c.num_clusters, "cluster_radius": c.cluster_radius}
    return p


def outside(fields: dict[str, Any], ranges: dict[str, list[Interval]]) -> list[str]:
    """The parameters of a world outside every training interval, ``name=value``."""
    bad = []
    for name, v in _params(fields).items():
        if not any(lo - 1e-9 <= v <= hi + 1e-9 for lo, hi in ranges[name]):
            bad.append(f"{name}={v:g}")
    return bad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    ranges = training_ranges()
    worlds = []
    for k in range(K):
        f = world_fields(k)
        off = outside(f, ranges)
        core = [x for x in off if x.split("=")[0] in CORE]
        worlds.append(
            {"name": NAMES[k], "fields": f, "outside_training": off, "outside_core": core}
        )
    inside = sum(not w["outside_training"] for w in worlds)
    in_scale = sum(not w["outside_core"] for w in worlds)
    print(
        f"{K} worlds: {inside} with every parameter inside the training ranges, "
        f"{in_scale} with N, M, map, timer and interval inside them"
    )
    print("| world | N | M | map | timer | interval | layout | p_fail | battery | outside |")
    print("|---|---:|---:|---:|---:|---:|---|---:|---:|---|")
    for w in worlds:
        f = w["fields"]
        print(
            f"| {w['name']} | {f['num_drones']} | {f['num_patients']} | {f['width']} | "
            f"{f['t_max']} | {f['spawn_interval']} | {f.get('spawn_layout', 'uniform')} | "
            f"{f['p_fail']:.2f} | {f['battery_capacity']:.0f} | "
            f"{', '.join(w['outside_training']) or '—'} |"
        )
    if a.json:
        doc = {"training_ranges": ranges, "core": CORE, "worlds": worlds}
        doc |= {"inside": inside, "inside_core": in_scale, "command": " ".join(sys.argv)}
        write_text_atomic(a.json, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
