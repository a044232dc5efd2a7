"""Path-aware references for the vehicles and the pace of the world's clock.

The world moves every drone at most one cell per world step; a vehicle flies a continuous
path. This module joins the two through one **shared progress** ``s`` (in world steps):
drone ``i`` is led along a smooth curve ``r_i(s)`` through the cells it has flown and will
fly next, and the world takes its next step when ``s`` passes the midpoint between the
world's cell and the next one. So the cell the world believes a drone is in is always the
cell nearest to where its vehicle is being led, and the tracking error (vehicle vs the
world's cell, measured at every tick) is the vehicle's error against its reference plus
at most half a cell along the path.

* :class:`GaussianPath`: ``r(s) = sum_j Q_j g(s - j)``, the control points ``Q_j`` (the
  cell centre of world step ``j``) under a Gaussian kernel of ``sigma`` world steps. A
  straight run stays exact, a staircase becomes its diagonal, a corner is rounded (0.51
  cells inside it at ``sigma = 1``, 0.56 ``sigma`` for a wide kernel), a step the drone
  stays (a failed move) becomes a smooth slow-down, and dithering between two cells
  becomes a hover between them.
* :class:`SpeedProfile`: the fastest pace ``s'(s)`` that keeps every vehicle's required
  thrust acceleration ``|r'' s'^2 + r' s'' + k r' s'|`` (inertia plus linear drag ``k``)
  within a budget, and its speed within a cap: the classic time-optimal path
  parametrisation (forward and backward passes over ``x = s'^2``), shared by all drones
  because the world has one clock.
* :class:`Pacer`: the control points of every drone (history, the move the world will
  apply next, the predicted path after it), the progress ``s`` and the profile of the
  current tick, and the streamed setpoints (position, velocity, acceleration) along it.

Why the pace is shared: one world step moves every drone, so a drone that has to slow down
(a corner, a stop, a start) slows the clock for all of them; the profile is the fastest
pace at which *all* vehicles can follow their own curve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np


class GaussianPath:
    """Smooth curves through per-step control points (all drones at once)."""

    def __init__(self, sigma: float) -> None:
        if not sigma >= 1.0:
            raise ValueError(f"sigma = {sigma!r} must be >= 1 world step")
        self.sigma = float(sigma)
        self.reach = max(1, math.ceil(5.0 * self.sigma))  # kernel mass beyond: < 1e-6

    def window(self) -> int:
        """Control points needed on each side of ``floor(s)``."""
        return self.reach + 1

    def weights(self, x: np.ndarray) -> np.ndarray:
        """The kernel at offsets ``x`` (world steps from a control point)."""
        return np.exp(-0.5 * x * x / (self.sigma * self.sigma)) / (
            self.sigma * math.sqrt(2.0 * math.pi)
        )

    def evaluate(
        self, pts: np.ndarray, j0: int, s: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``r, dr/ds, d2r/ds2`` at ``s`` (``[M]``) for control points ``pts[N, J, D]`` of
        world steps ``j0 .. j0 + J - 1`` (the first and last repeat beyond): ``[N, M, D]``.

        The kernel's shifted copies sum to 1 within 1e-6 for ``sigma >= 0.7``, so the
        weights are used as they are (exact derivatives, straight runs stay straight)."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        base = np.floor(s).astype(np.int64) - self.reach
        j = base[:, None] + np.arange(2 * self.reach + 2)[None, :]  # [M, W]
        x = s[:, None] - j
        var = self.sigma * self.sigma
        g = self.weights(x)
        g1 = -x / var * g
        g2 = (x * x / var - 1.0) / var * g
        last = pts.shape[1] - 1
        q = pts[:, np.clip(j - j0, 0, last)]  # [N, M, W, D]
        # relative to the control point at floor(s): the weights' tiny departure from a
        # partition of unity then scales metres, not the grid's coordinates
        here = pts[:, np.clip(base + self.reach - j0, 0, last)]  # [N, M, D]
        q = q - here[:, :, None, :]
        return (
            here + np.einsum("mw,nmwd->nmd", g, q),
            np.einsum("mw,nmwd->nmd", g1, q),
            np.einsum("mw,nmwd->nmd", g2, q),
        )


@dataclass(frozen=True)
class PaceLimits:
    """What the shared pace must respect (SI units; the pace in world steps per second)."""

    accel: float  # thrust acceleration budget per vehicle (m/s²), below the tilt limit
    drag: float  # linear drag of the vehicles (1/s): thrust k·v holds speed v
    max_pace: float  # the tick rate: at most one world step per tick
    max_speed: float  # m/s
    jerk: float = math.inf  # m/s³: how fast the along-path acceleration may build up
    caution_speed: float = 0.0  # m/s at the world steps where it may re-decide (0: off)


class SpeedProfile:
    """The fastest pace from ``s0`` along samples ``s0, s0 + ds, ...`` of every drone's
    ``r', r''`` (at rest at the last sample), integrated in time for ``duration`` seconds.

    A backward pass over the samples gives the highest pace from which every vehicle can
    still brake in time for what comes (corners, stops, the end of the known path). The
    pace is then integrated forward in time in steps of ``h``: the acceleration ``s''`` is
    the largest that the thrust budget allows, that keeps the pace under the backward
    limit, and that grows from the current one at no more than ``limits.jerk`` (the
    attitude needs ~0.3 s to tilt; a full-budget start out of nothing leaves the vehicle
    metres behind). Where braking in time would exceed the budget (new cells came into
    view), it brakes as hard as the budget allows: the reference stays one the vehicles
    can follow, and the world follows the vehicles."""

    def __init__(
        self,
        s0: float,
        ds: float,
        r1: np.ndarray,
        r2: np.ndarray,
        pace0: float,
        limits: PaceLimits,
        accel0: float = 0.0,
        duration: float = 1.0,
        h: float = 0.01,
        slow: np.ndarray | None = None,
    ) -> None:
        self.s0, self.ds, self.lim, self.h = float(s0), float(ds), limits, float(h)
        # the dot products the thrust needs, per drone and sample ([N, M])
        self._bb = (r1 * r1).sum(-1)
        self._c12 = (r1 * r2).sum(-1)
        self._c22 = (r2 * r2).sum(-1)
        m = r1.shape[1]
        caps = self._caps()
        if slow is not None and limits.caution_speed > 0:
            # where the world may re-decide (``slow``: bool per sample), no vehicle is fast:
            # what it reveals cannot throw one far off its new path
            fastest = np.sqrt(self._bb.max(axis=0, initial=0.0))
            caution = (limits.caution_speed / np.maximum(fastest, 1e-9)) ** 2
            caps = np.where(slow, np.minimum(caps, caution), caps)
        cap = caps.tolist()
        bb, c12, c22 = self._bb.T.tolist(), self._c12.T.tolist(), self._c22.T.tolist()
        rows = list(zip(bb, c12, c22))
        back = [0.0] * m
        for k in range(m - 2, -1, -1):
            lo, _ = self._accel_range(rows[k + 1], back[k + 1])
            back[k] = min(cap[k], back[k + 1] - 2.0 * ds * min(lo, 0.0))
        self.back = back
        speed = np.sqrt(self._bb.max(axis=0, initial=0.0)).tolist()  # m per world step
        end = s0 + ds * (m - 1)
        s, v, a = float(s0), max(0.0, float(pace0)), float(accel0)
        out_s, out_v, out_a = [], [], []
        for _ in range(max(1, math.ceil(duration / h))):
            k = min(int((s - s0) / ds), m - 2) if m > 1 else 0
            lo, hi = self._accel_range(rows[k], v * v)
            if math.isfinite(limits.jerk):
                hi = min(hi, max(a, 0.0) + limits.jerk / max(speed[k], 1e-6) * h)
            # the pace at the next step must stay under the backward limit there
            ahead = min(s + v * h, end)
            j = min(int((ahead - s0) / ds), m - 2) if m > 1 else 0
            f = 0.0 if m < 2 else min(max((ahead - s0) / ds - j, 0.0), 1.0)
            limit = math.sqrt(max(back[j] + f * (back[min(j + 1, m - 1)] - back[j]), 0.0))
            # a pace cap below the current pace (the lag feedback: a vehicle fell behind)
            # is approached like the backward limit, never in one step: that would be an
            # acceleration feed-forward of hundreds of m/s², which PX4's tracking
            # anti-windup turns into a velocity integrator of ~10 m/s² (a held vehicle
            # then drifted 5 m: docs/flight.md, "The default maximum")
            a = min(hi, (min(limit, limits.max_pace) - v) / h)
            if math.isfinite(lo):  # brake no harder than the budget allows (lo > 0: the
                a = max(a, min(lo, 0.0))  # pace is over every limit; braking is the way out)
            a = max(a, -v / h)
            if v <= limits.max_pace:
                a = min(a, (limits.max_pace - v) / h)
            out_s.append(s)
            out_v.append(v)
            out_a.append(a)
            s = min(s + v * h + 0.5 * a * h * h, end)
            v = max(v + a * h, 0.0)
            if s >= end:
                v = a = 0.0
        self._s, self._v, self._a = out_s, out_v, out_a
        self.end = end

    def _caps(self) -> np.ndarray:
        """Largest ``x = s'^2`` at each sample with ``s'' = 0`` (bisection on ``s'``):
        ``|r'' w^2 + k r' w|^2 <= A^2`` for every drone."""
        lim = self.lim
        speed = np.sqrt(self._bb.max(axis=0, initial=0.0))  # m per world step
        hi = np.minimum(lim.max_pace, lim.max_speed / np.maximum(speed, 1e-9))
        lo = np.zeros_like(hi)
        k, a2 = lim.drag, lim.accel**2
        for _ in range(25):
            w = 0.5 * (lo + hi)
            w2 = w * w
            need = self._c22 * w2 * w2 + 2 * k * self._c12 * w2 * w + k * k * self._bb * w2
            ok = (need <= a2).all(axis=0)
            lo, hi = np.where(ok, w, lo), np.where(ok, hi, w)
        return lo * lo

    def _accel_range(
        self, row: tuple[list[float], list[float], list[float]], x: float
    ) -> tuple[float, float]:
        """The ``s''`` every drone can follow at one sample (``|r'|^2, r'.r'', |r''|^2`` per
        drone) and pace ``sqrt(x)``: ``|r'' x + r' s'' + k r' sqrt(x)| <= A``."""
        k, a2 = self.lim.drag, self.lim.accel**2
        w = math.sqrt(max(x, 0.0))
        lo, hi = -math.inf, math.inf
        for bb, c12, c22 in zip(*row):
            if bb < 1e-12:
                continue  # this drone does not move with s here
            ab = c12 * x + k * bb * w
            aa = c22 * x * x + 2.0 * k * c12 * x * w + k * k * bb * w * w
            root = math.sqrt(max(ab * ab - bb * (aa - a2), 0.0))
            lo = max(lo, (-ab - root) / bb)
            hi = min(hi, (-ab + root) / bb)
        if lo > hi:  # infeasible at this pace: keep it (the caps make this rare)
            lo = hi = 0.5 * (lo + hi)
        return lo, hi

    def at(self, t: float) -> tuple[float, float, float]:
        """``s, s', s''`` at time ``t`` after the start (it coasts on beyond ``duration``)."""
        last = len(self._s) - 1
        if t >= (last + 1) * self.h:  # beyond the integrated part: no more acceleration
            v0, a = self._v[last], self._a[last]
            s = self._s[last] + v0 * self.h + 0.5 * a * self.h * self.h
            v = max(v0 + a * self.h, 0.0)
            return min(s + v * (t - (last + 1) * self.h), self.end), v, 0.0
        n = min(max(int(t / self.h + 1e-9), 0), last)
        tau = max(t - n * self.h, 0.0)
        v0, a = self._v[n], self._a[n]
        s = self._s[n] + v0 * tau + 0.5 * a * tau * tau
        return min(s, self.end), max(v0 + a * tau, 0.0), a


