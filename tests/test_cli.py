from __future__ import annotations

import pytest
import yaml
from typer.testing import CliRunner

from ceda.cli.main import app
from ceda.errors import CedaError

runner = CliRunner()


@pytest.mark.parametrize("command", [[], ["config"], ["demo"], ["bench"], ["evaluate"], ["train"]])
def test_help(command):
    result = runner.invoke(app, [*command, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output


def test_config_resolves_scenario_and_overrides(tmp_path):
    out = tmp_path / "c.yaml"
    result = runner.invoke(
        app,
        ["config", "--scenario", "dense_patients", "--set", "env.p_fail=0.6", "--out", str(out)],
    )
    assert result.exit_code == 0, result.output
    env = yaml.safe_load(out.read_text())["env"]
    assert (env["n_init"], env["spawn_interval"], env["p_fail"]) == (6, 40, 0.6)
    again = runner.invoke(app, ["config", "--config", str(out)])
    assert yaml.safe_load(again.output)["env"] == env


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["config", "--set", "env.p_fail=7"], "env.p_fail = 7"),
        (["config", "--set", "env.nope=1"], "unknown config key 'env.nope'"),
        (["config", "--scenario", "moon"], "scenario = 'moon' is unknown"),
    ],
)
def test_bad_input_is_a_clear_error(args, message):
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert message in result.output
    assert "Traceback" not in result.output


