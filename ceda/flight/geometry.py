"""Grid cells <-> metres (SPEC §8): cell ``(x, y)`` -> north = y·s, east = x·s.

Three frames appear in flight code:

* **grid frame** (metres): the task-level world laid out flat, north = ``y·cell_size``,
  east = ``x·cell_size`` plus a configurable ``origin`` (the position of cell (0, 0)'s
  centre). The coordinator thinks only in this frame.
* **vehicle local frame**: each autopilot's own NED frame (PX4: the EKF origin, usually
  where it booted). A backend converts grid-frame setpoints into it with a per-vehicle
  offset (:class:`VehicleFrame`).
* **height**: altitude is commanded relative to each vehicle's own ground reading, because
  PX4's local ``down`` reads 0.2–0.8 m on the ground, not 0 (FIELD-NOTES).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ceda.errors import CedaError

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius, for the flat-earth offsets below


@dataclass(frozen=True)
class GridFrame:
    """Where the grid lies in metres: ``cell_size`` per cell, cell (0, 0) at ``origin``."""

    cell_size_m: float = 2.0
    origin_north_m: float = 0.0
    origin_east_m: float = 0.0

    def __post_init__(self) -> None:
        if not (self.cell_size_m > 0 and math.isfinite(self.cell_size_m)):
            raise CedaError(f"cell size = {self.cell_size_m!r} m must be a positive number")
        for name in ("origin_north_m", "origin_east_m"):
            if not math.isfinite(getattr(self, name)):
                raise CedaError(f"{name} = {getattr(self, name)!r} must be finite")

    def cell_to_ne(self, cells: np.ndarray | Sequence[int]) -> np.ndarray:
        """``int[..., 2]`` cells ``(x, y)`` -> ``float[..., 2]`` ``(north, east)`` metres."""
        c = np.asarray(cells, dtype=np.float64)
        north = self.origin_north_m + c[..., 1] * self.cell_size_m
        east = self.origin_east_m + c[..., 0] * self.cell_size_m
        return np.stack([north, east], axis=-1)

    def ne_to_cell(self, ne: np.ndarray | Sequence[float]) -> np.ndarray:
        """``(north, east)`` metres -> the nearest cell ``(x, y)`` (``int64[..., 2]``)."""
        p = np.asarray(ne, dtype=np.float64)
        x = np.rint((p[..., 1] - self.origin_east_m) / self.cell_size_m)
        y = np.rint((p[..., 0] - self.origin_north_m) / self.cell_size_m)
        return np.stack([x, y], axis=-1).astype(np.int64)

    def step_velocity(self, prev: np.ndarray, new: np.ndarray, tick_s: float) -> np.ndarray:
        """Feed-forward velocity ``(vn, ve)`` that covers ``prev -> new`` in one tick."""
        d = np.asarray(new, dtype=np.float64) - np.asarray(prev, dtype=np.float64)
        return np.stack([d[..., 1], d[..., 0]], axis=-1) * (self.cell_size_m / tick_s)


@dataclass(frozen=True)
class VehicleFrame:
    """Grid frame -> one vehicle's local NED frame: ``local = grid - offset``, where
    ``offset`` is the grid-frame position of the vehicle's local origin."""

    offset_north_m: float = 0.0
    offset_east_m: float = 0.0

    def to_local(self, north: float, east: float) -> tuple[float, float]:
        return north - self.offset_north_m, east - self.offset_east_m

    def to_grid(self, north: float, east: float) -> tuple[float, float]:
        return north + self.offset_north_m, east + self.offset_east_m


def frames_at_cells(grid: GridFrame, cells: Sequence[Sequence[int]]) -> list[VehicleFrame]:
    """Each vehicle's local origin sits at the centre of its cell (``lz`` mode: every
    vehicle booted on its own landing zone)."""
    ne = grid.cell_to_ne(np.asarray(cells))
    return [VehicleFrame(float(n), float(e)) for n, e in ne]


