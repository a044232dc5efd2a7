"""Every tool accepts any roster size M in [4, 32] and fleet size N in [1, 8] (issue 15):
evaluate, replay, reproduce and fly at both extremes, on tiny worlds and few steps; the
shipped network, whose input size is fixed, says which field does not fit."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from ceda import EnvConfig
from ceda.cli.main import app
from ceda.experiments.evaluate import run_episodes
from ceda.policies import available, make_policy

runner = CliRunner()
EXTREMES = [(1, 4), (8, 32)]  # (N drones, M patients)


def tiny(n: int, m: int, horizon: int = 12) -> list[str]:
    return [
        f"env.num_drones={n}",
        f"env.num_patients={m}",
        "env.width=16",
        "env.height=16",
        "env.num_obstacles=12",
        f"env.horizon={horizon}",
    ]


def sets(n: int, m: int, horizon: int = 12) -> list[str]:
    return [x for s in tiny(n, m, horizon) for x in ("--set", s)]


@pytest.mark.parametrize(("n", "m"), EXTREMES)
def test_every_registered_policy_plays_the_extremes(n, m):
    from ceda.config import apply_overrides

    cfg = apply_overrides(EnvConfig(), tiny(n, m, horizon=20), prefix="env")
    for name in available():
        rec = run_episodes(make_policy(name), cfg, episodes=1, seed=0)[0]
        assert rec["spawned"] <= m and len(rec["battery"]) == n, name


@pytest.mark.parametrize(("n", "m"), EXTREMES)
def test_evaluate_and_replay_at_the_extremes(tmp_path, n, m):
    out = tmp_path / "e.json"
    args = ["evaluate", "--compare", "smart_edf,pyvrp,oracle", "--episodes", "2"]
    result = runner.invoke(app, [*args, *sets(n, m), "--json", str(out)])
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    assert doc["config"]["num_drones"] == n and doc["config"]["num_patients"] == m
    page = tmp_path / "r.html"
    result = runner.invoke(app, ["replay", "--policy", "vrp", *sets(n, m), "--out", str(page)])
    assert result.exit_code == 0, result.output
    assert page.stat().st_size > 1000


@pytest.mark.parametrize(("n", "m"), EXTREMES)
def test_fly_at_the_extremes(tmp_path, n, m):
    args = ["fly", "--out", str(tmp_path), "--policy", "smart_edf", "--episodes", "1"]
    result = runner.invoke(app, [*args, *sets(n, m)])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "flight.json").read_text())
    assert doc  # one condition flown, with its report


@pytest.mark.slow
@pytest.mark.parametrize(("n", "m"), EXTREMES)
def test_reproduce_at_the_extremes(tmp_path, n, m):
    # dense_patients starts 6 patients: a roster of 4 given alone caps that (fit_roster)
    args = ["reproduce", "--out", str(tmp_path), "--quick", "--only", "baselines"]
    result = runner.invoke(app, [*args, "--episodes", "1", "--workers", "1", *sets(n, m, 8)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "report.md").is_file()


def test_a_roster_given_alone_caps_the_scenarios_initial_patients():
    from ceda import ConfigError
    from ceda.config import apply_overrides

    cfg = apply_overrides(EnvConfig.scenario("dense_patients"), ["env.num_patients=4"], "env")
    assert (cfg.num_patients, cfg.n_init) == (4, 4)
    assert EnvConfig.scenario("dense_patients", num_patients=4).n_init == 4
    with pytest.raises(ConfigError, match=r"env.n_init = 6 is out of range: allowed \[0, 4\]"):
        apply_overrides(EnvConfig(), ["env.num_patients=4", "env.n_init=6"], "env")


@pytest.mark.parametrize(("n", "m", "field"), [(2, 32, "num_patients"), (8, 8, "num_drones")])
def test_the_fixed_slot_network_names_the_field_it_cannot_serve(n, m, field):
    args = ["evaluate", "--policy", "ceda-targets", "--episodes", "1", *sets(n, m)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert field in result.output


def test_eight_vehicles_in_adjacent_cells_start_although_some_keep_wobbling(tmp_path):
    # 8 start cells packed round the centre of a 16 x 16 map: some simulated vehicles hover
    # in a slow wobble (> 0.3 m/s) for minutes; the loop starts after the settle time,
    # and the log says which speeds it started with
    args = ["fly", "--out", str(tmp_path), "--policy", "smart_edf", "--episodes", "1"]
    result = runner.invoke(app, [*args, *sets(8, 8)])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "flight.json").read_text())
    events = [e["event"] for e in doc["conditions"]["nominal"]["events"][0]]  # episode 0
    assert "reposition_not_still" in events and "loop" in events
