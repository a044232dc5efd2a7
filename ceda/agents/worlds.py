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

from ceda.config import PAPER_SCENARIOS, SCENARIOS, EnvConfig, RewardConfig, from_dict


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
        if rng.random() < self.p_clusters:
            fields |= {
                "spawn_layout": "clusters",
                "num_clusters": i(self.num_clusters),
                "cluster_radius": i(self.cluster_radius),
            }
        return EnvConfig(**fields, reward=reward)


def scenario_config(name: str, reward: RewardConfig, **over: Any) -> EnvConfig:
    """A named scenario with the training reward (evaluation metrics do not read it)."""
    return from_dict(EnvConfig, {**SCENARIOS[name], **over}).replace(reward=reward)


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
