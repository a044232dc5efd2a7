"""The labels of ``ceda train-imitate``: episodes flown by a network or the expert, every
decision labelled with the expert's (:mod:`ceda.agents.imitation` trains on them).

Apart from the trainer so that the backends' job function (:func:`ceda.experiments.jobs.
execute`, kind ``labels``) can import it without importing the trainer, which runs the
backends.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ceda.agents.checkpoint import load_checkpoint
from ceda.agents.set_network import SetQNetwork
from ceda.agents.set_policy import SetPolicy, set_sizes
from ceda.agents.tokens import F_PARTNER, F_PATIENT, Tokens
from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.types import PatientStatus

_ACTIVE = int(PatientStatus.ACTIVE)
_PENDING = int(PatientStatus.PENDING)
# the aggregate's padding; training and validation worlds are capped to fit it
M_PAD, P_PAD = 64, 15


def label_sets(
    expert: Any,
    env: VecDroneDeliveryEnv,
    policy: SetPolicy,
    legal: np.ndarray,
    fallback: Any = None,
) -> np.ndarray:
    """``bool[B, N, A]``: per drone, the choices of ``policy``'s space that fly where the
    expert would. The expert's route head, if active: that patient; if still to spawn (a
    clairvoyant expert): the waiting choices (hold, stages) nearest its cell; nothing left
    to serve: land. A drone the expert leaves idle while patients may still come is
    labelled by ``fallback`` (a scheduler, whose claim or waiting cell it takes), else
    with hold (or land where legal)."""
    space = policy.space
    assert space is not None
    s, w = env.state, env.cfg.width
    b, n = s.landed.shape
    out = np.zeros((b, n, space.n), bool)
    here = s.pos[..., 1] * w + s.pos[..., 0]
    # the waiting choices and their cells: hold (the current cell), then the stages
    wait_idx = np.array([space.hold, *range(space.hold + 1, space.hold + 1 + space.k)])
    returning = getattr(expert, "_returning", np.zeros((b, n), bool))
    planned = space.planner is not None
    if planned:  # the plan is the fallback: "follow the plan" where the expert idles
        fallback = None
        plan_j, plan_cell = space.plan_patient, space.plan_cell
        zone = env.zones[:, 1] * w + env.zones[:, 0]
    claims = getattr(fallback, "_claims", None)
    reloc = getattr(fallback, "_reloc", None)

    def wait_near(e: int, i: int, cell: int) -> None:
        cells = np.concatenate([[here[e, i]], space.stages[e]])
        idx = wait_idx
        if planned and plan_j[e, i] < 0:  # the plan's waiting cell is a waiting choice
            cells, idx = np.append(cells, plan_cell[e, i]), np.append(wait_idx, space.plan)
        d = np.abs(cells % w - cell % w) + np.abs(cells // w - cell // w)
        out[e, i, idx[d == d.min()]] = True

    for e in range(b):
        pending = (s.status[e] == _PENDING).any()
        active = (s.status[e] == _ACTIVE).any()
        routes = _routes(expert, e, n)
        for i in range(n):
            if s.landed[e, i]:
                continue
            head = routes[i][0] if routes[i] else -1
            if returning[e, i] or (head < 0 and not pending and not active):
                out[e, i, space.land if legal[e, i, space.land] else space.hold] = True
                if planned and plan_j[e, i] < 0 and plan_cell[e, i] == zone[i] and not pending:
                    out[e, i, space.plan] = True  # the plan flies home and lands too
            elif head >= 0 and s.status[e, head] == _ACTIVE and legal[e, i, head]:
                out[e, i, head] = True
                if planned and plan_j[e, i] == head:
                    out[e, i, space.plan] = True
            elif head >= 0 and s.status[e, head] == _PENDING:
                cx, cy = s.roster.cell[e, head]
                wait_near(e, i, int(cy * w + cx))
            elif planned:
                out[e, i, space.plan] = True
                if plan_j[e, i] >= 0:
                    out[e, i, plan_j[e, i]] = True
            elif claims is not None and claims[e, i] >= 0 and legal[e, i, claims[e, i]]:
                out[e, i, claims[e, i]] = True
            elif reloc is not None and reloc.target[e, i] >= 0:
                wait_near(e, i, int(reloc.cells[e, reloc.target[e, i]]))
            else:
                out[e, i, space.hold] = True
                out[e, i, space.land] = legal[e, i, space.land]
    out &= legal
    # a label the legality removed (a patient expiring this step): hold
    out[..., space.hold] |= ~out.any(-1) & ~s.landed
    return out


def _routes(expert: Any, e: int, n: int) -> list[list[int]]:
    """Per drone, the roster indices the expert will serve next (a routing planner's
    plan; a scheduler's claim)."""
    if hasattr(expert, "routes"):
        return expert.routes(e)
    claims = getattr(expert, "_claims", None)
    if claims is None or claims.shape[0] <= e:
        return [[] for _ in range(n)]
    return [[int(c)] if c >= 0 else [] for c in claims[e]]


def _pad(t: Tokens, legal: np.ndarray, labels: np.ndarray, rows: tuple) -> dict[str, np.ndarray]:
    """Rows ``(world, drone)`` of tokens, legality and labels, padded to ``M_PAD`` patients
    and ``P_PAD`` partners (choice order: patients, then hold, stages, [plan,] land)."""
    e, i = rows
    m, p = t.patients.shape[2], t.partners.shape[2]
    r = len(e)
    out = {
        "me": t.me[e, i],
        "patients": np.zeros((r, M_PAD, F_PATIENT), np.float32),
        "patient_mask": np.zeros((r, M_PAD), bool),
        "stages": t.stages[e, i],
        "partners": np.zeros((r, P_PAD, F_PARTNER), np.float32),
        "partner_mask": np.zeros((r, P_PAD), bool),
        "legal": np.zeros((r, M_PAD + legal.shape[-1] - m), bool),
        "label": np.zeros((r, M_PAD + legal.shape[-1] - m), bool),
    }
    out["patients"][:, :m] = t.patients[e, i]
    out["patient_mask"][:, :m] = t.patient_mask[e, i]
    out["partners"][:, :p] = t.partners[e, i]
    out["partner_mask"][:, :p] = t.partner_mask[e, i]
    for key, src in (("legal", legal), ("label", labels)):
        out[key][:, :m] = src[e, i, :m]
        out[key][:, M_PAD:] = src[e, i, m:]
    return out


def labelled_episodes(
    world: EnvConfig,
    seeds: list[int],
    net: SetQNetwork | None,
    expert_name: str = "oracle",
    decide_every: int = 10,
    fallback_name: str = "",
    planner: str = "",
) -> dict[str, Any]:
    """Episodes of ``world`` on ``seeds`` played together, flown by ``net`` (greedy) or,
    when ``net`` is None, by the expert; every airborne drone's decision labelled with the
    expert's (:func:`label_sets`). Returns the padded rows (``me``, ``patients``, …,
    ``legal``, ``label``), ``agree`` (rows where the flown choice was in the label) and the
    SPEC §5 records of the flown episodes in seed order."""
    from ceda.policies.resolve import resolve_policy

    b = len(seeds)
    env = VecDroneDeliveryEnv(b, world, seed=0, autoreset=False)
    obs = env.reset_worlds(list(range(b)), seeds)
    expert = resolve_policy(expert_name, world)
    expert.reset(env)
    # with a planner the plan labels the idle drones (label_sets): no fallback to run
    fallback = resolve_policy(fallback_name, world) if fallback_name and not planner else None
    if fallback is not None:
        fallback.reset(env)
    flies_expert = net is None
    if net is None:
        net = SetQNetwork(mix=False, plan=bool(planner))  # tokens only: the expert flies
    learner = SetPolicy(net, decide_every=decide_every, planner=planner)
    learner.reset(env)
    chunks: list[dict[str, np.ndarray]] = []
    agree: list[np.ndarray] = []
    live = np.ones(b, bool)
    records: list[dict[str, Any] | None] = [None] * b
    while live.any():
        expert_moves = expert.act(obs, env)  # every step: its plan follows the world
        if fallback is not None:
            fallback.act(obs, env)
        before = learner.choice.copy()
        choice, decided, t, legal = learner.decide(env)
        if t is not None:
            labels = label_sets(expert, env, learner, legal, fallback)
            due = decided[:, None] & live[:, None] & ~env.state.landed
            due &= ~learner.space.returning  # type: ignore[union-attr]
            rows = np.nonzero(due)
            if len(rows[0]):
                chunks.append(_pad(t, legal, labels, rows))
                agree.append(labels[rows[0], rows[1], choice[rows]])
            if flies_expert:  # the partners' tokens show what the drones are doing
                learner.choice = np.where(due, labels.argmax(-1), before)
                choice = learner.choice.copy()
        own = learner.execute(choice, decided, env)  # keeps the space's anchors in step
        res = env.step(expert_moves if flies_expert else own)
        obs = res.obs
        ended = (res.terminated | res.truncated) & live
        for w in np.flatnonzero(ended):
            records[w] = res.info["metrics"][w]
        live &= ~ended
    rows_out = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]} if chunks else {}
    return {
        "rows": rows_out,
        "agree": np.concatenate(agree) if agree else np.zeros(0, bool),
        "records": records,
    }


def labels_job(spec: dict[str, Any]) -> dict[str, Any]:
    """The backends' ``labels`` job (:func:`ceda.experiments.jobs.execute` dispatches
    ``kind = "labels"`` here): ``env`` (an EnvConfig dict), ``seeds``, ``model`` (a
    token-set checkpoint path whose network flies, or ``""``: the expert flies),
    ``expert``, ``fallback`` (``""``: none) and ``decide_every``. Returns
    :func:`labelled_episodes`'s result (NumPy arrays: these results are not cached as
    JSON)."""
    import torch

    if torch.get_num_threads() != 1:  # one thread: the same floats in every backend
        torch.set_num_threads(1)
    t0 = time.perf_counter()
    world = EnvConfig.from_dict(spec["env"])
    net = None
    if spec.get("model"):
        data = load_checkpoint(spec["model"])
        net = SetQNetwork(**set_sizes(data, spec["model"]))
        net.load_state_dict(data["model"])
    out = labelled_episodes(
        world,
        [int(x) for x in spec["seeds"]],
        net,
        spec.get("expert", "oracle"),
        int(spec.get("decide_every", 10)),
        spec.get("fallback", ""),
        spec.get("planner", ""),
    )
    out["wall_s"] = time.perf_counter() - t0
    return out
