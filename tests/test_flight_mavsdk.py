"""The mavsdk backend end to end: real MAVSDK-Python 3.x (its bundled mavsdk_server) flies
two (and four: incident_clusters) MAVLink test vehicles (ceda.flight.sitl) on loopback,
time-compressed 4x."""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pymavlink")
from ceda.flight.mavsdk_backend import MavsdkBackend, import_mavsdk

try:
    import_mavsdk()
except Exception as exc:  # pragma: no cover (the flight extra is not installed)
    pytest.skip(f"MAVSDK-Python 3.x unavailable: {exc}", allow_module_level=True)

from typer.testing import CliRunner

from ceda.cli.main import app
from ceda.config import EnvConfig
from ceda.flight import Coordinator, FlightConfig, KinematicBackend, parse_condition
from ceda.flight.sitl import (
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_LAND,
    CMD_NAV_TAKEOFF,
    TestVehicle,
    start_test_vehicles,
)
from ceda.policies import make_policy
from tests.conftest import unflown_record

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # mavsdk 3.17 internals

SPEED = 4.0  # simulated seconds per wall second (the vehicles and the backend agree)


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _flight(**kw) -> FlightConfig:
    # 2.5 m (PX4's takeoff default) keeps the climb and descent short
    return FlightConfig(altitude_m=2.5, telemetry_timeout_s=2.0, **kw)


class Rig:
    """A test vehicle per drone of ``cfg`` (default two) on free ports, vehicle ``i`` system
    ``i + 1`` as PX4 instance ``i``, and a MavsdkBackend for them (``urls``: the links in
    another order)."""

    def __init__(
        self, frame: str = "lz", cfg: EnvConfig | None = None, order: list[int] | None = None
    ) -> None:
        self.cfg = cfg or EnvConfig()
        n = self.cfg.num_drones
        grid = _flight().grid
        self.ports = [_free_port(socket.SOCK_DGRAM) for _ in range(n)]
        self.grpc = [_free_port(socket.SOCK_STREAM) for _ in range(n)]
        home = grid.cell_to_ne(np.array(self.cfg.zones))  # each vehicle boots on its zone
        self.vehicles: list[TestVehicle] = start_test_vehicles(
            n, ports=self.ports, speed_factor=SPEED, home_ne=[tuple(h) for h in home]
        )
        links = [self.ports[k] for k in (order or range(n))]
        self.backend = MavsdkBackend(
            grid,
            self.cfg.zones,
            urls=[f"udpin://0.0.0.0:{p}" for p in links],
            grpc_ports=self.grpc,
            frame=frame,
            speed_factor=SPEED,
            connect_timeout_s=20.0,
            command_timeout_s=5.0,
        )

    def close(self) -> None:
        for v in self.vehicles:
            v.stop()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    if r.backend._systems:  # a test that failed before closing it
        asyncio.run(r.backend.close())
    r.close()


@pytest.fixture
def rig4():
    r = Rig(cfg=EnvConfig.scenario("incident_clusters"))  # N = 4, a zone in every corner
    yield r
    if r.backend._systems:
        asyncio.run(r.backend.close())
    r.close()


def _commands(v: TestVehicle) -> list[int]:
    return [c.command for c in v.command_log() if c.result == 0]


