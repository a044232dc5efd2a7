"""Each drone's view of the world as sets of tokens, for a network that serves any M and N.

For drone i of world b (beyond the paper's fixed-slot vector; issue 16):

* ``me`` ``[F_ME]``: position ``x/W, y/H``; battery / capacity; landed; time used
  ``t / horizon``; failsafe return latched; breadth-first steps home ``/(W + H)``;
  patients still to spawn and patients active, as fractions of M;
* ``patients`` ``[M, F_PATIENT]`` (roster order, masked where not active): offset from the
  drone ``dx/S, dy/S`` (``S = max(W, H)``); hazard-aware expected steps to it ``/T_max``;
  ``t_rem/T_max``; slack ``(t_rem − steps)/T_max``; current weight ``/3``; survival
  ``S_j(t)``; the nearest partner's steps ``/T_max``; the share of airborne partners
  nearer than the drone; whether a partner's current choice is this patient;
* ``stages`` ``[K, F_STAGE]``: offset ``dx/S, dy/S``; steps ``/(W + H)`` for the drone
  and for its nearest partner; whether a partner's current choice is this stage;
* ``partners`` ``[N − 1, F_PARTNER]`` (the other drones in cyclic order from i, like the
  paper's joint input): offset ``dx/S, dy/S``; battery / capacity; landed; current choice
  kind (serve, hold or stage, land) one-hot.

What a drone knows of its partners (position, battery, landed, current choice) comes from
``view``, a :class:`PartnerView`: the truth in centralized execution, the last message
received in decentralized execution. Distances and steps are clipped to ``[−4, 4]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ceda.agents.positions import PositionActions
from ceda.env.types import PatientStatus

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv

F_ME, F_PATIENT, F_STAGE, F_PARTNER = 9, 11, 5, 7
_ACTIVE = int(PatientStatus.ACTIVE)
_PENDING = int(PatientStatus.PENDING)


@dataclass
class Tokens:
    """One token set per drone: arrays ``[B, N, ...]`` (float32; masks bool)."""

    me: np.ndarray  # [B, N, F_ME]
    patients: np.ndarray  # [B, N, M, F_PATIENT]
    patient_mask: np.ndarray  # [B, N, M] active patients
    stages: np.ndarray  # [B, N, K, F_STAGE]
    partners: np.ndarray  # [B, N, N - 1, F_PARTNER]
    partner_mask: np.ndarray  # [B, N, N - 1] (all True: a landed partner is still a token)


@dataclass
class PartnerView:
    """What each drone (receiver) knows of each drone (sender): ``[B, N, N, ...]``."""

    cell: np.ndarray  # int64 [B, N, N] flat cells
    battery: np.ndarray  # float64 [B, N, N]
    landed: np.ndarray  # bool [B, N, N]
    choice: np.ndarray  # int64 [B, N, N]

    @classmethod
    def truth(cls, env: VecDroneDeliveryEnv, choice: np.ndarray) -> PartnerView:
        s, n = env.state, env.num_drones
        cell = s.pos[..., 1] * env.cfg.width + s.pos[..., 0]

        def rep(a: np.ndarray) -> np.ndarray:
            return np.repeat(a[:, None], n, axis=1)

        return cls(rep(cell), rep(s.battery), rep(s.landed), rep(choice))


def _clip(x: np.ndarray) -> np.ndarray:
    return np.clip(x, -4.0, 4.0)


def tokens(env: VecDroneDeliveryEnv, space: PositionActions, view: PartnerView) -> Tokens:
    """Every drone's tokens (see the module docstring). ``space`` must have been synced
    this step (its follower's fields and staging cells are read)."""
    s, cfg = env.state, env.cfg
    f = space.follower
    assert f is not None
    b, n = s.landed.shape
    m, k = space.m, space.k
    w, h = cfg.width, cfg.height
    scale = float(max(w, h))
    tmax = float(cfg.t_max)
    here = s.pos[..., 1] * w + s.pos[..., 0]  # [B, N]
    bi = np.arange(b)[:, None]
    ni = np.arange(n)
    order = (ni[:, None] + ni[None, :]) % n  # [receiver, slot]: slot 0 is the drone itself
    pcell = view.cell[:, ni[:, None], order]  # [B, N, N] partner cells as each drone sees
    plan = view.landed[:, ni[:, None], order]
    pchoice = view.choice[:, ni[:, None], order]
    pbattery = view.battery[:, ni[:, None], order]

    active = s.status == _ACTIVE  # [B, M]
    pending = (s.status == _PENDING).sum(axis=1) / m
    me = np.zeros((b, n, F_ME), np.float32)
    me[..., 0] = s.pos[..., 0] / w
    me[..., 1] = s.pos[..., 1] / h
    me[..., 2] = s.battery / cfg.battery_capacity
    me[..., 3] = s.landed
    me[..., 4] = (s.t / cfg.horizon)[:, None]
    me[..., 5] = space.returning
    wi, di = np.nonzero(np.ones((b, n), bool))
    home = f.hops_home(wi, di, here[wi, di]).reshape(b, n)
    me[..., 6] = _clip(home / (w + h))
    me[..., 7] = pending[:, None]
    me[..., 8] = (active.sum(axis=1) / m)[:, None]

    # steps from every cell a drone believes a drone is on to every patient and stage:
    # fields of slots N + j (patients) and N + M + q (stages), read at those cells
    px, py = s.roster.cell[..., 0], s.roster.cell[..., 1]  # [B, M]
    steps = np.full((b, n, n, m), np.inf)
    if active.any():
        aw, aj = np.nonzero(active)
        v = f.values("steps", aw, n + aj, pcell[aw].reshape(len(aw), -1))
        steps[aw, :, :, aj] = v.reshape(len(aw), n, n)
    own = steps[:, :, 0]  # [B, N, M]
    others = steps[:, :, 1:]  # [B, N, N - 1, M]
    airborne_p = ~plan[:, :, 1:]
    others = np.where(airborne_p[..., None], others, np.inf)
    nearest = others.min(axis=2) if n > 1 else np.full_like(own, np.inf)
    nearer = (others < own[:, :, None]).sum(axis=2) / max(n - 1, 1)
    claimed = np.zeros((b, n, m), bool)
    for q in range(1, n):
        c = pchoice[:, :, q]
        hit = (c < m) & airborne_p[:, :, q - 1]
        claimed[bi, ni[None, :], np.minimum(c, m - 1)] |= hit
    timer = s.timer[:, None, :] / tmax
    pt = np.zeros((b, n, m, F_PATIENT), np.float32)
    pt[..., 0] = (px[:, None, :] - s.pos[..., 0:1]) / scale
    pt[..., 1] = (py[:, None, :] - s.pos[..., 1:2]) / scale
    pt[..., 2] = _clip(own / tmax)
    pt[..., 3] = timer
    pt[..., 4] = _clip(timer - own / tmax)
    pt[..., 5] = (s.weight / 3.0)[:, None, :]
    pt[..., 6] = s.survival[:, None, :]
    pt[..., 7] = _clip(nearest / tmax)
    pt[..., 8] = nearer
    pt[..., 9] = claimed
    pt[..., 10] = 1.0
    mask = np.repeat(active[:, None, :], n, axis=1)
    pt[~mask] = 0.0

    sx, sy = space.stages % w, space.stages // w  # [B, K]
    q_slots = n + m + np.arange(k)
    sw = np.repeat(np.arange(b), k)
    st_steps = f.values("steps", sw, np.tile(q_slots, b), np.repeat(pcell.reshape(b, -1), k, 0))
    st_steps = st_steps.reshape(b, k, n, n).transpose(0, 2, 3, 1)  # [B, N, N, K]
    st_own = st_steps[:, :, 0]
    st_other = np.where(airborne_p[..., None], st_steps[:, :, 1:], np.inf)
    st_near = st_other.min(axis=2) if n > 1 else np.full_like(st_own, np.inf)
    st_claim = np.zeros((b, n, k), bool)
    for q in range(1, n):
        c = pchoice[:, :, q] - (m + 1)
        hit = (c >= 0) & (c < k) & airborne_p[:, :, q - 1]
        st_claim[bi, ni[None, :], np.clip(c, 0, k - 1)] |= hit
    stg = np.zeros((b, n, k, F_STAGE), np.float32)
    stg[..., 0] = (sx[:, None, :] - s.pos[..., 0:1]) / scale
    stg[..., 1] = (sy[:, None, :] - s.pos[..., 1:2]) / scale
    stg[..., 2] = _clip(st_own / (w + h))
    stg[..., 3] = _clip(st_near / (w + h))
    stg[..., 4] = st_claim

    if space.planner is not None:
        stg = np.concatenate([stg, _plan_token(env, space, pcell, airborne_p)[:, :, None]], 2)
    part = _partner_tokens(env, space, pcell, plan, pchoice, pbattery)
    return Tokens(me, pt, mask, stg, part, np.ones((b, n, max(n - 1, 0)), bool))


def _plan_token(
    env: VecDroneDeliveryEnv, space: PositionActions, pcell: np.ndarray, airborne_p: np.ndarray
) -> np.ndarray:
    """``[B, N, F_STAGE]``: each drone's "follow the plan" token, a stage token of the
    planner's target for it (offset, steps for the drone and its nearest partner; the
    claimed flag is 0: plans do not collide). The network tells it from the stages by a
    kind code of its own."""
    s, cfg, f = env.state, env.cfg, space.follower
    assert f is not None
    b, n = s.landed.shape
    w, scale = cfg.width, float(max(cfg.width, cfg.height))
    slots = n + space.m + space.k + n + np.arange(n)  # the plan cells' follower slots
    v = f.values("steps", np.repeat(np.arange(b), n), np.tile(slots, b), pcell.reshape(b * n, n))
    v = v.reshape(b, n, n)
    near = np.full((b, n), np.inf)
    if n > 1:
        near = np.where(airborne_p, v[:, :, 1:], np.inf).min(axis=2)
    tok = np.zeros((b, n, F_STAGE), np.float32)
    tok[..., 0] = (space.plan_cell % w - s.pos[..., 0]) / scale
    tok[..., 1] = (space.plan_cell // w - s.pos[..., 1]) / scale
    tok[..., 2] = _clip(v[:, :, 0] / (w + cfg.height))
    tok[..., 3] = _clip(near / (w + cfg.height))
    return tok


def _partner_tokens(
    env: VecDroneDeliveryEnv,
    space: PositionActions,
    pcell: np.ndarray,
    plan: np.ndarray,
    pchoice: np.ndarray,
    pbattery: np.ndarray,
) -> np.ndarray:
    """``[B, N, N − 1, F_PARTNER]`` from what each drone knows of its partners (``[B, N,
    N]`` in cyclic order, slot 0 the drone itself)."""
    s, cfg = env.state, env.cfg
    b, n = s.landed.shape
    w, scale = cfg.width, float(max(cfg.width, cfg.height))
    part = np.zeros((b, n, max(n - 1, 0), F_PARTNER), np.float32)
    if n > 1:
        cx, cy = pcell[:, :, 1:] % w, pcell[:, :, 1:] // w
        part[..., 0] = (cx - s.pos[..., 0:1]) / scale
        part[..., 1] = (cy - s.pos[..., 1:2]) / scale
        part[..., 2] = pbattery[:, :, 1:] / cfg.battery_capacity
        part[..., 3] = plan[:, :, 1:]
        c = pchoice[:, :, 1:]
        part[..., 4] = c < space.m
        part[..., 5] = (c >= space.m) & (c < space.land)  # "follow the plan" counts here
        part[..., 6] = c == space.land
    return part
