"""MAPPO, IPPO and QMIX from BenchMARL against ``ceda`` on the same choices, information
and world-step budget (issue 27; needs the ``[marl]`` extra)::

    python -m ceda.marl.compare train --algorithms mappo,ippo,qmix \
        --scenarios golden_hour,baseline --seeds 0,1,2 --workers 2
    python -m ceda.marl.compare table

``train`` runs one BenchMARL experiment per (scenario, algorithm, seed), each in its own
process: BenchMARL's default hyperparameters for the algorithm and its MLP, the task of
:mod:`ceda.marl.benchmarl_task` (``ceda``'s choice space and token information), training
episode seeds ``10^9 + 10^6·seed + i``, stopped once it has played the shipped ``ceda``'s
training budget in world steps (:data:`CEDA_WORLD_STEPS`; the run ends at the first
batch boundary at or past it). The final policy (no checkpoint
is chosen, so no validation seed is needed) is then played on evaluation seeds 0–99 by
:class:`~ceda.marl.policy.LibraryPolicy`. Each run writes
``<out>/<scenario>/<algorithm>_s<seed>.json`` (its curve, world steps, wall time and the
100 episode records) atomically; a run whose
file exists is not run again, so an interrupted ``train`` resumes run by run.

``table`` sets those records beside the committed suite records of ``ceda``, the smart
schedulers and ``pyvrp`` on the same seeds (``docs/results/suite_hard.json``,
``suite_paper.json``): η with 95 % CIs and each run's paired difference from ``ceda``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import HARD_SCENARIOS, write_text_atomic
from ceda.errors import CedaError

# the shipped ceda's training: set_v1 (371 571 world steps) then set_v3_ft (260 058 more),
# docs/model-card.md
CEDA_WORLD_STEPS = 371_571 + 260_058
ALGORITHMS = ("mappo", "ippo", "qmix", "vdn", "iql")
EVAL_SEED, EVAL_EPISODES = 0, 100
SUITE_FILES = {"hard": "docs/results/suite_hard.json", "paper": "docs/results/suite_paper.json"}
BESIDE = (
    "ceda",
    "smart_edf",
    "smart_nnpw",
    "smart_edf+relocate",
    "smart_nnpw+relocate",
    "pyvrp",
    "pyvrp+relocate",
    "pyvrp_msa",
)


def world_steps_per_decision(scenario: str, seed: int) -> float:
    """Mean world steps of one choice-space step under uniformly random legal choices (a
    first guess of frames for the budget; the run itself counts the real world steps)."""
    from ceda.marl.benchmarl_task import TaskConfig, make_env
    from ceda.marl.torchrl_env import random_legal

    env = make_env(TaskConfig(scenario=scenario), 8, seed + 10**5, "cpu")
    td = env.rollout(100, policy=random_legal(seed), break_when_any_done=False)
    return float(td.get(("next", "world_steps")).float().mean())


def train_one(algorithm: str, scenario: str, seed: int, out: Path, budget: int) -> dict:
    """One BenchMARL run and its evaluation; returns (and writes) its result."""
    import torch
    from benchmarl.algorithms import algorithm_config_registry
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from ceda.agents.worlds import scenario_config
    from ceda.experiments.evaluate import run_episodes
    from ceda.experiments.stats import summarize
    from ceda.marl.benchmarl_task import REWARDS, CedaTask
    from ceda.marl.budget import BudgetReached, WorldStepBudget
    from ceda.marl.policy import LibraryPolicy

    torch.set_num_threads(1)
    task = CedaTask[scenario.upper()].get_from_yaml()
    tcfg = task.task_config()
    algo = algorithm_config_registry[algorithm].get_from_yaml()
    ec = ExperimentConfig.get_from_yaml()
    ec.loggers, ec.render, ec.evaluation, ec.create_json = [], False, False, False
    ec.checkpoint_at_end, ec.checkpoint_interval = False, 0
    ec.save_folder = str(out / "benchmarl")
    Path(ec.save_folder).mkdir(parents=True, exist_ok=True)
    per = world_steps_per_decision(scenario, seed)
    frames_per_batch = ec.collected_frames_per_batch(algo.on_policy())
    batches = math.ceil(budget / per / frames_per_batch)
    ec.max_n_frames = batches * frames_per_batch  # sets the exploration anneal too
    cb = WorldStepBudget(budget)
    t0 = time.perf_counter()
    exp = Experiment(
        task=task,
        algorithm_config=algo,
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=seed,
        config=ec,
        callbacks=[cb],
    )
    stopped = "frames"
    try:
        exp.run()
    except BudgetReached:
        stopped = "world_steps"
    train_s = time.perf_counter() - t0
    world = scenario_config(scenario, REWARDS[tcfg.reward])
    policy = LibraryPolicy(
        exp.policy,
        world,
        tcfg.action_space,
        name=f"{algorithm}_s{seed}",
        decide_every=tcfg.decide_every,
    )
    t1 = time.perf_counter()
    records = run_episodes(policy, world, EVAL_EPISODES, seed=EVAL_SEED, num_envs=EVAL_EPISODES)
    result = {
        "format": "ceda-marl-run",
        "algorithm": algorithm,
        "scenario": scenario,
        "seed": seed,
        "library": _versions(),
        "task": task.config,
        "budget_world_steps": budget,
        "world_steps": cb.world_steps,
        "frames": int(exp.total_frames),
        "stopped_by": stopped,
        "world_steps_per_decision_guess": per,
        "train_wall_s": round(train_s, 1),
        "eval_wall_s": round(time.perf_counter() - t1, 1),
        "illegal_choices_eval": policy.driver.illegal,
        "eval_seeds": [EVAL_SEED, EVAL_SEED + EVAL_EPISODES - 1],
        "summary": {"eta": summarize(records)["eta"]},
        "curve": cb.curve,
        "episodes": records,
        "command": " ".join(sys.argv),
    }
    path = out / scenario / f"{algorithm}_s{seed}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(result, indent=1) + "\n")
    return result


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    return {p: version(p) for p in ("benchmarl", "torchrl", "tensordict", "torch")}


# ---------------------------------------------------------------------------- table


def _suite_records(scenario: str) -> dict[str, list[dict]]:
    for path in SUITE_FILES.values():
        data = json.loads(Path(path).read_text())
        if scenario in data["results"]:
            return {p: v["episodes"] for p, v in data["results"][scenario].items()}
    raise CedaError(f"scenario {scenario!r} is in neither of {list(SUITE_FILES.values())}")


def _ci(x: np.ndarray) -> tuple[float, float]:
    from ceda.experiments.stats import mean_ci

    s = mean_ci(list(x))
    return s["mean"], (s["ci95_high"] - s["ci95_low"]) / 2


def table(out: Path) -> dict[str, Any]:
    """Every run's η on seeds 0–99 beside the suite's policies; paired differences from
    ``ceda`` (the same seeds, so the same worlds)."""
    rows: dict[str, Any] = {}
    names = {"baseline", *HARD_SCENARIOS}  # CedaTask's scenarios
    for sdir in sorted(p for p in out.iterdir() if p.is_dir() and p.name in names):
        suite = _suite_records(sdir.name)
        ceda_eta = np.array([r["eta"] for r in suite["ceda"]])
        entries = []
        for name in BESIDE:
            if name in suite:
                eta = np.array([r["eta"] for r in suite[name]])
                entries.append({"policy": name, "eta": _ci(eta), "minus_ceda": _ci(eta - ceda_eta)})
        for f in sorted(sdir.glob("*.json")):
            run = json.loads(f.read_text())
            eta = np.array([r["eta"] for r in run["episodes"]])
            entries.append(
                {
                    "policy": f"{run['algorithm']} seed {run['seed']}",
                    "eta": _ci(eta),
                    "minus_ceda": _ci(eta - ceda_eta),
                    "world_steps": run["world_steps"],
                    "train_wall_s": run["train_wall_s"],
                    "final_train_eta": next(
                        (
                            c["train_eta"]
                            for c in reversed(run["curve"])
                            if c["train_eta"] == c["train_eta"]
                        ),
                        None,
                    ),
                }
            )
        rows[sdir.name] = entries
    return rows


def markdown(rows: dict[str, Any]) -> str:
    lines = []
    for scenario, entries in rows.items():
        lines += [
            f"**`{scenario}`** (evaluation seeds 0–99, 95 % CI)",
            "",
            "| policy | η | − `ceda` (paired) | world steps | training wall |",
            "|---|---:|---:|---:|---:|",
        ]
        for e in entries:
            (m, h), (dm, dh) = e["eta"], e["minus_ceda"]
            ws = f"{e['world_steps']:,}".replace(",", " ") if "world_steps" in e else ""
            wall = f"{e['train_wall_s'] / 60:.1f} min" if "train_wall_s" in e else ""
            diff = "—" if e["policy"] == "ceda" else f"{dm:+.3f} ± {dh:.3f}"
            lines.append(f"| {e['policy']} | {m:.3f} ± {h:.3f} | {diff} | {ws} | {wall} |")
        lines.append("")
    return "\n".join(lines)


def curves_figure(out: Path, path: Path) -> None:
    """The training episodes' η against world steps, per scenario, every run, with the
    evaluation η of ``ceda`` and of the best planner beside it (seeds 0–99) as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = [p for p in sorted(out.iterdir()) if p.is_dir() and any(p.glob("*.json"))]
    if not scenarios:
        raise CedaError(f"no run records under {str(out)!r}: run `train` first")
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5.5 * len(scenarios), 4), squeeze=False)
    colours = {"mappo": "tab:blue", "ippo": "tab:green", "qmix": "tab:red"}
    for ax, sdir in zip(axes[0], scenarios):
        for f in sorted(sdir.glob("*.json")):
            run = json.loads(f.read_text())
            c = [p for p in run["curve"] if p["train_eta"] == p["train_eta"]]
            ax.plot(
                [p["world_steps"] for p in c],
                [p["train_eta"] for p in c],
                color=colours.get(run["algorithm"], "tab:gray"),
                alpha=0.8,
                label=f"{run['algorithm']} (training episodes)" if run["seed"] == 0 else None,
            )
        suite = _suite_records(sdir.name)
        for name, style in (("ceda", "-"), ("smart_nnpw+relocate", ":"), ("pyvrp+relocate", "--")):
            if name in suite:
                eta = float(np.mean([r["eta"] for r in suite[name]]))
                ax.axhline(eta, color="k", ls=style, lw=1, label=f"{name} (seeds 0–99)")
        ax.axvline(CEDA_WORLD_STEPS, color="gray", lw=0.8)
        ax.set_title(f"{sdir.name}: BenchMARL defaults, ceda's choices and budget")
        ax.set_xlabel("world steps")
        ax.set_ylabel("η")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------- CLI