def test_two_test_vehicles_fly_a_short_episode_through_mavsdk(rig):
    # a fixed 4 Hz world, so the world's cells can be compared tick by tick; at 4x time
    # 10 Hz of path setpoints is 40 per wall second per vehicle through gRPC
    fc = _flight(max_ticks=30, pacing="fixed", stream_hz=10.0)

    async def main():
        await rig.backend.connect()
        co = Coordinator(rig.backend, make_policy("smart_edf"), rig.cfg, None, fc)
        try:
            return await co.run_episode(0)
        finally:
            await rig.backend.close()

    log = asyncio.run(main())
    assert log.aborted is None, log.events
    # (overruns depend on the machine's load at 4x time: counted, not asserted here)
    assert log.ticks == 30 and 0 <= log.overruns <= log.ticks
    # both landed and disarmed, where they started
    for i, v in enumerate(rig.vehicles):
        assert v.vehicle.on_ground and not v.vehicle.armed
        assert math.hypot(v.vehicle.n, v.vehicle.e) < 1.0  # own zone = own local origin
        cmds = _commands(v)
        for cmd in (CMD_COMPONENT_ARM_DISARM, CMD_NAV_TAKEOFF, CMD_DO_SET_MODE, CMD_NAV_LAND):
            assert cmd in cmds, (i, cmds)
        # Hold before arming (PX4 may still be in its last user mode), then take off
        assert v.modes[:2] == ["HOLD", "TAKEOFF"] and "OFFBOARD" in v.modes and "LAND" in v.modes
        assert v.modes[-1] == "OFFBOARD"  # PX4: back to the last user mode after disarm
        assert not v.errors
        # setpoints streamed: no gap that PX4 would call an offboard loss (> 0.5 s here)
        times = np.array(v.setpoint_times)
        assert len(times) > 40 and np.diff(times).max() < 0.5
        # path setpoints: position, velocity and acceleration feed-forward, twice a tick
        assert v.accel_setpoints >= 55
    s = log.summary()
    # 30 ticks of a fixed 4 Hz world from rest: the calibrated vehicle is still catching up
    # (5 m on the kinematic backend; here the vehicles' threads share the interpreter with
    # the coordinator and MAVSDK at 4x time, and a vehicle that did not follow would be
    # 60 m behind by now)
    assert s["tracking_mean_m"] is not None and s["tracking_mean_m"] < 20.0
    # the world decided the cells: same actions, same record as the kinematic backend
    kin = KinematicBackend(fc.grid, rig.cfg.zones)
    ref = asyncio.run(Coordinator(kin, make_policy("smart_edf"), rig.cfg, None, fc).run_episode(0))
    assert log.record == ref.record
    assert np.array_equal(log.arrays()["cells"], ref.arrays()["cells"])


def test_four_test_vehicles_fly_incident_clusters_in_altitude_layers(rig4):
    """Issue 28, item 4: one mavsdk_server per vehicle on ports derived per instance, each
    link's vehicle the system its drone expects, the loop flown in altitude layers (1 m
    apart beyond two drones), the same record as the kinematic backend."""
    fc = _flight(max_ticks=20, pacing="fixed", stream_hz=10.0)
    log = _fly_rig(rig4, make_policy("smart_edf"), fc)
    assert log.aborted is None, log.events
    assert log.ticks == 20
    assert rig4.backend.system_ids == [1, 2, 3, 4]  # read from each link's HEARTBEAT
    for i, v in enumerate(rig4.vehicles):
        assert v.vehicle.on_ground and not v.vehicle.armed, i
        assert math.hypot(v.vehicle.n, v.vehicle.e) < 1.0, i  # on its own zone
        assert not v.errors and v.setpoints_received > 40, i
        assert np.diff(np.array(v.setpoint_times)).max() < 0.5, i
    takeoff = next(e for e in log.events if e["event"] == "takeoff")
    assert takeoff["layers_m"] == [2.5, 3.5, 4.5, 5.5]
    heights = log.arrays()["actual"][:, :, 2]  # above each vehicle's own ground reading
    assert np.allclose(heights.mean(axis=0), takeoff["layers_m"], atol=0.3), heights.mean(0)
    assert np.diff(heights, axis=1).min() > 0.5  # every tick: each drone above the last
    kin = KinematicBackend(fc.grid, rig4.cfg.zones)
    ref = asyncio.run(Coordinator(kin, make_policy("smart_edf"), rig4.cfg, None, fc).run_episode(0))
    assert log.record == ref.record
    assert np.array_equal(log.arrays()["cells"], ref.arrays()["cells"])


def test_a_link_to_another_vehicle_is_refused_before_anything_flies():
    # drones 0 and 1 given each other's links: vehicle 2 would fly to drone 0's zone. The
    # links are discovered together, so whichever drone's check ends first is the one named
    r = Rig(order=[1, 0])
    try:
        from ceda.flight.backends import FlightError

        swapped = r"drone (0: .* is MAVLink system 2, expected 1|1: .* system 1, expected 2)"
        with pytest.raises(FlightError, match=swapped):
            asyncio.run(r.backend.connect())
        assert all(CMD_COMPONENT_ARM_DISARM not in _commands(v) for v in r.vehicles)
    finally:
        asyncio.run(r.backend.close())
        r.close()


