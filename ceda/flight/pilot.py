"""The policy's side of the closed loop: its decisions, the delay queue, and the world's
next move known before the world takes it.

The coordinator asks for the next world step's moves as soon as the world has taken a
step (or, at the start and while the delay queue fills, at each tick), not when it steps
the world: while the world is held nothing the policy sees changes, so deciding early is
deciding on the same observation, and the calls reach the policy in the same order
(decide, execute, step, decide, ...). The world's record of a flown episode is therefore
the unflown episode's whatever the pace. Knowing the moves early is what lets the vehicles
be led towards the cells the world will put them in: the pending move is exact (only a
random move failure can keep a drone where it is), and for a two-level policy the path
follower's next cells along the chosen target's path are predicted after it
(:class:`~ceda.flight.plan.PathPredictor`).
"""

from __future__ import annotations

import sys
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from ceda.env.types import NUM_ACTIONS, PatientStatus
from ceda.flight.conditions import DelayQueue
from ceda.flight.plan import PathPredictor, Plan, position_plan
from ceda.policies.base import Policy

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

_LAND = NUM_ACTIONS - 1


def _kind(policy: Policy) -> str:
    """``set`` (token-set CEDA), ``targets`` (a two-level policy on target choices) or
    ``moves`` (primitive moves), from the policy's interface."""
    module = sys.modules.get("ceda.agents.set_policy")  # not imported: not a SetPolicy
    if module is not None and isinstance(policy, module.SetPolicy):
        return "set"
    if hasattr(policy, "decide") and hasattr(policy, "execute"):
        return "targets"
    return "moves"


