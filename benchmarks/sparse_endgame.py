"""Where the fleet waits when `sparse_patients`' last patient appears (model card).

`sparse_patients` spawns its last patient at t = 720 of an 800-step horizon, so whether it
is served depends on where the drones are waiting then and on the battery left. For each
policy: the share of episodes that miss a patient, the mean Manhattan distance of the
drones to their own landing zones at t = 720, the battery left then, and the episodes
whose fleet had already landed.

    python benchmarks/sparse_endgame.py --policies ceda,vrp --episodes 100 --seed 0 \
        --out docs/results/sparse_endgame.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import SCENARIOS, EnvConfig, from_dict, write_text_atomic
from ceda.env.types import PatientStatus
from ceda.experiments.evaluate import rollout

LAST_SPAWN = 720  # n_init 2, then one every 120 steps: the 8th patient spawns at 720


def endgame(policy_name: str, episodes: int, seed: int) -> dict[str, Any]:
    import torch

    from ceda.policies.resolve import resolve_policy

    torch.set_num_threads(1)
    cfg = from_dict(EnvConfig, SCENARIOS["sparse_patients"])
    policy = resolve_policy(policy_name, cfg, "centralized", ())
    zones = np.asarray(cfg.zones)
    dist = np.full(episodes, np.nan)
    battery = np.full(episodes, np.nan)
    for env, _, done in rollout(policy, cfg, episodes, seed):
        s = env.state
        at = (s.t == LAST_SPAWN) & ~done
        dist[at] = np.abs(s.pos[at] - zones[None]).sum(-1).mean(-1)
        battery[at] = s.battery[at].mean(-1)
    missed = (env.state.status == int(PatientStatus.ACTIVE)) | (
        env.state.status == int(PatientStatus.EXPIRED)
    )
    return {
        "episodes_missing_a_patient": float(missed.any(1).mean()),
        "mean_distance_to_own_zone_at_720": float(np.nanmean(dist)),
        "mean_battery_at_720": float(np.nanmean(battery)),
        "landed_before_720": float(np.isnan(dist).mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", default="ceda,vrp")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    rows = {p: endgame(p, a.episodes, a.seed) for p in a.policies.split(",")}
    for p, r in rows.items():
        print(p, " ".join(f"{k} {v:.3f}" for k, v in r.items()))
    if a.out:
        payload = {"command": "python " + " ".join(sys.argv), "rows": rows}
        write_text_atomic(Path(a.out), json.dumps(payload, indent=1) + "\n")


if __name__ == "__main__":
    main()
