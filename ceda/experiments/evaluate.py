"""Run seeded episodes of any policy through the batched core.

Episode ``i`` of a run with seed ``S`` uses episode seed ``S + i`` whatever the policy and
whatever the number of parallel worlds, so every policy meets the same episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.errors import CedaError
from ceda.policies.base import Policy


def run_episodes(
    policy: Policy,
    config: EnvConfig,
    episodes: int,
    seed: int = 0,
    num_envs: int = 8,
    on_episode: Callable[[int, dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Return the SPEC §5 records of ``episodes`` episodes, ordered by episode index."""
    if episodes < 1:
        raise CedaError(f"episodes = {episodes} must be >= 1")
    if seed < 0:
        raise CedaError(f"seed = {seed} must be >= 0")
    b = min(num_envs, episodes)
    env = VecDroneDeliveryEnv(b, config, seed=[seed + i for i in range(b)], autoreset=False)
    policy.reset(env)
    episode_of = list(range(b))  # episode index each world is playing
    next_episode = b
    records: dict[int, dict[str, Any]] = {}
    obs = env.observations
    # a planner's own per-episode counts (solves, wall-clock failsafes) join its records
    episode_stats = getattr(policy, "episode_stats", None)
    while len(records) < episodes:
        res = env.step(policy.act(obs, env))
        obs = res.obs
        finished = [int(w) for w in np.flatnonzero(res.info["episode_done"])]
        restart_worlds, restart_seeds = [], []
        for w in finished:
            record = res.info["metrics"][w]
            if episode_stats is not None:
                record = {**record, **episode_stats(w)}
            records[episode_of[w]] = record
            if on_episode is not None:
                on_episode(episode_of[w], record)
            if next_episode < episodes:
                episode_of[w] = next_episode
                restart_worlds.append(w)
                restart_seeds.append(seed + next_episode)
                next_episode += 1
        if restart_worlds:
            obs = env.reset_worlds(restart_worlds, restart_seeds)
            policy.reset(env, np.asarray(restart_worlds))
    return [records[i] for i in range(episodes)]


def rollout(
    policy: Policy, config: EnvConfig, episodes: int, seed: int = 0
) -> Iterator[tuple[VecDroneDeliveryEnv, Any, np.ndarray]]:
    """Episodes ``seed + i`` played side by side to their ends, for probes that read the
    world every step: yields ``(env, step result, bool[B] episodes already over)`` after
    each step (a world whose episode is over keeps its last state)."""
    env = VecDroneDeliveryEnv(
        episodes, config, seed=[seed + i for i in range(episodes)], autoreset=False
    )
    policy.reset(env)
    obs, done = env.observations, np.zeros(episodes, bool)
    while not done.all():
        res = env.step(policy.act(obs, env))
        obs = res.obs
        yield env, res, done.copy()
        done |= res.info["episode_done"]
