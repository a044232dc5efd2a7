"""The mavsdk backend end to end: real MAVSDK-Python 3.x (its bundled mavsdk_server) flies
two MAVLink test vehicles (ceda.flight.sitl) on loopback, time-compressed 4x."""

from __future__ import annotations

import asyncio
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
    """Two test vehicles on free ports and a MavsdkBackend connected to them."""

    def __init__(self, frame: str = "lz") -> None:
        self.cfg = EnvConfig()
        grid = _flight().grid
        self.ports = [_free_port(socket.SOCK_DGRAM) for _ in range(2)]
        self.grpc = [_free_port(socket.SOCK_STREAM) for _ in range(2)]
        home = grid.cell_to_ne(np.array(self.cfg.zones))  # each vehicle boots on its zone
        self.vehicles: list[TestVehicle] = start_test_vehicles(
            2, ports=self.ports, speed_factor=SPEED, home_ne=[tuple(h) for h in home]
        )
        self.backend = MavsdkBackend(
            grid,
            self.cfg.zones,
            urls=[f"udpin://0.0.0.0:{p}" for p in self.ports],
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
