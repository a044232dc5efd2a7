"""Bad input to the newer commands (issue 24, item 7): each case is refused with one line
(exit 2, the option and the bad value named, no traceback), and before any work runs.

The ``no_work`` fixture replaces every entry point to the work of a command (episodes,
suite jobs, recordings, flights, training, the paper's pipeline) with one that fails the
test, so a refusal that came only after the work shows as such.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ceda.cli.main import app

runner = CliRunner()


class WorkStarted(AssertionError):
    pass


@pytest.fixture
def no_work(monkeypatch):
    def refuse(*args, **kwargs):
        raise WorkStarted("the command started its work before refusing its input")

    import ceda.agents.set_train
    import ceda.agents.train
    import ceda.cli.fly
    import ceda.experiments.evaluate
    import ceda.experiments.pipeline
    import ceda.experiments.suite
    import ceda.replay

    for module, name in (
        (ceda.experiments.evaluate, "run_episodes"),
        (ceda.experiments.suite, "run_suite"),
        (ceda.replay, "record_episode"),
        (ceda.cli.fly, "_fly"),
        (ceda.agents.set_train, "train_set"),
        (ceda.agents.train, "train"),
        (ceda.experiments.pipeline, "reproduce"),
    ):
        monkeypatch.setattr(module, name, refuse)


@pytest.fixture
def files(tmp_path, monkeypatch):
    """A folder, a plain file, a text file named like a checkpoint, a YAML of just `env:`."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("not a folder\n")
    (tmp_path / "text.pt").write_text("hello\n")  # the unpickler named it by a byte: '101'
    (tmp_path / "env.yaml").write_text("env:\n")
    return tmp_path


def refused(args: list[str], *needles: str) -> str:
    """Run ``ceda ARGS``; it must exit 2 with one line naming every needle."""
    result = runner.invoke(app, args)
    out = result.output
    assert not isinstance(result.exception, WorkStarted), f"{args}: work started: {out}"
    assert result.exit_code == 2, (args, out, result.exception)
    assert "Traceback" not in out, out
    assert len(out.strip().splitlines()) == 1, out
    for needle in needles:
        assert needle in out, (needle, out)
    return out


def unchanged(tmp_path: Path) -> None:
    """Nothing was written: the fixture's four entries are all there is."""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile", "env.yaml", "text.pt"]
    assert not any((tmp_path / "adir").iterdir())
    assert (tmp_path / "afile").read_text() == "not a folder\n"


# --------------------------------------------------------------------------- tracebacks


@pytest.mark.parametrize(
    "args",
    [
        ["evaluate", "--episodes", "1", "--json", "adir"],
        ["evaluate", "--suite", "hard", "--episodes", "1", "--json", "adir"],
        ["replay", "--out", "adir"],
        ["replay", "--gif", "adir"],
        ["replay", "--save-trace", "adir"],
        ["config", "--out", "adir"],
        ["bench", "--quick", "--json", "adir"],
    ],
)
def test_an_output_file_that_is_a_folder_is_refused_before_any_work(files, no_work, args):
    option = args[args.index("adir") - 1]
    refused(args, f"{option} 'adir' is a folder")
    unchanged(files)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train-set", "--out", "afile", "--rounds", "1"], "--out 'afile' is a file"),
        (["fly", "--out", "afile", "--episodes", "1"], "--out 'afile' is a file"),
        (["fly", "--out", "f", "--figures", "afile"], "--figures 'afile' is a file"),
        (
            ["config", "--out", "afile/x.yaml"],
            "'afile/x.yaml' cannot be created: 'afile' is a file",
        ),
        (["reproduce", "--out", "afile", "--quick"], "--out 'afile' is a file"),
        (["train", "--out", "afile"], "--out 'afile' is a file"),
        (["demo", "--out", "afile"], "--out 'afile' is a file"),
        (["evaluate", "--json", "afile/e.json"], "'afile/e.json' cannot be created"),
    ],
)
def test_an_output_folder_that_is_a_file_is_refused_before_any_work(files, no_work, args, message):
    refused(args, message)
    unchanged(files)


def test_a_cache_that_is_a_file_is_refused_before_any_job(files, no_work):
    refused(["evaluate", "--suite", "hard", "--cache", "afile"], "--cache 'afile' is a file")
    # the default cache beside --json (x.jobs) is checked the same way
    (files / "x.jobs").write_text("")
    refused(["evaluate", "--suite", "hard", "--json", "x.json"], "'x.jobs' is a file")
    assert not (files / "x.json").exists()


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (None, "'run/config.json' (the run's config) does not exist"),
        ("{not json", "'run/config.json' is not valid JSON"),
        ("[1, 2]", "'run/config.json' does not hold a config"),
    ],
)
def test_resume_without_a_readable_config_json_says_so(files, no_work, config, message):
    run = files / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")  # its config is read first
    if config is not None:
        (run / "config.json").write_text(config)
    refused(["train-set", "--out", "run", "--resume"], "cannot resume", message)


