"""The smart baselines' path follower for every world at once (issue 16, part 4).

The same decisions as the per-world functions of :mod:`ceda.policies.schedulers`
(:func:`~ceda.policies.schedulers.drive`, :func:`~ceda.policies.schedulers.must_return`)
and the target executor's separation rule, bit for bit, with NumPy over worlds and drones
instead of Python over worlds (``tests/test_follower_batched.py`` runs the frozen
per-world code, :mod:`ceda.policies.follower_reference`, side by side and compares every
move; timings in docs/performance.md, "Path follower"). What makes it fast:

* the hazard-aware fields (expected steps, expected energy; :mod:`ceda.planning.hazard`)
  of every world live in one pool of rows, indexed by (world, target slot): slot ``i < N``
  is drone i's landing zone, slot ``N + j`` roster patient j. A row is computed (SciPy's
  Dijkstra on the same graph and weights as :class:`~ceda.planning.hazard.CostField`) the
  first time a decision reads it after the world's hazards, map or that patient's cell
  changed, so a target nobody flies to costs nothing; with numba installed the rows come
  from a compiled bucket queue (:func:`dial`) instead, the same floats ~3× faster;
* the battery rule (and the smart baselines' battery and horizon tests of a claim,
  :meth:`cost_bounds`) reads an exact field only where bounds from the breadth-first
  distance cannot settle it (``hops × lightest edge ≤ cost ≤ hops × heaviest edge``,
  with rounding slack, through the rule's monotone formula): a drone far from its
  reserve and from the horizon needs no energy field at all;
* the give-way and separation rules run over the drones in their fixed order, each
  drone's test vectorized over the worlds.
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from ceda.env.types import Action
from ceda.planning.grid import UNREACHABLE, GridGraph

if TYPE_CHECKING:
    from ceda.config import EnvConfig
    from ceda.env.core import VecDroneDeliveryEnv

_LAND = int(Action.LAND)
# relative slack on the bounds of a field value: a path of k edges summed in float64 is
# within k · 2^-53 of its exact sum, and k < 10^7 on any allowed grid (1024 × 1024)
_SLACK = 1e-8
_HAZARD_PENALTY = 0.5  # step_field's default, the one the smart baselines use


class _GraphTables:
    """What the follower needs of one obstacle map: neighbours, breadth-first distances
    and first moves to each landing zone, and the layout of CostField's reversed CSR."""

    def __init__(self, graph: GridGraph, zone_cells: np.ndarray) -> None:
        n = graph.size
        self.graph = graph
        self.neighbors = graph.neighbors  # [n + 1, 4], the sentinel n where blocked
        self.hop = graph.distance_fields(zone_cells)  # int32 [N, n + 1]
        # GridGraph.first_moves(cell, zone) for every cell, as one table per zone
        here = self.hop[:, :n]
        nd = self.hop[:, graph.neighbors[:n]]  # [N, n, 4]
        move = np.argmax(nd == (here - 1)[..., None], axis=2)
        move = np.where((here > 0) & (here < UNREACHABLE), move, -1)
        self.hover = np.concatenate([move, np.full((len(zone_cells), 1), -1)], axis=1)
        # CostField's edges (u -> v, weight leave[u] + enter[v]) reversed into CSR; the
        # layout does not depend on the weights, so each world's matrix reuses it
        src = np.repeat(np.arange(n), 4)
        dst = graph.neighbors[:n].reshape(-1)
        keep = dst < n
        src, dst = src[keep], dst[keep]
        marker = sp.csr_matrix(
            (np.arange(1, len(src) + 1, dtype=np.float64), (dst, src)), shape=(n, n)
        )
        order = marker.data.astype(np.int64) - 1
        self.src, self.dst = src[order], dst[order]
        self.matrix = marker  # its data is each world's weights in turn


