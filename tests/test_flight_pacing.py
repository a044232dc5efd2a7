"""The paced world's parts: the smooth path curve, the shared pace's profile, the lag it
waits for, and the lower bounds on what an unannounced move costs (no MAVLink, < 10 s)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ceda.flight.bound import stop_distance, surprise_bounds
from ceda.flight.reference import GaussianPath, PaceLimits, Pacer, RunUpProfile, SpeedProfile
from ceda.flight.vehicle import MultirotorParams

LIMITS = PaceLimits(accel=0.9 * 9.80665, drag=1.0, max_pace=4.0, max_speed=7.0, jerk=16.0)


def _path(moves: list[tuple[int, int]], start=(0, 0), cell=2.0) -> np.ndarray:
    cells = [start]
    for m in moves:
        cells.append((cells[-1][0] + m[0], cells[-1][1] + m[1]))
    return np.asarray(cells, dtype=float) * cell


@settings(max_examples=30, deadline=None)
@given(
    st.sampled_from([(1, 0), (-1, 0), (0, 1), (0, -1)]),
    st.floats(1.0, 2.5),
    st.floats(0.0, 1.0),
)
def test_a_straight_run_stays_exact_under_the_smoothing(step, sigma, frac):
    path = GaussianPath(sigma)
    pts = _path([step] * 40)[None]
    s = np.array([15.0 + frac, 20.0])
    r, r1, r2 = path.evaluate(pts, 0, s)
    assert np.allclose(r[0], pts[0, 0] + np.outer(s, np.array(step) * 2.0), atol=1e-5)
    assert np.allclose(r1[0], np.array(step) * 2.0, atol=1e-5)
    assert np.allclose(r2[0], 0.0, atol=1e-5)


@pytest.mark.parametrize("sigma", [1.0, 1.3, 2.0])
def test_a_corner_is_rounded_inside_by_about_half_sigma_cells(sigma):
    path = GaussianPath(sigma)
    pts = _path([(1, 0)] * 20 + [(0, 1)] * 20)[None]  # east, then north at step 20
    r, r1, _ = path.evaluate(pts, 0, np.array([20.0]))
    corner = pts[0, 20]
    off = np.linalg.norm(r[0, 0] - corner) / 2.0  # cells
    # each leg's points k steps away pull it in with the kernel's weight g(k)
    k = np.arange(1, 20)
    g = np.exp(-0.5 * (k / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
    assert off == pytest.approx(math.sqrt(2) * (k * g).sum(), rel=1e-6)
    assert 0.5 * sigma <= off <= math.sqrt(2) * sigma / math.sqrt(2 * math.pi) + 1e-9
    assert r1[0, 0, 0] == pytest.approx(r1[0, 0, 1], rel=1e-4)  # heading 45° at the corner


def _profile_samples(prof: SpeedProfile, seconds: float, h: float = 0.01):
    ts = np.arange(0.0, seconds, h)
    return np.array([prof.at(t) for t in ts])


@pytest.mark.parametrize(
    "moves",
    [
        [(1, 0)] * 12,  # a straight run to a stop
        [(1, 0)] * 4 + [(0, 1)] * 8,  # a corner
        [(1, 0)] * 4 + [(-1, 0)] * 6,  # a reversal
        [(1, 0), (0, 1)] * 6,  # a staircase
    ],
)
def test_the_pace_keeps_every_vehicle_within_its_thrust_and_speed(moves):
    path = GaussianPath(1.3)
    pts = _path(moves)[None]
    end = float(len(moves))
    ds = 0.05
    samples = np.arange(0.0, end + 1e-9, ds)
    _, r1, r2 = path.evaluate(pts, 0, samples)
    prof = SpeedProfile(0.0, ds, r1, r2, 0.0, LIMITS, duration=6.0)
    sv = _profile_samples(prof, 6.0)
    s, v, a = sv.T
    assert (np.diff(s) >= -1e-12).all() and s[-1] <= end + 1e-9
    assert (v <= LIMITS.max_pace + 1e-9).all()
    # the thrust each vehicle needs along the profile, and its speed
    _, q1, q2 = path.evaluate(pts, 0, s)
    need = q2[0] * (v * v)[:, None] + q1[0] * a[:, None] + LIMITS.drag * q1[0] * v[:, None]
    assert np.linalg.norm(need, axis=1).max() <= LIMITS.accel * 1.05
    assert (np.linalg.norm(q1[0], axis=1) * v).max() <= LIMITS.max_speed * 1.01
    # speeding up, the pace's acceleration builds up no faster than the jerk allows (in pace
    # units: the jerk over the drone's metres per world step; where it barely moves along
    # its curve, as at a reversal's tip, the pace may swing freely)
    per_step = np.linalg.norm(q1[0], axis=1)[:-1]
    rise = (a[1:] - np.maximum(a[:-1], 0.0)) / 0.01
    moving = per_step > 0.5
    assert (rise[moving] <= LIMITS.jerk / per_step[moving] * 1.05 + 1e-6).all()
    assert v[-1] < 0.05  # it comes to rest where the known path ends


def test_the_pace_is_shared_by_the_slowest_drone():
    path = GaussianPath(1.3)
    straight = _path([(1, 0)] * 12)
    turning = _path([(0, 1)] * 3 + [(1, 0)] * 9, start=(20, 20))
    ds = 0.05
    samples = np.arange(0.0, 12.0 + 1e-9, ds)

    def run(pts):
        _, r1, r2 = path.evaluate(pts, 0, samples)
        return SpeedProfile(0.0, ds, r1, r2, 0.0, LIMITS, duration=3.0).at(3.0)[0]

    alone = run(straight[None])
    together = run(np.stack([straight, turning]))
    assert together < alone  # the corner of one slows the clock of both


def test_the_vehicles_are_slow_where_the_world_may_decide_anew():
    limits = PaceLimits(**{**LIMITS.__dict__, "caution_speed": 3.0})
    pacer = Pacer(GaussianPath(1.3), limits)
    line = _path([(1, 0)] * 40)
    pacer.reset(line[:1])
    for k in range(1, 9):  # under way: s = 8 at 7 m/s
        pacer.commit(line[k : k + 1], line[None, k + 1 : k + 11])
    pacer.s, pacer.pace = 8.0, 3.5
    free = pacer.plan(np.array([True]))
    careful = pacer.plan(np.array([True]), caution=[11])  # world step 11: near s = 10.5
    ts = np.arange(0.0, 1.0, 0.01)
    s_free = np.array([free.at(t)[0] for t in ts])
    s_care = np.array([careful.at(t)[0] for t in ts])
    v_care = np.array([careful.at(t)[1] for t in ts]) * 2.0  # m/s (2 m per step)
    assert free.at(0.5)[1] * 2.0 > 6.5 and (s_care <= s_free + 1e-9).all()
    near = (s_care >= 10.0) & (s_care <= 10.75)
    assert near.any() and (v_care[near] <= 3.0 + 0.05).all()
    assert pacer.caution == [11]


def test_lags_measure_how_far_behind_its_curve_a_vehicle_is():
    pacer = Pacer(GaussianPath(1.3), LIMITS)
    line = _path([(1, 0)] * 30)
    pacer.reset(line[:1])
    for k in range(1, 11):
        pacer.commit(line[k : k + 1], line[None, k + 1 : k + 11])
    pacer.s = 10.0
    on_curve = pacer.path.evaluate(*pacer.points(), np.array([9.0]))[0][:, 0]
    assert pacer.lags(on_curve, np.array([True]))[0] == pytest.approx(1.0, abs=0.05)
    assert pacer.lags(on_curve, np.array([False]))[0] == 0.0  # not tracked: no lag


def _simulate(v0: float, u: float, world_v: float, seconds: float = 6.0) -> float:
    """Max |x - x_world| for x'' = u - x' from x' = v0 (Euler, 1 ms)."""
    p = MultirotorParams()
    x, v, worst = 0.0, v0, 0.0
    for k in range(int(seconds / 1e-3)):
        v += (u * p.max_accel_xy - p.drag_per_s * v) * 1e-3
        x += v * 1e-3
        worst = max(worst, abs(x - world_v * (k + 1) * 1e-3))
    return worst


def test_the_fixed_worlds_surprise_bounds_match_the_dynamics():
    b = surprise_bounds(8.0)
    assert b["start"] == pytest.approx(_simulate(0.0, 1.0, 8.0), abs=0.02)
    assert b["reversal"] == pytest.approx(_simulate(8.0, -1.0, -8.0), abs=0.02)
    assert 4.9 < b["start"] < 5.0 and 11.8 < b["reversal"] < 11.9
    assert surprise_bounds(5.0)["reversal"] < b["reversal"]
    with pytest.raises(ValueError, match="speed"):
        surprise_bounds(12.0)


def test_the_stop_distance_is_full_braking_against_the_drag():
    p = MultirotorParams()
    x, v = 0.0, 7.0
    while v > 0:
        v -= (p.max_accel_xy + p.drag_per_s * v) * 1e-4
        x += max(v, 0.0) * 1e-4
    assert stop_distance(7.0) == pytest.approx(x, abs=0.01)
    assert stop_distance(0.0) == 0.0


def test_the_fixed_worlds_run_up_passes_the_start_at_the_worlds_pace():
    pacer = Pacer(GaussianPath(2.0), LIMITS)
    start = np.array([[10.0, 10.0], [0.0, 0.0]])
    pacer.reset(start)
    first = start + np.array([[2.0, 0.0], [0.0, 0.0]])  # drone 1's first move fails
    pacer.set_ahead(np.stack([first + j * (first - start) for j in range(10)], axis=1))
    pts, j0 = pacer.points()
    r, r1, _ = pacer.path.evaluate(pts, j0, np.array([0.0]))
    eased = r1[0, 0, 0]
    pacer.run_up(first)
    pts, j0 = pacer.points()
    assert j0 < 0 and np.allclose(pts[:, -j0], start)  # step 0 is still the start cell
    r, r1, _ = pacer.path.evaluate(pts, j0, np.array([0.0]))
    # straight through the start at one cell per world step, not easing out of it
    assert eased < 1.5 and r1[0, 0] == pytest.approx([2.0, 0.0], abs=1e-4)
    assert np.allclose(r[:, 0], start, atol=1e-4) and np.allclose(r1[1, 0], 0.0)
    pacer.commit(first, pacer.ahead[:, 1:])
    before = [h.copy() for h in pacer.history]
    pacer.run_up(first)  # only before the first step
    assert all(np.array_equal(a, b) for a, b in zip(before, pacer.history, strict=True))


def test_a_falling_pace_cap_brakes_within_the_thrust_budget():
    # under way at 7 m/s when a vehicle falls behind and the lag feedback caps the pace:
    # the profile brakes to the cap within the budget; a cut to the cap in one integration
    # step was a feed-forward of ~500 m/s², which PX4's anti-windup turned into a velocity
    # integrator of ~11 m/s² and a held vehicle 5 m off its cell
    path = GaussianPath(1.3)
    pts = _path([(1, 0)] * 30)[None]
    ds = 0.05
    samples = np.arange(5.0, 30.0 + 1e-9, ds)
    _, r1, r2 = path.evaluate(pts, 0, samples)
    capped = PaceLimits(**{**LIMITS.__dict__, "max_pace": 0.2})
    prof = SpeedProfile(5.0, ds, r1, r2, 3.5, capped, duration=2.0)
    s, v, a = _profile_samples(prof, 2.0).T
    _, q1, q2 = path.evaluate(pts, 0, s)
    need = q2[0] * (v * v)[:, None] + q1[0] * a[:, None] + LIMITS.drag * q1[0] * v[:, None]
    assert np.linalg.norm(need, axis=1).max() <= LIMITS.accel * 1.05
    assert v[1] > 3.3 and v[-1] == pytest.approx(0.2, abs=1e-6)  # braked, then held at the cap


def test_the_acceleration_feed_forward_never_exceeds_what_the_vehicle_can_produce():
    pacer = Pacer(GaussianPath(1.3), LIMITS, accel_gain=1.2, accel_ff_max=11.0)
    line = _path([(1, 0)] * 10 + [(-1, 0)] * 10)  # a reversal at full pace
    pacer.reset(line[:1])
    for k in range(1, 9):
        pacer.commit(line[k : k + 1], line[None, k + 1 : k + 11])
    pacer.s, pacer.pace = 8.0, 4.0
    pacer.ramp(9.0, 0.25)  # the fixed world's reference: no braking for the reversal
    acc = np.array([pacer.setpoints(t)[2][0] for t in np.arange(0.0, 0.25, 0.01)])
    assert np.linalg.norm(acc, axis=1).max() == pytest.approx(11.0, abs=1e-6)  # clipped


def test_a_flying_start_reaches_the_worlds_pace_at_step_zero_within_the_budget():
    lim = LIMITS
    prof = RunUpProfile(4.0, 2.0, lim.accel, lim.drag, lim.jerk)
    ts = np.arange(0.0, prof.duration + 0.5, 0.01)
    s, v, a = np.array([prof.at(t) for t in ts]).T
    assert s[0] == pytest.approx(-prof.steps) and v[0] == 0.0
    # at step 0 at the world's pace (8 m/s), then on at it: the fixed world's ramp
    assert prof.at(prof.duration) == (0.0, 4.0, 0.0)
    assert prof.at(prof.duration - 1e-3)[0] == pytest.approx(-4e-3, abs=1e-4)
    assert prof.at(prof.duration - 1e-3)[1] == pytest.approx(4.0, abs=0.01)
    speed, acc = v * 2.0, a * 2.0  # m/s, m/s²
    assert (np.diff(s) > -1e-12).all()
    assert (acc + lim.drag * speed).max() <= lim.accel + 1e-9  # thrust within the budget
    assert np.abs(np.diff(acc)).max() <= 1.1 * lim.jerk * 0.01  # jerk, both ways
    # the calibrated quad needs 13 m (6.5 cells) and 2.6 s to reach 8 m/s on 90 % thrust
    assert 12.0 < prof.metres < 14.0 and 2.3 < prof.duration < 2.9
    with pytest.raises(ValueError, match="run-up"):
        RunUpProfile(5.0, 2.0, lim.accel, lim.drag, lim.jerk)  # 10 m/s: beyond its top speed


def test_a_shortened_run_up_stands_beyond_its_length():
    pacer = Pacer(GaussianPath(2.0), LIMITS)
    start = np.array([[10.0, 10.0], [40.0, 40.0]])
    pacer.reset(start)
    first = start + np.array([[2.0, 0.0], [0.0, 2.0]])
    pacer.set_ahead(np.stack([first + j * (first - start) for j in range(10)], axis=1))
    pacer.run_up(first, np.array([np.inf, 2.0]), before=6.5)
    pacer.s = -6.5
    pts, j0 = pacer.points()
    r, r1, _ = pacer.path.evaluate(pts, j0, np.array([-6.5, -1.0, 0.0]))
    # the full run-up is straight and exact from where it sets off
    assert np.allclose(r[0, 0], start[0] - [13.0, 0.0], atol=1e-4)
    assert np.allclose(r1[0], [2.0, 0.0], atol=1e-4)
    # the shortened one stands 2 cells back and never goes further
    assert np.allclose(r[1, 0], start[1] - [0.0, 4.0], atol=0.1) and np.linalg.norm(r1[1, 0]) < 0.1
    assert (pts[1, :, 1] >= start[1, 1] - 4.0 - 1e-9).all()
    assert np.allclose(r[0, 2], start[0], atol=1e-4) and np.allclose(
        r1[0, 2], [2.0, 0.0], atol=1e-4
    )
    assert np.linalg.norm(r[1, 2] - start[1]) < 0.5  # its kink, smoothed, passes near it


def test_a_widened_blip_brings_the_curve_that_far_towards_it():
    blip = _path([(0, 0)] * 10 + [(1, 0), (-1, 0)] + [(0, 0)] * 10)  # a step off and back
    run = _path([(1, 0)] * 22)
    for reach, want in ((0.0, 0.307), (0.45, 0.45)):
        for line, straight in ((blip, False), (run, True)):
            pacer = Pacer(GaussianPath(1.3), LIMITS, blip_reach=reach)
            pacer.reset(line[:1])
            for k in range(1, 8):
                pacer.commit(line[k : k + 1], line[None, k + 1 : k + 15])
            r, _, _ = pacer.path.evaluate(*pacer.points(), np.array([11.0]))
            if straight:  # nothing to widen: exact
                assert r[0, 0] == pytest.approx(line[11], abs=1e-5)
            else:  # cells towards the blip at its step
                assert r[0, 0, 0] / 2.0 == pytest.approx(want, abs=0.005)


def test_a_blip_after_a_run_is_reached_as_far_though_the_cells_behind_pull_back():
    # running east into the blip and straight back: the cells behind pull the plain
    # curve back to 0.16 of a cell past the turning cell; widened, it reaches 0.45
    line = _path([(1, 0)] * 10 + [(1, 0), (-1, 0)] + [(0, 0)] * 10)
    for reach, want in ((0.0, 0.16), (0.45, 0.45)):
        pacer = Pacer(GaussianPath(1.3), LIMITS, blip_reach=reach)
        pacer.reset(line[:1])
        for k in range(1, 8):
            pacer.commit(line[k : k + 1], line[None, k + 1 : k + 15])
        r, _, _ = pacer.path.evaluate(*pacer.points(), np.array([11.0]))
        assert (r[0, 0, 0] - line[10, 0]) / 2.0 == pytest.approx(want, abs=0.03)
