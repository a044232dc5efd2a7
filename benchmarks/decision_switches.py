"""How often does a target-choice policy change its mind? (docs/model-card.md, step 4)

Flies a checkpoint of the ``targets`` action space greedily on ``baseline`` with its
choices re-made every step (the clock disabled) and held between events (as trained), and
reports η and the share of airborne drone-steps on which a drone's choice differs from its
choice one step earlier.

    python benchmarks/decision_switches.py [--policy ceda] [--episodes 20]
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from ceda.config import EnvConfig
from ceda.experiments.evaluate import run_episodes
from ceda.policies.resolve import resolve_policy


class Counting:
    """The policy, with every drone's choice compared to its previous one."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.name = policy, policy.name
        self.prev: np.ndarray | None = None
        self.switches = self.steps = 0

    def reset(self, env: Any, worlds: np.ndarray | None = None) -> None:
        self.policy.reset(env, worlds)

    def act(self, obs: np.ndarray, env: Any) -> np.ndarray:
        choice = self.policy.decide(obs, env)
        air = ~env.state.landed
        if self.prev is not None and self.prev.shape == choice.shape:
            self.switches += int(((choice != self.prev) & air).sum())
        self.steps += int(air.sum())
        self.prev = choice
        return self.policy.execute(choice, env)


def fly(policy_spec: str, episodes: int, every_step: bool) -> tuple[float, float]:
    cfg = EnvConfig.scenario("baseline")
    pol = resolve_policy(policy_spec, cfg)
    if every_step:
        pol._clock = None  # type: ignore[attr-defined]  # re-decide at every step
    counting = Counting(pol)
    records = run_episodes(counting, cfg, episodes, seed=0)
    eta = float(np.mean([r["eta"] for r in records]))
    return eta, counting.switches / max(counting.steps, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="ceda")
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args()
    for label, every in (("held between events (as trained)", False), ("every step", True)):
        eta, rate = fly(args.policy, args.episodes, every)
        print(f"{label:34s} eta {eta:.3f}  choice changes on {100 * rate:.1f} % of steps")


if __name__ == "__main__":
    main()
