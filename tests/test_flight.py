"""Flight execution without MAVLink: mapping, delay queue, vehicle model, kinematic
backend, coordinator failsafes and the `ceda fly` command."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from ceda.cli.main import app
from ceda.config import EnvConfig
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.flight import (
    Coordinator,
    DelayQueue,
    FlightBackend,
    FlightConfig,
    GridFrame,
    KinematicBackend,
    VehicleFrame,
    parse_condition,
)
from ceda.flight.conditions import HIGH_HAZARD_OVERRIDES
from ceda.flight.geometry import latlon_at, ne_offset_m, run_up_lengths, segment_distance
from ceda.flight.vehicle import (
    ARM_DENIED_HEALTH,
    FlightMode,
    LandedState,
    MultirotorParams,
    SimMultirotor,
)
from ceda.policies import make_policy
from tests.conftest import unflown_record

runner = CliRunner()


# ---------------------------------------------------------------------- mapping


def test_cell_to_ned_follows_spec():
    grid = GridFrame()  # 2 m cells, origin (0, 0)
    assert grid.cell_to_ne([3, 5]).tolist() == [10.0, 6.0]  # north = y·2, east = x·2
    moved = GridFrame(2.0, origin_north_m=-7.0, origin_east_m=3.0)
    assert moved.cell_to_ne([[0, 0], [1, 0], [0, 1]]).tolist() == [
        [-7.0, 3.0],
        [-7.0, 5.0],
        [-5.0, 3.0],
    ]


@settings(max_examples=60, deadline=None)
@given(
    cells=st.lists(
        st.tuples(st.integers(-200, 200), st.integers(-200, 200)), min_size=1, max_size=20
    ),
    size=st.floats(0.25, 10.0),
    on=st.floats(-1e4, 1e4),
    oe=st.floats(-1e4, 1e4),
    jitter=st.floats(-0.49, 0.49),
)
def test_grid_ned_round_trip(cells, size, on, oe, jitter):
    grid = GridFrame(size, on, oe)
    c = np.array(cells)
    ne = grid.cell_to_ne(c)
    assert (grid.ne_to_cell(ne) == c).all()
    # any point less than half a cell from the centre maps back to that cell
    assert (grid.ne_to_cell(ne + jitter * size) == c).all()


def test_vehicle_frames_and_gps_offsets_round_trip():
    f = VehicleFrame(94.0, -12.5)
    assert f.to_grid(*f.to_local(3.0, 4.0)) == pytest.approx((3.0, 4.0))
    lat, lon = latlon_at(47.397742, 8.545594, 90.0, -40.0)
    assert ne_offset_m(47.397742, 8.545594, lat, lon) == pytest.approx((90.0, -40.0), abs=1e-6)


def test_step_velocity_is_one_cell_per_tick():
    grid = GridFrame()
    v = grid.step_velocity(np.array([[2, 2], [5, 5]]), np.array([[3, 2], [5, 4]]), 0.25)
    assert v.tolist() == [[0.0, 8.0], [-8.0, 0.0]]  # (vn, ve): RIGHT is east, DOWN is south


# ---------------------------------------------------------------------- conditions


@pytest.mark.parametrize("k", [0, 1, 3, 5])
def test_delay_queue_applies_actions_exactly_k_late(k):
    q = DelayQueue(k)
    out = [q.push(np.array([[i, 100 + i]])) for i in range(12)]
    assert all(o is None for o in out[:k])
    for i in range(k, 12):
        assert out[i].tolist() == [[i - k, 100 + i - k]]


def test_delay_queue_copies_what_it_stores():
    q = DelayQueue(1)
    a = np.array([[1, 2]])
    q.push(a)
    a[0, 0] = 9
    assert q.push(np.array([[0, 0]])).tolist() == [[1, 2]]


def test_conditions_combine_and_name_bad_values():
    assert parse_condition("nominal").overrides == {}
    bat = parse_condition("battery", delay=3)
    assert (bat.name, bat.delay, dict(bat.overrides)) == (
        "battery+delay",
        3,
        {"initial_battery": 0.35},
    )
    both = parse_condition(["battery", "hazard+delay"])
    assert both.delay == 3 and both.overrides["p_fail"] == 0.6
    assert both.overrides["initial_battery"] == 0.35
    assert parse_condition("delay", delay=2).name == "delay2"
    assert dict(parse_condition("hazard").overrides) == HIGH_HAZARD_OVERRIDES
    cfg = parse_condition("hazard").apply(EnvConfig())
    assert (cfg.num_wind_zones, cfg.wind_radius, cfg.num_signal_zones, cfg.p_fail) == (
        5,
        3,
        5,
        0.6,
    )
    with pytest.raises(CedaError, match="condition 'storm' is unknown"):
        parse_condition("storm")
    with pytest.raises(CedaError, match="delay = -1"):
        parse_condition("delay", delay=-1)


# ---------------------------------------------------------------------- vehicle model


def _hovering(params: MultirotorParams | None = None) -> SimMultirotor:
    v = SimMultirotor(params, ground_down=0.6)
    v.advance(1.5)  # past the pre-arm wait
    assert v.arm()[0] and v.takeoff(5.0)[0]
    v.advance(8.0)
    assert v.mode == FlightMode.HOLD and v.height == pytest.approx(5.0, abs=0.11)
    v.set_offboard_setpoint((0.0, 0.0, v.ground_down - 5.0))
    assert v.start_offboard()[0]
    for _ in range(100):
        v.refresh_offboard_setpoint()
        v.step(v.p.dt)
    return v


def test_vehicle_refuses_what_px4_refuses():
    v = SimMultirotor()
    assert v.arm() == (False, "Arming denied: pre-arm checks not passed yet")
    assert not v.takeoff()[0]  # disarmed
    assert not v.start_offboard()[0]  # no setpoint stream yet
    v.advance(1.5)
    assert v.arm()[0]
    assert v.landed_state == LandedState.ON_GROUND
    v.advance(v.p.disarm_preflight_s + 0.1)  # armed but never took off
    assert not v.armed


def test_after_an_offboard_flight_it_returns_to_offboard_and_refuses_to_arm():
    # PX4 1.16/1.17 (FIELD-NOTES): after landing and disarming it goes back to the last
    # user-selected mode that allows arming, OFFBOARD, where arming needs a live stream
    v = _hovering()
    v.land()
    v.advance(5.0 / v.p.land_speed + v.p.disarm_after_land_s + 1.0)  # nobody streams now
    assert v.on_ground and not v.armed and v.mode == FlightMode.OFFBOARD
    assert v.arm() == (False, ARM_DENIED_HEALTH)
    assert v.hold()[0] and v.arm()[0]  # Hold allows arming
    # with a live stream, arming in offboard is allowed, as in PX4
    assert v.disarm()[0] and v.mode == FlightMode.HOLD  # Hold was the last user choice
    assert v.start_offboard()[0] is False  # stale stream: PX4 refuses offboard too
    v.set_offboard_setpoint((0.0, 0.0, v.ground_down))
    assert v.start_offboard()[0] and v.arm()[0]


def test_kinematic_tracks_a_2m_step_within_limits_and_settles():
    v = _hovering()
    p = v.p
    t0 = v.t
    v.set_offboard_setpoint((2.0, 0.0, v.ground_down - 5.0))
    max_speed = max_thrust = overshoot = 0.0
    settled_at = None
    for _ in range(int(8.0 / p.dt)):
        v.refresh_offboard_setpoint()
        v.step(p.dt)
        max_speed = max(max_speed, math.hypot(v.vn, v.ve))
        max_thrust = max(max_thrust, math.hypot(v.an, v.ae))
        overshoot = max(overshoot, v.n - 2.0)
        if abs(v.n - 2.0) > 0.3:
            settled_at = None
        elif settled_at is None:
            settled_at = v.t - t0
    assert max_thrust <= p.max_accel_xy + 1e-9
    # PX4 SITL (SIH), 2 m steps: peak speed 1.17-1.32 m/s, overshoot 0.09-0.30 m, settled
    # within 0.3 m after 2.7-3.8 s (tests/data/px4_sih_responses.json)
    assert 1.0 < max_speed < 1.5
    assert overshoot < 0.35
    assert settled_at is not None and 2.0 < settled_at < 4.0
    assert abs(v.n - 2.0) < 0.1 and abs(v.e) < 1e-9 and v.height == pytest.approx(5.0, abs=0.05)


def test_speed_and_acceleration_limits_hold_on_a_long_move():
    v = _hovering()
    v.set_offboard_setpoint((200.0, 0.0, v.ground_down - 5.0))
    speeds, tilts = [], []
    for _ in range(int(20 / v.p.dt)):
        v.refresh_offboard_setpoint()
        v.step(v.p.dt)
        speeds.append(math.hypot(v.vn, v.ve))
        tilts.append(v.tilt)
    # tilt-limited thrust against linear drag: the speed tops out at g·tan(45°) / k
    top = v.p.top_speed_xy
    assert top == pytest.approx(9.80665, abs=1e-6)
    assert max(speeds) <= top + 1e-6 and max(speeds) > 0.97 * top
    assert max(tilts) <= math.radians(v.p.tilt_max_deg) + 1e-9
    assert max(tilts) > math.radians(v.p.tilt_max_deg - 1.0)


def test_vehicle_holds_when_offboard_setpoints_stop():
    v = _hovering()
    v.advance(v.p.offboard_loss_s + 0.1)  # nobody streams any more
    assert v.mode == FlightMode.HOLD
    assert "offboard setpoints lost: holding" in v.events


def test_vehicle_lands_and_auto_disarms():
    v = _hovering()
    v.land()
    v.advance(5.0 / v.p.land_speed + 1.0)
    assert v.on_ground and v.height == pytest.approx(0.0)
    v.advance(v.p.disarm_after_land_s + 0.1)
    assert not v.armed


# ---------------------------------------------------------------------- coordinator


def _fly(condition: str = "nominal", seed: int = 0, **kw):
    cfg = EnvConfig()
    fc = FlightConfig(**kw)
    be = KinematicBackend(fc.grid, cfg.zones)
    co = Coordinator(be, make_policy("smart_edf"), cfg, parse_condition(condition), fc)
    return asyncio.run(co.run_episode(seed)), be


def test_nominal_episode_lands_both_and_the_world_is_authoritative():
    log, be = _fly()  # the `ceda fly` default: the paced world
    assert log.aborted is None
    # the world decided every cell: flying it changes nothing in its metrics
    assert log.record == run_episodes(make_policy("smart_edf"), EnvConfig(), 1, seed=0)[0]
    assert log.record["landed_all"] == 1.0
    assert all(v.on_ground and not v.armed for v in be.vehicles)
    s = log.summary()
    # the world steps when the vehicles are nearer its next cells: about a metre
    assert 0.2 < s["tracking_mean_m"] < 1.5 and s["tracking_max_m"] < 5.0
    assert 0.0 < log.wait_ticks < log.ticks and set(log.held_why) <= {"pace", "lag"}
    assert s["world_landed_all"] == 1.0 and s["vehicles_landed"] == 1.0
    names = [e["event"] for e in log.events]
    for phase in ("arm", "takeoff", "offboard", "reposition", "loop", "land", "down"):
        assert phase in names
    a = log.arrays()
    assert a["intended"].shape == (log.ticks, 2, 2) and a["actual"].shape == (log.ticks, 2, 3)
    # intended positions are the world's cells mapped by the grid frame
    assert np.allclose(a["intended"], GridFrame().cell_to_ne(a["cells"]))


def test_kinematic_backend_is_deterministic_per_seed():
    a, _ = _fly(seed=3, max_ticks=60)
    b, _ = _fly(seed=3, max_ticks=60)
    c, _ = _fly(seed=4, max_ticks=60)
    assert np.array_equal(a.arrays()["actual"], b.arrays()["actual"])
    assert not np.array_equal(a.arrays()["actual"], c.arrays()["actual"])


def test_delay_condition_applies_actions_three_ticks_late():
    log, _ = _fly("delay", max_ticks=40, pacing="fixed")
    a = log.arrays()
    assert (a["applied"][:3] == -1).all()  # the queue fills: hover, world not stepped
    assert a["env_step"][:3].tolist() == [0, 0, 0]
    assert np.array_equal(a["applied"][3:], a["chosen"][:-3])
    assert a["env_step"][-1] == log.ticks - 3


def test_sync_tolerance_holds_the_world_for_the_vehicles():
    log, _ = _fly(max_ticks=80, pacing="hold", setpoints="cell", sync_tolerance_m=1.0)
    assert log.aborted is None and log.wait_ticks > 0
    assert log.arrays()["env_step"][-1] == log.ticks - log.wait_ticks


def test_cut_episode_returns_home_and_scores_the_world_as_it_stands():
    log, be = _fly(max_ticks=50, pacing="fixed")
    assert log.aborted is None and log.ticks == 50
    assert log.record["steps"] == 50
    # the world did not land them (its episode was cut); the vehicles are down: both said
    s = log.summary()
    assert s["world_landed_all"] == 0.0 and s["vehicles_landed"] == 1.0
    assert sorted(e["drone"] for e in log.events if e["event"] == "vehicle_down") == [0, 1]
    assert "return_home" in [e["event"] for e in log.events]
    home = GridFrame().cell_to_ne(np.array(EnvConfig().zones))
    for i, v in enumerate(be.vehicles):
        n, e = be.frames[i].to_grid(v.n, v.e)
        assert v.on_ground and math.hypot(n - home[i, 0], e - home[i, 1]) < 1.0


def test_lost_telemetry_holds_then_lands_everything():
    cfg = EnvConfig()
    fc = FlightConfig()
    be = KinematicBackend(fc.grid, cfg.zones)

    def cut(tick: int, log) -> None:
        if tick == 20:
            be.drop_telemetry(1, be.now())

    co = Coordinator(be, make_policy("smart_edf"), cfg, parse_condition("nominal"), fc, cut)
    log = asyncio.run(co.run_episode(0))
    assert log.aborted is not None and "telemetry of drone 1 lost" in log.aborted
    assert [f["kind"] for f in log.failsafes] == ["telemetry_lost"]
    assert log.failsafes[0]["drone"] == 1
    names = [e["event"] for e in log.events]
    first_hold = names.index("failsafe_hold")
    assert names.count("failsafe_hold") == 2 and names.count("failsafe_land") == 2
    assert first_hold < names.index("failsafe_land")
    holds = [e["t"] for e in log.events if e["event"] == "failsafe_hold"]
    lands = [e["t"] for e in log.events if e["event"] == "failsafe_land"]
    assert min(lands) - max(holds) >= fc.hold_before_land_s - 1e-9
    be.advance_to(be.now() + 20.0)
    assert all(v.on_ground for v in be.vehicles)  # drone 1 obeyed although it went silent
    # vehicle landings are reported from telemetry only: drone 1 said nothing any more
    assert log.vehicles_down == [True, None] and log.summary()["vehicles_landed"] == 0.5
    assert log.record is not None and log.record["steps"] < 800


class _Stalling:
    """Smart EDF whose calls from the ``after``-th on block until released."""

    name = "stalling_smart_edf"

    def __init__(self, after: int) -> None:
        import threading

        self.inner, self.after, self.calls = make_policy("smart_edf"), after, 0
        self.release = threading.Event()

    def reset(self, env, worlds=None) -> None:
        self.inner.reset(env, worlds)

    def act(self, obs, env):
        self.calls += 1
        if self.calls >= self.after:
            self.release.wait(30.0)
        return self.inner.act(obs, env)


def test_a_stalled_policy_is_a_failsafe_and_the_ticks_go_on_meanwhile():
    # a backend that waits for the world's work only until the tick's share, on the
    # simulated clock: the stalled decision runs on in its thread while the ticks go on
    class Impatient(KinematicBackend):
        wait_done = FlightBackend.wait_done

    cfg = EnvConfig()
    fc = FlightConfig(pacing="fixed", decision_timeout_s=2.0)
    be = Impatient(fc.grid, cfg.zones)
    policy = _Stalling(after=12)
    co = Coordinator(be, policy, cfg, parse_condition("nominal"), fc)
    try:
        log = asyncio.run(co.run_episode(0))
    finally:
        policy.release.set()
    assert log.failsafes[0]["kind"] == "policy_stalled", log.aborted
    assert "the policy has not decided for" in log.aborted
    # the ticks went on for the whole timeout while the world waited for the policy, and
    # those waits were counted as the policy's, not as lost telemetry
    ticks = len(log.arrays()["env_step"])
    assert ticks >= fc.decision_timeout_s * fc.tick_hz
    assert log.overrun_why.get("policy", 0) >= 1 and log.held_why.get("policy", 0) >= 1
    assert [e["drone"] for e in log.events if e["event"] == "failsafe_land"] == [0, 1]
    assert log.vehicles_down == [True, True]
    # at most 11 decisions came: the vehicles flew at most the world's first 10 steps (the
    # 11th is in the job stalled on the 12th decision). How many depends on how fast the
    # thread decides against the simulated clock (on a slow or busy machine none before
    # the timeout), and the record is the world's after the last one flown
    executed = int(log.arrays()["env_step"][-1])
    assert 0 <= executed <= 10 and log.record["steps"] == executed


def test_offboard_rejection_lands_everything(monkeypatch):
    cfg = EnvConfig()
    fc = FlightConfig()
    be = KinematicBackend(fc.grid, cfg.zones)
    orig = be.prepare_episode_sync

    def prepare(seed: int) -> None:
        orig(seed)
        be.vehicles[1].start_offboard = lambda: (False, "no recent offboard setpoint")  # type: ignore[method-assign]

    monkeypatch.setattr(be, "prepare_episode_sync", prepare)
    co = Coordinator(be, make_policy("smart_edf"), cfg, parse_condition("nominal"), fc)
    log = asyncio.run(co.run_episode(0))
    assert "offboard rejected" in log.aborted
    assert log.failsafes[0]["kind"] == "offboard_rejected"
    assert [e["drone"] for e in log.events if e["event"] == "failsafe_land"] == [0, 1]
    assert all(v.mode == FlightMode.LAND or not v.armed for v in be.vehicles)


def test_cancellation_lands_both_before_it_propagates():
    cfg = EnvConfig()
    fc = FlightConfig()
    be = KinematicBackend(fc.grid, cfg.zones)
    holder: dict[str, asyncio.Task] = {}

    def interrupt(tick: int, log) -> None:
        if tick == 15:
            holder["task"].cancel()  # what Ctrl-C does to asyncio.run's main task

    co = Coordinator(be, make_policy("smart_edf"), cfg, parse_condition("nominal"), fc, interrupt)

    async def main() -> None:
        holder["task"] = asyncio.ensure_future(co.run_episode(0))
        await holder["task"]

    with pytest.raises(asyncio.CancelledError):
        asyncio.run(main())
    # the landing was acknowledged, and the coordinator waited for the vehicles to be down
    log = co.log
    assert log is not None and log.land_acked == {0: True, 1: True}
    assert all(v.on_ground and not v.armed for v in be.vehicles)
    assert log.vehicles_down == [True, True]
    assert sorted(e["drone"] for e in log.events if e["event"] == "vehicle_down") == [0, 1]


class _SwallowingBackend(KinematicBackend):
    """At tick 15 a Ctrl-C arrives while the coordinator awaits a call that catches the
    CancelledError and returns, as grpc.aio's unary call task does: the cancel is lost."""

    def __init__(self, *a, interrupted: list[bool], **k) -> None:
        super().__init__(*a, **k)
        self.interrupted, self.sleeps, self.task = interrupted, 0, None

    async def sleep_until(self, t: float) -> None:
        self.sleeps += 1
        if self.sleeps == 15:
            self.interrupted.append(True)  # what `ceda fly`'s SIGINT handler sets
            self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):  # the call "returns"
            await asyncio.sleep(0)
        self.advance_to(t)


