"""Where the batched path follower's time goes (issue 16, part 4).

Runs one controller on ``--worlds`` baseline worlds for ``--steps`` steps (the workload of
``ceda bench --section follower``) and reports process CPU microseconds per world-step of
the follower in total and in its parts, timed by wrapping the ``BatchedFollower`` methods
(no profiler overhead on the rest; the parts nest: ``values`` includes ``_compute``, which
includes ``_search``, the shortest-path searches); ``--impl per-world`` times the frozen
per-world follower instead. A first, untimed run warms the process-wide caches.

    OMP_NUM_THREADS=1 python benchmarks/follower_profile.py --kind targets --worlds 64
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from ceda.agents.actions import DecisionClock
from ceda.bench import _follower
from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.policies import follower

PARTS = ("sync", "must_return", "drive", "_give_way", "separate", "values", "_compute")
PARTS += ("_search", "_new_epoch")
SPENT: Counter[str] = Counter()


def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            SPENT[name] += time.process_time() - t0

    return wrapper


def run(kind: str, impl: str, b: int, steps: int, cfg: EnvConfig) -> float:
    """CPU seconds inside the controller over ``steps`` batched steps."""
    env = VecDroneDeliveryEnv(b, cfg, seed=list(range(b)), autoreset=False)
    ctl = _follower(kind, impl, env)
    ctl.reset(env)
    clock, rng = DecisionClock(25), np.random.default_rng(0)
    obs, nxt, spent = env.observations, b, 0.0
    for _ in range(steps):
        if kind == "targets":  # the choices are drawn outside the timed part
            legal = ctl.legal(obs)
            choice = clock.hold(
                clock.due(legal), np.where(legal, rng.random(legal.shape), -1.0).argmax(-1)
            )
            t0 = time.process_time()
            moves = ctl.to_moves(choice, env)
        else:
            t0 = time.process_time()
            moves = ctl.act(obs, env)
        spent += time.process_time() - t0
        res = env.step(moves)
        obs = res.obs
        done = np.flatnonzero(res.info["episode_done"])
        if len(done):
            obs = env.reset_worlds(done, list(range(nxt, nxt + len(done))))
            nxt += len(done)
            ctl.reset(env, done)
            clock.reset(done)
    return spent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kind", default="targets", choices=("targets", "smart_edf", "smart_nnpw"))
    ap.add_argument("--impl", default="batched", choices=("batched", "per-world"))
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--steps", type=int, default=150)
    args = ap.parse_args()
    cfg = EnvConfig()
    run(args.kind, args.impl, 4, 10, cfg)  # warm the caches (and numba's kernel)
    for name in PARTS:
        setattr(
            follower.BatchedFollower, name, timed(name, getattr(follower.BatchedFollower, name))
        )
    SPENT.clear()
    total = run(args.kind, args.impl, args.worlds, args.steps, cfg)
    per = 1e6 / (args.worlds * args.steps)
    numba = follower._compiled_dial() is not None
    print(f"{args.kind} {args.impl} B={args.worlds}, {args.steps} steps, numba={numba}")
    print(f"  {'follower':<12}{total * per:8.1f} µs/world-step (CPU)")
    for name, t in SPENT.most_common():
        print(f"  {name:<12}{t * per:8.1f}")


if __name__ == "__main__":
    main()