class RampProfile:
    """The progress at a constant pace from ``s0`` (the "fixed" and "hold" worlds: one
    world step per tick the world steps); it keeps that pace beyond ``duration``."""

    def __init__(self, s0: float, to: float, duration: float) -> None:
        self.s0, self.rate = float(s0), (float(to) - float(s0)) / duration

    def at(self, t: float) -> tuple[float, float, float]:
        return self.s0 + self.rate * max(t, 0.0), self.rate, 0.0


class RunUpProfile:
    """A flying start's progress: from rest ``steps`` world steps before step 0 to the
    world's ``pace`` (world steps per second) at step 0, then that pace (the fixed world).

    Integrated along a straight run-up of ``cell`` metres per world step, as fast as the
    vehicles may: the thrust ``a + k v`` within ``accel``, the acceleration built up and
    taken back at no more than ``jerk`` (it reaches 0 as the speed reaches the world's,
    where the ramp of the fixed world takes over), in steps of ``h`` seconds. The run-up's
    length (``steps``) and duration (``duration``) are what it takes."""

    def __init__(
        self, pace: float, cell: float, accel: float, drag: float, jerk: float, h: float = 0.01
    ) -> None:
        target = pace * cell  # m/s
        if not (pace > 0 and cell > 0 and jerk > 0 and accel > drag * target):
            raise ValueError(
                f"a run-up to {target:g} m/s needs accel > drag x speed "
                f"({accel:g} <= {drag:g} x {target:g}) and pace, cell, jerk > 0"
            )
        self.pace, self.cell, self.h = float(pace), float(cell), float(h)
        x = v = a = 0.0
        xs, vs, acs = [], [], []
        while v < target - 1e-9:
            a = min(
                a + jerk * h,
                accel - drag * v,
                # room to take the acceleration back at the jerk, step by step:
                # a h + (a - jerk h) h + ... <= target - v
                0.5 * (math.sqrt((jerk * h) ** 2 + 8.0 * jerk * (target - v)) - jerk * h),
                (target - v) / h,
            )
            xs.append(x)
            vs.append(v)
            acs.append(a)
            x += v * h + 0.5 * a * h * h
            v += a * h
        self.metres = x
        self.steps = x / cell  # world steps before step 0 where it sets off
        self.duration = len(xs) * h
        self._x, self._v, self._a = xs, vs, acs

    def at(self, t: float) -> tuple[float, float, float]:
        """``s, s', s''`` at ``t`` seconds after setting off (``s = 0`` at ``duration``)."""
        if t >= self.duration:
            return (t - self.duration) * self.pace, self.pace, 0.0
        n = min(max(int(t / self.h + 1e-9), 0), len(self._x) - 1)
        tau = max(t - n * self.h, 0.0)
        v0, a = self._v[n], self._a[n]
        x = self._x[n] + v0 * tau + 0.5 * a * tau * tau
        return (x - self.metres) / self.cell, (v0 + a * tau) / self.cell, a / self.cell


