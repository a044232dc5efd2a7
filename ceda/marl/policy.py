"""A trained TorchRL / BenchMARL policy as a :class:`~ceda.policies.base.Policy`.

``LibraryPolicy(module, config, action_space)`` plays any TensorDict module that maps
``("agents", "observation")`` and ``("agents", "action_mask")`` to ``("agents",
"action")`` in the world, through the same :mod:`ceda.marl.drivers` driver the TorchRL
environment uses, so its episodes are the ones the library trained in, world step for world
step, and it runs in ``run_episodes`` (or ``ceda evaluate``'s harness) beside every other
policy on the evaluation seeds. Actions are deterministic (TorchRL's ``DETERMINISTIC``
exploration type: the mode of a stochastic actor, no ε).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ceda.config import EnvConfig
from ceda.marl.drivers import make_driver

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv


class LibraryPolicy:
    def __init__(
        self,
        module: Any,
        config: EnvConfig,
        action_space: str = "choice",
        name: str = "marl",
        **driver_options: Any,
    ) -> None:
        self.module, self.config, self.name = module, config, name
        self.action_space = action_space
        self.driver_options = driver_options
        self.driver = make_driver(config, action_space, **driver_options)

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        if worlds is None:  # a new batch: a fresh driver (its clocks and caches)
            self.driver = make_driver(env.cfg, self.action_space, **self.driver_options)
        self.driver.reset(env, worlds)

    def _choose(self, obs: np.ndarray, legal: np.ndarray) -> np.ndarray:
        w, n = obs.shape[:2]
        td = TensorDict(
            {
                "agents": TensorDict(
                    {
                        "observation": torch.from_numpy(np.ascontiguousarray(obs)),
                        "action_mask": torch.from_numpy(np.ascontiguousarray(legal)),
                    },
                    batch_size=(w, n),
                )
            },
            batch_size=(w,),
        )
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.module(td)
        return out.get(("agents", "action")).reshape(w, n).numpy().astype(np.int64)

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        return self.driver.act(env, self._choose)
