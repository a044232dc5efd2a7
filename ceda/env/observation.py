"""The per-drone observation of SPEC §3 and its named feature groups.

Layout of one drone's vector (``9 + 7 M + 3 V²`` floats, V = 2r + 1; 140 by default):

* ``[0:9]`` agent: ``x/W, y/H, battery/capacity, landed, dx/W, dy/H`` (nearest other
  drone), unit vector to own landing zone (2), Manhattan distance to it ``/(W+H)``;
* ``[9 + 7j : 16 + 7j]`` patient slot ``j`` (roster order): ``x/W, y/H``, unit vector from
  the drone to the patient (2), ``t_rem/T_max``, delivered flag, ``w/3``;
* then three ``V × V`` windows centred on the drone, row-major with rows running south to
  north and columns west to east: obstacles (off-grid counts as obstacle), wind, low signal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ceda.config import EnvConfig
from ceda.env.types import PatientStatus, WorldState

AGENT_FEATURES = (
    "x",
    "y",
    "battery",
    "landed",
    "partner_dx",
    "partner_dy",
    "home_ux",
    "home_uy",
    "home_dist",
)
PATIENT_FEATURES = ("x", "y", "ux", "uy", "timer", "delivered", "weight")

# ablation groups of SPEC §3 and the other addressable parts
ABLATION_GROUPS = ("network", "hazard", "battery", "triage", "timers")


@dataclass(frozen=True)
class ObservationLayout:
    """Index sets of every named feature group in a per-drone observation."""

    num_patients: int
    view_size: int
    groups: dict[str, np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m, v2 = self.num_patients, self.view_size**2
        base = len(AGENT_FEATURES)
        slot = len(PATIENT_FEATURES)
        views = base + slot * m
        slots = base + slot * np.arange(m)
        groups = {
            "agent": np.arange(base),
            "position": np.array([0, 1]),
            "battery": np.array([2]),
            "landed": np.array([3]),
            "partner": np.array([4, 5]),
            "home": np.array([6, 7, 8]),
            "patients": np.arange(base, views),
            "timers": slots + PATIENT_FEATURES.index("timer"),
            "triage": slots + PATIENT_FEATURES.index("weight"),
            "obstacles": np.arange(views, views + v2),
            "hazard": np.arange(views + v2, views + 2 * v2),  # wind window
            "network": np.arange(views + 2 * v2, views + 3 * v2),  # low-signal window
        }
        for g in groups.values():
            g.setflags(write=False)
        object.__setattr__(self, "groups", groups)

    @classmethod
    def from_config(cls, cfg: EnvConfig) -> ObservationLayout:
        return cls(cfg.num_patients, cfg.view_size)

    @property
    def dim(self) -> int:
        return (
            len(AGENT_FEATURES) + len(PATIENT_FEATURES) * self.num_patients + 3 * self.view_size**2
        )

    def indices(self, *names: str) -> np.ndarray:
        unknown = [n for n in names if n not in self.groups]
        if unknown:
            raise KeyError(
                f"unknown feature group {unknown[0]!r}: choose from {', '.join(self.groups)}"
            )
        return np.unique(np.concatenate([self.groups[n] for n in names]))

    def mask(self, *names: str) -> np.ndarray:
        """Float mask that is 0 on the named groups and 1 elsewhere."""
        keep = np.ones(self.dim, dtype=np.float32)
        if names:
            keep[self.indices(*names)] = 0.0
        return keep

    def index_table(self) -> list[tuple[str, str]]:
        """``(index range, feature)`` rows for documentation."""
        rows = [(str(i), f"agent.{n}") for i, n in enumerate(AGENT_FEATURES)]
        base = len(AGENT_FEATURES)
        for j in range(self.num_patients):
            s = base + len(PATIENT_FEATURES) * j
            rows.append((f"{s}–{s + 6}", f"patient[{j}].(" + ", ".join(PATIENT_FEATURES) + ")"))
        for name in ("obstacles", "hazard", "network"):
            g = self.groups[name]
            rows.append((f"{g[0]}–{g[-1]}", f"view.{name}"))
        return rows


def joint_observations(obs: np.ndarray) -> np.ndarray:
    """Joint input of SPEC §3: drone i sees ``[o_i, o_{i+1}, …, o_{i+N-1}]`` (cyclic).

    ``float32[B, N, D]`` -> ``float32[B, N, N * D]``.
    """
    b, n, d = obs.shape
    order = (np.arange(n)[:, None] + np.arange(n)[None, :]) % n
    return obs[:, order, :].reshape(b, n, n * d)


class ObservationBuilder:
    """Builds observations of all drones of all worlds with vectorized gathers."""

    def __init__(self, cfg: EnvConfig) -> None:
        self.cfg = cfg
        self.layout = ObservationLayout.from_config(cfg)
        self.zones = np.asarray(cfg.zones, dtype=np.int64)  # [N, 2]
        v = cfg.view_size
        self._win = np.arange(v)
        n = cfg.num_drones
        self._other = ~np.eye(n, dtype=bool)

    def build(self, s: WorldState, out: np.ndarray) -> np.ndarray:
        """Write observations ``float32[B, N, D]`` into ``out`` and return it."""
        cfg = self.cfg
        w, h = cfg.width, cfg.height
        b, n = s.pos.shape[:2]
        m = cfg.num_patients
        pos = s.pos
        px = pos[..., 0].astype(np.float32)
        py = pos[..., 1].astype(np.float32)
        out[..., 0] = px / w
        out[..., 1] = py / h
        out[..., 2] = s.battery / cfg.battery_capacity
        out[..., 3] = s.landed
        if n > 1:
            diff = pos[:, None, :, :] - pos[:, :, None, :]  # [B, i, j, 2] = pos_j - pos_i
            manhattan = np.abs(diff).sum(-1) + np.where(self._other, 0, 1 << 30)
            nearest = np.argmin(manhattan, axis=2)  # [B, N]
            rel = np.take_along_axis(diff, nearest[:, :, None, None], axis=2)[:, :, 0]
            out[..., 4] = rel[..., 0] / w
            out[..., 5] = rel[..., 1] / h
        else:
            out[..., 4:6] = 0.0
        home = (self.zones[None] - pos).astype(np.float32)
        norm = np.hypot(home[..., 0], home[..., 1])
        safe = np.where(norm > 0, norm, 1.0)
        out[..., 6] = home[..., 0] / safe
        out[..., 7] = home[..., 1] / safe
        out[..., 8] = np.abs(home).sum(-1) / (w + h)

        # patient slots [B, N, M, 7]
        slots = out[..., 9 : 9 + 7 * m].reshape(b, n, m, 7)
        visible = (s.status == PatientStatus.ACTIVE) | (s.status == PatientStatus.DELIVERED)
        cell = s.roster.cell.astype(np.float32)  # [B, M, 2]
        vec = cell[:, None, :, :] - pos[:, :, None, :].astype(np.float32)  # [B, N, M, 2]
        vnorm = np.hypot(vec[..., 0], vec[..., 1])
        vsafe = np.where(vnorm > 0, vnorm, 1.0)
        vis = visible[:, None, :].astype(np.float32)  # [B, 1, M]
        slots[..., 0] = (cell[:, None, :, 0] / w) * vis
        slots[..., 1] = (cell[:, None, :, 1] / h) * vis
        slots[..., 2] = vec[..., 0] / vsafe * vis
        slots[..., 3] = vec[..., 1] / vsafe * vis
        slots[..., 4] = (s.timer / cfg.t_max * (s.status == PatientStatus.ACTIVE))[:, None, :]
        slots[..., 5] = (s.status == PatientStatus.DELIVERED)[:, None, :]
        slots[..., 6] = (s.weight / 3.0)[:, None, :] * vis

        # local windows: padded maps, so the window of cell (x, y) starts at (x, y)
        v2 = self.cfg.view_size**2
        rows = pos[..., 1, None, None] + self._win[:, None]  # [B, N, V, 1]
        cols = pos[..., 0, None, None] + self._win[None, :]  # [B, N, 1, V]
        bi = np.arange(b)[:, None, None, None]
        start = 9 + 7 * m
        for k, grid in enumerate((s.obstacles, s.wind, s.signal)):
            out[..., start + k * v2 : start + (k + 1) * v2] = grid[bi, rows, cols].reshape(b, n, v2)
        return out
