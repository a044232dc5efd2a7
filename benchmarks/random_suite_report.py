"""The random suite's report: for each world, a learned policy minus the best online planner
there, as a table and a figure (issue 26, part 2).

    ceda evaluate --suite random --compare naive_nnpw,smart_nnpw+relocate,...,ceda \\
        --episodes 20 --workers 2 --json docs/results/suite_random.json
    python benchmarks/random_suite_report.py docs/results/suite_random.json --policy ceda \\
        --figure docs/figures/random_suite.png --json docs/results/random_suite_report.json

The best online planner is chosen per world, after the fact, among the online policies
that ran (:data:`ceda.experiments.definitions.ONLINE`): the strongest comparison. Each
difference is the mean of the per-episode paired differences (the same seeds, so the same
worlds) with its 95 % CI. Worlds whose N, M, map, timer or interval lie outside every range
the shipped network trained on (``outside_core`` of ``docs/results/random_suite_worlds.json``,
``benchmarks/random_suite_table.py``) are counted apart. The targets of the issue are
checked as stated: ≥ best online − 0.02 on ≥ 90 % of worlds, never below Naive NNPW
(a world counts as below when its CI lies below zero), median difference > 0.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import write_text_atomic
from ceda.experiments.definitions import ONLINE
from ceda.experiments.stats import mean_ci

ROOT = Path(__file__).resolve().parents[1]
WORLDS = ROOT / "docs" / "results" / "random_suite_worlds.json"


def _eta(doc: dict, world: str, policy: str) -> np.ndarray:
    eps = doc["results"][world][policy]["episodes"]
    # a world with no weight (no patient ever spawned) has no η: it counts as 1 for every
    # policy, so it neither helps nor hurts a difference
    return np.array([1.0 if r["eta"] is None else r["eta"] for r in eps], dtype=np.float64)


def report(
    doc: dict[str, Any],
    policy: str,
    floor: str = "naive_nnpw",
    caps: tuple[int, int, int] | None = None,
) -> dict[str, Any]:
    if policy not in doc["policies"]:
        raise SystemExit(f"error: {policy!r} did not run in this suite: {doc['policies']}")
    online = [p for p in doc["policies"] if p in ONLINE and p != policy]
    if not online:
        raise SystemExit(f"error: no online policy ran: choose from {list(ONLINE)}")
    core = {}
    if WORLDS.exists():
        core = {w["name"]: w["outside_core"] for w in json.loads(WORLDS.read_text())["worlds"]}
    rows = []
    for world in doc["scenarios"]:
        mine = _eta(doc, world, policy)
        best = max(online, key=lambda p: float(_eta(doc, world, p).mean()))
        row = {
            "world": world,
            "eta": float(mine.mean()),
            "best_online": best,
            "best_online_eta": float(_eta(doc, world, best).mean()),
            "minus_best": mean_ci(list(mine - _eta(doc, world, best))),
            "outside_core": core.get(world, []),
        }
        if floor in doc["policies"]:
            row["minus_floor"] = mean_ci(list(mine - _eta(doc, world, floor)))
        rows.append(row)
    d = np.array([r["minus_best"]["mean"] for r in rows])
    below_floor = [
        r["world"] for r in rows if "minus_floor" in r and r["minus_floor"]["ci95_high"] < 0
    ]
    groups = {
        "all": rows,
        "inside_core": [r for r in rows if not r["outside_core"]],
        "outside_core": [r for r in rows if r["outside_core"]],
    }
    if caps is not None:  # a policy trained on the suite's ranges up to caps (M, N, horizon)
        fields = {w["name"]: w["fields"] for w in json.loads(WORLDS.read_text())["worlds"]}

        def beyond(r: dict[str, Any]) -> bool:
            f = fields[r["world"]]
            return bool(
                f["num_patients"] > caps[0] or f["num_drones"] > caps[1] or f["horizon"] > caps[2]
            )

        groups["within_caps"] = [r for r in rows if not beyond(r)]
        groups["beyond_caps"] = [r for r in rows if beyond(r)]
    summary = {}
    for name, rs in groups.items():
        x = np.array([r["minus_best"]["mean"] for r in rs])
        summary[name] = {
            "worlds": len(rs),
            "median_minus_best": float(np.median(x)) if len(x) else None,
            "share_within_0.02": float((x >= -0.02).mean()) if len(x) else None,
        }
    targets = {
        ">= best online - 0.02 on >= 90 % of worlds": bool((d >= -0.02).mean() >= 0.9),
        f"never below {floor}": not below_floor if floor in doc["policies"] else None,
        "median difference > 0": bool(np.median(d) > 0),
    }
    return {
        "policy": policy,
        "online": online,
        "episodes": doc["episodes"],
        "seed": doc["seed"],
        "worlds": rows,
        "summary": summary,
        "below_floor": below_floor,
        "targets": targets,
    }


def markdown(rep: dict[str, Any]) -> str:
    lines = [
        f"`{rep['policy']}` − the best online planner per world ({rep['episodes']} episodes "
        f"each, seeds {rep['seed']}+, paired 95 % CI)",
        "",
        "| world | η | best online | its η | difference | outside the training ranges |",
        "|---|---:|---|---:|---:|---|",
    ]
    for r in sorted(rep["worlds"], key=lambda r: r["minus_best"]["mean"]):
        m = r["minus_best"]
        half = (m["ci95_high"] - m["ci95_low"]) / 2
        lines.append(
            f"| {r['world']} | {r['eta']:.3f} | {r['best_online']} | {r['best_online_eta']:.3f}"
            f" | {m['mean']:+.3f} ± {half:.3f} | {', '.join(r['outside_core']) or '—'} |"
        )
    lines.append("")
    for name, s in rep["summary"].items():
        if s["worlds"]:
            lines.append(
                f"- {name}: {s['worlds']} worlds, median difference "
                f"{s['median_minus_best']:+.3f}, within 0.02 on {s['share_within_0.02']:.0%}"
            )
    for target, met in rep["targets"].items():
        lines.append(
            f"- target {target}: {'met' if met else 'not met' if met is not None else 'n/a'}"
        )
    return "\n".join(lines)


def figure(rep: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(rep["worlds"], key=lambda r: r["minus_best"]["mean"])
    y = np.array([r["minus_best"]["mean"] for r in rows])
    lo = y - np.array([r["minus_best"]["ci95_low"] for r in rows])
    hi = np.array([r["minus_best"]["ci95_high"] for r in rows]) - y
    out = np.array([bool(r["outside_core"]) for r in rows])
    fig, (ax, hx) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 1]})
    x = np.arange(len(rows))
    for mask, colour, label in (
        (~out, "tab:blue", "inside the training ranges (N, M, map, timer, interval)"),
        (out, "tab:orange", "outside them"),
    ):
        ax.errorbar(x[mask], y[mask], yerr=[lo[mask], hi[mask]], fmt="o", ms=3, color=colour,
                    label=label, capsize=2)  # fmt: skip
    ax.axhline(0.0, color="k", lw=0.8)
    ax.axhline(-0.02, color="k", lw=0.8, ls="--")
    ax.set_xlabel("world (sorted by the difference)")
    ax.set_ylabel(f"η {rep['policy']} − best online planner")
    ax.legend(fontsize=8, loc="lower right")
    hx.hist(y, bins=15, orientation="horizontal", color="tab:gray")
    hx.axhline(0.0, color="k", lw=0.8)
    hx.set_xlabel("worlds")
    among = (
        "every online planner"
        if set(rep["online"]) >= set(ONLINE) - {rep["policy"]}
        else "the best of " + ", ".join(rep["online"])
    )
    import textwrap  # a long list of planners wraps rather than running off the figure

    title = f"random suite: {len(rows)} worlds, {rep['episodes']} episodes each; against {among}"
    fig.suptitle("\n".join(textwrap.wrap(title, 110)), fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("suite_json", type=Path)
    ap.add_argument("--policy", default="ceda")
    ap.add_argument("--floor", default="naive_nnpw")
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--caps",
        default=None,
        help="M,N,HORIZON: also split the worlds at these caps (a policy trained on the "
        "suite's ranges up to them, as ceda-plan: 48,12,900)",
    )
    a = ap.parse_args()
    caps = None
    if a.caps:
        try:
            m, n, h = (int(x) for x in a.caps.split(","))
        except ValueError:
            msg = f"error: --caps {a.caps!r} must be three integers M,N,HORIZON"
            raise SystemExit(msg) from None
        caps = (m, n, h)
    try:
        doc = json.loads(a.suite_json.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"error: cannot read {str(a.suite_json)!r}: {exc}") from None
    if doc.get("suite") != "random":
        raise SystemExit(f"error: {str(a.suite_json)!r} is not a `--suite random` result")
    rep = report(doc, a.policy, a.floor, caps)
    print(markdown(rep))
    if a.figure:
        figure(rep, a.figure)
    if a.json:
        rep["command"] = " ".join(sys.argv)
        write_text_atomic(a.json, json.dumps(rep, indent=1) + "\n")


if __name__ == "__main__":
    main()
