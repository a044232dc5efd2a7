"""Environment throughput benchmark (``ceda bench`` / ``benchmarks/bench_env.py``).

Reports environment steps per second (one step of one world = one env-step) as the
median and spread over repeats, for the batched core at several batch sizes and for the
PettingZoo loop at B = 1, measured in the same run so their ratio is fair; the
``follower`` section times the batched path follower against the per-world one it
replaced (:mod:`ceda.policies.follower_reference`), interleaved in one process.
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


def _row(name: str, rates: list[float], unit: str = "env-steps/s") -> dict[str, Any]:
    return {
        "name": name,
        "unit": unit,
        "median": statistics.median(rates),
        "min": min(rates),
        "max": max(rates),
        "repeats": len(rates),
    }


def bench_policies(quick: bool, repeats: int) -> list[dict[str, Any]]:
    """Decisions per second of each policy on 8 baseline worlds (one decision = one world's
    joint action), plus the CEDA network forward alone."""
    import torch

    from ceda.agents.network import QNetwork
    from ceda.agents.policy import CedaPolicy
    from ceda.env.core import VecDroneDeliveryEnv
    from ceda.policies import available, make_policy

    cfg = EnvConfig()
    b, steps = 8, 10 if quick else 60
    rows = []
    torch.set_num_threads(1)  # as training does: 1 thread is fastest on a shared 2-core box
    torch.manual_seed(0)
    net = QNetwork(cfg.num_drones * cfg.obs_dim, (256, 256, 128), 5)
    makers: dict[str, Any] = {name: (lambda name=name: make_policy(name)) for name in available()}
    makers["ceda (paper net, centralized)"] = lambda: CedaPolicy(net)
    makers["ceda (paper net, decentralized)"] = lambda: CedaPolicy(net, "decentralized")
    for name, make in makers.items():
        rates = []
        for _ in range(repeats if name not in ("vrp", "oracle") else 1):
            env = VecDroneDeliveryEnv(b, cfg, seed=0)
            pol = make()
            pol.reset(env)
            obs = env.observations
            t_act = 0.0
            for _ in range(steps):
                t0 = time.perf_counter()
                a = pol.act(obs, env)
                t_act += time.perf_counter() - t0
                obs = env.step(a).obs
            rates.append(b * steps / t_act)
        rows.append(_row(f"policy {name}", rates, unit="decisions/s"))
    for batch in (2, 256):
        x = torch.zeros(batch, cfg.num_drones * cfg.obs_dim)
        rates = []
        with torch.no_grad():
            for _ in range(repeats):
                t0 = time.perf_counter()
                for _ in range(200):
                    net(x)
                rates.append(200 / (time.perf_counter() - t0))
        rows.append(_row(f"network forward batch={batch}", rates, unit="forwards/s"))
    return rows


FOLLOWER_KINDS = ("targets", "smart_edf", "smart_nnpw")
FOLLOWER_IMPLS = ("per-world", "batched")


def _follower(kind: str, impl: str, env: Any) -> Any:
    """The target executor or a smart scheduler, per-world (before issue 16) or batched."""
    from ceda.agents.actions import TargetActions
    from ceda.policies import follower_reference as ref
    from ceda.policies.schedulers import SmartScheduler

    low = env.cfg.low_battery / env.cfg.battery_capacity
    if kind == "targets":
        return (ref.RefTargetActions if impl == "per-world" else TargetActions)(env.layout, low)
    rule = kind.removeprefix("smart_")
    return ref.RefSmartScheduler(rule) if impl == "per-world" else SmartScheduler(rule)


def follower_run(kind: str, impl: str, b: int, steps: int, cfg: EnvConfig) -> tuple[float, float]:
    """(follower, follower + env.step) world-steps/s over ``steps`` batched steps of ``b``
    worlds seeded 0..b-1; finished worlds restart with the next seeds, as in evaluation.
    The target executor flies uniform random legal choices held by a DecisionClock(25),
    like the trainer's and ``random_targets``; both implementations see the same states."""
    from ceda.agents.actions import DecisionClock
    from ceda.env.core import VecDroneDeliveryEnv

    env = VecDroneDeliveryEnv(b, cfg, seed=list(range(b)), autoreset=False)
    ctl = _follower(kind, impl, env)
    ctl.reset(env)
    clock, rng = DecisionClock(25), np.random.default_rng(0)
    obs, next_seed, t_follow, t_env = env.observations, b, 0.0, 0.0
    for _ in range(steps):
        if kind == "targets":
            legal = ctl.legal(obs)
            choice = clock.hold(
                clock.due(legal), np.where(legal, rng.random(legal.shape), -1.0).argmax(-1)
            )
            t0 = time.perf_counter()
            moves = ctl.to_moves(choice, env)
        else:
            t0 = time.perf_counter()
            moves = ctl.act(obs, env)
        t1 = time.perf_counter()
        res = env.step(moves)
        t_follow, t_env = t_follow + t1 - t0, t_env + time.perf_counter() - t1
        obs = res.obs
        done = np.flatnonzero(res.info["episode_done"])
        if len(done):
            obs = env.reset_worlds(done, list(range(next_seed, next_seed + len(done))))
            next_seed += len(done)
            ctl.reset(env, done)
            clock.reset(done)
    return b * steps / t_follow, b * steps / (t_follow + t_env)


