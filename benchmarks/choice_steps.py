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
from pathlib import Path

import numpy as np

from ceda.config import SCENARIOS, EnvConfig, from_dict, write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.types import PatientStatus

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
    seeds = [seed + i for i in range(episodes)]
    env = VecDroneDeliveryEnv(episodes, cfg, seed=seeds, autoreset=False)
    policy.reset(env)
    obs, r, m, k = env.observations, cfg.view_radius, cfg.num_patients, 5
    done = np.zeros(episodes, bool)
    steps = {name: np.zeros(3) for name in KINDS}  # all, with a patient active, in wind
    w = np.arange(episodes)[:, None]
    while not done.all():
        act = policy.act(obs, env)
        choice = policy.choice.copy()
        res = env.step(act)
        obs, s = res.obs, env.state
        airborne = ~done[:, None] & ~s.landed
        active = np.repeat(
            (s.status == int(PatientStatus.ACTIVE)).any(1)[:, None], s.pos.shape[1], 1
        )
        wind = s.wind[w, s.pos[..., 1] + r, s.pos[..., 0] + r]
        kind = np.select([choice < m, choice == m, choice < m + k + 1], [0, 1, 2], 3)
        for i, name in enumerate(KINDS):
            sel = airborne & (kind == i)
            steps[name] += [sel.sum(), (sel & active).sum(), (sel & wind).sum()]
        done |= res.info["episode_done"]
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
        cmd = (
            f"python benchmarks/choice_steps.py --policy {a.policy} --scenario {a.scenario} "
            f"--episodes {a.episodes} --seed {a.seed} --out {a.out}"
        )
        payload = {"command": cmd, "per_episode": rows}
        write_text_atomic(Path(a.out), json.dumps(payload, indent=1) + "\n")


if __name__ == "__main__":
    main()