def test_demo_compares_the_shipped_policy_and_draws_its_episode(tmp_path):
    import json

    args = ["demo", "--episodes", "3", "--set", "env.horizon=60", "--out", str(tmp_path)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    for name in ("ceda", "naive_nnpw", "smart_edf", "smart_nnpw"):
        assert name in result.output
    table = json.loads((tmp_path / "demo.json").read_text())
    assert set(table["summaries"]) == {"ceda", "naive_nnpw", "smart_edf", "smart_nnpw"}
    assert table["summaries"]["ceda"]["eta"]["n"] == 3
    png = tmp_path / "trajectory.png"
    assert png.stat().st_size > 10_000  # a drawn map, not an empty canvas


def test_evaluate_writes_json_with_spec_records(tmp_path):
    import json

    from ceda.env import METRIC_KEYS

    out = tmp_path / "e.json"
    args = ["evaluate", "--policy", "smart_edf", "--episodes", "3", "--seed", "5"]
    result = runner.invoke(app, [*args, "--set", "env.horizon=80", "--json", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert data["policy"] == "smart_edf" and data["scenario"] == "baseline"
    assert data["config"]["horizon"] == 80
    assert len(data["episodes"]) == 3 and tuple(data["episodes"][0]) == METRIC_KEYS
    assert set(data["summary"]["eta"]) >= {"mean", "ci95_low", "ci95_high"}
    # the same seeds give the same episodes
    again = runner.invoke(app, [*args, "--set", "env.horizon=80", "--json", str(out)])
    assert again.exit_code == 0 and json.loads(out.read_text())["episodes"] == data["episodes"]


def test_evaluate_compare_and_unknown_policy():
    result = runner.invoke(
        app,
        [
            "evaluate",
            "--compare",
            "random,naive_nnpw",
            "--episodes",
            "2",
            "--set",
            "env.horizon=40",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "random" in result.output and "naive_nnpw" in result.output
    bad = runner.invoke(app, ["evaluate", "--policy", "nope"])
    assert bad.exit_code == 2 and "policy 'nope' is unknown" in bad.output


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


ENV_SMALL = _sets(
    "env.width=10",
    "env.height=10",
    "env.num_obstacles=4",
    "env.num_patients=2",
    "env.n_init=2",
    "env.horizon=15",
)
TRAIN_SMALL = ENV_SMALL + _sets(
    "hidden=[16]",
    "batch_size=8",
    "learning_starts=8",
    "eval_episodes=2",
    "checkpoint_every=2",
    "num_envs=2",
)


def test_train_resume_and_evaluate_a_checkpoint(tmp_path):
    import json

    out = tmp_path / "run"
    args = ["train", "--preset", "improved", "--episodes", "4", "--out", str(out), "--quiet"]
    result = runner.invoke(app, [*args, *TRAIN_SMALL])
    assert result.exit_code == 0, result.output
    assert "done: 4 episodes" in result.output
    again = runner.invoke(app, [*args, *TRAIN_SMALL])
    assert again.exit_code == 2 and "--resume" in again.output
    bad = runner.invoke(app, ["train", "--resume", "--out", str(out), "--set", "lr=1"])
    assert bad.exit_code == 2 and "saved config" in bad.output
    more = runner.invoke(
        app, ["train", "--resume", "--out", str(out), "--episodes", "6", "--quiet"]
    )
    assert more.exit_code == 0 and "done: 6 episodes" in more.output, more.output
    js = tmp_path / "e.json"
    ev = runner.invoke(
        app,
        [
            "evaluate",
            "--policy",
            str(out / "best.pt"),
            "--execution",
            "both",
            "--episodes",
            "2",
            *ENV_SMALL,
            "--json",
            str(js),
        ],
    )
    assert ev.exit_code == 0, ev.output
    data = json.loads(js.read_text())
    assert [p.rsplit(":", 1)[1] for p in data["policies"]] == ["centralized", "decentralized"]
    png = runner.invoke(app, ["curves", str(out), "--window", "2"])
    assert png.exit_code == 0, png.output
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert runner.invoke(app, ["curves", str(tmp_path)]).exit_code == 2
    mismatch = runner.invoke(app, ["evaluate", "--policy", str(out / "best.pt"), "--episodes", "1"])
    assert mismatch.exit_code == 2 and "num_patients: checkpoint has 2, config needs 8" in (
        mismatch.output
    )


def test_train_errors_are_clear(tmp_path):
    r = runner.invoke(app, ["train", "--resume", "--out", str(tmp_path / "none")])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(app, ["train", "--preset", "fast", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "preset 'fast' is unknown" in r.output
    r = runner.invoke(app, ["train", "--set", "gamma=2", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "gamma = 2" in r.output


def test_bench_rejects_an_unknown_section():
    r = runner.invoke(app, ["bench", "--quick", "--section", "gpu"])
    assert r.exit_code == 2 and "section 'gpu' is unknown" in r.output


@pytest.mark.slow
def test_bench_quick_runs_every_section_and_writes_json(tmp_path):
    import json

    out = tmp_path / "bench.json"
    r = runner.invoke(app, ["bench", "--quick", "--json", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert set(data["sections"]) == {"env", "policies", "follower", "training", "evaluation"}
    names = [row["name"] for rows in data["sections"].values() for row in rows]
    assert "paper: gradient update" in names and "policy smart_edf" in names
    assert all(row["median"] > 0 for rows in data["sections"].values() for row in rows)


def test_list_says_what_each_policy_reads():
    """Which comparisons are fair: the clairvoyant oracles read the roster, the
    anticipating planners the public spawn process, the rest the current state."""
    from ceda.policies import available
    from ceda.policies.base import READS, reads

    result = runner.invoke(app, ["evaluate", "--list"])
    assert result.exit_code == 0, result.output
    said = {line.split()[0]: line.split(" reads ", 1)[1] for line in result.output.splitlines()}
    assert set(said) == {*available(), "ceda", "ceda-paper", "ceda-targets", "ceda-plan"}
    assert said["oracle"] == said["oracle_ortools"] == READS["roster"]
    assert said["pyvrp_msa"] == said["smart_nnpw+relocate"] == READS["spawn"]
    assert said["smart_edf"] == said["pyvrp"] == said["ceda"] == READS["state"]
    assert all(said[n] == READS[reads(n)] for n in available())
    with pytest.raises(CedaError, match="'nope' is unknown"):
        reads("nope")