@pytest.mark.parametrize("with_flag", [False, True])
def test_a_ctrl_c_whose_cancel_is_swallowed_still_lands_through_the_flag(with_flag):
    cfg = EnvConfig()
    fc = FlightConfig(max_ticks=60)
    flag: list[bool] = []
    be = _SwallowingBackend(fc.grid, cfg.zones, interrupted=flag)
    stop = (lambda: bool(flag)) if with_flag else None
    co = Coordinator(be, make_policy("smart_edf"), cfg, parse_condition("nominal"), fc, stop=stop)

    async def main() -> None:
        be.task = asyncio.current_task()
        await co.run_episode(0)

    if not with_flag:  # the loss is real: the episode flies on to its cap
        asyncio.run(main())
        assert co.log is not None and co.log.aborted is None and co.log.ticks == 60
        return
    with pytest.raises(asyncio.CancelledError):
        asyncio.run(main())
    log = co.log
    assert log is not None and log.aborted == "interrupted" and log.ticks < 20
    assert log.land_acked == {0: True, 1: True}
    assert all(v.on_ground and not v.armed for v in be.vehicles)


def test_altitude_step_separates_the_vehicles_in_3d():
    log, _ = _fly(max_ticks=40, altitude_step_m=1.5)
    heights = log.arrays()["actual"][10:, :, 2]
    assert np.allclose(heights.mean(axis=0), [5.0, 6.5], atol=0.2)
    assert log.min_separation_m >= 1.0  # 3-D: never closer than (nearly) the step
    with pytest.raises(CedaError, match="altitude_step_m = -1"):
        FlightConfig(altitude_step_m=-1)


