"""The two action spaces a MARL library sees, as fixed-size NumPy arrays over the batched core.

Both drive :class:`~ceda.env.core.VecDroneDeliveryEnv`; neither re-implements a rule of
the world. They hold no torch or TorchRL code, so the same driver serves the TorchRL
environment (:mod:`ceda.marl.torchrl_env`) and the evaluation of a trained library policy
(:mod:`ceda.marl.policy`), and the two cannot drift apart.

``primitive``: the paper's five moves, one per world step; the observation is the world's
own ``float32[B, N, D]`` (SPEC §3); the mask is the paper's legality mask (moves the own
obstacle view shows blocked, ``LAND`` away from the own zone) when ``mask_actions``, else
all true.

``choice``: the shipped ``ceda``'s choices (:class:`~ceda.agents.positions.PositionActions`:
serve patient j, hold, stage k, land; ``A = M + K + 2``) with their legality mask, flown by
the hazard-aware path follower under the battery failsafe, and its information: each
drone's token set (:func:`~ceda.agents.tokens.tokens`, centralized partner view) flattened
to ``[F_ME + M·F_PATIENT + K·F_STAGE + (N − 1)·F_PARTNER]`` (an inactive patient's row is
all zero; its last feature is the active flag). A choice is held until the world's
:class:`~ceda.agents.actions.DecisionClock` calls the next decision (an event or
``decide_every`` steps), as ``ceda`` holds its own: one learner step is one decision of
every drone of a world, and its reward is the world's reward summed over the held steps.
An illegal choice is flown as ``hold`` (and counted), so random exploration never breaks
the world.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

import numpy as np

from ceda.agents.actions import DecisionClock
from ceda.agents.masking import legal_actions
from ceda.agents.positions import PositionActions
from ceda.agents.tokens import F_ME, F_PARTNER, F_PATIENT, F_STAGE, PartnerView, tokens
from ceda.config import EnvConfig
from ceda.env.observation import ObservationLayout
from ceda.env.types import NUM_ACTIONS
from ceda.errors import CedaError

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

SPACES = ("choice", "primitive")
SpaceName = Literal["choice", "primitive"]
# (observations float32[W, N, D], legal bool[W, N, A]) -> choices int64[W, N]
Chooser = Callable[[np.ndarray, np.ndarray], np.ndarray]


class PrimitiveDriver:
    """The paper's moves: one learner step is one world step."""

    def __init__(self, cfg: EnvConfig, mask_actions: bool = False) -> None:
        self.cfg, self.mask_actions = cfg, mask_actions
        self.layout = ObservationLayout.from_config(cfg)
        self.n_actions = NUM_ACTIONS
        self.obs_dim = cfg.obs_dim
        self.illegal = 0

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        pass

    def observe(self, env: VecDroneDeliveryEnv) -> tuple[np.ndarray, np.ndarray]:
        """(observations ``float32[B, N, D]``, legal actions ``bool[B, N, 5]``)."""
        obs = env.observations
        if not self.mask_actions:
            return obs, np.ones((*obs.shape[:2], NUM_ACTIONS), bool)
        return obs, legal_actions(obs, self.layout)

    def begin(self, env: VecDroneDeliveryEnv, worlds: np.ndarray) -> None:
        pass

    def advance(self, env: VecDroneDeliveryEnv, action: np.ndarray, live: np.ndarray):
        """One world step of the ``live`` worlds; see :meth:`ChoiceDriver.advance`."""
        res = env.step(action, pause=~live)
        return res.reward.astype(np.float64), res, live.astype(np.int64)

    def act(self, env: VecDroneDeliveryEnv, choose: Chooser) -> np.ndarray:
        obs, legal = self.observe(env)
        return np.asarray(choose(obs, legal), np.int64)


