"""Start cells (SPEC §1, amended 2026-12-15): drones start off their landing zones."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ceda import ConfigError, EnvConfig, VecDroneDeliveryEnv
from ceda.config import apply_overrides
from ceda.env.generator import _connected, draw_roster, make_obstacle_map

LAND = 4


def test_default_start_cells_are_specs():
    cfg = EnvConfig()
    assert cfg.starts == ((12, 12), (37, 37))
    assert EnvConfig(num_drones=4).starts == ((12, 12), (37, 37), (12, 37), (37, 12))
    env = VecDroneDeliveryEnv(2, cfg, seed=0)
    assert (env.state.pos == np.array([[12, 12], [37, 37]])[None]).all()


def test_default_start_cells_distinct_and_off_zones_for_any_fleet():
    for n in range(1, 9):
        for w, h in ((50, 50), (12, 12), (30, 20)):
            cfg = EnvConfig(width=w, height=h, num_drones=n, num_obstacles=20)
            starts, zones = cfg.starts, cfg.zones
            assert len(set(starts)) == n
            assert not set(starts) & set(zones)
            assert all(0 <= x < w and 0 <= y < h for x, y in starts)


def test_landing_at_step_zero_is_invalid_with_start_cells():
    env = VecDroneDeliveryEnv(1, EnvConfig(), seed=0, autoreset=False)
    res = env.step(np.full((1, 2), LAND))
    assert not env.state.landed.any()
    assert env.state.invalid_landings[0] == 2  # one per drone
    assert not res.terminated[0]


def test_zones_reading_starts_on_the_zone_and_can_land_at_once():
    cfg = EnvConfig(start_cells="zones")
    assert cfg.starts == cfg.zones
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    assert (env.state.pos[0] == np.array(cfg.zones)).all()
    res = env.step(np.full((1, 2), LAND))
    assert env.state.landed[0].all() and res.terminated[0]


def test_explicit_start_cells_and_override():
    cfg = apply_overrides(EnvConfig(), ["env.start_cells=[[5, 6], [40, 41]]"], "env")
    assert cfg.starts == ((5, 6), (40, 41))
    env = VecDroneDeliveryEnv(1, cfg, seed=3)
    assert env.state.pos[0].tolist() == [[5, 6], [40, 41]]
    assert apply_overrides(EnvConfig(), ["env.start_cells=zones"], "env").starts == cfg.zones
    # a drone may start on its own zone
    assert EnvConfig(start_cells=((2, 2), (30, 30))).starts == ((2, 2), (30, 30))


@pytest.mark.parametrize(
    "value, message",
    [
        (((1, 1),), r"env\.start_cells has 1 entries, but env\.num_drones = 2"),
        (((1, 1), (50, 3)), r"env\.start_cells\[1\]\.x = 50 is out of range"),
        (((1, -1), (5, 3)), r"env\.start_cells\[0\]\.y = -1 is out of range"),
        (((4, 4), (4, 4)), r"env\.start_cells = .* must be distinct"),
        (((47, 47), (5, 5)), r"env\.start_cells\[0\] = \[47, 47\] is drone 1's landing zone"),
        (((1, 2, 3), (5, 5)), r"env\.start_cells\[0\] = \(1, 2, 3\) must be an \(x, y\) pair"),
        ("home", r"env\.start_cells = 'home' is not allowed"),
    ],
)
def test_bad_start_cells_name_field_and_value(value, message):
    with pytest.raises(ConfigError, match=message):
        EnvConfig(start_cells=value)


def test_bad_start_cells_from_yaml_data():
    with pytest.raises(ConfigError, match=r"env\.start_cells"):
        EnvConfig.from_dict({"start_cells": "home"})


@settings(max_examples=40, deadline=None)
@given(
    map_seed=st.integers(0, 10_000),
    layout=st.sampled_from(["clustered", "uniform"]),
    cells=st.lists(
        st.tuples(st.integers(0, 29), st.integers(0, 29)), min_size=3, max_size=3, unique=True
    ),
)
def test_generator_keeps_start_cells_free_and_connected(map_seed, layout, cells):
    zones = ((0, 0), (29, 29), (0, 29))
    starts = tuple(c if c not in zones else ((c[0] + 1) % 30, c[1]) for c in cells)
    if len(set(starts)) < 3 or set(starts) & set(zones):
        return
    cfg = EnvConfig(
        width=30,
        height=30,
        num_obstacles=150,
        num_drones=3,
        landing_zones=zones,
        start_cells=starts,
        obstacle_layout=layout,
        num_patients=8,
    )
    grid = make_obstacle_map(cfg, np.random.default_rng(map_seed))
    assert grid.sum() == 150
    assert not any(grid[y, x] for x, y in starts)
    assert _connected(~grid)  # so every start cell reaches every landing zone
    roster = draw_roster(cfg, grid, np.random.default_rng(map_seed))
    assert not {tuple(c) for c in roster["cell"]} & set(starts)


def test_zones_reading_keeps_the_earlier_map():
    """With `start_cells: zones` the generator protects the same cells as before the
    amendment, so a map seed draws the map it drew then; default start cells change it."""
    zones_map = make_obstacle_map(EnvConfig(start_cells="zones"), np.random.default_rng(0))
    default_map = make_obstacle_map(EnvConfig(), np.random.default_rng(0))
    explicit_same = make_obstacle_map(
        EnvConfig(start_cells=((2, 2), (47, 47))), np.random.default_rng(0)
    )
    assert np.array_equal(zones_map, explicit_same)
    assert not np.array_equal(zones_map, default_map)
