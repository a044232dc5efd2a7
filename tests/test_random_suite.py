"""The random suite (issue 26, part 2): valid worlds inside the documented ranges, the same
on every call, a seed namespace nothing else plays, and reachable from the CLI."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ceda import random_suite as rs
from ceda.config import SUITES, EnvConfig, from_dict
from ceda.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _check_ranges(f: dict, d: rs.RandomWorlds) -> None:
    c = from_dict(EnvConfig, f)  # validates
    assert d.num_drones[0] <= c.num_drones <= d.num_drones[1]
    assert d.num_patients[0] <= c.num_patients <= d.num_patients[1]
    assert d.size[0] <= c.width == c.height <= d.size[1]
    assert d.t_max[0] <= c.t_max <= d.t_max[1]
    assert 1 <= c.spawn_interval <= d.spawn_interval[1]
    assert 0 <= c.n_init <= min(d.n_init[1], c.num_patients)
    assert d.p_fail[0] <= c.p_fail <= d.p_fail[1]
    assert d.battery_capacity[0] <= c.battery_capacity <= d.battery_capacity[1]
    assert c.num_obstacles <= d.obstacle_density[1] * c.width * c.height
    assert d.horizon[0] <= c.horizon <= d.horizon[1]
    # the whole roster arrives with a full timer left before the horizon
    late = c.num_patients - c.n_init
    assert late * c.spawn_interval + c.t_max <= c.horizon


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**63))
def test_every_draw_is_a_valid_world_inside_the_documented_ranges(seed):
    d = rs.RandomWorlds()
    _check_ranges(d.draw(np.random.default_rng(seed)), d)


def test_the_suite_s_worlds_are_the_committed_ones_and_cover_the_ranges():
    """docs/results/random_suite_worlds.json is what users read
    (benchmarks/random_suite_table.py); a change to the draw changes the suite."""
    doc = json.loads((ROOT / "docs/results/random_suite_worlds.json").read_text())
    worlds = [rs.world_fields(k) for k in range(rs.K)]
    assert [w["fields"] for w in doc["worlds"]] == json.loads(json.dumps(worlds))
    assert worlds == [rs.world_fields(k) for k in range(rs.K)]  # the same on every call
    d = rs.RandomWorlds()
    for f in worlds:
        _check_ranges(f, d)
    n = [f["num_drones"] for f in worlds]
    m = [f["num_patients"] for f in worlds]
    assert min(n) == 1 and max(n) >= 15  # the fleet range is met at both ends
    assert min(m) <= 6 and max(m) >= 100
    layouts = {f.get("spawn_layout", "uniform") for f in worlds}
    assert layouts == {"uniform", "clusters"}


def test_the_suite_s_seeds_are_a_namespace_no_training_or_validation_episode_plays():
    from ceda.agents.set_train import SetTrainConfig

    cfg = SetTrainConfig()
    # ceda train-set: 10^9 + 10^6 seed + 10^3 round + i, rounds and worlds per round < 1000
    assert cfg.rounds < 1000 and cfg.num_envs < 1000
    largest_training = 10**9 + 10**6 * 999 + 10**3 * 999 + 999
    assert largest_training < rs.EPISODE_SEEDS
    # validation 100 000 + i, the reported suites 0-99: both far below
    assert cfg.eval_seed + 10**6 < 10**9 < rs.EPISODE_SEEDS
    # the library runs of ceda.marl train from 10^9 + 10^6 seed too
    pytest.importorskip("benchmarl", reason="the [marl] extra is not installed")
    from ceda.marl.benchmarl_task import TRAINING_SEEDS

    assert TRAINING_SEEDS + 10**6 * 999 + 10**6 < rs.EPISODE_SEEDS


def test_the_suite_s_worlds_are_named_scenarios():
    assert SUITES["random"] == rs.NAMES and len(rs.NAMES) == rs.K
    c = EnvConfig.scenario("random_07", t_max=33)
    assert c.t_max == 33
    assert c.num_drones == rs.world_fields(7)["num_drones"]
    with pytest.raises(ConfigError, match=r"random_00 \.\.\. random_59 \(the random suite\)"):
        EnvConfig.scenario("random_60")
    with pytest.raises(ConfigError, match=r"random suite world 60 does not exist: choose 0\.\.59"):
        rs.world_fields(60)


def test_evaluate_plays_the_random_suite_on_its_own_seeds(tmp_path):
    from typer.testing import CliRunner

    from ceda.cli.main import app

    out = tmp_path / "r.json"
    res = CliRunner().invoke(
        app,
        [
            "evaluate", "--suite", "random", "--only", "random_04,random_44", "--compare",
            "smart_edf,naive_nnpw", "--episodes", "2", "--json", str(out),
            "--cache", str(tmp_path / "cache"),
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["seed"] == rs.EPISODE_SEEDS
    assert doc["scenarios"] == ["random_04", "random_44"]
    assert len(doc["results"]["random_04"]["smart_edf"]["episodes"]) == 2

    # the report: per world, the policy minus the best online planner there (paired)
    spec = importlib.util.spec_from_file_location(
        "random_suite_report", ROOT / "benchmarks" / "random_suite_report.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rep = mod.report(doc, "smart_edf", floor="naive_nnpw")
    for row in rep["worlds"]:
        res = doc["results"][row["world"]]
        mine = np.array([r["eta"] for r in res["smart_edf"]["episodes"]])
        other = np.array([r["eta"] for r in res["naive_nnpw"]["episodes"]])
        assert row["best_online"] == "naive_nnpw"  # the only other online policy
        assert row["minus_best"]["mean"] == pytest.approx(float((mine - other).mean()))
    assert rep["summary"]["all"]["worlds"] == 2
    assert set(rep["targets"]) == {
        ">= best online - 0.02 on >= 90 % of worlds",
        "never below naive_nnpw",
        "median difference > 0",
    }
    with pytest.raises(SystemExit, match="'ceda' did not run"):
        mod.report(doc, "ceda")


def test_a_suite_of_many_worlds_prints_a_row_per_world():
    """60 columns do not fit a terminal: beyond eight scenarios the table turns."""
    from ceda.experiments.suite import rich_table

    doc = json.loads((ROOT / "docs/results/suite_random_partial.json").read_text())
    table = rich_table(doc)
    assert [c.header for c in table.columns] == ["scenario", *doc["policies"]]
    assert table.row_count == rs.K
