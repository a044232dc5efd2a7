"""``ceda train-set`` killed with SIGKILL, then ``--resume`` (issue 24, item 7).

A real ``ceda train-set`` process is frozen (SIGSTOP) at a moment when its episode log
holds rows written after its last checkpoint, killed with SIGKILL there, and resumed:
the resumed run must cut its logs back to the checkpoint and continue from it, so no
round and no episode appears twice. Checkpoints come only from the wall-time rule there
(``--eval-every`` is beyond the run), so the test also shows that rule at work. One
episode a round keeps its rounds short (before its replay fills, no updates slow them);
the in-process tests below play two a round on tiny networks.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ceda.agents.checkpoint import load_checkpoint

NUM_ENVS = 1


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _train_set(out: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "ceda.cli.main", "train-set", "--out", str(out), *args]


# tiny: 1 episode a round, 1 validation episode per scenario, at the end only
TINY = ("--num-envs", str(NUM_ENVS), "--eval-episodes", "1", "--eval-every", "1000", "--quiet")


def _kill_after_a_checkpoint_with_rows_past_it(proc: subprocess.Popen, out: Path) -> dict:
    """Freeze the run until its log holds episodes its checkpoint does not; SIGKILL it
    there. Returns the checkpoint's counters."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(0.05)
        os.kill(proc.pid, signal.SIGSTOP)  # a still picture: checkpoint and log agree
        try:
            if (out / "checkpoint.pt").is_file() and (out / "episodes.csv").is_file():
                counters = load_checkpoint(out / "checkpoint.pt")["counters"]
                if len(_rows(out / "episodes.csv")) > counters["episodes"]:
                    os.kill(proc.pid, signal.SIGKILL)
                    proc.wait(30)
                    return counters
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)
    proc.kill()
    pytest.fail("no moment with rows past a checkpoint within 120 s")


