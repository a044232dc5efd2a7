"""Re-measure the random floors (``random``, ``random_targets``) inside committed
``ceda evaluate --json`` files, in place.

Since 2026-12-22 the random policies draw per episode (``ceda.policies.base.episode_uniform``),
so their records no longer depend on how episodes were batched, and the floors in the
committed comparison files moved. The other policies in those files did not change (the
planners' records were checked to be identical), and some of them are checkpoints of runs
that are not committed, so the file is not re-run whole: each random policy is played again
on the file's own config, seeds and episode count, and its entry replaced. The file records
the command under ``"floors_regenerated"``.

    python benchmarks/random_floors.py docs/results/model_card_*.json \\
        docs/results/small_world_compare.json docs/results/ceda_paper_baseline.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ceda import EnvConfig
from ceda.cli.common import json_clean
from ceda.config import write_text_atomic
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize
from ceda.policies import make_policy

FLOORS = ("random", "random_targets")


def regenerate(path: Path) -> dict[str, tuple[float, float]]:
    """Replay the floors of one file; returns ``{policy: (old η, new η)}``."""
    doc: dict[str, Any] = json.loads(path.read_text())
    cfg = EnvConfig.from_dict(doc["config"])
    moved = {}
    for name in FLOORS:
        entry = doc["results"].get(name)
        if entry is None:
            continue
        records = run_episodes(make_policy(name), cfg, len(entry["episodes"]), seed=doc["seed"])
        old = entry["summary"]["eta"]["mean"]
        doc["results"][name] = {"episodes": records, "summary": summarize(records)}
        moved[name] = (old, doc["results"][name]["summary"]["eta"]["mean"])
    if moved:
        doc["floors_regenerated"] = {
            "command": " ".join(["python", *sys.argv]),
            "policies": list(moved),
        }
        write_text_atomic(path, json.dumps(json_clean(doc), indent=1, allow_nan=False))
    return moved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "files", nargs="+", type=Path, help="ceda evaluate --json files (several policies)"
    )
    for path in ap.parse_args().files:
        for name, (old, new) in regenerate(path).items():
            print(f"{path}: {name} η {old:.4f} -> {new:.4f}")


if __name__ == "__main__":
    main()
