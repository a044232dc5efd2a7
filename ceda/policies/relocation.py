"""Where idle drones wait (issue 25, item 1): waiting-cell rules and their matching.

A drone with nothing to serve while patients are still to come waits somewhere. The
schedulers and the routing planners wait by the own landing zone (``relocate="none"``:
their behaviour, unchanged). With a rule each world keeps K waiting cells and matches its
idle drones to them, one drone per cell:

``stages``    the free cells nearest the centre of the map and the centres of its
              quarters (:data:`STAGING_POINTS`, the shipped learned policy's staging
              cells), K = 5;
``kcentres``  the k-means centres (K = N) of the free cells;
``demand``    the k-median (K = N, Manhattan) of the spawn distribution as far as a policy
              can know it: for the uniform layout the cells patients may spawn on (free,
              not a landing zone or start cell); for clustered spawns the patients seen so
              far in the episode (weight 1 each, whatever became of them) plus a uniform
              prior of total weight :data:`DEMAND_PRIOR` over those cells, redone at every
              spawn.

Centres come from a fixed number of Lloyd iterations (:func:`lloyd`) from a weighted
farthest-point start: no random numbers, the same cells for the same map and patients.
Each centre is moved to the nearest free cell, then to the nearest cell outside every
hazard with a calm neighbour (:func:`wait_cell`, where the planners wait), again after
every hazard refresh; a cell two centres share is used once.

Matching (:meth:`Relocator.assign`): the idle drones against the cells, least total
hazard-aware expected steps (``scipy.optimize.linear_sum_assignment``), a pair allowed
only if the drone can reach the cell and still get home with the battery rule's reserve
plus :func:`hazard_reserve`, before the horizon (:func:`wait_costs`). Re-matched only at
events (:meth:`Relocator.due`): a spawn, delivery or expiry, a drone becoming idle or
busy, turning home or landing, a hazard refresh. A drone left without a cell waits by its
zone as before. Every drone's return rule keeps the extra :func:`hazard_reserve` (issue
25, defect 3c): a refresh can move zones onto its way home, the longer the farther it
waits from its zone.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import linear_sum_assignment

from ceda.env.types import PatientStatus
from ceda.errors import CedaError
from ceda.planning.grid import UNREACHABLE

if TYPE_CHECKING:
    from ceda.config import EnvConfig
    from ceda.env.core import VecDroneDeliveryEnv

RELOCATE = ("none", "stages", "kcentres", "demand")
# the rule of the registered ``+relocate`` variants, chosen on calibration seeds 1000-1019
# (docs/baselines.md, "Where idle drones wait")
DEFAULT_RELOCATE = "demand"
LLOYD_ITERS = 50  # enough for the centres of a 64 x 64 map to settle (they stop early)
DEMAND_PRIOR = 1.0  # clustered spawns: weight of the uniform prior, in patients
# fractions of (width, height) of the points the staging cells are nearest to
STAGING_POINTS: tuple[tuple[float, float], ...] = (
    (0.5, 0.5),
    (0.25, 0.25),
    (0.75, 0.25),
    (0.25, 0.75),
    (0.75, 0.75),
)
_BIG = 1e12  # the cost of a forbidden pair in the assignment (above any sum of steps)


def check_relocate(value: object) -> str:
    """``value`` if it names a relocation rule, else a :class:`CedaError` naming both."""
    if not isinstance(value, str) or value not in RELOCATE:
        raise CedaError(f"relocate = {value!r} is unknown: choose one of {', '.join(RELOCATE)}")
    return value


def relocated_name(base: str, relocate: str) -> str:
    """A policy's name with its rule: ``base`` for "none", ``base+relocate`` for the
    default rule (the registered variants), ``base+RULE`` for another."""
    if relocate == "none":
        return base
    return f"{base}+relocate" if relocate == DEFAULT_RELOCATE else f"{base}+{relocate}"


def hazard_reserve(cfg: EnvConfig) -> float:
    """Battery a hazard refresh can add to a drone's way home: crossing one wind zone
    (whose cells may be low-signal too) and one low-signal zone across, at the expected
    energy per cell there (``drain / q``, the energy field's edge) above the base drain."""
    q_wind = max((1.0 - cfg.p_wind) * (1.0 - cfg.p_fail), 1e-3)
    q_signal = max(1.0 - cfg.p_fail, 1e-3)
    wind = (2 * cfg.wind_radius + 1) * (cfg.drain_wind / q_wind - cfg.drain_base)
    signal = (2 * cfg.signal_radius + 1) * (cfg.drain_base / q_signal - cfg.drain_base)
    return float(wind * (cfg.num_wind_zones > 0) + signal * (cfg.num_signal_zones > 0))


def staging_cells(free: np.ndarray, points: tuple[tuple[float, float], ...]) -> np.ndarray:
    """``int64[K]`` flat cells: the free cell (``free``: ``bool[H, W]``) nearest in
    Manhattan distance to each point (fractions of the map), ties to the lowest index."""
    h, w = free.shape
    ys, xs = np.nonzero(free)
    flat = ys * w + xs
    out = np.empty(len(points), np.int64)
    for k, (fx, fy) in enumerate(points):
        px, py = round(fx * (w - 1)), round(fy * (h - 1))
        out[k] = flat[np.argmin(np.abs(xs - px) + np.abs(ys - py))]
    return out


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    """The lowest x whose cumulative weight reaches half the total (a minimizer of
    ``sum w |x - c|``)."""
    order = np.argsort(x, kind="stable")
    cum = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cum, 0.5 * cum[-1])])