class _GraphSet:
    """The maps in use, stacked so a gather over worlds is one fancy index (``slot``)."""

    def __init__(self, zone_cells: np.ndarray) -> None:
        self.zone_cells = zone_cells
        self.tables: list[_GraphTables] = []
        self._slot: dict[int, int] = {}
        self.neighbors = np.zeros((0, 0, 4), np.int64)
        self.hop = np.zeros((0, 0, 0), np.int32)
        self.hover = np.zeros((0, 0, 0), np.int64)

    def slot(self, graph: GridGraph) -> int:
        k = self._slot.get(id(graph))
        if k is not None and self.tables[k].graph is graph:
            return k
        t = _GraphTables(graph, self.zone_cells)
        k = len(self.tables)
        if k == len(self.neighbors):  # grow by doubling: a new map per episode stays cheap
            cap = max(1, 2 * k)
            self.neighbors = _grow(self.neighbors, cap, t.neighbors)
            self.hop = _grow(self.hop, cap, t.hop)
            self.hover = _grow(self.hover, cap, t.hover)
        self.neighbors[k], self.hop[k], self.hover[k] = t.neighbors, t.hop, t.hover
        self.tables.append(t)
        self._slot[id(graph)] = k
        return k


def _grow(a: np.ndarray, cap: int, like: np.ndarray) -> np.ndarray:
    out = np.zeros((cap, *like.shape), like.dtype)
    if len(a):
        out[: len(a)] = a
    return out


class _FieldStore:
    """Rows ``float64[C + 1]`` (cost from every cell to one target; the sentinel column
    inf) for (world, slot) pairs, in one growing pool with a free list."""

    def __init__(self, b: int, slots: int, width: int) -> None:
        self.index = np.full((b, slots), -1, np.int64)
        self.rows = np.zeros((0, width))
        self._free: list[int] = []

    def release(self, worlds: np.ndarray, slots: np.ndarray | None = None) -> None:
        if slots is None:
            idx = self.index[worlds]
            self.index[worlds] = -1
        else:
            idx = self.index[worlds, slots]
            self.index[worlds, slots] = -1
        self._free.extend(idx[idx >= 0].tolist())

    def allocate(self, k: int) -> np.ndarray:
        if len(self._free) < k:
            old = len(self.rows)
            grow = max(k - len(self._free), old, 16)
            self.rows = np.concatenate([self.rows, np.zeros((grow, self.rows.shape[1]))])
            self._free.extend(range(old, old + grow))
        out = np.asarray(self._free[-k:], np.int64)
        del self._free[-k:]
        return out


