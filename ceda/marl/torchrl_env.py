"""A native TorchRL ``EnvBase`` over the batched core (needs the ``[marl]`` extra).

``CedaTorchEnv(config, num_envs, action_space)`` holds one
:class:`~ceda.env.core.VecDroneDeliveryEnv` of ``num_envs`` worlds and steps them with one
call: there is no per-world Python loop and no PettingZoo layer in between. Its batch
size is ``[num_envs]``; the drones are one group ``"agents"`` (TorchRL's MARL
convention), so a step's tensordict holds

* ``("agents", "observation")`` ``float32[B, N, D]`` and ``("agents", "action_mask")``
  ``bool[B, N, A]`` (what :mod:`ceda.marl.drivers` describes for each action space);
* ``("agents", "action")`` ``int64[B, N]`` (categorical);
* ``("agents", "reward")`` ``float32[B, N, 1]``: the world's per-drone reward (SPEC §4), in
  the choice space summed over the world steps the choice was held;
* ``done``, ``terminated`` (all drones landed or a battery empty) and ``truncated`` (the
  horizon) ``bool[B, 1]``: the drones of a world end together (a landed drone stays in
  the episode, its actions ignored);
* ``world_steps`` ``int64[B, 1]``: world steps the step took (1 in the primitive space), so
  a budget can be counted in world steps whatever the action space.

Episode seeds: after ``set_seed(s)`` (or ``seed=s``) the episodes the env starts get the
seeds ``s, s + 1, s + 2, …`` in the order they start (worlds by index at each reset), and
episode seed ``e`` is the world ``VecDroneDeliveryEnv`` plays for ``reset(seed=[e])``:
the first ``B`` episodes are those of ``VecDroneDeliveryEnv(B, config, seed=[s, …,
s + B − 1])``, and the records of :meth:`episode_records` can be compared with any
policy's run on the same seeds (``ceda evaluate --seed s``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.errors import CedaError
from ceda.marl.drivers import make_driver


def random_legal(seed: int):
    """A TorchRL policy that picks uniformly among each drone's legal actions (seeded):
    the floor for rollouts, benchmarks and budget guesses."""
    gen = torch.Generator().manual_seed(seed)

    def policy(td: TensorDictBase) -> TensorDictBase:
        mask = td.get(("agents", "action_mask"))
        u = torch.rand(mask.shape, generator=gen).masked_fill(~mask, -1.0)
        td.set(("agents", "action"), u.argmax(-1))
        return td

    return policy


class CedaTorchEnv(EnvBase):
    """``num_envs`` worlds of ``config`` as one batched TorchRL environment."""

    def __init__(
        self,
        config: EnvConfig | None = None,
        num_envs: int = 1,
        action_space: str = "choice",
        seed: int | None = None,
        device: Any = "cpu",
        **driver_options: Any,
    ) -> None:
        """``driver_options``: ``decide_every``, ``calm_stages``, ``home_waits`` (choice)
        or ``mask_actions`` (primitive), as :mod:`ceda.marl.drivers` defines them."""
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise CedaError(f"num_envs = {num_envs!r} must be an integer >= 1")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config = cfg = config if config is not None else EnvConfig()
        self.action_space_name = action_space
        self.driver = make_driver(cfg, action_space, **driver_options)
        self.core = VecDroneDeliveryEnv(num_envs, cfg, seed=0, autoreset=False)
        self.num_drones = n = cfg.num_drones
        self.group_map = {"agents": [f"drone_{i}" for i in range(n)]}
        self._next_seed = 0
        self._over = np.ones(num_envs, bool)  # worlds whose episode has ended
        self._episode_seed = np.full(num_envs, -1, np.int64)
        self._records: dict[int, dict[str, Any]] = {}  # episode seed -> SPEC §5 record
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ specs

    def _make_specs(self) -> None:
        b, n = self.batch_size[0], self.num_drones
        a, d = self.driver.n_actions, self.driver.obs_dim
        dev = self.device
        self.observation_spec = Composite(
            agents=Composite(
                observation=Unbounded((b, n, d), dtype=torch.float32, device=dev),
                action_mask=Categorical(2, (b, n, a), dtype=torch.bool, device=dev),
                shape=(b, n),
            ),
            world_steps=Unbounded((b, 1), dtype=torch.int64, device=dev),
            shape=(b,),
        )
        self.action_spec = Composite(
            agents=Composite(
                action=Categorical(a, (b, n), dtype=torch.int64, device=dev), shape=(b, n)
            ),
            shape=(b,),
        )
        self.reward_spec = Composite(
            agents=Composite(
                reward=Unbounded((b, n, 1), dtype=torch.float32, device=dev), shape=(b, n)
            ),
            shape=(b,),
        )
        flag = Categorical(2, (b, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(b,)
        )

    # ------------------------------------------------------------------ EnvBase

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        if int(seed) < 0:
            raise CedaError(f"seed = {seed!r} must be non-negative")
        self._next_seed = int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        b = self.batch_size[0]
        mask = None if tensordict is None else tensordict.get("_reset", None)
        worlds = np.arange(b) if mask is None else np.flatnonzero(mask.reshape(b).cpu().numpy())
        seeds = list(range(self._next_seed, self._next_seed + len(worlds)))
        self._next_seed += len(worlds)
        self.core.reset_worlds(worlds.tolist(), seeds)
        every = len(worlds) == b
        self.driver.reset(self.core, None if every else worlds)
        started = np.zeros(b, bool)
        started[worlds] = True
        self.driver.begin(self.core, started)
        self._over[worlds] = False
        self._episode_seed[worlds] = seeds
        zeros = np.zeros(b, bool)
        return self._output(np.zeros((b, 1), np.int64), zeros, zeros)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        b, n = self.batch_size[0], self.num_drones
        action = tensordict.get(("agents", "action")).reshape(b, n).cpu().numpy()
        live = ~self._over
        if not live.any():
            raise CedaError("step() called with every episode over: reset the env first")
        reward, res, steps = self.driver.advance(self.core, action.astype(np.int64), live)
        terminated, truncated = res.terminated & live, res.truncated & live
        for w in np.flatnonzero(terminated | truncated):
            self._records[int(self._episode_seed[w])] = res.info["metrics"][w]
        # a world whose episode was already over stays over until it is reset
        self._over |= terminated | truncated
        out = self._output(steps[:, None], terminated | (~live), truncated)
        out.set(
            ("agents", "reward"),
            torch.as_tensor(reward[..., None], dtype=torch.float32, device=self.device),
        )
        return out

    def _output(self, steps: np.ndarray, terminated: np.ndarray, truncated: np.ndarray):
        obs, legal = self.driver.observe(self.core)
        b, n = self.batch_size[0], self.num_drones
        dev = self.device
        agents = TensorDict(
            {
                "observation": torch.as_tensor(obs, device=dev),
                "action_mask": torch.as_tensor(legal, device=dev),
            },
            batch_size=(b, n),
            device=dev,
        )
        term = torch.as_tensor(terminated.reshape(b, 1), device=dev)
        trunc = torch.as_tensor(truncated.reshape(b, 1), device=dev)
        return TensorDict(
            {
                "agents": agents,
                "world_steps": torch.as_tensor(steps, device=dev),
                "done": term | trunc,
                "terminated": term,
                "truncated": trunc,
            },
            batch_size=(b,),
            device=dev,
        )

    # ------------------------------------------------------------------ records

    def episode_records(self) -> dict[int, dict[str, Any]]:
        """The SPEC §5 record of every episode that ended, by episode seed."""
        return dict(self._records)

    @property
    def episode_seeds(self) -> np.ndarray:
        """``int64[B]``: the seed of the episode each world plays (or last played)."""
        return self._episode_seed.copy()

    @property
    def illegal_choices(self) -> int:
        """Illegal choices flown as hold since the env was made (choice space)."""
        return self.driver.illegal
