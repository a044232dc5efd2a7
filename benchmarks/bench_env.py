"""Environment steps per second: batched core vs the PettingZoo loop.

Run: ``python benchmarks/bench_env.py [--quick] [--json out.json]`` (or ``ceda bench``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ceda.bench import run_env_benchmark

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    run_env_benchmark(quick=args.quick, json_path=args.json)
