"""Shared helpers: small worlds whose state tests set by hand."""

from __future__ import annotations

import numpy as np
import pytest

from ceda import EnvConfig
from ceda.env import PatientStatus, VecDroneDeliveryEnv


def quiet_config(**overrides) -> EnvConfig:
    """A 10 × 10 world with no obstacles and no hazards (rules are then set by hand).

    Drones start on their landing zones here (``start_cells: zones``), the hand-set
    fixture the rule tests were written on; the default start cells have their own tests
    (``tests/test_start_cells.py``)."""
    base = dict(
        width=10,
        height=10,
        num_obstacles=0,
        num_drones=2,
        landing_zones=((0, 0), (9, 9)),
        start_cells="zones",
        num_patients=2,
        n_init=0,
        spawn_interval=10_000,
        num_wind_zones=0,
        num_signal_zones=0,
        horizon=1000,
    )
    base.update(overrides)
    return EnvConfig(**base)


def clear_patients(env: VecDroneDeliveryEnv) -> None:
    s = env.state
    s.status[:] = PatientStatus.PENDING
    s.roster.spawn_step[:] = 10**9
    s.timer[:] = 0


def place_patient(
    env: VecDroneDeliveryEnv,
    j: int,
    x: int,
    y: int,
    weight: int = 1,
    timer: int = 250,
    world: int = 0,
) -> None:
    s = env.state
    s.status[world, j] = PatientStatus.ACTIVE
    s.roster.cell[world, j] = (x, y)
    s.roster.triage[world, j] = weight
    s.weight[world, j] = weight
    s.timer[world, j] = timer
    s.value[world, j] = weight * timer / env.cfg.t_max
    s.roster.spawn_step[world, j] = 0
    # a flat survival curve: weights stay put unless a test changes a, b
    s.roster.decay_a[world, j] = 0.0
    s.roster.decay_b[world, j] = 50.0


def set_obstacle(env: VecDroneDeliveryEnv, x: int, y: int, world: int = 0) -> None:
    p = env.cfg.view_radius
    env.state.obstacles[world, y + p, x + p] = True


def set_zone(env: VecDroneDeliveryEnv, grid: str, x: int, y: int, world: int = 0) -> None:
    p = env.cfg.view_radius
    getattr(env.state, grid)[world, y + p, x + p] = True


def set_drones(env: VecDroneDeliveryEnv, *cells: tuple[int, int], world: int = 0) -> None:
    env.state.pos[world] = np.array(cells)
    env.state.dist_prev[world] = env._target_distance()[world]


@pytest.fixture
def quiet_env() -> VecDroneDeliveryEnv:
    env = VecDroneDeliveryEnv(1, quiet_config(), seed=0, autoreset=False)
    clear_patients(env)
    return env


def unflown_record(cfg: EnvConfig, seed: int, steps: int, policy_name: str = "smart_edf") -> dict:
    """The world of episode ``seed`` stepped ``steps`` times by ``policy_name`` without
    vehicles, scored as it stands (what a flown episode's record must equal)."""
    from ceda.env.metrics import episode_record
    from ceda.policies.base import make_policy

    policy = make_policy(policy_name)
    env = VecDroneDeliveryEnv(1, cfg, seed=[seed], autoreset=False)
    policy.reset(env)
    obs = env.observations
    for _ in range(steps):
        obs = env.step(policy.act(obs, env)).obs
    return episode_record(cfg, env.state.take(np.array([0])), 0)