def bench_follower(quick: bool, repeats: int) -> list[dict[str, Any]]:
    """World-steps/s of the path follower, per-world vs batched, at B = 1, 16, 64 on the
    baseline world: the follower alone (time inside ``to_moves`` / ``act``) and with the
    world's step (collection without the network). The two implementations alternate
    (A B B A ...) so load on the machine hits both alike; each pair of runs makes the same
    decisions (``tests/test_follower_batched.py``)."""
    cfg = EnvConfig()
    rows = []
    for kind in FOLLOWER_KINDS:  # warm the process-wide caches (maps' BFS fields) first
        for impl in FOLLOWER_IMPLS:
            follower_run(kind, impl, 2, 5, cfg)
    for b in (1, 16, 64):
        # enough steps for several hazard refreshes (every 30 steps), when fields rebuild
        steps = {1: 300, 16: 90, 64: 60}[b] if quick else {1: 800, 16: 240, 64: 150}[b]
        for kind in FOLLOWER_KINDS:
            rates: dict[str, list[tuple[float, float]]] = {i: [] for i in FOLLOWER_IMPLS}
            for r in range(repeats):
                for impl in FOLLOWER_IMPLS if r % 2 == 0 else FOLLOWER_IMPLS[::-1]:
                    rates[impl].append(follower_run(kind, impl, b, steps, cfg))
            for part, what in ((0, "follower"), (1, "follower + env step")):
                base = statistics.median(x[part] for x in rates["per-world"])
                for impl in FOLLOWER_IMPLS:
                    row = _row(f"{what} {kind} B={b} {impl}", [x[part] for x in rates[impl]])
                    row["unit"] = "world-steps/s"
                    row["speedup_vs_per_world"] = row["median"] / base
                    rows.append(row)
    return rows