def test_kill_9_then_resume_neither_loses_the_checkpoint_nor_repeats_rounds(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # a checkpoint at the end of the first round 2.4 s after the last (the wall-time rule),
    # a few rounds apart
    first = _train_set(out, *TINY, "--rounds", "40", "--checkpoint-minutes", "0.04")
    proc = subprocess.Popen(first, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        ck = _kill_after_a_checkpoint_with_rows_past_it(proc, out)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    before = _rows(out / "episodes.csv")
    assert ck["rounds_done"] >= 1 and ck["episodes"] == NUM_ENVS * ck["rounds_done"]
    assert len(before) > ck["episodes"]  # the rows a kill leaves past the checkpoint
    saved = json.loads((out / "config.json").read_text())
    assert saved["checkpoint_minutes"] == 0.04  # carried in the run's config

    rounds = ck["rounds_done"] + 2
    resumed = subprocess.run(
        _train_set(out, "--resume", "--quiet", "--rounds", str(rounds)),
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"{rounds} rounds, {NUM_ENVS * rounds} episodes" in resumed.stdout

    rows = _rows(out / "episodes.csv")
    # the checkpoint's rows are kept as they were, the rest played again once
    assert rows[: ck["episodes"]] == before[: ck["episodes"]]
    assert [int(r["round"]) for r in rows] == list(range(1, rounds + 1))
    # each row its own episode number, counted on across the resume
    assert [int(r["episode"]) for r in rows] == list(range(NUM_ENVS * rounds))
    # and each round its own training seeds (round r: 10^9 + 10^3 (r - 1) + i)
    for r in range(1, rounds + 1):
        seeds = {int(row["seed"]) for row in rows if int(row["round"]) == r}
        assert seeds == {10**9 + 10**3 * (r - 1) + i for i in range(NUM_ENVS)}
    evals = [int(r["round"]) for r in _rows(out / "eval.csv")]
    assert evals == [rounds]  # the one evaluation, at the end
    final = load_checkpoint(out / "checkpoint.pt")
    assert final["counters"]["rounds_done"] == rounds
    assert final["config"]["checkpoint_minutes"] == 0.04


@pytest.fixture
def tiny(monkeypatch):
    """A tiny token-set run (as in tests/test_set_policy.py), validated on baseline only."""
    import ceda.agents.set_train as st
    from tests.test_set_policy import tiny_set_config

    monkeypatch.setattr(st, "VALIDATION", ("baseline",))
    return tiny_set_config()


def test_resume_cuts_the_logs_back_to_the_checkpoint(tmp_path, tiny):
    """What a kill between the logs and the checkpoint leaves (rows past it) is dropped;
    every row has its own episode number and its training seed."""
    import dataclasses

    from ceda.agents.set_train import train_set

    out = tmp_path / "run"
    train_set(tiny, out)
    ep, ev = out / "episodes.csv", out / "eval.csv"
    kept = ep.read_text()
    # as if round 3 had been logged and evaluated when the kill came
    with ep.open("a") as fh:
        fh.write(kept.splitlines()[-1].replace("2,3,", "3,4,", 1) + "\n")
        fh.write("3,5,torn")  # a row cut mid-write
    with ev.open("a") as fh:
        fh.write("3,-7,1.0,0.5,0.5\n")  # updates -7: no real row's
    train_set(dataclasses.replace(tiny, rounds=3), out, resume=True)
    rows = _rows(ep)
    assert ep.read_text().startswith(kept)
    assert [int(r["round"]) for r in rows] == [1, 1, 2, 2, 3, 3]
    assert [int(r["episode"]) for r in rows] == list(range(6))
    for r in (1, 2, 3):
        seeds = {int(row["seed"]) for row in rows if int(row["round"]) == r}
        assert seeds == {10**9 + 10**3 * (r - 1), 10**9 + 10**3 * (r - 1) + 1}
    assert [int(r["round"]) for r in _rows(ev)] == [2, 3]
    assert all(r["updates"] != "-7" for r in _rows(ev))


@pytest.mark.parametrize(("minutes", "at"), [(1e-9, [1, 2, 3]), (60.0, [2, 3])])
def test_a_checkpoint_comes_every_checkpoint_minutes(tmp_path, tiny, monkeypatch, minutes, at):
    """Between evaluations (every 2 rounds here), a checkpoint once checkpoint_minutes of
    wall time have passed since the last, at a round's end, without an evaluation."""
    import dataclasses

    import ceda.agents.set_train as st

    saved: list[int] = []
    real = st.save_checkpoint

    def spy(path, payload):
        if Path(path).name == "checkpoint.pt":
            saved.append(payload["counters"]["rounds_done"])
        real(path, payload)

    monkeypatch.setattr(st, "save_checkpoint", spy)
    cfg = dataclasses.replace(tiny, rounds=3, checkpoint_minutes=minutes)
    st.train_set(cfg, tmp_path / "run")
    assert saved == at
    assert [int(r["round"]) for r in _rows(tmp_path / "run" / "eval.csv")] == [2, 3]
    saved_cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved_cfg["checkpoint_minutes"] == minutes


def test_an_old_config_json_still_resumes(tmp_path, monkeypatch):
    """A run folder of an older ceda: no checkpoint_minutes (the default applies), and the
    "minutes": NaN that --minutes nan once saved (replaced by --minutes on resume)."""
    from dataclasses import asdict

    from typer.testing import CliRunner

    import ceda.agents.set_train as st
    from ceda.cli.main import app

    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    old = asdict(st.SetTrainConfig())
    del old["checkpoint_minutes"]
    old["minutes"] = float("nan")
    (run / "config.json").write_text(json.dumps(old))
    seen = {}

    def fake_train_set(cfg, out, resume=False, quiet=True):
        seen.update(cfg=cfg, resume=resume)
        return st.SetCounters(rounds_done=1)

    monkeypatch.setattr(st, "train_set", fake_train_set)
    result = CliRunner().invoke(app, ["train-set", "--out", str(run), "--resume", "--minutes", "3"])
    assert result.exit_code == 0, result.output
    cfg = seen["cfg"]
    assert seen["resume"] and cfg.minutes == 3.0
    assert cfg.checkpoint_minutes == st.SetTrainConfig().checkpoint_minutes
    result = CliRunner().invoke(
        app, ["train-set", "--out", str(run), "--resume", "--checkpoint-minutes", "0.5"]
    )
    assert result.exit_code == 0, result.output
    assert seen["cfg"].checkpoint_minutes == 0.5
