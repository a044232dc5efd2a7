"""The world's side of the closed loop, run off the asyncio event loop (issue 28).

The policy's decisions, the world's steps and the pilot's path prediction (shortest-path
fields) are CPU work: on the event loop a slow call (the first one of a process loads a
network and builds the first distance fields: 2.2 s on PX4 SITL) stops the telemetry
subscriptions and the setpoint stream, and the failsafe then reads telemetry that only
*looks* lost. So the coordinator hands that work to :class:`Worker`, one thread that runs
one :class:`WorldJob` at a time: the policy sees its calls in the order they were asked
for, whatever the timing, and the world's record stays the unflown episode's.

:class:`WorldSide` owns the environment and the :class:`~ceda.flight.pilot.Pilot`; only
the worker thread touches them while a job runs. The coordinator reads nothing of theirs
directly: it gets a :class:`WorldUpdate` (the frames taken, whether the next moves exist,
the cells they lead to, the prediction beyond) when the job is done.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ceda.env.types import WorldState
from ceda.flight.pilot import Pilot

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv


@dataclass
class Frame:
    """One world step taken, waiting for the vehicles to execute it (the lookahead)."""

    t: int  # the world's step count after it
    cells: np.ndarray  # [N, 2] where it put every drone
    landed: np.ndarray  # [N]
    chosen: np.ndarray  # [N] the decision made for it (the pilot's)
    applied: np.ndarray  # [N] the decision it applied
    done: bool
    record: dict[str, Any] | None  # the world's SPEC §5 record where its episode ended
    wind: np.ndarray | None  # the wind cells where the hazards moved at this step
    state: WorldState  # the world after it: an abort scores the executed step's world


@dataclass(frozen=True)
class WorldJob:
    """What the world does in one job, in this order."""

    prepare: bool = False  # ask the policy for the pending step's decision
    force: bool = False  # take one step whatever the lookahead holds (executed at once)
    room: int = 0  # then up to this many steps ahead (while the next moves exist)
    reset: bool = False  # first of all: the policy's episode reset (the warm-up)


@dataclass
class WorldUpdate:
    """What a job changed, for the coordinator (on the event loop)."""

    frames: list[Frame]
    ready: bool  # the pilot's pending moves exist
    filling: bool  # the job's decision went into the delay queue, no moves yet
    chosen: np.ndarray  # [N] the pilot's latest decision
    next_cells: np.ndarray  # [N, 2] where the pending moves put every drone
    front_done: bool  # the world's episode has ended (maybe not executed yet)
    # the pilot's cells beyond the world's last step ([N, H, 2], hedged by the odds) and
    # the steps beyond it after which the policy will likely decide anew (None: no path)
    pred: np.ndarray | None = None
    pred_steps: list[int] = field(default_factory=list)


class WorldSide:
    """The environment, the policy through its pilot, and the world's next moves."""

    def __init__(
        self,
        env: VecDroneDeliveryEnv,
        pilot: Pilot,
        wind_cells: Callable[[VecDroneDeliveryEnv], np.ndarray],
        predict: bool,
        caution: bool,
    ) -> None:
        self.env = env
        self.pilot = pilot
        self.obs = env.observations
        self.front_done = False
        self._wind_cells = wind_cells
        self._predict = predict
        self._caution = caution

    def run(self, job: WorldJob) -> WorldUpdate:
        """Do ``job`` (in the worker thread) and say what changed."""
        pilot, frames = self.pilot, []
        if job.reset:
            pilot.policy.reset(self.env)
        filling = False
        if job.prepare and not self.front_done:
            pilot.prepare(self.obs, self.env)
            filling = not pilot.ready
        if job.force:
            frames.append(self._step())
        for _ in range(job.room):
            if not pilot.ready or self.front_done:
                break
            frames.append(self._step())
        update = WorldUpdate(
            frames=frames,
            ready=pilot.ready,
            filling=filling,
            chosen=pilot.chosen.copy(),
            next_cells=pilot.next_cells(self.env),
            front_done=self.front_done,
        )
        if self._predict and not self.front_done:
            update.pred = pilot.ahead(self.env)
            if self._caution:
                update.pred_steps = pilot.decision_steps(
                    self.env, pilot.ahead(self.env, hedge=False)
                )
        return update

    def _step(self) -> Frame:
        """The world takes the pilot's pending moves; the policy decides the next at once."""
        env, pilot = self.env, self.pilot
        n = env.num_drones
        applied = pilot.due[0].copy() if pilot.due is not None else np.full(n, -1)
        chosen = pilot.chosen.copy()
        res = env.step(pilot.consume())
        self.obs = res.obs
        s, t = env.state, int(env.state.t[0])
        done = bool(res.info["episode_done"][0])
        refresh = t % env.cfg.hazard_refresh == 0
        frame = Frame(
            t=t,
            cells=s.pos[0].copy(),
            landed=s.landed[0].copy(),
            chosen=chosen,
            applied=applied,
            done=done,
            record=res.info["metrics"][0] if done else None,
            wind=self._wind_cells(env) if refresh else None,
            state=s.take(np.array([0])),
        )
        self.front_done = done
        if not done:
            pilot.prepare(self.obs, env)  # the next step's moves, known ahead
        return frame


class Worker:
    """One thread for the world's jobs, one job at a time (so their order is the order
    they were asked for: deterministic)."""

    def __init__(self) -> None:
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="ceda-world")
        self.job: asyncio.Future[WorldUpdate] | None = None
        self.since = 0.0  # backend time the job was handed over

    @property
    def busy(self) -> bool:
        return self.job is not None

    def submit(self, side: WorldSide, job: WorldJob, now: float) -> asyncio.Future[WorldUpdate]:
        assert self.job is None, "one world job at a time"
        self.job = asyncio.get_running_loop().run_in_executor(self._pool, side.run, job)
        self.since = now
        return self.job

    def take(self) -> WorldUpdate | None:
        """The finished job's update (re-raising what it raised), or None while it runs."""
        if self.job is None or not self.job.done():
            return None
        job, self.job = self.job, None
        return job.result()

    async def drain(self, timeout_s: float) -> None:
        """Let a job still running finish (bounded: a stalled policy is left behind)."""
        if self.job is not None:
            await asyncio.wait({self.job}, timeout=timeout_s)
            if self.job.done() and not self.job.cancelled():
                self.job.exception()  # retrieved: the episode's outcome is already decided
            self.job = None

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
