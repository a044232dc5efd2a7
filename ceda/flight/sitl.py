"""A MAVLink test vehicle: a small simulated PX4 autopilot the real MAVSDK can fly.

:class:`TestVehicle` speaks enough of the PX4 MAVLink dialect over UDP for MAVSDK-Python
3.x (its bundled ``mavsdk_server``) to discover it, arm it, take off, switch to offboard,
stream position setpoints, read telemetry, land and disarm — the whole path the ``mavsdk``
backend uses against PX4 SITL. It moves with the same multirotor model as the
``kinematic`` backend (:mod:`ceda.flight.vehicle`), on a clock that can run faster than
real time (``speed_factor``, like ``PX4_SIM_SPEED_FACTOR``).

Like PX4 SITL instance ``i``, vehicle ``i`` has system id ``i + 1`` and sends to
``127.0.0.1:14540 + i`` (where ``mavsdk_server`` listens with ``udpin://0.0.0.0:1454x``);
replies come back to the port it sends from.

What it implements (PX4 v1.16 behaviour, simplified):

* sends HEARTBEAT (``MAV_AUTOPILOT_PX4``, quadrotor, PX4 custom main/sub modes, armed
  flag), LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE, EXTENDED_SYS_STATE (landed
  state), SYS_STATUS (sensor health incl. the pre-arm bit, battery), BATTERY_STATUS,
  GPS_RAW_INT and HOME_POSITION at fixed rates (SET_MESSAGE_INTERVAL is honoured);
* answers COMMAND_LONG / COMMAND_INT with COMMAND_ACK: ARM_DISARM (refused before the
  pre-arm checks pass, in the air, and in OFFBOARD without a live setpoint stream, each
  refusal with PX4's reason in a STATUSTEXT), NAV_TAKEOFF (MIS_TAKEOFF_ALT), NAV_LAND,
  NAV_RETURN_TO_LAUNCH, DO_SET_MODE (offboard only while setpoints stream, as PX4),
  SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES,
  GET_HOME_POSITION; anything else is acked ``UNSUPPORTED`` so MAVSDK never waits;
* SET_MODE, SET_POSITION_TARGET_LOCAL_NED (position, velocity and acceleration feed-forward,
  by ``type_mask``), the parameter protocol (read, list, set; PX4's float parameters),
  TIMESYNC and PING.
* PX4 1.16/1.17's mode memory: after a landing and disarm it returns to the last
  user-selected mode that allows arming (OFFBOARD after an offboard flight), so a second
  flight must switch to Hold before it can arm (FIELD-NOTES);
* fault injection for tests: :meth:`pause_telemetry` (only HEARTBEAT and acks go out)
  and :meth:`kill` (the process "dies": nothing is sent any more).

Run two from a shell (``python -m ceda.flight.sitl --vehicles 2``) to try
``ceda fly --backend mavsdk`` without PX4.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import select
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ceda.flight.geometry import latlon_at
from ceda.flight.vehicle import FlightMode, LandedState, MultirotorParams, SimMultirotor

# PX4 default home (Zurich), as in PX4 SITL
DEFAULT_LAT, DEFAULT_LON, DEFAULT_ALT = 47.397742, 8.545594, 488.0

# PX4 custom modes: custom_mode = main << 16 | sub << 24
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
_MODE_TO_PX4 = {
    FlightMode.POSCTL: (3, 0),
    FlightMode.OFFBOARD: (6, 0),
    FlightMode.TAKEOFF: (4, 2),
    FlightMode.HOLD: (4, 3),
    FlightMode.LAND: (4, 6),
    FlightMode.RTL: (4, 5),
}

# MAVLink constants used here (common.xml)
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4
MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED = 0, 1
MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED = 2, 3, 4
MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32 = 6, 9
MAV_SEVERITY_CRITICAL, MAV_SEVERITY_INFO = 2, 6
CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 20, 21, 22
CMD_DO_SET_MODE, CMD_COMPONENT_ARM_DISARM, CMD_GET_HOME_POSITION = 176, 400, 410
CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE, CMD_REQUEST_CAPABILITIES = 511, 512, 520
FORCE_DISARM_MAGIC = 21196
# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, motor outputs, AHRS, pre-arm check
_SENSORS = 1 | 2 | 4 | 8 | 32 | 0x8000 | 0x200000
_PREARM = 0x10000000
# SET_POSITION_TARGET_LOCAL_NED type_mask bits
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111000
_IGNORE_ACC = 0b111000000

# message ids of the streams
MSG_IDS = {
    "HEARTBEAT": 0,
    "SYS_STATUS": 1,
    "GPS_RAW_INT": 24,
    "ATTITUDE": 30,
    "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33,
    "BATTERY_STATUS": 147,
    "AUTOPILOT_VERSION": 148,
    "HOME_POSITION": 242,
    "EXTENDED_SYS_STATE": 245,
}
DEFAULT_RATES_HZ = {  # simulated-time rates (PX4's "onboard" link sends comparable ones)
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 2.0,
    "GPS_RAW_INT": 2.0,
    "ATTITUDE": 10.0,
    "LOCAL_POSITION_NED": 20.0,
    "GLOBAL_POSITION_INT": 5.0,
    "BATTERY_STATUS": 1.0,
    "HOME_POSITION": 0.5,
    "EXTENDED_SYS_STATE": 5.0,
}
PARAMS: dict[str, tuple[float, int]] = {  # name -> (value, MAV_PARAM_TYPE)
    "MIS_TAKEOFF_ALT": (2.5, MAV_PARAM_TYPE_REAL32),
    "MPC_XY_VEL_MAX": (12.0, MAV_PARAM_TYPE_REAL32),
    "MPC_LAND_SPEED": (0.7, MAV_PARAM_TYPE_REAL32),
    "MPC_TKO_SPEED": (1.5, MAV_PARAM_TYPE_REAL32),
    "COM_DISARM_LAND": (2.0, MAV_PARAM_TYPE_REAL32),
    "COM_OF_LOSS_T": (1.0, MAV_PARAM_TYPE_REAL32),
    "NAV_DLL_ACT": (0.0, MAV_PARAM_TYPE_INT32),
    "NAV_RCL_ACT": (0.0, MAV_PARAM_TYPE_INT32),
}

_mavlink_module: Any = None


def _mavlink() -> Any:
    """pymavlink's MAVLink 2 ``common`` dialect (imported on first use: it is large)."""
    global _mavlink_module
    if _mavlink_module is None:
        from pymavlink.dialects.v20 import common

        _mavlink_module = common
    return _mavlink_module


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def decode_px4_custom_mode(custom: int) -> tuple[int, int]:
    return (custom >> 16) & 0xFF, (custom >> 24) & 0xFF


