"""The flight coordinator: the task-level world and a policy in closed loop with vehicles.

**Who decides what (consistency of world and vehicles).** The B = 1
:class:`~ceda.env.core.VecDroneDeliveryEnv` stays the single source of truth for the
task: its step decides every drone's cell (move failures in wind and low-signal cells,
blocked moves, collisions, landing eligibility), and deliveries, timers, spawning, hazards
and battery are the world's. Each tick the coordinator then commands every vehicle to
the centre of the cell the world put it in; the vehicles only *execute*. Telemetry comes
back every tick and is used for the tracking error (the gap between the vehicle and the
cell the world believes it is in), the physical separation between vehicles, the
failsafes, and optionally (``sync_tolerance_m``) to hold the world's clock until the
vehicles have caught up with it. A world collision therefore means "the task-level model
refused the move", never a physical contact, and the tracking error is the measure of how
well the physical execution matches the model.

**Tick (``tick_hz``, 4 Hz).** Read every vehicle's telemetry (this is also the *end* of
the previous tick: its tracking error is measured now), choose actions from the world's
observation, pass them through the delay queue, step the world with the action due now,
turn each airborne drone's cell into a position setpoint with a velocity feed-forward of
half a cell per tick (so the vehicle starts moving at once instead of lagging its position
P-controller behind a staircase; the full cell per tick overshoots when the policy
alternates between two cells), and send the setpoints. A drone the world has just landed (``LAND``
on its own zone) is commanded to land and, once on the ground, to disarm.

**Phases.** connect (by the backend, once) -> arm (retried until the autopilot is ready)
-> take off -> offboard (setpoints streamed first) -> reposition to the start cells ->
closed loop -> return the drones still in the air to their landing zones and land ->
disarm. When the world's episode ends with drones airborne (the horizon, or a battery
empty), those drones fly back to their own landing zone at stacked heights (drone ``i``
at ``altitude + 2 i`` m, so the return legs cannot meet) and land; a drone whose world
battery is empty lands where it is. None of this counts in the world's metrics.

**Failsafes.** Telemetry older than ``telemetry_timeout_s`` from any vehicle that is
flying: every vehicle is commanded to hold, then after ``hold_before_land_s`` to land (the
world can no longer be kept consistent with that vehicle). A rejected offboard switch, a
refused command or any other exception: every vehicle is commanded to land at once.
Cancellation (Ctrl-C): every vehicle is commanded to land before the cancellation goes
on. Each failsafe is reported in the episode log; the episode is marked ``aborted``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.metrics import episode_record
from ceda.errors import CedaError
from ceda.flight.backends import FlightBackend, FlightError, Telemetry
from ceda.flight.conditions import Condition, DelayQueue
from ceda.flight.geometry import GridFrame
from ceda.flight.vehicle import LandedState
from ceda.policies.base import Policy

# `ceda fly --policy` default: the shipped trained policy (docs/model-card.md)
DEFAULT_POLICY = "ceda"
RETURN_STACK_M = 2.0  # vertical spacing of the return legs (drone i at altitude + 2 i m)


@dataclass(frozen=True)
class FlightConfig:
    """How the coordinator flies (SPEC §8 defaults)."""

    tick_hz: float = 4.0
    altitude_m: float = 5.0  # above each vehicle's own ground reading
    cell_size_m: float = 2.0
    origin_north_m: float = 0.0  # grid-frame position of cell (0, 0)
    origin_east_m: float = 0.0
    # velocity feed-forward, as a fraction of "one cell per tick" (8 m/s at 2 m and 4 Hz);
    # measured on the kinematic model (3 nominal episodes): 0 -> mean tracking error 3.7 m,
    # 1 -> 3.3 m but up to 13 m when the policy dithers between two cells, 0.5 -> 2.4 m
    feedforward_gain: float = 0.5
    # drone i flies the loop at altitude_m + i·altitude_step_m: vehicles in adjacent cells
    # then pass above each other (the separation is measured in 3-D)
    altitude_step_m: float = 0.0
    max_ticks: int | None = None  # None: until the world's episode ends
    sync_tolerance_m: float | None = None  # hold the world until vehicles are this close
    telemetry_timeout_s: float = 1.0
    hold_before_land_s: float = 2.0
    arm_timeout_s: float = 30.0
    takeoff_timeout_s: float = 40.0
    reposition_tolerance_m: float = 0.5
    reposition_timeout_s: float = 120.0
    land_timeout_s: float = 60.0
    return_home: bool = True
    poll_s: float = 0.1  # how often the phases outside the loop look at telemetry

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise CedaError(f"{name} = {v!r} must be a positive number")
            if not math.isfinite(v):
                raise CedaError(f"{name} = {v!r} must be finite")

        for name in (
            "tick_hz",
            "altitude_m",
            "cell_size_m",
            "telemetry_timeout_s",
            "arm_timeout_s",
            "takeoff_timeout_s",
            "reposition_tolerance_m",
            "reposition_timeout_s",
            "land_timeout_s",
            "poll_s",
        ):
            positive(name)
        g = self.feedforward_gain
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not 0 <= g <= 1:
            raise CedaError(f"feedforward_gain = {g!r} must be a number in [0, 1]")
        step = self.altitude_step_m
        if isinstance(step, bool) or not isinstance(step, (int, float)) or not 0 <= step <= 20:
            raise CedaError(f"altitude_step_m = {step!r} must be a number in [0, 20] (m)")
        if self.hold_before_land_s < 0:
            raise CedaError(f"hold_before_land_s = {self.hold_before_land_s!r} must be >= 0")
        if self.max_ticks is not None and (
            isinstance(self.max_ticks, bool)
            or not isinstance(self.max_ticks, int)
            or self.max_ticks < 1
        ):
            raise CedaError(f"max_ticks = {self.max_ticks!r} must be an integer >= 1")
        if self.sync_tolerance_m is not None and not self.sync_tolerance_m > 0:
            raise CedaError(f"sync_tolerance_m = {self.sync_tolerance_m!r} must be > 0")

    @property
    def grid(self) -> GridFrame:
        return GridFrame(self.cell_size_m, self.origin_north_m, self.origin_east_m)

    @property
    def tick_s(self) -> float:
        return 1.0 / self.tick_hz

    def altitude(self, i: int) -> float:
        """Drone ``i``'s flight height during the loop (m above its ground reading)."""
        return self.altitude_m + i * self.altitude_step_m


