"""End-to-end training throughput of the ``targets`` preset before and after a change.

Trains the preset (``ceda train --preset targets``, seed 0, ``--episodes N``) with the
tree of ``--before`` (a commit, unpacked with ``git archive``) and with this tree, in the
order A B B A (``--rounds`` times), each in its own process, and reports env-steps/s
from each run's ``episodes.csv`` (training wall time; the final greedy evaluation comes
after it). It also checks that every run logged the same episodes (rewards, deliveries,
losses: everything but the timing columns), which holds when the change keeps every
decision. ``--extra-path DIR`` adds a third variant, this tree with ``DIR`` on
``PYTHONPATH`` (e.g. a folder with numba installed by ``pip install --target``).

    python benchmarks/follower_training.py --before 47a723d^ --after HEAD --episodes 60
        --extra-path /tmp/nb-pkgs --json docs/results/follower_training.json   (one line)
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TIMING = ("env_steps_per_s", "updates_per_s", "wall_s")


def unpack(commit: str, into: Path) -> Path:
    into.mkdir(parents=True, exist_ok=True)
    archive = into / "tree.tar"
    with archive.open("wb") as fh:
        subprocess.run(["git", "archive", commit], cwd=ROOT, stdout=fh, check=True)
    with tarfile.open(archive) as tar:
        if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4 / 3.10.12
            tar.extractall(into / "tree", filter="data")
        else:
            tar.extractall(into / "tree")  # our own repository's archive
    return into / "tree"


def train_once(tree: Path, pythonpath: str, episodes: int, out: Path) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": pythonpath, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "ceda.cli.main", "train", "--preset", "targets"]
    cmd += ["--episodes", str(episodes), "--seed", "0", "--out", str(out), "--quiet"]
    t0, cpu0 = time.perf_counter(), _children_cpu()
    subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True)
    process_s, cpu_s = time.perf_counter() - t0, _children_cpu() - cpu0
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    last = rows[-1]
    return {
        "env_steps": int(last["env_steps"]),
        "updates": int(last["updates"]),
        "train_wall_s": float(last["wall_s"]),
        "process_wall_s": process_s,
        # the whole process: imports and the final evaluation included; steadier than
        # wall time on a shared machine
        "process_cpu_s": cpu_s,
        "env_steps_per_s": int(last["env_steps"]) / float(last["wall_s"]),
        "episodes": [{k: v for k, v in r.items() if k not in TIMING} for r in rows],
    }


def _children_cpu() -> float:
    """User + system CPU seconds of the finished child processes."""
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", required=True, help="commit to compare against")
    ap.add_argument("--after", default=None, help="commit to measure (default: this tree)")
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=1, help="A B B A rounds")
    ap.add_argument("--extra-path", default=None, help="PYTHONPATH entry for a third variant")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        before = unpack(args.before, tmpd / "before")
        after = unpack(args.after, tmpd / "after") if args.after else ROOT
        variants = {"before": (before, str(before)), "after": (after, str(after))}
        if args.extra_path:
            variants["after + extra path"] = (after, f"{after}{os.pathsep}{args.extra_path}")
        names = list(variants)
        order = [n for _ in range(args.rounds) for n in names + names[::-1]]
        runs: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
        for i, name in enumerate(order):
            tree, path = variants[name]
            runs[name].append(train_once(tree, path, args.episodes, tmpd / f"run{i}"))
            last = runs[name][-1]
            print(
                f"{name:<20} {last['env_steps_per_s']:8.0f} env-steps/s  "
                f"{last['process_cpu_s']:6.1f} CPU s",
                flush=True,
            )
    first = runs["before"][0]["episodes"]
    same = all(r["episodes"] == first for rs in runs.values() for r in rs)
    summary = {
        "command": "python benchmarks/follower_training.py " + " ".join(sys.argv[1:]),
        "identical_episodes": same,
        "variants": {
            n: {
                "env_steps_per_s": [r["env_steps_per_s"] for r in rs],
                "median_env_steps_per_s": statistics.median(r["env_steps_per_s"] for r in rs),
                "train_wall_s": [r["train_wall_s"] for r in rs],
                "process_wall_s": [r["process_wall_s"] for r in rs],
                "process_cpu_s": [r["process_cpu_s"] for r in rs],
                "median_process_cpu_s": statistics.median(r["process_cpu_s"] for r in rs),
                "env_steps": rs[0]["env_steps"],
                "updates": rs[0]["updates"],
            }
            for n, rs in runs.items()
        },
    }
    base = summary["variants"]["before"]["median_env_steps_per_s"]
    for n, v in summary["variants"].items():
        rate, cpu = v["median_env_steps_per_s"], v["median_process_cpu_s"]
        print(f"{n:<20} median {rate:8.0f} env-steps/s  x{rate / base:.2f}   {cpu:6.1f} CPU s")
    print("identical episodes in every run:", same)
    if args.json is not None:
        from ceda.config import write_text_atomic

        write_text_atomic(args.json, json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