@pytest.mark.parametrize(
    ("args", "dropped"),
    [
        (["--seed", "3"], "--seed"),
        (["--worlds", "v2", "--num-envs", "4"], "--num-envs, --worlds"),
        (["--init", "text.pt"], "--init"),
        (["--calm-stages"], "--calm-stages"),
    ],
)
def test_resume_refuses_what_only_starts_a_run(files, no_work, args, dropped):
    """--resume keeps the saved config: an option it would ignore is refused instead."""
    refused(["train-set", "--out", "run", "--resume", *args], f"drop {dropped} (only --rounds")


@pytest.mark.parametrize(
    ("option", "name"), [("--gif", "a.mp4"), ("--gif", "anim"), ("--mp4", "a.gif")]
)
def test_an_animation_named_for_another_format_is_refused(files, no_work, option, name):
    # the encoder goes by the suffix: refused before the episode is recorded
    refused(["replay", option, name], f"{option} '{name}' must end in {option.replace('--', '.')}")
    unchanged(files)


@pytest.mark.parametrize("command", [["config"], ["replay"]])
def test_a_yaml_of_just_env_is_refused(files, no_work, command):
    refused([*command, "--config", "env.yaml"], "'env.yaml'", "'env:' must hold a mapping", "None")


def test_env_fields_under_env_and_bare_fields_still_load(files):
    import yaml

    (files / "a.yaml").write_text("env:\n  p_fail: 0.5\n")
    (files / "b.yaml").write_text("p_fail: 0.5\n")
    (files / "c.yaml").write_text("env: {}\n")  # explicitly empty: the scenario as it is
    for name, p_fail in (("a.yaml", 0.5), ("b.yaml", 0.5), ("c.yaml", None)):
        result = runner.invoke(app, ["config", "--config", name])
        assert result.exit_code == 0, result.output
        env = yaml.safe_load(result.output)["env"]
        assert p_fail is None or env["p_fail"] == p_fail


# --------------------------------------------------------------------------- silently accepted


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_train_set_minutes_must_be_finite(files, no_work, value):
    refused(["train-set", "--out", "r", "--minutes", value], f"minutes = {value}", "finite")
    refused(
        ["train-set", "--out", "r", "--checkpoint-minutes", value], f"checkpoint_minutes = {value}"
    )
    unchanged(files)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--execution", "bogus"], "--execution 'bogus' is unknown: choose one of centralized"),
        (["--ablate", "foo"], "--ablate 'foo' is unknown: choose from network"),
        (["--ablate", ","], "--ablate ',' names nothing"),
        (["--execution", "both"], "--execution both applies to learned policies"),
        (["--ablate", "battery"], "--ablate battery applies to learned policies"),
        (
            ["--compare", "smart_edf,naive_nnpw", "--execution", "decentralized"],
            "none of ['smart_edf', 'naive_nnpw'] is",
        ),
    ],
)
def test_execution_and_ablate_are_not_ignored_for_heuristics(files, no_work, args, message):
    refused(["evaluate", *args], message)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--workers", "2"], "--workers 2 applies to --suite runs only"),
        (["--cache", "c"], "--cache c applies to --suite runs only"),
        (["--chunk", "5"], "--chunk 5 applies to --suite runs only"),
        (["--only", "surge"], "--only selects scenarios of a --suite: drop --only 'surge'"),
    ],
)
def test_suite_options_without_suite_are_refused(files, no_work, args, message):
    refused(["evaluate", *args], message)
    unchanged(files)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--suite", "hard", "--only", ","], "--only ',' names nothing"),
        (["--suite", "hard", "--only", " , "], "--only ' , ' names nothing"),
        (["--compare", ","], "--compare ',' names nothing"),
    ],
)
def test_a_list_that_names_nothing_is_not_all(files, no_work, args, message):
    refused(["evaluate", *args], message)


def test_fly_delay_is_bounded_by_the_episode(files, no_work):
    refused(["fly", "--out", "f", "--delay", "100000"], "--delay 100000 is out of range [0, 799]")
    msg = "--delay 60 is out of range [0, 59]"
    refused(["fly", "--out", "f", "--delay", "60", "--set", "env.horizon=60"], msg)
    unchanged(files)