def lloyd(
    xy: np.ndarray, weight: np.ndarray, k: int, metric: str, iters: int = LLOYD_ITERS
) -> np.ndarray:
    """``float64[k, 2]`` centres of weighted points ``xy [P, 2]``: ``metric`` "l2"
    (k-means: weighted means) or "l1" (k-median: weighted coordinate medians, Manhattan
    distance). Start: the point nearest the weighted centre of all, then repeatedly the
    point with the largest weight × distance to its nearest centre (ties: lowest index);
    then at most ``iters`` Lloyd steps. Deterministic."""
    xy, weight = np.asarray(xy, np.float64), np.asarray(weight, np.float64)

    def dist(c: np.ndarray) -> np.ndarray:  # [P, len(c)]
        d = xy[:, None, :] - c[None, :, :]
        return np.abs(d).sum(axis=2) if metric == "l1" else (d * d).sum(axis=2)

    def centre(sel: np.ndarray) -> np.ndarray:
        p, w = xy[sel], weight[sel]
        if metric == "l1":
            return np.array([_weighted_median(p[:, 0], w), _weighted_median(p[:, 1], w)])
        return (p * w[:, None]).sum(axis=0) / w.sum()

    live = weight > 0
    first = int(np.argmin(np.where(live, dist(centre(live)[None])[:, 0], np.inf)))
    centres = [xy[first]]
    near = dist(xy[first][None])[:, 0]
    for _ in range(1, k):
        pick = int(np.argmax(weight * near))
        centres.append(xy[pick])
        near = np.minimum(near, dist(xy[pick][None])[:, 0])
    c = np.array(centres)
    for _ in range(iters):
        label = np.argmin(dist(c), axis=1)
        new = c.copy()
        for j in range(k):
            sel = (label == j) & live
            if sel.any():
                new[j] = centre(sel)
        if np.array_equal(new, c):
            break
        c = new
    return c


