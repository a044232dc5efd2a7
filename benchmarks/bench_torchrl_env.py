"""World steps per second through TorchRL: the native ``CedaTorchEnv`` (both action spaces)
against the batched core driven directly and TorchRL's own PettingZoo wrapper.

Run: ``python benchmarks/bench_torchrl_env.py [--scenario golden_hour] [--json out.json]``
(needs the ``[marl]`` extra). Uniformly random legal actions, seeded; every figure is world
steps (one drone-world advancing one step) per second of wall time, the median of
``--repeats`` timed rollouts after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from ceda.agents.worlds import scenario_config
from ceda.config import write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.marl.benchmarl_task import REWARDS
from ceda.marl.torchrl_env import CedaTorchEnv, random_legal


def native(cfg, space: str, b: int, steps: int) -> float:
    env = CedaTorchEnv(cfg, num_envs=b, action_space=space, seed=0)
    policy = random_legal(0)
    env.rollout(10, policy=policy, break_when_any_done=False)
    t = time.perf_counter()
    td = env.rollout(steps, policy=policy, break_when_any_done=False)
    return float(td.get(("next", "world_steps")).sum()) / (time.perf_counter() - t)


def core(cfg, b: int, steps: int) -> float:
    env = VecDroneDeliveryEnv(b, cfg, seed=0)
    rng = np.random.default_rng(0)
    acts = rng.integers(0, 5, (steps, b, cfg.num_drones))
    for a in acts[:10]:  # the warm-up the rollouts get too
        env.step(a)
    t = time.perf_counter()
    for a in acts:
        env.step(a)
    return b * steps / (time.perf_counter() - t)


def pettingzoo_wrapper(cfg, steps: int) -> float:
    from torchrl.envs import PettingZooWrapper

    from ceda.env.pettingzoo_env import DroneDeliveryEnv

    env = PettingZooWrapper(DroneDeliveryEnv(cfg), categorical_actions=True, seed=0)
    env.rollout(10, break_when_any_done=False)
    t = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return steps / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="golden_hour")
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    cfg = scenario_config(a.scenario, REWARDS["ceda"])
    b, n = a.num_envs, a.steps
    cases = {
        f"core alone, {b} worlds, random moves": lambda: core(cfg, b, n),
        f"CedaTorchEnv primitive, {b} worlds": lambda: native(cfg, "primitive", b, n),
        f"CedaTorchEnv choice, {b} worlds (ceda's choices, follower, tokens)": lambda: native(
            cfg, "choice", b, n
        ),
        "TorchRL PettingZooWrapper over the PettingZoo env, 1 world": lambda: pettingzoo_wrapper(
            cfg, n
        ),
    }
    out = {}
    for name, fn in cases.items():
        runs = [fn() for _ in range(a.repeats)]
        out[name] = round(statistics.median(runs))
        print(f"{out[name]:>9,} world steps/s  {name}", flush=True)
    if a.json:
        meta = {"scenario": a.scenario, "num_envs": b, "steps": n, "repeats": a.repeats}
        meta |= {"machine": platform.processor() or platform.machine(), "torch_threads": 1}
        write_text_atomic(a.json, json.dumps({"meta": meta, "world_steps_per_s": out}, indent=1))


if __name__ == "__main__":
    main()