def test_tracking_bound_is_certified_and_tight_on_easy_cells():
    from ceda.flight.bound import tracking_bound

    # staying put is free; a 2 m jump can never be met in the first tick
    assert tracking_bound(np.zeros((20, 2))).mean_dual == pytest.approx(0.0, abs=1e-6)
    jump = np.tile([2.0, 0.0], (12, 1))
    b = tracking_bound(jump, iters=400)
    # at the end of tick 0 a point mass from rest covers at most ½·9.81·0.25² ≈ 0.31 m
    assert b.mean_dual <= b.mean_primal + 1e-9
    assert b.mean_dual * 12 >= (2.0 - 0.31) - 0.05
    # a 4 Hz staircase from rest (8 m/s): far from free, below what PX4's lag allows
    stair = np.stack([2.0 * np.arange(1, 41), np.zeros(40)], axis=1)
    sb = tracking_bound(stair, iters=400)
    assert 1.0 < sb.mean_dual <= sb.mean_primal < 4.0


def test_path_predictor_follows_the_target_choice():
    from ceda.env.core import VecDroneDeliveryEnv
    from ceda.flight.plan import PathPredictor

    cfg = EnvConfig()
    env = VecDroneDeliveryEnv(1, cfg, seed=[0], autoreset=False)
    pred = PathPredictor(30)
    active = int(np.flatnonzero(env.state.status[0] == 1)[0])
    cells = pred.predict(env, np.array([active, cfg.num_patients]), two_level=True)
    assert cells.shape == (2, 31, 2)
    assert (cells[:, 0] == env.state.pos[0]).all()
    steps = np.abs(np.diff(cells[0], axis=0)).sum(axis=1)
    patient = env.state.roster.cell[0, active]
    arrive = int(np.argmax((cells[0] == patient).all(axis=1)))
    # one 4-neighbour cell per world step towards the patient, then it stays there
    assert arrive > 0 and (steps[:arrive] == 1).all() and (steps[arrive:] == 0).all()
    # waiting: to its zone breadth first, then off it and back (the executor's hover rule)
    zone = np.array(cfg.zones[1])
    hops = np.abs(cells[1] - zone).sum(axis=1)
    k = int(np.argmax(hops == 0))
    assert k == hops[0] and (np.diff(hops[: k + 1]) == -1).all()
    assert (hops[k:] <= 1).all() and (np.abs(np.diff(cells[1, k:], axis=0)).sum(axis=1) == 1).all()
    still = pred.predict(env, np.array([0, 0]), two_level=False)
    assert (still == env.state.pos[0][:, None]).all()


