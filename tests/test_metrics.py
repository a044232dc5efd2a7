from __future__ import annotations

import numpy as np
import pytest

from ceda.env import METRIC_KEYS, PatientStatus, VecDroneDeliveryEnv
from ceda.env.metrics import episode_record, jain_index
from ceda.experiments.stats import mean_ci, summarize
from tests.conftest import quiet_config


def test_jain_index():
    assert jain_index([1.0, 1.0, 1.0]) == pytest.approx(1.0)
    assert jain_index([1.0, 0.0, 0.0]) == pytest.approx(1 / 3)
    assert jain_index([0.0, 0.0]) == 1.0
    assert jain_index([]) is None


def test_record_counts_classes_and_roster_rule():
    cfg = quiet_config(num_patients=4, n_init=0)
    env = VecDroneDeliveryEnv(1, cfg, seed=0, autoreset=False)
    s = env.state
    s.status[0] = [
        PatientStatus.DELIVERED,
        PatientStatus.EXPIRED,
        PatientStatus.ACTIVE,
        PatientStatus.PENDING,
    ]
    s.weight[0] = [3, 2, 1, 1]
    s.roster.triage[0] = [1, 2, 1, 3]  # the pending patient counts at its triage, 3
    s.delivered_step[0, 0] = 40
    s.roster.spawn_step[0, 0] = 10
    s.delivered_survival[0, 0] = 0.5
    s.t[0] = 100
    rec = episode_record(cfg, s, 0)
    assert tuple(rec) == METRIC_KEYS
    assert (rec["delivered"], rec["unserved"], rec["spawned"]) == (1, 3, 3)
    assert (rec["delivered_w3"], rec["unserved_w3"], rec["unserved_w2"], rec["unserved_w1"]) == (
        1,
        1,
        1,
        1,
    )
    assert rec["eta"] == pytest.approx(3 / 9)
    assert rec["utilization"] == 0.25
    assert rec["objective"] == pytest.approx(0.5 * 0.25 + 0.5 * 3 / 9)
    assert rec["high_acuity_rate"] == 0.5
    assert rec["mean_latency"] == 30
    assert rec["mean_survival_at_delivery"] == 0.5
    assert rec["jain_fairness"] == pytest.approx(jain_index([0.0, 0.0, 0.5]))


def test_mean_ci_and_summary():
    s = mean_ci([1.0, 2.0, 3.0, None])
    assert s["mean"] == 2.0 and s["n"] == 3
    assert s["ci95_low"] == pytest.approx(2 - 4.302653 / np.sqrt(3), rel=1e-5)
    recs = [{"a": 1.0, "landed": [1.0, 0.0]}, {"a": 3.0, "landed": [1.0, 1.0]}]
    out = summarize(recs)
    assert out["a"]["mean"] == 2.0 and out["landed[1]"]["mean"] == 0.5
