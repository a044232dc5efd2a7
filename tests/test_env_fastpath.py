"""The optimized batched core against a plain reference implementation, bit for bit.

``ReferenceEnv`` below is the core's step as it was before the speed work (issue 5):
the formulas of SPEC §2–§4 written straightforwardly (broadcast comparisons of ``(x, y)``
pairs, one hash per random stream, distance fields and :meth:`GridGraph.paths` for the
hazard paths, a mask per zone, the original observation builder and reward). The
optimized :class:`VecDroneDeliveryEnv` must give the same observations, rewards, reward
terms, flags, metrics and state arrays, bit for bit, on random actions.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from ceda import EnvConfig
from ceda import rng as crng
from ceda.config import RewardConfig
from ceda.env import generator, observation
from ceda.env.core import StepResult, VecDroneDeliveryEnv
from ceda.env.generator import RouteTable, hazard_centres, paint_zones, zone_masks
from ceda.env.metrics import episode_record
from ceda.env.observation import ObservationBuilder, ObservationLayout
from ceda.env.reward import MILESTONE_TERMS, STEP_TERMS, StepEvents
from ceda.env.types import ACTION_DELTAS, Action, PatientStatus, WorldState
from ceda.errors import CedaError
from ceda.numerics import logistic
from ceda.planning import GridGraph

# ---------------------------------------------------------------------------- reference


def ref_hazard_centres(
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


def ref_zone_masks(centres: np.ndarray, radius: int, height: int, width: int) -> np.ndarray:
    """``bool[B, H, W]`` union of square zones of ``radius`` around ``centres int[B, Z, 2]``."""
    b, z = centres.shape[:2]
    if z == 0:
        return np.zeros((b, height, width), dtype=bool)
    xs = np.arange(width)
    ys = np.arange(height)
    in_x = np.abs(xs[None, None, :] - centres[:, :, 0:1]) <= radius  # [B, Z, W]
    in_y = np.abs(ys[None, None, :] - centres[:, :, 1:2]) <= radius  # [B, Z, H]
    return (in_y[:, :, :, None] & in_x[:, :, None, :]).any(axis=1)


def ref_compute_reward(
    cfg: RewardConfig, e: StepEvents, num_drones: int
) -> tuple[np.ndarray, dict]:
    """Return ``(reward float32[B, N], terms {name: float32[B, N]})``."""
    act = e.active_before
    f = act.astype(np.float64)
    terms: dict[str, np.ndarray] = {
        "time": -cfg.step * f,
        "clean": cfg.clean * (act & ~e.in_wind & ~e.in_signal),
        "shaping": cfg.shaping * (e.dist_prev - e.dist_now) * f,
        "wind": -cfg.wind * (act & e.in_wind),
        "signal": -cfg.signal * (act & e.in_signal),
        "low_battery": -cfg.low_battery * (act & e.low_battery),
        "closeness": -cfg.closeness * (act & e.close),
    }
    step = sum(terms[k] for k in STEP_TERMS)
    terms["step_clipped"] = np.clip(step, -cfg.step_clip, cfg.step_clip) * f
    terms["delivery"] = cfg.goal * e.delivery_value * f
    terms["crash"] = -cfg.crash * e.collisions * f
    terms["battery_depleted"] = -cfg.battery_depleted * (act & e.depleted)
    terms["land"] = cfg.land * (act & e.landed_now)
    terms["invalid_land"] = -cfg.invalid_land * (act & e.invalid_land)
    # shared by every drone, landed or not
    terms["death"] = np.broadcast_to(
        -(cfg.death / num_drones) * e.deaths[:, None].astype(np.float64), act.shape
    )
    # beyond the paper (0 by default): an episode that terminates early (all landed or a
    # battery empty) charges every patient still to serve, so landing early never pays
    terms["abandoned"] = np.broadcast_to(
        -(cfg.abandon / num_drones) * e.abandoned[:, None].astype(np.float64), act.shape
    )
    reward = terms["step_clipped"] + sum(terms[k] for k in MILESTONE_TERMS)
    out = {k: np.asarray(v, dtype=np.float32) for k, v in terms.items()}
    return reward.astype(np.float32), out


class RefObservationBuilder:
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


class ReferenceEnv(VecDroneDeliveryEnv):
    """The pre-optimization step, reset and hazard placement over the same state."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        cfg = kwargs.get("config") if "config" in kwargs else args[1]
        self._ref_builder = RefObservationBuilder(cfg)
        super().__init__(*args, **kwargs)

    def _reset_worlds(self, envs: np.ndarray) -> None:
        cfg, s, p = self.cfg, self.state, self._pad
        h, w = cfg.height, cfg.width
        for e in envs:
            rng = self._rngs[e]
            s.key[e] = crng.episode_key(rng)
            if self._fixed_map is not None:
                obstacles = self._fixed_map
            else:
                obstacles = generator.make_obstacle_map(cfg, rng)
            self.graphs[e] = GridGraph.for_map(obstacles)
            s.obstacles[e] = True
            s.obstacles[e, p : p + h, p : p + w] = obstacles
            roster = generator.draw_roster(cfg, obstacles, rng)
            for name, value in roster.items():
                getattr(s.roster, name)[e] = value
        s.t[envs] = 0
        s.pos[envs] = np.asarray(cfg.starts, dtype=np.int64)[None]  # SPEC §1 start cells
        s.battery[envs] = cfg.battery_capacity * cfg.initial_battery
        s.landed[envs] = False
        s.status[envs] = PatientStatus.PENDING
        s.timer[envs] = 0
        s.weight[envs] = s.roster.triage[envs]
        s.value[envs] = 0.0
        s.survival[envs] = 0.0
        s.delivered_step[envs] = -1
        s.delivered_survival[envs] = 0.0
        s.obstacle_collisions[envs] = 0
        s.drone_collisions[envs] = 0
        s.invalid_landings[envs] = 0
        self._spawn(envs)
        self._refresh_hazards(envs)
        s.dist_prev[envs] = self._target_distance()[envs]
        sub = s.take(envs)
        self._obs[envs] = self._ref_builder.build(
            sub, np.empty((len(envs), *self._obs.shape[1:]), np.float32)
        )

    # ------------------------------------------------------------------ world rules

    def _spawn(self, envs: np.ndarray) -> None:
        """Reveal roster patients whose spawn step is the world's current step."""
        s, cfg = self.state, self.cfg
        new = np.zeros_like(s.status, dtype=bool)
        new[envs] = (s.status[envs] == PatientStatus.PENDING) & (
            s.roster.spawn_step[envs] == s.t[envs, None]
        )
        if not new.any():
            return
        s.status[new] = PatientStatus.ACTIVE
        s.timer[new] = cfg.t_max
        s.weight[new] = s.roster.triage[new]
        s.value[new] = np.inf
        self._update_weights(new)

    def _refresh_hazards(self, envs: np.ndarray) -> None:
        """Re-place wind and low-signal zones on the paths drones need (SPEC §1)."""
        cfg, s, p = self.cfg, self.state, self._pad
        w, h = cfg.width, cfg.height
        nw, ns = cfg.num_wind_zones, cfg.num_signal_zones
        if nw + ns == 0 or len(envs) == 0:
            return
        zone_flat = self.zones[:, 1] * w + self.zones[:, 0]
        by_graph: dict[int, list[int]] = {}
        for e in envs:
            by_graph.setdefault(id(self.graphs[e]), []).append(int(e))
        for group in by_graph.values():
            g = np.array(group)
            centres = ref_hazard_centres(
                self.graphs[group[0]],
                s.roster.cell[g, :, 1] * w + s.roster.cell[g, :, 0],
                s.status[g] == PatientStatus.ACTIVE,
                s.pos[g, :, 1] * w + s.pos[g, :, 0],
                ~s.landed[g],
                zone_flat,
                s.key[g],
                s.t[g],
                nw + ns,
            )
            ys, xs = np.divmod(centres, w)
            s.wind_centres[g] = np.stack([xs[:, :nw], ys[:, :nw]], -1)
            s.signal_centres[g] = np.stack([xs[:, nw:], ys[:, nw:]], -1)
        s.wind[envs, p : p + h, p : p + w] = ref_zone_masks(
            s.wind_centres[envs], cfg.wind_radius, h, w
        )
        s.signal[envs, p : p + h, p : p + w] = ref_zone_masks(
            s.signal_centres[envs], cfg.signal_radius, h, w
        )

    def _target_distance(self) -> np.ndarray:
        """``D_t`` of SPEC §4: Manhattan distance to the nearest active patient, else home."""
        s = self.state
        d = np.abs(s.pos[:, :, None, :] - s.roster.cell[:, None, :, :]).sum(-1)  # [B, N, M]
        active = (s.status == PatientStatus.ACTIVE)[:, None, :]
        big = np.iinfo(np.int64).max // 4
        nearest = np.where(active, d, big).min(axis=2)
        home = np.abs(s.pos - self.zones[None]).sum(-1)
        return np.where(active.any(axis=2), nearest, home)

    def _cell_flags(self, grid: np.ndarray, pos: np.ndarray) -> np.ndarray:
        bi = np.arange(pos.shape[0])[:, None]
        return grid[bi, pos[..., 1] + self._pad, pos[..., 0] + self._pad]

    def step(self, actions: Any) -> StepResult:
        """Advance every world one step (the order of SPEC §2)."""
        if self._needs_reset:
            raise CedaError("step() called after the episode ended without autoreset: call reset()")
        a = self._check_actions(actions)
        held = self._held.copy()
        snapshot = self._snapshot(held) if held.any() else None
        cfg, s = self.cfg, self.state
        b, n = a.shape
        drones = np.arange(n)
        t_col = s.t[:, None]
        key_col = s.key[:, None]

        # 1. landed drones do nothing
        active_before = ~s.landed
        moving = active_before & (a < Action.LAND)
        # 2. stochastic move failures where the drone is (independent draws)
        in_signal0 = self._cell_flags(s.signal, s.pos)
        in_wind0 = self._cell_flags(s.wind, s.pos)
        fail = (
            in_signal0 & (crng.uniform(key_col, t_col, crng.STREAM_SIGNAL, drones) < cfg.p_fail)
        ) | (in_wind0 & (crng.uniform(key_col, t_col, crng.STREAM_WIND, drones) < cfg.p_wind))
        attempt = moving & ~fail
        target = s.pos + ACTION_DELTAS[a] * attempt[..., None]
        # 3. off-grid or obstacle: blocked, one obstacle collision
        blocked = attempt & self._cell_flags(s.obstacles, target)  # padding marks off-grid
        target = np.where(blocked[..., None], s.pos, target)
        # 4. same target cell or swapped cells: both stay, one collision each
        drone_hit = np.zeros((b, n), dtype=bool)
        if n > 1:
            pair = active_before[:, :, None] & active_before[:, None, :] & ~np.eye(n, dtype=bool)
            swap = (
                (target[:, :, None, :] == s.pos[:, None, :, :]).all(-1)
                & (target[:, None, :, :] == s.pos[:, :, None, :]).all(-1)
                & pair
            )
            for _ in range(n):
                same = (target[:, :, None, :] == target[:, None, :, :]).all(-1) & pair
                conflict = (same | swap).any(axis=2)
                if not conflict.any():
                    break
                drone_hit |= conflict
                target = np.where(conflict[..., None], s.pos, target)
                swap = swap & ~conflict[:, :, None] & ~conflict[:, None, :]
        s.pos = target
        # 5. LAND on the own landing zone lands; anywhere else is invalid
        land_cmd = active_before & (a == Action.LAND)
        on_zone = (s.pos == self.zones[None]).all(-1)
        landed_now = land_cmd & on_zone
        invalid = land_cmd & ~on_zone
        s.landed |= landed_now
        airborne = ~s.landed
        # 6. battery drain by the end-of-move cell
        in_wind = self._cell_flags(s.wind, s.pos)
        in_signal = self._cell_flags(s.signal, s.pos)
        drain = np.where(in_wind, cfg.drain_wind, cfg.drain_base) * airborne
        had_charge = s.battery > 0
        s.battery = np.maximum(s.battery - drain, 0.0)
        depleted = had_charge & (s.battery <= 0)
        # 7. deliveries: an airborne drone on an active patient's cell
        active_p = s.status == PatientStatus.ACTIVE
        on_patient = (
            (s.pos[:, :, None, :] == s.roster.cell[:, None, :, :]).all(-1)
            & airborne[:, :, None]
            & active_p[:, None, :]
        )  # [B, N, M]
        served = on_patient.any(axis=1)
        # the monotone rule pays the running minimum of w·t_rem/T_max (SPEC §4)
        value = s.value if cfg.monotone_delivery else s.weight * s.timer / cfg.t_max
        delivery_value = (on_patient * value[:, None, :]).sum(axis=2)
        if served.any():
            s.status[served] = PatientStatus.DELIVERED
            s.delivered_step[served] = np.broadcast_to(t_col + 1, served.shape)[served]
            s.delivered_survival[served] = s.survival[served]
            s.timer[served] = 0
        # 8. timers, expiry, weights, spawning, hazards
        still = s.status == PatientStatus.ACTIVE
        s.timer -= still
        expired = still & (s.timer <= 0)
        s.status[expired] = PatientStatus.EXPIRED
        alive = still & ~expired
        s.t += 1
        self._update_weights(alive)
        self._spawn(np.arange(b))
        refresh = np.flatnonzero(s.t % cfg.hazard_refresh == 0)
        if refresh.size:
            self._refresh_hazards(refresh)
        # collision counters
        collisions = blocked.astype(np.int64) + drone_hit
        s.obstacle_collisions += blocked.sum(axis=1)
        s.drone_collisions += drone_hit.sum(axis=1)
        s.invalid_landings += invalid.sum(axis=1)

        # reward (SPEC §4)
        dist_now = self._target_distance()
        if n > 1:
            sep = np.abs(s.pos[:, :, None, :] - s.pos[:, None, :, :]).sum(-1)
            others = airborne[:, None, :] & ~np.eye(n, dtype=bool)
            close = ((sep < cfg.reward.close_radius) & others).any(axis=2)
        else:
            close = np.zeros((b, n), dtype=bool)
        # 9. termination (before the reward: the optional abandonment term needs it)
        terminated = s.landed.all(axis=1) | (s.battery <= 0).any(axis=1)
        truncated = (s.t >= cfg.horizon) & ~terminated
        left = (s.status == PatientStatus.ACTIVE) | (s.status == PatientStatus.PENDING)
        events = StepEvents(
            active_before=active_before,
            in_wind=in_wind,
            in_signal=in_signal,
            low_battery=s.battery < cfg.low_battery,
            close=close,
            dist_prev=s.dist_prev,
            dist_now=dist_now,
            delivery_value=delivery_value,
            collisions=collisions,
            depleted=depleted,
            landed_now=landed_now,
            invalid_land=invalid,
            deaths=expired.sum(axis=1),
            abandoned=np.where(terminated, left.sum(axis=1), 0),
        )
        reward, terms = ref_compute_reward(cfg.reward, events, n)
        s.dist_prev = dist_now

        # observations: landed drones keep the observation of the step they landed on
        frozen = ~active_before
        prev = self._obs[frozen]
        self._ref_builder.build(s, self._obs)
        self._obs[frozen] = prev

        if snapshot is not None:  # finished worlds waiting for reset() do not move
            self._restore(held, snapshot)
            reward[held] = 0.0
            for term in terms.values():
                term[held] = 0.0
            terminated[held] = False
            truncated[held] = False
        done = terminated | truncated

        info: dict[str, Any] = {
            "reward_terms": terms,
            "held": held,
            "drone_done": s.landed | done[:, None],
            "episode_done": done,
            "metrics": [None] * b,
        }
        if done.any():
            ended = np.flatnonzero(done)
            for e in ended:
                info["metrics"][e] = episode_record(cfg, s, int(e))
            info["final_obs"] = self._obs.copy()
            if self.autoreset:
                self._reset_worlds(ended)
            else:
                self._held |= done
                self._needs_reset = bool(self._held.all())
        return StepResult(self._obs.copy(), reward, terminated, truncated, info)

    def _update_weights(self, alive: np.ndarray) -> None:
        """Survival ``S = 1/(1+exp(a·t_elapsed − b))``; weights only escalate (SPEC §1)."""
        s = self.state
        r = s.roster
        elapsed = (s.t[:, None] - r.spawn_step).astype(np.float64)
        surv = logistic(r.decay_a * elapsed - r.decay_b)
        level = np.where(surv < r.theta_critical, 3, np.where(surv < r.theta_serious, 2, 1))
        s.survival = np.where(alive, surv, s.survival)
        s.weight = np.where(alive, np.maximum(s.weight, level), s.weight)
        current = s.weight * s.timer / self.cfg.t_max
        s.value = np.where(alive, np.minimum(s.value, current), s.value)