def test_pilot_knows_the_next_move_and_hedges_the_path_by_the_odds():
    from ceda.env.core import VecDroneDeliveryEnv
    from ceda.flight.pilot import Pilot
    from ceda.policies.resolve import resolve_policy

    cfg = EnvConfig()
    env = VecDroneDeliveryEnv(1, cfg, seed=[0], autoreset=False)
    policy = resolve_policy("ceda", cfg)
    policy.reset(env)
    pilot = Pilot(policy, 2, 0, 6)
    pilot.prepare(env.observations, env)
    assert pilot.ready and pilot.fresh
    exact = pilot.ahead(env, hedge=False)
    nxt = pilot.next_cells(env)
    assert (exact[:, 0] == nxt).all()
    # every move succeeds with probability 1/2: half a cell per world step along the path
    pilot._success = lambda env: np.full(cfg.width * cfg.height, 0.5)  # type: ignore[method-assign]
    half = pilot.ahead(env)
    here = env.state.pos[0].astype(float)
    full = np.concatenate([here[:, None], exact], axis=1)
    assert np.allclose(half[:, 1], full[:, 1])  # two half steps: the pending move's cell
    assert np.allclose(half[:, 0], 0.5 * (full[:, 0] + full[:, 1]))
    moves = pilot.consume()
    env.step(moves)
    assert not pilot.ready
    assert (env.state.pos[0] == nxt).all() or env.state.t[0] == 1  # unless a move failed


