"""The multirotor model replays recorded PX4 SITL responses (tests/data/px4_sih_responses.json:
PX4 1.17-alpha, SIH quad-X, offboard position setpoints at 4 Hz through MAVSDK) and must
reproduce PX4's error, lag, peak speed, overshoot and timing within stated tolerances."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from ceda.flight.calibration import compare, load_compact, metrics, replay
from ceda.flight.vehicle import MultirotorParams

DATA = Path(__file__).parent / "data" / "px4_sih_responses.json"

# Tolerances (docs/flight.md, "Calibration"): PX4's own repeatability sets the scale: its
# hover wander is 0.35 m on average (0.73 m max), and its two 2 m steps (north, east)
# differ by 0.58 s in rise time and 0.21 m in overshoot.
TOLERANCE = {
    "err_mean": ("m", 0.75, 0.10),  # (unit, absolute, relative): the larger one applies
    "err_p95": ("m", 0.75, 0.10),
    "err_max": ("m", 0.75, 0.10),
    "lag": ("m", 0.75, 0.10),
    "overshoot": ("m", 0.50, 0.0),
    "delay_10": ("s", 0.25, 0.0),
    "rise": ("s", 0.50, 0.0),
    "peak_speed": ("m/s", 0.40, 0.0),
    "speed_last": ("m/s", 0.40, 0.0),
}


@pytest.fixture(scope="module")
def experiments():
    return load_compact(DATA)


def _violations(experiments, params=None) -> list[str]:
    bad = []
    for row in compare(experiments, params):
        _, absolute, relative = TOLERANCE[row["metric"]]
        allowed = max(absolute, relative * abs(row["px4"]))
        if not abs(row["diff"]) <= allowed:
            bad.append(
                f"{row['experiment']} {row['metric']}: PX4 {row['px4']:.2f}, "
                f"model {row['model']:.2f} (allowed ±{allowed:.2f})"
            )
    return bad


def test_the_recording_covers_steps_and_4hz_staircases(experiments):
    kinds = {ex.name: ex.kind for ex in experiments}
    assert len(kinds) == 9 and sum(k == "step" for k in kinds.values()) == 3
    for ex in experiments:
        assert ex.setpoints.shape[1] == 5 and len(ex.setpoints) >= 1
        # the measurement code, run on PX4's own trace (thinned to 10 Hz in the file),
        # gives the recording's own numbers (summary.json, from the 50 Hz trace)
        m = metrics(ex, ex.measured)
        for key, value in ex.recorded.items():
            if value is not None:
                assert m[key] == pytest.approx(value, abs=0.25), (ex.name, key)
    stair = next(ex for ex in experiments if ex.name == "d_stair_ff0")
    steps = stair.setpoints[1:, 1] - stair.setpoints[:-1, 1]
    assert (abs(steps[:-1] - 2.0) < 1e-6).sum() >= 18  # +2 m every tick


def test_model_reproduces_px4_within_tolerances(experiments):
    bad = _violations(experiments)
    assert not bad, "\n".join(bad)


def test_the_check_can_fail(experiments):
    # the model before calibration: no drag, no response delay, a stiff attitude
    old = replace(MultirotorParams(), drag_per_s=0.0, response_delay_s=0.0, tilt_tau_s=0.0)
    assert len(_violations(experiments, old)) > 10


def test_replay_follows_the_recorded_setpoints(experiments):
    ex = next(ex for ex in experiments if ex.name == "b_step10N")
    trace = replay(ex)
    assert trace[0, 3] == pytest.approx(ex.start[0])
    assert trace[-1, 0] == pytest.approx(ex.t_end, abs=MultirotorParams().dt)
    # the vehicle ends near the final setpoint, and its speed stays under the drag limit
    final = ex.setpoints[-1, 1:3]
    assert math.hypot(trace[-1, 3] - final[0], trace[-1, 4] - final[1]) < 1.0
    assert (abs(trace[:, 5]) < MultirotorParams().top_speed_xy).all()
