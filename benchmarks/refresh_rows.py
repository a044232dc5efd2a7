"""Refresh policies' rows inside committed ``ceda evaluate --json`` files, in place, where
only some of the file's policies changed (the others are checkpoints of runs that are not
committed, so the file is not re-run whole).

Two ways, each recorded in the file (``"floors_regenerated"`` / ``"rows_refreshed"``):

``--replay random,random_targets``
    play those policies again on the file's own config, seeds and episode count (done on
    2026-12-22 when the random policies began to draw per episode);
``--from docs/results/suite_paper.json``
    copy every policy the file shares with a ``ceda evaluate --suite`` document, after
    checking that both hold the same config and the same episode seeds (done on
    2026-12-22 when issue 25's fixes changed the schedulers' and planners' records).

    python benchmarks/refresh_rows.py docs/results/model_card_*.json --replay random_targets
    python benchmarks/refresh_rows.py docs/results/model_card_*.json \\
        --from docs/results/suite_paper.json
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
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize
from ceda.policies import make_policy


def _eta(entry: dict[str, Any]) -> float:
    return entry["summary"]["eta"]["mean"]


def replay(doc: dict[str, Any], names: list[str]) -> dict[str, tuple[float, float]]:
    """Play ``names`` again on the file's config and seeds; ``{policy: (old η, new η)}``."""
    cfg = EnvConfig.from_dict(doc["config"])
    moved = {}
    for name in names:
        entry = doc["results"].get(name)
        if entry is None:
            continue
        records = run_episodes(make_policy(name), cfg, len(entry["episodes"]), seed=doc["seed"])
        doc["results"][name] = {"episodes": records, "summary": summarize(records)}
        moved[name] = (_eta(entry), _eta(doc["results"][name]))
    return moved


def copy_from_suite(doc: dict[str, Any], suite: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """Copy the policies ``doc`` shares with the suite document of its scenario."""
    scenario = doc["scenario"]
    if scenario not in suite["results"]:
        raise CedaError(f"scenario {scenario!r} is not in the suite document")
    if suite["configs"][scenario] != doc["config"]:
        raise CedaError(f"{scenario}: the suite document was run on another config")
    moved = {}
    for name, entry in doc["results"].items():
        theirs = suite["results"][scenario].get(name)
        if theirs is None:
            continue
        if (suite["seed"], len(theirs["episodes"])) != (doc["seed"], len(entry["episodes"])):
            raise CedaError(f"{scenario}/{name}: the suite document played other seeds")
        doc["results"][name] = theirs
        moved[name] = (_eta(entry), _eta(theirs))
    return moved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", type=Path, help="ceda evaluate --json files")
    how = ap.add_mutually_exclusive_group(required=True)
    how.add_argument("--replay", help="comma-separated policies to play again")
    how.add_argument("--from", dest="suite", type=Path, help="a ceda evaluate --suite JSON")
    args = ap.parse_args()
    suite = json.loads(args.suite.read_text()) if args.suite else None
    for path in args.files:
        doc = json.loads(path.read_text())
        try:
            if suite is None:
                moved, key = replay(doc, args.replay.split(",")), "floors_regenerated"
            else:
                moved, key = copy_from_suite(doc, suite), "rows_refreshed"
        except CedaError as exc:
            sys.exit(f"{path}: {exc}")
        if not moved:
            continue
        doc[key] = {"command": " ".join(["python", *sys.argv]), "policies": list(moved)}
        write_text_atomic(path, json.dumps(json_clean(doc), indent=1, allow_nan=False))
        for name, (old, new) in moved.items():
            print(f"{path}: {name} η {old:.4f} -> {new:.4f}")


if __name__ == "__main__":
    main()
