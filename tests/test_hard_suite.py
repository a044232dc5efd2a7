"""The hard suite (issue 15): clustered spawns, the suite registry, and
``ceda evaluate --suite`` (cached jobs, one table, clear errors)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from ceda import ConfigError, EnvConfig
from ceda.cli.main import app
from ceda.config import HARD_SCENARIOS, PAPER_SCENARIOS, SCENARIOS, SUITES, apply_overrides
from ceda.env.generator import cluster_cells, draw_roster, make_obstacle_map
from ceda.experiments.definitions import HARD_POLICIES
from ceda.experiments.suite import calibration, suite_scenarios

runner = CliRunner()


# ---------------------------------------------------------------------- spawn layout


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"spawn_layout": "ring"}, "env.spawn_layout = 'ring' is not allowed: choose one of"),
        ({"num_clusters": 0}, r"env.num_clusters = 0 is out of range: allowed \[1, 64\]"),
        ({"num_clusters": 65}, r"env.num_clusters = 65 is out of range: allowed \[1, 64\]"),
        ({"cluster_radius": -1}, r"env.cluster_radius = -1 is out of range: allowed \[0, 50\]"),
        ({"cluster_radius": 2.5}, "env.cluster_radius = 2.5 must be an integer"),
    ],
)
def test_spawn_layout_errors_name_field_value_and_range(overrides, message):
    with pytest.raises(ConfigError, match=message):
        EnvConfig(**overrides)


def test_spawn_layout_from_yaml_overrides_names_the_choices():
    with pytest.raises(ConfigError, match="'uniform', 'clusters'"):
        apply_overrides(EnvConfig(), ["env.spawn_layout=grid"], prefix="env")
    cfg = apply_overrides(EnvConfig(), ["env.spawn_layout=clusters"], prefix="env")
    assert cfg.spawn_layout == "clusters"


def test_uniform_layout_ignores_the_cluster_parameters():
    cfg = EnvConfig()
    grid = make_obstacle_map(cfg, np.random.default_rng(0))
    a = draw_roster(cfg, grid, np.random.default_rng(4))
    b = draw_roster(cfg.replace(num_clusters=7, cluster_radius=1), grid, np.random.default_rng(4))
    assert all(np.array_equal(a[k], b[k]) for k in a)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    sites=st.integers(1, 4),
    radius=st.integers(0, 5),
    m=st.integers(1, 16),
)
def test_clustered_spawns_are_clustered(seed, sites, radius, m):
    """Every patient lies within the radius of its incident site (unless the site's
    square is full, then on the nearest free cell), cells are distinct and allowed, and
    at most ``sites`` sites are used."""
    rng = np.random.default_rng(seed)
    allowed = rng.random((20, 20)) > 0.15
    cells, site = cluster_cells(allowed, m, sites, radius, np.random.default_rng(seed))
    assert len(set(cells.tolist())) == m
    assert allowed.reshape(-1)[cells].all()
    assert len(set(site.tolist())) <= sites
    ys, xs = np.divmod(cells, 20)
    sy, sx = np.divmod(site, 20)
    cheb = np.maximum(np.abs(ys - sy), np.abs(xs - sx))
    for i in np.flatnonzero(cheb > radius):
        # outside its square only if the square had no free allowed cell left
        square = (np.abs(np.arange(20)[:, None] - sy[i]) <= radius) & (
            np.abs(np.arange(20)[None, :] - sx[i]) <= radius
        )
        taken = np.zeros(400, dtype=bool)
        taken[cells[:i]] = True
        assert not (square.reshape(-1) & allowed.reshape(-1) & ~taken).any()


def test_clustered_rosters_are_much_tighter_than_uniform_ones():
    spread = {}
    for layout in ("uniform", "clusters"):
        cfg = EnvConfig(num_patients=24, spawn_layout=layout, num_clusters=2, cluster_radius=3)
        grid = make_obstacle_map(cfg, np.random.default_rng(0))
        d = []
        for seed in range(10):
            cell = draw_roster(cfg, grid, np.random.default_rng(seed))["cell"]
            near = np.abs(cell[:, None, :] - cell[None, :, :]).max(-1)
            d.append(np.sort(near, axis=1)[:, 1:6].mean())  # 5 nearest other patients
        spread[layout] = float(np.mean(d))
    assert spread["clusters"] < 0.4 * spread["uniform"]


# ---------------------------------------------------------------------- the suites


def test_the_best_online_policy_is_taken_over_every_registered_online_policy():
    from ceda.experiments.definitions import FLOORS, ONLINE, REFERENCE
    from ceda.policies.base import available, reads

    online = {n for n in available() if reads(n) != "roster"} - set(FLOORS)
    assert set(ONLINE) == online and len(ONLINE) == len(online)
    assert reads(REFERENCE) == "roster" and REFERENCE not in ONLINE


def test_paper_scenarios_are_unchanged_and_the_suites_are_one_table():
    from ceda import random_suite

    assert SUITES == {
        "paper": PAPER_SCENARIOS,
        "hard": HARD_SCENARIOS,
        "random": random_suite.NAMES,
    }
    assert PAPER_SCENARIOS == (
        "baseline",
        "high_network_stress",
        "fast_decay",
        "slow_decay",
        "dense_patients",
        "sparse_patients",
    )
    assert [SCENARIOS[s] for s in PAPER_SCENARIOS] == [
        {},
        {"p_fail": 0.6, "num_signal_zones": 5},
        {"decay_rate_scale": 2.0},
        {"decay_rate_scale": 0.5},
        {"n_init": 6, "spawn_interval": 40},
        {"n_init": 2, "spawn_interval": 120},
    ]


def test_hard_scenarios_vary_fleet_roster_and_map_within_the_supported_range():
    cfgs = [EnvConfig.scenario(s) for s in HARD_SCENARIOS]
    assert len(cfgs) >= 5
    assert len({c.num_drones for c in cfgs}) > 1
    assert len({c.num_patients for c in cfgs}) > 1
    assert len({(c.width, c.height) for c in cfgs}) > 1
    assert all(4 <= c.num_patients <= 32 and 1 <= c.num_drones <= 8 for c in cfgs)
    assert EnvConfig.scenario("incident_clusters").spawn_layout == "clusters"


def test_suite_names_are_checked():
    assert suite_scenarios("hard", ["surge", "golden_hour"]) == ("golden_hour", "surge")
    with pytest.raises(Exception, match="choose one of paper, hard"):
        suite_scenarios("easy")
    with pytest.raises(Exception, match="not in the 'paper' suite: choose from baseline"):
        suite_scenarios("paper", ["surge"])


def test_calibration_takes_the_best_online_policy_and_pairs_the_episodes():
    def recs(*etas):
        return {"episodes": [{"eta": e} for e in etas]}

    by = {"smart_edf": recs(0.5, 0.7), "vrp": recs(0.6, 0.7), "oracle": recs(0.9, 1.0)}
    by["random"] = recs(0.0, 0.1)
    cal = calibration(by)
    assert cal["best_online"] == "vrp"
    assert cal["gap"]["mean"] == pytest.approx(0.3) and cal["oracle_eta"] == pytest.approx(0.95)
    assert cal["floors"] == {"random": pytest.approx(0.05)}
    assert calibration({"vrp": recs(0.5)}) is None


# ---------------------------------------------------------------------- the command


def _suite_args(tmp_path, *extra):
    return [
        "evaluate",
        "--suite",
        "hard",
        "--only",
        "golden_hour,surge",
        "--compare",
        "smart_edf,pyvrp,oracle",
        "--episodes",
        "2",
        "--set",
        "env.horizon=40",
        "--json",
        str(tmp_path / "s.json"),
        *extra,
    ]


def test_evaluate_suite_writes_one_json_and_resumes_from_its_cache(tmp_path):
    result = runner.invoke(app, _suite_args(tmp_path))
    assert result.exit_code == 0, result.output
    assert "oracle − best online" in result.output
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["format"] == "ceda-suite" and doc["scenarios"] == ["golden_hour", "surge"]
    assert doc["jobs"] == {"computed": 6, "reused": 0, "stale": {}}
    assert "jobs: computed 6, reused 0" in result.output
    for s in doc["scenarios"]:
        assert doc["configs"][s]["horizon"] == 40
        assert len(doc["results"][s]["oracle"]["episodes"]) == 2
        assert doc["calibration"][s]["best_online"] in ("smart_edf", "pyvrp")
    assert doc["configs"]["surge"]["num_patients"] == 32
    again = runner.invoke(app, _suite_args(tmp_path))
    assert again.exit_code == 0, again.output
    redo = json.loads((tmp_path / "s.json").read_text())
    assert redo["jobs"] == {"computed": 0, "reused": 6, "stale": {}}
    assert "jobs: computed 0, reused 6" in again.output
    assert redo["results"] == doc["results"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--suite", "hardest"], "suite = 'hardest' is unknown: choose one of paper, hard"),
        (["--suite", "hard", "--only", "moon"], "'moon' is not in the 'hard' suite"),
        (["--only", "surge"], "--only selects scenarios of a --suite"),
        (["--suite", "hard", "--compare", "nope"], "policy 'nope' is unknown"),
        (["--suite", "hard", "--compare", "ceda-targets"], "cannot play scenario 'golden_hour'"),
    ],
)
def test_evaluate_suite_bad_names_exit_2(args, message):
    result = runner.invoke(app, ["evaluate", *args])
    assert result.exit_code == 2, result.output
    assert message in result.output


def test_reproduce_adds_the_hard_suite_section(tmp_path):
    out = tmp_path / "rep"
    args = ["reproduce", "--out", str(out), "--quick", "--only", "hard", "--episodes", "1"]
    result = runner.invoke(app, [*args, "--set", "env.horizon=20", "--workers", "1"])
    assert result.exit_code == 0, result.output
    report = (out / "report.md").read_text()
    section = report[report.index("## 11. The hard suite") :]
    assert "oracle − best online" in section and "| pyvrp |" in section
    rows = (out / "hard_suite.csv").read_text().splitlines()
    # header, 5 scenarios x (the floors, every online policy and the oracle + the shipped
    # token-set CEDA, which plays any M and N)
    assert len(rows) == 1 + 5 * (len(HARD_POLICIES) + 1)
    assert sum(r.split(",")[1].startswith("CEDA") for r in rows) == 5, rows


def test_reproduce_names_the_sizes_a_fixed_slot_network_cannot_play(tmp_path):
    out = tmp_path / "rep"
    args = ["reproduce", "--out", str(out), "--quick", "--only", "hard", "--episodes", "1"]
    args += ["--policy", "ceda-targets"]
    result = runner.invoke(app, [*args, "--set", "env.horizon=20", "--workers", "1"])
    assert result.exit_code == 0, result.output
    report = (out / "report.md").read_text()
    assert "num_patients: checkpoint has 8, config needs 20" in report
    rows = (out / "hard_suite.csv").read_text().splitlines()
    assert len(rows) == 1 + 5 * len(HARD_POLICIES)