def test_a_port_in_use_is_named_before_any_server_starts():
    from ceda.flight.backends import FlightError

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("0.0.0.0", 0))
        port = taken.getsockname()[1]
        backend = MavsdkBackend(
            _flight().grid,
            EnvConfig().zones,
            urls=[f"udpin://0.0.0.0:{_free_port(socket.SOCK_DGRAM)}", f"udpin://0.0.0.0:{port}"],
            grpc_ports=[_free_port(socket.SOCK_STREAM), _free_port(socket.SOCK_STREAM)],
        )
        with pytest.raises(FlightError, match=f"drone 1: UDP port {port} of .* is in use"):
            asyncio.run(backend.connect())
    assert backend._servers == []
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        grpc = server.getsockname()[1]
        backend = MavsdkBackend(
            _flight().grid,
            EnvConfig().zones,
            grpc_ports=[_free_port(socket.SOCK_STREAM), grpc],
            urls=[f"udpin://0.0.0.0:{_free_port(socket.SOCK_DGRAM)}" for _ in range(2)],
        )
        with pytest.raises(FlightError, match=f"drone 1: gRPC port {grpc} is in use"):
            asyncio.run(backend.connect())
    assert backend._servers == []


class _Slow:
    """Smart EDF with its calls slowed by a wall-clock sleep (the first one by ``first_s``,
    every later one by ``every_s``): a policy loading its network, or one that stalls.
    The sleep releases the GIL, as a network's forward pass or a solver would."""

    name = "slow_smart_edf"

    def __init__(self, first_s: float = 0.0, every_s: float = 0.0) -> None:
        self.inner, self.first_s, self.every_s, self.calls = (
            make_policy("smart_edf"),
            first_s,
            every_s,
            0,
        )

    def reset(self, env, worlds=None) -> None:
        self.inner.reset(env, worlds)

    def act(self, obs, env):
        time.sleep(self.first_s if self.calls == 0 else self.every_s)
        self.calls += 1
        return self.inner.act(obs, env)


def _fly_rig(rig: Rig, policy, fc: FlightConfig, seed: int = 0):
    async def main():
        await rig.backend.connect()
        co = Coordinator(rig.backend, policy, rig.cfg, None, fc)
        try:
            return await co.run_episode(seed)
        finally:
            await rig.backend.close()

    return asyncio.run(main())


def _events(log) -> list[str]:
    return [e["event"] for e in log.events]


def test_a_slow_first_decision_flies_the_fixed_world_without_a_failsafe(rig):
    """Issue 28: on PX4 the first call of a process (2.2 s) blocked the event loop, and the
    flying start then read the stale samples as lost telemetry. Here it takes 3 s (12 s of
    simulated time, six telemetry timeouts)."""
    fc = _flight(max_ticks=30, pacing="fixed", stream_hz=10.0)
    policy = _Slow(first_s=3.0)
    log = _fly_rig(rig, policy, fc)
    assert log.aborted is None and log.failsafes == [], log.aborted
    names = _events(log)
    # the first decision was made before arming, and took its 3 s there
    warm = next(e for e in log.events if e["event"] == "warm_up_done")
    assert names.index("warm_up_done") < names.index("arm") and warm["wall_s"] >= 3.0
    assert log.start == ["full", "full"] and log.ticks == 30
    executed = int(log.arrays()["env_step"][-1])
    assert executed >= 25  # the world kept its 4 Hz (a tick may wait for a late step)
    assert log.record == unflown_record(rig.cfg, 0, executed)
    assert all(v.vehicle.on_ground and not v.vehicle.armed for v in rig.vehicles)


def test_a_policy_that_stalls_every_call_is_reported_as_overruns_not_lost_telemetry(rig):
    # every decision takes 0.15 s wall: 0.6 s simulated, 2.4 ticks
    fc = _flight(max_ticks=24, pacing="fixed", stream_hz=10.0)
    log = _fly_rig(rig, _Slow(every_s=0.15), fc)
    assert log.aborted is None and log.failsafes == [], log.aborted
    assert "telemetry" not in " ".join(str(e) for e in log.events if e["event"] == "failsafe")
    # the ticks went on without the policy: the world waited for its steps, and said so
    assert log.overrun_why.get("policy", 0) >= 5 and log.held_why.get("policy", 0) >= 5
    assert log.overruns >= log.overrun_why["policy"]
    executed = int(log.arrays()["env_step"][-1])
    assert executed < log.ticks
    assert log.record == unflown_record(rig.cfg, 0, executed)  # later, never different
    s = log.summary()
    assert s["overrun_why"]["policy"] == log.overrun_why["policy"]
    assert s["vehicles_down"] == [True, True]


