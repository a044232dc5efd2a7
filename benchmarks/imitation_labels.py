"""What a DAgger run's labels ask for, and what networks choose on the same decisions
(docs/ceda-plan.md, "what was tried"). Reads the run's ``aggregate.npz`` (made by
``ceda train-imitate``, not committed: rerun the run's command first).

    python benchmarks/imitation_labels.py runs/imitate_v1 \\
        --networks ceda/policies/shipped/ceda.pt,runs/imitate_v1/checkpoint.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ceda.agents.checkpoint import load_checkpoint
from ceda.agents.labels import M_PAD
from ceda.agents.set_network import SetQNetwork
from ceda.agents.set_policy import set_sizes
from ceda.agents.tokens import Tokens


def kinds(choice: np.ndarray, width: int) -> np.ndarray:
    """Patient / hold / stage / plan / land of padded choice indices."""
    tail = choice - M_PAD
    plan = width - M_PAD == 8  # patients, hold, 5 stages, plan, land
    out = np.where(choice < M_PAD, "patient", np.where(tail == 0, "hold", "stage"))
    out = np.where(tail == width - M_PAD - 1, "land", out)
    if plan:
        out = np.where(tail == 6, "plan", out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--networks", default="", help="comma-separated checkpoints")
    ap.add_argument("--last", type=int, default=20_000, help="rows scored (the newest)")
    args = ap.parse_args()
    with np.load(args.run / "aggregate.npz") as z:
        data = {k: z[k] for k in z.files}
    label, width = data["label"], data["label"].shape[1]
    first = kinds(label.argmax(1), width)  # a label set's first choice names its kind
    n = len(label)
    print(f"{n} labelled decisions")
    for k in np.unique(first):
        print(f"  label {k:8s} {np.mean(first == k):6.1%}")
    idx = np.arange(n)[-args.last :]
    batch = {k: torch.from_numpy(v[idx]) for k, v in data.items()}
    for path in filter(None, args.networks.split(",")):
        ck = load_checkpoint(path)
        net = SetQNetwork(**set_sizes(ck, path))
        net.load_state_dict(ck["model"])
        net.eval()
        with torch.no_grad():
            q = net(*(batch[k] for k in Tokens.__dataclass_fields__))
        pick = q.masked_fill(~batch["legal"], -torch.inf).argmax(-1).numpy()
        ok = label[idx, pick]
        print(f"{path}: in the label {ok.mean():.1%} of the newest {len(idx)}")
        for k in np.unique(first[idx]):
            sel = first[idx] == k
            print(f"  where the label is {k:8s} {ok[sel].mean():6.1%} of {int(sel.sum())}")
        chose = kinds(pick, width)
        shares = [f"{k} {np.mean(chose == k):.0%}" for k in np.unique(chose)]
        print("  its choices: " + ", ".join(shares))


if __name__ == "__main__":
    main()
