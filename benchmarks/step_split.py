"""What would splitting the core's ``step`` into named phases cost? (issue 17)

Run: ``python benchmarks/step_split.py [--sizes 1,16,256,1024] [--rounds 16]``.

``SplitEnv`` below is ``VecDroneDeliveryEnv`` with ``step`` cut into seven phase methods
(move, land, drain, deliver, patients, reward, finish). The arithmetic is the same code in
the same order; the only change is the method calls and the tuples between them. The
script first checks that both give the same observations, rewards, reward terms, flags and
metrics bit for bit on the benchmark workload (it stops if they do not, e.g. after
``core.py`` changed: the copy is taken from ``step`` as of commit 5a868c7). Then it times
the two in one process, taking turns A B, B A, … on the workload of
``benchmarks/bench_env.py`` (baseline world, seed 0, random moves with ``LAND`` at 2 %, 20
warm-up steps), and prints env-steps/s, median [min, max] over the rounds, and split/one
three ways: the ratio of the medians, the median [quartiles] of the per-round ratios (both
timed back to back, so a busy machine's drift cancels), and the ratio of the best rounds.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from ceda.config import EnvConfig
from ceda.env import core
from ceda.env.core import StepResult, VecDroneDeliveryEnv
from ceda.env.metrics import episode_record
from ceda.env.reward import StepEvents, compute_reward
from ceda.env.types import ACTION_DELTAS
from ceda.errors import CedaError

_any, _all, _sum = core._any, core._all, core._sum
_LAND, _ACTIVE, _DELIVERED, _EXPIRED = core._LAND, core._ACTIVE, core._DELIVERED, core._EXPIRED


class SplitEnv(VecDroneDeliveryEnv):
    """The same world with ``step`` as a sequence of named phases."""

    def step(self, actions: Any) -> StepResult:
        if self._needs_reset:
            raise CedaError("step() called after the episode ended without autoreset: call reset()")
        a = self._check_actions(actions)
        held = self._held.copy()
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


def actions_for(b: int, steps: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.choice(5, size=(steps, b, n), p=[0.245] * 4 + [0.02])


def same_bits(x: Any, y: Any) -> bool:
    if isinstance(x, np.ndarray):
        return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    if isinstance(x, dict):
        return x.keys() == y.keys() and all(same_bits(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)):
        return len(x) == len(y) and all(same_bits(u, v) for u, v in zip(x, y))
    if isinstance(x, (float, np.floating)):  # NaN metrics compare by their bits too
        return type(x) is type(y) and np.asarray(x).tobytes() == np.asarray(y).tobytes()
    return type(x) is type(y) and x == y


def check_identical(b: int, steps: int) -> int:
    """Both envs, same seed and actions: every output and the whole state, bit for bit.
    Returns how many episodes ended (and were autoreset) on the way."""
    cfg = EnvConfig()
    one, two = VecDroneDeliveryEnv(b, cfg, seed=0), SplitEnv(b, cfg, seed=0)
    ended = 0
    for k, a in enumerate(actions_for(b, steps, cfg.num_drones)):
        r1, r2 = one.step(a), two.step(a)
        ended += int(r1.info["episode_done"].sum())
        same = all(same_bits(u, v) for u, v in zip(r1, r2))
        state = all(
            same_bits(getattr(one.state, f), getattr(two.state, f)) for f in core._STATE_FIELDS
        )
        if not (same and state):
            raise SystemExit(f"B={b}: the split step differs at step {k}; update SplitEnv")
    return ended


def time_pair(b: int, rounds: int) -> dict[str, list[float]]:
    cfg = EnvConfig()
    steps = max(20, 4000 // b) if b < 256 else 60
    acts = actions_for(b, 20 + steps * rounds, cfg.num_drones)
    envs = {"one": VecDroneDeliveryEnv(b, cfg, seed=0), "split": SplitEnv(b, cfg, seed=0)}
    for e in envs.values():
        for k in range(20):
            e.step(acts[k])
    rates: dict[str, list[float]] = {"one": [], "split": []}
    for r in range(rounds):
        for name in ("one", "split") if r % 2 == 0 else ("split", "one"):  # A B, B A, …
            e = envs[name]
            t0 = time.perf_counter()
            for k in range(20 + r * steps, 20 + (r + 1) * steps):
                e.step(acts[k])
            rates[name].append(b * steps / (time.perf_counter() - t0))
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,16,256,1024")
    parser.add_argument("--rounds", type=int, default=16)
    args = parser.parse_args()
    sizes = [int(v) for v in args.sizes.split(",")]
    ended = sum(check_identical(b, steps) for b, steps in ((1, 2000), (7, 1000), (64, 300)))
    print(f"split step = one-body step, bit for bit (B = 1, 7, 64; {ended} episodes ended)")
    print(f"env-steps/s, median [min, max] over {args.rounds} interleaved rounds")
    for b in sizes:
        rates = time_pair(b, args.rounds)
        med = {k: statistics.median(v) for k, v in rates.items()}
        # each round times both back to back: its ratio cancels the machine's slow drift
        paired = sorted(x / y for x, y in zip(rates["split"], rates["one"]))
        q1, q3 = paired[len(paired) // 4], paired[(3 * len(paired)) // 4]
        print(
            f"core B={b:<5} one body: {med['one']:>9.0f} [{min(rates['one']):.0f}, "
            f"{max(rates['one']):.0f}]   split: {med['split']:>9.0f} "
            f"[{min(rates['split']):.0f}, {max(rates['split']):.0f}]   split/one: medians "
            f"{med['split'] / med['one']:.3f}, paired {statistics.median(paired):.3f} "
            f"[{q1:.3f}, {q3:.3f}], best {max(rates['split']) / max(rates['one']):.3f}"
        )


if __name__ == "__main__":
    main()
