"""The defects issue 25 (item 3) found in the schedulers and planners, each pinned by a
calibration-seed episode (seeds >= 1000, never reported) on which the code before the
fix failed: a collision, an invalid landing or an empty battery."""

from __future__ import annotations

import numpy as np
import pytest

from ceda import EnvConfig, VecDroneDeliveryEnv
from ceda.experiments.evaluate import run_episodes
from ceda.policies import make_policy
from ceda.policies.relocation import hazard_reserve
from ceda.policies.schedulers import MARGIN, SmartScheduler


def _episode(name: str, scenario: str, seed: int) -> dict:
    cfg = EnvConfig.scenario(scenario)
    return run_episodes(make_policy(name), cfg, 1, seed=seed, num_envs=1)[0]


# (a) a drone in a wind or low-signal cell may fail its move: following it into the cell
# it leaves collides (1012: a later drone followed; 1029: drone 0 followed, which the
# give-way skipped, as the first drone has the way)
@pytest.mark.parametrize("scenario, seed", [("wide_area", 1012), ("dense_patients", 1029)])
def test_no_drone_follows_another_out_of_a_hazard(scenario, seed):
    record = _episode("slf", scenario, seed)
    assert record["drone_collisions"] == 0


# (b) a claimed patient that spawns on its drone's cell: the drone stepped off by LAND,
# which the world counts as an invalid landing
@pytest.mark.parametrize(
    "name, scenario, seed",
    [("smart_nnpw", "incident_clusters", 1005), ("smart_edf", "golden_hour", 1045),
     ("pds", "incident_clusters", 1031), ("smart_edf", "baseline", 1092)],
)  # fmt: skip
def test_a_patient_spawning_under_its_drone_is_served_without_landing(name, scenario, seed):
    assert _episode(name, scenario, seed)["invalid_landings"] == 0


# (c) the way home was priced on the current hazards; a refresh moved a zone onto it
def test_the_battery_rule_keeps_a_reserve_for_a_hazard_refresh():
    record = _episode("smart_edf", "wide_area", 1007)
    assert min(record["battery"]) > 0.0
    # and the rule fires by exactly that reserve earlier: a drone with a battery just
    # above the old threshold is sent home now
    cfg = EnvConfig.scenario("wide_area")
    env = VecDroneDeliveryEnv(1, cfg, seed=1000, autoreset=False)
    policy = SmartScheduler("edf")
    policy.act(env.observations, env)
    assert not policy._returning.any()
    energy = policy._follower.values("energy", np.zeros(1, np.int64), np.zeros(1, np.int64),
                                     np.array([env.state.pos[0, 0, 1] * cfg.width
                                               + env.state.pos[0, 0, 0]]))  # fmt: skip
    env.state.battery[0, 0] = policy.safety * energy[0] + MARGIN + 0.5 * hazard_reserve(cfg)
    policy.act(env.observations, env)
    assert policy._returning[0, 0] and not policy._returning[0, 1:].any()


# (d) with waiting cells as extra target slots, the claims read the patients' own slots
@pytest.mark.parametrize("rule", ["edf", "nnpw", "slf", "pds"])
def test_claims_are_the_same_with_and_without_waiting_slots(rule):
    cfg = EnvConfig.scenario("incident_clusters")
    claims = []
    for relocate in ("none", "demand"):
        env = VecDroneDeliveryEnv(4, cfg, seed=[1000, 1001, 1002, 1003], autoreset=False)
        policy = SmartScheduler(rule, relocate=relocate)
        policy.act(env.observations, env)
        claims.append(policy._claims.copy())
    assert (claims[0] >= 0).any()
    np.testing.assert_array_equal(claims[1], claims[0])