@dataclass
class CommandRecord:
    """One command the vehicle received (tests read these)."""

    t: float  # simulated time
    command: int
    params: tuple[float, ...]
    result: int
    note: str = ""


class _Writer:
    """The file-like object pymavlink writes packed messages to."""

    def __init__(self, sock: socket.socket, dest: tuple[str, int]) -> None:
        self.sock, self.dest = sock, dest
        self.enabled = True

    def write(self, buf: bytes) -> None:
        if not self.enabled:
            return
        # nobody listening yet (ICMP port unreachable) is normal before mavsdk_server starts
        with contextlib.suppress(OSError):
            self.sock.sendto(buf, self.dest)


@dataclass
class _Stream:
    period: float
    due: float = 0.0


@dataclass
class TestVehicleConfig:
    """Where a test vehicle is and how it talks."""

    port: int = 14540  # where mavsdk_server listens (udpin)
    host: str = "127.0.0.1"
    sysid: int = 1
    speed_factor: float = 1.0  # simulated seconds per wall second
    home_lat: float = DEFAULT_LAT
    home_lon: float = DEFAULT_LON
    home_alt: float = DEFAULT_ALT
    ground_down: float = 0.5  # local down on the ground (PX4 SITL: 0.2–0.8 m)
    pos_noise_m: float = 0.05  # white noise on the reported position
    seed: int = 0
    rates_hz: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_RATES_HZ))
    params: MultirotorParams = field(default_factory=MultirotorParams)