def bench_training(quick: bool, repeats: int) -> list[dict[str, Any]]:
    """Replay sampling, gradient updates and end-to-end training steps of the presets
    (``paper``, ``improved``, and ``targets``, the shipped policy's, whose collection runs
    through the path follower) on the baseline world, and the memory of a full
    paper-sized replay buffer."""
    import tempfile

    import torch

    from ceda.agents.config import load_preset
    from ceda.agents.dqn import update
    from ceda.agents.replay import JointReplayBuffer
    from ceda.agents.train import build_network, train

    rows = []
    for preset in ("paper", "improved", "targets"):
        cfg = load_preset(preset)
        buf = JointReplayBuffer(cfg.buffer_size, cfg.env.num_drones, cfg.env.obs_dim)
        rng = np.random.default_rng(0)
        k = min(cfg.buffer_size, 20_000)
        buf.add(
            obs=rng.random((k, 2, cfg.env.obs_dim), dtype=np.float32),
            action=rng.integers(0, 5, (k, 2)),
            reward=rng.standard_normal((k, 2)).astype(np.float32),
            next_obs=rng.random((k, 2, cfg.env.obs_dim), dtype=np.float32),
            done=np.zeros((k, 2), bool),
            active=np.ones((k, 2), bool),
            discount=np.full(k, 0.99, np.float32),
            terminal=np.zeros(k, bool),
        )
        rates = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(200):
                buf.sample(cfg.batch_size, rng)
            rates.append(200 / (time.perf_counter() - t0))
        rows.append(_row(f"{preset}: replay sample batch={cfg.batch_size}", rates, "batches/s"))
        torch.set_num_threads(cfg.threads)
        online, target = build_network(cfg), build_network(cfg)
        opt = torch.optim.Adam(online.parameters(), lr=cfg.lr, fused=True)  # as the trainer
        n = 30 if quick else 150
        rates = []
        for _ in range(repeats):
            batches = [buf.sample(cfg.batch_size, rng) for _ in range(n)]
            t0 = time.perf_counter()
            for bt in batches:
                update(online, target, opt, bt, double=cfg.double_dqn, loss_kind=cfg.loss)
            rates.append(n / (time.perf_counter() - t0))
        rows.append(_row(f"{preset}: gradient update", rates, "updates/s"))
        episodes = 2 if quick else 4
        env_rates, upd_rates = [], []
        for _ in range(1 if quick else 2):
            run = cfg.replace(
                env=cfg.env.replace(horizon=200) if quick else cfg.env,
                episodes=episodes,
                eval_every=0,
                eval_episodes=1,
                checkpoint_every=10**6,
                save_replay=False,
                learning_starts=cfg.batch_size,
                num_envs=cfg.num_envs,
            )
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                res = train(run, tmp, show_progress=False)
                wall = time.perf_counter() - t0
            env_rates.append(res.counters.env_steps / wall)
            upd_rates.append(res.counters.updates / wall)
        rows.append(_row(f"{preset}: training end to end", env_rates, "env-steps/s"))
        if any(upd_rates):  # a quick `targets` run can end before its first update
            rows.append(_row(f"{preset}: training end to end", upd_rates, "updates/s"))
    full = JointReplayBuffer(50_000, 2, EnvConfig().obs_dim)
    nbytes = sum(
        getattr(full, f).nbytes
        for f in ("obs", "next_obs", "action", "reward", "done", "active", "discount", "terminal")
    )
    rows.append(
        {
            "name": "replay buffer 50 000 x 2 drones",
            "median": nbytes / 2**20,
            "min": nbytes / 2**20,
            "max": nbytes / 2**20,
            "repeats": 1,
            "unit": "MiB",
        }
    )
    return rows


def bench_evaluation(quick: bool) -> list[dict[str, Any]]:
    from ceda.experiments.evaluate import run_episodes
    from ceda.policies import make_policy

    cfg = EnvConfig()
    rows = []
    for name in ("random", "smart_edf"):
        n = 8 if quick else 16
        t0 = time.perf_counter()
        run_episodes(make_policy(name), cfg, n, seed=0, num_envs=8)
        rows.append(
            _row(f"evaluate {name} (8 worlds)", [n / (time.perf_counter() - t0)], "episodes/s")
        )
    return rows


def run_suite(
    quick: bool = False, json_path: Path | None = None, sections: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Every section (env, follower, policies, training, evaluation) or the ones named."""
    chosen = sections or ("env", "follower", "policies", "training", "evaluation")
    repeats = 3 if quick else 5
    result: dict[str, Any] = {"machine": _machine(), "quick": quick, "sections": {}}
    for section in chosen:
        if section == "env":
            rows = run_env_benchmark(quick)["rows"]
        elif section == "follower":
            rows = bench_follower(quick, repeats)
        elif section == "policies":
            rows = bench_policies(quick, repeats)
        elif section == "training":
            rows = bench_training(quick, 2 if quick else 3)
        elif section == "evaluation":
            rows = bench_evaluation(quick)
        else:
            raise ValueError(
                f"benchmark section {section!r} is unknown: choose env, follower, policies, "
                "training, evaluation"
            )
        result["sections"][section] = rows
        if section != "env":
            _print(rows)
        if json_path is not None:  # written after each section: a long run keeps its parts
            write_text_atomic(json_path, json.dumps(result, indent=2))
    return result


def _print(rows: list[dict[str, Any]]) -> None:
    print(f"{'benchmark':<48}{'median':>12}{'min':>12}{'max':>12}  unit")
    for r in rows:
        ratio = r.get("speedup_vs_per_world")
        print(
            f"{r['name']:<48}{r['median']:>12.1f}{r['min']:>12.1f}{r['max']:>12.1f}  "
            f"{r.get('unit', '')}" + (f"  x{ratio:.1f}" if ratio is not None else "")
        )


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
