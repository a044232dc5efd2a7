"""Seeded instance creation: obstacle maps, episode rosters and hazard placement."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ceda import rng as crng
from ceda.config import EnvConfig
from ceda.errors import ConfigError
from ceda.planning import GridGraph

_FOUR = ndimage.generate_binary_structure(2, 1)


def _connected(free: np.ndarray) -> bool:
    _, count = ndimage.label(free, structure=_FOUR)
    return count <= 1


def make_obstacle_map(cfg: EnvConfig, rng: np.random.Generator) -> np.ndarray:
    """``bool[H, W]`` obstacle map (index ``[y, x]``) with ``cfg.num_obstacles`` cells.

    ``clustered`` grows blobs of 4–16 cells (debris, buildings); ``uniform`` scatters
    single cells. A cell is only added if every free cell stays 4-connected to every
    other (so to every landing zone); landing zones and their 4-neighbours stay free.
    """
    h, w = cfg.height, cfg.width
    obstacles = np.zeros((h, w), dtype=bool)
    protected = np.zeros((h, w), dtype=bool)
    for x, y in cfg.zones:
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

    Cells are distinct free cells that are not landing zones, so no two roster patients
    can ever share a cell, whatever the policy does.
    """
    m = cfg.num_patients
    w = obstacles.shape[1]
    allowed = ~obstacles.copy()
    for x, y in cfg.zones:
        allowed[y, x] = False
    candidates = np.flatnonzero(allowed)
    flat = rng.choice(candidates, size=m, replace=False)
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
) -> np.ndarray:
    """Centres (flat cells) of ``num_zones`` hazard zones for K worlds sharing ``graph``.

    Inputs per world: roster cells ``int[K, M]`` with ``active bool[K, M]``, drone cells
    ``int[K, N]`` with ``airborne bool[K, N]``, landing zones ``int[N]``, episode keys and
    steps ``[K]``. Returns ``int64[K, num_zones]``.

    Centres are drawn uniformly from the cells of shortest paths joining consecutive
    active patients (roster order) and each airborne drone to its nearest active patient,
    so hazards sit where drones need to fly (SPEC §1). A world with no active patient uses
    the paths home of its airborne drones; with no airborne drone either, any free cell.
    """
    k, m = active.shape
    if num_zones == 0:
        return np.zeros((k, 0), dtype=np.int64)
    n = drone_cells.shape[1]
    worlds = np.arange(k)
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
        fields = graph.distance_fields(patient_cells[active])  # [P, cells]
        dist = np.full((k, m, n), np.iinfo(np.int32).max, dtype=np.int64)
        dist[active] = fields[np.arange(len(fields))[:, None], drone_cells[np.nonzero(active)[0]]]
        nearest = np.take_along_axis(patient_cells, np.argmin(dist, axis=1), axis=1)  # [K, N]
        chase = airborne & has_patient[:, None]
        src.append(drone_cells[chase])
        dst.append(nearest[chase])
        owner.append(np.broadcast_to(worlds[:, None], chase.shape)[chase])
    home = airborne & ~has_patient[:, None]
    src.append(drone_cells[home])
    dst.append(np.broadcast_to(zone_cells[None, :], home.shape)[home])
    owner.append(np.broadcast_to(worlds[:, None], home.shape)[home])
    path, valid = graph.paths(np.concatenate(src), np.concatenate(dst))
    on_path = np.zeros((k, graph.size), dtype=bool)
    rows = np.broadcast_to(np.concatenate(owner)[:, None], path.shape)
    on_path[rows[valid], path[valid]] = True
    empty = ~on_path.any(axis=1)
    on_path[empty] = ~graph.obstacles.reshape(-1)
    # the k-th path cell (in cell order) for a counter-based uniform draw per zone
    total = on_path.sum(axis=1)
    u = crng.uniform(keys[:, None], t[:, None], crng.STREAM_HAZARD, np.arange(num_zones)[None, :])
    kth = np.minimum((u * total[:, None]).astype(np.int64), total[:, None] - 1)  # [K, Z]
    cum = np.cumsum(on_path, axis=1)
    return np.stack([np.searchsorted(cum[i], kth[i] + 1) for i in range(k)]).astype(np.int64)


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