class Pilot:
    """Decisions -> delay queue -> the world's pending moves (``None`` while it fills).

    Three kinds of policy: the token-set CEDA (:class:`~ceda.agents.set_policy.SetPolicy`,
    ``decide(env) -> (choice, decided, ...)``, ``execute(choice, decided, env)``: serve,
    hold, stage, land), a two-level policy on target choices (``decide(obs, env)``,
    ``execute(choice, env)``), and any other policy (``act(obs, env)``: moves). The first
    two delay their *decision*; the follower turns it into a move when it is applied, from
    where the drone is then (an onboard follower). The others' moves are delayed as they
    are."""

    def __init__(self, policy: Policy, n: int, delay: int, horizon: int) -> None:
        self.policy = policy
        self.kind = _kind(policy)
        self.two_level = self.kind != "moves"
        self.n = n
        self.queue = DelayQueue(delay)
        self._decided: deque[np.ndarray] = deque()  # SetPolicy: which decisions were new
        self.predictor = PathPredictor(horizon)
        self.chosen = np.full(n, -1, np.int64)  # the decision of the pending step
        self.due: np.ndarray | None = None  # the decision it applies ([1, N])
        self.moves: np.ndarray | None = None  # the world's actions ([1, N])
        self.fresh = False  # ``chosen`` is not in the episode log yet

    @property
    def ready(self) -> bool:
        return self.moves is not None

    def prepare(self, obs: np.ndarray, env: VecDroneDeliveryEnv) -> None:
        """Decide on the current observation; the moves are set once the queue is full."""
        pol: Any = self.policy
        decided = np.ones(1, dtype=bool)
        if self.kind == "set":
            choice, decided, _, _ = pol.decide(env)
        elif self.kind == "targets":
            choice = pol.decide(obs, env)
        else:
            choice = pol.act(obs, env)
        action = np.asarray(choice, dtype=np.int64).reshape(1, self.n)
        self.chosen = action[0].copy()
        self.fresh = True
        self.due = self.queue.push(action)
        self._decided.append(np.array(decided, dtype=bool).reshape(1))
        if self.due is None:
            self.moves = None
            return
        due_decided = self._decided.popleft()
        if self.kind == "set":
            self.moves = np.asarray(pol.execute(self.due, due_decided, env))
        elif self.kind == "targets":
            self.moves = np.asarray(pol.execute(self.due, env))
        else:
            self.moves = self.due

    def consume(self) -> np.ndarray:
        """The moves for the world's step; the next step needs a new :meth:`prepare`."""
        assert self.moves is not None
        moves, self.moves = self.moves, None
        return moves

    def next_cells(self, env: VecDroneDeliveryEnv) -> np.ndarray:
        """``int64[N, 2]``: where the pending moves put every drone if none fails (its cell
        for LAND, a blocked move, or before the queue is full)."""
        s = env.state
        cells = s.pos[0].copy()
        if self.moves is None:
            return cells
        w = env.cfg.width
        graph = env.graphs[0]
        for i, a in enumerate(self.moves[0]):
            if s.landed[0, i] or a >= _LAND:
                continue
            nxt = graph.neighbors[int(cells[i, 1]) * w + int(cells[i, 0]), int(a)]
            if nxt < graph.size:
                cells[i] = (nxt % w, nxt // w)
        return cells

    def ahead(self, env: VecDroneDeliveryEnv, hedge: bool = True) -> np.ndarray:
        """``float[N, H, 2]`` cells ``(x, y)`` of the next ``H`` world steps: the pending
        move's first, then the path the decision it applies leads along.

        With ``hedge``, each step advances along that path by the probability that the move
        succeeds (SPEC §2: ``p_fail`` in a low-signal cell, ``p_wind`` in a wind cell), so
        the cells ahead are where the drone is *expected* to be: in a hazard zone the
        vehicle is led at the rate the world is likely to move it, and a failed move pulls
        its reference back by less than a cell."""
        nxt = self.next_cells(env)
        h = self.predictor.horizon
        path = self.predictor.predict(
            env, self.decision, self.two_level, start=nxt, moves=self.moves, plan=self.plan(env)
        )
        here = env.state.pos[0][:, None, :]
        full = np.concatenate([here, path], axis=1).astype(np.float64)  # [N, H + 2, 2]
        if not hedge:
            return full[:, 1 : h + 1]
        success = self._success(env)
        w = env.cfg.width
        out = np.empty((self.n, h, 2))
        for i in range(self.n):
            u = 0.0
            for k in range(h):
                j = int(u)
                cell = full[i, j]
                step_len = np.abs(full[i, j + 1] - cell).sum()
                q = success[int(cell[1]) * w + int(cell[0])] if step_len > 0 else 1.0
                u = min(u + q, h)
                j, f = int(u), u - int(u)
                out[i, k] = full[i, j] + f * (full[i, min(j + 1, h + 1)] - full[i, j])
        return out

    def decision_steps(self, env: VecDroneDeliveryEnv, ahead: np.ndarray) -> list[int]:
        """World steps (counted from now: 1 is the pending one) after which the policy is
        likely to decide anew, known ahead: a drone arrives at the patient it flies to
        (the delivery changes every drone's choices) and the hazard zones move
        (``hazard_refresh``). A patient's arrival cannot be known ahead."""
        s, cfg = env.state, env.cfg
        t = int(s.t[0])
        out = [j for j in range(1, ahead.shape[1] + 1) if (t + j) % cfg.hazard_refresh == 0]
        if not self.two_level:
            return out
        decision = self.decision
        plan = self.plan(env)
        target = plan.target if plan is not None else None
        if target is None:
            return out
        m = cfg.num_patients
        w = cfg.width
        for i in range(self.n):
            k = int(decision[i])
            if s.landed[0, i] or k >= m or s.status[0, k] != PatientStatus.ACTIVE:
                continue
            cell = s.roster.cell[0, k]
            hit = np.flatnonzero((ahead[i] == cell).all(axis=1))
            if hit.size and target[i] == int(cell[1]) * w + int(cell[0]):
                out.append(int(hit[0]) + 1)
        return sorted(set(out))

    @property
    def decision(self) -> np.ndarray:
        """``int64[N]``: the decision the pending moves apply (the latest before that)."""
        return np.asarray(self.due[0] if self.due is not None else self.chosen, np.int64)

    def plan(self, env: VecDroneDeliveryEnv) -> Plan | None:
        """Where the follower flies every drone under :attr:`decision` (None: moves)."""
        if self.kind == "set":
            space = getattr(self.policy, "space", None)
            return None if space is None else position_plan(env, self.decision, space)
        if self.kind == "targets":
            return self.predictor.target_plan(env, self.decision, self.moves)
        return None

    @staticmethod
    def _success(env: VecDroneDeliveryEnv) -> np.ndarray:
        """Per flat cell: the probability that a move out of it succeeds."""
        s, cfg = env.state, env.cfg
        p, hh, ww = cfg.view_radius, cfg.height, cfg.width
        wind = s.wind[0, p : p + hh, p : p + ww].reshape(-1)
        signal = s.signal[0, p : p + hh, p : p + ww].reshape(-1)
        return (1.0 - cfg.p_fail * signal) * (1.0 - cfg.p_wind * wind)
