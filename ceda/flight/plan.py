"""Where each drone will fly next: the cells ahead on its current path (path-aware setpoints).

A two-level policy (target choices, docs/model-card.md) decides *where* a drone goes, and
its executor flies the hazard-aware shortest path there one cell per world step
(:mod:`ceda.planning.hazard`). The flight coordinator reads the same decision and
predicts the next cells of that path, so the vehicles can be led along it instead of
chasing one cell at a time. The prediction uses only what the world shows (the decision,
the roster's cells, the hazards) and never touches the policy's state; where it cannot
know (a policy of primitive moves, a drone holding near its zone, an unexpected move),
it falls back to "the drone stays where the world put it", which is what a cell-by-cell
setpoint assumes anyway.

Decision meaning (``M`` patient slots): ``k < M`` flies to patient ``k`` while that
patient is active; ``M`` waits near the own landing zone; ``M + 1`` goes home to land.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ceda.env.types import PatientStatus
from ceda.planning.hazard import CostField, step_field

if TYPE_CHECKING:
    from ceda.env.core import VecDroneDeliveryEnv


class PathPredictor:
    """Predicts up to ``horizon`` cells ahead for every drone of a B = 1 world."""

    def __init__(self, horizon: int = 8) -> None:
        self.horizon = int(horizon)
        self._stamp: bytes | None = None
        self._field: CostField | None = None

    def _costs(self, env: VecDroneDeliveryEnv) -> CostField:
        s, cfg = env.state, env.cfg
        p, h, w = cfg.view_radius, cfg.height, cfg.width
        wind = s.wind[0, p : p + h, p : p + w]
        signal = s.signal[0, p : p + h, p : p + w]
        stamp = wind.tobytes() + signal.tobytes() + np.int64(id(env.graphs[0])).tobytes()
        if self._field is None or stamp != self._stamp:
            self._field = step_field(env.graphs[0], wind, signal, cfg.p_wind, cfg.p_fail)
            self._stamp = stamp
        return self._field

    def targets(self, env: VecDroneDeliveryEnv, decision: Any) -> np.ndarray | None:
        """Flat target cell per drone (-1: no path to predict), or None for a policy whose
        decisions are not target choices."""
        s, cfg = env.state, env.cfg
        m = cfg.num_patients
        d = np.asarray(decision, dtype=np.int64).reshape(-1)
        if d.shape[0] != env.num_drones or d.min(initial=0) < 0 or d.max(initial=0) > m + 1:
            return None
        w = cfg.width
        zones = env.zones[:, 1] * w + env.zones[:, 0]
        out = np.full(env.num_drones, -1, np.int64)
        for i, k in enumerate(d):
            if s.landed[0, i]:
                continue
            if k < m and s.status[0, k] == PatientStatus.ACTIVE:
                cell = s.roster.cell[0, k]
                out[i] = int(cell[1]) * w + int(cell[0])
            elif k == m + 1 or self._must_go_home(env, i):
                out[i] = zones[i]
            # waiting near the zone: it steps off and back; nothing to lead along
        return out

    @staticmethod
    def _must_go_home(env: VecDroneDeliveryEnv, i: int) -> bool:
        """A low battery sends the drone home whatever it chose (the executor's failsafe)."""
        return bool(env.state.battery[0, i] < env.cfg.low_battery)

    def predict(self, env: VecDroneDeliveryEnv, decision: Any, two_level: bool) -> np.ndarray:
        """``int64[N, horizon + 1, 2]`` cells ``(x, y)``: where each drone is now, then the
        cells ahead (repeating the last one where the path ends or is unknown)."""
        s, cfg = env.state, env.cfg
        n, w = env.num_drones, cfg.width
        here = s.pos[0, :, 1] * w + s.pos[0, :, 0]
        cells = np.repeat(here[:, None], self.horizon + 1, axis=1)
        target = self.targets(env, decision) if two_level else None
        if target is not None and (target >= 0).any():
            field = self._costs(env)
            nbr = env.graphs[0].neighbors
            cur = here.copy()
            active = target >= 0
            for k in range(1, self.horizon + 1):
                moves = field.first_moves(cur[active], target[active])
                nxt = cur.copy()
                idx = np.flatnonzero(active)
                ok = moves >= 0
                nxt[idx[ok]] = nbr[cur[idx[ok]], moves[ok]]
                nxt = np.where(nxt < env.graphs[0].size, nxt, cur)
                cells[:, k] = nxt
                cur = nxt
        out = np.stack([cells % w, cells // w], axis=-1)
        return out.reshape(n, self.horizon + 1, 2)
