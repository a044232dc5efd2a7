"""Seeded instance creation: obstacle maps, episode rosters and hazard placement."""

from __future__ import annotations

import weakref

import numpy as np
from scipy import ndimage

from ceda import rng as crng
from ceda.config import EnvConfig
from ceda.errors import ConfigError
from ceda.planning import GridGraph
from ceda.planning.grid import UNREACHABLE

_FOUR = ndimage.generate_binary_structure(2, 1)


def _connected(free: np.ndarray) -> bool:
    _, count = ndimage.label(free, structure=_FOUR)
    return count <= 1


def make_obstacle_map(cfg: EnvConfig, rng: np.random.Generator) -> np.ndarray:
    """``bool[H, W]`` obstacle map (index ``[y, x]``) with ``cfg.num_obstacles`` cells.

    ``clustered`` grows blobs of 4–16 cells (debris, buildings); ``uniform`` scatters
    single cells. A cell is only added if every free cell stays 4-connected to every
    other (so to every landing zone and start cell); landing zones, start cells and their
    4-neighbours stay free. With ``start_cells: zones`` the protected set, and so the map of
    a ``map_seed``, is the one of the earlier start-on-the-zone reading.
    """
    h, w = cfg.height, cfg.width
    obstacles = np.zeros((h, w), dtype=bool)
    protected = np.zeros((h, w), dtype=bool)
    for x, y in dict.fromkeys(cfg.zones + cfg.starts):
        protected[y, x] = True
        for dx, dy in ((0, 1), (0, -1), (-1, 0), (1, 0)):
            if 0 <= x + dx < w and 0 <= y + dy < h:
                protected[y + dy, x + dx] = True
    target = cfg.num_obstacles
    placed = 0
    budget = 50 * target + 1000

    def try_add(x: int, y: int) -> bool:
        if not (0 <= x < w and 0 <= y < h) or obstacles[y, x] or protected[y, x]:
            return False
        obstacles[y, x] = True
        if _connected(~obstacles):
            return True
        obstacles[y, x] = False
        return False

    while placed < target and budget > 0:
        free_cells = np.flatnonzero(~obstacles & ~protected)
        if free_cells.size == 0:
            break
        y0, x0 = divmod(int(rng.choice(free_cells)), w)
        budget -= 1
        if not try_add(x0, y0):
            continue
        placed += 1
        if cfg.obstacle_layout == "uniform":
            continue
        blob = [(x0, y0)]
        size = int(rng.integers(4, 17))
        tries = 0
        while len(blob) < size and placed < target and tries < 8 * size:
            tries += 1
            bx, by = blob[int(rng.integers(len(blob)))]
            dx, dy = ((0, 1), (0, -1), (-1, 0), (1, 0))[int(rng.integers(4))]
            if try_add(bx + dx, by + dy):
                blob.append((bx + dx, by + dy))
                placed += 1
    if placed < target:
        raise ConfigError(
            f"env.num_obstacles = {target} cannot be placed on a {w}x{h} grid while keeping "
            f"every free cell connected (placed {placed}); use fewer obstacles"
        )
    return obstacles


