"""The shipped CEDA policies (``--policy ceda``, ``ceda-targets``): they load safely and
still do their job.

A change to the environment, the observation layout or the target executor that breaks
the trained policy fails here, on a handful of fixed ``baseline`` seeds.
"""

from __future__ import annotations

import pytest

from ceda.agents.checkpoint import load_checkpoint
from ceda.config import EnvConfig
from ceda.errors import CedaError
from ceda.experiments.evaluate import run_episodes
from ceda.experiments.stats import summarize
from ceda.policies.resolve import SHIPPED, resolve_policy, shipped_checkpoint

SEEDS = 8  # baseline episodes 0..7


@pytest.mark.parametrize("name", ["ceda", "ceda-targets", "ceda-plan"])
def test_the_shipped_checkpoints_are_small_and_load_with_weights_only(name):
    path = shipped_checkpoint(name)
    assert path == SHIPPED[name] and path.stat().st_size < 5 * 2**20
    data = load_checkpoint(path)  # torch.load(weights_only=True) inside
    if name in ("ceda", "ceda-plan"):
        assert data["kind"] == "set"
        assert data.get("planner", "") == ("smart_nnpw+relocate" if name == "ceda-plan" else "")
    else:
        assert data["config"]["action_space"] == "targets"
        assert data["signature"]["num_actions"] == EnvConfig().num_patients + 2


@pytest.mark.parametrize("execution", ["centralized", "decentralized"])
@pytest.mark.parametrize("name", ["ceda", "ceda-targets", "ceda-plan"])
def test_the_shipped_policies_still_deliver_and_land(name, execution):
    cfg = EnvConfig.scenario("baseline")
    policy = resolve_policy(name, cfg, execution)
    s = summarize(run_episodes(policy, cfg, SEEDS, seed=0))
    # measured on these seeds (docs/model-card.md): ceda-targets η 0.96, 7.75 delivered,
    # every episode landed, both execution modes; ceda (token-set) higher
    assert s["eta"]["mean"] >= 0.8
    assert s["delivered"]["mean"] >= 6.0
    assert s["landed_all"]["mean"] >= 0.75
    assert s["obstacle_collisions"]["mean"] == 0 and s["drone_collisions"]["mean"] == 0


@pytest.mark.parametrize("name", ["ceda", "ceda-targets"])
def test_the_shipped_networks_beat_random_choices(name):
    # what the learning adds. Since drones start on start cells (SPEC §1, 2026-12-15) the
    # target executor alone does most of the work on `baseline` (seeds 0..7: 0.939 vs
    # 0.938); the choices matter where patients crowd in: dense_patients, validation seeds
    # 100000..100015: ceda-targets 0.961 vs random targets 0.803
    cfg = EnvConfig.scenario("dense_patients")
    learned = summarize(run_episodes(resolve_policy(name, cfg), cfg, SEEDS, seed=0))
    chance = summarize(run_episodes(resolve_policy("random_targets", cfg), cfg, SEEDS, seed=0))
    assert learned["eta"]["mean"] > chance["eta"]["mean"] + 0.08


def test_a_world_the_fixed_slot_policy_does_not_fit_is_refused_by_name():
    with pytest.raises(CedaError, match="num_patients: checkpoint has 8, config needs 5"):
        resolve_policy("ceda-targets", EnvConfig.scenario("baseline", num_patients=5))


def test_the_shipped_set_policy_plays_any_fleet():
    for scenario in ("baseline", "wide_area"):  # N = 2, M = 8 and N = 6, M = 24
        policy = resolve_policy("ceda", EnvConfig.scenario(scenario), "decentralized")
        assert policy.name == "ceda[decentralized]"
    # a world neither suite has: M = 5 (the fixed-slot network refuses it, above)
    cfg = EnvConfig.scenario("baseline", num_patients=5)
    s = summarize(run_episodes(resolve_policy("ceda", cfg), cfg, 2, seed=0))
    assert s["landed_all"]["mean"] == 1.0


def test_the_shipped_set_policy_beats_the_schedulers_where_positioning_matters():
    # golden_hour on validation seeds 100000-100007 (never reported): measured when shipped,
    # ceda above smart_nnpw (docs/ceda-set.md reports 0.878 vs 0.793 on seeds 0-99)
    cfg = EnvConfig.scenario("golden_hour")
    ours = summarize(run_episodes(resolve_policy("ceda", cfg), cfg, 8, seed=100_000))
    theirs = summarize(run_episodes(resolve_policy("smart_nnpw", cfg), cfg, 8, seed=100_000))
    assert ours["eta"]["mean"] >= theirs["eta"]["mean"]
    assert ours["drone_collisions"]["mean"] == 0


def test_the_shipped_primitive_move_network_loads_and_flies_without_collisions():
    """``ceda-paper``: the paper's algorithm on primitive moves (guided preset). Measured
    when shipped (docs/model-card.md, "ceda-paper"); here: it loads with weights_only, its
    signature names the guidance extras, and on baseline seeds 0..7 it delivers and no
    two drones ever collide (the give-way mask makes that a rule, not luck)."""
    path = shipped_checkpoint("ceda-paper")
    assert path.stat().st_size < 5 * 2**20
    data = load_checkpoint(path)
    assert data["config"]["action_space"] == "primitive"
    assert data["signature"]["obs_features"] == "guidance"
    assert data["config"]["give_way"] and data["config"]["no_reversal"]
    cfg = EnvConfig.scenario("baseline")
    chance = summarize(run_episodes(resolve_policy("random", cfg), cfg, SEEDS, seed=0))
    for execution in ("centralized", "decentralized"):
        s = summarize(run_episodes(resolve_policy("ceda-paper", cfg, execution), cfg, SEEDS, 0))
        assert s["drone_collisions"]["mean"] == 0 and s["obstacle_collisions"]["mean"] == 0
        assert s["eta"]["mean"] > chance["eta"]["mean"] + 0.2
        assert s["delivered"]["mean"] >= 3.0
