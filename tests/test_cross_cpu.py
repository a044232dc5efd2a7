"""Episodes recorded on one machine replay exactly on any other.

``tests/data/cross_cpu.json`` holds, recorded once, the world's own outputs for a fixed
action sequence (a digest of every observation, reward and termination bit) and the episode
records of every kind of policy: the schedulers, the routing planners, the random floors
and the shipped networks. Everything here compares **exactly**: the world is NumPy
elementwise arithmetic (its exp is :mod:`ceda.numerics`), the planners search on a counted
budget, and the shipped networks' decisions are an argmax that float32 rounding does not flip
on these episodes. ``make test`` also runs this file under torch's scalar kernels and with
NumPy's SIMD kernels turned off (``tests/kernel_paths.py``), so a result that depends on the
CPU fails here, not on a user's machine. Re-record only when a change is meant to alter them:

    python -m tests.test_cross_cpu --record
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ceda import EnvConfig, VecDroneDeliveryEnv
from ceda.experiments.evaluate import run_episodes
from ceda.policies.resolve import resolve_policy

pytestmark = pytest.mark.float_kernels

RECORDING = Path(__file__).parent / "data" / "cross_cpu.json"
WORLDS = ("baseline", "wide_area", "blackout", "golden_hour")
# (policy, scenario, episodes): each kind of decision maker, on a world where it runs quickly
EPISODES: tuple[tuple[str, str, int], ...] = (
    ("naive_nnpw", "baseline", 2),
    ("smart_edf", "wide_area", 2),
    ("smart_nnpw", "blackout", 2),
    ("random", "baseline", 2),
    ("random_targets", "golden_hour", 2),
    ("vrp", "baseline", 2),
    ("pyvrp", "golden_hour", 2),
    ("oracle", "baseline", 1),
    ("ceda", "wide_area", 2),
    ("ceda-paper", "baseline", 2),
)


def world_digest(scenario: str, steps: int = 120) -> str:
    """sha256 of a world's observations, rewards and ends over ``steps`` seeded random
    moves in 4 worlds (the actions come from integers, the same on every CPU)."""
    env = VecDroneDeliveryEnv(4, EnvConfig.scenario(scenario), seed=7)
    rng = np.random.default_rng(11)
    h = hashlib.sha256(env.observations.tobytes())
    for _ in range(steps):
        res = env.step(rng.integers(0, 5, size=(4, env.cfg.num_drones)))
        for part in (res.obs, res.reward, res.terminated, res.truncated):
            h.update(np.ascontiguousarray(part).tobytes())
        for rec in res.info["metrics"]:
            if rec is not None:
                h.update(json.dumps(rec, sort_keys=True).encode())
    return h.hexdigest()


def episode_records(policy: str, scenario: str, episodes: int) -> list[dict[str, Any]]:
    cfg = EnvConfig.scenario(scenario)
    return run_episodes(resolve_policy(policy, cfg), cfg, episodes, seed=3, num_envs=episodes)


def _key(policy: str, scenario: str) -> str:
    return f"{policy}@{scenario}"


def _recorded() -> dict[str, Any]:
    if not RECORDING.is_file():
        pytest.fail(f"{RECORDING} is missing: python -m tests.test_cross_cpu --record")
    return json.loads(RECORDING.read_text())


@pytest.mark.parametrize("scenario", WORLDS)
def test_the_world_gives_the_recorded_bits(scenario):
    assert world_digest(scenario) == _recorded()["worlds"][scenario]


@pytest.mark.parametrize(("policy", "scenario", "episodes"), EPISODES)
def test_every_kind_of_policy_gives_the_recorded_episodes(policy, scenario, episodes):
    want = _recorded()["episodes"][_key(policy, scenario)]
    got = json.loads(json.dumps(episode_records(policy, scenario, episodes)))
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        diff = {k: (g.get(k), w[k]) for k in w if g.get(k) != w[k]}
        assert not diff, f"episode {i} differs (got, recorded): {diff}"


def _record() -> None:
    from ceda.config import write_text_atomic

    doc = {
        "worlds": {s: world_digest(s) for s in WORLDS},
        "episodes": {_key(p, s): episode_records(p, s, n) for p, s, n in EPISODES},
    }
    write_text_atomic(RECORDING, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"recorded {len(WORLDS)} worlds and {len(EPISODES)} policies in {RECORDING}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--record", action="store_true", help="overwrite the recording")
    if parser.parse_args().record:
        _record()
