"""Pictures of one world: an RGB image (``uint8[H·c, W·c, 3]``, north up) and ANSI text."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ceda.config import EnvConfig
from ceda.env.types import PatientStatus, WorldState


class World(Protocol):
    """What the viewer draws: the batched world's config, state and landing zones.

    ``VecDroneDeliveryEnv`` satisfies it; typing against this instead of the env class
    keeps the viewer below the core (the core imports the viewer for ``render``).
    """

    cfg: EnvConfig
    state: WorldState
    zones: np.ndarray  # int64[N, 2], (x, y)
    num_drones: int
    num_patients: int


CELL_PX = 10
COLORS = {
    "free": (245, 245, 240),
    "obstacle": (60, 60, 60),
    "wind": (255, 200, 120),
    "signal": (200, 160, 230),
    "both": (225, 170, 170),
    "zone": (120, 200, 120),
    "delivered": (190, 190, 190),
    # patients by current weight: blue Stable, orange Urgent, red Critical (paper Fig. 6)
    1: (40, 110, 220),
    2: (245, 140, 20),
    3: (215, 30, 30),
}
DRONE_COLORS = [(200, 20, 60), (20, 60, 200), (20, 150, 60), (150, 60, 160), (200, 120, 0)]


def _grids(env: World, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p, h, w = env.cfg.view_radius, env.cfg.height, env.cfg.width
    s = env.state
    crop = (slice(p, p + h), slice(p, p + w))
    return s.obstacles[b][crop], s.wind[b][crop], s.signal[b][crop]


def render_rgb(env: World, b: int = 0, cell_px: int = CELL_PX) -> np.ndarray:
    """Grid, obstacles, hazards, landing zones, patients by class and drones."""
    obstacles, wind, signal = _grids(env, b)
    h, w = obstacles.shape
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = COLORS["free"]
    img[wind] = COLORS["wind"]
    img[signal] = COLORS["signal"]
    img[wind & signal] = COLORS["both"]
    img[obstacles] = COLORS["obstacle"]
    for x, y in env.zones:
        img[y, x] = COLORS["zone"]
    big = np.repeat(np.repeat(img, cell_px, axis=0), cell_px, axis=1)
    s = env.state

    def paint(x: int, y: int, color: tuple[int, int, int], inset: int) -> None:
        y0, x0 = y * cell_px + inset, x * cell_px + inset
        big[y0 : y0 + cell_px - 2 * inset, x0 : x0 + cell_px - 2 * inset] = color

    for j in range(env.num_patients):
        st = s.status[b, j]
        x, y = s.roster.cell[b, j]
        if st == PatientStatus.ACTIVE:
            paint(x, y, COLORS[int(s.weight[b, j])], max(1, cell_px // 5))
        elif st == PatientStatus.DELIVERED:
            paint(x, y, COLORS["delivered"], max(1, cell_px // 3))
    for i in range(env.num_drones):
        x, y = s.pos[b, i]
        paint(x, y, DRONE_COLORS[i % len(DRONE_COLORS)], 0 if not s.landed[b, i] else cell_px // 4)
    return np.ascontiguousarray(big[::-1])  # row 0 of the image is the north edge


def render_ansi(env: World, b: int = 0) -> str:
    """Text map, north up: ``#`` obstacle, ``~`` wind, ``:`` low signal, ``*`` both,
    ``Z`` landing zone, ``1``–``3`` patient by weight, ``d`` delivered, drones ``A``, ``B``…
    (lower case once landed)."""
    obstacles, wind, signal = _grids(env, b)
    h, w = obstacles.shape
    chars = np.full((h, w), ".", dtype="<U1")
    chars[wind] = "~"
    chars[signal] = ":"
    chars[wind & signal] = "*"
    chars[obstacles] = "#"
    for x, y in env.zones:
        chars[y, x] = "Z"
    s = env.state
    for j in range(env.num_patients):
        x, y = s.roster.cell[b, j]
        if s.status[b, j] == PatientStatus.ACTIVE:
            chars[y, x] = str(int(s.weight[b, j]))
        elif s.status[b, j] == PatientStatus.DELIVERED:
            chars[y, x] = "d"
    for i in range(env.num_drones):
        x, y = s.pos[b, i]
        letter = chr(ord("A") + i % 26)
        chars[y, x] = letter.lower() if s.landed[b, i] else letter
    lines = ["".join(row) for row in chars[::-1]]
    batt = " ".join(
        f"{chr(ord('A') + i % 26)}:{s.battery[b, i]:.1f}" for i in range(env.num_drones)
    )
    lines.append(f"t={int(s.t[b])} battery {batt}")
    return "\n".join(lines) + "\n"