def test_paced_world_is_the_unflown_world_at_another_pace():
    # the pace changes when the world steps, never what a step does: the delayed world
    # flown paced equals the same world flown at a fixed 4 Hz, decision for decision
    paced, _ = _fly("delay", seed=2)
    fixed, _ = _fly("delay", seed=2, pacing="fixed")
    assert paced.record == fixed.record and paced.aborted is None
    ap, af = paced.arrays(), fixed.arrays()
    assert np.array_equal(ap["applied"][ap["applied"][:, 0] >= 0], af["applied"][3:])
    stepped = np.diff(np.concatenate([[0], ap["env_step"]]))
    assert set(stepped.tolist()) <= {0, 1} and paced.wait_ticks == (stepped == 0).sum() - 3
    # and the vehicles track it better than the fixed world's (both with the lookahead)
    assert paced.summary()["tracking_mean_m"] < 0.7 * fixed.summary()["tracking_mean_m"]


def test_flight_config_names_bad_values():
    with pytest.raises(CedaError, match="tick_hz = 0"):
        FlightConfig(tick_hz=0)
    with pytest.raises(CedaError, match="feedforward_gain = 2"):
        FlightConfig(feedforward_gain=2)
    with pytest.raises(CedaError, match="pacing = 'warp' is unknown: choose one of paced"):
        FlightConfig(pacing="warp")
    with pytest.raises(CedaError, match="setpoints = 'path'"):
        FlightConfig(pacing="paced", setpoints="cell")
    with pytest.raises(CedaError, match=r"smoothing_steps = 0.5 must be a number in \[1, 5\]"):
        FlightConfig(smoothing_steps=0.5)
    with pytest.raises(CedaError, match=r"lag_stop_steps = 0\.5 must exceed"):
        FlightConfig(lag_stop_steps=0.5)
    assert FlightConfig().smoothing == 1.3 and FlightConfig(pacing="fixed").smoothing == 2.0
    assert FlightConfig().blip_reach == 0.45 and FlightConfig(pacing="fixed").blip_reach == 0.0
    with pytest.raises(CedaError, match="blip_reach_cells"):
        FlightConfig(blip_reach_cells=0.9)
    with pytest.raises(CedaError, match="fixed_start"):
        FlightConfig(fixed_start="rolling")
    with pytest.raises(CedaError, match="cell size = -1"):
        GridFrame(-1)