def draw_roster(cfg: EnvConfig, obstacles: np.ndarray, rng: np.random.Generator) -> dict:
    """Draw one episode's whole roster (SPEC §1, decided there).

    Cells are distinct free cells that are not landing zones or start cells, so no two
    roster patients can ever share a cell, whatever the policy does. ``spawn_layout``
    ``uniform`` draws them uniformly (SPEC §1); ``clusters`` around incident sites
    (:func:`cluster_cells`).
    """
    m = cfg.num_patients
    w = obstacles.shape[1]
    allowed = ~obstacles.copy()
    for x, y in cfg.zones + cfg.starts:
        allowed[y, x] = False
    if cfg.spawn_layout == "clusters":
        flat, _ = cluster_cells(allowed, m, cfg.num_clusters, cfg.cluster_radius, rng)
    else:  # the draw of SPEC §1, unchanged: the same cells for the same seed
        flat = rng.choice(np.flatnonzero(allowed), size=m, replace=False)
    ys, xs = np.divmod(flat, w)
    idx = np.arange(m)
    spawn = np.where(idx < cfg.n_init, 0, (idx - cfg.n_init + 1) * cfg.spawn_interval)
    triage = rng.choice(3, size=m, p=np.asarray(cfg.triage_probs)) + 1
    a_rng = np.asarray(cfg.decay_a)[triage - 1]
    b_rng = np.asarray(cfg.decay_b)[triage - 1]
    decay_a = rng.uniform(a_rng[:, 0], a_rng[:, 1]) * cfg.decay_rate_scale
    decay_b = rng.uniform(b_rng[:, 0], b_rng[:, 1])
    th_s = rng.uniform(*cfg.theta_serious, size=m)
    th_c = rng.uniform(*cfg.theta_critical, size=m)
    bad = th_c >= th_s - cfg.theta_gap
    while bad.any():  # resample until θ_critical < θ_serious − gap (SPEC §1)
        k = int(bad.sum())
        th_s[bad] = rng.uniform(*cfg.theta_serious, size=k)
        th_c[bad] = rng.uniform(*cfg.theta_critical, size=k)
        bad = th_c >= th_s - cfg.theta_gap
    return {
        "spawn_step": spawn.astype(np.int64),
        "cell": np.stack([xs, ys], axis=-1).astype(np.int64),
        "triage": triage.astype(np.int64),
        "decay_a": decay_a,
        "decay_b": decay_b,
        "theta_serious": th_s,
        "theta_critical": th_c,
    }


