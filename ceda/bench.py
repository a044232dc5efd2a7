"""Environment throughput benchmark (``ceda bench`` / ``benchmarks/bench_env.py``).

Reports environment steps per second (one step of one world = one env-step) as the
median and spread over repeats, for the batched core at several batch sizes and for the
PettingZoo loop at B = 1, measured in the same run so their ratio is fair.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import EnvConfig, write_text_atomic


def _machine() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
    }


def bench_core(num_envs: int, steps: int, repeats: int, cfg: EnvConfig) -> list[float]:
    from ceda.env.core import VecDroneDeliveryEnv

    env = VecDroneDeliveryEnv(num_envs, cfg, seed=0)
    rng = np.random.default_rng(0)
    # random moves; LAND is rare so episodes run long like a learning policy's
    actions = rng.choice(5, size=(steps, num_envs, cfg.num_drones), p=[0.245] * 4 + [0.02])
    for k in range(min(20, steps)):
        env.step(actions[k])
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(steps):
            env.step(actions[k])
        rates.append(num_envs * steps / (time.perf_counter() - t0))
    return rates


def bench_pettingzoo(steps: int, repeats: int, cfg: EnvConfig) -> list[float]:
    from ceda.env.pettingzoo_env import DroneDeliveryEnv

    env = DroneDeliveryEnv(cfg)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.choice(5, size=(steps, cfg.num_drones), p=[0.245] * 4 + [0.02])
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(steps):
            if not env.agents:
                env.reset(seed=k)
            env.step({a: int(acts[k, i]) for i, a in enumerate(env.possible_agents)})
        rates.append(steps / (time.perf_counter() - t0))
    return rates


def _row(name: str, rates: list[float]) -> dict[str, Any]:
    return {
        "name": name,
        "median": statistics.median(rates),
        "min": min(rates),
        "max": max(rates),
        "repeats": len(rates),
    }


def run_env_benchmark(quick: bool = False, json_path: Path | None = None) -> dict[str, Any]:
    cfg = EnvConfig()
    repeats = 3 if quick else 5
    sizes = (1, 16, 256) if quick else (1, 16, 64, 256, 1024)
    rows = [_row("pettingzoo_loop B=1", bench_pettingzoo(300 if quick else 1000, repeats, cfg))]
    for b in sizes:
        steps = max(20, (2000 if quick else 8000) // b) if b < 256 else (20 if quick else 60)
        rows.append(_row(f"core B={b}", bench_core(b, steps, repeats, cfg)))
    pz = rows[0]["median"]
    for r in rows:
        r["speedup_vs_pettingzoo"] = r["median"] / pz
    result = {"machine": _machine(), "unit": "env-steps/s", "quick": quick, "rows": rows}
    print(f"{'benchmark':<24}{'median':>12}{'min':>12}{'max':>12}{'x PZ':>8}")
    for r in rows:
        print(
            f"{r['name']:<24}{r['median']:>12.0f}{r['min']:>12.0f}{r['max']:>12.0f}"
            f"{r['speedup_vs_pettingzoo']:>8.1f}"
        )
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(result, indent=2))
    return result
