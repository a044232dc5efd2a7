"""Hazard-aware shortest paths: expected steps and expected battery under move failures.

A move out of cell ``u`` succeeds with probability ``q(u) = (1 − p_fail·[signal]) ·
(1 − p_wind·[wind])`` (SPEC §2), so leaving ``u`` takes ``1/q(u)`` attempts on average.
Edge ``u → v`` of a :class:`CostField` weighs ``leave[u] + enter[v]``:

* expected steps (:func:`step_field`): ``leave = 1/q``, ``enter = penalty·[v in a hazard]``
  (the penalty keeps paths out of zones that cost battery and reward);
* expected energy (:func:`energy_field`): each failed attempt drains where the drone is,
  the successful one where it arrives: ``leave = (1/q − 1)·drain``, ``enter = drain``.

Fields change with the hazards, so planners rebuild them after each refresh.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from ceda.planning.grid import MOVES, GridGraph, cached_fields


class CostField:
    """Shortest-path costs to targets on a grid with per-cell leave/enter costs."""

    def __init__(self, graph: GridGraph, leave: np.ndarray, enter: np.ndarray) -> None:
        self.graph = graph
        n = graph.size
        self.enter = np.asarray(enter, dtype=np.float64)
        src = np.repeat(np.arange(n), len(MOVES))
        dst = graph.neighbors[:n].reshape(-1)
        keep = dst < n
        src, dst = src[keep], dst[keep]
        weight = np.asarray(leave, dtype=np.float64)[src] + self.enter[dst]
        # reversed edges: Dijkstra from a target gives the cost of reaching it from any cell
        self._reverse = sp.csr_matrix((weight, (dst, src)), shape=(n, n))
        self._fields: dict[int, np.ndarray] = {}

    def fields(self, targets: np.ndarray) -> np.ndarray:
        """``float64[K, H*W + 1]``: cost from every cell to each target (inf if unreachable;
        the last, sentinel column is inf)."""

        def compute(missing: list[int]) -> np.ndarray:
            d = np.atleast_2d(dijkstra(self._reverse, directed=True, indices=missing))
            return np.concatenate([d, np.full((len(missing), 1), np.inf)], axis=1)

        return cached_fields(self._fields, targets, compute, self.graph.size + 1, np.float64)

    def first_moves(self, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Best first move (0–3, UP DOWN LEFT RIGHT) from each source towards its target;
        -1 where source and target coincide or the target is unreachable."""
        sources = np.asarray(sources, dtype=np.int64).reshape(-1)
        targets = np.asarray(targets, dtype=np.int64).reshape(-1)
        if len(sources) == 0:
            return np.zeros(0, dtype=np.int64)
        f = self.fields(targets)
        rows = np.arange(len(sources))
        nbr = self.graph.neighbors[sources]  # [K, 4]; the sentinel where blocked
        n = self.graph.size
        total = (
            np.where(nbr < n, self.enter[np.minimum(nbr, n - 1)], np.inf) + f[rows[:, None], nbr]
        )
        move = np.argmin(total, axis=1)
        ok = (sources != targets) & np.isfinite(total[rows, move])
        return np.where(ok, move, -1)


def _success(wind: np.ndarray, signal: np.ndarray, p_wind: float, p_fail: float) -> np.ndarray:
    q = (1.0 - p_fail * signal.reshape(-1)) * (1.0 - p_wind * wind.reshape(-1))
    return np.maximum(q, 1e-3)


def step_field(
    graph: GridGraph,
    wind: np.ndarray,
    signal: np.ndarray,
    p_wind: float,
    p_fail: float,
    hazard_penalty: float = 0.5,
) -> CostField:
    """Expected steps (plus a small penalty per hazard cell entered)."""
    q = _success(wind, signal, p_wind, p_fail)
    hazard = (wind.reshape(-1) | signal.reshape(-1)).astype(np.float64)
    return CostField(graph, 1.0 / q, hazard_penalty * hazard)


def energy_field(
    graph: GridGraph,
    wind: np.ndarray,
    signal: np.ndarray,
    p_wind: float,
    p_fail: float,
    drain_base: float,
    drain_wind: float,
) -> CostField:
    """Expected battery units to reach a target."""
    q = _success(wind, signal, p_wind, p_fail)
    drain = np.where(wind.reshape(-1), drain_wind, drain_base)
    return CostField(graph, (1.0 / q - 1.0) * drain, drain)
