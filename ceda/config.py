"""Typed, validated configuration of the world (SPEC §1–§4).

Every constant of the simulation lives here with its SPEC default; nothing else in the
package hard-codes one. Configs are frozen dataclasses validated at construction: a bad
value raises :class:`ceda.ConfigError` naming the field, the value and the allowed range.

Configs round-trip through plain dicts and YAML, and accept dotted overrides such as
``env.p_fail=0.6`` (see :func:`apply_overrides`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tempfile
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from ceda import random_suite
from ceda.errors import ConfigError

T = TypeVar("T")

Range = tuple[float, float]


SPAWN_LAYOUTS = ("uniform", "clusters")


def _check_range(name: str, value: float, low: float, high: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} = {value!r} must be a number in [{low}, {high}]")
    if not (low <= value <= high) or math.isnan(value):
        raise ConfigError(f"{name} = {value!r} is out of range: allowed [{low}, {high}]")


def _check_int(name: str, value: int, low: int, high: float = math.inf) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{name} = {value!r} must be an integer in [{low}, {high}]")
    if not (low <= value <= high):
        raise ConfigError(f"{name} = {value!r} is out of range: allowed [{low}, {high}]")


def _check_interval(name: str, value: Range, low: float, high: float) -> None:
    if len(value) != 2:
        raise ConfigError(f"{name} = {value!r} must be a pair [low, high]")
    _check_range(f"{name}[0]", value[0], low, high)
    _check_range(f"{name}[1]", value[1], low, high)
    if value[0] > value[1]:
        raise ConfigError(f"{name} = {list(value)!r} must satisfy low <= high")


@dataclass(frozen=True)
class RewardConfig:
    """Reward constants of SPEC §4 (per drone, per step)."""

    step: float = 0.05  # δ, time penalty
    clean: float = 0.02  # β, bonus on a cell with neither wind nor low signal
    shaping: float = 0.5  # Λ, weight of D_{t-1} - D_t
    wind: float = 0.3  # γ_w
    signal: float = 0.3  # γ_s
    low_battery: float = 0.5  # γ_b
    closeness: float = 0.5  # C
    close_radius: int = 4  # r_close, Manhattan distance (strict <)
    step_clip: float = 1.0  # δ_max
    goal: float = 100.0  # R_goal
    crash: float = 50.0  # R_crash
    battery_depleted: float = 200.0  # R_bat
    land: float = 100.0  # R_land
    invalid_land: float = 2.0  # R_invalid
    death: float = 100.0  # P_death, split over all drones
    abandon: float = 0.0  # per patient unserved at an early termination (0: the paper)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "close_radius":
                _check_int(f"reward.{f.name}", value, 0)
            else:
                _check_range(f"reward.{f.name}", value, 0.0, math.inf)


@dataclass(frozen=True)
class EnvConfig:
    """The world of one episode (SPEC §1–§3). Units: cells, steps, battery units."""

    # grid and map
    width: int = 50
    height: int = 50
    num_obstacles: int = 200
    obstacle_layout: Literal["clustered", "uniform"] = "clustered"
    map_seed: int = 0
    randomize_map: bool = False
    # drones
    num_drones: int = 2
    landing_zones: tuple[tuple[int, int], ...] | None = None  # None: default corners
    # where each drone is at reset (SPEC §1, amended 2026-12-15): None = each landing zone
    # moved 10 cells toward the grid centre; "zones" = on its landing zone (the old reading)
    start_cells: tuple[tuple[int, int], ...] | Literal["zones"] | None = None
    # episode and patients
    horizon: int = 800
    num_patients: int = 8  # M, the roster size
    n_init: int = 4
    spawn_interval: int = 75
    # where roster patients appear: "uniform" over the free cells (SPEC §1), or "clusters"
    # around ``num_clusters`` incident sites drawn per episode, each patient within
    # ``cluster_radius`` cells (Chebyshev) of its site (beyond the paper; the hard suite)
    spawn_layout: Literal["uniform", "clusters"] = "uniform"
    num_clusters: int = 3
    cluster_radius: int = 4
    t_max: int = 250
    triage_probs: tuple[float, float, float] = (1 / 3, 1 / 3, 1 / 3)
    decay_a: tuple[Range, Range, Range] = ((0.02, 0.05), (0.05, 0.10), (0.10, 0.20))
    decay_b: tuple[Range, Range, Range] = ((3.0, 5.0), (2.0, 3.5), (1.0, 2.5))
    decay_rate_scale: float = 1.0  # multiplies every a_i (fast/slow decay scenarios)
    theta_serious: Range = (0.40, 0.70)
    theta_critical: Range = (0.10, 0.30)
    theta_gap: float = 0.05  # θ_critical < θ_serious - theta_gap
    # battery
    battery_capacity: float = 100.0
    initial_battery: float = 1.0  # fraction of capacity at reset
    drain_base: float = 0.1
    drain_wind: float = 0.3
    low_battery: float = 20.0  # b_low, battery units
    # hazards
    num_wind_zones: int = 3
    wind_radius: int = 2
    p_wind: float = 0.2
    num_signal_zones: int = 3
    signal_radius: int = 2
    p_fail: float = 0.3
    hazard_refresh: int = 30
    # observation and reward
    view_radius: int = 2  # local windows are (2r+1) x (2r+1)
    monotone_delivery: bool = True
    alpha: float = 0.5  # J = αU + (1-α)η
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        view = 2 * _int(self, "view_radius", 1) + 1
        _check_int("env.width", self.width, view, 1024)
        _check_int("env.height", self.height, view, 1024)
        _check_int("env.num_drones", self.num_drones, 1, 64)
        _check_int("env.num_patients", self.num_patients, 1, 256)
        _check_int("env.n_init", self.n_init, 0, self.num_patients)
        cells = self.width * self.height
        max_obstacles = cells - self.num_drones - self.num_patients
        _check_int("env.num_obstacles", self.num_obstacles, 0, max(0, max_obstacles))
        if self.obstacle_layout not in ("clustered", "uniform"):
            raise ConfigError(
                f"env.obstacle_layout = {self.obstacle_layout!r} is not allowed: "
                "choose 'clustered' or 'uniform'"
            )
        _check_int("env.map_seed", self.map_seed, 0, 2**63 - 1)
        _check_bool("env.randomize_map", self.randomize_map)
        _check_bool("env.monotone_delivery", self.monotone_delivery)
        _check_int("env.horizon", self.horizon, 1, 10**7)
        _check_int("env.spawn_interval", self.spawn_interval, 1, 10**7)
        _check_int("env.t_max", self.t_max, 1, 10**7)
        if self.spawn_layout not in SPAWN_LAYOUTS:
            raise ConfigError(
                f"env.spawn_layout = {self.spawn_layout!r} is not allowed: "
                f"choose one of {', '.join(map(repr, SPAWN_LAYOUTS))}"
            )
        _check_int("env.num_clusters", self.num_clusters, 1, 64)
        _check_int("env.cluster_radius", self.cluster_radius, 0, max(self.width, self.height))
        if len(self.triage_probs) != 3:
            raise ConfigError(f"env.triage_probs = {self.triage_probs!r} must have 3 entries")
        for i, p in enumerate(self.triage_probs):
            _check_range(f"env.triage_probs[{i}]", p, 0.0, 1.0)
        if abs(sum(self.triage_probs) - 1.0) > 1e-6:
            raise ConfigError(f"env.triage_probs = {list(self.triage_probs)!r} must sum to 1")
        for name in ("decay_a", "decay_b"):
            ranges = getattr(self, name)
            if len(ranges) != 3:
                raise ConfigError(f"env.{name} = {ranges!r} must hold 3 [low, high] ranges")
            for i, r in enumerate(ranges):
                _check_interval(f"env.{name}[{i}]", r, 0.0, 1e3)
        _check_range("env.decay_rate_scale", self.decay_rate_scale, 0.0, 1e3)
        _check_interval("env.theta_serious", self.theta_serious, 0.0, 1.0)
        _check_interval("env.theta_critical", self.theta_critical, 0.0, 1.0)
        _check_range("env.theta_gap", self.theta_gap, 0.0, 1.0)
        if self.theta_critical[0] >= self.theta_serious[1] - self.theta_gap:
            raise ConfigError(
                f"env.theta_critical = {list(self.theta_critical)!r} can never satisfy "
                f"θ_critical < θ_serious - {self.theta_gap} with env.theta_serious = "
                f"{list(self.theta_serious)!r}"
            )
        _check_range("env.battery_capacity", self.battery_capacity, 1e-9, 1e9)
        _check_range("env.initial_battery", self.initial_battery, 1e-9, 1.0)
        _check_range("env.drain_base", self.drain_base, 0.0, 1e9)
        _check_range("env.drain_wind", self.drain_wind, 0.0, 1e9)
        _check_range("env.low_battery", self.low_battery, 0.0, self.battery_capacity)
        _check_int("env.num_wind_zones", self.num_wind_zones, 0, 1000)
        _check_int("env.num_signal_zones", self.num_signal_zones, 0, 1000)
        _check_int("env.wind_radius", self.wind_radius, 0, 1000)
        _check_int("env.signal_radius", self.signal_radius, 0, 1000)
        _check_range("env.p_wind", self.p_wind, 0.0, 1.0)
        _check_range("env.p_fail", self.p_fail, 0.0, 1.0)
        _check_int("env.hazard_refresh", self.hazard_refresh, 1, 10**7)
        _check_range("env.alpha", self.alpha, 0.0, 1.0)
        if not isinstance(self.reward, RewardConfig):
            raise ConfigError(f"env.reward = {self.reward!r} must be a RewardConfig")
        self._check_landing_zones()
        self._check_start_cells()

    def _check_landing_zones(self) -> None:
        zones = self.landing_zones
        if zones is None:
            default_landing_zones(self.num_drones, self.width, self.height)  # raises if too many
            return
        self._check_cells("landing_zones", zones)

    def _check_cells(self, name: str, cells: tuple[tuple[int, int], ...]) -> None:
        """One in-grid (x, y) cell per drone, all distinct (``env.<name>``)."""
        if len(cells) != self.num_drones:
            raise ConfigError(
                f"env.{name} has {len(cells)} entries, but env.num_drones = "
                f"{self.num_drones}: give one (x, y) cell per drone"
            )
        for i, cell in enumerate(cells):
            if len(cell) != 2:
                raise ConfigError(f"env.{name}[{i}] = {cell!r} must be an (x, y) pair")
            _check_int(f"env.{name}[{i}].x", cell[0], 0, self.width - 1)
            _check_int(f"env.{name}[{i}].y", cell[1], 0, self.height - 1)
        if len(set(map(tuple, cells))) != len(cells):
            raise ConfigError(f"env.{name} = {cells!r} must be distinct cells")

    def _check_start_cells(self) -> None:
        starts = self.start_cells
        if starts is None or starts == "zones":
            return
        if isinstance(starts, str):
            raise ConfigError(
                f"env.start_cells = {starts!r} is not allowed: give one (x, y) cell per drone, "
                "'zones', or null for the default"
            )
        self._check_cells("start_cells", starts)
        zones = self.zones
        for i, cell in enumerate(starts):
            for j, zone in enumerate(zones):
                if j != i and tuple(cell) == zone:
                    raise ConfigError(
                        f"env.start_cells[{i}] = {list(cell)!r} is drone {j}'s landing zone: "
                        "a drone may start on its own zone only"
                    )

    # derived quantities -------------------------------------------------------------

    @property
    def zones(self) -> tuple[tuple[int, int], ...]:
        """Landing zone of each drone, ``(x, y)``."""
        if self.landing_zones is not None:
            return tuple((int(x), int(y)) for x, y in self.landing_zones)
        return default_landing_zones(self.num_drones, self.width, self.height)

    @property
    def starts(self) -> tuple[tuple[int, int], ...]:
        """Start cell of each drone at reset, ``(x, y)`` (SPEC §1)."""
        if self.start_cells == "zones":
            return self.zones
        if self.start_cells is not None:
            return tuple((int(x), int(y)) for x, y in self.start_cells)
        return default_start_cells(self.zones, self.width, self.height)

    @property
    def view_size(self) -> int:
        return 2 * self.view_radius + 1

    @property
    def obs_dim(self) -> int:
        """Per-drone observation length: ``9 + 7 M + 3 (2r+1)²`` (140 by default)."""
        return 9 + 7 * self.num_patients + 3 * self.view_size**2

    # construction helpers -----------------------------------------------------------

    @classmethod
    def scenario(cls, name: str, **overrides: Any) -> EnvConfig:
        """A named scenario of SPEC §7 (``baseline``, ``fast_decay``, ...)."""
        data = {**scenario_fields(name), **overrides}
        fit_roster(data, set(overrides))
        return from_dict(cls, data, prefix="env")

    def replace(self, **changes: Any) -> EnvConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EnvConfig:
        return from_dict(cls, data, prefix="env")

    def save_yaml(self, path: str | os.PathLike[str]) -> None:
        write_text_atomic(path, yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def load_yaml(cls, path: str | os.PathLike[str]) -> EnvConfig:
        return cls.from_dict(load_yaml_mapping(path))


def _int(cfg: EnvConfig, name: str, low: int) -> int:
    value = getattr(cfg, name)
    _check_int(f"env.{name}", value, low, 64)
    return value


def _check_bool(name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{name} = {value!r} must be true or false")


def default_landing_zones(n: int, width: int, height: int) -> tuple[tuple[int, int], ...]:
    """Corners inset by 2 cells (SPEC: (2, 2) and (47, 47) for two drones on 50 × 50),
    then further cells along the diagonals for larger fleets."""
    inset = 2 if min(width, height) >= 10 else 0
    lo_x, hi_x, lo_y, hi_y = inset, width - 1 - inset, inset, height - 1 - inset
    corners = [(lo_x, lo_y), (hi_x, hi_y), (lo_x, hi_y), (hi_x, lo_y)]
    zones: list[tuple[int, int]] = []
    k = 0
    while len(zones) < n:
        base = corners[k % 4]
        step = k // 4
        sx = 1 if base[0] == lo_x else -1
        sy = 1 if base[1] == lo_y else -1
        cell = (base[0] + sx * 2 * step, base[1] + sy * 2 * step)
        if 0 <= cell[0] < width and 0 <= cell[1] < height and cell not in zones:
            zones.append(cell)
        elif step > width + height:
            raise ConfigError(f"env.num_drones = {n} is too many for a {width}x{height} grid")
        k += 1
    return tuple(zones)


START_OFFSET = 10  # cells a default start cell lies from its landing zone, toward the centre


def default_start_cells(
    zones: tuple[tuple[int, int], ...], width: int, height: int
) -> tuple[tuple[int, int], ...]:
    """Each landing zone moved ``START_OFFSET`` cells toward the grid centre on both axes,
    never past it (SPEC §1: (12, 12) and (37, 37) on 50 × 50). A cell already taken by a
    zone or an earlier start moves to the nearest free one (Manhattan ring, fixed order),
    so small grids and large fleets still get distinct start cells off every zone."""
    taken = set(zones)
    starts: list[tuple[int, int]] = []
    cx, cy = (width - 1) / 2, (height - 1) / 2
    for x, y in zones:
        sx = x + int(math.copysign(min(START_OFFSET, int(abs(cx - x))), cx - x))
        sy = y + int(math.copysign(min(START_OFFSET, int(abs(cy - y))), cy - y))
        cell = _nearest_free((sx, sy), taken, width, height)
        taken.add(cell)
        starts.append(cell)
    return tuple(starts)


def _nearest_free(
    cell: tuple[int, int], taken: set[tuple[int, int]], width: int, height: int
) -> tuple[int, int]:
    for r in range(width + height):
        for dx in range(-r, r + 1):
            for dy in sorted({r - abs(dx), abs(dx) - r}):
                c = (cell[0] + dx, cell[1] + dy)
                if 0 <= c[0] < width and 0 <= c[1] < height and c not in taken:
                    return c
    raise ConfigError(f"env.num_drones = {len(taken)} leaves no free start cell")


# Named scenarios of SPEC §7 (differences from the defaults).
SCENARIOS: dict[str, dict[str, Any]] = {
    "baseline": {},
    "high_network_stress": {"p_fail": 0.6, "num_signal_zones": 5},
    "fast_decay": {"decay_rate_scale": 2.0},
    "slow_decay": {"decay_rate_scale": 0.5},
    "dense_patients": {"n_init": 6, "spawn_interval": 40},
    "sparse_patients": {"n_init": 2, "spawn_interval": 120},
    # application-load levels of the cross-layer stress grid
    "light_load": {"n_init": 2, "spawn_interval": 120, "decay_rate_scale": 0.5},
    "heavy_load": {"n_init": 6, "spawn_interval": 40, "decay_rate_scale": 2.0},
    # a small world where a few CPU minutes of training show learning (tests, ablations)
    "small": {
        "width": 12,
        "height": 12,
        "num_obstacles": 8,
        "num_patients": 4,
        "n_init": 4,
        "horizon": 100,
        "t_max": 100,
        "num_wind_zones": 1,
        "num_signal_zones": 1,
    },
}
PAPER_SCENARIOS = (
    "baseline",
    "high_network_stress",
    "fast_decay",
    "slow_decay",
    "dense_patients",
    "sparse_patients",
)
# The hard suite (beyond the paper, docs/benchmark.md): worlds the planners do not solve.
# Designed on calibration seeds 1000-1029 (redesigned on 1000-1019 against the anticipating
# planners, 2026-12-22); reported on evaluation seeds 0-99.
HARD = {
    # short deadlines, spawns spread in time: where a drone waits decides whether the next
    # patient can be reached at all (timers 30 -> 25 on 2026-12-22, issue 25: with drones
    # waiting where demand is expected the online planners came within 0.03 of the oracle)
    "golden_hour": {
        "width": 40,
        "height": 40,
        "num_obstacles": 128,
        "num_patients": 20,
        "n_init": 2,
        "spawn_interval": 30,
        "t_max": 25,
    },
    # demand above what the fleet can serve: whom to serve first decides η
    "surge": {"num_patients": 32, "n_init": 6, "spawn_interval": 10, "t_max": 40},
    # patients around incident sites drawn per episode, more sites than drones (3 sites and
    # timers of 25 until 2026-12-22, issue 25: four drones waiting at the sites seen so far
    # served them all, as the oracle did)
    "incident_clusters": {
        "num_drones": 4,
        "num_patients": 28,
        "n_init": 2,
        "spawn_interval": 20,
        "t_max": 15,
        "spawn_layout": "clusters",
        "num_clusters": 6,
        "cluster_radius": 4,
    },
    # a larger map, more drones, batteries that do not cover a full sweep (timers 32 -> 20
    # on 2026-12-22, issue 25: the relocating planners came within 0.03 of the oracle)
    "wide_area": {
        "width": 64,
        "height": 64,
        "num_obstacles": 330,
        "num_drones": 6,
        "num_patients": 24,
        "n_init": 4,
        "spawn_interval": 25,
        "t_max": 20,
        "battery_capacity": 55.0,
    },
    # heavy command loss in wide low-signal zones
    "blackout": {
        "num_patients": 16,
        "n_init": 3,
        "spawn_interval": 40,
        "t_max": 50,
        "p_fail": 0.6,
        "num_signal_zones": 6,
        "signal_radius": 5,
    },
}
SCENARIOS.update(HARD)
HARD_SCENARIOS = tuple(HARD)
# suite name -> its scenarios, in table order (`ceda evaluate --suite`)
SUITES: dict[str, tuple[str, ...]] = {
    "paper": PAPER_SCENARIOS,
    "hard": HARD_SCENARIOS,
    # K worlds drawn from what users configure, random_00 ... (ceda/random_suite.py)
    "random": random_suite.NAMES,
}


def scenario_fields(name: str) -> dict[str, Any]:
    """The fields a named scenario sets: SPEC §7's, the hard suite's, or the random suite's
    ``random_k`` (drawn, the same everywhere)."""
    if name in SCENARIOS:
        return dict(SCENARIOS[name])
    k = random_suite.index_of(name)
    if k is not None:
        return random_suite.world_fields(k)
    raise ConfigError(
        f"scenario = {name!r} is unknown: choose one of {', '.join(SCENARIOS)}, or "
        f"{random_suite.NAMES[0]} ... {random_suite.NAMES[-1]} (the random suite)"
    )


# ----------------------------------------------------------------------------------
# Generic dataclass <-> dict / YAML / overrides


def to_dict(obj: Any) -> Any:
    """A plain-data (YAML/JSON-safe) view of a config dataclass."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def from_dict(cls: type[T], data: Mapping[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys by name."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix or cls.__name__} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else str(key)
        if key not in names:
            raise ConfigError(
                f"unknown config key {full!r}: allowed keys are {', '.join(sorted(names))}"
            )
        kwargs[key] = _coerce(full, value, hints[key])
    try:
        return cls(**kwargs)
    except TypeError as exc:  # pragma: no cover - defensive
        raise ConfigError(f"{prefix or cls.__name__}: {exc}") from None