# ---------------------------------------------------------------------------- comparison


def bits(x: Any) -> Any:
    """An array's exact bits (so -0.0 differs from 0.0 and NaNs compare by payload)."""
    x = np.asarray(x)
    if x.dtype.kind == "f":
        return x.view(np.dtype(f"u{x.dtype.itemsize}"))
    return x


def assert_same_state(a: WorldState, b: WorldState, where: str) -> None:
    for f in dataclasses.fields(WorldState):
        if f.name == "roster":
            for g in dataclasses.fields(a.roster):
                u, v = getattr(a.roster, g.name), getattr(b.roster, g.name)
                assert u.dtype == v.dtype and np.array_equal(bits(u), bits(v)), (where, g.name)
            continue
        u, v = getattr(a, f.name), getattr(b, f.name)
        assert u.dtype == v.dtype, (where, f.name, u.dtype, v.dtype)
        assert np.array_equal(bits(u), bits(v)), (where, f.name)


def assert_same_result(r: StepResult, q: StepResult, where: str) -> None:
    assert r.obs.dtype == q.obs.dtype == np.float32
    assert np.array_equal(bits(r.obs), bits(q.obs)), where
    assert r.reward.dtype == q.reward.dtype == np.float32
    assert np.array_equal(bits(r.reward), bits(q.reward)), where
    assert np.array_equal(r.terminated, q.terminated) and np.array_equal(r.truncated, q.truncated)
    assert r.info.keys() == q.info.keys(), where
    assert list(r.info["reward_terms"]) == list(q.info["reward_terms"])
    for k, v in r.info["reward_terms"].items():
        w = q.info["reward_terms"][k]
        assert v.dtype == w.dtype and v.shape == w.shape, (where, k)
        assert np.array_equal(bits(v), bits(w)), (where, k)
    for k in ("held", "drone_done", "episode_done"):
        assert np.array_equal(r.info[k], q.info[k]), (where, k)
    if "final_obs" in r.info:
        assert np.array_equal(bits(r.info["final_obs"]), bits(q.info["final_obs"])), where
    assert r.info["metrics"] == q.info["metrics"], where