class TestVehicle:
    """One simulated PX4 on one UDP link, run by a background thread (:meth:`start`)."""

    __test__ = False  # not a pytest test class despite the name

    def __init__(self, config: TestVehicleConfig | None = None, **kwargs: Any) -> None:
        self.cfg = config or TestVehicleConfig(**kwargs)
        if not self.cfg.speed_factor > 0:
            raise ValueError(f"speed_factor = {self.cfg.speed_factor!r} must be > 0")
        self.vehicle = SimMultirotor(self.cfg.params, ground_down=self.cfg.ground_down)
        self.params = {k: list(v) for k, v in PARAMS.items()}
        self.params["MIS_TAKEOFF_ALT"][0] = self.cfg.params.takeoff_alt
        self.commands: list[CommandRecord] = []
        self.setpoints_received = 0
        self.accel_setpoints = 0  # of them, with acceleration feed-forward
        self.setpoint_times: list[float] = []  # simulated times of received setpoints
        self.modes: list[str] = []  # mode changes, in order
        self.gcs_seen = False
        self.received: Counter[str] = Counter()  # message types received (diagnostics)
        self.errors: list[str] = []  # messages the vehicle could not handle
        self.status_texts: list[str] = []  # STATUSTEXTs it sent (refusal reasons)
        self._text_id = 0
        self._rng = np.random.default_rng(self.cfg.seed)
        self._lock = threading.RLock()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self._telemetry_paused = False
        self._dead = False
        self._streams = {
            name: _Stream(1.0 / hz) for name, hz in self.cfg.rates_hz.items() if hz > 0
        }
        self._mav: Any = None
        self._writer: _Writer | None = None
        self._last_mode = self.vehicle.mode

    # ------------------------------------------------------------ lifecycle

    def start(self) -> TestVehicle:
        mav = _mavlink()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.setblocking(False)
        self._writer = _Writer(self._sock, (self.cfg.host, self.cfg.port))
        self._mav = mav.MAVLink(self._writer, srcSystem=self.cfg.sysid, srcComponent=1)
        self._mav.robust_parsing = True  # unknown or corrupt packets are skipped, not raised
        self._running = True
        self._thread = threading.Thread(
            target=self._run, name=f"test-vehicle-{self.cfg.sysid}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def pause_telemetry(self, paused: bool = True) -> None:
        """Stop (or resume) every stream but HEARTBEAT; commands are still answered."""
        self._telemetry_paused = paused

    def kill(self) -> None:
        """The autopilot dies: from now on nothing is sent, nothing is answered."""
        self._dead = True
        if self._writer is not None:
            self._writer.enabled = False

    def __enter__(self) -> TestVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def sim_time(self) -> float:
        return self.vehicle.t

    def command_log(self) -> list[CommandRecord]:
        with self._lock:
            return list(self.commands)

    # ------------------------------------------------------------ main loop

    def _run(self) -> None:
        last = time.monotonic()
        while self._running:
            timeout = 0.005
            assert self._sock is not None
            try:
                ready, _, _ = select.select([self._sock], [], [], timeout)
            except (OSError, ValueError):
                break
            if ready:
                self._drain()
            now = time.monotonic()
            dt = (now - last) * self.cfg.speed_factor
            last = now
            with self._lock:
                self.vehicle.advance(dt)
                self._note_mode()
                if not self._dead:
                    self._send_streams()

    def _drain(self) -> None:
        assert self._sock is not None
        while True:
            try:
                data = self._sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self._dead:
                continue
            try:
                msgs = self._mav.parse_buffer(data) or []
            except Exception:
                continue
            for m in msgs:
                with self._lock:
                    try:
                        self._handle(m)
                    except Exception as exc:
                        self.errors.append(f"{m.get_type()}: {exc!r}")

    def _note_mode(self) -> None:
        if self.vehicle.mode != self._last_mode:
            self._last_mode = self.vehicle.mode
            self.modes.append(self.vehicle.mode.name)

    # ------------------------------------------------------------ streams

    def _send_streams(self) -> None:
        t = self.vehicle.t
        for name, s in self._streams.items():
            if t + 1e-9 < s.due:
                continue
            s.due = max(s.due + s.period, t)
            if self._telemetry_paused and name != "HEARTBEAT":
                continue
            self._send(name)

    def _send(self, name: str) -> None:
        """Send one message of the stream ``name`` (each has its own method below)."""
        getattr(self, f"_send_{name.lower()}")(int(self.vehicle.t * 1000) & 0xFFFFFFFF)

    def _send_heartbeat(self, ms: int) -> None:
        v = self.vehicle
        main, sub = _MODE_TO_PX4[v.mode]
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
        if main in (4, 6):
            flags |= MAV_MODE_FLAG_GUIDED_ENABLED
        if main == 4:
            flags |= MAV_MODE_FLAG_AUTO_ENABLED
        if v.armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        self._mav.heartbeat_send(
            MAV_TYPE_QUADROTOR,
            MAV_AUTOPILOT_PX4,
            flags,
            px4_custom_mode(main, sub),
            MAV_STATE_ACTIVE if v.armed else MAV_STATE_STANDBY,
        )

    def _send_local_position_ned(self, ms: int) -> None:
        v = self.vehicle
        noise = self._rng.standard_normal(3) * self.cfg.pos_noise_m
        self._mav.local_position_ned_send(
            ms, v.n + noise[0], v.e + noise[1], v.d + 0.5 * noise[2], v.vn, v.ve, v.vd
        )

    def _send_global_position_int(self, ms: int) -> None:
        v, c = self.vehicle, self.cfg
        lat, lon = latlon_at(c.home_lat, c.home_lon, v.n, v.e)
        self._mav.global_position_int_send(
            ms,
            int(lat * 1e7),
            int(lon * 1e7),
            int((c.home_alt + v.height) * 1000),
            int(v.height * 1000),
            int(v.vn * 100),
            int(v.ve * 100),
            int(v.vd * 100),
            int(math.degrees(v.yaw) % 360 * 100),
        )

    def _send_attitude(self, ms: int) -> None:
        # the model's tilt vector (towards north, east) in the body frame
        v = self.vehicle
        cy, sy = math.cos(v.yaw), math.sin(v.yaw)
        forward = cy * v.tilt_n + sy * v.tilt_e
        right = -sy * v.tilt_n + cy * v.tilt_e
        self._mav.attitude_send(ms, right, -forward, v.yaw, 0.0, 0.0, 0.0)

    def _send_extended_sys_state(self, ms: int) -> None:
        self._mav.extended_sys_state_send(0, int(self.vehicle.landed_state))

    def _send_sys_status(self, ms: int) -> None:
        health = _SENSORS | (_PREARM if self.vehicle.ready else 0)
        load, millivolts = 200, 16_200  # 20 % load, a 4S pack
        present = _SENSORS | _PREARM
        self._mav.sys_status_send(
            present,
            present,
            health,
            load,
            millivolts,
            -1,
            self._battery_percent(),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _send_battery_status(self, ms: int) -> None:
        cells = [4050] * 4 + [0xFFFF] * 6
        self._mav.battery_status_send(0, 0, 0, 2500, cells, -1, -1, -1, self._battery_percent())

    def _send_gps_raw_int(self, ms: int) -> None:
        v, c = self.vehicle, self.cfg
        lat, lon = latlon_at(c.home_lat, c.home_lon, v.n, v.e)
        self._mav.gps_raw_int_send(
            int(v.t * 1e6),
            3,  # 3D fix
            int(lat * 1e7),
            int(lon * 1e7),
            int((c.home_alt + v.height) * 1000),
            80,
            120,
            int(math.hypot(v.vn, v.ve) * 100),
            0xFFFF,
            12,
        )

    def _send_home_position(self, ms: int) -> None:
        c = self.cfg
        self._mav.home_position_send(
            int(c.home_lat * 1e7),
            int(c.home_lon * 1e7),
            int(c.home_alt * 1000),
            0.0,
            0.0,
            self.vehicle.ground_down,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
        )

    def _send_autopilot_version(self, ms: int) -> None:
        self._mav.autopilot_version_send(
            0xE4EF,  # PX4's capability bits (mission int, command int, param float, ...)
            (1 << 24) | (16 << 16) | (0 << 8) | 255,  # "v1.16.0" release
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            1000 + self.cfg.sysid,
        )

    def _battery_percent(self) -> int:
        return max(0, 100 - int(self.vehicle.t / 60.0))  # a slow drain, 1 % per minute

    # ------------------------------------------------------------ incoming

    def _handle(self, m: Any) -> None:
        kind = m.get_type()
        self.received[kind] += 1
        if kind == "HEARTBEAT":
            self.gcs_seen = True
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(m)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(m)
        elif kind == "SET_MODE":
            main, sub = decode_px4_custom_mode(int(m.custom_mode))
            self._set_mode(main, sub)
        elif kind in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET"):
            self._param(m)
        elif kind == "TIMESYNC":
            if int(m.tc1) == 0:
                self._mav.timesync_send(int(time.monotonic() * 1e9), int(m.ts1))
        elif kind == "PING" and int(m.target_system) == 0:  # a request, not a reply
            self._mav.ping_send(
                int(m.time_usec), int(m.seq), m.get_srcSystem(), m.get_srcComponent()
            )

    def _setpoint(self, m: Any) -> None:
        if int(m.target_system) not in (0, self.cfg.sysid):
            return
        mask = int(m.type_mask)
        pos = None if mask & _IGNORE_POS == _IGNORE_POS else (float(m.x), float(m.y), float(m.z))
        vel = (0.0, 0.0, 0.0)
        if mask & _IGNORE_VEL != _IGNORE_VEL:
            vel = (float(m.vx), float(m.vy), float(m.vz))
            vel = tuple(0.0 if not math.isfinite(x) else x for x in vel)  # type: ignore[assignment]
        if pos is not None and not all(math.isfinite(x) for x in pos):
            pos = None
        acc = (0.0, 0.0)
        if mask & _IGNORE_ACC != _IGNORE_ACC:  # acceleration feed-forward (PX4 uses it)
            acc = (float(m.afx), float(m.afy))
            acc = tuple(0.0 if not math.isfinite(x) else x for x in acc)  # type: ignore[assignment]
            self.accel_setpoints += 1
        self.vehicle.set_offboard_setpoint(pos, vel, float(m.yaw), acc)
        self.setpoints_received += 1
        self.setpoint_times.append(self.vehicle.t)

    def _set_mode(self, main: int, sub: int) -> tuple[int, str]:
        v = self.vehicle
        if main == PX4_MAIN["OFFBOARD"]:
            ok, why = v.start_offboard()
        elif main == PX4_MAIN["AUTO"] and sub == PX4_AUTO_SUB["LOITER"]:
            ok, why = v.hold()
        elif main == PX4_MAIN["AUTO"] and sub == PX4_AUTO_SUB["LAND"]:
            ok, why = v.land()
        elif main == PX4_MAIN["AUTO"] and sub == PX4_AUTO_SUB["TAKEOFF"]:
            ok, why = v.takeoff(self.params["MIS_TAKEOFF_ALT"][0])
        elif main == PX4_MAIN["AUTO"] and sub == PX4_AUTO_SUB["RTL"]:
            ok, why = v.return_to_launch()
        elif main in (PX4_MAIN["MANUAL"], PX4_MAIN["ALTCTL"], PX4_MAIN["POSCTL"], 7):
            ok, why = v.set_posctl()
        else:
            return MAV_RESULT_DENIED, f"mode {main}/{sub} not available"
        # PX4 rejects a mode it cannot enter now as "temporarily rejected"
        return (MAV_RESULT_ACCEPTED if ok else MAV_RESULT_TEMPORARILY_REJECTED), why

    def _command(self, m: Any) -> None:
        if int(m.target_system) not in (0, self.cfg.sysid):
            return
        cmd = int(m.command)
        if m.get_type() == "COMMAND_LONG":
            params = tuple(float(getattr(m, f"param{k}")) for k in range(1, 8))
        else:  # COMMAND_INT: x, y are scaled integers, z a float
            params = (
                float(m.param1),
                float(m.param2),
                float(m.param3),
                float(m.param4),
                float(m.x),
                float(m.y),
                float(m.z),
            )
        # MAVSDK leaves unused parameters NaN
        params = tuple(p if math.isfinite(p) else math.nan for p in params)
        v = self.vehicle
        result, note = MAV_RESULT_UNSUPPORTED, ""
        name: str | None = None
        if cmd == CMD_COMPONENT_ARM_DISARM:
            if params[0] >= 0.5:
                ok, note = v.arm()
            else:
                ok, note = v.disarm(force=params[1] == FORCE_DISARM_MAGIC)
            result = MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
            if not ok:  # PX4 says why in a STATUSTEXT next to the bare COMMAND_ACK
                self.status_text(note, MAV_SEVERITY_CRITICAL)
        elif cmd == CMD_NAV_TAKEOFF:
            height = self.params["MIS_TAKEOFF_ALT"][0]
            if math.isfinite(params[6]):  # an AMSL altitude was given
                height = params[6] - self.cfg.home_alt
            ok, note = v.takeoff(height)
            result = MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        elif cmd == CMD_NAV_LAND:
            ok, note = v.land()
            result = MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        elif cmd == CMD_NAV_RETURN_TO_LAUNCH:
            ok, note = v.return_to_launch()
            result = MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED
        elif cmd == CMD_DO_SET_MODE:
            main = int(params[1]) if math.isfinite(params[1]) else -1
            sub = int(params[2]) if math.isfinite(params[2]) else 0
            result, note = self._set_mode(main, sub)
        elif cmd == CMD_SET_MESSAGE_INTERVAL:
            if math.isfinite(params[0]) and math.isfinite(params[1]):
                result = self._set_interval(int(params[0]), params[1])
        elif cmd in (CMD_REQUEST_MESSAGE, CMD_REQUEST_CAPABILITIES, CMD_GET_HOME_POSITION):
            msg_id = {CMD_REQUEST_CAPABILITIES: 148, CMD_GET_HOME_POSITION: 242}.get(
                cmd, int(params[0]) if math.isfinite(params[0]) else -1
            )
            name = next((n for n, i in MSG_IDS.items() if i == msg_id), None)
            if name is not None:
                result = MAV_RESULT_ACCEPTED
        self._mav.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if result == MAV_RESULT_ACCEPTED and name is not None:
            self._send(name)  # the requested message follows its ack, as in PX4
        self.commands.append(CommandRecord(v.t, cmd, params, result, note))

    def status_text(self, text: str, severity: int = MAV_SEVERITY_INFO) -> None:
        """Send a STATUSTEXT (PX4's ``mavlink_log_*``), as PX4 does with its refusals."""
        self.status_texts.append(text)
        if self._dead or self._mav is None:
            return
        raw = text.encode("ascii", "replace")
        if len(raw) < 50:
            self._mav.statustext_send(severity, raw)
            return
        # MAVLink 2: longer texts go in 50-byte chunks with one id, ended by a short one
        self._text_id = self._text_id % 0xFFFF + 1
        for seq, k in enumerate(range(0, len(raw) + 1, 50)):
            self._mav.statustext_send(severity, raw[k : k + 50], self._text_id, seq)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        name = next((n for n, i in MSG_IDS.items() if i == msg_id), None)
        if name is None or name == "AUTOPILOT_VERSION":
            return MAV_RESULT_UNSUPPORTED
        if interval_us < 0:
            self._streams.pop(name, None)
        else:
            hz = DEFAULT_RATES_HZ.get(name, 1.0) if interval_us == 0 else 1e6 / interval_us
            self._streams[name] = _Stream(1.0 / max(hz, 1e-3), self.vehicle.t)
        return MAV_RESULT_ACCEPTED

    def _param(self, m: Any) -> None:
        kind = m.get_type()
        names = list(self.params)
        if kind == "PARAM_REQUEST_LIST":
            for name in names:
                self._param_value(name)
            return
        if kind == "PARAM_REQUEST_READ":
            idx = int(m.param_index)
            name = names[idx] if 0 <= idx < len(names) else str(m.param_id)
            if name in self.params:
                self._param_value(name)
            return
        name = str(m.param_id)  # PARAM_SET
        value = float(m.param_value)
        kind_id = int(m.param_type)
        if kind_id == MAV_PARAM_TYPE_INT32:  # PX4 packs integers bytewise into the float
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])
        # MIS_TAKEOFF_ALT (MAVSDK's set_takeoff_altitude) is read at the next takeoff
        self.params[name] = [value, kind_id if name not in self.params else self.params[name][1]]
        self._param_value(name)

    def _param_value(self, name: str) -> None:
        value, kind = self.params[name]
        wire = float(value)
        if kind == MAV_PARAM_TYPE_INT32:
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        names = list(self.params)
        self._mav.param_value_send(name.encode("ascii"), wire, kind, len(names), names.index(name))