# ---------------------------------------------------------------------- CLI


def test_fly_command_writes_json_and_figures(tmp_path):
    out = tmp_path / "run"
    result = runner.invoke(
        app,
        [
            "fly",
            "--condition",
            "battery",
            "--delay",
            "3",
            "--episodes",
            "2",
            "--max-ticks",
            "40",
            "--seed",
            "5",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "battery+delay" in result.output and "track mean m" in result.output
    data = json.loads((out / "flight.json").read_text())
    cond = data["conditions"]["battery+delay"]
    assert cond["delay"] == 3 and cond["overrides"] == {"initial_battery": 0.35}
    assert [e["seed"] for e in cond["episodes"]] == [5, 6]
    assert cond["episodes"][0]["battery"][0] <= 35.0
    assert cond["summary"]["tracking_mean_m"]["n"] == 2
    assert len(cond["tracking_curve"]["mean"]) == 40
    assert data["policy"] == "ceda" and data["flight"]["tick_hz"] == 4.0
    for name in ("trajectories", "tracking_error", "conditions"):
        assert (out / f"flight_{name}.png").stat().st_size > 5000


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--backend", "moon"], "backend 'moon' is unknown"),
        (["--condition", "storm"], "condition 'storm' is unknown"),
        (["--delay", "-2"], "delay = -2"),
        (["--episodes", "0"], "episodes = 0"),
        (["--policy", "nope"], "policy 'nope' is unknown"),
        (["--url", "udpin://0.0.0.0:14540"], "--url"),
        (["--origin", "north"], "--origin 'north'"),
        (["--altitude", "-5"], "altitude_m = -5"),
        (["--sweep", "--condition", "battery"], "--sweep"),
        (["--pacing", "warp"], "pacing = 'warp' is unknown"),
        (["--pacing", "hold", "--sync-tolerance", "0"], "--sync-tolerance 0 is the fixed world"),
        (["--start", "rolling"], "fixed_start = 'rolling' is unknown: choose one of flying"),
        (["--setpoints", "cell"], "setpoints = 'path'"),
        (["--set", "env.p_fail=7"], "env.p_fail = 7"),
        (["--altitude-step", "0.2"], "altitude_step_m = 0.2 must be 0 (one shared altitude)"),
        (["--altitude-step", "nan"], "altitude_step_m = nan must be 0"),
        (["--max-altitude", "3"], "max_altitude_m = 3.0 must exceed altitude_m = 5.0"),
        (["--mavlink-port", "24540"], "--mavlink-port 24540 applies to --backend mavsdk only"),
        # the fleet's ports and ids, named before any mavsdk_server starts
        (["--backend", "mavsdk", "--mavlink-port", "70000"], "--mavlink-port is 70000, not a"),
        (
            ["--backend", "mavsdk", "--scenario", "wide_area", "--mavlink-port", "65533"],
            "--mavlink-port 65533 puts drone 5 on port 65538",
        ),
        (["--backend", "mavsdk", "--grpc-port", "0"], "--grpc-port is 0, not a port"),
        (["--backend", "mavsdk", "--sysids", "1,x"], "--sysids '1,x' must be 2 system ids"),
        (
            ["--backend", "mavsdk", "--url", "udpin://0.0.0.0:24540", "--url", "udp://:24540"],
            "--url 'udp://:24540' listens on the port of 'udpin://0.0.0.0:24540'",
        ),
        (
            [
                *("--backend", "mavsdk", "--url", "udpin://:1", "--url", "udpin://:2"),
                "--mavlink-port",
                "24540",
            ],
            "drop --mavlink-port",
        ),
    ],
)
def test_fly_bad_input_is_a_one_line_error(tmp_path, args, message):
    result = runner.invoke(app, ["fly", "--out", str(tmp_path), *args])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0]


