"""The flight coordinator: the task-level world and a policy in closed loop with vehicles.

**Who decides what (consistency of world and vehicles).** The B = 1
:class:`~ceda.env.core.VecDroneDeliveryEnv` stays the single source of truth for the
task: its step decides every drone's cell (move failures in wind and low-signal cells,
blocked moves, collisions, landing eligibility), and deliveries, timers, spawning, hazards
and battery are the world's. The coordinator decides only *when* the world takes its next
step (``pacing``), never what a step does, and leads the vehicles towards the cells the
world puts them in; the vehicles only *execute*. Telemetry comes back every tick and is
used for the tracking error (the gap between the vehicle and the cell the world believes
it is in), the physical separation between vehicles, the failsafes and the pacing. A
world collision therefore means "the task-level model refused the move", never a
physical contact, and the tracking error is the measure of how well the physical
execution matches the model.

**Tick (``tick_hz``, 4 Hz).** Read every vehicle's telemetry (this is also the *end* of
the previous tick: its tracking error is measured now); if the world's next moves are not
known yet, ask the policy through the delay queue (:class:`~ceda.flight.pilot.Pilot`);
let the pacing decide whether the world takes them now — ``paced`` (default): when that
leaves the worst vehicle no further from its cell, ``hold``: unless a vehicle lags its
cell by more than ``sync_tolerance_m``, ``fixed``: always — and if it does, step it,
command the drones it has just landed (``LAND`` on their own zone) to land, and ask the
policy for the next step's moves at once; then stream the setpoints until the tick's end
(``path``: position, velocity and acceleration along a smooth curve through the cells
flown and ahead, at a pace shared by all vehicles, :mod:`ceda.flight.reference`;
``cell``: the cell's centre with a velocity feed-forward, once). docs/flight.md, "Pacing".

**Lookahead (``lookahead_steps``, 8).** The world is stepped, and the policy asked, that
many steps before the vehicles fly them: each step taken is kept as a frame, and the pacing
decides when the vehicles *execute* the next frame (with 0, the world steps then). The
vehicles are led along the frames' exact cells; the tracking error, the landings, the wind
and any abort's record belong to the executed step. Nothing the vehicles do changes a
world step, so the record is the unflown episode's; with events from outside the
simulation the lookahead is a reaction delay of as many steps (docs/flight.md).

**Phases.** connect (by the backend, once) -> arm (retried until the autopilot is ready)
-> take off -> offboard (setpoints streamed first) -> reposition to the start cells ->
closed loop (the fixed world's clock starts, by default, as the vehicles pass their start
cells at its pace after a run-up: :meth:`Coordinator._flying_start`) -> return the drones
still in the air to their landing zones and land -> disarm. When the world's episode ends
with drones airborne (the horizon, or a battery empty), those drones fly back to their own
landing zone at stacked heights (drone ``i`` at ``altitude + 2 i`` m, so the return legs
cannot meet) and land; a drone whose world battery is empty lands where it is. None of
this counts in the world's metrics.

**Off the event loop.** The policy's decisions, the world's steps and the path
prediction run in one worker thread (:mod:`ceda.flight.world`), in order; a tick waits
for them at most ``compute_share`` of its length and otherwise goes on without them (an
overrun). Tick 0's decision is made before arming (the warm-up), and telemetry is awaited
fresh after long waits before a failsafe judges its age (docs/flight.md, "The control
loop never waits").

**Failsafes.** Telemetry older than ``telemetry_timeout_s`` from any vehicle that is
flying: every vehicle is commanded to hold, then after ``hold_before_land_s`` to land (the
world can no longer be kept consistent with that vehicle). A rejected offboard switch, a
refused command, a decision not made after ``decision_timeout_s`` or any other
exception: every vehicle is commanded to land at once.
Cancellation (Ctrl-C): every vehicle is commanded to land before the cancellation goes
on. Each failsafe is reported in the episode log; the episode is marked ``aborted``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.metrics import episode_record
from ceda.env.types import WorldState
from ceda.errors import CedaError
from ceda.flight.backends import FlightBackend, FlightError, Telemetry
from ceda.flight.conditions import Condition
from ceda.flight.geometry import GridFrame, run_up_lengths
from ceda.flight.pilot import Pilot
from ceda.flight.reference import GaussianPath, PaceLimits, Pacer, RunUpProfile
from ceda.flight.timeouts import within
from ceda.flight.vehicle import LandedState, MultirotorParams
from ceda.flight.world import Frame, Worker, WorldJob, WorldSide, WorldUpdate
from ceda.policies.base import Policy

# `ceda fly --policy` default: the shipped trained policy (docs/model-card.md)
DEFAULT_POLICY = "ceda"
PACINGS = ("paced", "hold", "fixed")
FIXED_STARTS = ("flying", "standing")
SETPOINTS = ("path", "cell")
RETURN_STACK_M = 2.0  # vertical spacing of the return legs (drone i at altitude + 2 i m)
# altitude layers (docs/flight.md, "Fleets beyond two"): the spacing beyond two drones
# unless one is given, and the least one: PX4 SIH hovers within 0.23 m of its height
# setpoint (px4-sitl/README.md), so layers nearer than twice that overlap
AUTO_LAYER_M = 1.0
MIN_LAYER_M = 0.5
MAX_LAYER_M = 20.0
REPOSITION_STILL_M_S = 0.3  # the closed loop starts with the vehicles this still
REPOSITION_SETTLE_S = 15.0  # ... if they get this still within this long after the legs
TOP_UP_PER_TICK = 2  # the lookahead fills at up to 2 world steps per tick (1 net at 4 Hz)
START_STEPS = 20  # "after the start": once the vehicles have executed this many world steps
REPOSITION_SPEED_M_S = 4.0  # the streamed legs to the start cells
REPOSITION_ACCEL_M_S2 = 2.0
RUN_UP_CLEARANCE_M = 2.0  # a flying start's run-up keeps one cell from every other drone's
# the fixed world's standing start: tick 0 once every vehicle is this near its start cell
# and this still, or after START_SETTLE_S at the latest (PX4 hovers 0.2-0.3 m RMS off)
START_TOLERANCE_M = 0.3
START_STILL_M_S = 0.15
START_SETTLE_S = 5.0


@dataclass(frozen=True)
class FlightConfig:
    """How the coordinator flies (SPEC §8 defaults)."""

    tick_hz: float = 4.0
    altitude_m: float = 5.0  # above each vehicle's own ground reading
    cell_size_m: float = 2.0
    origin_north_m: float = 0.0  # grid-frame position of cell (0, 0)
    origin_east_m: float = 0.0
    # when the world steps (docs/flight.md, "Pacing"): "paced" (default) at the pace the
    # vehicles can follow along their paths; "hold" steps every tick unless a vehicle lags
    # its cell by more than sync_tolerance_m (the earlier default); "fixed" every tick
    pacing: str = "paced"
    # "fixed" with "path" setpoints: the world's clock starts as every vehicle passes its
    # start cell at the world's pace ("flying": each first backs off and runs up along its
    # first move, docs/flight.md, "The flying start"), or with the vehicles at rest there
    # ("standing", the earlier start)
    fixed_start: str = "flying"
    # "hold": the lag that holds the world
    sync_tolerance_m: float = 2.0
    # "paced": the world steps when that leaves the worst vehicle no further from its cell,
    # or, once the reference is past the midpoint, no more than this much further
    step_margin_m: float = 1.0
    # "paced": the shared progress slows down while a vehicle is more than lag_full_steps
    # behind it (world steps along its path), and waits from lag_stop_steps
    lag_full_steps: float = 0.8
    lag_stop_steps: float = 2.0
    # what the vehicles are sent: "path" streams position, velocity and acceleration along
    # a smooth curve through the cells flown and the cells ahead (stream_hz); "cell" sends
    # the cell's centre once per tick with feedforward_gain x one cell per tick of velocity
    setpoints: str = "path"
    feedforward_gain: float = 0.5  # "cell" setpoints only
    # the Gaussian kernel of the path curve (world steps); None: 1.3 "paced" (corners the
    # pace takes faster), 2.0 "fixed" / "hold" (the world's 8 m/s corners need the room)
    smoothing_steps: float | None = None
    accel_budget: float = 0.9  # share of the vehicle's thrust acceleration the pace may plan
    max_speed_m_s: float = 7.0  # of the reference (the calibrated vehicle tops out at 9.8)
    # "paced": the vehicles' speed when the world takes a step after which the policy will
    # likely decide anew (a delivery, the hazards moving): a new path they did not know
    # cannot then throw them far off it (0: no caution)
    caution_speed_m_s: float = 4.0
    jerk_m_s3: float = 16.0  # how fast the reference's acceleration may build up
    # how far (cells) the path curve reaches towards a one-step blip (a step off a cell and
    # straight back; 0: as the kernel smooths it, ~0.3 cells); None: 0.45 "paced" (chosen
    # on validation seeds: docs/flight.md, "How the design was chosen"), 0 "fixed" / "hold"
    blip_reach_cells: float | None = None
    lead_s: float = 0.3  # the acceleration feed-forward leads by the attitude response
    # PX4's velocity loop subtracts MPC_XY_VEL_D_ACC (0.2) x the measured acceleration: the
    # inertial feed-forward is scaled by 1 + 0.2 so the vehicle gets the acceleration planned
    accel_ff_gain: float = 1.2
    stream_hz: float = 20.0  # "path" setpoints per second (MAVSDK's own re-send rate)
    horizon_steps: int = 10  # cells ahead the reference and the pace look at
    # the world runs this many steps ahead of the step the vehicles execute (docs/flight.md,
    # "Lookahead"): the vehicles are led along the world's exact next cells; the price is a
    # reaction delay of as many steps to events from outside the simulated world. 8: chosen
    # on validation seeds (max tracking 4.7 m at 4 -> 3.3 m at 8, held 19-21 %)
    lookahead_steps: int = 8
    # the vehicles' dynamics the pace plans with: the calibrated PX4 SIH quad (docs/flight.md)
    vehicle_accel_m_s2: float = MultirotorParams().max_accel_xy
    vehicle_drag_per_s: float = MultirotorParams().drag_per_s
    # altitude layers: drone i flies the loop at altitude_m + i·altitude_step_m, so vehicles
    # in adjacent cells pass above each other (the separation is measured in 3-D); 0: one
    # shared altitude; None: 0 for up to two drones (the paper's setting, the result
    # tables), AUTO_LAYER_M beyond. Else in [MIN_LAYER_M, MAX_LAYER_M]
    altitude_step_m: float | None = None
    # no layer and no return leg above this (m above each vehicle's ground reading)
    max_altitude_m: float = 50.0
    max_ticks: int | None = None  # None: until the world's episode ends
    # the world's work in a tick (decisions, paths: off the event loop, docs/flight.md,
    # "The control loop never waits") may take this share of the tick; the tick then goes
    # on without it (an overrun) and the work is used once it is done
    compute_share: float = 0.5
    # a decision still not made after this long (backend seconds) is a failsafe: land all
    decision_timeout_s: float = 10.0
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
            "max_altitude_m",
            "cell_size_m",
            "sync_tolerance_m",
            "accel_budget",
            "max_speed_m_s",
            "stream_hz",
            "jerk_m_s3",
            "vehicle_accel_m_s2",
            "telemetry_timeout_s",
            "decision_timeout_s",
            "arm_timeout_s",
            "takeoff_timeout_s",
            "reposition_tolerance_m",
            "reposition_timeout_s",
            "land_timeout_s",
            "poll_s",
        ):
            positive(name)
        for name, allowed in (
            ("pacing", PACINGS),
            ("setpoints", SETPOINTS),
            ("fixed_start", FIXED_STARTS),
        ):
            if getattr(self, name) not in allowed:
                raise CedaError(
                    f"{name} = {getattr(self, name)!r} is unknown: choose one of "
                    + ", ".join(allowed)
                )
        if self.pacing == "paced" and self.setpoints != "path":
            raise CedaError("pacing = 'paced' leads the vehicles along paths: setpoints = 'path'")
        for name, lo, hi in (
            ("feedforward_gain", 0.0, 1.0),
            ("lead_s", 0.0, 2.0),
            ("accel_ff_gain", 0.0, 3.0),
            ("step_margin_m", 0.0, 10.0),
            ("lag_full_steps", 0.0, 5.0),
            ("caution_speed_m_s", 0.0, 20.0),
            ("vehicle_drag_per_s", 0.0, 10.0),
            ("blip_reach_cells", 0.0, 0.5),
            ("compute_share", 0.0, 1.0),
        ):
            v = getattr(self, name)
            if v is None and name == "blip_reach_cells":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise CedaError(f"{name} = {v!r} must be a number in [{lo:g}, {hi:g}]")
        self._check_layers()
        if not self.lag_full_steps < self.lag_stop_steps:
            raise CedaError(
                f"lag_stop_steps = {self.lag_stop_steps!r} must exceed lag_full_steps = "
                f"{self.lag_full_steps!r}"
            )
        if self.accel_budget > 1:
            raise CedaError(f"accel_budget = {self.accel_budget!r} must be in (0, 1]")
        sm = self.smoothing_steps
        if sm is not None and (
            isinstance(sm, bool) or not isinstance(sm, (int, float)) or not 1 <= sm <= 5
        ):
            raise CedaError(f"smoothing_steps = {sm!r} must be a number in [1, 5] (world steps)")
        if self.hold_before_land_s < 0:
            raise CedaError(f"hold_before_land_s = {self.hold_before_land_s!r} must be >= 0")
        for name, least, optional in (("max_ticks", 1, True), ("horizon_steps", 2, False)):
            v = getattr(self, name)
            if v is None and optional:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise CedaError(f"{name} = {v!r} must be an integer >= {least}")
        la = self.lookahead_steps
        if isinstance(la, bool) or not isinstance(la, int) or not 0 <= la <= 50:
            raise CedaError(f"lookahead_steps = {la!r} must be an integer in [0, 50] (world steps)")

    def _check_layers(self) -> None:
        if not self.max_altitude_m > self.altitude_m:
            raise CedaError(
                f"max_altitude_m = {self.max_altitude_m!r} must exceed altitude_m = "
                f"{self.altitude_m!r}"
            )
        step = self.altitude_step_m
        if step is None:
            return
        number = not isinstance(step, bool) and isinstance(step, (int, float))
        if not number or not (step == 0 or MIN_LAYER_M <= step <= MAX_LAYER_M):
            raise CedaError(
                f"altitude_step_m = {step!r} must be 0 (one shared altitude) or a number in "
                f"[{MIN_LAYER_M:g}, {MAX_LAYER_M:g}] m: nearer layers overlap in a hovering "
                "vehicle's height error"
            )

    def check_fleet(self, n: int) -> None:
        """The layers and the return legs of ``n`` drones stay under ``max_altitude_m``."""
        top = max(self.return_altitude(n - 1, n), self.altitude(n - 1, n))
        if top > self.max_altitude_m + 1e-9:
            raise CedaError(
                f"altitude_step_m = {self.layer_spacing(n):g} puts drone {n - 1} of {n} at "
                f"{top:g} m (altitude_m {self.altitude_m:g}, return legs {RETURN_STACK_M:g} m "
                f"apart), above max_altitude_m = {self.max_altitude_m:g}: lower the altitude "
                "or the layer spacing"
            )

    @property
    def grid(self) -> GridFrame:
        return GridFrame(self.cell_size_m, self.origin_north_m, self.origin_east_m)

    @property
    def smoothing(self) -> float:
        """The path curve's kernel (world steps), ``smoothing_steps`` or its default."""
        if self.smoothing_steps is not None:
            return float(self.smoothing_steps)
        return 1.3 if self.pacing == "paced" else 2.0

    @property
    def blip_reach(self) -> float:
        """How far the path curve reaches towards a one-step blip (cells)."""
        if self.blip_reach_cells is not None:
            return float(self.blip_reach_cells)
        return 0.45 if self.pacing == "paced" else 0.0

    @property
    def tick_s(self) -> float:
        return 1.0 / self.tick_hz

    def layer_spacing(self, n: int) -> float:
        """The altitude layers' spacing for a fleet of ``n`` (``altitude_step_m`` or its
        default)."""
        if self.altitude_step_m is not None:
            return float(self.altitude_step_m)
        return AUTO_LAYER_M if n > 2 else 0.0

    def altitude(self, i: int, n: int = 2) -> float:
        """Drone ``i`` of ``n``'s flight height during the loop (m above its ground reading)."""
        return self.altitude_m + i * self.layer_spacing(n)

    def return_altitude(self, i: int, n: int = 2) -> float:
        """Drone ``i``'s return leg: stacked RETURN_STACK_M apart, never below its layer; the
        order of the layers is kept, so no vehicle crosses another's height on the way."""
        return max(self.altitude_m + RETURN_STACK_M * i, self.altitude(i, n))