def cluster_cells(
    allowed: np.ndarray, m: int, sites: int, radius: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``m`` distinct flat cells of ``allowed`` (``bool[H, W]``) around incident sites,
    and the site of each (flat cells, ``[m]`` each).

    ``sites`` site cells are drawn uniformly from the allowed cells (distinct while there
    are enough); each patient picks a site uniformly and a cell uniformly among the allowed
    cells still free within Chebyshev distance ``radius`` of it. When a site's square is
    full, the patient takes the nearest free allowed cell (Manhattan distance, then cell
    index), so a roster always exists whatever the map.
    """
    h, w = allowed.shape
    free = allowed.reshape(-1).copy()
    cells = np.flatnonzero(free)
    if len(cells) < m:
        raise ConfigError(f"env.num_patients = {m} exceeds the {len(cells)} cells patients may use")
    centre = rng.choice(cells, size=sites, replace=sites > len(cells))
    cy, cx = np.divmod(centre, w)
    ys, xs = np.divmod(np.arange(h * w), w)
    out = np.empty(m, dtype=np.int64)
    pick = rng.integers(0, sites, size=m)
    for i, k in enumerate(pick):
        near = np.maximum(np.abs(ys - cy[k]), np.abs(xs - cx[k])) <= radius
        pool = np.flatnonzero(free & near)
        if pool.size:
            cell = int(pool[rng.integers(pool.size)])
        else:
            dist = np.abs(ys - cy[k]) + np.abs(xs - cx[k])
            cell = int(np.argmin(np.where(free, dist, h * w + w)))
        out[i] = cell
        free[cell] = False
    return out, centre[pick].astype(np.int64)


class RouteTable:
    """Distances to, and next hops towards, the targets of one map, a row per target.

    Row ``r`` of ``dist`` is the distance field of ``targets[r]`` (``int16``, the
    unreachable value clipped to :data:`_FAR`) and row ``r`` of ``hop`` the cell a shortest
    path takes next from each cell, with the ties of :meth:`GridGraph.paths` (first of UP,
    DOWN, LEFT, RIGHT one step closer). Rows are added when a target is first asked for
    and kept, so a map that stays fixed across episodes builds each row once; walking a
    path is then one gather per step instead of a neighbour search.
    Row 0 belongs to the sentinel cell ``size`` (unreachable from everywhere).
    """

    def __init__(self, graph: GridGraph) -> None:
        self.graph = graph
        self.cells = graph.size + 1  # with the sentinel
        self.row_of = np.full(self.cells, -1, dtype=np.int64)
        self.dist = np.full((8, self.cells), _FAR, dtype=np.int16)
        self.hop = np.tile(np.arange(self.cells, dtype=np.int16), (8, 1))
        self.row_of[graph.size] = 0
        self.rows = 1
        self._flat_hop = self.hop.reshape(-1)

    def rows_for(self, targets: np.ndarray) -> np.ndarray:
        """Row index of each target cell, adding the rows not built yet."""
        targets = np.asarray(targets, dtype=np.int64)
        rows = self.row_of[targets]
        if (rows < 0).any():
            self._add(np.unique(targets[rows < 0]))
            rows = self.row_of[targets]
        return rows

    def _add(self, missing: np.ndarray) -> None:
        k, c = len(missing), self.cells
        if self.rows + k > len(self.dist):
            cap = max(2 * len(self.dist), self.rows + k)
            grow = cap - len(self.dist)
            self.dist = np.concatenate([self.dist, np.full((grow, c), _FAR, np.int16)])
            self.hop = np.concatenate([self.hop, np.zeros((grow, c), np.int16)])
            self._flat_hop = self.hop.reshape(-1)
        nbr = self.graph.neighbors  # [cells, 4], the sentinel for blocked moves
        here = np.arange(c)
        for lo in range(0, k, 64):  # bounded temporaries: [64, cells, 4]
            chunk = missing[lo : lo + 64]
            f = self.graph.distance_fields(chunk)  # int32[k, cells]
            want = f - 1
            hop = np.broadcast_to(here, f.shape)
            for k in (3, 2, 1, 0):  # the first move one step closer wins (UP first)
                to = nbr[:, k]
                hop = np.where(f[:, to] == want, to, hop)
            hop = np.where((f > 0) & (f < UNREACHABLE), hop, here)
            r = slice(self.rows, self.rows + len(chunk))
            self.dist[r] = np.minimum(f, _FAR)
            self.hop[r] = hop
            self.row_of[chunk] = np.arange(r.start, r.stop)
            self.rows = r.stop

    def path_marks(
        self, sources: np.ndarray, targets: np.ndarray, owners: np.ndarray
    ) -> np.ndarray:
        """Flat indices ``owner * size + cell`` of every cell on the shortest path of each
        (source, target) pair (repeats included), unreachable pairs left out."""
        size, c = self.graph.size, self.cells
        rows = self.rows_for(targets)
        length = self.dist[rows, sources].astype(np.int64)
        keep = length < _FAR
        if not keep.all():
            rows, sources, owners, length = rows[keep], sources[keep], owners[keep], length[keep]
        if len(length) == 0:
            return np.zeros(0, dtype=np.int64)
        if int(length.sum()) <= _PYTHON_WALK_CELLS:  # a few short paths: a plain loop
            marks: list[int] = []
            for r, cur, off, steps in zip(
                rows.tolist(), sources.tolist(), (owners * size).tolist(), length.tolist()
            ):
                hop = self.hop[r]
                marks.append(off + cur)
                for _ in range(steps):
                    cur = int(hop[cur])
                    marks.append(off + cur)
            return np.array(marks, dtype=np.int64)
        # longest paths first: at step j only the pairs still walking form a prefix
        order = np.argsort(-length, kind="stable")
        length = length[order]
        walking = np.searchsorted(-length, -np.arange(int(length[0]) + 1), side="right").tolist()
        cur = sources[order].astype(np.int64)
        base = rows[order] * c
        off = owners[order] * size
        chunks = [off + cur]
        flat_hop = self._flat_hop
        for j in walking[1:]:
            cur = flat_hop[base[:j] + cur[:j]].astype(np.int64)
            chunks.append(off[:j] + cur)
        return np.concatenate(chunks)


_FAR = np.int16(np.iinfo(np.int16).max)
_PYTHON_WALK_CELLS = 600  # below this many path cells a Python loop beats NumPy calls
_ROUTE_TABLE_MAX_CELLS = 4096  # larger maps walk paths with GridGraph.paths instead
_route_tables: weakref.WeakKeyDictionary[GridGraph, RouteTable] = weakref.WeakKeyDictionary()


def route_table(graph: GridGraph) -> RouteTable | None:
    """The (cached, per graph) :class:`RouteTable`, or None for maps above the size limit."""
    if graph.size > _ROUTE_TABLE_MAX_CELLS:
        return None
    table = _route_tables.get(graph)
    if table is None:
        table = _route_tables[graph] = RouteTable(graph)
    return table


def hazard_centres(
    graph: GridGraph,
    patient_cells: np.ndarray,
    active: np.ndarray,
    drone_cells: np.ndarray,
    airborne: np.ndarray,
    zone_cells: np.ndarray,
    keys: np.ndarray,
    t: np.ndarray,
    num_zones: int,
    use_routes: bool = True,
) -> np.ndarray:
    """Centres (flat cells) of ``num_zones`` hazard zones for K worlds sharing ``graph``.

    Inputs per world: roster cells ``int[K, M]`` with ``active bool[K, M]``, drone cells
    ``int[K, N]`` with ``airborne bool[K, N]``, landing zones ``int[N]``, episode keys and
    steps ``[K]``. Returns ``int64[K, num_zones]``.

    Centres are drawn uniformly from the cells of shortest paths joining consecutive
    active patients (roster order) and each airborne drone to its nearest active patient,
    so hazards sit where drones need to fly (SPEC §1). A world with no active patient uses
    the paths home of its airborne drones; with no airborne drone either, any free cell.

    ``use_routes`` walks the paths in the graph's cached :class:`RouteTable` (maps up to
    4 096 cells); ``False`` uses the distance fields and :meth:`GridGraph.paths` directly.
    Both give the same centres.
    """
    k, m = active.shape
    if num_zones == 0:
        return np.zeros((k, 0), dtype=np.int64)
    routes = route_table(graph) if use_routes else None
    n = drone_cells.shape[1]
    worlds = np.arange(k)
    patient_cells = np.asarray(patient_cells, dtype=np.int64)
    drone_cells = np.asarray(drone_cells, dtype=np.int64)
    # consecutive active patients: active ones first, in roster order
    order = np.argsort(~active, axis=1, kind="stable")
    cells_sorted = np.take_along_axis(patient_cells, order, axis=1)
    count = active.sum(axis=1)
    pair = np.arange(m - 1)[None, :] < (count - 1)[:, None]  # [K, M-1]
    src = [cells_sorted[:, :-1][pair]]
    dst = [cells_sorted[:, 1:][pair]]
    owner = [np.broadcast_to(worlds[:, None], pair.shape)[pair]]
    # each airborne drone to its nearest active patient (path length)
    has_patient = count > 0
    if active.any():
        if routes is not None:
            rows = routes.rows_for(np.where(active, patient_cells, graph.size))  # [K, M]
            dist = np.where(
                active[:, :, None],
                routes.dist[rows[:, :, None], drone_cells[:, None, :]],
                np.int64(np.iinfo(np.int32).max),
            )
        else:
            fields = graph.distance_fields(patient_cells[active])  # [P, cells]
            dist = np.full((k, m, n), np.iinfo(np.int32).max, dtype=np.int64)
            dist[active] = fields[
                np.arange(len(fields))[:, None], drone_cells[np.nonzero(active)[0]]
            ]
        nearest = np.take_along_axis(patient_cells, np.argmin(dist, axis=1), axis=1)  # [K, N]
        chase = airborne & has_patient[:, None]
        src.append(drone_cells[chase])
        dst.append(nearest[chase])
        owner.append(np.broadcast_to(worlds[:, None], chase.shape)[chase])
    home = airborne & ~has_patient[:, None]
    src.append(drone_cells[home])
    dst.append(np.broadcast_to(zone_cells[None, :], home.shape)[home])
    owner.append(np.broadcast_to(worlds[:, None], home.shape)[home])
    on_path = np.zeros((k, graph.size), dtype=bool)
    if routes is not None:
        marks = routes.path_marks(np.concatenate(src), np.concatenate(dst), np.concatenate(owner))
        on_path.reshape(-1)[marks] = True
    else:
        path, valid = graph.paths(np.concatenate(src), np.concatenate(dst))
        rows = np.broadcast_to(np.concatenate(owner)[:, None], path.shape)
        on_path[rows[valid], path[valid]] = True
    total = np.count_nonzero(on_path, axis=1)
    empty = total == 0
    if empty.any():
        on_path[empty] = ~graph.obstacles.reshape(-1)
        total = np.count_nonzero(on_path, axis=1)
    # the k-th path cell (in cell order) for a counter-based uniform draw per zone
    u = crng.uniform(keys[:, None], t[:, None], crng.STREAM_HAZARD, np.arange(num_zones)[None, :])
    kth = np.minimum((u * total[:, None]).astype(np.int64), total[:, None] - 1)  # [K, Z]
    cells = np.flatnonzero(on_path)  # world-major, cells in order within a world
    first = np.cumsum(total) - total
    return (cells[first[:, None] + kth] - worlds[:, None] * graph.size).astype(np.int64)


def zone_masks(centres: np.ndarray, radius: int, height: int, width: int) -> np.ndarray:
    """``bool[B, H, W]`` union of square zones of ``radius`` around ``centres int[B, Z, 2]``."""
    b, z = centres.shape[:2]
    if z == 0:
        return np.zeros((b, height, width), dtype=bool)
    xs = np.arange(width)
    ys = np.arange(height)
    in_x = np.abs(xs[None, None, :] - centres[:, :, 0:1]) <= radius  # [B, Z, W]
    in_y = np.abs(ys[None, None, :] - centres[:, :, 1:2]) <= radius  # [B, Z, H]
    return (in_y[:, :, :, None] & in_x[:, :, None, :]).any(axis=1)


def paint_zones(
    grid: np.ndarray, worlds: np.ndarray, centres: np.ndarray, radius: int, pad: int
) -> None:
    """Set the inner ``H × W`` part of padded maps ``grid[worlds]`` to the union of square
    zones of ``radius`` around ``centres int[K, Z, 2]`` (the padding is left alone).

    The same cells as :func:`zone_masks`, written by scattering the zones' cells instead
    of testing every cell against every zone.
    """
    _, hp, wp = grid.shape
    h, w = hp - 2 * pad, wp - 2 * pad
    grid[worlds, pad : pad + h, pad : pad + w] = False
    if centres.shape[1] == 0:
        return
    d = np.arange(-radius, radius + 1)
    xs = centres[:, :, 0, None] + d  # [K, Z, D]
    ys = centres[:, :, 1, None] + d
    inside = ((ys >= 0) & (ys < h))[:, :, :, None] & ((xs >= 0) & (xs < w))[:, :, None, :]
    rows = np.asarray(worlds, dtype=np.int64)[:, None, None] * hp + ys + pad  # [K, Z, D]
    flat = rows[:, :, :, None] * wp + (xs + pad)[:, :, None, :]  # [K, Z, D, D]
    if grid.flags.c_contiguous:
        grid.reshape(-1)[flat[inside]] = True
    else:
        cells = flat[inside]
        grid[cells // (hp * wp), cells // wp % hp, cells % wp] = True