def run_both(cfg: EnvConfig, b: int, steps: int, seed: int, land: float = 0.05, **kw: Any):
    fast = VecDroneDeliveryEnv(b, cfg, seed=seed, **kw)
    ref = ReferenceEnv(b, cfg, seed=seed, **kw)
    assert np.array_equal(bits(fast.observations), bits(ref.observations))
    assert_same_state(fast.state, ref.state, "reset")
    rng = np.random.default_rng(seed)
    p = [(1 - land) / 4] * 4 + [land]
    episodes = 0
    for k in range(steps):
        a = rng.choice(5, size=(b, cfg.num_drones), p=p)
        r, q = fast.step(a), ref.step(a)
        where = f"step {k}"
        assert_same_result(r, q, where)
        assert_same_state(fast.state, ref.state, where)
        episodes += int(r.info["episode_done"].sum())
        if not kw.get("autoreset", True) and fast._needs_reset:
            seeds = [seed + 1000 + k + i for i in range(b)]
            fast.reset(seed=seeds)
            ref.reset(seed=seeds)
    return episodes


@pytest.mark.parametrize("b", [1, 7, 64])
def test_fast_core_equals_reference_baseline(b: int) -> None:
    cfg = EnvConfig(horizon=150)
    assert run_both(cfg, b, 320, seed=b) > 0  # autoresets included


