"""The token-set CEDA network as a :class:`~ceda.policies.base.Policy`, for any M and N.

Choices (:mod:`ceda.agents.positions`) are made at events and held in between
(:class:`~ceda.agents.actions.DecisionClock`), as the ``targets`` policy does.
``centralized``: every drone knows every partner's position, battery, landing and current
choice. ``decentralized``: it knows what the partner's last received message said; each
step a message arrives unless it is lost in a low-signal cell
(:func:`~ceda.agents.policy.delivered_messages`, the same draw as the ``targets`` policy).
A choice made on stale knowledge is what the drone flies.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ceda.agents.actions import DecisionClock
from ceda.agents.checkpoint import CheckpointError, load_checkpoint
from ceda.agents.policy import EXECUTIONS, Execution, delivered_messages
from ceda.agents.positions import PositionActions
from ceda.agents.set_network import SetQNetwork
from ceda.agents.tokens import PartnerView, Tokens, tokens
from ceda.errors import CedaError

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

# ablation groups: the token features each one zeroes (ceda.agents.tokens layout)
ABLATIONS: dict[str, dict[str, tuple[int, ...]]] = {
    "triage": {"patients": (5, 6)},  # weight, survival
    "timers": {"patients": (3, 4)},  # t_rem, slack
    "battery": {"me": (2,), "partners": (2,)},
    "network": {"partners": (0, 1, 2, 3, 4, 5, 6), "patients": (7, 8, 9), "stages": (3, 4)},
}


def to_torch(t: Tokens) -> tuple[torch.Tensor, ...]:
    return (
        torch.from_numpy(t.me),
        torch.from_numpy(t.patients),
        torch.from_numpy(t.patient_mask),
        torch.from_numpy(t.stages),
        torch.from_numpy(t.partners),
        torch.from_numpy(t.partner_mask),
    )


class SetPolicy:
    """Greedy (or ε-greedy) choices of a :class:`SetQNetwork` for all drones of all worlds."""

    def __init__(
        self,
        net: SetQNetwork,
        execution: Execution = "centralized",
        ablate: Sequence[str] = (),
        epsilon: float = 0.0,
        seed: int = 0,
        name: str = "ceda",
        decide_every: int = 10,
        calm_stages: bool = False,
        home_waits: bool = False,
        planner: str = "",
    ) -> None:
        """``calm_stages``: staging and hold cells avoid wind cells; ``home_waits``: "land"
        while patients are to come waits by the own zone; ``planner``: the scheduler
        whose target is the "follow the plan" choice (a ``plan`` network only)
        (:class:`~ceda.agents.positions.PositionActions`); a checkpoint says which its
        network was trained with."""
        if bool(planner) != net.plan:
            raise CedaError(
                f"planner {planner!r} does not fit the network: it "
                f"{'has' if net.plan else 'has no'} plan token"
            )
        self.planner = planner
        if execution not in EXECUTIONS:
            raise CedaError(f"execution {execution!r} is unknown: choose one of {EXECUTIONS}")
        for g in ablate:
            if g not in ABLATIONS:
                raise CedaError(f"ablation group {g!r} is unknown: choose from {list(ABLATIONS)}")
        self.net = net.eval()
        self.execution, self.ablate, self.epsilon, self.name = (
            execution,
            tuple(ablate),
            epsilon,
            name,
        )
        self.decide_every, self.calm_stages = decide_every, calm_stages
        self.home_waits = home_waits
        self.clock = DecisionClock(decide_every)
        self.rng = np.random.default_rng(seed)
        self.space: PositionActions | None = None
        self.choice = np.zeros((0, 0), np.int64)
        self.view: PartnerView | None = None  # decentralized: the last messages received
        self.messages_sent = self.messages_lost = 0

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        execution: Execution = "centralized",
        ablate: Sequence[str] = (),
    ) -> SetPolicy:
        data = load_checkpoint(path)
        net = SetQNetwork(**set_sizes(data, path))
        try:
            net.load_state_dict(data["model"])
        except RuntimeError as exc:
            raise CheckpointError(f"checkpoint {str(path)!r}: weights do not fit: {exc}") from None
        label = Path(path).parent.name or Path(path).stem
        return cls(
            net,
            execution,
            ablate,
            name=f"ceda[{label}:{execution}]",
            decide_every=int(data.get("decide_every", 10)),
            calm_stages=bool(data.get("calm_stages", False)),
            home_waits=bool(data.get("home_waits", False)),
            planner=str(data.get("planner", "")),
        )

    # ------------------------------------------------------------------ episode

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        cfg = env.cfg
        fresh = self.space is None or self.space.m != cfg.num_patients or worlds is None
        if fresh or self.choice.shape != (env.num_envs, env.num_drones):
            self.space = PositionActions(
                cfg.num_patients,
                cfg.low_battery / cfg.battery_capacity,
                calm=self.calm_stages,
                home_waits=self.home_waits,
                planner=self.planner,
            )
            self.choice = np.full((env.num_envs, env.num_drones), cfg.num_patients, np.int64)
            worlds = None
        assert self.space is not None
        self.space.reset(env, worlds)
        self.clock.reset(worlds)
        w = np.arange(env.num_envs) if worlds is None else np.asarray(worlds, np.int64)
        self.choice[w] = self.space.hold
        truth = PartnerView.truth(env, self.space.effective(self.choice))
        if self.view is None or worlds is None or self.view.cell.shape[0] != env.num_envs:
            self.view = truth
        else:
            for f in ("cell", "battery", "landed", "choice"):
                getattr(self.view, f)[w] = getattr(truth, f)[w]

    def _partner_view(self, env: VecDroneDeliveryEnv) -> PartnerView:
        assert self.space is not None
        truth = PartnerView.truth(env, self.space.effective(self.choice))
        if self.execution == "centralized":
            return truth
        assert self.view is not None
        got = delivered_messages(env)
        n = env.num_drones
        self.messages_sent += got.size - got.shape[0] * n
        self.messages_lost += int((~got).sum())
        for f in ("cell", "battery", "landed", "choice"):
            setattr(self.view, f, np.where(got, getattr(truth, f), getattr(self.view, f)))
        return self.view

    def observe(self, env: VecDroneDeliveryEnv, view: PartnerView | None = None) -> Tokens:
        """Every drone's tokens now (the follower synced first; ``view``: the partners as
        known, by default this step's)."""
        if self.space is None or self.choice.shape != (env.num_envs, env.num_drones):
            self.reset(env)
        assert self.space is not None
        self.space.sync(env)
        t = tokens(env, self.space, self._partner_view(env) if view is None else view)
        for g in self.ablate:
            for part, cols in ABLATIONS[g].items():
                getattr(t, part)[..., list(cols)] = 0.0
        return t

    def q_values(self, t: Tokens) -> torch.Tensor:
        with torch.no_grad():
            return self.net(*to_torch(t))

    def decide(
        self, env: VecDroneDeliveryEnv, epsilon: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, Tokens | None, np.ndarray]:
        """(choices ``int64[B, N]``, worlds that decided ``bool[B]``, every drone's tokens
        when any world decided (else None), legal choices ``bool[B, N, A]``). The network
        runs only for the worlds that decide."""
        if self.space is None or self.choice.shape != (env.num_envs, env.num_drones):
            self.reset(env)
        assert self.space is not None
        eps = self.epsilon if epsilon is None else epsilon
        view = self._partner_view(env)  # messages arrive every step, decisions or not
        legal = self.space.legal(env)
        decided = self.clock.due(legal)
        if not decided.any():
            return self.clock.hold(decided, self.choice), decided, None, legal
        t = self.observe(env, view)
        w = np.flatnonzero(decided)
        sub = Tokens(*(getattr(t, f)[w] for f in Tokens.__dataclass_fields__))
        q = self.q_values(sub).masked_fill(~torch.from_numpy(legal[w]), -torch.inf)
        fresh = self.choice.copy()
        pick = q.argmax(-1).numpy().astype(np.int64)
        if eps > 0.0:
            explore = self.rng.random(pick.shape) < eps
            noise = np.where(legal[w], self.rng.random(legal[w].shape), -1.0)
            pick = np.where(explore, noise.argmax(-1), pick)
        fresh[w] = pick
        self.choice = self.clock.hold(decided, fresh)
        return self.choice.copy(), decided, t, legal

    def execute(
        self, choice: np.ndarray, decided: np.ndarray, env: VecDroneDeliveryEnv
    ) -> np.ndarray:
        assert self.space is not None
        return self.space.to_moves(choice, env, decided)

    def act(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> np.ndarray:
        choice, decided, _, _ = self.decide(env)
        return self.execute(choice, decided, env)


def set_sizes(data: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """The ``SetQNetwork`` sizes a loaded token-set checkpoint holds (else the reason)."""
    if data.get("kind") != "set":
        raise CheckpointError(
            f"checkpoint {str(path)!r} is not a token-set CEDA network (kind "
            f"{data.get('kind', 'q-network')!r}); load it with --policy PATH as a ceda one"
        )
    return {
        "d": int(data["d"]),
        "heads": int(data["heads"]),
        "mix": bool(data.get("mix", True)),
        "plan": bool(data.get("planner", "")),
    }


def set_payload(net: SetQNetwork, extra: dict[str, Any]) -> dict[str, Any]:
    """What a token-set checkpoint holds (``save_checkpoint`` adds the envelope)."""
    return {
        "kind": "set",
        "d": net.d,
        "heads": net.heads,
        "mix": net.mix,
        "planner": extra.get("planner", ""),
        "model": net.state_dict(),
        **extra,
    }
