"""Per-step move digests of the path follower, to compare two trees (issue 16, part 4).

For 7 worlds (baseline at B = 16 and B = 1, a 12 × 12 world, N = 1, N = 4 with
p_fail = 0.8, low batteries, N = 3 with M = 8 on 20 × 20), 4 controllers (``smart_edf``,
``smart_nnpw``, the target executor with held random legal choices, and with raw random
choices) and 2 seeds, it steps the worlds with the controller's moves (260 steps, 400 at
B = 1; finished worlds restart with the next seeds) and hashes every step's moves.
Recorded before the batched follower (``docs/results/follower_digests_before.json``);
any later tree must reproduce every hash while the world's rules stay the same:

    python benchmarks/follower_digests.py --compare docs/results/follower_digests_before.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from ceda.agents.actions import DecisionClock, make_action_space
from ceda.config import EnvConfig
from ceda.env.core import VecDroneDeliveryEnv
from ceda.policies import make_policy

SMALL = dict(
    width=12, height=12, num_obstacles=14, landing_zones=((0, 0), (11, 11)),
    num_patients=4, n_init=2, spawn_interval=15, horizon=120,
)  # fmt: skip
CORNERS = ((0, 0), (11, 11), (0, 11), (11, 0))


def configs() -> dict[str, tuple[EnvConfig, int]]:
    return {
        "baseline": (EnvConfig(horizon=160), 16),
        "baseline_b1": (EnvConfig(horizon=160), 1),
        "small": (EnvConfig(**SMALL), 16),
        "n1": (EnvConfig(**{**SMALL, "num_drones": 1, "landing_zones": ((0, 0),)}), 8),
        "n4_pfail": (
            EnvConfig(
                **{
                    **SMALL,
                    "num_drones": 4,
                    "landing_zones": CORNERS,
                    "p_fail": 0.8,
                    "p_wind": 0.5,
                    "num_signal_zones": 3,
                    "signal_radius": 3,
                }
            ),
            16,
        ),
        "lowbat": (EnvConfig(**{**SMALL, "initial_battery": 0.06, "horizon": 200}), 16),
        "n3_m8": (
            EnvConfig(
                width=20,
                height=20,
                num_obstacles=40,
                num_drones=3,
                landing_zones=((0, 0), (19, 19), (0, 19)),
                num_patients=8,
                n_init=4,
                spawn_interval=10,
                horizon=150,
            ),
            16,
        ),
    }


def digest(cfg: EnvConfig, b: int, seed: int, kind: str, steps: int) -> str:
    env = VecDroneDeliveryEnv(b, cfg, seed=[seed + i for i in range(b)], autoreset=False)
    rng = np.random.default_rng(seed + 12345)
    clock = DecisionClock(7)
    smart = kind.startswith("smart_")
    ctl = make_policy(kind) if smart else make_action_space("targets", cfg)
    ctl.reset(env)
    h = hashlib.sha256()
    obs, nxt = env.observations, seed + b
    for _ in range(steps):
        if smart:
            moves = ctl.act(obs, env)
        else:
            legal = ctl.legal(obs)
            if kind == "targets_raw":
                choice = rng.integers(0, ctl.n, legal.shape[:2])
            else:
                fresh = np.where(legal, rng.random(legal.shape), -1.0).argmax(-1)
                choice = clock.hold(clock.due(legal), fresh)
            moves = ctl.to_moves(choice, env)
        h.update(moves.astype(np.int64).tobytes())
        res = env.step(moves)
        obs = res.obs
        done = np.flatnonzero(res.info["episode_done"])
        if len(done):
            obs = env.reset_worlds(done, list(range(nxt, nxt + len(done))))
            nxt += len(done)
            ctl.reset(env, done)
            clock.reset(done)
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, help="write this tree's digests here")
    ap.add_argument("--compare", type=Path, help="check this tree against recorded digests")
    args = ap.parse_args()
    got = {}
    for name, (cfg, b) in configs().items():
        for kind in ("smart_edf", "smart_nnpw", "targets", "targets_raw"):
            for seed in (0, 7):
                got[f"{name}/{kind}/{seed}"] = digest(cfg, b, seed, kind, 260 if b > 1 else 400)
    if args.out:
        from ceda.config import write_text_atomic

        write_text_atomic(args.out, json.dumps(got, indent=1))
    if args.compare:
        want = json.loads(args.compare.read_text())
        bad = sorted(k for k in want if got.get(k) != want[k])
        print(f"{len(want) - len(bad)} of {len(want)} runs move as recorded")
        if bad:
            print("differ:", ", ".join(bad))
            sys.exit(1)


if __name__ == "__main__":
    main()
