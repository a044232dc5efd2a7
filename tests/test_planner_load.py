"""The planners' records do not depend on the machine's load: their search budgets count
work (OR-Tools solutions, PyVRP iterations), and the wall clock is only a failsafe that
these episodes never reach. Run idle, then on one core shared with busy-looping processes
(each solve then takes several times as long: with the former 50 ms OR-Tools limit,
``oracle_ortools`` hit it 12 times in one such run, and its records changed)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest

from ceda import EnvConfig
from ceda.experiments.evaluate import run_episodes
from ceda.policies import make_policy

HOGS = 7  # busy loops sharing the test's core: a solve gets an eighth of it
# (policy, scenario, episodes): short episodes, every OR-Tools and PyVRP planner
CASES = (
    ("vrp", "golden_hour", 3),
    ("pyvrp", "golden_hour", 3),
    ("oracle", "surge", 2),
    ("oracle_ortools", "surge", 2),
)
HORIZON = 200


def play() -> dict[str, list[dict[str, Any]]]:
    out = {}
    for name, scenario, episodes in CASES:
        policy = make_policy(name)
        cfg = EnvConfig.scenario(scenario, horizon=HORIZON)
        out[name] = run_episodes(policy, cfg, episodes, seed=4, num_envs=episodes)
        stats = policy.stats()
        assert stats["solves"] > 0, name
        assert stats["failsafe"] == 0, name  # no wall-clock limit was reached
    return out


@contextlib.contextmanager
def crowded_core(hogs: int) -> Iterator[None]:
    """This process and ``hogs`` busy loops on one core (where affinity can be set;
    elsewhere the loops just run beside it); all undone on exit."""
    pin = hasattr(os, "sched_setaffinity")
    mask = os.sched_getaffinity(0) if pin else set()
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(hogs):
            procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"]))
        if pin:
            core = {min(mask)}
            for p in procs:
                os.sched_setaffinity(p.pid, core)
            os.sched_setaffinity(0, core)
        time.sleep(0.2)  # let them start spinning
        assert all(p.poll() is None for p in procs)
        yield
    finally:
        if pin:
            os.sched_setaffinity(0, mask)
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def test_records_are_the_same_idle_and_under_load():
    idle = play()
    with crowded_core(HOGS):
        loaded = play()
    for name in idle:
        assert loaded[name] == idle[name], name


@pytest.mark.parametrize("name", ["vrp", "pyvrp", "oracle"])
def test_every_episode_counts_its_solves_and_failsafe_stops(name):
    cfg = EnvConfig.scenario("golden_hour", horizon=60)
    policy = make_policy(name)
    (record,) = run_episodes(policy, cfg, 1, seed=0, num_envs=1)
    counts = policy.episode_stats(0)
    assert counts == {"planner_solves": policy.stats()["solves"], "planner_failsafe": 0}
    assert counts["planner_solves"] > 0
    # the record says whether the episode depended on the clock
    assert record["planner_failsafe"] == 0 and record["planner_solves"] == counts["planner_solves"]