def _coerce(name: str, value: Any, tp: Any) -> Any:
    """Convert YAML data to the annotated type, or raise ConfigError."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return from_dict(tp, value, prefix=name)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(name, value, arg)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{name} = {value!r} has the wrong type")
    if origin is Literal:
        if value not in args:
            allowed = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{name} = {value!r} is not allowed: choose one of {allowed}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} = {value!r} must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{name}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{name} = {value!r} must have {len(args)} entries")
        return tuple(_coerce(f"{name}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} = {value!r} must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{name} = {value!r} must be an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} = {value!r} must be a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} = {value!r} must be a string")
        return value
    return value


_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def parse_override(text: str) -> tuple[str, Any]:
    """``"env.p_fail=0.6"`` -> ``("env.p_fail", 0.6)``; the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key=value (e.g. env.p_fail=0.6)")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    if isinstance(value, str) and _FLOAT.fullmatch(value.strip()):
        value = float(value)  # YAML 1.1 reads "1e-3" as a string; users mean the number
    return key, value


def apply_overrides(obj: T, overrides: Iterable[str] | Mapping[str, Any], prefix: str = "") -> T:
    """Return a copy of config ``obj`` with dotted-key overrides applied and validated.

    ``prefix`` is the name of ``obj`` in dotted keys (``"env"`` for an EnvConfig), so
    ``apply_overrides(env_cfg, ["env.p_fail=0.6"], prefix="env")`` works.
    """
    items = overrides.items() if isinstance(overrides, Mapping) else map(parse_override, overrides)
    data = to_dict(obj)
    changed: set[str] = set()
    for key, value in items:
        parts = key.split(".")
        if prefix:
            if parts[0] != prefix:
                raise ConfigError(f"unknown config key {key!r}: keys here start with {prefix!r}.")
            parts = parts[1:]
        if not parts:
            raise ConfigError(f"override key {key!r} names no field")
        node = data
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part) if isinstance(node, dict) else None
            if not isinstance(child, dict):
                path = ".".join([prefix, *parts[: depth + 1]] if prefix else parts[: depth + 1])
                raise ConfigError(f"unknown config key {key!r}: {path!r} has no sub-fields")
            node = child
        if parts[-1] not in node:
            allowed = ", ".join(sorted(node))
            raise ConfigError(f"unknown config key {key!r}: allowed keys here are {allowed}")
        node[parts[-1]] = value
        changed.add(".".join(parts))
    if isinstance(obj, EnvConfig):
        fit_roster(data, changed)
    return from_dict(type(obj), data, prefix=prefix)