def test_the_standing_start_tracks_like_the_kinematic_backend_after_a_slow_first_decision(rig):
    """Issue 28: tick 0 was taken before the slow first call, so the overdue ticks ran back
    to back and the world ran ahead of vehicles standing still (13-16 m on PX4, 7.5 m on
    the kinematic backend); here that would be 12 s of ticks at once. The clock now starts
    after the warm-up, with the vehicles on their cells: the first ticks (the world 6 m
    on at 8 m/s) match the kinematic backend within 0.5 m. The maximum (ticks 5-10, at
    8 m/s) also carries the MAVLink link's latency, which this loaded two-core machine at
    4x time puts at 0.3-1.4 m (0.4 m before issue 28 with a warm policy, at 2x): bounded
    at 1.5 m."""
    fc = _flight(max_ticks=30, pacing="fixed", fixed_start="standing", stream_hz=10.0)
    log = _fly_rig(rig, _Slow(first_s=3.0), fc)
    assert log.aborted is None, log.aborted
    kin = KinematicBackend(fc.grid, rig.cfg.zones)
    ref = asyncio.run(Coordinator(kin, make_policy("smart_edf"), rig.cfg, None, fc).run_episode(0))
    got, want = log.error_array(), ref.error_array()
    assert abs(np.nanmax(got[:3]) - np.nanmax(want[:3])) <= 0.5, (got[:3], want[:3])
    assert abs(np.nanmax(got) - np.nanmax(want)) <= 1.5, (np.nanmax(got), np.nanmax(want))
    assert log.arrays()["env_step"][:3].tolist() == [1, 2, 3]  # one step a tick, from tick 0


def test_silent_vehicle_triggers_hold_then_land(rig):
    fc = _flight()

    def pause(tick: int, log) -> None:
        if tick == 8:
            rig.vehicles[1].pause_telemetry()  # heartbeats go on, positions stop

    async def main():
        await rig.backend.connect()
        co = Coordinator(rig.backend, make_policy("smart_edf"), rig.cfg, None, fc, pause)
        try:
            return await co.run_episode(0)
        finally:
            await rig.backend.close()

    log = asyncio.run(main())
    assert log.aborted is not None and "telemetry of drone 1 lost" in log.aborted
    assert log.failsafes[0]["kind"] == "telemetry_lost" and log.failsafes[0]["drone"] == 1
    assert 8 <= log.ticks <= 8 + 3 * fc.tick_hz  # noticed within the bound (+ a margin)
    for v in rig.vehicles:
        # the coordinator commanded hold (AUTO.LOITER), then land
        modes = [(c.command, c.params[1], c.params[2]) for c in v.command_log()]
        assert (CMD_DO_SET_MODE, 4.0, 3.0) in modes
        assert CMD_NAV_LAND in _commands(v)
        hold_t = max(c.t for c in v.command_log() if c.command == CMD_DO_SET_MODE)
        land_t = max(c.t for c in v.command_log() if c.command == CMD_NAV_LAND)
        assert land_t - hold_t >= fc.hold_before_land_s - 0.3
    # the silent vehicle obeyed: it is coming down (or down) although it reports nothing
    assert rig.vehicles[1].vehicle.mode.name == "LAND"


@pytest.mark.slow
def test_dead_vehicle_is_reported_and_the_other_lands(rig):
    fc = _flight()

    def kill(tick: int, log) -> None:
        if tick == 6:
            rig.vehicles[0].kill()

    async def main():
        await rig.backend.connect()
        co = Coordinator(rig.backend, make_policy("smart_edf"), rig.cfg, None, fc, kill)
        try:
            return await co.run_episode(0)
        finally:
            await rig.backend.close()

    log = asyncio.run(main())
    assert "telemetry of drone 0 lost" in log.aborted
    failed = {(e["command"], e["drone"]) for e in log.events if e["event"] == "command_failed"}
    assert ("land", 0) in failed  # reported, not hidden
    assert CMD_NAV_LAND in _commands(rig.vehicles[1])
    assert rig.vehicles[1].vehicle.on_ground and not rig.vehicles[1].vehicle.armed
    assert log.vehicles_down == [None, True]  # nothing heard from drone 0: not claimed