class ChoiceDriver:
    """The shipped ``ceda``'s choice space and token information (see the module docstring)."""

    def __init__(
        self,
        cfg: EnvConfig,
        decide_every: int = 10,
        calm_stages: bool = False,
        home_waits: bool = False,
    ) -> None:
        self.cfg = cfg
        self.space = PositionActions(
            cfg.num_patients,
            cfg.low_battery / cfg.battery_capacity,
            calm=calm_stages,
            home_waits=home_waits,
        )
        self.clock = DecisionClock(decide_every)
        self.n_actions = self.space.n
        m, n, k = cfg.num_patients, cfg.num_drones, self.space.k
        self.obs_dim = F_ME + m * F_PATIENT + k * F_STAGE + (n - 1) * F_PARTNER
        self.choice = np.zeros((0, n), np.int64)
        self.illegal = 0  # illegal choices flown as hold, over the driver's life

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        """Worlds ``worlds`` (all when None) start an episode: they decide at once."""
        b, n = env.num_envs, env.num_drones
        if worlds is None or self.choice.shape != (b, n):
            self.space.reset(env)
            self.clock.reset()
            self.choice = np.full((b, n), self.space.hold, np.int64)
        else:
            w = np.asarray(worlds, np.int64).reshape(-1)
            self.space.reset(env, w)
            self.clock.reset(w)
            self.choice[w] = self.space.hold

    def begin(self, env: VecDroneDeliveryEnv, worlds: np.ndarray) -> None:
        """Start the clocks of the worlds just reset (``bool[B]``) as a decision now: for
        a learner whose step is a decision (:meth:`advance`), not for :meth:`act`."""
        self.clock.due(self.space.legal(env), worlds)

    def observe(self, env: VecDroneDeliveryEnv) -> tuple[np.ndarray, np.ndarray]:
        """(each drone's flattened tokens ``float32[B, N, obs_dim]``, legal choices
        ``bool[B, N, A]``), read from the world as it stands."""
        self.space.sync(env)
        t = tokens(env, self.space, PartnerView.truth(env, self.choice))
        b, n = env.num_envs, env.num_drones
        parts = (t.me, t.patients, t.stages, t.partners)
        obs = np.concatenate([p.reshape(b, n, -1) for p in parts], axis=-1)
        return obs.astype(np.float32, copy=False), self.space.legal(env)

    def advance(
        self, env: VecDroneDeliveryEnv, choice: np.ndarray, live: np.ndarray
    ) -> tuple[np.ndarray, object, np.ndarray]:
        """Fly the choices ``int64[B, N]`` of the ``live`` worlds (``bool[B]``) until each
        world's next decision or episode end. Returns (reward ``float64[B, N]`` summed over
        the steps, the last :class:`~ceda.env.core.StepResult` with ``terminated`` and
        ``truncated`` set for every world that ended on any step and ``info["metrics"]``
        holding each ended world's record, world steps taken ``int64[B]``)."""
        b = env.num_envs
        choice = np.asarray(choice, np.int64)
        if choice.shape != self.choice.shape or choice.min() < 0 or choice.max() >= self.n_actions:
            raise CedaError(
                f"choices must be int64{list(self.choice.shape)} in [0, {self.n_actions - 1}], "
                f"got shape {list(choice.shape)} and range [{choice.min()}, {choice.max()}]"
            )
        fresh = self._legal_or_hold(choice, self.space.legal(env), env.state.landed, live)
        self.choice = self.clock.hold(live, fresh)
        decided, running = live.copy(), live.copy()
        total = np.zeros(self.choice.shape)
        steps = np.zeros(b, np.int64)
        terminated, truncated = np.zeros(b, bool), np.zeros(b, bool)
        metrics: list[dict | None] = [None] * b
        res = None
        while running.any():
            moves = self.space.to_moves(self.choice, env, decided)
            res = env.step(moves, pause=~running)
            total += res.reward
            steps += running
            terminated |= res.terminated
            truncated |= res.truncated
            ended = res.terminated | res.truncated
            for w in np.flatnonzero(ended):
                metrics[w] = res.info["metrics"][w]
            running &= ~ended
            decided[:] = False
            running &= ~self.clock.due(self.space.legal(env), running)
        if res is None:
            raise CedaError("advance() needs at least one live world")
        res.terminated[:], res.truncated[:] = terminated, truncated
        res.info["metrics"] = metrics
        return total, res, steps

    def _legal_or_hold(
        self,
        choice: np.ndarray,
        legal: np.ndarray,
        landed: np.ndarray,
        live: np.ndarray | None = None,
    ) -> np.ndarray:
        """``choice`` with its illegal entries flown as hold, counted for airborne drones
        (of the ``live`` worlds)."""
        ok = np.take_along_axis(legal, choice[..., None], axis=-1)[..., 0]
        bad = ~ok & ~landed
        if live is not None:
            bad &= live[:, None]
        self.illegal += int(bad.sum())
        return np.where(ok, choice, self.space.hold)

    def act(self, env: VecDroneDeliveryEnv, choose: Chooser) -> np.ndarray:
        """One world step as ``ceda`` plays it: the worlds whose clocks call a decision
        get ``choose(obs, legal)`` (their rows of :meth:`observe`), the rest keep their
        choices; returns the world's moves ``int64[B, N]``. The same decisions, at the
        same world steps, as :meth:`advance` makes of a learner's choices."""
        due = self.clock.due(self.space.legal(env))
        if due.any():
            obs, legal = self.observe(env)
            w = np.flatnonzero(due)
            fresh = self.choice.copy()
            pick = np.asarray(choose(obs[w], legal[w]), np.int64)
            fresh[w] = self._legal_or_hold(pick, legal[w], env.state.landed[w])
            self.choice = self.clock.hold(due, fresh)
        return self.space.to_moves(self.choice, env, due)


def make_driver(
    cfg: EnvConfig, action_space: str = "choice", **kwargs: object
) -> ChoiceDriver | PrimitiveDriver:
    """The driver of ``action_space`` (``"choice"`` or ``"primitive"``)."""
    if action_space == "choice":
        return ChoiceDriver(cfg, **kwargs)  # type: ignore[arg-type]
    if action_space == "primitive":
        return PrimitiveDriver(cfg, **kwargs)  # type: ignore[arg-type]
    raise CedaError(f"action_space = {action_space!r} is unknown: choose one of {list(SPACES)}")
