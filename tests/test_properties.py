"""Hypothesis property tests: invariants of the world over random configs and actions."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ceda import EnvConfig, VecDroneDeliveryEnv
from ceda.env import PatientStatus
from ceda.env.generator import _connected


@st.composite
def configs(draw) -> EnvConfig:
    w = draw(st.integers(5, 14))
    h = draw(st.integers(5, 14))
    n = draw(st.integers(1, 3))
    m = draw(st.integers(1, 5))
    cells = w * h
    return EnvConfig(
        width=w,
        height=h,
        num_drones=n,
        num_patients=m,
        n_init=draw(st.integers(0, m)),
        spawn_interval=draw(st.integers(1, 15)),
        t_max=draw(st.integers(5, 60)),
        horizon=draw(st.integers(5, 80)),
        num_obstacles=draw(st.integers(0, cells // 4)),
        obstacle_layout=draw(st.sampled_from(["clustered", "uniform"])),
        map_seed=draw(st.integers(0, 1000)),
        randomize_map=draw(st.booleans()),
        num_wind_zones=draw(st.integers(0, 3)),
        num_signal_zones=draw(st.integers(0, 3)),
        wind_radius=draw(st.integers(0, 2)),
        signal_radius=draw(st.integers(0, 2)),
        p_fail=draw(st.floats(0, 1)),
        p_wind=draw(st.floats(0, 1)),
        hazard_refresh=draw(st.integers(1, 10)),
        drain_base=draw(st.floats(0, 3)),
        drain_wind=draw(st.floats(0, 5)),
        monotone_delivery=draw(st.booleans()),
        decay_rate_scale=draw(st.sampled_from([0.5, 1.0, 2.0, 10.0])),
        start_cells=draw(st.sampled_from([None, "zones"])),
    )


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cfg=configs(), seed=st.integers(0, 2**31), action_seed=st.integers(0, 2**31))
def test_world_invariants(cfg: EnvConfig, seed: int, action_seed: int) -> None:
    b = 3
    env = VecDroneDeliveryEnv(b, cfg, seed=seed, autoreset=True)
    s = env.state
    p = cfg.view_radius
    rng = np.random.default_rng(action_seed)
    space_ok = lambda o: np.isfinite(o).all() and (o >= -1).all() and (o <= 1).all()  # noqa: E731
    assert space_ok(env.observations)
    assert (s.pos == np.asarray(cfg.starts)[None]).all()  # every drone on its start cell
    for world in range(b):
        grid = s.obstacles[world, p : p + cfg.height, p : p + cfg.width]
        assert grid.sum() == cfg.num_obstacles
        assert _connected(~grid)
        assert not any(grid[y, x] for x, y in cfg.zones + cfg.starts)
    episodes = 0
    for _ in range(cfg.horizon + 5):
        pos_before, battery_before, landed_before = s.pos.copy(), s.battery.copy(), s.landed.copy()
        status_before = s.status.copy()
        weight_before = s.weight.copy()
        t_before = s.t.copy()
        res = env.step(rng.integers(0, 5, size=(b, cfg.num_drones)))
        done = res.info["episode_done"]
        live = ~done  # worlds that did not restart this step
        final = res.info.get("final_obs", res.obs)
        assert space_ok(res.obs) and space_ok(final)
        assert np.isfinite(res.reward).all()
        # positions: on the grid, never on an obstacle (checked on the final state)
        pos = s.pos
        assert ((pos >= 0) & (pos < [cfg.width, cfg.height])).all()
        bi = np.arange(b)[:, None]
        assert not s.obstacles[bi, pos[..., 1] + p, pos[..., 0] + p].any()
        # each step moves a drone at most one cell; a landed drone never moves
        step_len = np.abs(pos - pos_before).sum(-1)
        assert (step_len[live] <= 1).all()
        assert (step_len[live][landed_before[live]] == 0).all()
        # batteries never rise within an episode, never go negative
        assert (s.battery[live] <= battery_before[live] + 1e-12).all()
        assert (s.battery >= 0).all()
        assert (s.landed[live] >= landed_before[live]).all()
        # patient status moves forward only; weights never fall, never below triage
        assert (s.status[live] >= status_before[live]).all()
        terminal = (status_before == PatientStatus.DELIVERED) | (
            status_before == PatientStatus.EXPIRED
        )
        assert (s.status[live][terminal[live]] == status_before[live][terminal[live]]).all()
        assert (s.weight[live] >= weight_before[live]).all()
        assert (s.weight >= s.roster.triage).all() and (s.weight <= 3).all()
        assert np.isin(s.status, [0, 1, 2, 3]).all()
        assert (s.t[live] == t_before[live] + 1).all()
        # active patients sit on distinct cells
        for world in range(b):
            active = s.status[world] == PatientStatus.ACTIVE
            cells = s.roster.cell[world, active]
            assert len({tuple(c) for c in cells}) == len(cells)
        for world in np.flatnonzero(done):
            rec = res.info["metrics"][world]
            episodes += 1
            assert rec["delivered"] + rec["unserved"] == cfg.num_patients
            assert (
                sum(rec[f"delivered_w{c}"] + rec[f"unserved_w{c}"] for c in (1, 2, 3))
                == cfg.num_patients
            )
            assert 0.0 <= rec["utilization"] <= 1.0
            assert rec["eta"] is None or 0.0 <= rec["eta"] <= 1.0
            assert rec["jain_fairness"] is None or 0.0 < rec["jain_fairness"] <= 1.0 + 1e-12
            assert rec["steps"] <= cfg.horizon
            assert rec["spawned"] <= cfg.num_patients
    assert episodes >= b  # every world finished at least one episode within horizon + 5 steps
