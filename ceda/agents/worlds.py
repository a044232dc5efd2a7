"""The distribution of worlds the token-set CEDA trains on, and the held-out grid.

A training round draws one world configuration (:meth:`WorldDistribution.sample`) and
plays ``num_envs`` episodes of it on training seeds, each on a freshly drawn map. The
ranges cover the hard suite and the paper's six scenarios; the generalization grid
(:data:`HELD_OUT`) changes one parameter at a time to a value outside them, so no training
episode ever met it (issue 16, part 2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ceda.config import (
    PAPER_SCENARIOS,
    EnvConfig,
    RewardConfig,
    from_dict,
    scenario_fields,
)


@dataclass(frozen=True)
class WorldDistribution:
    """Inclusive ranges (ints drawn uniformly, floats uniformly)."""

    num_drones: tuple[int, int] = (2, 6)
    num_patients: tuple[int, int] = (10, 32)
    size: tuple[int, int] = (36, 64)  # width = height
    obstacle_density: tuple[float, float] = (0.04, 0.09)
    n_init: tuple[int, int] = (2, 6)
    spawn_interval: tuple[int, int] = (10, 50)
    t_max: tuple[int, int] = (25, 60)
    p_clusters: float = 0.35  # share of worlds whose patients gather around incident sites
    num_clusters: tuple[int, int] = (2, 4)
    cluster_radius: tuple[int, int] = (3, 5)
    p_fail: tuple[float, float] = (0.0, 0.6)
    num_signal_zones: tuple[int, int] = (2, 6)
    signal_radius: tuple[int, int] = (2, 5)
    battery_capacity: tuple[float, float] = (55.0, 100.0)
    p_paper: float = 0.2  # share of rounds that play one of the paper's six scenarios
    # v2 (off in v1): a share of overloaded worlds, whose per-drone arrival interval
    # ``spawn_interval × N`` is drawn from ``overload_interval`` (the spawn interval is
    # that over N, clipped to ``spawn_interval``). v1 drew the two apart, so overload was
    # rare (2.5 % of draws have an interval <= 30; none of the shipped run's first 40
    # rounds did; `surge` has 20)
    p_overload: float = 0.0
    overload_interval: tuple[int, int] = (16, 30)
    # the fleet of an overloaded world (v3: 2-3, since with more drones the spawn
    # interval's floor of 10 steps keeps the per-drone interval above 30)
    overload_drones: tuple[int, int] | None = None
    # v2 (off in v1): a share of calm worlds, few patients with long timers arriving
    # slowly (`sparse_patients`-like, which v1 met only in its paper rounds)
    p_calm: float = 0.0
    calm_spawn_interval: tuple[int, int] = (60, 120)
    calm_t_max: tuple[int, int] = (100, 250)
    calm_num_patients: tuple[int, int] = (6, 12)

    def sample(self, rng: np.random.Generator, reward: RewardConfig) -> EnvConfig:
        def i(r: tuple[int, int]) -> int:
            return int(rng.integers(r[0], r[1] + 1))

        def f(r: tuple[float, float]) -> float:
            return float(rng.uniform(r[0], r[1]))

        if rng.random() < self.p_paper:
            name = PAPER_SCENARIOS[int(rng.integers(len(PAPER_SCENARIOS)))]
            return scenario_config(name, reward, randomize_map=True)
        size = i(self.size)
        fields: dict[str, Any] = {
            "width": size,
            "height": size,
            "num_obstacles": round(f(self.obstacle_density) * size * size),
            "randomize_map": True,
            "num_drones": i(self.num_drones),
            "num_patients": i(self.num_patients),
            "n_init": i(self.n_init),
            "spawn_interval": i(self.spawn_interval),
            "t_max": i(self.t_max),
            "p_fail": f(self.p_fail),
            "num_signal_zones": i(self.num_signal_zones),
            "signal_radius": i(self.signal_radius),
            "battery_capacity": f(self.battery_capacity),
        }
        if self.p_overload > 0.0 and rng.random() < self.p_overload:
            lo, hi = self.spawn_interval
            if self.overload_drones is not None:
                fields["num_drones"] = i(self.overload_drones)
            per = i(self.overload_interval) / fields["num_drones"]
            fields["spawn_interval"] = int(np.clip(round(per), lo, hi))
        elif self.p_calm > 0.0 and rng.random() < self.p_calm:
            fields |= {
                "spawn_interval": i(self.calm_spawn_interval),
                "t_max": i(self.calm_t_max),
                "num_patients": i(self.calm_num_patients),
            }
            fields["n_init"] = min(fields["n_init"], fields["num_patients"])
        if rng.random() < self.p_clusters:
            fields |= {
                "spawn_layout": "clusters",
                "num_clusters": i(self.num_clusters),
                "cluster_radius": i(self.cluster_radius),
            }
        return EnvConfig(**fields, reward=reward)


# named distributions (``ceda train-set --worlds NAME``); v1 trained the shipped network
DISTRIBUTIONS: dict[str, WorldDistribution] = {
    "v1": WorldDistribution(),
    "v2": WorldDistribution(p_overload=0.25, p_calm=0.12),
    # v1 plus overload only: v2 moved `surge` with its overloaded worlds, and its calm
    # ones did not show on validation seeds
    "v3": WorldDistribution(p_overload=0.35, overload_drones=(2, 3)),
}


def scenario_config(name: str, reward: RewardConfig, **over: Any) -> EnvConfig:
    """A named scenario with the training reward (evaluation metrics do not read it)."""
    return from_dict(EnvConfig, {**scenario_fields(name), **over}).replace(reward=reward)


# the generalization grid: each point changes one parameter of a base scenario to a value
# outside the training ranges above (name -> (base scenario, changed fields))
HELD_OUT: dict[str, tuple[str, dict[str, Any]]] = {
    "tight_deadlines": ("golden_hour", {"t_max": 18}),
    "faster_spawns": ("surge", {"spawn_interval": 6}),
    "heavier_loss": ("blackout", {"p_fail": 0.8}),
    "more_drones": ("wide_area", {"num_drones": 8}),
    "bigger_map": ("wide_area", {"width": 80, "height": 80, "num_obstacles": 510}),
    "tight_clusters": ("incident_clusters", {"t_max": 18, "spawn_interval": 8}),
}
