"""Where a token-set CEDA's airborne time goes, by the kind of choice it flies (model card).

For each airborne drone-step of the episodes: the kind of choice being flown (serve a
patient, hold, fly to or wait at a staging cell, land or go home), whether a patient was
active at that step, and whether the drone was in a wind cell (three times the drain).
Totals are per episode.

    python benchmarks/choice_steps.py --policy ceda --scenario surge --episodes 25 --seed 0 \
        --out docs/results/choice_steps_surge.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ceda.config import SCENARIOS, EnvConfig, from_dict, write_text_atomic
from ceda.env.types import PatientStatus
from ceda.experiments.evaluate import rollout

KINDS = ("serve", "hold", "stage", "land or home")


def choice_steps(policy_name: str, scenario: str, episodes: int, seed: int) -> dict:
    import torch

    from ceda.agents.set_policy import SetPolicy
    from ceda.policies.resolve import resolve_policy

    torch.set_num_threads(1)
    cfg = from_dict(EnvConfig, SCENARIOS[scenario])
    policy = resolve_policy(policy_name, cfg, "centralized", ())
    if not isinstance(policy, SetPolicy):
        raise SystemExit(f"--policy {policy_name!r} is not a token-set CEDA network")
    r = cfg.view_radius
    steps = {name: np.zeros(3) for name in KINDS}  # all, with a patient active, in wind
    w = np.arange(episodes)[:, None]
    for env, _, done in rollout(policy, cfg, episodes, seed):
        s, space, choice = env.state, policy.space, policy.choice  # the choice just flown
        assert space is not None
        airborne = ~done[:, None] & ~s.landed
        active = (s.status == int(PatientStatus.ACTIVE)).any(1)[:, None] & airborne
        wind = s.wind[w, s.pos[..., 1] + r, s.pos[..., 0] + r]
        kind = np.select(
            [choice < space.m, choice == space.hold, choice < space.land], [0, 1, 2], 3
        )
        for i, name in enumerate(KINDS):
            sel = airborne & (kind == i)
            steps[name] += [sel.sum(), (sel & active).sum(), (sel & wind).sum()]
    return {
        name: {
            "drone_steps": float(v[0] / episodes),
            "with_a_patient_active": float(v[1] / episodes),
            "in_wind": float(v[2] / episodes),
        }
        for name, v in steps.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="ceda")
    ap.add_argument("--scenario", default="surge")
    ap.add_argument("--episodes", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    rows = choice_steps(a.policy, a.scenario, a.episodes, a.seed)
    for name, v in rows.items():
        print(f"{name:13s} " + " ".join(f"{k} {x:7.1f}" for k, x in v.items()))
    if a.out:
        payload = {"command": "python " + " ".join(sys.argv), "per_episode": rows}
        write_text_atomic(Path(a.out), json.dumps(payload, indent=1) + "\n")


if __name__ == "__main__":
    main()