class Pacer:
    """Every drone's control points, the shared progress ``s`` and the setpoints along it.

    World step ``j``'s control point of drone ``i`` is the centre of the cell the world
    put it in (``history``), then the cell the pending move takes it to and the predicted
    path after it (``ahead``). ``s = K`` is "at the cell of world step ``K``"; the world
    steps when the profile takes ``s`` past ``K + 0.5`` within a tick.
    """

    def __init__(
        self,
        path: GaussianPath,
        limits: PaceLimits,
        ds: float = 0.25,
        lead_s: float = 0.0,
        accel_gain: float = 1.0,
        accel_ff_max: float = math.inf,
        blip_reach: float = 0.0,
    ) -> None:
        self.path, self.lim, self.ds = path, limits, float(ds)
        # how far (in cells) the curve reaches towards a one-step blip (0: as smoothed)
        self.blip_reach = float(blip_reach)
        self.lead_s, self.accel_gain = float(lead_s), float(accel_gain)
        # never feed forward more than the vehicle can produce: PX4's tracking anti-windup
        # integrates the excess of the acceleration setpoint over the produced thrust
        self.accel_ff_max = float(accel_ff_max)
        self.history: list[np.ndarray] = []  # [N, 2] metres per world step
        self.ahead = np.zeros((0, 0, 2))  # [N, H, 2]: world steps K + 1 .. K + H
        self.k = 0  # world steps taken
        self.s = 0.0
        self.pace = 0.0  # s' (world steps per second)
        self.accel = 0.0  # s'' (world steps per second²)
        self.profile: SpeedProfile | RampProfile | RunUpProfile | None = None
        self.caution: list[int] = []  # world steps after which the policy may re-decide

    def reset(self, start: np.ndarray) -> None:
        self.history = [np.asarray(start, dtype=np.float64).copy()]
        self.ahead = self.history[0][:, None, :].copy()
        self.k, self.s, self.pace, self.accel, self.profile = 0, 0.0, 0.0, 0.0, None

    def run_up(
        self, first: np.ndarray, lengths: np.ndarray | None = None, before: float = 0.0
    ) -> None:
        """Before the world's first step: control points before step 0 continue the first
        move backwards (``first``: ``[N, 2]``, where step 1 puts every drone), for
        ``lengths[i]`` world steps (then they stand; ``None`` or ``inf``: without end), and
        far enough for the curve to be evaluated from ``s = -before``. The curve
        then passes the start cell at the world's pace instead of easing out of it: a
        world that never waits sets off at one cell per tick. From a standing start the
        vehicle, at rest there, is told so at once and accelerates at full thrust from
        the first instant (the steps before 0 are neither measured nor, then, flown); a
        flying start flies them (:class:`RunUpProfile`). Called again before step 1, it
        replaces the run-up."""
        if self.k != 0:
            return
        start = self.history[-1]
        step = np.asarray(first, dtype=np.float64) - start
        back = self.path.window() + 1 + max(0, math.ceil(before))
        reach = np.full(len(start), np.inf) if lengths is None else np.asarray(lengths, float)
        self.history = [
            start - np.minimum(j, reach)[:, None] * step for j in range(back, 0, -1)
        ] + [start]

    def points(self) -> tuple[np.ndarray, int]:
        """Control points ``[N, J, 2]`` and the world step of the first."""
        back = self.path.window() + 1 + max(0, math.ceil(-self.s))  # a run-up before 0
        past = self.history[-back:]
        pts = np.concatenate([np.stack(past, axis=1), self.ahead], axis=1)
        if self.blip_reach > 0 and pts.shape[1] >= 3:
            pts = self._widen_blips(pts)
        return pts, self.k - len(past) + 1

    def _widen_blips(self, pts: np.ndarray) -> np.ndarray:
        """A one-step blip (the steps before and after it on one cell, a held cell's step
        off and back) pulled out along its step so that the curve, at the blip's world
        step, reaches ``blip_reach`` of the way to it: the kernel alone reaches its weight
        at 0 (0.31 at sigma 1.3) where the drone stood before, less where it came running
        from the other side (the cells behind pull the curve back), and for the tick the
        world's cell is the blip's the vehicle was then ~2 m from it."""
        prev, mid, nxt = pts[:, :-2], pts[:, 1:-1], pts[:, 2:]
        same = np.all(np.abs(prev - nxt) < 1e-9, axis=-1)
        off = np.any(np.abs(mid - prev) > 1e-9, axis=-1)
        blips = np.argwhere(same & off)
        if blips.size == 0:
            return pts
        reach = self.path.reach
        lags = np.arange(-reach, reach + 1)
        g = self.path.weights(lags.astype(np.float64))
        g0 = float(g[reach])
        last = pts.shape[1] - 1
        out = pts.copy()
        for i, m in blips:
            j = int(m) + 1  # the blip's control point
            base, step = pts[i, j - 1], pts[i, j] - pts[i, j - 1]
            size = float(np.hypot(*step))
            axis = step / size
            near = pts[i, np.clip(j + lags, 0, last)]  # the kernel's points, edges repeated
            along = ((near - base) @ axis) * g
            others = float(along.sum() - along[reach])
            want = (self.blip_reach * size - others) / g0
            if want > size:  # only ever pulled further out
                out[i, j] = base + axis * want
        return out

    def commit(self, cells: np.ndarray, ahead: np.ndarray) -> None:
        """The world took a step: where it put every drone, and the path ahead of that."""
        self.history.append(np.asarray(cells, dtype=np.float64).copy())
        self.k += 1
        self.set_ahead(ahead)

    def set_ahead(self, ahead: np.ndarray) -> None:
        self.ahead = np.asarray(ahead, dtype=np.float64)

    def plan(
        self,
        moving: np.ndarray,
        stop_at: float | None = None,
        max_pace: float | None = None,
        caution: list[int] | None = None,
    ) -> SpeedProfile:
        """The profile of the pace from now, for the drones ``moving`` (``bool[N]``);
        ``stop_at``: the reference must not pass this ``s`` (the world cannot step);
        ``max_pace``: a lower pace cap than the limits' (the vehicles lag); ``caution``:
        world steps after which the policy may decide anew (its decisions then are
        unknown), approached at the limits' ``caution_speed``."""
        end = self.k + self.ahead.shape[1]
        if stop_at is not None:
            end = min(end, stop_at)
        m = max(2, math.ceil((end - self.s) / self.ds) + 1)
        ds = max(end - self.s, 1e-6) / (m - 1)
        samples = self.s + ds * np.arange(m)
        pts, j0 = self.points()
        _, r1, r2 = self.path.evaluate(pts[moving], j0, samples)
        lim = self.lim if max_pace is None else replace(self.lim, max_pace=max_pace)
        slow = None
        if caution:
            # the step into world step j happens near s = j - 0.5
            slow = np.zeros(m, dtype=bool)
            for j in caution:
                slow |= (samples >= j - 1.0) & (samples <= j - 0.25)
        self.profile = SpeedProfile(self.s, ds, r1, r2, self.pace, lim, self.accel, slow=slow)
        self.caution = list(caution or [])
        return self.profile

    def lags(self, positions: np.ndarray, moving: np.ndarray) -> np.ndarray:
        """How far (in world steps) each vehicle at ``positions`` (``[N, 2]``) is behind
        the progress: ``s`` minus the progress of the point of its curve nearest to it,
        searched from 2 steps behind to half a step ahead; 0 for a drone that does not
        move along its curve here (waiting, or landed)."""
        grid = self.s + np.arange(-2.0, 0.5001, 0.05)
        pts, j0 = self.points()
        r, r1, _ = self.path.evaluate(pts, j0, grid)
        d = np.linalg.norm(r - positions[:, None, :], axis=-1)  # [N, G]
        near = grid[np.argmin(d, axis=1)]
        here = len(grid) - 11  # the sample at s
        going = np.linalg.norm(r1[:, here], axis=-1) > 0.25  # metres per world step
        return np.where(moving & going, self.s - near, 0.0)

    def ramp(self, to: float, duration: float) -> RampProfile:
        """Move the progress to ``to`` at a constant pace over ``duration`` seconds."""
        self.profile = RampProfile(self.s, to, duration)
        return self.profile

    def positions(self, s: float) -> np.ndarray:
        """Every drone's reference position at progress ``s`` (``[N, 2]``)."""
        pts, j0 = self.points()
        return self.path.evaluate(pts, j0, np.array([s]))[0][:, 0]

    def setpoints(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration feed-forward ``[N, 2]`` at ``t`` seconds into
        the current profile: the acceleration is the one ``lead_s`` later (the attitude
        responds that late) plus the thrust that holds the speed against the drag."""
        assert self.profile is not None
        pts, j0 = self.points()
        s, v, _ = self.profile.at(t)
        sl, vl, al = self.profile.at(t + self.lead_s)
        r, r1, r2 = self.path.evaluate(pts, j0, np.array([s, sl]))
        inertia = r2[:, 1] * vl * vl + r1[:, 1] * al
        acc = self.accel_gain * inertia + self.lim.drag * r1[:, 1] * vl
        norm = np.linalg.norm(acc, axis=-1, keepdims=True)
        acc = acc * np.minimum(1.0, self.accel_ff_max / np.maximum(norm, 1e-12))
        return r[:, 0], r1[:, 0] * v, acc

    def advance(self, t: float) -> None:
        """The tick is over: the progress and pace ``t`` seconds into the profile."""
        assert self.profile is not None
        self.s, self.pace, self.accel = self.profile.at(t)