class BatchedFollower:
    """Fields, the battery rule, first moves, hovering, give-way and separation for all
    worlds of a :class:`~ceda.env.core.VecDroneDeliveryEnv`."""

    def __init__(self, extra: int = 0) -> None:
        """``extra``: target slots beyond zones and patients (slot ``N + M + k``), whose
        cells the caller keeps in :attr:`extra_cells` (``int64[B, extra]``, flat) before
        each :meth:`sync`: staging cells a policy may fly to."""
        self._shape: tuple[int, int, int, int] | None = None
        self._cfg: EnvConfig | None = None
        self.extra = extra
        self.extra_cells: np.ndarray | None = None

    # ------------------------------------------------------------------ bookkeeping

    def forget(self, worlds: np.ndarray | None = None) -> None:
        """Drop the fields of ``worlds`` (all worlds when None): a reset world may have a
        new map."""
        if self._shape is None:
            return
        if worlds is None:
            self._shape = None
            return
        w = np.asarray(worlds, np.int64).reshape(-1)
        self._stale[w] = True

    def sync(self, env: VecDroneDeliveryEnv) -> None:
        """Bring the per-world data up to date with the world (call once per step)."""
        s, cfg = env.state, env.cfg
        b, n = s.pos.shape[:2]
        m, c = s.status.shape[1], cfg.width * cfg.height
        if self._shape != (b, n, m, c) or (cfg is not self._cfg and cfg != self._cfg):
            self._allocate(env, b, n, m, c)  # the weights, bounds and zones follow cfg
        self._cfg = cfg
        changed = self._stale.copy()
        self._stale[:] = False
        graphs, mine = env.graphs, self._graph_of
        for e in range(b):
            if graphs[e] is not mine[e]:
                changed[e] = True
        # the hazards: one comparison of the whole planes, world by world only if needed
        for plane, seen in ((s.wind, self._wind), (s.signal, self._signal)):
            if not np.array_equal(plane, seen):
                changed |= (plane != seen).any(axis=(1, 2))
        if changed.any():
            self._new_epoch(env, np.flatnonzero(changed))
        cells = s.roster.cell[..., 1] * cfg.width + s.roster.cell[..., 0]
        if self.extra:
            if self.extra_cells is None or self.extra_cells.shape != (b, self.extra):
                raise ValueError(f"extra_cells must be int64[{b}, {self.extra}] before sync")
            cells = np.concatenate([cells, self.extra_cells], axis=1)
        moved = cells != self.slot_cells[:, n:]
        if moved.any():  # a roster's cells are fixed for its episode, unless set by hand
            wi, j = np.nonzero(moved)
            for store in (self._steps, self._energy):
                store.release(wi, n + j)
            self.slot_cells[:, n:] = cells

    def _allocate(self, env: VecDroneDeliveryEnv, b: int, n: int, m: int, c: int) -> None:
        cfg = env.cfg
        self._shape = (b, n, m, c)
        self.c = c
        self._cfg = cfg
        self.zone_cells = env.zones[:, 1] * cfg.width + env.zones[:, 0]
        self._graphs = _GraphSet(self.zone_cells)
        self.gidx = np.zeros(b, np.int64)
        self._graph_of: list[GridGraph | None] = [None] * b
        self._stale = np.ones(b, bool)
        self._wind = np.zeros_like(env.state.wind)  # the padded planes last seen
        self._signal = np.zeros_like(env.state.signal)
        slots = n + m + self.extra
        self.slot_cells = np.full((b, slots), -1, np.int64)
        self.slot_cells[:, :n] = self.zone_cells
        # per world: the expected-steps field's leave and enter costs (enter with an inf
        # sentinel, so a blocked neighbour never wins an argmin); energy weights are built
        # only for the worlds that need an energy field
        self.enter = np.full((b, c + 1), np.inf)
        self._leave = np.zeros((b, c))
        self._cache: dict[tuple[int, str], Any] = {}  # per world and epoch: energy costs, CSR data
        self._steps = _FieldStore(b, slots, c + 1)
        self._energy = _FieldStore(b, slots, c + 1)
        self._edge_bounds(cfg)

    def _edge_bounds(self, cfg: EnvConfig) -> None:
        """Lightest and heaviest float weight any edge of either field can have: the same
        operations on the extreme inputs (each is monotone), so every world obeys them."""
        q_min = max((1.0 - cfg.p_fail) * (1.0 - cfg.p_wind), 1e-3)
        d_min, d_max = min(cfg.drain_base, cfg.drain_wind), max(cfg.drain_base, cfg.drain_wind)
        self._w_steps = (1.0, 1.0 / q_min + _HAZARD_PENALTY)
        self._w_energy = (d_min, (1.0 / q_min - 1.0) * d_max + d_max)
        self._buckets = {
            k: dial_buckets(*w) for k, w in (("steps", self._w_steps), ("energy", self._w_energy))
        }

    def _new_epoch(self, env: VecDroneDeliveryEnv, k: np.ndarray) -> None:
        """Worlds ``k`` have new hazards or a new map: their fields start over."""
        s, cfg = env.state, env.cfg
        self._wind[k] = s.wind[k]
        self._signal[k] = s.signal[k]
        for e in k.tolist():
            graph = env.graphs[e]
            self._graph_of[e] = graph
            self.gidx[e] = self._graphs.slot(graph)
            for key in ("energy", "steps data", "energy data"):
                self._cache.pop((e, key), None)
        if len(self._graphs.tables) > 2 * len(self.gidx) + 8:
            self._compact()
        self._steps.release(k)
        self._energy.release(k)
        # the same float operations as hazard.step_field, on [K, C]
        wind, signal = self._hazards(k)
        q = np.maximum((1.0 - cfg.p_fail * signal) * (1.0 - cfg.p_wind * wind), 1e-3)
        self._leave[k] = 1.0 / q
        self.enter[k, :-1] = _HAZARD_PENALTY * (wind | signal).astype(np.float64)

    def _hazards(self, k: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        """The wind and low-signal cells of worlds ``k``, ``bool[..., C]``."""
        cfg = self._cfg
        p, h, w = cfg.view_radius, cfg.height, cfg.width
        wind = self._wind[k, p : p + h, p : p + w]
        signal = self._signal[k, p : p + h, p : p + w]
        return wind.reshape(*wind.shape[:-2], -1), signal.reshape(*signal.shape[:-2], -1)

    def _compact(self) -> None:
        """Keep only the maps worlds still use (a new map per episode adds up)."""
        self._graphs = _GraphSet(self.zone_cells)
        for e, graph in enumerate(self._graph_of):
            if graph is not None:
                self.gidx[e] = self._graphs.slot(graph)

    # ------------------------------------------------------------------ fields

    def _costs(self, e: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
        """World e's per-cell leave and enter costs of ``kind``'s field: an edge u -> v
        weighs ``leave[u] + enter[v]`` (hazard.step_field / energy_field, the same floats)."""
        if kind == "steps":
            return self._leave[e], self.enter[e, :-1]
        got = self._cache.get((e, "energy"))
        if got is None:
            cfg = self._cfg
            wind, signal = self._hazards(e)
            q = np.maximum((1.0 - cfg.p_fail * signal) * (1.0 - cfg.p_wind * wind), 1e-3)
            drain = np.where(wind, cfg.drain_wind, cfg.drain_base)
            got = ((1.0 / q - 1.0) * drain, drain)
            self._cache[(e, "energy")] = got
        return got

    def _matrix(self, e: int, kind: str) -> sp.csr_matrix:
        """World e's reversed graph with ``kind``'s weights: the map's CSR layout with
        this world's data (the layout's matrix is shared; only its data is swapped)."""
        t = self._graphs.tables[self.gidx[e]]
        data = self._cache.get((e, kind + " data"))
        if data is None:
            leave, enter = self._costs(e, kind)
            data = leave[t.src] + enter[t.dst]
            self._cache[(e, kind + " data")] = data
        t.matrix.data = data
        return t.matrix

    def values(
        self, kind: str, worlds: np.ndarray, slots: np.ndarray, cells: np.ndarray
    ) -> np.ndarray:
        """Field values ``[K, ...]``: the ``kind`` ("steps" or "energy") cost from
        ``cells[k, ...]`` (flat cells, or the blocked sentinel C) to the target of slot
        ``slots[k]`` of world ``worlds[k]``, computing the rows that are missing."""
        store = self._steps if kind == "steps" else self._energy
        idx = store.index[worlds, slots]
        if (idx < 0).any():
            self._compute(kind, store, worlds[idx < 0], slots[idx < 0])
            idx = store.index[worlds, slots]
        return store.rows[idx.reshape(idx.shape + (1,) * (cells.ndim - 1)), cells]

    def _compute(
        self, kind: str, store: _FieldStore, worlds: np.ndarray, slots: np.ndarray
    ) -> None:
        """Fill the rows of these (world, slot) pairs, one Dijkstra call per world with
        the same graph, weights and sorted targets as CostField.fields: the same floats."""
        todo: dict[int, set[int]] = {}
        for e, slot in zip(worlds.tolist(), slots.tolist()):
            todo.setdefault(e, set()).add(slot)
        for e, wanted in todo.items():
            sl = sorted(wanted)
            cells = self.slot_cells[e, sl].tolist()
            targets = sorted(set(cells))
            at = {cell: i for i, cell in enumerate(targets)}
            d = self._search(e, kind, targets)
            r = store.allocate(len(sl))
            store.rows[r, :-1] = d[[at[c] for c in cells]]
            store.rows[r, -1] = np.inf
            store.index[e, sl] = r

    def _search(self, e: int, kind: str, targets: list[int]) -> np.ndarray:
        """``float64[len(targets), C]``: SciPy's Dijkstra, or with numba the bucket queue
        (:func:`dial`), which finds the same floats ~3× faster on these graphs."""
        kernel = _compiled_dial()
        delta, ring = self._buckets[kind]
        if kernel is None or delta == 0.0:
            return np.atleast_2d(dijkstra(self._matrix(e, kind), directed=True, indices=targets))
        layout = self._graphs.tables[self.gidx[e]].matrix
        leave, enter = self._costs(e, kind)
        out = np.empty((len(targets), self.c))
        sources = np.asarray(targets, np.int64)
        kernel(layout.indptr, layout.indices, leave, enter, sources, out, delta, ring)
        return out

    # ------------------------------------------------------------------ decisions

    def cost_bounds(self, kind: str, hops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(lo, hi)`` on a ``kind`` field value between cells ``hops`` breadth-
        first edges apart: every path has at least that many edges, the breadth-first one
        exactly that many, each weighing between the lightest and the heaviest edge (a
        float sum of k terms is within k · 2^-53 of the exact one: the slack). Unreachable
        pairs get inf, the field's own value there."""
        w = self._w_steps if kind == "steps" else self._w_energy
        far = hops >= UNREACHABLE
        h = np.where(far, 0, hops).astype(np.float64)
        lo = np.where(far, np.inf, h * (w[0] * (1.0 - _SLACK)))
        hi = np.where(far, np.inf, h * (w[1] * (1.0 + _SLACK)))
        return lo, hi

    def hops_home(self, worlds: np.ndarray, drones: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Breadth-first edges from ``cells`` to the landing zone of ``drones``."""
        return self._graphs.hop[self.gidx[worlds], drones, cells]

    def hops(self, worlds: np.ndarray, sources: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Breadth-first edges ``[K, S, Q]`` between ``sources[k, s]`` and ``cells[k, q]``
        in world ``worlds[k]`` (the grid graph is undirected; its fields are cached per
        map for the whole process)."""
        out = np.empty(sources.shape + cells.shape[1:], np.int64)
        g = self.gidx[worlds]
        for slot in np.unique(g).tolist():
            sel = np.flatnonzero(g == slot)
            uniq, inverse = np.unique(sources[sel], return_inverse=True)
            d = self._graphs.tables[slot].graph.distance_fields(uniq)
            out[sel] = d[inverse.reshape(len(sel), -1)[..., None], cells[sel][:, None, :]]
        return out

    def must_return(
        self,
        env: VecDroneDeliveryEnv,
        here: np.ndarray,
        ask: np.ndarray,
        safety: float,
        margin: float,
    ) -> np.ndarray:
        """:func:`ceda.policies.schedulers.must_return` for the drones in ``ask`` (bool[B,
        N]; False elsewhere): the exact fields are read only where bounds cannot tell."""
        s, horizon = env.state, env.cfg.horizon
        b, n = here.shape
        ask = ask & ~s.landed
        out = np.zeros((b, n), bool)
        if not ask.any():
            return out

        def rule(t: np.ndarray, battery: np.ndarray, steps: np.ndarray, energy: np.ndarray):
            reserve = safety * energy + margin
            return (battery <= reserve) | (t + safety * steps + 2 >= horizon)

        t = s.t[:, None]
        exact = ask
        if safety >= 0.0:  # the rule then fires more readily the dearer the way home
            hops = self.hops_home(np.arange(b)[:, None], np.arange(n)[None, :], here)
            (s_lo, s_hi), (e_lo, e_hi) = (
                self.cost_bounds("steps", hops),
                self.cost_bounds("energy", hops),
            )
            yes = rule(t, s.battery, s_lo, e_lo)  # fires even if the way is the cheapest
            no = ~rule(t, s.battery, s_hi, e_hi)  # holds off even if it is the dearest
            out = ask & yes
            exact = ask & ~yes & ~no
        if exact.any():
            wi, di = np.nonzero(exact)
            cells = here[wi, di]
            steps, energy = (self.values(k, wi, di, cells) for k in ("steps", "energy"))
            out[wi, di] = rule(s.t[wi], s.battery[wi, di], steps, energy)
        return out

    def next_cells(self, here: np.ndarray, act: np.ndarray, nbr: np.ndarray) -> np.ndarray:
        """Where each drone ends if its move succeeds (its cell for LAND or a blocked
        move); ``nbr``: the neighbours of ``here``, ``[..., 4]``."""
        flat = nbr.reshape(-1, 4)
        step = flat[np.arange(len(flat)), np.minimum(act, 3).reshape(-1)].reshape(act.shape)
        return np.where((act < _LAND) & (step < self.c), step, here)

    def neighbours(self, here: np.ndarray) -> np.ndarray:
        return self._graphs.neighbors[self.gidx[:, None], here]  # [B, N, 4]

    def drive(
        self,
        here: np.ndarray,
        slot: np.ndarray,
        cell: np.ndarray,
        hover: np.ndarray,
        airborne: np.ndarray,
        nbr: np.ndarray,
        keep: np.ndarray | None = None,
        may_stay: np.ndarray | None = None,
    ) -> np.ndarray:
        """:func:`ceda.policies.schedulers.drive` for every world: the first move of the
        hazard-aware path to each drone's target (``slot`` in the field store, ``cell``
        flat; LAND on arrival), hovering by the own zone where ``hover`` (the target is
        then the own zone), then giving way. ``keep`` (``bool[B, N]``): drones that hold
        their target cell instead of landing on it: there they step off onto a free
        neighbour, outside the hazards where one is (:meth:`step_off`), and back.
        ``may_stay`` (``bool[B, N]``): drones whose move may fail; following one into the
        cell it leaves then counts as a clash too (the planners' ``_avoid_drones``)."""
        act = self.first_moves(here, slot, cell, nbr, ~hover)
        away = hover & (here != cell)
        if away.any():
            wi, di = np.nonzero(away)
            move = self._graphs.hover[self.gidx[wi], di, here[wi, di]]
            act[wi, di] = np.where(move >= 0, move, _LAND)
        home = hover & (here == cell)
        if home.any():  # step off the zone onto a cell no other drone is on, then back
            act = self.step_off(here, home, act, nbr)
        if keep is not None and (keep & (here == cell)).any():
            act = self.step_off(here, keep & (here == cell), act, nbr, calm=True)
        return self._give_way(here, slot, act, airborne, nbr, may_stay)

    def in_hazard(self, here: np.ndarray) -> np.ndarray:
        """``bool[B, N]``: drones on a wind or low-signal cell (where a move may fail)."""
        wind, signal = self._hazards(np.arange(here.shape[0]))
        return (wind | signal)[np.arange(here.shape[0])[:, None], here]

    def first_moves(
        self,
        here: np.ndarray,
        slot: np.ndarray,
        cell: np.ndarray,
        nbr: np.ndarray,
        where: np.ndarray | None = None,
    ) -> np.ndarray:
        """``int64[B, N]``: the first move of the hazard-aware shortest path from ``here``
        to the target of field ``slot`` at flat ``cell``, for the drones ``where`` (all
        when None); LAND where the drone is on the cell, the target is unreachable, or
        the drone is not in ``where``."""
        b, n = here.shape
        act = np.full((b, n), _LAND, np.int64)
        fly = here != cell if where is None else where & (here != cell)
        if fly.any():
            wi, di = np.nonzero(fly)
            cells = nbr[wi, di]  # [K, 4]
            total = self.enter[wi[:, None], cells] + self.values("steps", wi, slot[wi, di], cells)
            move = np.argmin(total, axis=1)
            ok = np.isfinite(total[np.arange(len(wi)), move])
            act[wi, di] = np.where(ok, move, _LAND)
        return act

    def step_off(
        self,
        here: np.ndarray,
        where: np.ndarray,
        act: np.ndarray,
        nbr: np.ndarray,
        calm: bool = False,
    ) -> np.ndarray:
        """Drones ``where`` (``bool[B, N]``) move to their first free neighbour cell that no
        other drone is on (LAND if none): how a multirotor on the grid holds a position.
        ``calm``: the first such cell outside every hazard where there is one (a move out
        of a hazard may fail, and wind drains three times the battery)."""
        n = here.shape[1]
        wi, di = np.nonzero(where)
        cells = nbr[wi, di]  # [K, 4]
        others = np.arange(n)[None, :] != di[:, None]  # [K, N]
        taken = ((cells[:, :, None] == here[wi][:, None, :]) & others[:, None, :]).any(2)
        free = (cells < self.c) & ~taken
        if calm:
            wind, signal = self._hazards(wi)
            inside = np.minimum(cells, self.c - 1)
            clean = free & ~(wind | signal)[np.arange(len(wi))[:, None], inside]
            free = np.where(clean.any(axis=1, keepdims=True), clean, free)
        act[wi, di] = np.where(free.any(axis=1), np.argmax(free, axis=1), _LAND)
        return act

    def _give_way(
        self,
        here: np.ndarray,
        slot: np.ndarray,
        act: np.ndarray,
        airborne: np.ndarray,
        nbr: np.ndarray,
        may_stay: np.ndarray | None = None,
    ) -> np.ndarray:
        """Where two airborne drones would meet in a cell or swap, the later one takes its
        cheapest move that clashes with nobody (``schedulers._avoid_drones``; ``may_stay``:
        see :meth:`drive`: drone 0 gives way only rather than follow one of those)."""
        n = here.shape[1]
        ids = np.arange(n)
        stay = np.zeros_like(airborne) if may_stay is None else may_stay
        # drone 0 has the way, except that it too does not follow a drone that may stay
        for j in range(0 if stay.any() else 1, n):
            ask = airborne[:, j] & (act[:, j] != _LAND)
            if not ask.any():
                continue
            nxt = self.next_cells(here, act, nbr)
            others = airborne & (ids != j)
            ask &= _clashes(nxt[:, j, None], nxt, here, here[:, j], others, stay)[:, 0]
            if j == 0:
                ask &= ((nxt[:, :1] == here) & stay & others).any(axis=1)
            if not ask.any():
                continue
            wi = np.flatnonzero(ask)
            cells = nbr[wi, j]
            clash = _clashes(cells, nxt[wi], here[wi], here[wi, j], others[wi], stay[wi])
            ok = (cells < self.c) & ~clash
            best, has = self._cheapest(wi, slot[wi, j], cells, ok)
            act[wi[has], j] = best[has]
        return act

    def separate(
        self,
        here: np.ndarray,
        slot: np.ndarray,
        act: np.ndarray,
        airborne: np.ndarray,
        nbr: np.ndarray,
    ) -> np.ndarray:
        """The target executor's separation rule (:func:`ceda.agents.actions.separate`'s
        contract): no airborne drone moves into another's cell, nor into a cell an
        earlier drone moves into; a drone breaking it takes its cheapest move that keeps
        it, or stays put (LAND)."""
        n = here.shape[1]
        act = act.copy()
        nxt = self.next_cells(here, act, nbr)
        ids = np.arange(n)
        for j in range(n):
            others = airborne & (ids != j)
            earlier = others & (ids < j)
            ask = airborne[:, j] & _banned(nxt[:, j, None], here, nxt, others, earlier)[:, 0]
            if not ask.any():
                continue
            wi = np.flatnonzero(ask)
            cells = nbr[wi, j]
            ok = (cells < self.c) & ~_banned(cells, here[wi], nxt[wi], others[wi], earlier[wi])
            best, has = self._cheapest(wi, slot[wi, j], cells, ok)
            act[wi, j] = np.where(has, best, _LAND)
            nxt[wi, j] = self.next_cells(here[wi, j], act[wi, j], cells)
        return act

    def _cheapest(
        self, wi: np.ndarray, slot: np.ndarray, cells: np.ndarray, ok: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Of the allowed moves ``ok [K, 4]``, the one with the least ``enter + field``
        (ties: the first; all infinite: the first allowed), as ``min((cost, k))`` does."""
        has = ok.any(axis=1)
        best = np.zeros(len(wi), np.int64)
        if has.any():
            k = np.flatnonzero(has)
            c = np.where(ok[k], cells[k], 0)
            cost = self.enter[wi[k, None], c] + self.values("steps", wi[k], slot[k], c)
            cost = np.where(ok[k], cost, np.inf)
            pick = np.argmin(cost, axis=1)
            none = ~np.isfinite(cost[np.arange(len(k)), pick])
            best[k] = np.where(none, np.argmax(ok[k], axis=1), pick)
        return best, has


def _clashes(
    cells: np.ndarray,
    nxt: np.ndarray,
    here: np.ndarray,
    here_j: np.ndarray,
    others: np.ndarray,
    stay: np.ndarray,
) -> np.ndarray:
    """``bool[K, C]``: would drone j in ``cells[k, c]`` meet another airborne drone there,
    or swap with one (that drone stays in its cell and moves into j's), or follow one
    whose move may fail (``stay``, ``bool[K, N]``) into the cell it leaves?"""
    hit = cells[:, :, None] == nxt[:, None, :]
    left = (nxt == here_j[:, None]) | stay
    hit |= (cells[:, :, None] == here[:, None, :]) & left[:, None, :]
    return (hit & others[:, None, :]).any(axis=2)


def _banned(
    cells: np.ndarray, here: np.ndarray, nxt: np.ndarray, others: np.ndarray, earlier: np.ndarray
) -> np.ndarray:
    """``bool[K, C]``: is ``cells[k, c]`` another airborne drone's cell, or the cell an
    earlier one moves into?"""
    hit = (cells[:, :, None] == here[:, None, :]) & others[:, None, :]
    hit |= (cells[:, :, None] == nxt[:, None, :]) & earlier[:, None, :]
    return hit.any(axis=2)


# ---------------------------------------------------------------------------- bucket queue


def dial_buckets(lightest: float, heaviest: float) -> tuple[float, int]:
    """Bucket width (a power of two no wider than the lightest edge, so bucket bounds are
    exact floats) and ring size for :func:`dial`; width 0 where it does not apply (an
    edge may weigh 0, or the ring would be too long)."""
    if not lightest > 0.0:
        return 0.0, 0
    delta = 2.0 ** math.floor(math.log2(lightest))
    ring = int(heaviest / delta) + 4  # a relaxed cost lands at most heaviest/delta + 2 ahead
    return (delta, ring) if ring <= 1 << 16 else (0.0, 0)


def dial(
    indptr: np.ndarray,
    indices: np.ndarray,
    leave: np.ndarray,
    enter: np.ndarray,
    sources: np.ndarray,
    out: np.ndarray,
    delta: float,
    ring: int,
) -> None:
    """Costs to each of ``sources`` from every node, into ``out[s]`` (Dial's bucket
    queue), over the reversed graph in CSR form (row u lists the nodes v with an edge
    v -> u) whose edge v -> u weighs ``leave[v] + enter[u]``, each in ``[delta, (ring - 4)
    * delta]``: what SciPy's Dijkstra computes on the matrix with those weights.

    Every cost in bucket ``b`` (``[b·delta, (b+1)·delta)``) is final once the buckets
    before it are done: an edge adds at least ``delta``, so nothing in bucket ``b`` or
    later can lower it. Each cost is the least ``cost[u] + w`` over the in-edges of settled
    nodes, the float SciPy's Dijkstra computes, whatever the order within a bucket (the
    float sum is monotone in ``cost[u]``). Compiled by numba when installed; plain Python
    otherwise (what the tests run on small graphs)."""
    n = len(indptr) - 1
    cap = len(indices) + 1  # each edge is relaxed at most once, when its head settles
    nxt = np.empty(cap, np.int64)  # entry -> next entry of its bucket
    node = np.empty(cap, np.int64)
    head = np.empty(ring, np.int64)
    done = np.empty(n, np.bool_)
    inv = 1.0 / delta
    for s in range(len(sources)):
        cost = out[s]
        cost[:] = np.inf
        done[:] = False
        head[:] = -1
        cost[sources[s]] = 0.0
        node[0], nxt[0], head[0] = sources[s], -1, 0
        used, pending, b = 1, 1, 0
        while pending > 0:
            e = head[b % ring]
            head[b % ring] = -1
            while e >= 0:
                pending -= 1
                u = node[e]
                e = nxt[e]
                if done[u] or int(cost[u] * inv) != b:
                    continue  # settled already, or an entry its cost has since undercut
                done[u] = True
                cu, eu = cost[u], enter[u]
                for j in range(indptr[u], indptr[u + 1]):
                    v = indices[j]
                    c = cu + (leave[v] + eu)  # the edge's float weight, then the sum
                    if not done[v] and c < cost[v]:
                        cost[v] = c
                        k = int(c * inv) % ring
                        node[used], nxt[used], head[k] = v, head[k], used
                        used += 1
                        pending += 1
            b += 1


def _compiled_dial() -> Any:
    """:func:`dial` compiled by numba (cached on disk), or None without numba or with
    ``CEDA_NUMBA=0`` (then SciPy's Dijkstra runs: the same floats)."""
    global _dial_compiled
    if _dial_compiled is _UNSET:
        try:
            if os.environ.get("CEDA_NUMBA", "1") == "0":
                raise ImportError("CEDA_NUMBA=0")
            import numba
        except ImportError:
            _dial_compiled = None
        else:
            _dial_compiled = numba.njit(cache=True, nogil=True)(dial)
    return _dial_compiled


_UNSET: Any = object()
_dial_compiled: Any = _UNSET
