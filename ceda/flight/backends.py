"""Flight backends behind one interface: the coordinator never knows which one it flies.

* :class:`KinematicBackend` (``kinematic``): the built-in multirotor model
  (:mod:`ceda.flight.vehicle`) with wind disturbance inside the world's wind zones and
  telemetry noise, stepped on a simulated clock (an 800-tick episode takes about a second)
  and deterministic per seed.
* :class:`ceda.flight.mavsdk_backend.MavsdkBackend` (``mavsdk``): MAVSDK-Python 3.x, one
  ``System`` per drone, offboard position control of PX4 (or of the MAVLink test vehicle
  of :mod:`ceda.flight.sitl`).

Every position crossing this interface is in the **grid frame** (metres, see
:mod:`ceda.flight.geometry`); heights are metres above each vehicle's own ground reading.
A backend converts to each vehicle's local frame itself.
"""

from __future__ import annotations

import abc
import asyncio
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ceda.errors import CedaError
from ceda.flight.geometry import GridFrame, VehicleFrame, frames_at_cells
from ceda.flight.vehicle import FlightMode, LandedState, MultirotorParams, SimMultirotor

BACKENDS = ("kinematic", "mavsdk")
_MODE_NAMES = {
    FlightMode.POSCTL: "POSCTL",
    FlightMode.OFFBOARD: "OFFBOARD",
    FlightMode.TAKEOFF: "TAKEOFF",
    FlightMode.HOLD: "HOLD",
    FlightMode.LAND: "LAND",
    FlightMode.RTL: "RETURN_TO_LAUNCH",
}


class FlightError(CedaError):
    """A vehicle refused or failed a command; the coordinator lands everything."""


@dataclass(frozen=True)
class Telemetry:
    """The latest sample of one vehicle (grid frame; ``time`` on the backend clock)."""

    north: float
    east: float
    height: float  # metres above the vehicle's ground reading
    vn: float
    ve: float
    vd: float
    time: float  # when the sample was taken
    landed: LandedState
    armed: bool
    mode: str = "UNKNOWN"  # flight mode as MAVSDK names it (OFFBOARD, HOLD, LAND, ...)


