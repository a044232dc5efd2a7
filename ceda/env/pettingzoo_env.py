"""PettingZoo ``ParallelEnv`` over the batched core with one world.

Agents are ``drone_0 … drone_{N-1}``. A landed drone stays among ``agents`` until the
episode ends (its action is ignored, its observation frozen, flagged landed); then every
agent is terminated (all landed or a battery empty) or truncated (the horizon) at once.
``infos[agent]["reward_terms"]`` holds every reward term; on the last step
``infos[agent]["metrics"]`` holds the SPEC §5 episode record.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import parallel_to_aec

from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.observation import joint_observations
from ceda.env.types import NUM_ACTIONS
from ceda.errors import CedaError


class DroneDeliveryEnv(ParallelEnv):
    metadata: ClassVar[dict[str, Any]] = {
        "name": "ceda_drone_delivery_v0",
        "render_modes": ["human", "rgb_array", "ansi"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise CedaError(
                f"render_mode = {render_mode!r} is not supported: "
                "choose 'human', 'rgb_array', 'ansi' or None"
            )
        self.config = config if config is not None else EnvConfig()
        self.render_mode = render_mode
        self.core = VecDroneDeliveryEnv(1, self.config, seed=0, autoreset=False)
        n, d = self.config.num_drones, self.config.obs_dim
        self.possible_agents = [f"drone_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        # spaces are cached: the API test requires the same object on every call
        self._obs_space = {
            a: spaces.Box(-1.0, 1.0, shape=(d,), dtype=np.float32) for a in self.possible_agents
        }
        self._act_space = {a: spaces.Discrete(NUM_ACTIONS) for a in self.possible_agents}
        self.state_space = spaces.Box(-1.0, 1.0, shape=(n * d,), dtype=np.float32)
        self._obs = np.zeros((1, n, d), dtype=np.float32)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        # no reset options are defined (the world is set by the config); like Gymnasium
        # environments, unknown options are ignored
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        self._obs, _ = self.core.reset(seed=[int(seed)])
        self.agents = list(self.possible_agents)
        obs = {a: self._obs[0, i] for a, i in self._index.items()}
        return obs, {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise CedaError("step() called on a finished episode: call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise CedaError(f"no action given for {missing}: every live agent needs one")
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise CedaError(f"unknown agents {unknown}: agents are {self.possible_agents}")
        a = np.array([[int(actions[agent]) for agent in self.possible_agents]], dtype=np.int64)
        res = self.core.step(a)
        self._obs = res.obs if not res.info["episode_done"][0] else res.info["final_obs"]
        terminated = bool(res.terminated[0])
        truncated = bool(res.truncated[0])
        terms = res.info["reward_terms"]
        landed = self.core.state.landed[0]
        obs, rewards, terms_d, truncs, infos = {}, {}, {}, {}, {}
        for agent in self.agents:
            i = self._index[agent]
            obs[agent] = self._obs[0, i]
            rewards[agent] = float(res.reward[0, i])
            terms_d[agent] = terminated
            truncs[agent] = truncated
            infos[agent] = {
                "reward_terms": {k: float(v[0, i]) for k, v in terms.items()},
                "landed": bool(landed[i]),
            }
            if res.info["metrics"][0] is not None:
                infos[agent]["metrics"] = res.info["metrics"][0]
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms_d, truncs, infos

    def state(self) -> np.ndarray:
        """Global state: the joint input of drone 0, ``[o_0, …, o_{N-1}]``."""
        return joint_observations(self._obs)[0, 0].copy()

    def render(self) -> np.ndarray | str | None:
        if self.render_mode is None:
            return None
        if self.render_mode == "human":  # the text map, printed to the terminal
            print(self.core.render("ansi"), end="")
            return None
        return self.core.render(self.render_mode)

    def close(self) -> None:
        pass


def parallel_env(
    config: EnvConfig | None = None, render_mode: str | None = None, **kwargs: Any
) -> DroneDeliveryEnv:
    """The PettingZoo parallel environment; keyword arguments override config fields."""
    cfg = config if config is not None else EnvConfig()
    if kwargs:
        from ceda.config import apply_overrides

        cfg = apply_overrides(cfg, kwargs)
    return DroneDeliveryEnv(cfg, render_mode=render_mode)


def env(config: EnvConfig | None = None, render_mode: str | None = None, **kwargs: Any) -> Any:
    """The AEC form (PettingZoo's ``parallel_to_aec``) for tools that need it."""
    return parallel_to_aec(parallel_env(config, render_mode=render_mode, **kwargs))
