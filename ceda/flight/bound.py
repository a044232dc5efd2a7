"""A lower bound on the tracking error any vehicle with the calibrated dynamics can reach.

For the fixed-rate world (``--sync-tolerance 0``) the cells are known in advance of the
flight: the world decides them whatever the vehicles do. The bound asks: with *perfect
knowledge of every future cell* and no attitude lag at all, how close can a point mass
with the calibrated limits (thrust acceleration ``|u| <= g·tan(tilt_max)``, linear drag
``k``, piecewise constant over the 50 Hz controller's steps, starting at rest on its start
cell) stay to the cell centres at the tick ends? Every real controller is causal and has
PX4's response lag, so it cannot do better than this relaxation.

The convex problem ``min sum_j |A_j u - c_j|  s.t. |u_s| <= a`` is solved approximately by
an accelerated projected gradient on a smoothed objective; the number reported is the
**dual** value ``sum_j lam_j·c_j - a·sum_s |(A^T lam)_s|`` of the residual directions
``lam_j`` (``|lam_j| <= 1``), which is a certified lower bound whatever the solver's
accuracy (weak duality). The primal value (a trajectory that achieves it) is reported too;
the true optimum lies between. ``A`` is applied as a linear filter (O(n) per product).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.signal import lfilter, ss2tf

from ceda.flight.vehicle import MultirotorParams


@dataclass(frozen=True)
class Bound:
    mean_dual: float  # certified lower bound on the mean error (m)
    mean_primal: float  # mean error of the best trajectory found (m)
    samples: int


class _Plant:
    """Position of a point mass with drag under piecewise-constant thrust, as a filter."""

    def __init__(self, h: float, k: float) -> None:
        ac = np.array([[0.0, 1.0], [0.0, -k]])
        bc = np.array([[0.0], [1.0]])
        m = expm(np.block([[ac, bc], [np.zeros((1, 3))]]) * h)
        ad, bd = m[:2, :2], m[:2, 2:]
        # x_{s+1} = Ad x_s + Bd u_s, output p_{s+1}: y_s = C (Ad x_s + Bd u_s)
        num, den = ss2tf(ad, bd, (np.array([[1.0, 0.0]]) @ ad), np.array([[float(bd[0, 0])]]))
        self.b, self.a = np.asarray(num[0], float), np.asarray(den, float)

    def forward(self, u: np.ndarray) -> np.ndarray:
        """Positions after each control step, per column of ``u`` (state 0 at the start)."""
        return lfilter(self.b, self.a, u, axis=0)

    def adjoint(self, y: np.ndarray) -> np.ndarray:
        return lfilter(self.b, self.a, y[::-1], axis=0)[::-1]


def tracking_bound(
    targets: np.ndarray,
    tick_s: float = 0.25,
    params: MultirotorParams | None = None,
    iters: int = 600,
) -> Bound:
    """Bound for one vehicle that starts at rest at the origin and should be at
    ``targets[j]`` (metres, relative to the start) at the end of tick ``j``."""
    p = params or MultirotorParams()
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    j = len(targets)
    if j == 0:
        return Bound(0.0, 0.0, 0)
    sub = max(1, round(tick_s / p.dt))
    plant = _Plant(tick_s / sub, p.drag_per_s)
    amax = p.max_accel_xy
    n = j * sub
    pick = np.arange(1, j + 1) * sub - 1

    def a_op(u: np.ndarray) -> np.ndarray:
        return plant.forward(u)[pick]

    def at_op(r: np.ndarray) -> np.ndarray:
        y = np.zeros((n, 2))
        y[pick] = r
        return plant.adjoint(y)

    # Lipschitz constant of the gradient: ||A||² by power iteration
    x = np.ones((n, 2))
    for _ in range(30):
        x = at_op(a_op(x))
        x /= max(np.linalg.norm(x), 1e-12)
    lip = float(np.linalg.norm(at_op(a_op(x))))
    u = np.zeros((n, 2))
    for eps in (2.0, 0.5, 0.15, 0.05):  # smoothing continuation
        y, prev, t = u.copy(), u.copy(), 1.0
        for _ in range(iters):
            r = a_op(y) - targets
            g = at_op(r / np.sqrt((r**2).sum(1) + eps**2)[:, None])
            un = y - (eps / lip) * g
            norm = np.linalg.norm(un, axis=1)
            un *= np.minimum(1.0, amax / np.maximum(norm, 1e-12))[:, None]
            tn = (1.0 + math.sqrt(1.0 + 4.0 * t * t)) / 2.0
            y = un + (t - 1.0) / tn * (un - prev)
            prev, t = un, tn
        u = prev
    r = a_op(u) - targets
    primal = float(np.linalg.norm(r, axis=1).sum())
    lam = -r / np.sqrt((r**2).sum(1) + 0.05**2)[:, None]  # |lam_j| < 1
    dual = float((lam * targets).sum() - amax * np.linalg.norm(at_op(lam), axis=1).sum())
    return Bound(max(dual, 0.0) / j, primal / j, j)


def episode_bound(
    start: np.ndarray,
    intended: np.ndarray,
    tracked: np.ndarray,
    tick_s: float = 0.25,
    params: MultirotorParams | None = None,
    iters: int = 600,
) -> Bound:
    """Bound on an episode's mean tracking error, all drones pooled as
    :meth:`EpisodeLog.tracking` pools them: ``start[i]`` where drone ``i`` hovers when the
    loop starts, ``intended[t, i]`` where it should be at the end of tick ``t``,
    ``tracked[t, i]`` whether that tick counts (a drone counts until the world lands it)."""
    total_d = total_p = 0.0
    count = 0
    for i in range(intended.shape[1]):
        rows = np.flatnonzero(tracked[:, i])
        if rows.size == 0:
            continue
        b = tracking_bound(intended[: rows[-1] + 1, i] - start[i], tick_s, params, iters)
        total_d += b.mean_dual * b.samples
        total_p += b.mean_primal * b.samples
        count += b.samples
    if count == 0:
        return Bound(0.0, 0.0, 0)
    return Bound(total_d / count, total_p / count, count)


def _gap_peak(c0: float, c1: float, k: float) -> float:
    """max over t >= 0 of ``c0 t + c1 (1 - exp(-k t)) / k`` (``c0 < 0 < c1``)."""
    t = math.log(-c1 / c0) / k if c0 < 0 < c1 and -c1 / c0 > 1 else 0.0
    return c0 * t + c1 * (1.0 - math.exp(-k * t)) / k


def surprise_bounds(speed: float, params: MultirotorParams | None = None) -> dict[str, float]:
    """Certified lower bounds (m) on the largest tracking error a vehicle with the
    calibrated thrust limit and drag (and no attitude lag) must suffer when a world moving
    its cell at ``speed`` m/s (one cell per tick: 8 m/s) does something unannounced:

    * ``start``: the world sets off at ``speed`` while the vehicle is at rest;
    * ``turn``: the world turns 90° while the vehicle flies with it at ``speed`` (its
      component along the new direction starts from rest: at least ``start``);
    * ``reversal``: the world turns back while the vehicle flies with it at ``speed``.

    Along one axis ``x'' = u - k x'`` with ``|u| <= a``: full thrust one way gives the
    extreme position at every instant (comparison principle), so the gap to the world
    under full thrust is a lower bound on the gap under any control, at its peak time."""
    p = params or MultirotorParams()
    a, k, v = p.max_accel_xy, p.drag_per_s, float(speed)
    if not 0 <= v < a / k:
        raise ValueError(f"speed = {v!r} must be in [0, {a / k:.2f}) m/s (the top speed)")
    # start: gap = v t - (a/k)(t - (1 - e^{-kt})/k)
    start = _gap_peak(v - a / k, a / k, k)
    # reversal: from +v, full thrust back, against a world at -v t
    reversal = _gap_peak(v - a / k, v + a / k, k)
    return {"start": start, "turn": start, "reversal": reversal}


def stop_distance(speed: float, params: MultirotorParams | None = None) -> float:
    """How far beyond a point a vehicle flying at ``speed`` m/s must go when it learns at
    that point that it has to stop there (the paced world's surprise: the policy's new
    path is revealed when the world's step puts the drone on the vehicle's cell): full
    reverse thrust against the drag from that instant, with no attitude lag — a lower
    bound for any vehicle with the calibrated thrust limit and drag."""
    p = params or MultirotorParams()
    a, k, v = p.max_accel_xy, p.drag_per_s, float(speed)
    if k <= 0:
        return v * v / (2 * a)
    return v / k - a / (k * k) * math.log1p(k * v / a)