@pytest.mark.skipif(observation._compile() is None, reason="numba is not installed")
def test_numba_and_numpy_observations_agree() -> None:
    cfg = EnvConfig(horizon=120, num_drones=3, landing_zones=((2, 2), (47, 47), (2, 47)))
    fast, plain = VecDroneDeliveryEnv(16, cfg, seed=4), VecDroneDeliveryEnv(16, cfg, seed=4)
    plain._builder.compiled = False
    rng = np.random.default_rng(4)
    for k in range(300):
        a = rng.choice(5, size=(16, 3), p=[0.24] * 4 + [0.04])
        assert_same_result(fast.step(a), plain.step(a), f"step {k}")


@pytest.mark.parametrize(
    "overrides",
    [
        dict(num_drones=3, num_patients=5, n_init=2, spawn_interval=20, horizon=90),
        dict(num_drones=1, horizon=80, p_fail=0.0),
        dict(
            num_drones=4,
            width=12,
            height=12,
            num_obstacles=20,
            num_patients=6,
            n_init=3,
            spawn_interval=7,
            horizon=60,
            hazard_refresh=5,
            wind_radius=3,
            p_wind=1.0,
        ),
        dict(randomize_map=True, num_obstacles=150, horizon=60, monotone_delivery=False),
        dict(
            width=20,
            height=15,
            num_obstacles=40,
            obstacle_layout="uniform",
            p_wind=0.0,
            num_signal_zones=0,
            horizon=70,
            view_radius=3,
        ),
        dict(num_wind_zones=0, num_signal_zones=0, horizon=50, t_max=30, decay_rate_scale=10.0),
    ],
)
def test_fast_core_equals_reference_other_worlds(overrides: dict) -> None:
    cfg = EnvConfig(**overrides)
    run_both(cfg, 7, 200, seed=3, land=0.1)