# --------------------------------------------------------------------------- misleading messages


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train-set", "--out", "r", "--init", "adir"], "--init 'adir' is a folder, not a file"),
        (["config", "--config", "adir"], "config file 'adir' is a folder, not a YAML file"),
        (["replay", "--config", "adir"], "config file 'adir' is a folder"),
        (["replay", "adir"], "TRACE 'adir' is a folder, not a file"),
        (["evaluate", "--policy", "adir.pt"], "--policy 'adir.pt' is a folder"),
    ],
)
def test_a_folder_given_as_an_input_file_is_named_a_folder(files, no_work, args, message):
    (files / "adir.pt").mkdir()
    out = refused(args, message)
    assert "does not exist" not in out
    (files / "adir.pt").rmdir()
    unchanged(files)


@pytest.mark.parametrize(
    "args",
    [
        ["evaluate", "--policy", "text.pt"],
        ["evaluate", "--compare", "smart_edf,text.pt"],
        ["train-set", "--out", "r", "--init", "text.pt"],
        ["fly", "--out", "f", "--policy", "text.pt"],
        ["replay", "--policy", "text.pt"],
        ["reproduce", "--out", "rep", "--quick", "--policy", "text.pt"],
        ["reproduce", "--out", "rep", "--quick", "--fleet-policy", "3=text.pt"],
    ],
)
def test_a_file_that_is_not_a_checkpoint_says_so(files, no_work, args):
    out = refused(args, "'text.pt' is not a checkpoint (not a file torch.save wrote)")
    assert "104" not in out and "101" not in out
    unchanged(files)


def test_a_damaged_checkpoint_is_still_named_truncated(files, no_work):
    from ceda.policies.resolve import SHIPPED

    data = SHIPPED["ceda"].read_bytes()
    (files / "cut.pt").write_bytes(data[: len(data) // 2])
    refused(["evaluate", "--policy", "cut.pt"], "'cut.pt' is truncated or corrupted")


@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
def test_sync_tolerance_names_the_bad_value(files, no_work, value):
    refused(["fly", "--out", "f", "--sync-tolerance", value], f"--sync-tolerance {value}")
    unchanged(files)


# --------------------------------------------------------------------------- nothing left behind


@pytest.mark.parametrize(
    "args",
    [
        ["--init", "text.pt"],
        ["--init", "missing.pt"],
        ["--init", "adir"],
        ["--worlds", "v9"],
        ["--minutes", "nan"],
        ["--rounds", "0"],
    ],
)
def test_a_refused_train_set_leaves_no_out_folder(files, args):
    refused(["train-set", "--out", "newrun", *args])
    assert not (files / "newrun").exists()


def test_an_init_that_does_not_fit_leaves_no_out_folder(files):
    """Past the CLI's checks, train_set itself loads --init before it makes the folder."""
    from ceda.agents.checkpoint import CheckpointError, save_checkpoint
    from ceda.agents.set_network import SetQNetwork
    from ceda.agents.set_policy import set_payload
    from ceda.agents.set_train import SetTrainConfig, train_set

    save_checkpoint(files / "small.pt", set_payload(SetQNetwork(16, 2, False), {}))
    with pytest.raises(CheckpointError, match="d: checkpoint has 16, config needs 64"):
        train_set(SetTrainConfig(init=str(files / "small.pt")), files / "newrun")
    assert not (files / "newrun").exists()
    out = refused(["train-set", "--out", "newrun", "--init", "small.pt"], "does not fit this run")
    assert "d: checkpoint has 16" in out
    assert not (files / "newrun").exists()


def test_a_good_output_path_still_works(files):
    """The checks refuse only what cannot be written: a new file in a new folder is fine."""
    result = runner.invoke(app, ["config", "--out", "new/sub/c.yaml"])
    assert result.exit_code == 0, result.output
    assert "env:" in (files / "new" / "sub" / "c.yaml").read_text()
    result = runner.invoke(
        app, ["evaluate", "--episodes", "1", "--set", "env.horizon=20", "--json", "adir/e.json"]
    )
    assert result.exit_code == 0, result.output
    assert json.loads((files / "adir" / "e.json").read_text())["policy"] == "smart_edf"


def test_a_policy_folder_or_unknown_name_is_named_as_such(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "best.pt").write_bytes(b"")
    refused(
        ["evaluate", "--policy", "run"],
        "'run' is a folder, not a checkpoint file (a run folder: name run/best.pt)",
    )
    # the shipped networks are among the names offered
    refused(["evaluate", "--policy", "nosuch"], "choose one of ceda, ceda-targets, ceda-paper,")
