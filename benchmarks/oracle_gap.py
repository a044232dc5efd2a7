"""How far the oracle is from the best possible, on small instances (issue 15).

1. **Episodes** (the oracle's optimality gap). Deterministic small worlds (no hazard zone,
   so no move fails; no decay, so weights stay their triage) with the roster known: the
   best η any policy can reach is an exact enumeration over every drone's ordered set of
   patients (:func:`ceda.policies.exact.episode_optimum`, drone-drone collisions ignored,
   so it is an upper bound). The oracle plays the same episode; the gap is the optimum's η
   minus the oracle's. A scripted follower flying the optimal plan checks that the
   enumeration's timing is the world's (it must reach the optimum).
2. **Plans** (the solver's gap). Small worlds with the default hazards, at their first
   step: the oracle's routing problem (whole roster, expected steps and energy, battery
   rule) solved by PyVRP with the oracle's budget, by OR-Tools and by enumeration; the gap
   is the enumeration's served weight minus each solver's.

    .venv/bin/python benchmarks/oracle_gap.py --seeds 100 --json docs/results/oracle_gap.json

Instances: 20 x 20 maps with 30 obstacles, M patients (2 at t = 0, one every 10 steps),
timers of 12 steps, horizon 150; N = 1 with M = 4, 5, 6 and N = 2 with M = 5, 6; seeds
0..S-1 per (N, M). Nothing here is tuned.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from ceda import EnvConfig, VecDroneDeliveryEnv
from ceda.experiments.stats import mean_ci
from ceda.planning.hgs import solve_hgs
from ceda.planning.routing import solve
from ceda.policies import make_policy
from ceda.policies.exact import PlanFollower, episode_optimum, solve_exact
from ceda.policies.schedulers import FieldCache

SIZES = ((1, 4), (1, 5), (1, 6), (2, 5), (2, 6))


def world(n: int, m: int, deterministic: bool) -> EnvConfig:
    extra = {"num_wind_zones": 0, "num_signal_zones": 0, "decay_rate_scale": 0.0}
    return EnvConfig(
        width=20,
        height=20,
        num_obstacles=30,
        num_drones=n,
        num_patients=m,
        n_init=2,
        spawn_interval=10,
        t_max=12,
        horizon=150,
        **(extra if deterministic else {}),
    )


def play(policy, cfg: EnvConfig, seed: int) -> dict:
    env = VecDroneDeliveryEnv(1, cfg, seed=[seed], autoreset=False)
    policy.reset(env)
    obs = env.observations
    while True:
        res = env.step(policy.act(obs, env))
        obs = res.obs
        if res.info["episode_done"][0]:
            return res.info["metrics"][0]


def episode_gaps(seeds: int) -> dict:
    out = {}
    for n, m in SIZES:
        cfg = world(n, m, deterministic=True)
        rows = []
        for seed in range(seeds):
            env = VecDroneDeliveryEnv(1, cfg, seed=[seed], autoreset=False)
            eta_star, plan = episode_optimum(env)
            follow = play(PlanFollower({0: plan.routes}), cfg, seed)["eta"]
            oracle = play(make_policy("oracle"), cfg, seed)["eta"]
            rows.append((eta_star, follow, oracle))
        a = np.array(rows)
        gap = a[:, 0] - a[:, 2]
        out[f"N{n}_M{m}"] = {
            "instances": seeds,
            "optimum_eta": float(a[:, 0].mean()),
            "follower_eta": float(a[:, 1].mean()),
            "follower_reaches_optimum": int(np.sum(np.isclose(a[:, 1], a[:, 0]))),
            "oracle_eta": float(a[:, 2].mean()),
            "gap": mean_ci(list(gap)),
            "gap_max": float(gap.max()),
            "oracle_optimal": int(np.sum(np.isclose(gap, 0.0))),
            "oracle_above_optimum": int(np.sum(gap < -1e-9)),
        }
        print(f"episodes N={n} M={m}: {json.dumps(out[f'N{n}_M{m}'])}", flush=True)
    return out


def plan_gaps(seeds: int) -> dict:
    out = {}
    for n, m in SIZES:
        cfg = world(n, m, deterministic=False)
        rows, times = [], []
        for seed in range(seeds):
            env = VecDroneDeliveryEnv(1, cfg, seed=[seed], autoreset=False)
            oracle = make_policy("oracle")
            oracle.reset(env)
            steps_f, energy_f = FieldCache().get(env, 0)
            w = cfg.width
            here = env.state.pos[0, :, 1] * w + env.state.pos[0, :, 0]
            zones = env.zones[:, 1] * w + env.zones[:, 0]
            vehicles = np.arange(n)
            patients = oracle._candidates(env, 0)
            problem = oracle._problem(env, 0, steps_f, energy_f, here, zones, vehicles, patients)
            best = solve_exact(problem).weight
            t0 = time.perf_counter()
            hgs = solve_hgs(problem, oracle.hgs)
            t1 = time.perf_counter()
            ort = solve(problem, oracle.settings)
            times.append((t1 - t0, time.perf_counter() - t1))
            weight = [sum(problem.penalty[j] for r in res.routes for j in r) for res in (hgs, ort)]
            rows.append((best, *weight))
        a = np.array(rows)
        t = np.array(times) * 1000.0
        out[f"N{n}_M{m}"] = {
            "instances": seeds,
            "exact_weight": float(a[:, 0].mean()),
            "pyvrp_gap": mean_ci(list(a[:, 0] - a[:, 1])),
            "pyvrp_optimal": int(np.sum(np.isclose(a[:, 0], a[:, 1]))),
            "ortools_gap": mean_ci(list(a[:, 0] - a[:, 2])),
            "ortools_optimal": int(np.sum(np.isclose(a[:, 0], a[:, 2]))),
            "pyvrp_ms_mean": float(t[:, 0].mean()),
            "ortools_ms_mean": float(t[:, 1].mean()),
        }
        print(f"plans N={n} M={m}: {json.dumps(out[f'N{n}_M{m}'])}", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    doc = {
        "command": f"benchmarks/oracle_gap.py --seeds {args.seeds}",
        "seeds": [0, args.seeds - 1],
        "machine": f"{platform.processor() or platform.machine()}, {platform.python_version()}",
        "episodes": episode_gaps(args.seeds),
        "plans": plan_gaps(args.seeds),
    }
    doc["wall_s"] = time.perf_counter() - t0
    if args.json is not None:
        from ceda.config import write_text_atomic

        write_text_atomic(args.json, json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