class TelemetryLost(FlightError):
    def __init__(self, drone: int, age: float) -> None:
        super().__init__(f"telemetry of drone {drone} lost for {age:.2f} s")
        self.drone = drone
        self.age = age


class PolicyStalled(FlightError):
    """The policy's decision (run off the event loop) has not come for too long."""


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
    # [N] the policy's action (a two-level policy's decision) made for the world step the
    # vehicles execute this tick (or, while the delay queue fills, made this tick), and the
    # one that step applied (-1: no step executed: held, or hover while the queue fills)
    chosen: list[np.ndarray] = field(default_factory=list)
    applied: list[np.ndarray] = field(default_factory=list)
    env_step: list[int] = field(default_factory=list)  # world step executed after the tick
    ahead_steps: list[int] = field(default_factory=list)  # world steps taken beyond it
    # "path" setpoints: where each vehicle is led at the tick's end ([N, 2] n, e), and the
    # progress there relative to the world's step (s - K, in world steps)
    reference: list[np.ndarray] = field(default_factory=list)
    progress: list[float] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    record: dict[str, Any] | None = None  # SPEC §5 metrics of the world's episode
    aborted: str | None = None
    failsafes: list[dict[str, Any]] = field(default_factory=list)
    # ticks whose work did not fit in the tick, and why: "late" (the tick ended after its
    # deadline), "policy" (the world's work, off the event loop, was not done by its share
    # of the tick, and the tick went on without it)
    overruns: int = 0
    overrun_why: dict[str, int] = field(default_factory=dict)
    wait_ticks: int = 0  # ticks the world was held for the vehicles (pacing)
    # why ("pace": the vehicles are being led there but are not past half way yet; "lag":
    # their reference is, but a vehicle lags it; "hold" pacing: always "lag")
    held_why: dict[str, int] = field(default_factory=dict)
    min_separation_m: float = math.inf  # closest 3-D approach of two flying vehicles
    # physically on the ground and disarmed at the end (from telemetry; None: no word from
    # it), as opposed to the world's landing (the SPEC §5 record's ``landed_all``)
    vehicles_down: list[bool | None] = field(default_factory=list)
    # the landing command was acknowledged by the vehicle (failsafe or normal landing)
    land_acked: dict[int, bool] = field(default_factory=dict)
    # the fixed world's flying start, per drone: full, shortened or standing (empty: none)
    start: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    flight_s: float = 0.0  # backend-clock duration of the whole episode

    @property
    def ticks(self) -> int:
        return len(self.error)

    @property
    def status(self) -> str:
        """completed, aborted (a failsafe) or interrupted (Ctrl-C)."""
        if self.aborted is None:
            return "completed"
        return "interrupted" if self.aborted == "interrupted" else "aborted"

    def error_array(self) -> np.ndarray:
        if not self.error:
            return np.zeros((0, self.num_drones))
        return np.stack(self.error)

    def tracking(self) -> dict[str, float | None]:
        err = self.error_array()
        vals = err[np.isfinite(err)]
        if vals.size == 0:
            return {
                "tracking_mean_m": None,
                "tracking_max_m": None,
                "tracking_rms_m": None,
                "tracking_max_after_start_m": None,
            }
        # the start (a fixed world sets off at 8 m/s from rest) apart: after step 20
        late = err[np.asarray(self.env_step[: len(err)]) >= START_STEPS]
        late = late[np.isfinite(late)]
        return {
            "tracking_mean_m": float(vals.mean()),
            "tracking_max_m": float(vals.max()),
            "tracking_rms_m": float(np.sqrt((vals**2).mean())),
            "tracking_max_after_start_m": float(late.max()) if late.size else None,
        }

    def summary(self) -> dict[str, Any]:
        """The SPEC §5 record plus the flight metrics of this episode."""
        rec = dict(self.record or {})
        return {
            **rec,
            "status": self.status,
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
            "overrun_why": dict(self.overrun_why),
            "wait_ticks": self.wait_ticks,
            "held": self.wait_ticks / self.ticks if self.ticks else None,
            "held_why": dict(self.held_why),
            "start": list(self.start) or None,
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
            "reference": np.stack(self.reference) if self.reference else np.zeros((0, n, 2)),
            "progress": np.asarray(self.progress, dtype=np.float64),
            "ahead_steps": np.asarray(self.ahead_steps, dtype=np.int64),
        }