def test_fast_core_equals_reference_with_held_worlds() -> None:
    cfg = EnvConfig(num_drones=2, width=10, height=10, num_obstacles=5, horizon=40)
    run_both(cfg, 5, 200, seed=9, land=0.3, autoreset=False)


@pytest.mark.parametrize("n", [2, 3])
def test_fast_core_equals_reference_on_hand_set_states(n: int) -> None:
    """Drones swapping, sharing targets, on patients and zones: states set by hand."""
    zones = ((0, 0), (9, 9), (0, 9))[:n]
    cfg = EnvConfig(
        width=10,
        height=10,
        num_obstacles=0,
        num_drones=n,
        num_patients=4,
        n_init=4,
        landing_zones=zones,
        horizon=500,
        wind_radius=3,
        signal_radius=3,
    )
    fast, ref = VecDroneDeliveryEnv(16, cfg, seed=1), ReferenceEnv(16, cfg, seed=1)
    rng = np.random.default_rng(5)
    swaps = 0
    for k in range(200):
        cells = rng.integers(0, 10, size=(16, n, 2))
        a = rng.integers(0, 5, size=(16, n))
        if k % 2 == 0:  # orthogonal neighbours heading for each other: swaps
            d = rng.integers(0, 4, size=16)
            cells[:, 1] = np.clip(cells[:, 0] + ACTION_DELTAS[d], 0, 9)
            a[:, 0], a[:, 1] = d, d ^ 1  # UP<->DOWN, LEFT<->RIGHT
            swaps += int(((cells[:, 1] != cells[:, 0]).any(-1)).sum())
        for env in (fast, ref):
            s = env.state
            s.pos[:] = cells
            s.pos[s.landed] = np.broadcast_to(env.zones, s.pos.shape)[s.landed]
            s.roster.cell[:, 0] = np.clip(cells[:, 0] + (0, 1), 0, 9)  # next to drone 0
        r, q = fast.step(a), ref.step(a)
        assert_same_result(r, q, f"step {k}")
        assert_same_state(fast.state, ref.state, f"step {k}")
    assert swaps > 100
    assert fast.state.drone_collisions.sum() > 50


