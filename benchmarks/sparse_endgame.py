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
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import SCENARIOS, EnvConfig, from_dict, write_text_atomic
from ceda.env.core import VecDroneDeliveryEnv
from ceda.env.types import PatientStatus

LAST_SPAWN = 720  # n_init 2, then one every 120 steps: the 8th patient spawns at 720


def endgame(policy_name: str, episodes: int, seed: int) -> dict[str, Any]:
    import torch

    from ceda.policies.resolve import resolve_policy

    torch.set_num_threads(1)
    cfg = from_dict(EnvConfig, SCENARIOS["sparse_patients"])
    policy = resolve_policy(policy_name, cfg, "centralized", ())
    seeds = [seed + i for i in range(episodes)]
    env = VecDroneDeliveryEnv(episodes, cfg, seed=seeds, autoreset=False)
    policy.reset(env)
    obs, zones = env.observations, np.asarray(env.zones)
    done = np.zeros(episodes, bool)
    dist = np.full(episodes, np.nan)
    battery = np.full(episodes, np.nan)
    while not done.all():
        res = env.step(policy.act(obs, env))
        obs, s = res.obs, env.state
        at = (s.t == LAST_SPAWN) & ~done
        dist[at] = np.abs(s.pos[at] - zones[None]).sum(-1).mean(-1)
        battery[at] = s.battery[at].mean(-1)
        done |= res.info["episode_done"]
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
        cmd = (
            f"python benchmarks/sparse_endgame.py --policies {a.policies} "
            f"--episodes {a.episodes} --seed {a.seed} --out {a.out}"
        )
        payload = {"command": cmd, "rows": rows}
        write_text_atomic(Path(a.out), json.dumps(payload, indent=1) + "\n")


if __name__ == "__main__":
    main()
