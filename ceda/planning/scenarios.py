"""Sampled futures and their consensus, for the multiple scenario approach (Bent & Van
Hentenryck 2004) of ``pyvrp_msa`` (:mod:`ceda.policies.msa`).

Everything here reads only what an online policy may know: the public spawn process
(roster size, ``n_init``, spawn interval, triage distribution, spawn layout, cluster
radius), the map, and the patients seen so far. Draws are counter-based (:mod:`ceda.rng`):
a pure hash of the episode key and the counters the caller passes, so a sample never
depends on the batch or on earlier draws.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from ceda import rng as crng

IDLE = -1  # a first decision: no patient (the drone waits near its landing zone)
WAIT = -2  # a first decision: a sampled future patient (the drone waits near it)


def spawn_steps(num_patients: int, n_init: int, interval: int) -> np.ndarray:
    """The public spawn schedule (SPEC §1): roster patient i spawns at step 0 when
    ``i < n_init``, else at ``(i - n_init + 1) * interval``."""
    idx = np.arange(num_patients)
    return np.where(idx < n_init, 0, (idx - n_init + 1) * interval).astype(np.int64)


@dataclass(frozen=True)
class Futures:
    """K sampled futures of the same F patients still to come: ``cells int64[K, F]``
    (flat) and ``triage int64[K, F]`` (initial weights 1-3)."""

    cells: np.ndarray
    triage: np.ndarray


def sample_futures(
    key: int,
    counters: tuple[int, ...],
    allowed: np.ndarray,
    seen: np.ndarray,
    shape: tuple[int, int],
    triage_probs: np.ndarray,
    width: int,
    clusters: tuple[int, int] | None = None,
) -> Futures:
    """Sample ``shape = (K, F)`` future patients.

    ``allowed`` (bool per flat cell): where a patient may spawn (free, not a landing zone,
    start cell or a seen patient's cell). ``clusters`` None (the ``uniform`` layout): cells
    uniform over ``allowed``. ``clusters = (sites, radius)`` (the ``clusters`` layout, whose
    sites are drawn per episode and are not public): the empirical distribution of the
    ``seen`` cells, smoothed by a uniform square of Chebyshev radius ``radius`` (a seen
    patient drawn uniformly, then an allowed cell uniformly within ``radius`` of it), mixed
    with the uniform layout for the sites not seen yet: with probability ``(sites - s) /
    sites``, where ``s`` counts the groups of seen cells within ``2 * radius`` of each other
    (the sites seen so far, at most ``sites``). Triage from ``triage_probs``. The draws are
    ``crng.uniform(key, *counters, k, f, c)``, four per patient."""
    k, f = shape
    u = crng.uniform(np.uint64(key), *counters, *np.ogrid[:k, :f, :4])  # [K, F, 4]
    pool = np.flatnonzero(allowed)
    cells = pool[np.minimum((u[..., 0] * len(pool)).astype(np.int64), len(pool) - 1)]
    if clusters is not None and len(seen):
        sites, radius = clusters
        seen = np.asarray(seen, dtype=np.int64)
        ys, xs = np.divmod(seen, width)
        unseen = max(sites - _groups(xs, ys, 2 * radius), 0) / sites
        near = _near_pools(allowed.reshape(-1, width), xs, ys, radius)
        pick = np.minimum((u[..., 1] * len(seen)).astype(np.int64), len(seen) - 1)
        for idx in np.ndindex(k, f):
            cand = near[int(pick[idx])]
            if u[idx][3] >= unseen and len(cand):
                cells[idx] = cand[min(int(u[idx][0] * len(cand)), len(cand) - 1)]
    cdf = np.cumsum(np.asarray(triage_probs, dtype=np.float64))
    triage = np.minimum(np.searchsorted(cdf, u[..., 2] * cdf[-1], side="right"), len(cdf) - 1)
    return Futures(cells=cells.astype(np.int64), triage=(triage + 1).astype(np.int64))


def _groups(xs: np.ndarray, ys: np.ndarray, reach: int) -> int:
    """Connected groups of points linked when within Chebyshev distance ``reach``."""
    near = np.maximum(np.abs(xs[:, None] - xs[None, :]), np.abs(ys[:, None] - ys[None, :]))
    label = np.arange(len(xs))
    for _ in range(len(xs)):  # min-label propagation: at most len(xs) rounds
        nxt = np.where(near <= reach, label[None, :], len(xs)).min(axis=1)
        if (nxt == label).all():
            break
        label = nxt
    return len(np.unique(label))


def _near_pools(allowed: np.ndarray, xs: np.ndarray, ys: np.ndarray, r: int) -> list[np.ndarray]:
    """Per seen cell, the allowed flat cells within Chebyshev distance r (in cell order)."""
    h, w = allowed.shape
    out = []
    for x, y in zip(xs.tolist(), ys.tolist()):
        y0, y1, x0, x1 = max(y - r, 0), min(y + r + 1, h), max(x - r, 0), min(x + r + 1, w)
        yy, xx = np.nonzero(allowed[y0:y1, x0:x1])
        out.append((yy + y0) * w + xx + x0)
    return out


def consensus(first: np.ndarray) -> np.ndarray:
    """Per vehicle, the most frequent first decision over the scenarios, one patient per
    vehicle.

    ``first int[K, V]``: in scenario k, vehicle v's first decision: a patient (index >= 0),
    :data:`WAIT` or :data:`IDLE`. (vehicle, decision) pairs are taken by vote count, most
    first; ties go to a patient before waiting before idling, then to the lower vehicle,
    then the lower patient. A pair is skipped when its vehicle is decided or its patient
    taken (waiting and idling are never taken). A vehicle left with nothing (all its
    patients went to others) idles."""
    v = first.shape[1]
    votes = Counter((int(d), int(x)) for row in first for d, x in enumerate(row))
    rank = {IDLE: 2, WAIT: 1}
    order = sorted(votes, key=lambda p: (-votes[p], rank.get(p[1], 0), p[0], p[1]))
    out = np.full(v, IDLE, dtype=np.int64)
    decided: set[int] = set()
    taken: set[int] = set()
    for d, x in order:
        if d in decided or x in taken:
            continue
        out[d] = x
        decided.add(d)
        if x >= 0:
            taken.add(x)
    return out


def medoid(cells: np.ndarray, width: int) -> int:
    """The cell of ``cells`` (flat) with the least summed Manhattan distance to the others
    (ties: the first): a representative wait cell of sampled targets that is itself a cell
    a patient may spawn on."""
    ys, xs = np.divmod(np.asarray(cells, dtype=np.int64), width)
    cost = (np.abs(xs[:, None] - xs[None, :]) + np.abs(ys[:, None] - ys[None, :])).sum(axis=1)
    return int(cells[int(np.argmin(cost))])
