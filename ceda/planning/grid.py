"""Shortest paths on the 4-connected grid over static obstacles.

Distance fields come from SciPy's compiled breadth-first search (measured: one field of a
50 × 50 map in ~0.2 ms when batched, against ~1.5 ms for a NumPy frontier loop) and are
cached per target cell, so a map that stays fixed across episodes pays for each field once.
Cells are flat indices ``y * W + x``.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable
from typing import ClassVar

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

UNREACHABLE = np.int32(1 << 20)

# action order of the environment: UP (y+1), DOWN (y-1), LEFT (x-1), RIGHT (x+1)
MOVES = np.array([[0, 1], [0, -1], [-1, 0], [1, 0]], dtype=np.int64)


def cached_fields(
    cache: dict[int, np.ndarray],
    targets: np.ndarray,
    compute: Callable[[list[int]], np.ndarray],
    width: int,
    dtype: type,
) -> np.ndarray:
    """Rows of per-target fields ``[K, width]``, computing only targets not in ``cache``."""
    targets = np.asarray(targets, dtype=np.int64).reshape(-1)
    missing = sorted({int(t) for t in targets} - cache.keys())
    if missing:
        for t, row in zip(missing, compute(missing)):
            row.setflags(write=False)
            cache[t] = row
    if len(targets) == 0:
        return np.zeros((0, width), dtype=dtype)
    return np.stack([cache[int(t)] for t in targets])


class GridGraph:
    """The free cells of one obstacle map and their shortest-path distances."""

    _cache: ClassVar[OrderedDict[bytes, GridGraph]] = OrderedDict()
    _cache_size: ClassVar[int] = 64

    def __init__(self, obstacles: np.ndarray) -> None:
        obstacles = np.asarray(obstacles, dtype=bool)
        self.height, self.width = obstacles.shape
        self.obstacles = obstacles
        h, w = obstacles.shape
        n = h * w
        self.size = n
        free = ~obstacles
        # neighbour table in MOVES order; the sentinel index n stands for "blocked"
        nbr = np.full((n + 1, 4), n, dtype=np.int64)
        ys, xs = np.divmod(np.arange(n), w)
        for k, (dx, dy) in enumerate(MOVES):
            nx, ny = xs + dx, ys + dy
            ok = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < h)
            target = np.where(ok, ny * w + np.clip(nx, 0, w - 1), n)
            ok &= free.reshape(-1)[np.minimum(target, n - 1)] & free.reshape(-1)
            nbr[:n, k] = np.where(ok, target, n)
        self.neighbors = nbr
        src = np.repeat(np.arange(n), 4)
        dst = nbr[:n].reshape(-1)
        keep = dst < n
        self._graph = sp.csr_matrix(
            (np.ones(int(keep.sum())), (src[keep], dst[keep])), shape=(n, n)
        )
        self._fields: dict[int, np.ndarray] = {}

    @classmethod
    def for_map(cls, obstacles: np.ndarray) -> GridGraph:
        """The (process-wide cached) graph of an obstacle map."""
        obstacles = np.ascontiguousarray(obstacles, dtype=bool)
        key = hashlib.blake2b(
            obstacles.tobytes() + bytes(str(obstacles.shape), "ascii"), digest_size=16
        ).digest()
        graph = cls._cache.get(key)
        if graph is None:
            graph = cls(obstacles)
            cls._cache[key] = graph
            if len(cls._cache) > cls._cache_size:
                cls._cache.popitem(last=False)
        else:
            cls._cache.move_to_end(key)
        return graph

    def distance_fields(self, targets: np.ndarray) -> np.ndarray:
        """``int32[K, H*W + 1]`` distances from every cell to each target cell.

        The last column (the sentinel) is UNREACHABLE; obstacle cells are UNREACHABLE.
        """

        def compute(missing: list[int]) -> np.ndarray:
            # undirected graph: the distance from the target equals the distance to it
            d = np.atleast_2d(
                shortest_path(self._graph, unweighted=True, directed=True, indices=missing)
            )
            d = np.where(np.isfinite(d), d, UNREACHABLE).astype(np.int32)
            return np.concatenate([d, np.full((len(missing), 1), UNREACHABLE, np.int32)], axis=1)

        return cached_fields(self._fields, targets, compute, self.size + 1, np.int32)

    def distance(self, source: int, target: int) -> int:
        return int(self.distance_fields(np.array([target]))[0, source])

    def paths(self, sources: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Shortest paths for many (source, target) pairs at once.

        Returns ``cells int64[P, L]`` and ``valid bool[P, L]``: row p lists the cells from
        source p to target p inclusive. Ties break in the fixed order UP, DOWN, LEFT, RIGHT,
        so paths are deterministic.
        """
        sources = np.asarray(sources, dtype=np.int64).reshape(-1)
        targets = np.asarray(targets, dtype=np.int64).reshape(-1)
        p = len(sources)
        if p == 0:
            return np.zeros((0, 1), np.int64), np.zeros((0, 1), bool)
        fields = self.distance_fields(targets)
        rows = np.arange(p)
        remaining = fields[rows, sources]
        reachable = remaining < UNREACHABLE
        length = int(np.max(np.where(reachable, remaining, 0))) + 1
        cells = np.empty((p, length), dtype=np.int64)
        valid = np.zeros((p, length), dtype=bool)
        cur = sources.copy()
        for k in range(length):
            cells[:, k] = cur
            valid[:, k] = reachable & (remaining >= 0)
            nbr = self.neighbors[cur]  # [P, 4]
            nd = fields[rows[:, None], nbr]  # [P, 4]
            step = np.argmax(nd == (remaining - 1)[:, None], axis=1)
            moving = remaining > 0
            cur = np.where(moving, nbr[rows, step], cur)
            remaining = remaining - 1
        return cells, valid

    def first_moves(self, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Action (0–3, MOVES order) of a shortest path's first step for each pair, or -1
        where source == target or the target is unreachable."""
        sources = np.asarray(sources, dtype=np.int64).reshape(-1)
        targets = np.asarray(targets, dtype=np.int64).reshape(-1)
        if len(sources) == 0:
            return np.zeros(0, dtype=np.int64)
        fields = self.distance_fields(targets)
        rows = np.arange(len(sources))
        here = fields[rows, sources]
        nd = fields[rows[:, None], self.neighbors[sources]]
        move = np.argmax(nd == (here - 1)[:, None], axis=1)
        return np.where((here > 0) & (here < UNREACHABLE), move, -1)