def test_fly_help():
    result = runner.invoke(app, ["fly", "--help"])
    assert result.exit_code == 0 and "--sweep" in result.output


def test_the_loop_starts_with_the_vehicles_nearly_still_on_their_start_cells():
    # a vehicle still coasting on from its reposition leg sets off the wrong way
    cfg = EnvConfig()
    fc = FlightConfig(max_ticks=2)
    be = KinematicBackend(fc.grid, cfg.zones)
    co = Coordinator(be, make_policy("smart_edf"), cfg, parse_condition("nominal"), fc)
    seen: dict[str, list[float]] = {}
    loop = co._closed_loop

    async def at_the_start(env):
        seen["speed"] = [math.hypot(v.vn, v.ve) for v in be.vehicles]
        starts = GridFrame().cell_to_ne(np.asarray(env.starts))
        seen["off"] = [
            math.hypot(*(np.array(be.frames[i].to_grid(v.n, v.e)) - starts[i]))
            for i, v in enumerate(be.vehicles)
        ]
        return await loop(env)

    co._closed_loop = at_the_start  # type: ignore[method-assign]
    log = asyncio.run(co.run_episode(0))
    assert log.aborted is None
    assert max(seen["speed"]) < 0.35 and max(seen["off"]) < 0.6


def test_segment_distance():
    p = np.array
    assert segment_distance(p([0, 0]), p([4, 0]), p([2, -1]), p([2, 1])) == 0.0  # crossing
    assert segment_distance(p([0, 0]), p([4, 0]), p([0, 2]), p([4, 2])) == pytest.approx(2.0)
    assert segment_distance(p([0, 0]), p([4, 0]), p([6, 1]), p([6, 1])) == pytest.approx(
        math.hypot(2, 1)
    )  # a point


def test_run_up_lengths_keep_to_free_cells_and_clear_of_each_other():
    free = np.ones((20, 20), dtype=bool)
    want = 6.5
    args = (want, 2.0, 2.0)
    # free and apart: both full; a drone the world does not move first stands
    ln, kinds = run_up_lengths(
        free, np.array([[10, 10], [15, 3]]), np.array([[1, 0], [0, 0]]), *args
    )
    assert kinds == ["full", "standing"] and ln.tolist() == [want, 0.0]
    # an obstacle 3 cells back: the longest free straight run-up (2 cells); the grid's edge
    blocked = free.copy()
    blocked[10, 7] = False  # [y, x]
    ln, kinds = run_up_lengths(
        blocked, np.array([[10, 10], [2, 15]]), np.array([[1, 0], [1, 0]]), *args
    )
    assert kinds == ["shortened", "shortened"] and ln.tolist() == [2.0, 2.0]
    # two run-ups that would cross: the longer is shortened until they are one cell apart
    starts, dirs = np.array([[10, 10], [7, 13]]), np.array([[-1, 0], [0, -1]])
    ln, kinds = run_up_lengths(free, starts, dirs, *args)
    a = [starts[i] * 2.0 - ln[i] * dirs[i] * 2.0 for i in range(2)]
    assert segment_distance(a[0], starts[0] * 2.0, a[1], starts[1] * 2.0) >= 2.0
    assert "full" in kinds and "shortened" in kinds
    # a run-up through a standing drone's cell is cut short of it
    ln, kinds = run_up_lengths(
        free, np.array([[10, 10], [6, 10]]), np.array([[1, 0], [0, 0]]), *args
    )
    assert kinds == ["shortened", "standing"] and ln[0] == 3.0


