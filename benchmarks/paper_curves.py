"""Learning curves of primitive-move runs next to the paper's (paper Fig. 4–5 style).

Reads each run's ``episodes.csv`` (and ``eval.csv`` for the greedy evaluations on
validation seeds) and draws eight panels against the episode index: reward, landing
rates, delivered vs unserved, per-class unserved, steps, battery, training-episode η and
greedy η. The paper's reported values (§5.2, its Fig. 4–5 text) are drawn as grey bands
over the episodes the paper states them for, so a reader sees at once where a run stands.

    python benchmarks/paper_curves.py RUN [RUN ...] [--labels a,b] [--window 100]
        [--out docs/figures/paper_curves.png] [--json docs/results/paper_curves.json]

The JSON holds, per run, the moving means at every 500th episode: the numbers the docs quote.
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import numpy as np

from ceda.config import write_bytes_atomic, write_text_atomic
from ceda.experiments.curves import moving_mean, read_csv

# (panel key, title, columns drawn, paper band: (first episode, last episode, low, high))
PANELS: tuple[tuple[str, str, tuple[str, ...], tuple[float, float, float, float] | None], ...] = (
    ("reward", "episode reward (sum over drones)", ("reward",), None),
    ("landing", "landing rate", ("landed_all", "landed_0", "landed_1"), (2000, 12000, 0.9, 1.0)),
    (
        "delivered",
        "delivered (solid) / unserved (dashed)",
        ("delivered", "unserved"),
        (11000, 12000, 6.0, 7.0),
    ),
    (
        "unserved_class",
        "unserved per class (W1, W2, W3)",
        ("unserved_w1", "unserved_w2", "unserved_w3"),
        None,
    ),
    ("steps", "steps per episode", ("steps",), (6000, 12000, 450, 500)),
    (
        "battery",
        "battery left (drone 0, drone 1)",
        ("battery_0", "battery_1"),
        (6000, 12000, 52, 58),
    ),
    ("eta", "η of training episodes (ε-greedy)", ("eta",), (8000, 12000, 0.80, 0.85)),
    ("greedy", "greedy η, validation seeds (95 % CI)", ("eta_mean",), (8000, 12000, 0.80, 0.85)),
)
PAPER_NOTE = (
    "grey: the paper's reported ranges (§5.2: landing > 90 % after episode 2 000, 6–7 "
    "delivered at the end, 450–500 steps and 52–58 battery from episode 6 000, η 0.80–0.85 "
    "from episode 8 000)"
)


def milestones(ep: dict[str, np.ndarray], window: int, every: int = 500) -> dict:
    """Moving means of the quoted columns at every ``every``-th finished episode."""
    cols = ("eta", "delivered", "unserved_w3", "landed_all", "steps", "battery_0", "reward")
    n = ep["episode"].size
    out: dict[str, dict[str, float]] = {}
    for k in range(every, n + 1, every):
        out[str(k)] = {c: float(moving_mean(ep[c], window)[k - 1]) for c in cols if c in ep}
    return out


def draw(runs: list[Path], labels: list[str], window: int, out: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(18, 7.5), constrained_layout=True)
    summary: dict[str, dict] = {}
    for r, (run, label) in enumerate(zip(runs, labels)):
        ep = read_csv(run / "episodes.csv")
        ev = read_csv(run / "eval.csv") if (run / "eval.csv").exists() else {}
        x = np.arange(1, ep["episode"].size + 1)
        wall = float(ep["wall_s"][-1]) if "wall_s" in ep and ep["wall_s"].size else float("nan")
        summary[label] = {
            "run": str(run),
            "episodes": int(x.size),
            "env_steps": int(ep["env_steps"][-1]) if x.size else 0,
            "wall_s": wall,
            "moving_means": milestones(ep, window),
            "greedy": {
                str(int(e)): float(v) for e, v in zip(ev.get("episode", []), ev.get("eta_mean", []))
            },
        }
        for ax, (key, _title, cols, _band) in zip(axes.flat, PANELS):
            for c, col in enumerate(cols):
                style = dict(color=f"C{r}", lw=1.4, alpha=1.0 - 0.3 * c)
                if key == "delivered" and c == 1:
                    style["ls"] = "--"
                if key == "greedy":
                    if ev:
                        lo, hi = ev["eta_ci95_low"], ev["eta_ci95_high"]
                        m = ev["eta_mean"]
                        ax.errorbar(
                            ev["episode"],
                            m,
                            yerr=[m - lo, hi - m],
                            color=f"C{r}",
                            marker="o",
                            ms=3,
                            lw=1,
                            capsize=2,
                            label=label,
                        )
                    continue
                if col in ep:
                    lab = label if c == 0 else None
                    ax.plot(x, moving_mean(ep[col], window), label=lab, **style)
    for ax, (_key, title, _cols, band) in zip(axes.flat, PANELS):
        if band is not None:
            ax.fill_between(
                [band[0], band[1]], band[2], band[3], color="0.6", alpha=0.35, lw=0, label="paper"
            )
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("finished episodes")
        ax.set_xlim(0, 12_000)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    axes.flat[-1].legend(fontsize=8)
    fig.suptitle(
        f"primitive-move CEDA, moving means of {window} episodes\n{PAPER_NOTE}", fontsize=10
    )
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    write_bytes_atomic(out, buf.getvalue())
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="ceda train run folders")
    ap.add_argument("--labels", default="", help="comma-separated names (default: folder names)")
    ap.add_argument("--window", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("docs/figures/paper_curves.png"))
    ap.add_argument("--json", type=Path, default=Path("docs/results/paper_curves.json"))
    args = ap.parse_args()
    labels = args.labels.split(",") if args.labels else [r.name for r in args.runs]
    if len(labels) != len(args.runs):
        ap.error(f"--labels has {len(labels)} names for {len(args.runs)} runs")
    for run in args.runs:
        if not (run / "episodes.csv").is_file():
            ap.error(f"{str(run)!r} has no episodes.csv: is it a `ceda train` run folder?")
    summary = draw(args.runs, labels, args.window, args.out)
    write_text_atomic(args.json, json.dumps(summary, indent=2) + "\n")
    print(f"wrote {args.out} and {args.json}")


if __name__ == "__main__":
    main()