def test_cancellation_lands_both_test_vehicles(rig):
    fc = _flight()
    holder: dict[str, asyncio.Task] = {}

    def interrupt(tick: int, log) -> None:
        if tick == 6:
            holder["task"].cancel()  # Ctrl-C cancels asyncio.run's main task

    async def main():
        await rig.backend.connect()
        co = Coordinator(rig.backend, make_policy("smart_edf"), rig.cfg, None, fc, interrupt)
        holder["task"] = asyncio.ensure_future(co.run_episode(0))
        try:
            await holder["task"]
        finally:
            await rig.backend.close()

    with pytest.raises(asyncio.CancelledError):
        asyncio.run(main())
    for v in rig.vehicles:
        assert CMD_NAV_LAND in _commands(v)
        # it landed and disarmed (PX4 then shows its last user mode again)
        assert v.vehicle.on_ground and not v.vehicle.armed


def test_a_second_episode_arms_although_px4_went_back_to_offboard(rig):
    fc = _flight(max_ticks=4)

    async def main():
        await rig.backend.connect()
        co = Coordinator(rig.backend, make_policy("smart_edf"), rig.cfg, None, fc)
        try:
            first = await co.run_episode(0)
            # PX4 1.16/1.17: after the landing and disarm it is back in OFFBOARD, and
            # arming there without a setpoint stream is refused, with PX4's reason
            await asyncio.sleep(0.5)
            modes = [rig.backend.flight_mode(i) for i in range(2)]
            refused = await rig.backend.arm(0)
            second = await co.run_episode(1)
            return first, modes, refused, second
        finally:
            await rig.backend.close()

    first, modes, refused, second = asyncio.run(main())
    assert first.aborted is None and modes == ["OFFBOARD", "OFFBOARD"]
    assert refused[0] is False
    assert "Arming denied: Resolve system health failures first" in refused[1]
    assert second.aborted is None, second.aborted
    for v in rig.vehicles:
        # the second flight switched to Hold (AUTO.LOITER) before it armed
        log = v.command_log()
        holds = [c.t for c in log if c.command == CMD_DO_SET_MODE and c.params[1:3] == (4.0, 3.0)]
        arms = [c.t for c in log if c.command == CMD_COMPONENT_ARM_DISARM and c.params[0] == 1]
        accepted = [
            c.t
            for c in log
            if c.command == CMD_COMPONENT_ARM_DISARM and c.params[0] == 1 and c.result == 0
        ]
        assert len(accepted) == 2 and any(h < accepted[1] for h in holds)
        assert len(arms) >= 2
        assert v.vehicle.on_ground and not v.vehicle.armed
    assert second.vehicles_down == [True, True]


@pytest.mark.slow
def test_fly_command_with_the_mavsdk_backend(tmp_path):
    r = Rig()
    try:
        result = CliRunner().invoke(
            app,
            [
                "fly",
                "--backend",
                "mavsdk",
                "--url",
                f"udpin://0.0.0.0:{r.ports[0]}",
                "--url",
                f"udpin://0.0.0.0:{r.ports[1]}",
                "--grpc-port",
                str(_free_port(socket.SOCK_STREAM)),
                "--speed-factor",
                str(SPEED),
                "--frame",
                "home",
                "--condition",
                "hazard",
                "--episodes",
                "1",
                "--max-ticks",
                "20",
                "--altitude",
                "2.5",
                "--telemetry-timeout",
                "2",
                "--out",
                str(tmp_path),
            ],
        )
    finally:
        r.close()
    assert result.exit_code == 0, result.output
    assert "hazard episode 1/1" in result.output
    assert (tmp_path / "flight.json").exists()