# ---------------------------------------------------------------------- fleets


def start_test_vehicles(
    count: int,
    base_port: int = 14540,
    speed_factor: float = 1.0,
    home_ne: Sequence[tuple[float, float]] | None = None,
    ground_down: Sequence[float] | None = None,
    seed: int = 0,
    params: MultirotorParams | None = None,
    ports: Sequence[int] | None = None,
) -> list[TestVehicle]:
    """Start ``count`` vehicles like PX4 SITL instances: vehicle ``i`` is system ``i + 1``
    sending to ``base_port + i`` (or ``ports[i]``). ``home_ne`` places each vehicle's home
    (its local origin) at grid-frame metres; its GPS home is offset accordingly, so the
    ``home`` frame mode of the mavsdk backend can recover the layout."""
    vehicles = []
    for i in range(count):
        n, e = home_ne[i] if home_ne is not None else (0.0, 0.0)
        lat, lon = latlon_at(DEFAULT_LAT, DEFAULT_LON, n, e)
        gd = ground_down[i] if ground_down is not None else 0.3 + 0.2 * i
        cfg = TestVehicleConfig(
            port=ports[i] if ports is not None else base_port + i,
            sysid=i + 1,
            speed_factor=speed_factor,
            home_lat=lat,
            home_lon=lon,
            ground_down=gd,
            seed=seed + i,
            params=params or MultirotorParams(),
        )
        vehicles.append(TestVehicle(cfg).start())
    return vehicles


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m ceda.flight.sitl",
        description="Run MAVLink test vehicles (simulated PX4) until Ctrl-C.",
    )
    ap.add_argument("--vehicles", type=int, default=2)
    ap.add_argument("--base-port", type=int, default=14540)
    ap.add_argument("--speed-factor", type=float, default=1.0)
    ap.add_argument(
        "--home",
        nargs="*",
        default=None,
        help="grid-frame north,east metres of each vehicle's home, e.g. 4,4 94,94",
    )
    args = ap.parse_args(argv)
    if args.vehicles < 1:
        ap.error(f"--vehicles {args.vehicles} must be >= 1")
    home = None
    if args.home:
        if len(args.home) != args.vehicles:
            ap.error(f"--home needs {args.vehicles} north,east pairs, got {args.home}")
        home = [tuple(float(v) for v in h.split(",")) for h in args.home]
    vehicles = start_test_vehicles(
        args.vehicles,
        args.base_port,
        args.speed_factor,
        home_ne=home,  # type: ignore[arg-type]
    )
    for v in vehicles:
        print(f"test vehicle sysid {v.cfg.sysid} -> udp {v.cfg.host}:{v.cfg.port}")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        for v in vehicles:
            v.stop()


if __name__ == "__main__":  # pragma: no cover
    main()

__all__ = [
    "CommandRecord",
    "LandedState",
    "TestVehicle",
    "TestVehicleConfig",
    "main",
    "start_test_vehicles",
]