def ne_offset_m(lat0: float, lon0: float, lat: float, lon: float) -> tuple[float, float]:
    """North/east metres of ``(lat, lon)`` from ``(lat0, lon0)`` (flat earth: fine over the
    ~100 m of a grid; the error is far below GPS noise)."""
    dn = math.radians(lat - lat0) * EARTH_RADIUS_M
    de = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return dn, de


def latlon_at(lat0: float, lon0: float, north: float, east: float) -> tuple[float, float]:
    """Inverse of :func:`ne_offset_m`."""
    lat = lat0 + math.degrees(north / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon


def segment_distance(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> float:
    """The smallest distance between the 2-D segments ``a0 a1`` and ``b0 b1`` (points where
    a segment has no length)."""

    def point_to(p: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
        d = q1 - q0
        dd = float(d @ d)
        u = 0.0 if dd < 1e-18 else min(max(float((p - q0) @ d) / dd, 0.0), 1.0)
        return float(np.hypot(*(p - (q0 + u * d))))

    def cross(o: np.ndarray, p: np.ndarray, q: np.ndarray) -> float:
        return float((p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]))

    c1, c2 = cross(a0, a1, b0), cross(a0, a1, b1)
    c3, c4 = cross(b0, b1, a0), cross(b0, b1, a1)
    if c1 * c2 < 0 and c3 * c4 < 0:
        return 0.0  # they cross
    return min(
        point_to(a0, b0, b1), point_to(a1, b0, b1), point_to(b0, a0, a1), point_to(b1, a0, a1)
    )


def run_up_lengths(
    free: np.ndarray,
    starts: np.ndarray,
    dirs: np.ndarray,
    want: float,
    cell_m: float,
    clearance_m: float,
) -> tuple[np.ndarray, list[str]]:
    """How far (world steps) each drone may back off its start cell for a flying start:
    ``want`` steps opposite to its first move ``dirs[i]`` (cells ``(dx, dy)``, zero for a
    drone the world does not move at its first step), over free cells only (``free``:
    ``bool[H, W]`` indexed ``[y, x]``, inside the grid and not an obstacle), and no nearer
    than ``clearance_m`` to another drone's run-up (its leg back and forth; a standing
    drone's is its start cell): of two that come nearer, the longer is shortened a cell
    at a time. Returns the lengths and, per drone, ``full``, ``shortened`` (the longest
    free straight run-up) or ``standing``."""
    n = len(starts)
    h, w = free.shape
    need = math.ceil(want - 1e-9)
    lengths = np.zeros(n)
    for i in range(n):
        d = np.asarray(dirs[i], dtype=np.int64)
        if not d.any():
            continue
        ok = 0
        for j in range(1, need + 1):
            x, y = (np.asarray(starts[i], dtype=np.int64) - j * d).tolist()
            if not (0 <= x < w and 0 <= y < h and free[y, x]):
                break
            ok = j
        lengths[i] = want if ok == need else float(ok)
    start_m = np.asarray(starts, dtype=np.float64) * cell_m
    dir_m = np.asarray(dirs, dtype=np.float64) * cell_m

    def conflict() -> tuple[int, int] | None:
        for i in range(n):
            for j in range(i + 1, n):
                gap = segment_distance(
                    start_m[i] - lengths[i] * dir_m[i],
                    start_m[i],
                    start_m[j] - lengths[j] * dir_m[j],
                    start_m[j],
                )
                if gap < clearance_m - 1e-9 and (lengths[i] > 0 or lengths[j] > 0):
                    return i, j
        return None

    while (pair := conflict()) is not None:
        k = max(pair, key=lambda d: lengths[d])
        lengths[k] = float(max(0, math.ceil(lengths[k] - 1e-9) - 1))
    kinds = [
        "standing" if lengths[i] == 0 else ("full" if lengths[i] == want else "shortened")
        for i in range(n)
    ]
    return lengths, kinds