def _servers_on(ports: list[int]) -> list[int]:
    """pids of mavsdk_server processes serving one of these gRPC ports."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        serving = any(str(p).encode() in argv for p in ports)
        if argv and argv[0].endswith(b"mavsdk_server") and serving:
            pids.append(int(proc.name))
    return pids


def _fly_command(r: Rig, grpc: int, out: Path, *extra: str) -> list[str]:
    """``ceda fly`` against the rig's two test vehicles, one Smart EDF episode, as a
    subprocess command line."""
    return [
        sys.executable, "-m", "ceda.cli.main", "fly", "--backend", "mavsdk",
        "--url", f"udpin://0.0.0.0:{r.ports[0]}", "--url", f"udpin://0.0.0.0:{r.ports[1]}",
        "--grpc-port", str(grpc), "--speed-factor", str(SPEED), "--episodes", "1",
        "--altitude", "2.5", "--policy", "smart_edf", "--out", str(out), *extra,
    ]  # fmt: skip


@pytest.mark.slow
def test_ctrl_c_to_the_process_group_lands_the_vehicles(tmp_path):
    """A terminal's Ctrl-C is SIGINT to the whole foreground process group: ceda and
    anything in its group. The landing must still reach the vehicles."""
    r = Rig()
    grpc = _free_port(socket.SOCK_STREAM)
    cmd = _fly_command(r, grpc, tmp_path, "--telemetry-timeout", "2")
    # its own session: the process group we signal is ceda's, not pytest's
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    try:
        # wait until the closed loop runs: both vehicles in offboard for a while
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and proc.poll() is None:
            if all(v.modes.count("OFFBOARD") and v.setpoints_received > 80 for v in r.vehicles):
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
        assert _servers_on([grpc, grpc + 1]), "mavsdk_server not running"
        os.killpg(os.getpgid(proc.pid), signal.SIGINT)  # what the terminal does
        out, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
        r.close()
    text = out.decode()
    assert proc.returncode == 130, text
    for v in r.vehicles:
        assert CMD_NAV_LAND in _commands(v), text  # the landing reached the vehicle
        assert v.vehicle.on_ground and not v.vehicle.armed
    assert "drone 0 on the ground, disarmed" in text and "drone 1 on the ground" in text, text
    assert not _servers_on([grpc, grpc + 1])  # and the servers were stopped afterwards
    # and the record of the interrupted run was written (issue 28)
    data = json.loads((tmp_path / "flight.json").read_text())
    assert data["status"] == "interrupted"
    assert data["conditions"]["nominal"]["episodes"][0]["status"] == "interrupted"


def test_no_vehicle_is_a_clear_error_and_leaves_no_server(tmp_path):
    port = _free_port(socket.SOCK_DGRAM)
    backend = MavsdkBackend(
        _flight().grid,
        EnvConfig().zones,
        urls=[f"udpin://0.0.0.0:{port}", f"udpin://0.0.0.0:{_free_port(socket.SOCK_DGRAM)}"],
        grpc_ports=[_free_port(socket.SOCK_STREAM), _free_port(socket.SOCK_STREAM)],
        connect_timeout_s=1.0,
    )
    from ceda.flight.backends import FlightError
    from ceda.flight.report import fly_conditions

    with pytest.raises(FlightError, match=f"no vehicle on udpin://0.0.0.0:{port}"):
        asyncio.run(
            fly_conditions(
                backend,
                make_policy("smart_edf"),
                EnvConfig(),
                [parse_condition("nominal")],
                _flight(),
                1,
            )
        )
    assert backend._systems == []  # closed: its mavsdk_server was stopped


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("setpriv") is None, reason="needs util-linux setpriv (Linux)")
def test_a_killed_ceda_fly_leaves_no_mavsdk_server_behind(tmp_path):
    """SIGKILL runs no cleanup in ceda: the servers must go with it (parent-death signal),
    or they keep the gRPC ports and the vehicles' links of the next run."""
    r = Rig()
    grpc = _free_port(socket.SOCK_STREAM)
    cmd = _fly_command(r, grpc, tmp_path, "--quiet")
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and len(_servers_on([grpc, grpc + 1])) < 2:
            assert proc.poll() is None
            time.sleep(0.1)
        assert len(_servers_on([grpc, grpc + 1])) == 2, "mavsdk_server not running"
        proc.kill()  # SIGKILL: no atexit, no finally
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and _servers_on([grpc, grpc + 1]):
            time.sleep(0.1)
        left = _servers_on([grpc, grpc + 1])
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in _servers_on([grpc, grpc + 1]):
            os.kill(pid, signal.SIGKILL)
        r.close()
    assert not left, f"mavsdk_server outlived a killed ceda: pids {left}"
