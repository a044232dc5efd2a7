"""Counter-based random numbers for the step.

Each world draws its in-step randomness (move failures, hazard placement) as a pure hash
of ``(episode key, step, drone, stream)``. A world's draws therefore never depend on how
many other worlds share its batch, so B batched worlds and B single worlds with the same
episode keys are bit-identical, without a Python loop over per-world generators.
"""

from __future__ import annotations

import numpy as np

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)

# stream identifiers (kept distinct so draws of different purposes never coincide)
STREAM_SIGNAL = 1
STREAM_WIND = 2
STREAM_HAZARD = 3
STREAM_MESSAGE = 4


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser: a bijective avalanche on uint64 (wrap-around arithmetic)."""
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def hash_u64(key: np.ndarray, *counters: np.ndarray | int) -> np.ndarray:
    """Hash a uint64 key with integer counters (broadcasting) to uint64."""
    with np.errstate(over="ignore"):
        z = np.asarray(key, dtype=np.uint64)
        for c in counters:
            z = _mix(z + _GOLDEN + np.asarray(c, dtype=np.uint64))
        return z


def uniform(key: np.ndarray, *counters: np.ndarray | int) -> np.ndarray:
    """Uniform floats in [0, 1) (53 bits) from a key and counters (broadcasting)."""
    return (hash_u64(key, *counters) >> np.uint64(11)).astype(np.float64) * (1.0 / 2**53)


def episode_key(rng: np.random.Generator) -> np.uint64:
    """Draw the 64-bit key of a new episode from the world's seeded generator."""
    return np.uint64(rng.integers(0, 2**63, dtype=np.int64))