def fit_roster(data: dict[str, Any], changed: set[str]) -> None:
    """A roster size given without ``n_init`` caps the ``n_init`` it inherits (from a
    scenario or a file): ``--set env.num_patients=4`` on ``dense_patients`` (N_init 6)
    starts with all 4 active instead of failing. Both given and inconsistent stays an
    error."""
    m, n_init = data.get("num_patients"), data.get("n_init")
    given = "num_patients" in changed and "n_init" not in changed
    ints = all(isinstance(v, int) and not isinstance(v, bool) for v in (m, n_init))
    if given and ints and n_init > m >= 0:
        data["n_init"] = m


def load_yaml_mapping(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config file {str(p)!r} is a folder, not a YAML file")
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    try:
        data = yaml.safe_load(p.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {str(p)!r} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(p)!r} must hold a mapping at the top level")
    return data


def load_env_yaml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The env fields of a YAML file: its ``env:`` section (``ceda config --out``, a
    preset), or the whole file when it has none (bare env fields)."""
    data = load_yaml_mapping(path)
    if "env" not in data:
        return data
    env = data["env"]
    if not isinstance(env, dict):
        # `env:` with nothing (or not a mapping) under it; often fields left unindented
        raise ConfigError(
            f"config file {str(path)!r}: 'env:' must hold a mapping of env fields, got "
            f"{env!r} (indent the fields under it, or drop the line)"
        )
    return env


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and rename (never a torn file)."""
    write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    # mkstemp creates 0600; give the file the permissions a plain open() would
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