def nearest_cells(centres: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """``int64[K]``: the flat cell of ``allowed`` (``bool[H, W]``) nearest each centre
    ``(x, y)`` in Manhattan distance, ties to the lowest index."""
    w = allowed.shape[1]
    ys, xs = np.nonzero(allowed)
    d = np.abs(xs[None, :] - centres[:, :1]) + np.abs(ys[None, :] - centres[:, 1:])
    return (ys * w + xs)[np.argmin(d, axis=1)].astype(np.int64)


def hazard_cells(env: VecDroneDeliveryEnv, e: int) -> np.ndarray:
    """bool per flat cell of world e (plus the blocked sentinel, True): wind or low signal."""
    s, cfg = env.state, env.cfg
    p, h, w = cfg.view_radius, cfg.height, cfg.width
    grid = s.wind[e, p : p + h, p : p + w] | s.signal[e, p : p + h, p : p + w]
    return np.append(grid.reshape(-1), True)


def wait_cell(env: VecDroneDeliveryEnv, e: int, cell: int, hazard: np.ndarray) -> int:
    """The cell nearest to ``cell`` (ties: lowest index) that is outside every hazard and
    has a free neighbour outside them too, so a drone can hover there at the base drain and
    without move failures; ``cell`` itself when there is none."""
    graph = env.graphs[e]
    n = graph.size
    dist = graph.distance_fields(np.array([cell]))[0, :n]
    nbr = graph.neighbors[:n]
    ok = ~hazard[:n] & (~hazard[nbr]).any(axis=1) & (dist < UNREACHABLE)
    if not ok.any():
        return cell
    return int(np.argmin(np.where(ok, dist, UNREACHABLE)))


def _xy(mask: np.ndarray) -> np.ndarray:
    """``int64[P, 2]``: the ``(x, y)`` of the cells where ``mask`` (``bool[H, W]``) holds."""
    ys, xs = np.nonzero(mask)
    return np.stack([xs, ys], axis=1)


def match(cost: np.ndarray) -> np.ndarray:
    """``int64[D]``: the column of each row of ``cost [D, K]`` (inf: forbidden) in an
    assignment of least total cost among those with the most allowed pairs, one row per
    column; -1 for a row left without an allowed column."""
    cost = np.asarray(cost, np.float64)
    out = np.full(cost.shape[0], -1, np.int64)
    if cost.size == 0:
        return out
    ok = np.isfinite(cost)
    rows, cols = linear_sum_assignment(np.where(ok, cost, _BIG))
    keep = ok[rows, cols]
    out[rows[keep]] = cols[keep]
    return out


def wait_costs(
    go_steps: np.ndarray,
    go_energy: np.ndarray,
    back_steps: np.ndarray,
    back_energy: np.ndarray,
    battery: np.ndarray,
    t: int,
    horizon: int,
    safety: float,
    reserve: float,
) -> np.ndarray:
    """Matching costs ``[D, K]``: expected steps from each drone to each cell (``go_*``),
    inf where the battery (``[D]``) would not cover the trip and the way home from the
    cell (``back_*``: to the drone's own zone) with ``safety`` × expected + ``reserve``,
    or the way home would not fit before the horizon (the battery rule's tests)."""
    energy_ok = go_energy + safety * back_energy + reserve < battery[:, None]
    time_ok = t + go_steps + safety * back_steps + 2 < horizon
    return np.where(energy_ok & time_ok & np.isfinite(go_steps), go_steps, np.inf)


class Relocator:
    """The waiting cells of every world, their matching to idle drones and its events.

    Per step a policy calls :meth:`update` (the cells, before its fields read them), then
    :meth:`due` with its idle drones, and :meth:`assign` for each world due; :attr:`target`
    holds each drone's column in :attr:`cells` (-1: none), :attr:`matches` the matchings
    of each world's episode so far (:attr:`total`: since the last full reset)."""

    def __init__(self, rule: str, prior: float = DEMAND_PRIOR) -> None:
        if check_relocate(rule) == "none":
            raise CedaError("relocate = 'none' needs no Relocator")
        self.rule, self.prior = rule, float(prior)
        self.k = 0
        self.cells = np.zeros((0, 0), np.int64)  # [B, K] flat waiting cells
        self.valid = np.zeros((0, 0), bool)  # [B, K] first use of its cell
        self.target = np.zeros((0, 0), np.int64)  # [B, N] column of cells, -1 none
        self.matches = np.zeros(0, np.int64)  # [B] matchings this episode
        self.total = 0  # matchings since the last full reset
        self._centres = np.zeros((0, 0), np.int64)  # [B, K] flat, before hazards
        self._seen = np.zeros((0, 0), bool)  # [B, M] patients the centres were made from
        self._hazards: list[bytes | None] = []  # [B] hazard centres the cells were made for
        self._stamp: list[bytes | None] = []  # [B] the event the matching was made at
        self._of_map: dict[tuple, tuple[object, np.ndarray]] = {}  # per map, k, zones

    def reset(self, env: VecDroneDeliveryEnv, worlds: np.ndarray | None = None) -> None:
        b, n, m = env.num_envs, env.num_drones, env.num_patients
        if worlds is None or self.target.shape != (b, n):
            self.k = len(STAGING_POINTS) if self.rule == "stages" else n
            self.cells = np.zeros((b, self.k), np.int64)
            self.valid = np.zeros((b, self.k), bool)
            self.target = np.full((b, n), -1, np.int64)
            self.matches = np.zeros(b, np.int64)
            self.total = 0
            self._centres = np.zeros((b, self.k), np.int64)
            self._seen = np.zeros((b, m), bool)
            self._hazards, self._stamp = [None] * b, [None] * b
            worlds = np.arange(b)
        for e in np.asarray(worlds, np.int64).reshape(-1).tolist():
            self.target[e] = -1
            self.matches[e] = 0
            self._seen[e] = False
            self._centres[e] = self._map_centres(env, e)
            self._hazards[e] = self._stamp[e] = None  # cells and matching are redone

    # ------------------------------------------------------------------ cells

    def _free(self, env: VecDroneDeliveryEnv, e: int) -> np.ndarray:
        r, h, w = env.cfg.view_radius, env.cfg.height, env.cfg.width
        return ~env.state.obstacles[e, r : r + h, r : r + w]

    def _spawn_cells(self, env: VecDroneDeliveryEnv, e: int) -> np.ndarray:
        """``bool[H, W]``: the cells patients may spawn on (free, no zone or start cell)."""
        allowed = self._free(env, e).copy()
        for x, y in env.cfg.zones + env.cfg.starts:
            allowed[y, x] = False
        return allowed

    def _map_centres(self, env: VecDroneDeliveryEnv, e: int) -> np.ndarray:
        """The centres that depend on the map only (cached per map); for clustered
        demand, those of the prior alone (no patient seen yet)."""
        graph = env.graphs[e]
        key = (id(graph), self.k, env.cfg.zones + env.cfg.starts)
        got = self._of_map.get(key)
        if got is not None and got[0] is graph:
            return got[1]
        free = self._free(env, e)
        if self.rule == "stages":
            cells = staging_cells(free, STAGING_POINTS)
        else:  # k-means of the free cells, or k-median of the cells patients spawn on
            metric, pool = ("l2", free) if self.rule == "kcentres" else ("l1", None)
            xy = _xy(self._spawn_cells(env, e) if pool is None else pool)
            cells = nearest_cells(lloyd(xy, np.ones(len(xy)), self.k, metric), free)
        if len(self._of_map) > 64:
            self._of_map.clear()
        self._of_map[key] = (graph, cells)
        return cells

    def _demand_centres(self, env: VecDroneDeliveryEnv, e: int, seen: np.ndarray) -> np.ndarray:
        """Clustered spawns: the k-median of the seen patients and the uniform prior."""
        prior = _xy(self._spawn_cells(env, e))
        xy = np.concatenate([prior, env.state.roster.cell[e, seen]])
        weight = np.concatenate([np.full(len(prior), self.prior / len(prior)), np.ones(seen.sum())])
        return nearest_cells(lloyd(xy, weight, self.k, "l1"), self._free(env, e))

    def update(self, env: VecDroneDeliveryEnv) -> None:
        """Bring :attr:`cells` up to date: new centres where clustered demand saw a new
        patient, new waiting cells where the centres or the hazards moved."""
        s = env.state
        if self.target.shape != s.landed.shape:
            self.reset(env)
        seen = s.status != PatientStatus.PENDING
        learn = self.rule == "demand" and env.cfg.spawn_layout == "clusters"
        for e in range(env.num_envs):
            moved = False
            if learn and not np.array_equal(seen[e], self._seen[e]):
                self._seen[e] = seen[e]
                self._centres[e] = self._demand_centres(env, e, seen[e])
                moved = True
            stamp = s.wind_centres[e].tobytes() + s.signal_centres[e].tobytes()
            if moved or stamp != self._hazards[e]:
                self._hazards[e] = stamp
                hazard = hazard_cells(env, e)
                cells = [wait_cell(env, e, int(c), hazard) for c in self._centres[e]]
                self.cells[e] = cells
                _, first = np.unique(cells, return_index=True)
                self.valid[e] = np.isin(np.arange(self.k), first)

    # ------------------------------------------------------------------ matching

    def due(self, env: VecDroneDeliveryEnv, idle: np.ndarray) -> np.ndarray:
        """``bool[B]``: :meth:`due_world` of every world (``idle``: ``bool[B, N]``)."""
        return np.array([self.due_world(env, e, idle[e]) for e in range(env.num_envs)], bool)

    def due_world(self, env: VecDroneDeliveryEnv, e: int, idle: np.ndarray) -> bool:
        """Is world e at an event since its last matching (patients' status, its idle
        drones ``idle [N]``, landed drones, hazards) with an idle drone to match? At an
        event the matching is dropped; between events it is kept."""
        s = env.state
        stamp = (
            s.status[e].tobytes()
            + idle.tobytes()
            + s.landed[e].tobytes()
            + s.wind_centres[e].tobytes()
            + s.signal_centres[e].tobytes()
        )
        if stamp == self._stamp[e]:
            return False
        self._stamp[e] = stamp
        self.target[e] = -1
        return bool(idle.any() and self.valid[e].any())

    def assign(self, e: int, drones: np.ndarray, cost: np.ndarray) -> None:
        """Match world e's ``drones`` to its valid cells, ``cost [len(drones), K]``
        (inf: not allowed; see :func:`wait_costs`)."""
        cost = np.where(self.valid[e][None, :], cost, np.inf)
        self.target[e] = -1
        self.target[e, drones] = match(cost)
        self.matches[e] += 1
        self.total += 1

    def waiting(self, idle: np.ndarray) -> np.ndarray:
        """``bool[B, N]``: idle drones with a waiting cell."""
        return idle & (self.target >= 0)
