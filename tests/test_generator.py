from __future__ import annotations

import numpy as np
import pytest

from ceda import ConfigError, EnvConfig, VecDroneDeliveryEnv
from ceda.env import PatientStatus
from ceda.env.generator import _connected, draw_roster, hazard_centres, make_obstacle_map
from ceda.planning import UNREACHABLE, GridGraph


def neighbour_share(grid: np.ndarray) -> float:
    """Mean number of obstacle 4-neighbours of an obstacle cell."""
    padded = np.pad(grid, 1)
    n = padded[:-2, 1:-1].astype(int) + padded[2:, 1:-1] + padded[1:-1, :-2] + padded[1:-1, 2:]
    return float(n[grid].mean())


def test_map_is_exact_connected_and_clustered():
    cfg = EnvConfig()
    clustered = make_obstacle_map(cfg, np.random.default_rng(0))
    uniform = make_obstacle_map(cfg.replace(obstacle_layout="uniform"), np.random.default_rng(0))
    for grid in (clustered, uniform):
        assert grid.sum() == 200
        assert _connected(~grid)
        for x, y in cfg.zones:
            assert not grid[y, x]
    assert neighbour_share(clustered) > 1.2 > neighbour_share(uniform)


def test_map_fixed_per_map_seed_across_episodes():
    env = VecDroneDeliveryEnv(2, EnvConfig(map_seed=3), seed=0)
    first = env.state.obstacles.copy()
    assert np.array_equal(first[0], first[1])
    env.reset(seed=99)
    assert np.array_equal(env.state.obstacles, first)
    other = VecDroneDeliveryEnv(1, EnvConfig(map_seed=4), seed=0)
    assert not np.array_equal(other.state.obstacles[0], first[0])


def test_impossible_obstacle_count_is_a_config_error():
    cfg = EnvConfig(
        width=5,
        height=5,
        num_obstacles=15,
        num_patients=2,
        n_init=1,
        landing_zones=((0, 0), (4, 4)),
    )
    with pytest.raises(ConfigError, match=r"env\.num_obstacles = 15 cannot be placed"):
        VecDroneDeliveryEnv(1, cfg, seed=0)


def test_roster_cells_distinct_free_and_not_landing_zones():
    cfg = EnvConfig()
    grid = make_obstacle_map(cfg, np.random.default_rng(0))
    for seed in range(20):
        r = draw_roster(cfg, grid, np.random.default_rng(seed))
        cells = [tuple(c) for c in r["cell"]]
        assert len(set(cells)) == len(cells)
        assert not any(grid[y, x] for x, y in cells)
        assert not set(cells) & set(cfg.zones)
        assert (r["theta_critical"] < r["theta_serious"] - cfg.theta_gap).all()
        for k, (lo, hi) in enumerate(cfg.decay_a):
            a = r["decay_a"][r["triage"] == k + 1]
            assert ((a >= lo) & (a <= hi)).all()


def test_decay_scale_multiplies_a():
    grid = make_obstacle_map(EnvConfig(), np.random.default_rng(0))
    base = draw_roster(EnvConfig(), grid, np.random.default_rng(5))
    fast = draw_roster(EnvConfig.scenario("fast_decay"), grid, np.random.default_rng(5))
    np.testing.assert_allclose(fast["decay_a"], 2 * base["decay_a"])


def test_paths_are_shortest_and_legal():
    grid = make_obstacle_map(EnvConfig(), np.random.default_rng(1))
    g = GridGraph(grid)
    rng = np.random.default_rng(0)
    free = np.flatnonzero(~grid.reshape(-1))
    src, dst = rng.choice(free, 30), rng.choice(free, 30)
    cells, valid = g.paths(src, dst)
    fields = g.distance_fields(dst)
    for p in range(30):
        path = cells[p][valid[p]]
        assert path[0] == src[p] and path[-1] == dst[p]
        assert len(path) - 1 == fields[p, src[p]] < UNREACHABLE
        ys, xs = np.divmod(path, 50)
        assert (np.abs(np.diff(xs)) + np.abs(np.diff(ys)) == 1).all()
        assert not grid.reshape(-1)[path].any()


def test_hazards_sit_on_paths_between_patients():
    cfg = EnvConfig()
    env = VecDroneDeliveryEnv(4, cfg, seed=2)
    s = env.state
    for world in range(4):
        graph = env.graphs[world]
        active = s.status[world] == PatientStatus.ACTIVE
        pc = s.roster.cell[world, active]
        pc = pc[:, 1] * 50 + pc[:, 0]
        dc = s.pos[world, :, 1] * 50 + s.pos[world, :, 0]
        fields = graph.distance_fields(pc)
        nearest = pc[np.argmin(fields[:, dc], axis=0)]
        cells, valid = graph.paths(np.r_[pc[:-1], dc], np.r_[pc[1:], nearest])
        on_path = set(cells[valid].tolist())
        centres = np.r_[s.wind_centres[world], s.signal_centres[world]]
        assert all(int(y * 50 + x) in on_path for x, y in centres)


def test_hazards_refresh_every_30_steps():
    env = VecDroneDeliveryEnv(1, EnvConfig(), seed=7)
    before = env.state.wind_centres.copy()
    history = []
    for _ in range(61):
        env.step(np.zeros((1, 2), int) + 2 * (env.state.t[:, None] % 2))  # shuttle
        history.append(env.state.wind_centres.copy())
    assert all(np.array_equal(h, before) for h in history[:29])
    assert not np.array_equal(history[29], before)  # refreshed at t = 30
    assert all(np.array_equal(h, history[29]) for h in history[29:59])


def test_hazard_fallback_without_patients():
    grid = make_obstacle_map(EnvConfig(), np.random.default_rng(0))
    g = GridGraph(grid)
    no = np.zeros((1, 2), bool)
    c = hazard_centres(
        g,
        np.zeros((1, 2), int),
        no,
        np.array([[0, 1]]),
        no,
        np.array([0, 1]),
        np.array([1], np.uint64),
        np.array([0]),
        4,
    )
    assert c.shape == (1, 4) and not grid.reshape(-1)[c].any()


def test_hazards_follow_the_way_home_without_patients():
    grid = np.zeros((10, 10), bool)
    g = GridGraph(grid)
    c = hazard_centres(
        g,
        np.zeros((1, 1), int),
        np.zeros((1, 1), bool),
        np.array([[99]]),
        np.array([[True]]),
        np.array([0]),
        np.array([5], np.uint64),
        np.array([30]),
        6,
    )
    ys, xs = np.divmod(c[0], 10)
    # the path from (9, 9) to (0, 0) runs down x = 9, then west along y = 0
    # (ties break in the order UP, DOWN, LEFT, RIGHT)
    assert all(x == 9 or y == 0 for x, y in zip(xs, ys))