def test_route_table_paths_equal_grid_paths() -> None:
    rng = np.random.default_rng(0)
    for trial in range(40):
        w, h = int(rng.integers(5, 30)), int(rng.integers(5, 30))
        obstacles = rng.random((h, w)) < rng.uniform(0.0, 0.4)  # may be disconnected
        g = GridGraph(obstacles)
        free = np.flatnonzero(~obstacles.reshape(-1))
        if free.size < 2:
            continue
        k, m, n = int(rng.integers(1, 40)), int(rng.integers(1, 9)), int(rng.integers(1, 4))
        for _ in range(3):
            args = (
                g,
                rng.choice(free, size=(k, m)) if trial % 4 else rng.integers(0, w * h, (k, m)),
                rng.random((k, m)) < rng.uniform(0, 1),
                rng.choice(free, size=(k, n)),
                rng.random((k, n)) < 0.8,
                rng.choice(free, size=n),
                rng.integers(0, 2**63, size=k).astype(np.uint64),
                rng.integers(0, 800, size=k),
                int(rng.integers(0, 7)),
            )
            expected = ref_hazard_centres(*args)
            for use_routes in (True, False):
                got = hazard_centres(*args, use_routes=use_routes)
                assert got.dtype == expected.dtype and np.array_equal(got, expected), trial
        table = RouteTable(g)
        src, dst = rng.choice(free, size=50), rng.choice(free, size=50)
        cells, valid = g.paths(src, dst)
        marks = table.path_marks(src, dst, np.arange(50))
        reach = valid[:, 0]
        expected_marks = set((np.arange(50)[:, None] * g.size + cells)[valid].tolist())
        assert set(marks.tolist()) == expected_marks
        assert not reach.all() or len(marks) == valid.sum()


