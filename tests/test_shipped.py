"""The shipped CEDA policy (``--policy ceda``): it loads safely and still does its job.

A change to the environment, the observation layout or the target executor that breaks
the trained policy fails here, on a handful of fixed ``baseline`` seeds.
"""

from __future__ import annotations

import numpy as np
import pytest

from ceda.agents.checkpoint import load_checkpoint
from ceda.config import EnvConfig
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize
from ceda.policies.resolve import SHIPPED, resolve_policy, shipped_checkpoint

SEEDS = 8  # baseline episodes 0..7


def test_the_shipped_checkpoint_is_small_and_loads_with_weights_only():
    path = shipped_checkpoint("ceda")
    assert path == SHIPPED["ceda"] and path.stat().st_size < 5 * 2**20
    data = load_checkpoint(path)  # torch.load(weights_only=True) inside
    assert data["config"]["action_space"] == "targets"
    assert data["signature"]["num_actions"] == EnvConfig().num_patients + 2


@pytest.mark.parametrize("execution", ["centralized", "decentralized"])
def test_the_shipped_policy_still_delivers_and_lands(execution):
    cfg = EnvConfig.scenario("baseline")
    policy = resolve_policy("ceda", cfg, execution)
    s = summarize(run_episodes(policy, cfg, SEEDS, seed=0))
    # measured on these seeds when the policy was shipped (docs/model-card.md): η 0.9+,
    # every episode landed; the bounds leave room for decentralized message loss
    assert s["eta"]["mean"] >= 0.8
    assert s["delivered"]["mean"] >= 6.0
    assert s["landed_all"]["mean"] >= 0.75
    assert s["obstacle_collisions"]["mean"] == 0 and s["drone_collisions"]["mean"] == 0


def test_the_shipped_policy_is_beaten_when_its_triage_input_is_zeroed():
    # the network reads what it should: blinding it to patient timers costs η
    cfg = EnvConfig.scenario("baseline")
    full = summarize(run_episodes(resolve_policy("ceda", cfg), cfg, SEEDS, seed=0))
    blind = resolve_policy("ceda", cfg, "centralized", ("timers",))
    s = summarize(run_episodes(blind, cfg, SEEDS, seed=0))
    assert np.isfinite(s["eta"]["mean"])
    assert s["eta"]["mean"] < full["eta"]["mean"]


def test_a_world_the_shipped_policy_does_not_fit_is_refused_by_name():
    with pytest.raises(CedaError, match="num_patients: checkpoint has 8, config needs 5"):
        resolve_policy("ceda", EnvConfig.scenario("baseline", num_patients=5))
