"""The one policy interface every controller implements, and the registry of names."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from ceda import rng as crng
from ceda.errors import CedaError

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv


@runtime_checkable
class Policy(Protocol):
    """Acts on a batched environment: observations ``float32[B, N, D]`` plus the public
    world state (``env.state``) for planners; returns actions ``int64[B, N]``."""

    name: str

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        """Called after the environment reset (``worlds``: only these worlds restarted)."""

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray: ...


# the policies' counter-based stream, apart from the world's own (ceda.rng: 1-4)
STREAM_POLICY = 101


def check_seed(seed: object) -> int:
    """A policy's seed: an integer >= 0."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CedaError(f"seed = {seed!r} must be an integer >= 0")
    return int(seed)


def episode_uniform(env: VecDroneDeliveryEnv, seed: int, shape: tuple[int, ...]) -> np.ndarray:
    """A policy's random draws for this step: uniform floats in [0, 1) of shape
    ``[B, *shape]``, a pure hash of each world's episode key (drawn from its episode seed),
    its step, the policy's ``seed`` and the index (:mod:`ceda.rng`). A world's draws
    therefore depend on its episode seed only, never on the batch, the world's position
    in it or the worker that plays it; restarting a world restarts its stream."""
    s = env.state
    lead = (slice(None),) + (None,) * len(shape)
    index = np.arange(int(np.prod(shape)), dtype=np.uint64).reshape(shape)
    return crng.uniform(s.key[lead], s.t[lead], STREAM_POLICY, seed, index)


_REGISTRY: dict[str, Callable[..., Policy]] = {}
# what a policy reads beyond the config's constants: which comparisons are fair
READS = {
    "state": "the current state only",
    "spawn": "the current state and the public spawn process",
    "roster": "the full roster, future patients included (clairvoyant)",
}
_READS: dict[str, str] = {}


def register(
    name: str, reads: str = "state"
) -> Callable[[Callable[..., Policy]], Callable[..., Policy]]:
    """Register ``name``; ``reads`` is a key of :data:`READS`."""
    if reads not in READS:
        raise ValueError(f"reads = {reads!r} is unknown: choose one of {', '.join(READS)}")

    def deco(factory: Callable[..., Policy]) -> Callable[..., Policy]:
        _REGISTRY[name] = factory
        _READS[name] = reads
        return factory

    return deco


def available() -> list[str]:
    return sorted(_REGISTRY)


def make_policy(name: str, **kwargs: object) -> Policy:
    if name not in _REGISTRY:
        raise CedaError(f"policy {name!r} is unknown: choose one of {', '.join(available())}")
    return _REGISTRY[name](**kwargs)


def reads(name: str) -> str:
    """What registered policy ``name`` reads (a key of :data:`READS`)."""
    if name not in _READS:
        raise CedaError(f"policy {name!r} is unknown: choose one of {', '.join(available())}")
    return _READS[name]
