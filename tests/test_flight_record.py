"""`ceda fly` writes its record on every run path (issue 28): completed, aborted (a
failsafe, here before any tick, with ``--bound``) and interrupted (SIGINT, as a terminal's
Ctrl-C, and a KeyboardInterrupt), each episode with its status and the world's record at
the last executed step."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ceda.cli.main import app
from ceda.config import EnvConfig
from ceda.flight import Coordinator
from ceda.flight.vehicle import SimMultirotor
from tests.conftest import unflown_record

runner = CliRunner()
FIGURES = ("trajectories", "tracking_error", "conditions")


def _fly(out: Path, *extra: str):
    args = ["fly", "--policy", "smart_edf", "--episodes", "1", "--seed", "2", "--out", str(out)]
    return runner.invoke(app, [*args, *extra])


def _written(out: Path) -> dict:
    for name in FIGURES:
        assert (out / f"flight_{name}.png").stat().st_size > 5000, name
    return json.loads((out / "flight.json").read_text())


def test_a_completed_run_writes_its_record_and_counts_delivered_of_spawned(tmp_path):
    result = _fly(tmp_path, "--max-ticks", "60", "--sync-tolerance", "0")
    assert result.exit_code == 0, result.output
    data = _written(tmp_path)
    assert data["status"] == "completed" and data["conditions_not_flown"] == []
    ep = data["conditions"]["nominal"]["episodes"][0]
    assert ep["status"] == "completed" and ep["overruns"] == 0  # the simulated clock
    # the progress line counts deliveries against the patients that appeared
    want = f"delivered {ep['delivered']} of {ep['spawned']} spawned (roster 8)"
    assert want in result.output, result.output


def test_an_aborted_run_without_ticks_writes_its_record_and_the_bound_says_na(
    tmp_path, monkeypatch
):
    # PX4 refuses offboard: the failsafe lands both before the world's first tick
    monkeypatch.setattr(
        SimMultirotor, "start_offboard", lambda self: (False, "no recent offboard setpoint")
    )
    result = _fly(tmp_path, "--bound", "--sync-tolerance", "0")
    assert result.exit_code == 1, result.output
    assert "tracking lower bound (mean, certified) n/a" in result.output
    assert "tracking mean/max n/a" in result.output and "ABORTED" in result.output
    data = _written(tmp_path)
    assert data["status"] == "aborted"
    ep = data["conditions"]["nominal"]["episodes"][0]
    assert ep["status"] == "aborted" and ep["ticks"] == 0 and ep["tracking_max_m"] is None
    assert ep["failsafes"][0]["kind"] == "offboard_rejected"
    assert ep["steps"] == 0 and ep["delivered"] == 0  # the world as it stood: not stepped
    assert data["tracking_bound"]["nominal"] == {
        "mean_dual_m": None,
        "mean_primal_m": None,
        "episodes": 0,
    }


def _interrupt_at(monkeypatch, tick: int, interrupt) -> None:
    """``interrupt()`` once the closed loop has recorded ``tick`` ticks."""
    record = Coordinator._record_tick_end

    def at_tick(self, tels, loop) -> None:
        record(self, tels, loop)
        if self._log.ticks == tick:
            interrupt()

    monkeypatch.setattr(Coordinator, "_record_tick_end", at_tick)


def _sigint() -> None:
    os.kill(os.getpid(), signal.SIGINT)  # what a terminal's Ctrl-C sends


def _keyboard_interrupt() -> None:
    raise KeyboardInterrupt  # a second Ctrl-C, or a platform without loop signal handlers


@pytest.mark.parametrize("interrupt", [_sigint, _keyboard_interrupt], ids=["sigint", "raised"])
def test_an_interrupted_run_writes_the_record_of_its_last_executed_step(
    tmp_path, monkeypatch, interrupt
):
    _interrupt_at(monkeypatch, 25, interrupt)
    result = _fly(tmp_path, "--sync-tolerance", "0", "--trajectories")
    assert result.exit_code == 130, result.output
    assert "drone 0 on the ground, disarmed" in result.output
    data = _written(tmp_path)
    assert data["status"] == "interrupted"
    ep = data["conditions"]["nominal"]["episodes"][0]
    assert ep["status"] == "interrupted" and ep["aborted"] == "interrupted"
    assert 25 <= ep["ticks"] <= 26 and ep["vehicles_down"] == [True, True]
    # the world's record at the step the vehicles executed last, not the lookahead's
    executed = int(np.load(tmp_path / "trajectories.npz")["nominal/0/env_step"][-1])
    assert 20 <= executed <= ep["ticks"]
    record = unflown_record(EnvConfig(), 2, executed)
    assert {k: ep[k] for k in record} == json.loads(json.dumps(record))