class TelemetryLost(FlightError):
    def __init__(self, drone: int, age: float) -> None:
        super().__init__(f"telemetry of drone {drone} lost for {age:.2f} s")
        self.drone = drone
        self.age = age


@dataclass
class EpisodeLog:
    """Everything recorded in one flown episode (arrays are per closed-loop tick)."""

    seed: int
    condition: str
    num_drones: int
    intended: list[np.ndarray] = field(default_factory=list)  # [N, 2] grid-frame n, e
    actual: list[np.ndarray] = field(default_factory=list)  # [N, 3] n, e, height
    error: list[np.ndarray] = field(default_factory=list)  # [N] metres, NaN if untracked
    cells: list[np.ndarray] = field(default_factory=list)  # [N, 2] intended cells (x, y)
    # [N] the policy's action (a two-level policy's decision), and the one applied this
    # tick (-1: hover while the delay queue fills)
    chosen: list[np.ndarray] = field(default_factory=list)
    applied: list[np.ndarray] = field(default_factory=list)
    env_step: list[int] = field(default_factory=list)  # world step after the tick
    events: list[dict[str, Any]] = field(default_factory=list)
    record: dict[str, Any] | None = None  # SPEC §5 metrics of the world's episode
    aborted: str | None = None
    failsafes: list[dict[str, Any]] = field(default_factory=list)
    overruns: int = 0  # ticks whose work ran past the tick's end
    wait_ticks: int = 0  # ticks the world was held for the vehicles (sync_tolerance_m)
    min_separation_m: float = math.inf  # closest 3-D approach of two flying vehicles
    # physically on the ground and disarmed at the end (from telemetry; None: no word from
    # it), as opposed to the world's landing (the SPEC §5 record's ``landed_all``)
    vehicles_down: list[bool | None] = field(default_factory=list)
    # the landing command was acknowledged by the vehicle (failsafe or normal landing)
    land_acked: dict[int, bool] = field(default_factory=dict)
    wall_s: float = 0.0
    flight_s: float = 0.0  # backend-clock duration of the whole episode

    @property
    def ticks(self) -> int:
        return len(self.error)

    def error_array(self) -> np.ndarray:
        if not self.error:
            return np.zeros((0, self.num_drones))
        return np.stack(self.error)

    def tracking(self) -> dict[str, float | None]:
        err = self.error_array()
        vals = err[np.isfinite(err)]
        if vals.size == 0:
            return {"tracking_mean_m": None, "tracking_max_m": None, "tracking_rms_m": None}
        return {
            "tracking_mean_m": float(vals.mean()),
            "tracking_max_m": float(vals.max()),
            "tracking_rms_m": float(np.sqrt((vals**2).mean())),
        }

    def summary(self) -> dict[str, Any]:
        """The SPEC §5 record plus the flight metrics of this episode."""
        rec = dict(self.record or {})
        return {
            **rec,
            "delivery_rate": rec.get("utilization"),
            "collisions": (rec.get("obstacle_collisions", 0) or 0)
            + (rec.get("drone_collisions", 0) or 0),
            **self.tracking(),
            "min_separation_m": None
            if not math.isfinite(self.min_separation_m)
            else self.min_separation_m,
            "world_landed_all": rec.get("landed_all"),
            "vehicles_landed": (
                None
                if not self.vehicles_down
                else sum(bool(d) for d in self.vehicles_down) / len(self.vehicles_down)
            ),
            "vehicles_down": list(self.vehicles_down),
            "ticks": self.ticks,
            "overruns": self.overruns,
            "wait_ticks": self.wait_ticks,
            "aborted": self.aborted,
            "failsafes": list(self.failsafes),
            "seed": self.seed,
            "flight_s": self.flight_s,
            "wall_s": self.wall_s,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        n = self.num_drones
        return {
            "intended": np.stack(self.intended) if self.intended else np.zeros((0, n, 2)),
            "actual": np.stack(self.actual) if self.actual else np.zeros((0, n, 3)),
            "error": self.error_array(),
            "cells": np.stack(self.cells) if self.cells else np.zeros((0, n, 2), np.int64),
            "chosen": np.stack(self.chosen) if self.chosen else np.zeros((0, n), np.int64),
            "applied": np.stack(self.applied) if self.applied else np.zeros((0, n), np.int64),
            "env_step": np.asarray(self.env_step, dtype=np.int64),
        }


class Coordinator:
    """Flies episodes of ``policy`` in the world ``env_config`` (with ``condition``)."""

    def __init__(
        self,
        backend: FlightBackend,
        policy: Policy,
        env_config: EnvConfig,
        condition: Condition | None = None,
        config: FlightConfig | None = None,
        on_tick: Callable[[int, EpisodeLog], None] | None = None,
    ) -> None:
        self.backend = backend
        self.policy = policy
        self.condition = condition or Condition("nominal")
        self.env_config = self.condition.apply(env_config)
        self.cfg = config or FlightConfig()
        self.grid = self.cfg.grid
        self.on_tick = on_tick
        n = self.env_config.num_drones
        if backend.num_vehicles != n:
            raise CedaError(
                f"the backend flies {backend.num_vehicles} vehicles but the world has "
                f"env.num_drones = {n}: give one vehicle per drone"
            )
        self.n = n
        self.home = np.asarray(self.env_config.zones, dtype=np.int64)
        self._log: EpisodeLog | None = None
        self._landing: set[int] = set()  # vehicles commanded to land
        self._down: set[int] = set()  # vehicles seen on the ground and disarmed
        self._disarm_sent: set[int] = set()
        self._background: set[asyncio.Future[None]] = set()

    # ------------------------------------------------------------------ helpers

    def _event(self, what: str, **data: Any) -> None:
        assert self._log is not None
        self._log.events.append({"t": round(self.backend.now(), 3), "event": what, **data})

    def _tel(self, i: int) -> Telemetry:
        """Fresh telemetry of vehicle ``i`` or :class:`TelemetryLost`."""
        tel = self.backend.telemetry(i)
        now = self.backend.now()
        if tel is None:
            raise TelemetryLost(i, math.inf)
        age = now - tel.time
        if age > self.cfg.telemetry_timeout_s and (
            tel.landed != LandedState.ON_GROUND or tel.armed
        ):
            raise TelemetryLost(i, age)
        return tel

    async def _wait(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        end = self.backend.now() + timeout_s
        while True:
            if cond():
                return
            if self.backend.now() > end:
                raise FlightError(f"{what}: not done after {timeout_s:g} s")
            await self.backend.sleep(self.cfg.poll_s)

    def _flying(self) -> list[int]:
        return [i for i in range(self.n) if i not in self._landing]

    @property
    def log(self) -> EpisodeLog | None:
        """The episode being flown (or the last one): what an interrupted run has."""
        return self._log

    def _note_down(self, i: int, tel: Telemetry | None) -> bool:
        """Log vehicle ``i``'s physical landing (on the ground and disarmed) once."""
        down = tel is not None and tel.landed == LandedState.ON_GROUND and not tel.armed
        if down and i not in self._down:
            self._down.add(i)
            self._event("vehicle_down", drone=i)
        return down

    # ------------------------------------------------------------------ episode

    async def run_episode(self, seed: int) -> EpisodeLog:
        """Fly one episode with world seed ``seed``; failsafes are reported in the log."""
        log = EpisodeLog(seed, self.condition.name, self.n)
        self._log = log
        self._landing = set()
        self._disarm_sent = set()
        self._down = set()
        wall0 = time.perf_counter()
        env = VecDroneDeliveryEnv(1, self.env_config, seed=[seed], autoreset=False)
        self.policy.reset(env)
        await self.backend.prepare_episode(seed)
        self.backend.set_wind_cells(self._wind_cells(env))  # the world's wind from the start
        t0 = self.backend.now()
        try:
            await self._arm_all()
            await self._takeoff_all()
            await self._reposition(env.state.pos[0].copy())
            await self._closed_loop(env)
            await self._finish(env)
        except TelemetryLost as exc:
            self._abort(f"failsafe: {exc}", "telemetry_lost", drone=exc.drone, age_s=exc.age)
            await self._hold_then_land()
        except (asyncio.CancelledError, KeyboardInterrupt):
            self._abort("interrupted", "interrupted")
            await self._land_all()
            raise
        except Exception as exc:
            kind = "offboard_rejected" if "offboard" in str(exc) else "error"
            self._abort(f"failsafe: {type(exc).__name__}: {exc}", kind)
            await self._land_all()
        finally:
            if log.record is None:
                # the world's episode did not end: score it as it stands (roster rule)
                log.record = episode_record(self.env_config, env.state, 0)
            log.vehicles_down = [self._down_now(i) for i in range(self.n)]
            log.wall_s = time.perf_counter() - wall0
            log.flight_s = self.backend.now() - t0
        return log

    def _down_now(self, i: int) -> bool | None:
        """Vehicle ``i`` on the ground and disarmed, by its latest fresh telemetry."""
        tel = self.backend.telemetry(i)
        if tel is None or self.backend.now() - tel.time > self.cfg.telemetry_timeout_s:
            return True if i in self._down else None  # silent since: its last word stands
        return self._note_down(i, tel)

    def _abort(self, reason: str, kind: str, **data: Any) -> None:
        assert self._log is not None
        if self._log.aborted is None:
            self._log.aborted = reason
        fs = {"kind": kind, "t": round(self.backend.now(), 3), "ticks": self._log.ticks, **data}
        fs = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in fs.items()
        }
        self._log.failsafes.append(fs)
        self._event("failsafe", **fs)

    # ------------------------------------------------------------------ phases

    async def _arm_all(self) -> None:
        self._event("arm")

        async def arm(i: int) -> None:
            await self._hold_before_arming(i)
            end = self.backend.now() + self.cfg.arm_timeout_s
            why = ""
            while self.backend.now() <= end:
                ok, why = await self.backend.arm(i)
                if ok:
                    return
                await self.backend.sleep(0.5)  # PX4 refuses until its pre-arm checks pass
            raise FlightError(f"drone {i}: arming refused for {self.cfg.arm_timeout_s:g} s ({why})")

        for i in range(self.n):
            await self._wait(lambda i=i: self.backend.telemetry(i) is not None, 10.0, "telemetry")
        await asyncio.gather(*(arm(i) for i in range(self.n)))

    async def _hold_before_arming(self, i: int) -> None:
        """PX4 returns to its last user-selected mode after a disarm, OFFBOARD after an
        offboard flight, and refuses to arm there without a setpoint stream: Hold first."""
        tel = self.backend.telemetry(i)
        if tel is None or tel.mode == "HOLD":
            return
        self._event("hold_before_arming", drone=i, mode=tel.mode)
        await self.backend.hold(i)
        with contextlib.suppress(FlightError):  # if it never says HOLD, arming says why
            await self._wait(lambda: self._tel(i).mode == "HOLD", 5.0, "hold mode")

    async def _takeoff_all(self) -> None:
        alt = self.cfg.altitude_m
        self._event("takeoff", altitude_m=alt)
        await asyncio.gather(*(self.backend.takeoff(i, alt) for i in range(self.n)))

        def up() -> bool:
            return all(self._tel(i).height >= alt - 0.3 for i in range(self.n))

        await self._wait(up, self.cfg.takeoff_timeout_s, "takeoff")

    async def _reposition(self, start_cells: np.ndarray) -> None:
        self._event("offboard")
        # hover where each vehicle is, stream, then switch (PX4 needs the stream first)
        for i in range(self.n):
            tel = self._tel(i)
            await self.backend.start_offboard(i, tel.north, tel.east, tel.height)
        # the mode is reported with the next heartbeat; from then on leaving it is a failsafe
        await self._wait(
            lambda: all(self._tel(i).mode == "OFFBOARD" for i in range(self.n)),
            5.0,
            "offboard mode confirmed",
        )
        target = self.grid.cell_to_ne(start_cells)
        self._event("reposition", cells=start_cells.tolist())
        for i in range(self.n):
            await self.backend.set_setpoint(
                i, float(target[i, 0]), float(target[i, 1]), self.cfg.altitude(i)
            )

        def there() -> bool:
            for i in range(self.n):
                tel = self._tel(i)
                off = math.hypot(tel.north - target[i, 0], tel.east - target[i, 1])
                high = abs(tel.height - self.cfg.altitude(i)) > 0.5
                if off > self.cfg.reposition_tolerance_m or high:
                    return False
            return True

        await self._wait(there, self.cfg.reposition_timeout_s, "reposition to the start cells")

    async def _closed_loop(self, env: VecDroneDeliveryEnv) -> None:
        log = self._log
        assert log is not None
        # a two-level policy (CEDA on target choices) delays its decision, and its path
        # follower turns the decision into a move when it is applied, from where the drone
        # is then (an onboard follower); any other policy's moves are delayed as they are
        two_level = hasattr(self.policy, "decide") and hasattr(self.policy, "execute")
        decide = self.policy.decide if two_level else self.policy.act
        execute = self.policy.execute if two_level else (lambda a, env: a)
        cfg, grid, b = self.cfg, self.grid, self.backend
        dt = cfg.tick_s
        queue = DelayQueue(self.condition.delay)
        cells = env.state.pos[0].copy()
        intended = grid.cell_to_ne(cells)
        tracked = ~env.state.landed[0].copy()
        obs = env.observations
        done = False
        cap = cfg.max_ticks
        if cap is None:  # generous: the horizon, the delay fill and waits for the vehicles
            waits = 3 if cfg.sync_tolerance_m is not None else 1
            cap = (1 + waits) * self.env_config.horizon + self.condition.delay + 100
        self._event("loop", delay=self.condition.delay)
        b.set_wind_cells(self._wind_cells(env))
        t0 = b.now()
        tick = 0
        while True:
            # ---- end of the previous tick: where the vehicles are
            tels = [self._tel(i) for i in range(self.n)]
            for i in self._flying():
                if tels[i].mode != "OFFBOARD":  # the autopilot took over (its own failsafe)
                    raise FlightError(f"drone {i} left offboard mode (now {tels[i].mode})")
            actual = np.array([[t.north, t.east, t.height] for t in tels])
            if tick > 0:
                err = np.hypot(actual[:, 0] - intended[:, 0], actual[:, 1] - intended[:, 1])
                log.error.append(np.where(tracked, err, np.nan))
                log.actual.append(actual)
                self._separation(actual, tracked)
                if self.on_tick is not None:
                    self.on_tick(tick, log)
            self._disarm_landed(tels)
            if done or tick >= cap:
                break
            # ---- decide
            hold_world = False
            if cfg.sync_tolerance_m is not None and tick > 0:
                lag = np.where(tracked, log.error[-1], 0.0)
                hold_world = bool((lag > cfg.sync_tolerance_m).any())
            chosen = np.full(self.n, -1, np.int64)
            applied_row = np.full(self.n, -1, np.int64)
            if hold_world:
                log.wait_ticks += 1
            else:
                action = np.asarray(decide(obs, env), dtype=np.int64).reshape(1, self.n)
                chosen = action[0].copy()
                due = queue.push(action)
                if due is not None:
                    landed_before = env.state.landed[0].copy()
                    res = env.step(execute(due, env))
                    obs = res.obs
                    applied_row = due[0].copy()
                    if res.info["episode_done"][0]:
                        done = True
                        log.record = res.info["metrics"][0]
                    for i in np.flatnonzero(env.state.landed[0] & ~landed_before):
                        await self._land(int(i), reason="world landed it")
                    tracked = ~env.state.landed[0]
                    if env.state.t[0] % self.env_config.hazard_refresh == 0:
                        b.set_wind_cells(self._wind_cells(env))
            # ---- command
            new_cells = env.state.pos[0].copy()
            target = grid.cell_to_ne(new_cells)
            vel = grid.step_velocity(cells, new_cells, dt) * cfg.feedforward_gain
            for i in self._flying():
                await b.set_setpoint(
                    i,
                    float(target[i, 0]),
                    float(target[i, 1]),
                    cfg.altitude(i),
                    float(vel[i, 0]),
                    float(vel[i, 1]),
                )
            cells, intended = new_cells, target
            log.intended.append(target)
            log.cells.append(new_cells)
            log.chosen.append(chosen)
            log.applied.append(applied_row)
            log.env_step.append(int(env.state.t[0]))
            tick += 1
            deadline = t0 + tick * dt
            if b.now() > deadline:
                log.overruns += 1
            await b.sleep_until(deadline)
        self._event("loop_end", ticks=tick, env_steps=int(env.state.t[0]), done=done)

    def _wind_cells(self, env: VecDroneDeliveryEnv) -> np.ndarray:
        p = self.env_config.view_radius
        h, w = self.env_config.height, self.env_config.width
        return env.state.wind[0, p : p + h, p : p + w].copy()

    def _separation(self, actual: np.ndarray, tracked: np.ndarray) -> None:
        assert self._log is not None
        idx = np.flatnonzero(tracked)
        for a in range(len(idx)):
            for c in range(a + 1, len(idx)):
                d = float(np.linalg.norm(actual[idx[a]] - actual[idx[c]]))
                self._log.min_separation_m = min(self._log.min_separation_m, d)

    async def _land(self, i: int, reason: str) -> None:
        if i in self._landing:
            return
        self._landing.add(i)
        self._event("land", drone=i, reason=reason)
        await self.backend.land(i)
        assert self._log is not None
        self._log.land_acked[i] = True  # the backend returns once the vehicle accepted it

    def _disarm_landed(self, tels: list[Telemetry]) -> None:
        """Vehicles that landed and are still armed are disarmed (PX4 may beat us to it)."""
        for i in list(self._landing):
            if i in self._disarm_sent:
                continue
            tel = tels[i]
            if self._note_down(i, tel):
                self._disarm_sent.add(i)
                continue
            if tel.landed == LandedState.ON_GROUND:
                self._disarm_sent.add(i)
                if tel.armed:
                    self._event("disarm", drone=i)
                    # in the background: the tick must not wait for the acknowledgement
                    task = asyncio.ensure_future(self._quiet(self.backend.disarm(i)))
                    self._background.add(task)
                    task.add_done_callback(self._background.discard)

    @staticmethod
    async def _quiet(coro: Any) -> None:
        # best effort: the autopilot may already have disarmed itself (PX4 COM_DISARM_LAND)
        with contextlib.suppress(Exception):
            await coro

    async def _finish(self, env: VecDroneDeliveryEnv) -> None:
        """Bring every vehicle still flying down: home first unless its battery is empty."""
        alt = self.cfg.altitude_m
        home = self.grid.cell_to_ne(self.home)
        battery = env.state.battery[0]
        flying = self._flying()
        going_home = [i for i in flying if self.cfg.return_home and battery[i] > 0]
        for i in flying:
            if i not in going_home:
                await self._land(i, reason="world battery empty" if battery[i] <= 0 else "end")
        if going_home:
            self._event("return_home", drones=going_home)
            for i in going_home:
                h = max(alt + RETURN_STACK_M * i, self.cfg.altitude(i))
                await self.backend.set_setpoint(i, float(home[i, 0]), float(home[i, 1]), h)

            def home_reached() -> bool:
                # close and nearly still: PX4's land mode holds where it was switched on
                tol = self.cfg.reposition_tolerance_m
                for i in going_home:
                    tel = self._tel(i)
                    if math.hypot(tel.north - home[i, 0], tel.east - home[i, 1]) > tol:
                        return False
                    if math.hypot(tel.vn, tel.ve) > 0.5:
                        return False
                return True

            await self._wait(home_reached, self.cfg.reposition_timeout_s, "return home")
            for i in going_home:
                await self._land(i, reason="returned home")
        await self._wait_down(list(range(self.n)))

    async def _wait_down(self, vehicles: list[int], strict: bool = True) -> None:
        def down() -> bool:
            tels = [self._tel(i) for i in range(self.n)]
            self._disarm_landed(tels)
            return all(
                tels[i].landed == LandedState.ON_GROUND and not tels[i].armed for i in vehicles
            )

        try:
            await self._wait(down, self.cfg.land_timeout_s, "landing")
        except FlightError:
            if strict:
                raise
        self._event("down", drones=vehicles)

    async def _wait_disarmed(self, vehicles: list[int]) -> None:
        """Bounded wait until the telemetry shows ``vehicles`` disarmed (logging each)."""
        end = self.backend.now() + 5.0
        while self.backend.now() < end:
            if all(self._note_down(i, self.backend.telemetry(i)) for i in vehicles):
                return
            await self.backend.sleep(self.cfg.poll_s)

    # ------------------------------------------------------------------ failsafes

    async def _best_effort(self, what: str, i: int, coro: Any) -> bool:
        try:
            await asyncio.wait_for(coro, timeout=5.0)
            return True
        except Exception as exc:
            self._event("command_failed", command=what, drone=i, error=f"{exc!r}")
            return False

    async def _land_all(self) -> None:
        """Failsafe: every vehicle is commanded to land now."""
        assert self._log is not None
        for i in range(self.n):
            self._landing.add(i)
            if i in self._down:  # already on the ground and disarmed
                continue
            ok = await self._best_effort("land", i, self.backend.land(i))
            self._log.land_acked[i] = ok
            self._event("failsafe_land", drone=i, sent=ok)
        await self._settle_down()

    async def _hold_then_land(self) -> None:
        """Failsafe on lost telemetry: hold everything, then land everything."""
        for i in range(self.n):
            ok = await self._best_effort("hold", i, self.backend.hold(i))
            self._event("failsafe_hold", drone=i, sent=ok)
        try:
            await self.backend.sleep(self.cfg.hold_before_land_s)
        except Exception as exc:
            self._event("command_failed", command="sleep", error=f"{exc!r}")
        await self._land_all()

    async def _settle_down(self) -> None:
        """Wait (bounded) for the vehicles that still report to reach the ground; disarm."""
        end = self.backend.now() + self.cfg.land_timeout_s
        try:
            while self.backend.now() < end:
                reporting = []
                for i in range(self.n):
                    tel = self.backend.telemetry(i)
                    age = math.inf if tel is None else self.backend.now() - tel.time
                    if tel is not None and age <= self.cfg.telemetry_timeout_s:
                        reporting.append((i, tel))
                if all(t.landed == LandedState.ON_GROUND for _, t in reporting):
                    for i, t in reporting:
                        if t.armed:
                            await self._best_effort("disarm", i, self.backend.disarm(i))
                    await self._wait_disarmed([i for i, _ in reporting])
                    break
                await self.backend.sleep(self.cfg.poll_s)
        except Exception as exc:
            self._event("command_failed", command="wait_landed", error=f"{exc!r}")
