"""Heuristic policies that need no training."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ceda.env.types import Action, PatientStatus
from ceda.policies.base import check_seed, episode_uniform, register

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv


@register("random")
class RandomPolicy:
    """Uniform random actions (a floor, not a baseline), drawn per world from its episode
    seed and ``seed`` (:func:`~ceda.policies.base.episode_uniform`): an episode's record
    depends on its seed only, whatever the batch or the workers."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self.seed = check_seed(seed)

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        pass

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        u = episode_uniform(env, self.seed, obs.shape[1:2])
        return (u * len(Action)).astype(np.int64)


def _moves_towards(env: VecDroneDeliveryEnv, target: np.ndarray) -> np.ndarray:
    """Shortest-path first moves from each drone to ``target int[B, N, 2]``; LAND on arrival."""
    s, w = env.state, env.cfg.width
    src = s.pos[..., 1] * w + s.pos[..., 0]
    dst = target[..., 1] * w + target[..., 0]
    actions = np.full(src.shape, int(Action.LAND), dtype=np.int64)
    for graph in {id(g): g for g in env.graphs}.values():
        worlds = np.array([i for i, g in enumerate(env.graphs) if g is graph])
        moves = graph.first_moves(src[worlds].reshape(-1), dst[worlds].reshape(-1))
        sub = actions[worlds]
        flat = sub.reshape(-1)
        flat[moves >= 0] = moves[moves >= 0]
        actions[worlds] = flat.reshape(sub.shape)
    return actions


@register("naive_nnpw")
class NaiveNNPW:
    """Naive Nearest Neighbour with Priority Weighting (paper §5.6): every drone chases
    the active patient maximizing ``w / (d + ε)`` (``d`` the obstacle-aware path length),
    with no coordination and no battery awareness; with none active it flies home and lands."""

    name = "naive_nnpw"

    def __init__(self, eps: float = 1.0) -> None:
        self.eps = eps

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        pass

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        s, w = env.state, env.cfg.width
        b, n = s.pos.shape[:2]
        target = np.broadcast_to(env.zones[None], (b, n, 2)).copy()
        active = s.status == PatientStatus.ACTIVE
        for e in np.flatnonzero(active.any(axis=1)):
            idx = np.flatnonzero(active[e])
            cells = s.roster.cell[e, idx]
            fields = env.graphs[e].distance_fields(cells[:, 1] * w + cells[:, 0])
            d = fields[:, s.pos[e, :, 1] * w + s.pos[e, :, 0]].T  # [N, P]
            score = s.weight[e, idx][None, :] / (d + self.eps)
            target[e] = cells[np.argmax(score, axis=1)]
        return _moves_towards(env, target)


@register("random_targets")
class RandomTargetsPolicy:
    """Uniform random legal target choices, held between events and flown by the shipped
    CEDA policy's executor (``ceda.agents.actions``): what that action space gives with
    no learning at all, the floor the trained network is measured against. The choices are
    drawn per world from its episode seed and ``seed``, as :class:`RandomPolicy`'s."""

    name = "random_targets"

    def __init__(self, seed: int = 0, decide_every: int = 25) -> None:
        self.seed = check_seed(seed)
        self._every = decide_every
        self._space: Any = None
        self._clock: Any = None

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        from ceda.agents.actions import DecisionClock, make_action_space  # no import cycle

        if self._space is None:
            self._space = make_action_space("targets", env.cfg)
            self._clock = DecisionClock(self._every)
        self._space.reset(env, worlds)
        self._clock.reset(worlds)

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        if self._space is None:
            self.reset(env)
        legal = self._space.legal(obs)
        u = episode_uniform(env, self.seed, legal.shape[1:])
        fresh = np.where(legal, u, -1.0).argmax(-1)
        return self._space.to_moves(self._clock.hold(self._clock.due(legal), fresh), env)
