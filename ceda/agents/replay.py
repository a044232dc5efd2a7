"""Joint replay buffer and the n-step folding of transitions that feeds it.

One entry holds every drone of one world at one step (SPEC §6): observations
``float32[N, D]`` (the joint inputs are built at sampling time, so each observation is
stored once, not N times), actions and rewards ``[N]``, the next observations, each drone's
``done`` (landed, or the episode terminated: no bootstrap for it), each drone's ``active``
flag (airborne when the step began: a landed drone's term leaves the loss), the
``discount`` ``γ^k`` of the bootstrap (k = n-step length) and ``terminal``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ceda.errors import CedaError

FIELDS = ("obs", "action", "reward", "next_obs", "done", "active", "discount", "terminal")


@dataclass
class Batch:
    obs: np.ndarray  # float32[b, N, D]
    action: np.ndarray  # int64[b, N]
    reward: np.ndarray  # float32[b, N]  (n-step discounted sum)
    next_obs: np.ndarray  # float32[b, N, D]
    done: np.ndarray  # bool[b, N]
    active: np.ndarray  # bool[b, N]
    discount: np.ndarray  # float32[b]  γ^k
    terminal: np.ndarray  # bool[b]


class JointReplayBuffer:
    """Preallocated ring buffer of joint transitions with uniform sampling."""

    def __init__(self, capacity: int, num_drones: int, obs_dim: int) -> None:
        if capacity < 1:
            raise CedaError(f"replay capacity = {capacity} must be >= 1")
        c, n, d = capacity, num_drones, obs_dim
        self.capacity, self.num_drones, self.obs_dim = c, n, d
        self.obs = np.zeros((c, n, d), np.float32)
        self.next_obs = np.zeros((c, n, d), np.float32)
        self.action = np.zeros((c, n), np.int64)
        self.reward = np.zeros((c, n), np.float32)
        self.done = np.zeros((c, n), bool)
        self.active = np.zeros((c, n), bool)
        self.discount = np.zeros(c, np.float32)
        self.terminal = np.zeros(c, bool)
        self.pos = 0  # next slot to write
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, **fields: np.ndarray) -> None:
        """Add ``k`` transitions (every field has a leading axis of length ``k``)."""
        k = len(fields["obs"])
        if k == 0:
            return
        if k > self.capacity:  # only the newest ``capacity`` survive anyway
            fields = {name: v[-self.capacity :] for name, v in fields.items()}
            k = self.capacity
        idx = (self.pos + np.arange(k)) % self.capacity
        for name in FIELDS:
            getattr(self, name)[idx] = fields[name]
        self.pos = int((self.pos + k) % self.capacity)
        self.size = min(self.size + k, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        if self.size == 0:
            raise CedaError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch_size)
        return Batch(**{name: getattr(self, name)[idx] for name in FIELDS})

    # ---------------------------------------------------------------- persistence

    def save(self, path: str | Path) -> None:
        """Write the filled part atomically (``.npz``), in insertion order."""
        from ceda.config import write_bytes_atomic

        order = (
            np.arange(self.size)
            if self.size < self.capacity
            else ((self.pos + np.arange(self.capacity)) % self.capacity)
        )
        import io

        buf = io.BytesIO()
        np.savez(buf, **{name: getattr(self, name)[order] for name in FIELDS})
        write_bytes_atomic(path, buf.getvalue())

    def load(self, path: str | Path) -> None:
        try:
            with np.load(path, allow_pickle=False) as data:
                fields = {name: data[name] for name in FIELDS}
        except (OSError, ValueError, KeyError) as exc:
            raise CedaError(f"replay file {str(path)!r} is unreadable: {exc}") from None
        shape = fields["obs"].shape[1:]
        if shape != (self.num_drones, self.obs_dim):
            raise CedaError(
                f"replay file {str(path)!r} holds observations of shape {shape}, "
                f"expected {(self.num_drones, self.obs_dim)}"
            )
        self.pos = self.size = 0
        self.add(**fields)


class NStepFolder:
    """Folds the last ``n`` steps of each of B worlds into n-step transitions.

    Per drone the return is ``Σ_k γ^k r_{t+k}`` up to the step where the drone is done (its
    later rewards are not its own decisions'); the bootstrap is the observation ``k`` steps
    on with discount ``γ^k``. A finished episode flushes its shorter tails. ``n = 1`` gives
    the paper's one-step transitions unchanged.
    """

    def __init__(self, n: int, gamma: float, num_envs: int, num_drones: int, obs_dim: int):
        self.n, self.gamma = n, gamma
        b, m, d = num_envs, num_drones, obs_dim
        self.obs = np.zeros((n, b, m, d), np.float32)
        self.action = np.zeros((n, b, m), np.int64)
        self.reward = np.zeros((n, b, m), np.float32)
        self.next_obs = np.zeros((n, b, m, d), np.float32)
        self.done = np.zeros((n, b, m), bool)
        self.active = np.zeros((n, b, m), bool)
        self.terminal = np.zeros((n, b), bool)
        self.count = np.zeros(b, np.int64)  # steps held per world (<= n)
        self.head = 0  # ring slot written next (shared: every world steps together)

    def push(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        done: np.ndarray,
        active: np.ndarray,
        terminal: np.ndarray,
        episode_end: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """Add one step of all worlds; return the transitions ready for the buffer."""
        h = self.head
        self.obs[h], self.action[h], self.reward[h] = obs, action, reward
        self.next_obs[h], self.done[h], self.active[h], self.terminal[h] = (
            next_obs,
            done,
            active,
            terminal,
        )
        self.head = (h + 1) % self.n
        self.count = np.minimum(self.count + 1, self.n)
        out: list[dict[str, np.ndarray]] = []
        full = np.flatnonzero((self.count == self.n) & ~episode_end)
        if full.size:
            out.append(self._fold(full, self.n))
        for w in np.flatnonzero(episode_end):
            for k in range(int(self.count[w]), 0, -1):  # flush every tail, oldest first
                out.append(self._fold(np.array([w]), k))
            self.count[w] = 0
        if not out:
            return {}
        return {key: np.concatenate([o[key] for o in out]) for key in out[0]}

    def _fold(self, worlds: np.ndarray, k: int) -> dict[str, np.ndarray]:
        """Transitions of ``worlds`` starting ``k`` steps before the newest one."""
        last = (self.head - 1) % self.n
        slots = [(last - k + 1 + j) % self.n for j in range(k)]
        first = slots[0]
        ret = np.zeros((worlds.size, self.reward.shape[2]), np.float32)
        alive = np.ones_like(ret, dtype=bool)
        done = np.zeros_like(alive)
        for j, s in enumerate(slots):
            ret += np.where(alive, (self.gamma**j) * self.reward[s, worlds], 0.0)
            done |= self.done[s, worlds]
            alive &= ~self.done[s, worlds]
        term = self.terminal[slots[-1], worlds]
        return {
            "obs": self.obs[first, worlds],
            "action": self.action[first, worlds],
            "reward": ret,
            "next_obs": self.next_obs[slots[-1], worlds],
            "done": done,
            "active": self.active[first, worlds],
            "discount": np.full(worlds.size, self.gamma**k, np.float32),
            "terminal": term,
        }


class DecisionFolder:
    """Folds the steps between two decisions of each world into one transition (SMDP).

    ``push`` takes every world-step with ``decided`` (``bool[B]``: the world chose new
    actions at this step's observation). A world's pending transition is closed when it
    decides again (bootstrapping from that observation) or its episode ends. Per drone the
    return is ``Σ_k γ^k r_{t+k}`` up to the step where the drone is done, the discount of
    the bootstrap ``γ^k`` for ``k`` steps held. Deciding every step gives one-step
    transitions (as :class:`NStepFolder` with ``n = 1``).
    """

    def __init__(self, gamma: float, num_envs: int, num_drones: int, obs_dim: int):
        b, m, d = num_envs, num_drones, obs_dim
        self.gamma = gamma
        self.obs = np.zeros((b, m, d), np.float32)
        self.action = np.zeros((b, m), np.int64)
        self.ret = np.zeros((b, m), np.float64)
        self.done = np.zeros((b, m), bool)
        self.active = np.zeros((b, m), bool)
        self.k = np.zeros(b, np.int64)  # steps folded so far
        self.pending = np.zeros(b, bool)

    def push(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        done: np.ndarray,
        active: np.ndarray,
        terminal: np.ndarray,
        episode_end: np.ndarray,
        decided: np.ndarray,
    ) -> dict[str, np.ndarray]:
        out: list[dict[str, np.ndarray]] = []
        close = np.flatnonzero(decided & self.pending)
        if close.size:  # the previous decision ends where the new one is made
            out.append(self._emit(close, obs[close], np.zeros(close.size, bool)))
        new = np.flatnonzero(decided | ~self.pending)
        self.obs[new], self.action[new], self.active[new] = obs[new], action[new], active[new]
        self.ret[new], self.done[new], self.k[new] = 0.0, False, 0
        self.pending[new] = True
        alive = ~self.done
        self.ret += np.where(alive, (self.gamma**self.k)[:, None] * reward, 0.0)
        self.done |= done
        self.k += 1
        end = np.flatnonzero(episode_end)
        if end.size:
            out.append(self._emit(end, next_obs[end], terminal[end]))
            self.pending[end] = False
        if not out:
            return {}
        return {key: np.concatenate([o[key] for o in out]) for key in out[0]}

    def _emit(self, w: np.ndarray, next_obs: np.ndarray, terminal: np.ndarray) -> dict:
        return {
            "obs": self.obs[w].copy(),
            "action": self.action[w].copy(),
            "reward": self.ret[w].astype(np.float32),
            "next_obs": np.asarray(next_obs, np.float32),
            "done": self.done[w].copy(),  # the terminal flag stops every bootstrap
            "active": self.active[w].copy(),
            "discount": (self.gamma ** self.k[w]).astype(np.float32),
            "terminal": np.asarray(terminal, bool),
        }