def test_the_fixed_world_starts_flying_its_vehicles_pass_the_start_at_its_pace():
    fc = dict(pacing="fixed", max_ticks=24)
    seen: dict[str, list[float]] = {}
    cfg = EnvConfig()
    flight = FlightConfig(**fc)
    be = KinematicBackend(flight.grid, cfg.zones)
    co = Coordinator(be, make_policy("smart_edf"), cfg, parse_condition("nominal"), flight)
    run = co._flying_start

    async def watched(loop):
        await run(loop)
        seen["speed"] = [math.hypot(v.vn, v.ve) for v in be.vehicles]
        starts = GridFrame().cell_to_ne(np.asarray(cfg.starts))
        seen["off"] = [
            math.hypot(*(np.array(be.frames[i].to_grid(v.n, v.e)) - starts[i]))
            for i, v in enumerate(be.vehicles)
        ]

    co._flying_start = watched  # type: ignore[method-assign]
    flying = asyncio.run(co.run_episode(0))
    standing, _ = _fly(**fc, fixed_start="standing")
    assert flying.aborted is None and flying.start == ["full", "full"]
    assert standing.start == [] and flying.record == standing.record  # the same world
    # as the world's clock starts, every vehicle passes its start cell at about 8 m/s
    assert min(seen["speed"]) > 7.0 and max(seen["off"]) < 1.5
    # and the start from rest, which costs this airframe 7.7 m, is gone
    fe, se = flying.error_array(), standing.error_array()
    assert np.nanmax(fe) < 4.0 < np.nanmax(se)
    names = [e["event"] for e in flying.events]
    assert names.index("flying_start") > names.index("loop")


# ---------------------------------------------------------------------- fleets beyond two


@pytest.mark.parametrize("scenario", ["incident_clusters", "wide_area"])  # N = 4, N = 6
def test_fleets_of_four_and_six_fly_in_layers_and_the_world_is_the_unflown_one(scenario):
    cfg = EnvConfig.scenario(scenario)
    n = cfg.num_drones
    fc = FlightConfig(max_ticks=80)  # the paced default, 8 steps of lookahead
    be = KinematicBackend(fc.grid, cfg.zones)
    co = Coordinator(be, make_policy("smart_edf"), cfg, parse_condition("nominal"), fc)
    log = asyncio.run(co.run_episode(0))
    assert log.aborted is None and log.ticks == 80
    steps = log.record["steps"]
    assert 40 <= steps <= 80  # the world held on some ticks, never stepped differently
    assert log.record == unflown_record(cfg, 0, steps)
    s = log.summary()
    assert s["collisions"] == 0
    assert s["vehicles_landed"] == 1.0 and all(v.on_ground and not v.armed for v in be.vehicles)
    # beyond two drones the layers are 1 m apart by default: drone i at 5 + i m
    heights = log.arrays()["actual"][10:, :, 2]
    assert np.allclose(heights.mean(axis=0), 5.0 + np.arange(n), atol=0.2)
    assert log.min_separation_m >= 0.9
    # each came home to its own zone
    home = fc.grid.cell_to_ne(np.array(cfg.zones))
    for i, v in enumerate(be.vehicles):
        assert math.hypot(v.n, v.e) < 1.0, (i, home[i])


def test_layer_spacing_is_validated_for_the_fleet():
    assert FlightConfig().layer_spacing(2) == 0.0  # the paper's two drones: one altitude
    assert FlightConfig().layer_spacing(6) == 1.0
    assert FlightConfig(altitude_step_m=0).layer_spacing(6) == 0.0
    assert [FlightConfig(altitude_step_m=2).altitude(i, 4) for i in range(4)] == [5, 7, 9, 11]
    # the return legs keep 2 m apart and never go below the layer
    fc = FlightConfig(altitude_step_m=3)
    assert [fc.return_altitude(i, 3) for i in range(3)] == [5, 8, 11]
    assert [FlightConfig().return_altitude(i, 3) for i in range(3)] == [5, 7, 9]
    for bad in (0.2, -1, math.nan, math.inf, 25.0, True):
        with pytest.raises(CedaError, match=rf"altitude_step_m = {bad!r} must be 0 .*\[0.5, 20\]"):
            FlightConfig(altitude_step_m=bad)
    with pytest.raises(CedaError, match="max_altitude_m = 4 must exceed altitude_m = 5"):
        FlightConfig(max_altitude_m=4)
    with pytest.raises(CedaError, match=r"puts drone 5 of 6 at 55 m .* above max_altitude_m = 50"):
        FlightConfig(altitude_step_m=10).check_fleet(6)
    FlightConfig(altitude_step_m=10).check_fleet(2)  # 15 m: fine


def test_fly_names_a_layer_spacing_the_fleet_cannot_fly(tmp_path):
    args = ["fly", "--out", str(tmp_path), "--scenario", "wide_area", "--altitude-step", "10"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "drone 5 of 6 at 55 m" in lines[0], result.output
    assert not (tmp_path / "flight.json").exists()
