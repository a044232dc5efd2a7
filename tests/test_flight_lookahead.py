"""The world running ahead of its vehicles (``FlightConfig.lookahead_steps``): the vehicles
execute the world's steps later, the record is still the unflown episode's, and whatever
stops an episode reports the world at the step the vehicles executed last."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.metrics import episode_record
from ceda.errors import CedaError
from ceda.flight import Coordinator, FlightConfig, GridFrame, KinematicBackend, parse_condition
from ceda.policies.resolve import resolve_policy

# a short horizon keeps the episodes (and the tests) small; both shipped networks take it
SHORT = EnvConfig(horizon=120)


def _unflown(name: str, cfg: EnvConfig, seed: int, steps: int | None = None):
    """The episode stepped without vehicles: every step's cells, and the record at its end
    (or after ``steps`` steps, scored as it stands)."""
    policy = resolve_policy(name, cfg)
    env = VecDroneDeliveryEnv(1, cfg, seed=[seed], autoreset=False)
    policy.reset(env)
    obs, cells, record = env.observations, [env.state.pos[0].copy()], None
    while steps is None or len(cells) <= steps:
        res = env.step(policy.act(obs, env))
        obs = res.obs
        cells.append(env.state.pos[0].copy())
        if res.info["episode_done"][0]:
            record = res.info["metrics"][0]
            break
    if record is None:
        record = episode_record(cfg, env.state, 0)
    return np.stack(cells), record


def _fly(name: str, cfg: EnvConfig, seed: int, condition: str = "nominal", on_tick=None, **kw):
    fc = FlightConfig(**kw)
    be = KinematicBackend(fc.grid, cfg.zones)
    co = Coordinator(be, resolve_policy(name, cfg), cfg, parse_condition(condition), fc, on_tick)
    return asyncio.run(co.run_episode(seed)), be


@pytest.mark.parametrize("name", ["ceda", "ceda-targets"])
@pytest.mark.parametrize("pacing", ["paced", "fixed"])
def test_lookahead_record_is_the_unflown_episode(name, pacing):
    cells, record = _unflown(name, SHORT, 1)
    log, be = _fly(name, SHORT, 1, lookahead_steps=5, pacing=pacing)
    assert log.aborted is None and log.record == record
    a = log.arrays()
    # the world ran 5 steps ahead until its episode ended, then the vehicles caught up
    assert a["ahead_steps"].max() == 5 and a["ahead_steps"][-1] == 0
    # every tick's tracking error is measured against the cell of the *executed* step
    assert np.array_equal(a["cells"], cells[a["env_step"]])
    assert np.allclose(a["intended"], GridFrame().cell_to_ne(a["cells"]))
    stepped = np.diff(np.concatenate([[0], a["env_step"]]))
    assert set(stepped.tolist()) <= {0, 1} and a["env_step"][-1] == record["steps"]
    assert all(v.on_ground and not v.armed for v in be.vehicles)


def test_lookahead_delays_decisions_as_without_it():
    # the delay condition's decisions are those of the same world flown without lookahead
    ahead, _ = _fly("ceda", SHORT, 2, "delay", lookahead_steps=4)
    now, _ = _fly("ceda", SHORT, 2, "delay", lookahead_steps=0, pacing="fixed")
    assert ahead.record == now.record
    aa, an = ahead.arrays(), now.arrays()
    assert (aa["applied"][:3] == -1).all() and aa["env_step"][:3].tolist() == [0, 0, 0]
    assert np.array_equal(aa["applied"][aa["applied"][:, 0] >= 0], an["applied"][3:])
    assert np.array_equal(
        aa["chosen"][aa["chosen"][:, 0] >= 0], an["chosen"][an["chosen"][:, 0] >= 0]
    )


def test_an_abort_reports_the_executed_step_not_the_lookahead():
    fc = FlightConfig(lookahead_steps=8, pacing="fixed")
    be = KinematicBackend(fc.grid, SHORT.zones)

    def cut(tick: int, log) -> None:
        if tick == 30:
            be.drop_telemetry(1, be.now())

    co = Coordinator(be, resolve_policy("ceda", SHORT), SHORT, parse_condition("nominal"), fc, cut)
    log = asyncio.run(co.run_episode(3))
    assert log.aborted is not None and "telemetry of drone 1 lost" in log.aborted
    a = log.arrays()
    executed = int(a["env_step"][-1])
    assert a["ahead_steps"][-1] == 8  # the world had taken 8 more steps than this
    _, record = _unflown("ceda", SHORT, 3, steps=executed)
    assert log.record == record and log.record["steps"] == executed
    be.advance_to(be.now() + 20.0)
    assert all(v.on_ground for v in be.vehicles)


def test_lookahead_names_bad_values():
    with pytest.raises(CedaError, match=r"lookahead_steps = -1 must be an integer in \[0, 50\]"):
        FlightConfig(lookahead_steps=-1)
    with pytest.raises(CedaError, match=r"lookahead_steps = 2\.5"):
        FlightConfig(lookahead_steps=2.5)  # type: ignore[arg-type]