def _csv(text: str, allowed: tuple[str, ...] | None = None) -> list[str]:
    items = [t for t in text.split(",") if t]
    if allowed is not None:
        bad = [t for t in items if t not in allowed]
        if bad:
            raise SystemExit(f"error: {bad} not among {list(allowed)}")
    return items


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m ceda.marl.compare", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    tr = sub.add_parser("train", help="run the BenchMARL experiments (resumes run by run)")
    tr.add_argument("--algorithms", default="mappo,ippo,qmix")
    tr.add_argument("--scenarios", default="golden_hour,baseline")
    tr.add_argument("--seeds", default="0,1,2")
    tr.add_argument("--world-steps", type=int, default=CEDA_WORLD_STEPS)
    tr.add_argument("--workers", type=int, default=1)
    tr.add_argument("--out", default="docs/results/marl_benchmarl")
    one = sub.add_parser("one", help="one run in this process (what train starts)")
    one.add_argument("algorithm")
    one.add_argument("scenario")
    one.add_argument("seed", type=int)
    one.add_argument("--world-steps", type=int, default=CEDA_WORLD_STEPS)
    one.add_argument("--out", default="docs/results/marl_benchmarl")
    tb = sub.add_parser("table", help="the comparison table from the runs' records")
    tb.add_argument("--out", default="docs/results/marl_benchmarl")
    tb.add_argument("--figure", default=None, help="also draw the learning curves here")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if a.cmd == "table":
        rows = table(out)
        write_text_atomic(out / "table.json", json.dumps(rows, indent=1) + "\n")
        print(markdown(rows))
        if a.figure:
            curves_figure(out, Path(a.figure))
        return 0
    from ceda.marl.benchmarl_task import CedaTask

    scenarios = [t.name.lower() for t in CedaTask]
    if a.world_steps < 1:
        raise SystemExit(f"error: --world-steps = {a.world_steps} must be >= 1")
    if a.cmd == "one":
        _csv(a.algorithm, ALGORITHMS)
        _csv(a.scenario, tuple(scenarios))
        r = train_one(a.algorithm, a.scenario, a.seed, out, a.world_steps)
        print(f"{a.scenario} {a.algorithm} seed {a.seed}: eta {r['summary']['eta']['mean']:.3f}")
        return 0
    if a.workers < 1:
        raise SystemExit(f"error: --workers = {a.workers} must be >= 1")
    jobs = [
        (al, sc, int(sd))
        for sc in _csv(a.scenarios, tuple(scenarios))
        for al in _csv(a.algorithms, ALGORITHMS)
        for sd in _csv(a.seeds)
    ]
    todo = [j for j in jobs if not (out / j[1] / f"{j[0]}_s{j[2]}.json").exists()]
    print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already done, {len(todo)} to run", flush=True)
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)

    def run(job: tuple[str, str, int]) -> int:
        al, sc, sd = job
        cmd = [sys.executable, "-m", "ceda.marl.compare", "one", al, sc, str(sd)]
        cmd += ["--world-steps", str(a.world_steps), "--out", str(out)]
        with open(logs / f"{sc}_{al}_s{sd}.log", "w") as fh:
            rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, env=os.environ)
        print(f"{sc} {al} seed {sd}: exit {rc}", flush=True)
        return rc

    with ThreadPoolExecutor(a.workers) as pool:
        codes = list(pool.map(run, todo))
    return max(codes, default=0)


if __name__ == "__main__":
    raise SystemExit(main())
