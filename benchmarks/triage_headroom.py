"""How much triage can be worth in each hard scenario: per-class service rates, η and U.

η weighs each served patient by its triage weight and U counts them, so η − U is what a
policy gains by serving heavier patients first. Where even the clairvoyant oracle's
η − U is near zero, the losses are set by geography and battery, not by whom a drone
picks, and zeroing the triage features cannot cost much η (issue 16's ablation target).

Reads the committed per-episode records (seeds 0–99): the planners' and the oracle's from
``docs/results/suite_hard.json``, CEDA's (and its no-triage ablation) from the cache of
``benchmarks/set_policy_eval.py``.

    python benchmarks/triage_headroom.py --cache docs/results/set_eval_cache \
        --policy best-8529d0349a7f --out docs/results/triage_headroom.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import write_text_atomic


def cached_records(path: Path) -> list[dict[str, Any]]:
    """A cache file's episode records: a job file (``{"result": {"records": …}}``) or, as
    files written before 2026-12-22 are, the bare list."""
    data = json.loads(path.read_text())
    return data if isinstance(data, list) else data["result"]["records"]


def profile(recs: list[dict[str, Any]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for k in (1, 2, 3):
        served = sum(r[f"delivered_w{k}"] for r in recs)
        lost = sum(r[f"unserved_w{k}"] for r in recs)
        out[f"served_w{k}"] = served / max(served + lost, 1)
    out["eta"] = float(np.mean([r["eta"] for r in recs]))
    out["U"] = float(np.mean([r["utilization"] for r in recs]))
    out["eta_minus_U"] = out["eta"] - out["U"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="docs/results/suite_hard.json")
    ap.add_argument("--cache", default="docs/results/set_eval_cache")
    ap.add_argument("--policy", default="best-8529d0349a7f", help="cached policy name")
    ap.add_argument("--planners", default="smart_nnpw,smart_edf,vrp,pyvrp,oracle")
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    suite = json.loads(Path(a.suite).read_text())
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for sc, by_policy in suite["results"].items():
        rows[sc] = {p: profile(by_policy[p]["episodes"]) for p in a.planners.split(",")}
        for label, part, abl in (
            ("ceda", "hard", "none"),
            ("ceda no triage", "ablation", "triage"),
        ):
            f = Path(a.cache) / f"{part}__{sc}__{a.policy}__centralized__{abl}.json"
            if f.is_file():
                rows[sc][label] = profile(cached_records(f))
    print("| scenario | policy | served W1 | served W2 | served W3 | η | U | η − U |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for sc, by in rows.items():
        for p, r in by.items():
            print(
                f"| `{sc}` | {p} | {r['served_w1']:.3f} | {r['served_w2']:.3f} | "
                f"{r['served_w3']:.3f} | {r['eta']:.3f} | {r['U']:.3f} | {r['eta_minus_U']:+.3f} |"
            )
    if a.out:
        payload = {
            "command": "python benchmarks/triage_headroom.py "
            + " ".join(f"--{k} {v}" for k, v in vars(a).items() if v),
            "seeds": "0-99",
            "rows": rows,
        }
        write_text_atomic(Path(a.out), json.dumps(payload, indent=1) + "\n")


if __name__ == "__main__":
    main()