@dataclass
class _Loop:
    """The closed loop's state between ticks."""

    env: VecDroneDeliveryEnv  # the worker's while a job runs: read only between jobs
    pacer: Pacer | None
    cells: np.ndarray = field(init=False)  # [N, 2] the world's cells now
    prev_cells: np.ndarray = field(init=False)  # before the last world step
    intended: np.ndarray = field(init=False)  # [N, 2] their centres (north, east)
    tracked: np.ndarray = field(init=False)  # [N] airborne in the world
    done: bool = False
    ready: bool = False  # the world's next step can be executed at this tick
    why: str = "lag"  # why the world is held at this tick
    pace_cap: float | None = None  # the shared pace's cap this tick (a vehicle lags)
    caution: list[int] = field(default_factory=list)  # world steps the policy may re-decide
    frames: deque[Frame] = field(default_factory=deque)  # taken, not executed yet
    front_done: bool = False  # the world's episode has ended (maybe not executed yet)
    executed: int = 0  # world steps the vehicles have executed
    top_up_left: int = 0  # world steps the lookahead may still take in this tick
    # what the last world job said (:class:`~ceda.flight.world.WorldUpdate`)
    pilot_ready: bool = False  # the pilot's pending moves exist
    chosen: np.ndarray = field(init=False)  # [N] its latest decision
    next_cells: np.ndarray = field(init=False)  # [N, 2] where its pending moves lead
    pred: np.ndarray | None = None  # [N, H, 2] the cells beyond the world's last step
    pred_steps: list[int] = field(default_factory=list)  # re-decisions beyond it
    behind: bool = False  # the world's work was not done by its share of this tick

    def __post_init__(self) -> None:
        s = self.env.state
        self.cells = s.pos[0].copy()
        self.prev_cells = self.cells
        self.tracked = ~s.landed[0].copy()
        self.chosen = np.full(len(self.cells), -1, np.int64)
        self.next_cells = self.cells

    def apply(self, update: WorldUpdate) -> None:
        """A finished world job: its frames join the lookahead; the pilot's news."""
        self.frames.extend(update.frames)
        self.pilot_ready, self.chosen = update.ready, update.chosen
        self.next_cells, self.front_done = update.next_cells, update.front_done
        self.pred, self.pred_steps = update.pred, update.pred_steps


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
        stop: Callable[[], bool] | None = None,
    ) -> None:
        """``stop``: polled every tick; once it says so the episode ends as a Ctrl-C does
        (every vehicle lands), even where a library swallowed the task's cancellation."""
        self.stop = stop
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
        self.cfg.check_fleet(n)
        self.n = n
        self.home = np.asarray(self.env_config.zones, dtype=np.int64)
        self._log: EpisodeLog | None = None
        self._landing: set[int] = set()  # vehicles commanded to land
        self._down: set[int] = set()  # vehicles seen on the ground and disarmed
        self._disarm_sent: set[int] = set()
        self._background: set[asyncio.Future[None]] = set()
        self._executed: WorldState | None = None  # the world at the executed step
        self._side: WorldSide | None = None  # the world and the pilot (the worker's)
        self._worker: Worker | None = None  # runs the world's jobs off the event loop
        self._warm: WorldUpdate | None = None  # the warm-up: tick 0's decision, made early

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
        self._executed = env.state.take(np.array([0]))
        cfg = self.cfg
        pilot = Pilot(self.policy, self.n, self.condition.delay, cfg.horizon_steps)
        predict = cfg.setpoints == "path"
        self._side = WorldSide(
            env, pilot, self._wind_cells, predict=predict, caution=cfg.caution_speed_m_s > 0
        )
        self._worker = Worker()
        await self.backend.prepare_episode(seed)
        self.backend.set_wind_cells(self._wind_cells(env))  # the world's wind from the start
        t0 = self.backend.now()
        try:
            await self._warm_up()
            await self._arm_all()
            await self._takeoff_all()
            await self._reposition(env.state.pos[0].copy())
            await self._closed_loop(env)
            await self._finish()
        except TelemetryLost as exc:
            self._abort(f"failsafe: {exc}", "telemetry_lost", drone=exc.drone, age_s=exc.age)
            await self._hold_then_land()
        except (asyncio.CancelledError, KeyboardInterrupt):
            self._abort("interrupted", "interrupted")
            await self._land_all()
            raise
        except Exception as exc:
            kind = (
                "policy_stalled"
                if isinstance(exc, PolicyStalled)
                else "offboard_rejected"
                if "offboard" in str(exc)
                else "error"
            )
            self._abort(f"failsafe: {type(exc).__name__}: {exc}", kind)
            await self._land_all()
        finally:
            # a decision still running finishes before the policy serves another episode
            await self._worker.drain(cfg.decision_timeout_s)
            self._worker.close()
            if log.record is None:
                # the executed episode did not end: score the world at the step the vehicles
                # executed last, not the lookahead's (roster rule)
                assert self._executed is not None
                log.record = episode_record(self.env_config, self._executed, 0)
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

    # ------------------------------------------------------------------ the world's work

    async def _warm_up(self) -> None:
        """The policy's episode reset and its first decision (tick 0's), off the event loop
        and before arming: the first call of a process (loading a network, the first
        distance fields) never runs on the clock, and the vehicles are still on the ground.
        Deciding early is deciding on the same observation: the world has not moved."""
        assert self._worker is not None and self._side is not None
        self._event("warm_up")
        start = time.perf_counter()
        fut = self._worker.submit(
            self._side, WorldJob(reset=True, prepare=True), self.backend.now()
        )
        await self.backend.wait_done(fut, None)
        self._warm = self._worker.take()
        self._event("warm_up_done", wall_s=round(time.perf_counter() - start, 3))
        await self._await_fresh(self.backend.now())

    async def _work(self, loop: _Loop, job: WorldJob, until: float | None) -> WorldUpdate | None:
        """Hand ``job`` to the worker and wait for it until backend time ``until`` (None: until
        it is done); its update is applied to ``loop`` and returned, or None while it runs
        on (:meth:`_collect` takes it at a later tick)."""
        assert self._worker is not None and self._side is not None
        self._worker.submit(self._side, job, self.backend.now())
        return await self._collect(loop, until)

    async def _collect(self, loop: _Loop, until: float | None) -> WorldUpdate | None:
        """The running world job's update once it is done (waiting until ``until``)."""
        w = self._worker
        assert w is not None
        if w.job is None:
            return None
        if not await self.backend.wait_done(w.job, until):
            waited = self.backend.now() - w.since
            if waited > self.cfg.decision_timeout_s:
                raise PolicyStalled(f"the policy has not decided for {waited:.1f} s")
            loop.behind = True
            return None
        update = w.take()
        assert update is not None
        loop.apply(update)
        return update

    def _room(self, loop: _Loop) -> int:
        """World steps the lookahead may still take in this tick."""
        return max(0, min(loop.top_up_left, self.cfg.lookahead_steps - len(loop.frames)))

    async def _top_up(
        self, loop: _Loop, until: float | None, prepare: bool = False, force: bool = False
    ) -> WorldUpdate | None:
        """Step the world towards ``lookahead_steps`` ahead of the vehicles, at most
        ``top_up_left`` steps (the policy's calls take time; a burst of them would delay
        the vehicles' next setpoint), after a decision if ``prepare``, after one step
        whatever the lookahead holds if ``force``. None: not done by ``until``."""
        job = WorldJob(prepare=prepare, force=force, room=self._room(loop))
        update = await self._work(loop, job, until)
        if update is not None:
            loop.top_up_left -= len(update.frames) - int(force)
        return update

    async def _await_fresh(self, since: float) -> None:
        """Wait (at most ``telemetry_timeout_s``) for telemetry taken after ``since`` from
        every vehicle: after a long wait or computation the subscriptions get their turn
        before a failsafe judges the samples' age (issue 28: a 2.2 s decision on the event
        loop read as lost telemetry)."""
        b = self.backend
        end = b.now() + self.cfg.telemetry_timeout_s
        while b.now() < end:
            times = [b.sample_time(i) for i in range(self.n)]
            if all(t is not None and t >= since for t in times):
                return
            await b.sleep(0.02)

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
        # each climbs on to its layer on the way to its start cell
        layers = [self.cfg.altitude(i, self.n) for i in range(self.n)]
        self._event("takeoff", altitude_m=alt, layers_m=layers)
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
        await self._fly_legs(target)
        await self._settle_at(target, "reposition to the start cells", "reposition_not_still")

    async def _settle_at(self, target: np.ndarray, what: str, not_still: str) -> None:
        """Wait until every vehicle is within the tolerance of ``target`` at its altitude
        and nearly still (the ``not_still`` event names the ones that kept wobbling)."""
        # stillness is wanted, not required: after REPOSITION_SETTLE_S a vehicle hovering
        # in a slow wobble (seen with 8 vehicles in adjacent cells) no longer holds the start
        settle_end = self.backend.now() + REPOSITION_SETTLE_S
        wobbling: list[float] = []

        def there() -> bool:
            for i in range(self.n):
                tel = self._tel(i)
                off = math.hypot(tel.north - target[i, 0], tel.east - target[i, 1])
                high = abs(tel.height - self.cfg.altitude(i, self.n)) > 0.5
                # and nearly still: a vehicle still coasting on from the reposition leg
                # sets off on the world's first moves the wrong way
                speed = math.hypot(tel.vn, tel.ve)
                moving = speed > REPOSITION_STILL_M_S
                if moving and self.backend.now() >= settle_end:
                    wobbling.append(round(speed, 2))
                    moving = False
                if off > self.cfg.reposition_tolerance_m or high or moving:
                    wobbling.clear()
                    return False
            return True

        await self._wait(there, self.cfg.reposition_timeout_s, what)
        if wobbling:
            self._event(not_still, speeds_m_s=wobbling)

    async def _stand_on(self, target: np.ndarray) -> None:
        """The fixed world's standing start: wait (at most ``START_SETTLE_S``) until every
        vehicle is on its start cell (``target``, ``[N, 2]``) and still. The world's first
        steps come at 8 m/s, so where a vehicle is at tick 0 is most of its first errors: a
        vehicle accepted by the reposition's 0.5 m while coasting back would start ahead
        of its cell (issue 28: backends then disagreed by 0.4 m on the start's error)."""
        b, end = self.backend, self.backend.now() + START_SETTLE_S
        while True:
            tels = [self._tel(i) for i in range(self.n)]
            off = [
                math.hypot(t.north - target[i, 0], t.east - target[i, 1])
                for i, t in enumerate(tels)
            ]
            speed = [math.hypot(t.vn, t.ve) for t in tels]
            if max(off) <= START_TOLERANCE_M and max(speed) <= START_STILL_M_S:
                return
            if b.now() >= end:
                self._event(
                    "start_not_settled",
                    off_m=[round(x, 2) for x in off],
                    speeds_m_s=[round(x, 2) for x in speed],
                )
                return
            await b.sleep(self.cfg.poll_s)

    async def _fly_legs(self, target: np.ndarray) -> None:
        """Stream every vehicle a straight leg to ``target`` (``[N, 2]`` north, east) with a
        trapezoidal speed and its velocity and acceleration feed-forward (the drag's
        included), then hold the target. A single far position setpoint saturates PX4's
        velocity loop for the whole leg, and its integrator keeps a bias of it after the
        vehicle has stopped: a vehicle that came from the south-west then sets off
        southward half a second late (at a fixed 4 Hz, 1–2 m more behind after the
        start). Fed forward along the leg, the loop has nothing to integrate."""
        cfg, b = self.cfg, self.backend
        vmax, acc, drag = REPOSITION_SPEED_M_S, REPOSITION_ACCEL_M_S2, cfg.vehicle_drag_per_s
        legs = []
        for i in range(self.n):
            tel = self._tel(i)
            p0 = np.array([tel.north, tel.east])
            d = target[i] - p0
            dist = float(np.hypot(*d))
            legs.append((p0, d / dist if dist > 1e-9 else np.zeros(2), dist))
        # the trapezoid (a triangle on a short leg): accelerate, cruise, brake
        t_acc = [min(vmax / acc, math.sqrt(dist / acc)) for _, _, dist in legs]
        dur = [
            2 * ta + max(0.0, dist - acc * ta * ta) / vmax
            for ta, (_, _, dist) in zip(t_acc, legs, strict=True)
        ]
        t0, step = b.now(), 1.0 / cfg.stream_hz
        k = 0
        while True:
            t = k * step
            for i, ((p0, u, dist), ta, total) in enumerate(zip(legs, t_acc, dur, strict=True)):
                self._tel(i)  # a vehicle that goes silent on the way is a failsafe
                v_top = acc * ta
                if t >= total:
                    x, v, a = dist, 0.0, 0.0
                elif t < ta:
                    x, v, a = 0.5 * acc * t * t, acc * t, acc
                elif t > total - ta:
                    r = total - t
                    x, v, a = dist - 0.5 * acc * r * r, acc * r, -acc
                else:
                    x, v, a = 0.5 * acc * ta * ta + v_top * (t - ta), v_top, 0.0
                pos = p0 + u * x
                ff = u * (a + drag * v)
                await b.set_setpoint(
                    i,
                    float(pos[0]),
                    float(pos[1]),
                    cfg.altitude(i, self.n),
                    float(u[0] * v),
                    float(u[1] * v),
                    (float(ff[0]), float(ff[1])),
                )
            if t >= max(dur, default=0.0):
                return
            k += 1
            await b.sleep_until(t0 + k * step)

    async def _closed_loop(self, env: VecDroneDeliveryEnv) -> None:
        """Tick by tick: where the vehicles are, whether the world steps (``pacing``), and
        the setpoints until the tick's end (``setpoints``). The world's work runs off the
        event loop (:mod:`ceda.flight.world`) and may take ``compute_share`` of a tick; a
        tick never waits longer for it (an overrun, docs/flight.md)."""
        log = self._log
        assert log is not None and self._worker is not None
        cfg, b = self.cfg, self.backend
        loop = _Loop(env, self._make_pacer(env))
        loop.intended = self.grid.cell_to_ne(loop.cells)
        warm, self._warm = self._warm, None
        if warm is not None:
            loop.apply(warm)
        cap = cfg.max_ticks
        if cap is None:  # generous: the horizon, the delay fill and waits for the vehicles
            waits = 1 if cfg.pacing == "fixed" else 3
            cap = (1 + waits) * self.env_config.horizon + self.condition.delay + 100
        self._event("loop", delay=self.condition.delay, pacing=cfg.pacing)
        b.set_wind_cells(self._wind_cells(env))
        flying_start = (
            cfg.pacing == "fixed" and cfg.fixed_start == "flying" and loop.pacer is not None
        )
        if cfg.pacing == "fixed" and not flying_start:
            await self._stand_on(loop.intended)
        # tick 0 where the vehicles are: after the warm-up, on fresh telemetry
        await self._await_fresh(b.now())
        t0 = b.now()
        tick = 0
        late = False
        while True:
            if self.stop is not None and self.stop():
                # the cancellation of a Ctrl-C can be lost inside a library (grpc.aio's
                # call task catches CancelledError); the flag is not
                raise asyncio.CancelledError("interrupted")
            if late:  # the loop was held up: the subscriptions get their turn first
                await self._await_fresh(b.now())
            # ---- end of the previous tick: where the vehicles are
            tels = [self._tel(i) for i in range(self.n)]
            for i in self._flying():
                if tels[i].mode != "OFFBOARD":  # the autopilot took over (its own failsafe)
                    raise FlightError(f"drone {i} left offboard mode (now {tels[i].mode})")
            if tick > 0:
                self._record_tick_end(tels, loop)
            self._disarm_landed(tels)
            if loop.done or tick >= cap:
                break
            # ---- the world: its next moves (and the lookahead's steps), then whether the
            # vehicles execute the next step now
            until = t0 + (tick + cfg.compute_share) * cfg.tick_s
            filling = await self._world_tick(loop, tick, warm, until)
            loop.ready = bool(loop.frames) or (loop.pilot_ready and not self._worker.busy)
            loop.why = "lag"
            go = loop.ready and self._may_step(loop, tels)
            if go and flying_start:
                # the world's clock starts as the vehicles pass their start cells
                flying_start = False
                await self._flying_start(loop)
                t0 = b.now() - tick * cfg.tick_s
                until = t0 + (tick + cfg.compute_share) * cfg.tick_s
            chosen = loop.chosen.copy() if filling else np.full(self.n, -1, np.int64)
            applied = np.full(self.n, -1, np.int64)
            frame = await self._execute_step(loop, until) if go else None
            if frame is not None:
                chosen, applied = frame.chosen, frame.applied
            elif loop.ready or self._worker.busy:
                # held for the vehicles (pace, lag), or waiting for the policy's next step
                why = loop.why if loop.ready and not go else "policy"
                log.wait_ticks += 1
                log.held_why[why] = log.held_why.get(why, 0) + 1
            # ---- the vehicles, until the tick's end
            loop.pace_cap = self._pace_cap(loop, tels)
            deadline = t0 + (tick + 1) * cfg.tick_s
            await self._command(loop, stepped=frame is not None, tick_start=t0 + tick * cfg.tick_s)
            log.intended.append(loop.intended)
            log.cells.append(loop.cells.copy())
            log.chosen.append(chosen)
            log.applied.append(applied)
            log.env_step.append(loop.executed)
            log.ahead_steps.append(len(loop.frames))
            if loop.pacer is not None:
                log.reference.append(loop.pacer.positions(loop.pacer.s))
                log.progress.append(loop.pacer.s - loop.pacer.k)
            tick += 1
            late = b.now() > deadline
            if late and b.now() > deadline + cfg.tick_s:
                # more than a tick late: the clock moves on rather than making up the missed
                # ticks back to back (the world would run ahead of its vehicles)
                t0 = b.now() - tick * cfg.tick_s
            self._count_overrun(late, loop.behind)
            await b.sleep_until(deadline)
        self._event(
            "loop_end", ticks=tick, env_steps=loop.executed, ahead=len(loop.frames), done=loop.done
        )

    async def _world_tick(
        self, loop: _Loop, tick: int, warm: WorldUpdate | None, until: float
    ) -> bool:
        """The world's work at the start of a tick: a job still running from an earlier
        tick, else the next step's decision where none exists (the first tick, and while
        the delay queue fills). True: that decision went into the delay queue."""
        loop.top_up_left, loop.behind = TOP_UP_PER_TICK, False
        assert self._worker is not None
        if self._worker.busy:
            if await self._collect(loop, until) is not None:
                self._lead(loop)
            return False
        first = tick == 0 and warm is not None  # the warm-up made tick 0's decision
        if (loop.pilot_ready and not first) or loop.front_done:
            return False
        update = await self._top_up(loop, until, prepare=not first)
        if update is None:
            return False
        self._lead(loop)
        return warm.filling if first else update.filling  # type: ignore[union-attr]

    def _count_overrun(self, late: bool, behind: bool) -> None:
        log = self._log
        assert log is not None
        for why, hit in (("late", late), ("policy", behind)):
            if hit:
                log.overrun_why[why] = log.overrun_why.get(why, 0) + 1
        log.overruns += int(late or behind)

    def _make_pacer(self, env: VecDroneDeliveryEnv) -> Pacer | None:
        cfg = self.cfg
        if cfg.setpoints != "path":
            return None
        limits = PaceLimits(
            accel=cfg.accel_budget * cfg.vehicle_accel_m_s2,
            drag=cfg.vehicle_drag_per_s,
            max_pace=cfg.tick_hz,
            max_speed=cfg.max_speed_m_s,
            jerk=cfg.jerk_m_s3,
            caution_speed=cfg.caution_speed_m_s,
        )
        path = GaussianPath(cfg.smoothing)
        pacer = Pacer(
            path,
            limits,
            lead_s=cfg.lead_s,
            accel_gain=cfg.accel_ff_gain,
            accel_ff_max=cfg.accel_ff_gain * cfg.vehicle_accel_m_s2,
            blip_reach=cfg.blip_reach,
        )
        pacer.reset(self.grid.cell_to_ne(env.state.pos[0]))
        return pacer

    def _lead(self, loop: _Loop) -> None:
        """The cells ahead of every drone, for the reference along its path: the world's
        own next cells where it has taken those steps (the lookahead), then the cells the
        pilot predicts beyond them (none past the end of the world's episode)."""
        if loop.pacer is None:
            return
        h, known = self.cfg.horizon_steps, [f.cells for f in loop.frames]
        parts = [np.stack(known, axis=1).astype(np.float64)] if known else []
        predict = len(known) < h and not loop.front_done
        if predict:
            assert loop.pred is not None  # every world job predicts while the episode runs
            parts.append(loop.pred)
        elif not known:
            parts.append(loop.cells[:, None, :].astype(np.float64))
        ahead = np.concatenate(parts, axis=1)[:, : max(h, len(known))]
        loop.pacer.set_ahead(self.grid.cell_to_ne(ahead))
        first = loop.pacer.k == 0 and len(loop.pacer.history) == 1
        if self.cfg.pacing == "fixed" and first and (loop.ready or loop.frames):
            loop.pacer.run_up(loop.pacer.ahead[:, 0])
        loop.caution = []
        if self.cfg.caution_speed_m_s > 0 and predict:
            # where the policy may decide anew beyond what the world has already decided
            steps = loop.pred_steps
            loop.caution = [loop.pacer.k + len(known) + j for j in steps]

    def _record_tick_end(self, tels: list[Telemetry], loop: _Loop) -> None:
        """The tracking error and the separation of the tick that has just ended."""
        log = self._log
        assert log is not None
        actual = np.array([[t.north, t.east, t.height] for t in tels])
        err = np.hypot(actual[:, 0] - loop.intended[:, 0], actual[:, 1] - loop.intended[:, 1])
        log.error.append(np.where(loop.tracked, err, np.nan))
        log.actual.append(actual)
        self._separation(actual, loop.tracked)
        if self.on_tick is not None:
            self.on_tick(log.ticks, log)

    def _may_step(self, loop: _Loop, tels: list[Telemetry]) -> bool:
        """Does the world take its pending step at this tick (``pacing``)?"""
        cfg, log = self.cfg, self._log
        assert log is not None
        if cfg.pacing == "fixed":
            return True
        if cfg.pacing == "hold":
            if not log.error:
                return True
            lag = np.where(loop.tracked, log.error[-1], 0.0)
            return not bool((lag > cfg.sync_tolerance_m).any())
        # "paced": the step that leaves the worst vehicle nearer the world's cell, judged
        # where the vehicles will be at the tick's end (the error is measured there)
        dt = cfg.tick_s
        pacer = loop.pacer
        assert pacer is not None
        if pacer.s < pacer.k - 0.5:
            # the reference is behind the world's step already (the shared pace waited for
            # a vehicle in a gust): another step would take every other drone's cell
            # further from where its vehicle is led
            loop.why = "lag"
            return False
        here = loop.intended
        nxt = loop.frames[0].cells if loop.frames else loop.next_cells
        there = self.grid.cell_to_ne(nxt)
        e_step = e_hold = 0.0
        for i in np.flatnonzero(loop.tracked):
            t = tels[i]
            n, e = t.north + t.vn * dt, t.east + t.ve * dt
            e_step = max(e_step, math.hypot(n - there[i, 0], e - there[i, 1]))
            e_hold = max(e_hold, math.hypot(n - here[i, 0], e - here[i, 1]))
        if e_step <= e_hold:
            return True
        # the reference is past the midpoint: step unless that leaves a vehicle much
        # further behind (no two vehicles can then hold the world for each other)
        s_end = pacer.plan(loop.tracked, caution=loop.caution).at(dt)[0]
        if s_end < pacer.k + 0.5:
            loop.why = "pace"  # neither the vehicles nor their reference are there yet
            return False
        if e_step > e_hold + cfg.step_margin_m:
            # the reference is, but a vehicle lags it; unless the reference stands at the
            # next step and no vehicle lags it: a one-step blip (a held cell's step off and
            # back) is smoothed away by the curve, and the vehicles would never get nearer
            pos = np.array([[t.north, t.east] for t in tels])
            at_stop = s_end >= pacer.k + 1.0 - 1e-6
            lag = float(pacer.lags(pos, loop.tracked).max(initial=0.0))
            if not (at_stop and lag <= cfg.lag_full_steps):
                loop.why = "lag"
                return False
        return True

    def _pace_cap(self, loop: _Loop, tels: list[Telemetry]) -> float | None:
        """The shared progress waits for the vehicle furthest behind it: full pace while
        every vehicle is within ``lag_full`` world steps of it, none from ``lag_stop``."""
        cfg, pacer = self.cfg, loop.pacer
        if pacer is None or cfg.pacing != "paced":
            return None
        pos = np.array([[t.north, t.east] for t in tels])
        lag = float(pacer.lags(pos, loop.tracked).max(initial=0.0))
        lo, hi = cfg.lag_full_steps, cfg.lag_stop_steps
        if lag <= lo:
            return None
        return cfg.tick_hz * max(0.0, (hi - lag) / (hi - lo))

    async def _execute_step(self, loop: _Loop, until: float) -> Frame | None:
        """The vehicles execute the world's next step (taken now when there is none ahead):
        its landings, its wind, the reference's next control point. None: that step is
        not taken by ``until`` (the policy is late; the job runs on)."""
        log, w = self._log, self._worker
        assert log is not None and w is not None
        if not loop.frames:  # no lookahead, or it ran dry: the world steps now
            update = await self._top_up(loop, until, force=True)
            if update is None:
                return None
        frame = loop.frames.popleft()
        if not w.busy and not loop.front_done and self._room(loop) > 0:
            await self._top_up(loop, until)  # if late, its frames come at a later tick
        loop.executed = frame.t
        self._executed = frame.state
        if frame.done:
            loop.done = True
            log.record = frame.record
        for i in np.flatnonzero(frame.landed & loop.tracked):
            await self._land(int(i), reason="world landed it")
        loop.tracked = ~frame.landed
        loop.prev_cells, loop.cells = loop.cells, frame.cells
        loop.intended = self.grid.cell_to_ne(loop.cells)
        if frame.wind is not None:
            self.backend.set_wind_cells(frame.wind)
        if loop.pacer is not None:
            loop.pacer.commit(loop.intended, loop.pacer.ahead[:, 1:])
        if not loop.done:
            self._lead(loop)
        return frame

    async def _command(self, loop: _Loop, stepped: bool, tick_start: float) -> None:
        """Setpoints for every flying vehicle until the tick's end."""
        cfg, b, dt = self.cfg, self.backend, self.cfg.tick_s
        flying = self._flying()
        pacer = loop.pacer
        if pacer is None:  # the cell's centre, with velocity feed-forward, once per tick
            vel = self.grid.step_velocity(loop.prev_cells, loop.cells, dt) * cfg.feedforward_gain
            loop.prev_cells = loop.cells
            for i in flying:
                n, e = loop.intended[i]
                await b.set_setpoint(
                    i, float(n), float(e), cfg.altitude(i, self.n), *vel[i].tolist()
                )
            return
        if cfg.pacing == "paced":
            # the reference leads at most to the world's next cell (half way while the
            # world cannot step yet: the delay queue fills)
            # the world follows its vehicles; where it is behind the reference (a vehicle
            # lags), the reference leads at most to the next cell, and only half way while
            # the world cannot step (the delay queue fills)
            can_step = (loop.ready or stepped) and not loop.done
            stop = None if pacer.s <= pacer.k + 0.5 else pacer.k + 1.0
            pacer.plan(
                loop.tracked,
                stop_at=stop if can_step else pacer.k + 0.5,
                max_pace=loop.pace_cap,
                caution=loop.caution,
            )
        else:  # the reference moves one cell in a tick the world steps, else stands still
            pacer.ramp(float(pacer.k), dt)
        steps = max(1, round(cfg.stream_hz * dt))
        for k in range(steps):
            await self._send(pacer.setpoints(k * dt / steps), flying)
            if k + 1 < steps:
                await b.sleep_until(tick_start + (k + 1) * dt / steps)
        pacer.advance(dt)

    async def _send(
        self, setpoints: tuple[np.ndarray, np.ndarray, np.ndarray], flying: list[int]
    ) -> None:
        """One path setpoint (position, velocity, acceleration ``[N, 2]``) to every vehicle
        in ``flying``, all at once: over MAVSDK each call waits for its gRPC answer."""
        cfg, b = self.cfg, self.backend
        pos, vel, acc = setpoints
        await asyncio.gather(
            *(
                b.set_setpoint(
                    i,
                    float(pos[i, 0]),
                    float(pos[i, 1]),
                    cfg.altitude(i, self.n),
                    float(vel[i, 0]),
                    float(vel[i, 1]),
                    (float(acc[i, 0]), float(acc[i, 1])),
                )
                for i in flying
            )
        )

    async def _flying_start(self, loop: _Loop) -> None:
        """The fixed world's clock starts as every vehicle passes its start cell at the
        world's pace: each backs off opposite to its first move (as far as it needs to reach
        one cell per tick, over free cells, clear of the other drones' run-ups, else as far
        as it may, else it stands), then all accelerate along their curves' run-up together
        (:class:`~ceda.flight.reference.RunUpProfile`), and the first tick begins as they
        pass. Nothing here is measured: the world has not started (docs/flight.md)."""
        cfg, b, pacer, env = self.cfg, self.backend, loop.pacer, loop.env
        assert pacer is not None
        # the world's first steps, known before its clock starts (the vehicles hover;
        # nothing waits on a deadline before the clock runs)
        if await self._collect(loop, None) is not None:
            self._lead(loop)
        loop.top_up_left = cfg.lookahead_steps
        await self._top_up(loop, None)
        self._lead(loop)
        try:
            prof = RunUpProfile(
                cfg.tick_hz,
                cfg.cell_size_m,
                cfg.accel_budget * cfg.vehicle_accel_m_s2,
                cfg.vehicle_drag_per_s,
                cfg.jerk_m_s3,
            )
        except ValueError as exc:  # the airframe cannot reach the world's pace
            self._event("flying_start", kinds=["standing"] * self.n, why=str(exc))
            assert self._log is not None
            self._log.start = ["standing"] * self.n
            return
        first = loop.frames[0].cells if loop.frames else loop.next_cells
        dirs = np.where(loop.tracked[:, None], first - loop.cells, 0)
        p = self.env_config.view_radius
        h, w = self.env_config.height, self.env_config.width
        free = ~env.state.obstacles[0, p : p + h, p : p + w]
        lengths, kinds = run_up_lengths(
            free, loop.cells, dirs, prof.steps, cfg.cell_size_m, RUN_UP_CLEARANCE_M
        )
        assert self._log is not None
        self._log.start = kinds
        # a full run-up's curve runs straight on beyond where it sets off (exact there); a
        # shortened one stands beyond its length, so the vehicle never flies further back
        reach = np.where(np.array(kinds) == "full", np.inf, lengths)
        pacer.run_up(self.grid.cell_to_ne(first), reach, before=prof.steps)
        pacer.s, pacer.pace, pacer.accel = -prof.steps, 0.0, 0.0
        back = pacer.positions(pacer.s)
        self._event(
            "flying_start",
            kinds=kinds,
            run_up_m=[round(float(x) * cfg.cell_size_m, 2) for x in lengths],
            duration_s=round(prof.duration, 2),
        )
        await self._await_fresh(b.now())  # the failsafe reads telemetry next
        await self._fly_legs(back)
        await self._settle_at(back, "back off for the flying start", "run_up_not_still")
        pacer.profile = prof
        t_start, flying = b.now(), self._flying()
        period = 1.0 / cfg.stream_hz
        for k in range(max(1, math.ceil(prof.duration / period - 1e-9))):
            for i in flying:
                self._tel(i)  # a vehicle that goes silent on the way is a failsafe
            await self._send(pacer.setpoints(k * period), flying)
            await b.sleep_until(t_start + min((k + 1) * period, prof.duration))
        pacer.advance(prof.duration)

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

    async def _finish(self) -> None:
        """Bring every vehicle still flying down: home first unless its battery is empty
        (the world's battery at the executed step)."""
        home = self.grid.cell_to_ne(self.home)
        assert self._executed is not None
        battery = self._executed.battery[0]
        flying = self._flying()
        going_home = [i for i in flying if self.cfg.return_home and battery[i] > 0]
        for i in flying:
            if i not in going_home:
                await self._land(i, reason="world battery empty" if battery[i] <= 0 else "end")
        if going_home:
            self._event("return_home", drones=going_home)
            for i in going_home:
                h = self.cfg.return_altitude(i, self.n)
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
            await within(coro, 5.0)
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
