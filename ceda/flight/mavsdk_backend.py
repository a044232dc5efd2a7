"""The ``mavsdk`` backend: MAVSDK-Python 3.x (classic gRPC API, bundled ``mavsdk_server``).

One :class:`mavsdk.System` per drone, each with its own ``mavsdk_server`` on its own gRPC
port (``grpc_base_port + i``) and its own MAVLink link (``udpin://0.0.0.0:14540 + i`` by
default: PX4 SITL instance ``i``, ``px4 -i i``, sends its API link to 14540 + i and is
MAVLink system ``i + 1``). MAVSDK 3.x still accepts the older ``udp://:14540`` spelling
(with a deprecation warning from ``mavsdk_server``).

**Fleets of N.** Every port is derived per instance and checked before anything starts:
the links' local ports and the gRPC ports must be distinct, valid and free (a
``mavsdk_server`` whose UDP bind fails does not exit, it waits for ever, and gRPC lets a
second server share a listening port), and each link's vehicle must be the system the
drone expects (``sysids``, default ``i + 1``): with six instances a swapped port would
otherwise fly one vehicle as another drone, towards another landing zone. PX4 instances
from 10 on all send to 14549 (``px4-rc.mavlink``), which one server per port cannot tell
apart: the default URLs stop at ten drones.

Control is offboard position (``set_position_velocity_ned``): MAVSDK re-sends the last
setpoint by itself between our ticks, so the stream PX4 needs never stops while the
coordinator runs; a setpoint is streamed before ``offboard.start()``. Heights are
commanded relative to each vehicle's ground reading taken before arming (PX4's local
``down`` reads 0.2–0.8 m on the ground). The backend clock is wall time times
``speed_factor`` (set it to ``PX4_SIM_SPEED_FACTOR`` when PX4 runs faster than real time).

**Its own ``mavsdk_server`` processes.** MAVSDK-Python 3.x would start ``mavsdk_server``
as a child in the caller's process group, where a terminal's Ctrl-C (SIGINT to the whole
group) kills it together with ``ceda`` and no landing command can reach the vehicles any
more. The backend therefore starts each server itself, in a session and process group of
its own, connects ``System(mavsdk_server_address=...)`` to it, and stops it in
:meth:`MavsdkBackend.close` (and at interpreter exit, whatever happens), after the
landing commands went out.

**Why a refusal happened.** PX4 answers a refused command with a bare ``COMMAND_DENIED``
and says why in a STATUSTEXT ("Arming denied: Resolve system health failures first");
the backend keeps each vehicle's recent status texts and puts them into the refusal.

Frames (``frame``): ``lz`` — each vehicle booted on its own landing zone, so its local
origin is that zone's centre; ``shared`` — all vehicles share one local frame and the
grid origin is given in it; ``home`` — vehicle 0 booted on its landing zone and the others'
local origins are placed from their GPS home positions relative to vehicle 0's.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import shutil
import socket
import subprocess
import sys
import time
import warnings
from collections import deque
from collections.abc import Coroutine, Iterable, Sequence
from pathlib import Path
from typing import Any

from ceda.errors import CedaError
from ceda.flight.backends import FlightBackend, FlightError, Telemetry
from ceda.flight.geometry import GridFrame, VehicleFrame, frames_at_cells, ne_offset_m
from ceda.flight.timeouts import within
from ceda.flight.vehicle import LandedState

FRAMES = ("lz", "shared", "home")
DEFAULT_BASE_PORT = 14540
DEFAULT_GRPC_PORT = 50051
# PX4 instance i >= 10 sends its API link to 14549, the same port (px4-rc.mavlink)
MAX_PX4_INSTANCES = 10


STATUS_TEXT_S = 3.0  # status texts this recent explain a refusal
_SERVERS: set[subprocess.Popen[bytes]] = set()  # started here, stopped at exit at the latest


def _stop_server(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=3.0)
    _SERVERS.discard(proc)


@atexit.register
def _stop_all_servers() -> None:
    for proc in list(_SERVERS):
        with contextlib.suppress(Exception):
            _stop_server(proc)


def server_binary(mavsdk: Any) -> Path:
    """The ``mavsdk_server`` bundled with MAVSDK-Python."""
    path = Path(mavsdk.__file__).parent / "bin" / "mavsdk_server"
    if not path.exists():
        raise CedaError(
            f"MAVSDK-Python has no bundled mavsdk_server at {path} (this platform's wheel "
            "ships none): install one and put it there"
        )
    return path


def start_server(binary: Path, grpc_port: int, url: str) -> subprocess.Popen[bytes]:
    """``mavsdk_server -p PORT URL`` in a session (and so a process group) of its own: a
    terminal's SIGINT to ceda's group does not reach it. On Linux it also gets SIGTERM
    when ceda dies without cleaning up (SIGKILL, a crash): util-linux ``setpriv
    --pdeathsig`` sets it and then becomes the server (exec), so no server outlives ceda."""
    argv = [str(binary), "-p", str(grpc_port), url]
    setpriv = shutil.which("setpriv") if sys.platform.startswith("linux") else None
    if setpriv is not None:
        argv = [setpriv, "--pdeathsig", "TERM", "--", *argv]
    proc = subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    _SERVERS.add(proc)
    return proc


def default_urls(n: int, base_port: int = DEFAULT_BASE_PORT) -> list[str]:
    """Drone ``i`` listens where PX4 SITL instance ``i`` sends: ``base_port + i``."""
    if n > MAX_PX4_INSTANCES:
        raise CedaError(
            f"{n} drones: PX4 SITL instances from {MAX_PX4_INSTANCES} on all send to "
            f"{DEFAULT_BASE_PORT + MAX_PX4_INSTANCES - 1}; give one --url per drone"
        )
    check_port(base_port, "--mavlink-port")
    if base_port + n - 1 > 65535:
        raise CedaError(
            f"--mavlink-port {base_port} puts drone {n - 1} on port {base_port + n - 1}, "
            "beyond 65535"
        )
    return [f"udpin://0.0.0.0:{base_port + i}" for i in range(n)]


def check_port(port: int, what: str) -> None:
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise CedaError(f"{what} is {port!r}, not a port in [1, 65535]")


def local_port(url: str) -> tuple[str, str, int] | None:
    """``(protocol, host, port)`` that ``mavsdk_server`` binds for ``url`` (``udpin://``,
    the classic ``udp://``, ``tcpin://``), or None where it binds nothing it names
    (``udpout``, ``tcpout``, ``serial``)."""
    scheme, _, rest = url.partition("://")
    if scheme not in ("udpin", "udp", "tcpin"):
        return None
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        raise CedaError(f"--url {url!r} names no port (e.g. udpin://0.0.0.0:14540)")
    check_port(int(port), f"the port of --url {url!r}")
    return ("tcp" if scheme == "tcpin" else "udp"), host or "0.0.0.0", int(port)


def port_in_use(protocol: str, host: str, port: int) -> bool:
    """Whether binding ``host:port`` fails now. SO_REUSEADDR, as servers set it: a TCP port
    in TIME_WAIT is free, one a server listens on (even with SO_REUSEPORT) is not."""
    kind = socket.SOCK_STREAM if protocol == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, kind) as s:
        if protocol == "tcp":
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


async def _first_error(coros: Iterable[Coroutine[Any, Any, None]]) -> None:
    """Run ``coros`` together; the first to fail cancels the others and its error is
    raised as it is (``asyncio.gather`` would leave the others running, a TaskGroup
    would wrap the error in an ExceptionGroup)."""
    tasks = [asyncio.ensure_future(c) for c in coros]
    try:
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
    finally:
        for t in tasks:
            t.cancel()
    await asyncio.gather(*pending, return_exceptions=True)  # cancelled: let them finish
    for t in tasks:
        if t in done and not t.cancelled() and t.exception() is not None:
            raise t.exception()  # type: ignore[misc]


def import_mavsdk() -> Any:
    """``mavsdk`` 3.x, or a :class:`CedaError` that says how to get it."""
    try:
        with warnings.catch_warnings():
            # 3.17 warns that the gRPC wrapper continues as `mavsdk-grpc`; `mavsdk<4` is
            # the pinned, supported way to keep this API
            warnings.simplefilter("ignore", FutureWarning)
            import mavsdk
            from mavsdk import System  # noqa: F401
    except ImportError as exc:
        raise CedaError(
            f"the mavsdk backend needs MAVSDK-Python 3.x: pip install -e '.[flight]' ({exc})"
        ) from None
    except Exception as exc:  # 4.x raises a migration error on the classic API
        raise CedaError(f"MAVSDK-Python 3.x (mavsdk<4) is required: {exc}") from None
    return mavsdk


class MavsdkBackend(FlightBackend):
    """Fly N autopilots (PX4 or :mod:`ceda.flight.sitl` test vehicles) through MAVSDK."""

    name = "mavsdk"

    def __init__(
        self,
        grid: GridFrame,
        home_cells: Sequence[Sequence[int]],
        urls: Sequence[str] | None = None,
        grpc_base_port: int = DEFAULT_GRPC_PORT,
        grpc_ports: Sequence[int] | None = None,
        sysids: Sequence[int] | None = None,
        check_sysids: bool = True,
        frame: str = "lz",
        speed_factor: float = 1.0,
        telemetry_hz: float = 20.0,
        connect_timeout_s: float = 30.0,
        command_timeout_s: float = 10.0,
        prestream_s: float = 0.5,
    ) -> None:
        n = len(home_cells)
        self.num_vehicles = n
        self.urls = list(urls) if urls else default_urls(n)
        if len(self.urls) != n:
            raise CedaError(
                f"{len(self.urls)} --url given for {n} drones: give one MAVLink address per drone"
            )
        self._check_urls()
        check_port(grpc_base_port, "--grpc-port")
        self.grpc_ports = list(grpc_ports) if grpc_ports else [grpc_base_port + i for i in range(n)]
        for i, port in enumerate(self.grpc_ports):
            check_port(port, f"gRPC port of drone {i}")
        if len(set(self.grpc_ports)) != n:
            raise CedaError(f"gRPC ports {self.grpc_ports} must be distinct, one per drone")
        # PX4 SITL instance i is MAVLink system i + 1 (rcS: MAV_SYS_ID = px4_instance + 1)
        self.sysids = list(sysids) if sysids is not None else [i + 1 for i in range(n)]
        if len(self.sysids) != n or not all(
            isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 255 for v in self.sysids
        ):
            raise CedaError(
                f"system ids {self.sysids} must be {n} integers in [1, 255], one per drone"
            )
        self.check_sysids = bool(check_sysids)
        self.system_ids: list[int | None] = [None] * n  # what each link's vehicle said
        if frame not in FRAMES:
            raise CedaError(f"frame {frame!r} is unknown: choose one of {', '.join(FRAMES)}")
        if not speed_factor > 0:
            raise CedaError(f"speed factor = {speed_factor!r} must be > 0")
        self.grid = grid
        self.home_cells = [tuple(int(v) for v in c) for c in home_cells]
        self.frame_mode = frame
        self.speed_factor = float(speed_factor)
        self.telemetry_hz = telemetry_hz
        self.connect_timeout_s = connect_timeout_s
        self.command_timeout_s = command_timeout_s
        self.prestream_s = prestream_s
        self.frames: list[VehicleFrame] = frames_at_cells(grid, self.home_cells)
        if frame == "shared":
            self.frames = [VehicleFrame(0.0, 0.0) for _ in range(n)]
        self._mavsdk: Any = None
        self._systems: list[Any] = []
        self._servers: list[subprocess.Popen[bytes]] = []
        self._texts: list[deque[tuple[float, str]]] = [deque(maxlen=20) for _ in range(n)]
        self._tasks: list[asyncio.Task[None]] = []
        self._pos: list[tuple[float, ...] | None] = [None] * n  # local n, e, d, vn, ve, vd
        self._pos_time = [float("-inf")] * n
        self._landed = [LandedState.UNDEFINED] * n
        self._armed = [False] * n
        self._mode: list[str] = ["?"] * n
        self._home: list[tuple[float, float] | None] = [None] * n
        self._ground = [0.0] * n
        self._t0 = time.monotonic()
        self._connected = False

    def _check_urls(self) -> None:
        seen: dict[tuple[str, int], str] = {}
        for u in self.urls:
            if "://" not in u:
                raise CedaError(
                    f"--url {u!r} is not a MAVSDK connection URL (e.g. udpin://0.0.0.0:14540)"
                )
            bound = local_port(u)
            if bound is None:
                continue
            key = (bound[0], bound[2])
            if key in seen:
                raise CedaError(
                    f"--url {u!r} listens on the port of {seen[key]!r}: one port per drone"
                )
            seen[key] = u

    def _ports_free(self) -> None:
        """Every port a server will bind is free now (see the module's docstring)."""
        for i, (url, grpc) in enumerate(zip(self.urls, self.grpc_ports, strict=True)):
            bound = local_port(url)
            if bound is not None and port_in_use(*bound):
                raise FlightError(
                    f"drone {i}: {bound[0].upper()} port {bound[2]} of {url} is in use "
                    "(another mavsdk_server, ceda fly or ground station?)"
                )
            if port_in_use("tcp", "0.0.0.0", grpc):
                raise FlightError(
                    f"drone {i}: gRPC port {grpc} is in use (a mavsdk_server left running?): "
                    "free it or choose another --grpc-port"
                )

    # ---------------------------------------------------------------- clock

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speed_factor

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, (t - self.now()) / self.speed_factor))

    # ---------------------------------------------------------------- connection

    async def connect(self) -> None:
        if self._connected:
            return
        self._mavsdk = import_mavsdk()
        System = self._mavsdk.System
        binary = server_binary(self._mavsdk)
        self._ports_free()
        for url, port in zip(self.urls, self.grpc_ports, strict=True):
            self._servers.append(start_server(binary, port, url))
            self._systems.append(System(mavsdk_server_address="127.0.0.1", port=port))
        # all links at once: N sequential discoveries would take N times as long
        await _first_error(self._connect_one(i) for i in range(self.num_vehicles))
        for i, system in enumerate(self._systems):
            self._start_subscriptions(i, system)
        for system in self._systems:
            with contextlib.suppress(Exception):  # PX4 may keep its own rate: not fatal
                await within(
                    system.telemetry.set_rate_position_velocity_ned(self.telemetry_hz),
                    self.command_timeout_s,
                )
        self._connected = True
        if self.frame_mode == "home":
            await self._frames_from_home()

    async def _connect_one(self, i: int) -> None:
        url, system = self.urls[i], self._systems[i]
        try:
            # mavsdk_server starts its gRPC server only once it has discovered a vehicle
            await within(system.connect(system_address=url), self.connect_timeout_s)
            await within(self._until_connected(system), self.connect_timeout_s)
        except TimeoutError:
            code = self._servers[i].poll()
            why = (
                f"its mavsdk_server exited with {code}"
                if code is not None
                else "is PX4 SITL / the test vehicle running and sending there?"
            )
            raise FlightError(
                f"drone {i}: no vehicle on {url} after {self.connect_timeout_s:g} s ({why})"
            ) from None
        if self.check_sysids:
            await self._check_sysid(i)

    async def _check_sysid(self, i: int) -> None:
        """The vehicle on drone ``i``'s link is the expected MAVLink system (its HEARTBEAT's
        source system; PX4 SITL instance ``k`` is system ``k + 1``)."""
        try:
            said = await within(self._heartbeat_sysid(self._systems[i]), self.connect_timeout_s)
        except TimeoutError:
            raise FlightError(f"drone {i}: no HEARTBEAT on {self.urls[i]}") from None
        self.system_ids[i] = said
        if said != self.sysids[i]:
            raise FlightError(
                f"drone {i}: the vehicle on {self.urls[i]} is MAVLink system {said}, expected "
                f"{self.sysids[i]} (PX4 SITL instance k is system k + 1 and sends to 14540 + k: "
                "check --url / --mavlink-port and each instance's -i, or give --sysids)"
            )

    @staticmethod
    async def _heartbeat_sysid(system: Any) -> int:
        stream = system.mavlink_direct.message("HEARTBEAT")
        try:
            async for msg in stream:
                if int(msg.component_id) == 1:  # the autopilot (MAV_COMP_ID_AUTOPILOT1)
                    return int(msg.system_id)
        finally:
            await stream.aclose()  # ends the gRPC stream now, not at garbage collection
        raise TimeoutError

    @staticmethod
    async def _until_connected(system: Any) -> None:
        async for state in system.core.connection_state():
            if state.is_connected:
                return

    def _start_subscriptions(self, i: int, system: Any) -> None:
        tel = system.telemetry
        names = {v.name: LandedState[v.name] for v in LandedState}

        async def position() -> None:
            async for pv in tel.position_velocity_ned():
                p, v = pv.position, pv.velocity
                self._pos[i] = (p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)
                self._pos_time[i] = self.now()

        async def landed() -> None:
            async for ls in tel.landed_state():
                self._landed[i] = names.get(ls.name, LandedState.UNDEFINED)

        async def armed() -> None:
            async for a in tel.armed():
                self._armed[i] = bool(a)

        async def mode() -> None:
            async for m in tel.flight_mode():
                self._mode[i] = m.name

        async def home() -> None:
            async for h in tel.home():
                self._home[i] = (h.latitude_deg, h.longitude_deg)

        async def texts() -> None:
            async for st in tel.status_text():
                self._texts[i].append((time.monotonic(), str(st.text)))

        for coro in (position(), landed(), armed(), mode(), home(), texts()):
            self._tasks.append(asyncio.ensure_future(self._guard(coro)))

    @staticmethod
    async def _guard(coro: Any) -> None:
        # a subscription ends when its link goes away; the telemetry-age failsafe notices
        with contextlib.suppress(Exception, asyncio.CancelledError):
            await coro

    async def _frames_from_home(self) -> None:
        end = time.monotonic() + self.connect_timeout_s
        while any(h is None for h in self._home):
            if time.monotonic() > end:
                missing = [i for i, h in enumerate(self._home) if h is None]
                raise FlightError(f"no home position from drones {missing} (frame 'home')")
            await asyncio.sleep(0.1)
        lat0, lon0 = self._home[0]  # type: ignore[misc]
        base = self.frames[0]
        frames = [base]
        for h in self._home[1:]:
            dn, de = ne_offset_m(lat0, lon0, h[0], h[1])  # type: ignore[index]
            frames.append(VehicleFrame(base.offset_north_m + dn, base.offset_east_m + de))
        self.frames = frames

    async def prepare_episode(self, seed: int) -> None:
        """Every vehicle must be on the ground and disarmed; read its ground level."""
        end = self.now() + 15.0 * self.speed_factor
        while True:
            ready = [
                self._pos[i] is not None
                and self._landed[i] == LandedState.ON_GROUND
                and not self._armed[i]
                for i in range(self.num_vehicles)
            ]
            if all(ready):
                break
            if self.now() > end:
                bad = [i for i, r in enumerate(ready) if not r]
                raise FlightError(f"drones {bad} are not on the ground and disarmed")
            await self.sleep(0.1)
        samples: list[list[float]] = [[] for _ in range(self.num_vehicles)]
        last = list(self._pos_time)
        end = self.now() + 2.0
        while any(len(s) < 5 for s in samples) and self.now() < end:
            for i in range(self.num_vehicles):
                p = self._pos[i]
                if p is not None and self._pos_time[i] != last[i]:
                    samples[i].append(p[2])
                    last[i] = self._pos_time[i]
            await asyncio.sleep(0.01)
        for i, s in enumerate(samples):
            if s:
                self._ground[i] = sorted(s)[len(s) // 2]  # median: robust to one outlier

    # ---------------------------------------------------------------- telemetry

    def telemetry(self, i: int) -> Telemetry | None:
        p = self._pos[i]
        if p is None:
            return None
        n, e = self.frames[i].to_grid(p[0], p[1])
        return Telemetry(
            north=n,
            east=e,
            height=self._ground[i] - p[2],
            vn=p[3],
            ve=p[4],
            vd=p[5],
            time=self._pos_time[i],
            landed=self._landed[i],
            armed=self._armed[i],
            mode=self._mode[i],
        )

    def sample_time(self, i: int) -> float | None:
        return None if self._pos[i] is None else self._pos_time[i]

    def flight_mode(self, i: int) -> str:
        return self._mode[i]

    def status_texts(self, i: int, within_s: float = STATUS_TEXT_S) -> list[str]:
        """What vehicle ``i`` said (STATUSTEXT) in the last ``within_s`` wall seconds."""
        now = time.monotonic()
        return [text for t, text in self._texts[i] if now - t <= within_s]

    async def _reason(self, i: int, exc: BaseException) -> str:
        """A refusal with the vehicle's own explanation (its STATUSTEXT follows the ack)."""
        await asyncio.sleep(0.2)
        said = list(dict.fromkeys(self.status_texts(i)))  # each reason once, in order
        return f"{exc}" + (f"; the vehicle says: {' | '.join(said)}" if said else "")

    # ---------------------------------------------------------------- commands

    async def _call(self, i: int, what: str, coro: Any) -> Any:
        try:
            return await within(coro, self.command_timeout_s)
        except TimeoutError:
            raise FlightError(f"drone {i}: {what} not acknowledged") from None
        except Exception as exc:
            if isinstance(exc, FlightError):
                raise
            raise FlightError(f"drone {i}: {what} failed ({await self._reason(i, exc)})") from exc

    async def arm(self, i: int) -> tuple[bool, str]:
        action_error = self._mavsdk.action.ActionError
        try:
            await within(self._systems[i].action.arm(), self.command_timeout_s)
            return True, "armed"
        except action_error as exc:  # denied until PX4's pre-arm checks pass, and why
            return False, await self._reason(i, exc)
        except TimeoutError:
            return False, "arm not acknowledged"

    async def takeoff(self, i: int, height: float) -> None:
        action = self._systems[i].action
        await self._call(i, "set takeoff altitude", action.set_takeoff_altitude(float(height)))
        await self._call(i, "takeoff", action.takeoff())

    def _ned(self, i: int, north: float, east: float, height: float) -> Any:
        offboard = self._mavsdk.offboard
        ln, le = self.frames[i].to_local(north, east)
        return offboard.PositionNedYaw(ln, le, self._ground[i] - height, 0.0)

    async def start_offboard(self, i: int, north: float, east: float, height: float) -> None:
        off = self._systems[i].offboard
        sp = self._ned(i, north, east, height)
        # PX4 accepts offboard only while setpoints already stream
        steps = max(1, round(self.prestream_s / 0.05))
        for _ in range(steps):
            await self._call(i, "offboard setpoint", off.set_position_ned(sp))
            await self.sleep(0.05)
        try:
            await within(off.start(), self.command_timeout_s)
        except TimeoutError:
            raise FlightError(f"drone {i}: offboard start not acknowledged") from None
        except Exception as exc:
            raise FlightError(f"drone {i}: offboard rejected ({exc})") from exc

    async def set_setpoint(
        self,
        i: int,
        north: float,
        east: float,
        height: float,
        vn: float = 0.0,
        ve: float = 0.0,
        acc: tuple[float, float] | None = None,
    ) -> None:
        off = self._mavsdk.offboard
        pos = self._ned(i, north, east, height)
        vel = off.VelocityNedYaw(float(vn), float(ve), 0.0, 0.0)
        system = self._systems[i].offboard
        if acc is None:
            sent = system.set_position_velocity_ned(pos, vel)
        else:  # MAVSDK 3.x: SET_POSITION_TARGET_LOCAL_NED with all three (PX4 uses them as FF)
            a = off.AccelerationNed(float(acc[0]), float(acc[1]), 0.0)
            sent = system.set_position_velocity_acceleration_ned(pos, vel, a)
        await self._call(i, "offboard setpoint", sent)

    async def hold(self, i: int) -> None:
        await self._call(i, "hold", self._systems[i].action.hold())

    async def land(self, i: int) -> None:
        await self._call(i, "land", self._systems[i].action.land())

    async def disarm(self, i: int) -> None:
        await self._call(i, "disarm", self._systems[i].action.disarm())

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(BaseException):
                await task
        self._tasks.clear()
        self._systems.clear()
        for proc in self._servers:  # only now: every landing command has gone out
            with contextlib.suppress(Exception):
                _stop_server(proc)
        self._servers.clear()
        self._connected = False
