"""The trained CEDA network as a :class:`~ceda.policies.base.Policy`.

``centralized``: drone i acts on its joint input ``[o_i, o_{i+1}, …]`` (as in training).
``decentralized``: drone i acts on its own observation plus, for every partner, the last
observation it received from that partner. Each step a partner's message arrives unless
the sender or the receiver is in a low-signal cell and the message is lost (probability
``p_fail``, drawn from the counter-based stream ``STREAM_MESSAGE``, so runs are
reproducible); a lost message leaves the stale copy. At reset every drone knows every
partner's first observation (the fleet's pre-flight briefing at the start cells).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch

from ceda import rng as crng
from ceda.agents.actions import ACTION_SPACES, DecisionClock, make_action_space, num_outputs
from ceda.agents.checkpoint import check_signature, load_checkpoint, signature
from ceda.agents.features import GuidanceFeatures, extra_dim, make_features
from ceda.agents.masking import masked
from ceda.agents.network import QNetwork
from ceda.config import EnvConfig
from ceda.env.observation import ObservationLayout, joint_observations
from ceda.errors import CedaError

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

Execution = Literal["centralized", "decentralized"]
EXECUTIONS = ("centralized", "decentralized")


def delivered_messages(env: VecDroneDeliveryEnv) -> np.ndarray:
    """``bool[B, N(receiver), N(sender)]``: which messages arrive this step. A message is
    lost with probability ``p_fail`` when its sender or receiver is in a low-signal cell
    (the counter-based stream ``STREAM_MESSAGE``, so runs are reproducible); a drone
    always knows itself."""
    s = env.state
    b, n = s.landed.shape
    r = env.cfg.view_radius
    bi = np.arange(b)[:, None]
    weak = s.signal[bi, s.pos[..., 1] + r, s.pos[..., 0] + r]  # [B, N]
    pair = weak[:, :, None] | weak[:, None, :]  # receiver or sender in low signal
    recv, send = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    u = crng.uniform(s.key[:, None, None], s.t[:, None, None], crng.STREAM_MESSAGE, recv * n + send)
    delivered = ~(pair & (u < env.cfg.p_fail))
    delivered |= np.eye(n, dtype=bool)[None]
    return delivered


class CedaPolicy:
    """Greedy (or ε-greedy) actions of a Q-network for all drones of all worlds."""

    def __init__(
        self,
        network: QNetwork,
        execution: Execution = "centralized",
        ablate: Sequence[str] = (),
        epsilon: float = 0.0,
        seed: int = 0,
        name: str = "ceda",
        mask_actions: bool = False,
        give_way: bool = False,
        no_reversal: bool = False,
        action_space: str = "primitive",
        decide_every: int = 25,
        obs_features: str = "none",
    ) -> None:
        if execution not in EXECUTIONS:
            raise CedaError(f"execution {execution!r} is unknown: choose one of {EXECUTIONS}")
        if not 0.0 <= epsilon <= 1.0:
            raise CedaError(f"epsilon = {epsilon} is out of range [0, 1]")
        self.net = network.eval()
        self.execution = execution
        self.ablate = tuple(ablate)
        self.epsilon = epsilon
        self.name = name
        if action_space not in ACTION_SPACES:
            raise CedaError(
                f"action_space {action_space!r} is unknown: choose one of {ACTION_SPACES}"
            )
        self.mask_actions = mask_actions
        self.give_way = give_way
        self.no_reversal = no_reversal
        self.action_space = action_space
        self.obs_features = obs_features
        self._features: GuidanceFeatures | None = None  # built on the first reset
        self._space: Any = None  # built on the first reset (it needs the layout)
        # target choices are held between events, as in training (DecisionClock)
        self._clock = DecisionClock(decide_every) if action_space == "targets" else None
        self._rng = np.random.default_rng(seed)
        self._mask: np.ndarray | None = None
        self._seen: np.ndarray | None = None  # [B, receiver, sender, D]
        self.messages_sent = 0
        self.messages_lost = 0

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        env_config: EnvConfig | None = None,
        execution: Execution = "centralized",
        ablate: Sequence[str] = (),
    ) -> CedaPolicy:
        data = load_checkpoint(path)
        sig = data["signature"]
        space = str(data["config"].get("action_space", "primitive"))
        features = str(data["config"].get("obs_features", "none"))
        if env_config is not None:
            outputs = num_outputs(space, env_config.num_patients)
            expected = signature(env_config, sig["hidden"], sig["dueling"], outputs, features)
            check_signature(data, expected, path)
        net = QNetwork(sig["input_dim"], sig["hidden"], sig["num_actions"], sig["dueling"])
        try:
            net.load_state_dict(data["model"])
        except RuntimeError as exc:
            raise CedaError(f"checkpoint {str(path)!r}: weights do not fit: {exc}") from None
        label = Path(path).parent.name or Path(path).stem
        mask = bool(data["config"].get("mask_actions", False))
        yields = bool(data["config"].get("give_way", False))
        no_back = bool(data["config"].get("no_reversal", False))
        every = int(data["config"].get("decide_every", 25))
        return cls(
            net,
            execution,
            ablate,
            name=f"ceda[{label}:{execution}]",
            mask_actions=mask,
            give_way=yields,
            no_reversal=no_back,
            action_space=space,
            decide_every=every,
            obs_features=features,
        )

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        if self._space is None:
            self._space = make_action_space(
                self.action_space, env.cfg, self.mask_actions, self.give_way, self.no_reversal
            )
        self._space.reset(env, worlds)
        if self._clock is not None:
            self._clock.reset(worlds)
        if self._features is None:
            self._features = make_features(self.obs_features, env.cfg.num_patients)
        if self._features is not None:
            self._features.reset(env, worlds)
        if self.ablate:
            mask = ObservationLayout.from_config(env.cfg).mask(*self.ablate)
            extra = extra_dim(self.obs_features, env.cfg.num_patients)
            self._mask = np.concatenate([mask, np.ones(extra, mask.dtype)])  # extras kept
        if self.execution != "decentralized":
            return
        obs = self._read(env.observations, env)
        b, n, _ = obs.shape
        if self._seen is None or self._seen.shape[0] != b or worlds is None:
            self._seen = np.repeat(obs[:, None, :, :], n, axis=1)
        else:
            w = np.asarray(worlds)
            self._seen[w] = np.repeat(obs[w][:, None, :, :], n, axis=1)

    def _partner_view(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        """``[B, N(receiver), N(sender), D]``: what each drone knows of every drone."""
        assert self._seen is not None
        b, n, _ = obs.shape
        delivered = delivered_messages(env)
        off = ~np.eye(n, dtype=bool)[None]
        self.messages_sent += b * n * (n - 1)
        self.messages_lost += int((off & ~delivered).sum())
        fresh = np.broadcast_to(obs[:, None, :, :], self._seen.shape)
        self._seen = np.where(delivered[..., None], fresh, self._seen)
        return self._seen

    def _read(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        """What the network reads: the world's observations and the features' extras."""
        return obs if self._features is None else self._features.augment(obs, env)

    def joint(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        """Each drone's network input, ``float32[B, N, N·D]``."""
        if self._mask is not None:
            obs = obs * self._mask
        if self.execution == "centralized":
            return joint_observations(obs)
        if self._seen is None:
            self.reset(env)
        seen = self._partner_view(obs, env)
        b, n, d = obs.shape
        order = (np.arange(n)[:, None] + np.arange(n)[None, :]) % n  # [receiver, slot]
        x = seen[:, np.arange(n)[:, None], order, :]  # [B, N, N, D]
        return x.reshape(b, n, n * d)

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        return self.execute(self.decide(obs, env), env)

    def execute(self, choice: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        """The world's moves for the network's choices (identity for primitive moves)."""
        if self._space is None:
            self.reset(env)
        moves = self._space.to_moves(choice, env)
        if self._features is not None:
            self._features.record(moves)
        return moves

    def decide(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        """The network's (ε-)greedy choices over the legal ones, ``int64[B, N]``."""
        if self._space is None:
            self.reset(env)
        own = self._read(obs, env)
        x = self.joint(own, env)
        with torch.no_grad():
            q = self.net(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)))
        # legality from the true own observation (with its extras), never a stale one
        legal = self._space.legal(own)
        if legal is not None:
            q = masked(q, torch.from_numpy(legal))
        actions = q.argmax(dim=-1).numpy().astype(np.int64)
        if self.epsilon > 0.0:
            explore = self._rng.random(actions.shape) < self.epsilon
            if legal is not None:  # uniform over the legal actions
                noise = np.where(legal, self._rng.random(legal.shape), -1.0)
                random_actions = noise.argmax(-1)
            else:
                random_actions = self._rng.integers(0, q.shape[-1], actions.shape)
            actions = np.where(explore, random_actions, actions)
        if self._clock is not None:
            actions = self._clock.hold(self._clock.due(legal), actions)
        return actions