def test_paint_zones_equals_zone_masks() -> None:
    rng = np.random.default_rng(1)
    for _ in range(30):
        h, w, pad = int(rng.integers(3, 20)), int(rng.integers(3, 20)), int(rng.integers(1, 4))
        k, z, radius = int(rng.integers(1, 9)), int(rng.integers(0, 5)), int(rng.integers(0, 5))
        centres = np.stack([rng.integers(0, w, (k, z)), rng.integers(0, h, (k, z))], -1)
        grid = rng.random((k + 3, h + 2 * pad, w + 2 * pad)) < 0.5
        expected = grid.copy()
        worlds = rng.permutation(k + 3)[:k]
        expected[worlds, pad : pad + h, pad : pad + w] = ref_zone_masks(centres, radius, h, w)
        assert np.array_equal(
            zone_masks(centres, radius, h, w), ref_zone_masks(centres, radius, h, w)
        )
        paint_zones(grid, worlds, centres, radius, pad)
        assert np.array_equal(grid, expected)
        strided = np.zeros((k + 3, h + 2 * pad, 2 * (w + 2 * pad)), bool)[:, :, ::2]
        paint_zones(strided, worlds, centres, radius, pad)
        assert np.array_equal(
            strided[worlds, pad : pad + h, pad : pad + w],
            expected[worlds, pad : pad + h, pad : pad + w],
        )


def test_builder_equals_reference_on_random_states() -> None:
    rng = np.random.default_rng(2)
    for trial in range(12):
        n, m = int(rng.integers(1, 5)), int(rng.integers(1, 9))
        cfg = EnvConfig(
            num_drones=n,
            num_patients=m,
            n_init=min(m, 2),
            width=int(rng.integers(9, 30)),
            height=int(rng.integers(9, 30)),
            num_obstacles=5,
            view_radius=int(rng.integers(1, 4)),
        )
        b = int(rng.integers(1, 20))
        env = VecDroneDeliveryEnv(b, cfg, seed=trial)
        old = RefObservationBuilder(cfg)
        builders = [ObservationBuilder(cfg) for _ in range(3)]
        builders[0].compiled = False  # NumPy with the offset tables
        builders[1]._lut = None  # the formulas, as on grids too large for the offset tables
        # builders[2]: the numba kernel when numba is installed, else NumPy again
        for _ in range(20):
            env.step(rng.integers(0, 5, size=(b, n)))
            s = env.state
            s.battery[:] = rng.uniform(0, 100, size=s.battery.shape)
            s.status[:] = rng.integers(0, 4, size=s.status.shape)
            s.weight[:] = rng.integers(1, 4, size=s.weight.shape)
            s.timer[:] = rng.integers(0, 251, size=s.timer.shape)
            expected = old.build(s, np.full((b, n, cfg.obs_dim), np.nan, np.float32))
            stacked = np.stack([s.obstacles, s.wind, s.signal])
            for grids in (None, stacked):
                for builder in builders:
                    got = builder.build(s, np.full((b, n, cfg.obs_dim), np.nan, np.float32), grids)
                    assert np.array_equal(bits(got), bits(expected))


def test_state_maps_are_views_of_the_stacked_grids() -> None:
    """Writing ``env.state.wind`` (as tests and tools do) is seen by the next step."""
    env = VecDroneDeliveryEnv(2, EnvConfig(), seed=0)
    s = env.state
    assert np.shares_memory(s.obstacles, env._grids) and np.shares_memory(s.wind, env._grids)
    p = env.cfg.view_radius
    x, y = s.pos[1, 0]
    s.wind[1, y + p, x + p] = True
    assert env._flat[1][env._origin[1, 0] + y * env._wp + x]
