"""The batched core: B worlds of SPEC §1–§5 held in NumPy arrays and stepped together.

This is the single implementation of the world's rules; the PettingZoo wrapper, the
baselines, the trainer and the flight coordinator all drive it rather than copy it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar, NamedTuple

import numpy as np

from ceda import rng as crng
from ceda.config import EnvConfig
from ceda.env import generator
from ceda.env.metrics import episode_record
from ceda.env.observation import ObservationBuilder, ObservationLayout
from ceda.env.reward import REWARD_TERMS, StepEvents, compute_reward
from ceda.env.types import ACTION_DELTAS, NUM_ACTIONS, Action, PatientStatus, Roster, WorldState
from ceda.errors import CedaError
from ceda.numerics import logistic
from ceda.planning import GridGraph

Seed = int | Sequence[int] | None


_ROSTER_FIELDS = tuple(f.name for f in dataclasses.fields(Roster))
_STATE_FIELDS = tuple(f.name for f in dataclasses.fields(WorldState) if f.name != "roster")
_PENDING = int(PatientStatus.PENDING)
_ACTIVE = int(PatientStatus.ACTIVE)
_DELIVERED = int(PatientStatus.DELIVERED)
_EXPIRED = int(PatientStatus.EXPIRED)
_LAND = int(Action.LAND)
_FAR = np.iinfo(np.int64).max // 4  # "no active patient" in the nearest-patient minimum
# the ufuncs' reductions, called directly: ndarray.any()/.sum() add a Python-level wrapper
_any, _all = np.logical_or.reduce, np.logical_and.reduce
_sum, _min, _max = np.add.reduce, np.minimum.reduce, np.maximum.reduce


class ActionError(CedaError, ValueError):
    """Actions of the wrong shape, type or range."""


class StepResult(NamedTuple):
    obs: np.ndarray  # float32[B, N, D]
    reward: np.ndarray  # float32[B, N]
    terminated: np.ndarray  # bool[B]
    truncated: np.ndarray  # bool[B]
    info: dict[str, Any]


class VecDroneDeliveryEnv:
    """``num_envs`` independent worlds stepped with one call.

    ``step(actions int[B, N])`` returns :class:`StepResult`. ``info`` holds
    ``reward_terms`` ({term: float32[B, N]}), ``drone_done`` (bool[B, N]: landed or the
    episode ended), ``episode_done`` (bool[B]) and ``metrics`` (a SPEC §5 record per
    world whose episode ended this step, else ``None``). With ``autoreset`` a finished
    world starts its next episode at once: ``obs`` then holds the new episode's first
    observation and ``info["final_obs"]`` the last one of the old.

    Seeding: ``reset(seed=s)`` gives world b the entropy ``(s, b)``; ``reset(seed=[s_0,
    …])`` gives world b the entropy ``(s_b, 0)``. So a single world reset with seed
    ``s_b`` replays world b exactly.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array", "ansi"]}

    def __init__(
        self,
        num_envs: int = 1,
        config: EnvConfig | None = None,
        seed: Seed = None,
        autoreset: bool = True,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise CedaError(f"num_envs = {num_envs!r} must be an integer >= 1")
        self.cfg = cfg = config if config is not None else EnvConfig()
        if not isinstance(cfg, EnvConfig):
            raise CedaError(f"config must be an EnvConfig, got {type(cfg).__name__}")
        self.num_envs = num_envs
        self.autoreset = autoreset
        self.num_drones = cfg.num_drones
        self.num_patients = cfg.num_patients
        self.layout = ObservationLayout.from_config(cfg)
        self.obs_dim = cfg.obs_dim
        self.zones = np.asarray(cfg.zones, dtype=np.int64)  # [N, 2]
        self.starts = np.asarray(cfg.starts, dtype=np.int64)  # [N, 2], where drones reset
        self._builder = ObservationBuilder(cfg)
        self._pad = cfg.view_radius
        self._fixed_map: np.ndarray | None = None
        if not cfg.randomize_map:
            self._fixed_map = generator.make_obstacle_map(cfg, np.random.default_rng(cfg.map_seed))
        self._fixed_graph: GridGraph | None = None
        self._fixed_padded: np.ndarray | None = None
        if self._fixed_map is not None:
            p, (h, w) = self._pad, self._fixed_map.shape
            self._fixed_padded = np.ones((h + 2 * p, w + 2 * p), dtype=bool)
            self._fixed_padded[p : p + h, p : p + w] = self._fixed_map
        self.graphs: list[GridGraph] = []
        self._rngs: list[np.random.Generator] = []
        self.state: WorldState = self._allocate()
        self._obs = np.zeros((num_envs, cfg.num_drones, cfg.obs_dim), dtype=np.float32)
        self._needs_reset = True
        self.reset(seed)

    # ------------------------------------------------------------------ allocation

    def _allocate(self) -> WorldState:
        cfg, b, n, m = self.cfg, self.num_envs, self.cfg.num_drones, self.cfg.num_patients
        hp, wp = cfg.height + 2 * self._pad, cfg.width + 2 * self._pad
        z = np.zeros
        roster = Roster(
            spawn_step=z((b, m), np.int64),
            cell=z((b, m, 2), np.int64),
            triage=np.ones((b, m), np.int64),
            decay_a=z((b, m)),
            decay_b=z((b, m)),
            theta_serious=z((b, m)),
            theta_critical=z((b, m)),
        )
        # the three padded maps live in one array so the observation reads them in one
        # gather; the state holds its planes (views), which anyone may read or write
        self._grids = z((3, b, hp, wp), bool)
        self._grids[0] = True
        self._flat = [plane.reshape(-1) for plane in self._grids]  # views, never copies
        p = self._pad
        world = np.arange(b, dtype=np.int64)[:, None] * (hp * wp)
        self._origin = world + p * wp + p  # flat index of cell (0, 0) of each world, [B, 1]
        self._wp = wp
        self._zone_flat = self._origin + self.zones[:, 1] * wp + self.zones[:, 0]  # [B, N]
        self._move_flat = ACTION_DELTAS[:, 1] * wp + ACTION_DELTAS[:, 0]
        self._streams = np.array([crng.STREAM_SIGNAL, crng.STREAM_WIND])[None, :]
        self._drone_ids = np.arange(n)
        self._not_self = ~np.eye(n, dtype=bool)
        return WorldState(
            t=z(b, np.int64),
            key=z(b, np.uint64),
            obstacles=self._grids[0],
            wind=self._grids[1],
            signal=self._grids[2],
            wind_centres=z((b, cfg.num_wind_zones, 2), np.int64),
            signal_centres=z((b, cfg.num_signal_zones, 2), np.int64),
            pos=z((b, n, 2), np.int64),
            battery=z((b, n)),
            landed=z((b, n), bool),
            roster=roster,
            status=z((b, m), np.int8),
            timer=z((b, m), np.int64),
            weight=np.ones((b, m), np.int64),
            value=z((b, m)),
            survival=z((b, m)),
            delivered_step=np.full((b, m), -1, np.int64),
            delivered_survival=z((b, m)),
            dist_prev=z((b, n), np.int64),
            obstacle_collisions=z(b, np.int64),
            drone_collisions=z(b, np.int64),
            invalid_landings=z(b, np.int64),
        )

    # ------------------------------------------------------------------ reset

    def reset(self, seed: Seed = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start a new episode in every world; returns ``(obs float32[B, N, D], info)``."""
        b = self.num_envs
        if seed is None:
            entropy = np.random.SeedSequence().entropy
            seeds = [np.random.SeedSequence((entropy, i)) for i in range(b)]
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [np.random.SeedSequence((int(seed), i)) for i in range(b)]
        else:
            seq = list(seed)  # type: ignore[arg-type]
            if len(seq) != b or not all(isinstance(v, (int, np.integer)) for v in seq):
                raise CedaError(f"seed = {seed!r} must be an int or a list of {b} ints")
            seeds = [np.random.SeedSequence((int(v), 0)) for v in seq]
        if any(int(v) < 0 for v in np.atleast_1d(seed if seed is not None else 0)):
            raise CedaError(f"seed = {seed!r} must be non-negative")
        self._rngs = [np.random.Generator(np.random.PCG64(s)) for s in seeds]
        self.graphs = [None] * b  # type: ignore[list-item]
        self._held = np.zeros(b, dtype=bool)
        self._reset_worlds(np.arange(b))
        self._needs_reset = False
        return self._obs.copy(), {}

    def reset_worlds(self, worlds: Sequence[int], seeds: Sequence[int]) -> np.ndarray:
        """Restart only ``worlds`` with episode seeds ``seeds`` (entropy ``(seed, 0)``, as a
        single world reset with that seed); returns all observations ``float32[B, N, D]``."""
        idx = np.asarray(worlds, dtype=np.int64).reshape(-1)
        if len(idx) != len(seeds) or ((idx < 0) | (idx >= self.num_envs)).any():
            raise CedaError(
                f"worlds = {list(idx)} and seeds = {list(seeds)} must have equal lengths "
                f"and worlds must lie in 0..{self.num_envs - 1}"
            )
        for e, sd in zip(idx, seeds):
            if int(sd) < 0:
                raise CedaError(f"seed = {sd!r} must be non-negative")
            self._rngs[e] = np.random.Generator(
                np.random.PCG64(np.random.SeedSequence((int(sd), 0)))
            )
        self._reset_worlds(idx)
        self._held[idx] = False
        self._needs_reset = bool(self._held.all())
        return self._obs.copy()

    def _reset_worlds(self, envs: np.ndarray) -> None:
        cfg, s, p = self.cfg, self.state, self._pad
        h, w = cfg.height, cfg.width
        rosters = []
        for e in envs:  # each world's own generator, in a fixed order of draws
            rng = self._rngs[e]
            s.key[e] = crng.episode_key(rng)
            if self._fixed_map is not None:
                obstacles = self._fixed_map
                if self._fixed_graph is None:
                    self._fixed_graph = GridGraph.for_map(obstacles)
                self.graphs[e] = self._fixed_graph
            else:
                obstacles = generator.make_obstacle_map(cfg, rng)
                self.graphs[e] = GridGraph.for_map(obstacles)
                s.obstacles[e] = True
                s.obstacles[e, p : p + h, p : p + w] = obstacles
            rosters.append(generator.draw_roster(cfg, obstacles, rng))
        if self._fixed_map is not None:
            s.obstacles[envs] = self._fixed_padded
        for name in _ROSTER_FIELDS:
            getattr(s.roster, name)[envs] = np.stack([r[name] for r in rosters])
        s.t[envs] = 0
        s.pos[envs] = self.starts[None]
        s.battery[envs] = cfg.battery_capacity * cfg.initial_battery
        s.landed[envs] = False
        s.status[envs] = _PENDING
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
        s.dist_prev[envs] = self._target_distance(envs)
        sub = s.take(envs)
        self._obs[envs] = self._builder.build(
            sub, np.empty((len(envs), *self._obs.shape[1:]), np.float32)
        )

    # ------------------------------------------------------------------ world rules

    def _spawn(self, envs: np.ndarray | None = None) -> None:
        """Reveal roster patients whose spawn step is the world's current step (all worlds
        when ``envs`` is None)."""
        s, cfg = self.state, self.cfg
        if envs is None:
            new = (s.status == _PENDING) & (s.roster.spawn_step == s.t[:, None])
        else:
            new = np.zeros_like(s.status, dtype=bool)
            new[envs] = (s.status[envs] == _PENDING) & (
                s.roster.spawn_step[envs] == s.t[envs, None]
            )
        if not _any(new, axis=None):
            return
        s.status[new] = _ACTIVE
        s.timer[new] = cfg.t_max
        s.weight[new] = s.roster.triage[new]
        s.value[new] = np.inf
        self._update_weights(new)

    def _refresh_hazards(self, envs: np.ndarray) -> None:
        """Re-place wind and low-signal zones on the paths drones need (SPEC §1)."""
        cfg, s = self.cfg, self.state
        w = cfg.width
        nw, ns = cfg.num_wind_zones, cfg.num_signal_zones
        if nw + ns == 0 or len(envs) == 0:
            return
        zone_flat = self.zones[:, 1] * w + self.zones[:, 0]
        by_graph: dict[int, list[int]] = {}
        for e in envs:
            by_graph.setdefault(id(self.graphs[e]), []).append(int(e))
        for group in by_graph.values():
            g = np.array(group) if len(by_graph) > 1 else np.asarray(envs)
            cell = s.roster.cell[g]
            pos = s.pos[g]
            centres = generator.hazard_centres(
                self.graphs[group[0]],
                cell[..., 1] * w + cell[..., 0],
                s.status[g] == _ACTIVE,
                pos[..., 1] * w + pos[..., 0],
                ~s.landed[g],
                zone_flat,
                s.key[g],
                s.t[g],
                nw + ns,
            )
            ys, xs = np.divmod(centres, w)
            s.wind_centres[g] = np.stack([xs[:, :nw], ys[:, :nw]], -1)
            s.signal_centres[g] = np.stack([xs[:, nw:], ys[:, nw:]], -1)
        generator.paint_zones(s.wind, envs, s.wind_centres[envs], cfg.wind_radius, self._pad)
        generator.paint_zones(s.signal, envs, s.signal_centres[envs], cfg.signal_radius, self._pad)

    def _target_distance(self, envs: np.ndarray | None = None) -> np.ndarray:
        """``D_t`` of SPEC §4: Manhattan distance to the nearest active patient, else home
        (``int64[B, N]``, or the rows of ``envs``)."""
        s = self.state
        pos, cell, status = s.pos, s.roster.cell, s.status
        if envs is not None:
            pos, cell, status = pos[envs], cell[envs], status[envs]
        d = np.abs(pos[:, :, None, 0] - cell[:, None, :, 0]) + np.abs(
            pos[:, :, None, 1] - cell[:, None, :, 1]
        )  # [B, N, M]
        active = (status == _ACTIVE)[:, None, :]
        nearest = _min(np.where(active, d, _FAR), axis=2)
        home = _sum(np.abs(pos - self.zones[None]), axis=-1)
        return np.where(_any(active, axis=2), nearest, home)

    def _cell_flags(self, grid: np.ndarray, pos: np.ndarray) -> np.ndarray:
        bi = np.arange(pos.shape[0])[:, None]
        return grid[bi, pos[..., 1] + self._pad, pos[..., 0] + self._pad]

    def _check_actions(self, actions: Any) -> np.ndarray:
        a = np.asarray(actions)
        shape = (self.num_envs, self.num_drones)
        if a.shape != shape:
            raise ActionError(f"actions have shape {a.shape}, expected {shape} (worlds, drones)")
        if a.dtype.kind not in "iu":
            if np.issubdtype(a.dtype, np.floating) and np.all(np.mod(a, 1) == 0):
                a = a.astype(np.int64)
            else:
                raise ActionError(
                    f"actions must be integers in [0, {NUM_ACTIONS - 1}], got {a.dtype}"
                )
        if _min(a, axis=None) < 0 or _max(a, axis=None) >= NUM_ACTIONS:
            bad = (a < 0) | (a >= NUM_ACTIONS)
            i = tuple(int(v) for v in np.argwhere(bad)[0])
            raise ActionError(
                f"action {int(a[i])} at (world, drone) = {i} is out of range: "
                f"allowed 0..{NUM_ACTIONS - 1}"
            )
        return a.astype(np.int64, copy=False)

    def _move_failures(self, in_signal: np.ndarray, in_wind: np.ndarray) -> np.ndarray:
        """Step 2 of SPEC §2: a move command fails in a low-signal cell with ``p_fail`` and,
        independently, in a wind cell with ``p_wind`` (``bool[B, N]``).

        The draws are those of ``rng.uniform(key, t, stream, drone)``; the hash of
        ``(key, t)`` is shared by both streams and all drones, so it is computed once.
        A probability of 0 never fails, so its draws are skipped.
        """
        cfg, s = self.cfg, self.state
        use_signal = cfg.p_fail > 0 and _any(in_signal, axis=None)
        use_wind = cfg.p_wind > 0 and _any(in_wind, axis=None)
        if not (use_signal or use_wind):
            return np.zeros(in_signal.shape, dtype=bool)
        head = crng.hash_u64(s.key, s.t)[:, None]  # [B, 1]
        if use_signal and use_wind:
            u = crng.uniform(crng.hash_u64(head, self._streams)[:, :, None], self._drone_ids)
            return (in_signal & (u[:, 0] < cfg.p_fail)) | (in_wind & (u[:, 1] < cfg.p_wind))
        if use_signal:
            u = crng.uniform(crng.hash_u64(head, crng.STREAM_SIGNAL), self._drone_ids)
            return in_signal & (u < cfg.p_fail)
        u = crng.uniform(crng.hash_u64(head, crng.STREAM_WIND), self._drone_ids)
        return in_wind & (u < cfg.p_wind)

    def step(self, actions: Any, pause: np.ndarray | None = None) -> StepResult:
        """Advance every world one step (the order of SPEC §2), as seven phases: move
        (failures, blocks, drone conflicts), land, drain, deliver, patients (timers,
        expiry, weights, spawns, hazards), reward, finish (observations, held worlds,
        episode ends). The split costs nothing measurable (docs/performance.md).

        Cells are handled as flat indices into the padded maps (``self._flat``), so a
        flag lookup is one ``take`` and comparing two cells one integer comparison.

        ``pause`` (``bool[B]``): worlds that do not advance this step (their state and
        observation stay, their reward is 0), as a finished world waits for its reset;
        for learners whose worlds decide at different steps (``ceda.marl``).
        """
        if self._needs_reset:
            raise CedaError("step() called after the episode ended without autoreset: call reset()")
        a = self._check_actions(actions)
        held = self._held.copy()
        if pause is not None:
            pause = np.asarray(pause)
            if pause.shape != held.shape or pause.dtype != bool:
                raise CedaError(
                    f"pause must be bool[{self.num_envs}] (one flag per world), got "
                    f"{pause.dtype}{list(pause.shape)}"
                )
            held |= pause
        snapshot = self._snapshot(held) if _any(held) else None
        landed_before = self.state.landed.copy()
        active_before = ~landed_before
        target, blocked, drone_hit = self._move(a, active_before)
        landed_now, invalid, airborne = self._land(a, active_before, target)
        in_wind, in_signal, depleted = self._drain(target, airborne)
        delivery_value, active_p = self._deliver(target, airborne)
        deaths = self._patients(active_p)
        collisions = blocked.astype(np.int64) + drone_hit
        s = self.state
        s.obstacle_collisions += _sum(blocked, axis=1)
        s.drone_collisions += _sum(drone_hit, axis=1)
        s.invalid_landings += _sum(invalid, axis=1)
        events = (active_before, in_wind, in_signal, depleted, delivery_value, collisions)
        reward, terms, terminated, truncated = self._reward(
            events, airborne, landed_now, invalid, deaths
        )
        return self._finish(held, snapshot, landed_before, reward, terms, terminated, truncated)

    def _move(self, a: np.ndarray, active_before: np.ndarray) -> tuple[np.ndarray, ...]:
        s = self.state
        obstacles_f, wind_f, signal_f = self._flat
        b, n = a.shape
        pos = s.pos
        here = self._origin + pos[..., 1] * self._wp + pos[..., 0]
        moving = active_before & (a < _LAND)
        fail = self._move_failures(signal_f[here], wind_f[here])
        attempt = moving & ~fail
        target = here + self._move_flat[a] * attempt
        blocked = attempt & obstacles_f[target]
        target = np.where(blocked, here, target)
        if n == 2:
            t0, t1 = target[:, 0], target[:, 1]
            hit = (
                active_before[:, 0]
                & active_before[:, 1]
                & ((t0 == t1) | ((t0 == here[:, 1]) & (t1 == here[:, 0])))
            )
            drone_hit = hit[:, None] & active_before
            target = np.where(drone_hit, here, target)
        elif n > 1:
            drone_hit = np.zeros((b, n), dtype=bool)
            pair = active_before[:, :, None] & active_before[:, None, :] & self._not_self
            swap = (
                (target[:, :, None] == here[:, None, :])
                & (target[:, None, :] == here[:, :, None])
                & pair
            )
            for _ in range(n):
                same = (target[:, :, None] == target[:, None, :]) & pair
                conflict = _any(same | swap, axis=2)
                if not _any(conflict, axis=None):
                    break
                drone_hit |= conflict
                target = np.where(conflict, here, target)
                swap = swap & ~conflict[:, :, None] & ~conflict[:, None, :]
        else:
            drone_hit = np.zeros((b, n), dtype=bool)
        moved = target != here
        s.pos = pos + ACTION_DELTAS[a] * moved[..., None]
        return target, blocked, drone_hit

    def _land(self, a: np.ndarray, active_before: np.ndarray, target: np.ndarray) -> tuple:
        s = self.state
        land_cmd = active_before & (a == _LAND)
        on_zone = target == self._zone_flat
        landed_now = land_cmd & on_zone
        invalid = land_cmd & ~on_zone
        s.landed |= landed_now
        return landed_now, invalid, ~s.landed

    def _drain(self, target: np.ndarray, airborne: np.ndarray) -> tuple:
        cfg, s = self.cfg, self.state
        _, wind_f, signal_f = self._flat
        in_wind = wind_f[target]
        in_signal = signal_f[target]
        drain = np.where(in_wind, cfg.drain_wind, cfg.drain_base) * airborne
        had_charge = s.battery > 0
        s.battery = np.maximum(s.battery - drain, 0.0)
        return in_wind, in_signal, had_charge & (s.battery <= 0)

    def _deliver(self, target: np.ndarray, airborne: np.ndarray) -> tuple:
        cfg, s = self.cfg, self.state
        cell = s.roster.cell
        patient = self._origin + cell[..., 1] * self._wp + cell[..., 0]
        active_p = s.status == _ACTIVE
        on_patient = (
            (target[:, :, None] == patient[:, None, :])
            & airborne[:, :, None]
            & active_p[:, None, :]
        )
        served = _any(on_patient, axis=1)
        value = s.value if cfg.monotone_delivery else s.weight * s.timer / cfg.t_max
        delivery_value = _sum(on_patient * value[:, None, :], axis=2)
        if _any(served, axis=None):
            s.status[served] = _DELIVERED
            s.delivered_step[served] = np.broadcast_to(s.t[:, None] + 1, served.shape)[served]
            s.delivered_survival[served] = s.survival[served]
            s.timer[served] = 0
            active_p = active_p & ~served
        return delivery_value, active_p

    def _patients(self, still: np.ndarray) -> np.ndarray:
        cfg, s = self.cfg, self.state
        s.timer -= still
        expired = still & (s.timer <= 0)
        deaths = _sum(expired, axis=1)
        if _any(deaths):
            s.status[expired] = _EXPIRED
            alive = still & ~expired
        else:
            alive = still
        s.t += 1
        self._update_weights(alive)
        self._spawn()
        due = s.t % cfg.hazard_refresh == 0
        if _any(due):
            self._refresh_hazards(due.nonzero()[0])
        return deaths

    def _reward(self, events: tuple, airborne, landed_now, invalid, deaths) -> tuple:
        cfg, s = self.cfg, self.state
        active_before, in_wind, in_signal, depleted, delivery_value, collisions = events
        b, n = airborne.shape
        dist_now = self._target_distance()
        pos = s.pos
        if n == 2:
            sep = _sum(np.abs(pos[:, 0] - pos[:, 1]), axis=-1)
            near = sep < cfg.reward.close_radius
            close = near[:, None] & airborne[:, ::-1]
        elif n > 1:
            sep = np.abs(pos[:, :, None, :] - pos[:, None, :, :]).sum(-1)
            others = airborne[:, None, :] & self._not_self
            close = ((sep < cfg.reward.close_radius) & others).any(axis=2)
        else:
            close = np.zeros((b, n), dtype=bool)
        terminated = _all(s.landed, axis=1) | _any(s.battery <= 0, axis=1)
        truncated = (s.t >= cfg.horizon) & ~terminated
        if _any(terminated):
            left = _sum(s.status <= _ACTIVE, axis=1)
            abandoned = np.where(terminated, left, 0)
        else:
            abandoned = np.zeros(b, dtype=np.int64)
        ev = StepEvents(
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
            deaths=deaths,
            abandoned=abandoned,
        )
        reward, terms = compute_reward(cfg.reward, ev, n)
        s.dist_prev = dist_now
        return reward, terms, terminated, truncated

    def _finish(self, held, snapshot, landed_before, reward, terms, terminated, truncated):
        cfg, s = self.cfg, self.state
        b = reward.shape[0]
        frozen = _any(landed_before, axis=None)
        if frozen:
            prev = self._obs[landed_before]
        self._builder.build(s, self._obs, self._grids)
        if frozen:
            self._obs[landed_before] = prev
        if snapshot is not None:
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
        if _any(done):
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

    def _snapshot(self, worlds: np.ndarray) -> dict[str, np.ndarray]:
        s = self.state
        snap = {f: getattr(s, f)[worlds].copy() for f in _STATE_FIELDS}
        snap.update({f"roster.{f}": getattr(s.roster, f)[worlds].copy() for f in _ROSTER_FIELDS})
        snap["obs"] = self._obs[worlds].copy()
        return snap

    def _restore(self, worlds: np.ndarray, snap: dict[str, np.ndarray]) -> None:
        s = self.state
        for f in _STATE_FIELDS:
            getattr(s, f)[worlds] = snap[f]
        for f in _ROSTER_FIELDS:
            getattr(s.roster, f)[worlds] = snap[f"roster.{f}"]
        self._obs[worlds] = snap["obs"]

    def _update_weights(self, alive: np.ndarray) -> None:
        """Survival ``S = 1/(1+exp(a·t_elapsed − b))``; weights only escalate (SPEC §1)."""
        s = self.state
        r = s.roster
        elapsed = (s.t[:, None] - r.spawn_step)[alive].astype(np.float64)
        surv = s.survival.copy()
        # np.exp's SIMD kernels round differently on AVX-512: ceda.numerics is CPU-exact
        surv[alive] = logistic(r.decay_a[alive] * elapsed - r.decay_b[alive])
        level = np.where(surv < r.theta_critical, 3, np.where(surv < r.theta_serious, 2, 1))
        s.survival = surv
        s.weight = np.where(alive, np.maximum(s.weight, level), s.weight)
        current = s.weight * s.timer / self.cfg.t_max
        s.value = np.where(alive, np.minimum(s.value, current), s.value)

    # ------------------------------------------------------------------ helpers

    @property
    def observations(self) -> np.ndarray:
        """The current observations ``float32[B, N, D]`` (a copy)."""
        return self._obs.copy()

    def render(self, mode: str = "rgb_array", env_index: int = 0) -> Any:
        from ceda.env import viewer

        if mode == "rgb_array":
            return viewer.render_rgb(self, env_index)
        if mode == "ansi":
            return viewer.render_ansi(self, env_index)
        raise CedaError(f"render mode {mode!r} is not supported: choose 'rgb_array' or 'ansi'")

    @staticmethod
    def reward_term_names() -> tuple[str, ...]:
        return REWARD_TERMS
