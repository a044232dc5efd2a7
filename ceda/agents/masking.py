"""Legal actions read from a drone's own observation (an addition beyond the paper).

A move is illegal when the drone's local obstacle view shows the neighbouring cell
blocked (an obstacle or off the grid: a sure collision), and ``LAND`` is illegal away
from the drone's own landing zone (a sure invalid landing). Masking them takes the
sure penalties out of exploration and out of the TD target's max; the paper's agent has
no mask (``TrainConfig.mask_actions = False``).

``give_way`` (``TrainConfig.give_way``, the ``guided`` preset) adds a rule that makes
drone-drone collisions impossible for two drones, from the own observation alone (the
nearest drone's offset, agent features ``dx/W, dy/H``): no drone moves onto the nearest
drone's cell, and every drone but drone 0 also keeps out of the cells next to it. Two
drones collide only by ending in one cell or swapping (SPEC §2, step 4); the first needs a
cell next to both, which only drone 0 may enter, the second needs a move onto the other's
cell. Where the rule leaves no legal action the drone stays put (``LAND``: away from its
zone an invalid landing, never a collision), as the target executor's separation rule
does. With more drones the observation shows only the nearest one, so the rule lowers
collisions without ruling them out. Measured reason (docs/training.md,
"The guided preset"): a greedy primitive-move network replays the same conflict step after
step (both drones stay, see the same inputs, choose the same moves), 31 collisions per
episode on validation seeds, 163 of 178 of them two drones stepping into one cell.

``no_reversal`` (``TrainConfig.no_reversal``, needs the ``guidance`` extras, which carry
the previous action) takes away the move that undoes the drone's previous move. A
shortest path never reverses; a greedy network whose Q-values for opposite moves differ
by less than their noise does, step after step: 37 % of the moves of the guided run
without it (episode 200, 8 validation episodes) undid the move before.
"""

from __future__ import annotations

import numpy as np
import torch

from ceda.env.observation import AGENT_FEATURES, ObservationLayout
from ceda.env.types import Action


def neighbour_slots(layout: ObservationLayout) -> np.ndarray:
    """Observation index of the obstacle-view cell each move leads to (UP, DOWN, LEFT,
    RIGHT); the view is row-major, rows south to north, columns west to east."""
    v = layout.view_size
    r = v // 2
    start = int(layout.groups["obstacles"][0])
    cell = {
        Action.UP: (r + 1, r),
        Action.DOWN: (r - 1, r),
        Action.LEFT: (r, r - 1),
        Action.RIGHT: (r, r + 1),
    }
    return np.array([start + row * v + col for row, col in cell.values()], dtype=np.int64)


def legal_actions(obs: np.ndarray, layout: ObservationLayout) -> np.ndarray:
    """``float32[..., D]`` observations -> ``bool[..., 5]`` legal actions."""
    legal = np.ones((*obs.shape[:-1], 5), dtype=bool)
    legal[..., :4] = obs[..., neighbour_slots(layout)] < 0.5
    home = obs[..., AGENT_FEATURES.index("home_dist")]
    legal[..., Action.LAND] = home == 0.0
    return legal


def legal_actions_torch(obs: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
    """The same on a tensor ``[..., D]`` (``slots`` from :func:`neighbour_slots`)."""
    moves = obs[..., slots] < 0.5
    land = obs[..., AGENT_FEATURES.index("home_dist")] == 0.0
    return torch.cat([moves, land.unsqueeze(-1)], dim=-1)


def masked(q: torch.Tensor, legal: torch.Tensor) -> torch.Tensor:
    """Q-values with illegal actions at -inf (at least one action is always legal: every
    free cell is 4-connected to the landing zones)."""
    return q.masked_fill(~legal, float("-inf"))


_MOVES = np.array([[0, 1], [0, -1], [-1, 0], [1, 0]], dtype=np.int64)  # UP DOWN LEFT RIGHT


def give_way(legal: np.ndarray, obs: np.ndarray, width: int, height: int) -> np.ndarray:
    """``legal`` (``bool[..., N, 5]``) with the give-way rule applied; ``obs``
    ``[..., N, D]`` (the drone axis is the one before the features)."""
    n = obs.shape[-2]
    if n < 2:
        return legal
    i = AGENT_FEATURES.index("partner_dx")
    dx = np.rint(obs[..., i] * width).astype(np.int64)
    dy = np.rint(obs[..., i + 1] * height).astype(np.int64)
    dist = np.abs(_MOVES[:, 0] - dx[..., None]) + np.abs(_MOVES[:, 1] - dy[..., None])
    keep_out = np.where(np.arange(n) > 0, 1, 0)[:, None]  # [N, 1]: drone 0 only not onto
    strict = legal.copy()
    strict[..., :4] &= dist > keep_out
    stay = np.zeros_like(legal)
    stay[..., 4] = True  # LAND: lands on the own zone, elsewhere it stays put
    return np.where(strict.any(-1, keepdims=True), strict, stay)


_REVERSE = np.array([1, 0, 3, 2], dtype=np.int64)  # UP<->DOWN, LEFT<->RIGHT


def no_reversal(legal: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """``legal`` (``bool[..., 5]``) without the move that undoes the previous one;
    ``prev`` (``[..., 5]``) is the previous action one-hot (all zeros: none yet), the
    last five floats of the ``guidance`` extras. Where that leaves nothing legal the
    move stays legal."""
    strict = legal.copy()
    strict[..., :4] &= ~(prev[..., _REVERSE] > 0.5)
    return np.where(strict.any(-1, keepdims=True), strict, legal)
