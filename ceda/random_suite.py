"""The random suite: K worlds drawn from what users configure (issue 26, part 2).

``random_00 … random_59`` are named scenarios like ``baseline`` (``EnvConfig.scenario``,
``ceda evaluate --suite random``), each drawn once from :class:`RandomWorlds` by
:func:`world_fields` on its own stream ``SeedSequence((WORLD_ENTROPY, k))``. Nothing else
draws from that entropy: ``ceda train-set`` draws its worlds from ``default_rng(seed)`` and
plays episode seeds ``10^9 + 10^6·seed + 10^3·round + i``, its validation plays 100 000+,
the reported suites 0–99; the random suite's episodes play seeds ``EPISODE_SEEDS + i``
(``4·10^9``), which none of those reach (``tests/test_random_suite.py``).

The ranges are those of the issue: 1–16 drones, 4–128 patients, square maps of 24–128
cells a side, timers 15–250, spawn intervals 2–150, uniform or clustered spawns, command
loss 0–0.9, batteries 30–100, 0–6 wind and 0–8 low-signal zones of radius 1–4 / 1–6.
Sizes, patients, timers and intervals are drawn log-uniformly (each scale as likely as
the next: a user sets "about 10" or "about 100", not a uniform integer), the rest
uniformly. They are wider than the token-set CEDA's training distribution
(:class:`ceda.agents.worlds.WorldDistribution`: 2–6 drones, 10–32 patients, maps 36–64,
timers 25–60, intervals 10–50) on purpose: the suite asks what a user meets, and the worlds
that fall outside every training range are reported on their own.

The horizon is what lets the whole roster arrive and be served (η counts every roster
patient, spawned or not): the last spawn step plus a timer plus two crossings of the map,
at least 200 and at most 1 500 steps; where a long interval times a large roster would not
fit 1 500 steps, the interval is shortened until it does (so the largest rosters arrive
fast: mass-casualty worlds), never below 1 step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

K = 60  # worlds in the suite
WORLD_ENTROPY = 0x52414E444F4D5355  # "RANDOMSU": the suite's world draws, nothing else
EPISODE_SEEDS = 4 * 10**9  # the suite's first episode seed
NAMES = tuple(f"random_{k:02d}" for k in range(K))


@dataclass(frozen=True)
class RandomWorlds:
    """Inclusive ranges; ``log`` ones are drawn log-uniformly, then rounded."""

    num_drones: tuple[int, int] = (1, 16)
    num_patients: tuple[int, int] = (4, 128)  # log
    size: tuple[int, int] = (24, 128)  # log; width = height
    obstacle_density: tuple[float, float] = (0.0, 0.12)
    n_init: tuple[int, int] = (0, 8)  # at most M
    t_max: tuple[int, int] = (15, 250)  # log
    spawn_interval: tuple[int, int] = (2, 150)  # log
    p_clusters: float = 0.4  # share of worlds whose patients gather around incident sites
    num_clusters: tuple[int, int] = (1, 8)
    cluster_radius: tuple[int, int] = (2, 8)
    p_fail: tuple[float, float] = (0.0, 0.9)
    battery_capacity: tuple[float, float] = (30.0, 100.0)
    num_wind_zones: tuple[int, int] = (0, 6)
    wind_radius: tuple[int, int] = (1, 4)
    num_signal_zones: tuple[int, int] = (0, 8)
    signal_radius: tuple[int, int] = (1, 6)
    horizon: tuple[int, int] = (200, 1500)  # the clip of the derived horizon

    def draw(self, rng: np.random.Generator) -> dict[str, Any]:
        """One world's ``EnvConfig`` fields (a fixed map per world, drawn too)."""

        def uni(r: tuple[int, int]) -> int:
            return int(rng.integers(r[0], r[1] + 1))

        def log(r: tuple[int, int]) -> int:
            x = math.exp(rng.uniform(math.log(r[0]), math.log(r[1] + 1)))
            return min(int(x), r[1])

        def real(r: tuple[float, float]) -> float:
            return round(float(rng.uniform(*r)), 3)

        n, m, size = uni(self.num_drones), log(self.num_patients), log(self.size)
        n_init = min(uni(self.n_init), m)
        t_max, interval = log(self.t_max), log(self.spawn_interval)
        density = real(self.obstacle_density)
        fields: dict[str, Any] = {
            "width": size,
            "height": size,
            "num_obstacles": int(density * size * size),
            "map_seed": int(rng.integers(0, 2**31)),
            "num_drones": n,
            "num_patients": m,
            "n_init": n_init,
            "t_max": t_max,
            "spawn_interval": interval,
            "p_fail": real(self.p_fail),
            "battery_capacity": real(self.battery_capacity),
            "num_wind_zones": uni(self.num_wind_zones),
            "wind_radius": uni(self.wind_radius),
            "num_signal_zones": uni(self.num_signal_zones),
            "signal_radius": uni(self.signal_radius),
        }
        if rng.random() < self.p_clusters:
            fields |= {
                "spawn_layout": "clusters",
                "num_clusters": uni(self.num_clusters),
                "cluster_radius": uni(self.cluster_radius),
            }
        # the whole roster arrives in time to be served (eta counts every roster patient):
        # the interval is capped so that the last spawn, a timer and two crossings of the
        # map fit the longest horizon
        lo, hi = self.horizon
        late = m - n_init  # patients spawned after the start, one per interval
        if late:
            interval = max(min(interval, (hi - t_max - 2 * size) // late), 1)
            fields["spawn_interval"] = interval
        fields["horizon"] = int(min(max(late * interval + t_max + 2 * size, lo), hi))
        return fields


def world_fields(k: int, dist: RandomWorlds | None = None) -> dict[str, Any]:
    """World ``k`` of the suite (``0 <= k < K``): its ``EnvConfig`` fields, the same on
    every machine (PCG64 on ``SeedSequence((WORLD_ENTROPY, k))``)."""
    from ceda.errors import ConfigError

    if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < K:
        raise ConfigError(f"random suite world {k!r} does not exist: choose 0..{K - 1}")
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence((WORLD_ENTROPY, k))))
    return (dist or RandomWorlds()).draw(rng)


def index_of(name: str) -> int | None:
    """``k`` for the scenario name ``random_k`` of the suite, else None."""
    return NAMES.index(name) if name in NAMES else None