class FlightBackend(abc.ABC):
    """N vehicles flown from one coordinator. Methods taking ``i`` address vehicle ``i``.

    Commands return once the autopilot accepted them (they do not wait for the motion);
    the coordinator watches :meth:`telemetry` to see the result. ``now`` and
    ``sleep_until`` run on the backend's clock: simulated for ``kinematic``, wall time
    (times a speed factor) for ``mavsdk``.
    """

    name: ClassVar[str] = "abstract"
    num_vehicles: int

    @abc.abstractmethod
    def now(self) -> float: ...

    @abc.abstractmethod
    async def sleep_until(self, t: float) -> None: ...

    async def sleep(self, dt: float) -> None:
        await self.sleep_until(self.now() + dt)

    async def wait_done(self, fut: asyncio.Future[Any], until: float | None) -> bool:
        """Wait for ``fut`` (work off the event loop) until backend time ``until`` (None:
        until it is done); True once it is done. ``fut`` is never cancelled here."""
        if until is None:
            await asyncio.wait({fut})
            return True
        if not fut.done():
            timer = asyncio.ensure_future(self.sleep_until(until))
            try:
                await asyncio.wait({fut, timer}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                timer.cancel()
        return fut.done()

    def sample_time(self, i: int) -> float | None:
        """When vehicle ``i``'s latest telemetry sample was taken (None: none yet)."""
        tel = self.telemetry(i)
        return None if tel is None else tel.time

    async def connect(self) -> None:  # noqa: B027 (optional hook)
        """Open the links (once, before the first episode)."""

    async def prepare_episode(self, seed: int) -> None:  # noqa: B027 (optional hook)
        """Called before each episode (the kinematic backend re-creates its vehicles)."""

    @abc.abstractmethod
    def telemetry(self, i: int) -> Telemetry | None:
        """The latest sample, or ``None`` before the first one arrived."""

    @abc.abstractmethod
    async def arm(self, i: int) -> tuple[bool, str]:
        """Try to arm; ``(False, why)`` when the vehicle is not ready yet (retry later)."""

    @abc.abstractmethod
    async def takeoff(self, i: int, height: float) -> None: ...

    @abc.abstractmethod
    async def start_offboard(self, i: int, north: float, east: float, height: float) -> None:
        """Stream a setpoint, then switch to offboard; :class:`FlightError` if rejected."""

    @abc.abstractmethod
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
        """Offboard position setpoint with horizontal velocity feed-forward and, where
        ``acc`` is given, horizontal acceleration feed-forward (north, east; m/s²)."""

    @abc.abstractmethod
    async def hold(self, i: int) -> None: ...

    @abc.abstractmethod
    async def land(self, i: int) -> None: ...

    @abc.abstractmethod
    async def disarm(self, i: int) -> None: ...

    def set_wind_cells(self, wind: np.ndarray | None) -> None:  # noqa: B027 (optional hook)
        """Where the world's wind zones are (``bool[H, W]``); only simulated wind uses it."""

    async def close(self) -> None:  # noqa: B027 (optional hook)
        """Release links and helper processes."""


@dataclass(frozen=True)
class WindModel:
    """Disturbance acceleration inside the world's wind cells: a prevailing push of
    ``mean_accel`` in one direction per episode plus Ornstein–Uhlenbeck gusts."""

    mean_accel: float = 1.5  # m/s², a ~6 m/s wind on an X500-sized frame
    gust_std: float = 1.0  # m/s², stationary standard deviation of each axis
    gust_tau_s: float = 2.0  # correlation time of the gusts


class KinematicBackend(FlightBackend):
    """The built-in multirotor model on a simulated clock (deterministic per seed).

    Each episode re-creates the vehicles on the ground at their spawn cells (their landing
    zones by default) with a ground reading drawn in 0.2–0.8 m, like PX4 SITL. Telemetry
    is the true state plus white noise (``pos_noise_m`` horizontally, half of it
    vertically); the controller flies the true state, as an EKF-fed PX4 roughly does.
    """

    name = "kinematic"

    def __init__(
        self,
        grid: GridFrame,
        home_cells: Sequence[Sequence[int]],
        params: MultirotorParams | None = None,
        wind: WindModel | None = None,
        pos_noise_m: float = 0.1,
        spawn_cells: Sequence[Sequence[int]] | None = None,
    ) -> None:
        self.grid = grid
        self.num_vehicles = len(home_cells)
        self.params = params or MultirotorParams()
        self.wind = wind or WindModel()
        self.pos_noise_m = float(pos_noise_m)
        spawn = home_cells if spawn_cells is None else spawn_cells
        if len(spawn) != self.num_vehicles:
            raise CedaError(f"spawn cells {list(spawn)} must name one cell per drone")
        # each vehicle's local origin is where it boots
        self.frames: list[VehicleFrame] = frames_at_cells(grid, spawn)
        self._t = 0.0
        self._vehicles: list[SimMultirotor] = []
        self._wind_cells: np.ndarray | None = None
        self._gust = np.zeros((self.num_vehicles, 2))
        self._wind_dir = np.array([1.0, 0.0])
        self._rng = np.random.default_rng(0)
        self._blackout: dict[int, float] = {}  # vehicle -> time its telemetry stops (tests)
        self._last: dict[int, Telemetry] = {}
        self._streaming: list[bool] = []
        self.prepare_episode_sync(0)

    # ---------------------------------------------------------------- episode

    def prepare_episode_sync(self, seed: int) -> None:
        # a stream of its own, so the flight never perturbs the world's draws
        self._rng = np.random.default_rng(np.random.SeedSequence((int(seed), 0x466C7974)))
        self._t = 0.0
        self._vehicles = [
            SimMultirotor(self.params, ground_down=float(self._rng.uniform(0.2, 0.8)))
            for _ in range(self.num_vehicles)
        ]
        angle = float(self._rng.uniform(0.0, 2.0 * math.pi))
        self._wind_dir = np.array([math.cos(angle), math.sin(angle)])
        self._gust = self._rng.normal(0.0, self.wind.gust_std, (self.num_vehicles, 2))
        self._blackout.clear()
        self._last.clear()
        self._wind_cells = None
        self._streaming = [False] * self.num_vehicles

    async def prepare_episode(self, seed: int) -> None:
        self.prepare_episode_sync(seed)

    @property
    def vehicles(self) -> list[SimMultirotor]:
        return self._vehicles

    def drop_telemetry(self, i: int, at: float) -> None:
        """Fault injection: vehicle ``i`` stops reporting at backend time ``at``."""
        self._blackout[i] = at

    # ---------------------------------------------------------------- clock

    def now(self) -> float:
        return self._t

    async def sleep_until(self, t: float) -> None:
        self.advance_to(t)

    def advance_to(self, t: float) -> None:
        dt_max = self.params.dt
        tau, std = self.wind.gust_tau_s, self.wind.gust_std
        while self._t < t - 1e-12:
            h = min(dt_max, t - self._t)
            # exact discretisation of the OU gusts, valid for any step length
            decay = math.exp(-h / tau) if tau > 0 else 0.0
            noise = self._rng.standard_normal((self.num_vehicles, 2))
            self._gust = self._gust * decay + noise * (std * math.sqrt(1.0 - decay * decay))
            for i, v in enumerate(self._vehicles):
                if self._streaming[i]:
                    # MAVSDK re-sends the last offboard setpoint by itself (20 Hz); so do we
                    v.refresh_offboard_setpoint()
                dist = (0.0, 0.0)
                if self._wind_cells is not None and not v.on_ground and self._in_wind(i, v):
                    g = self._gust[i]
                    m = self.wind.mean_accel
                    dist = (m * self._wind_dir[0] + g[0], m * self._wind_dir[1] + g[1])
                v.step(h, dist)
            self._t += h

    def _in_wind(self, i: int, v: SimMultirotor) -> bool:
        assert self._wind_cells is not None
        n, e = self.frames[i].to_grid(v.n, v.e)
        x = round((e - self.grid.origin_east_m) / self.grid.cell_size_m)
        y = round((n - self.grid.origin_north_m) / self.grid.cell_size_m)
        h, w = self._wind_cells.shape
        return 0 <= x < w and 0 <= y < h and bool(self._wind_cells[y, x])

    def set_wind_cells(self, wind: np.ndarray | None) -> None:
        self._wind_cells = None if wind is None else np.asarray(wind, dtype=bool)

    async def wait_done(self, fut: asyncio.Future[Any], until: float | None) -> bool:
        """The simulated clock stands still while the computer thinks: the work is always
        done in time, so an episode is the same whatever the machine's load."""
        await asyncio.wait({fut})
        return True

    def sample_time(self, i: int) -> float | None:
        # without drawing the telemetry noise (the noise stream stays the flight's own)
        cut = self._blackout.get(i)
        if cut is not None and self._t >= cut:
            last = self._last.get(i)
            return None if last is None else last.time
        return self._t

    # ---------------------------------------------------------------- telemetry

    def telemetry(self, i: int) -> Telemetry | None:
        cut = self._blackout.get(i)
        if cut is not None and self._t >= cut:
            return self._last.get(i)  # stale: the coordinator's failsafe must notice
        v = self._vehicles[i]
        noise = self._rng.standard_normal(3) * self.pos_noise_m
        n, e = self.frames[i].to_grid(v.n + noise[0], v.e + noise[1])
        tel = Telemetry(
            north=n,
            east=e,
            height=v.height - 0.5 * noise[2],
            vn=v.vn,
            ve=v.ve,
            vd=v.vd,
            time=self._t,
            landed=v.landed_state,
            armed=v.armed,
            mode=_MODE_NAMES[v.mode],
        )
        self._last[i] = tel
        return tel

    # ---------------------------------------------------------------- commands

    async def arm(self, i: int) -> tuple[bool, str]:
        return self._vehicles[i].arm()

    async def takeoff(self, i: int, height: float) -> None:
        ok, why = self._vehicles[i].takeoff(height)
        if not ok:
            raise FlightError(f"drone {i}: takeoff refused ({why})")

    async def start_offboard(self, i: int, north: float, east: float, height: float) -> None:
        v = self._vehicles[i]
        await self.set_setpoint(i, north, east, height)
        ok, why = v.start_offboard()
        if not ok:
            raise FlightError(f"drone {i}: offboard rejected ({why})")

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
        v = self._vehicles[i]
        ln, le = self.frames[i].to_local(north, east)
        v.set_offboard_setpoint(
            (ln, le, v.ground_down - height), (vn, ve, 0.0), acc=acc or (0.0, 0.0)
        )
        self._streaming[i] = True

    async def hold(self, i: int) -> None:
        self._streaming[i] = False
        self._vehicles[i].hold()

    async def land(self, i: int) -> None:
        self._streaming[i] = False
        ok, why = self._vehicles[i].land()
        if not ok:
            raise FlightError(f"drone {i}: land refused ({why})")

    async def disarm(self, i: int) -> None:
        ok, why = self._vehicles[i].disarm()
        if not ok:
            raise FlightError(f"drone {i}: disarm refused ({why})")
