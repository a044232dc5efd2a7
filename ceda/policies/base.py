"""The one policy interface every controller implements, and the registry of names."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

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


_REGISTRY: dict[str, Callable[..., Policy]] = {}


def register(name: str) -> Callable[[Callable[..., Policy]], Callable[..., Policy]]:
    def deco(factory: Callable[..., Policy]) -> Callable[..., Policy]:
        _REGISTRY[name] = factory
        return factory

    return deco


def available() -> list[str]:
    return sorted(_REGISTRY)


def make_policy(name: str, **kwargs: object) -> Policy:
    if name not in _REGISTRY:
        raise CedaError(f"policy {name!r} is unknown: choose one of {', '.join(available())}")
    return _REGISTRY[name](**kwargs)
