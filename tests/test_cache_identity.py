"""The job caches are keyed on what makes a result: the resolved config, the seeds, a
checkpoint's sha256 and the code the policy runs (``ceda.experiments.identity``).

The sources are read from a copy of the package made by each test (so edits elsewhere in
the checkout do not reach it, and a test can change a byte of its copy); the worlds are
tiny (20 steps, one episode per job).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ceda.config import EnvConfig
from ceda.experiments import identity
from ceda.experiments.backends import SerialBackend
from ceda.experiments.definitions import Job, sha256_file
from ceda.experiments.pipeline import RunLog, run_jobs, save_result
from ceda.experiments.suite import SuiteRun, run_suite

SHORT = ("env.horizon=20",)


def suite(*policies: str, overrides: tuple[str, ...] = SHORT, episodes: int = 2) -> SuiteRun:
    return SuiteRun("hard", ("golden_hour",), policies, episodes, chunk=1, overrides=overrides)


def snapshot(dest: Path) -> Path:
    """A copy of the package's Python sources under ``dest/ceda``."""

    def ignore(folder: str, names: list[str]) -> list[str]:
        kept = [n for n in names if n.endswith(".py") or (Path(folder) / n).is_dir()]
        return [n for n in names if n not in kept or n == "__pycache__"]

    return Path(shutil.copytree(identity.PACKAGE, dest / "ceda", ignore=ignore))


@pytest.fixture
def sources(tmp_path, monkeypatch) -> Path:
    pkg = snapshot(tmp_path / "src")
    monkeypatch.setattr(identity, "PACKAGE", pkg)
    return pkg


def fake(spec: dict) -> dict:
    """A job that does not play: the tests of the key need no episodes."""
    return {"records": [{"eta": 0.5, "seed": spec["seed"]}], "wall_s": 0.0}


def run_fake(jobs: list[Job], cache: Path) -> RunLog:
    log = RunLog()
    run_jobs(jobs, cache, SerialBackend(fake), log)
    return log


def test_a_second_run_reuses_every_job(sources, tmp_path):
    run = suite("smart_edf", "random")
    first = run_suite(run, SerialBackend(), tmp_path / "cache")
    assert first["jobs"] == {"computed": 4, "reused": 0, "stale": {}}
    again = run_suite(run, SerialBackend(), tmp_path / "cache")
    assert again["jobs"] == {"computed": 0, "reused": 4, "stale": {}}
    assert again["results"] == first["results"]


@pytest.mark.parametrize(
    ("module", "recomputed"),
    [
        ("policies/heuristics.py", {"random"}),  # random's own module: smart_edf is kept
        ("policies/vrp.py", set()),  # another planner's: both are kept
        # smart_edf's module; random's imports it too (random_targets' action executor)
        ("policies/schedulers.py", {"random", "smart_edf"}),
        ("env/core.py", {"random", "smart_edf"}),  # the world's rules: everything
        ("planning/hgs.py", {"random", "smart_edf"}),
        ("experiments/evaluate.py", {"random", "smart_edf"}),  # what makes the records
    ],
)
def test_a_changed_source_byte_recomputes_the_policies_that_run_it(
    sources, tmp_path, monkeypatch, module, recomputed
):
    run = suite("smart_edf", "random", episodes=1)
    cache = tmp_path / "cache"
    assert run_suite(run, SerialBackend(), cache)["jobs"]["computed"] == 2
    changed = snapshot(tmp_path / "changed")
    path = changed / module
    path.write_bytes(path.read_bytes() + b"#")  # one more byte: a comment, same behaviour
    monkeypatch.setattr(identity, "PACKAGE", changed)
    doc = run_suite(run, SerialBackend(), cache)
    assert doc["jobs"]["computed"] == len(recomputed)
    assert doc["jobs"]["reused"] == 2 - len(recomputed)
    why = f"policy code changed: ceda/{module}"
    assert doc["jobs"]["stale"] == {f"suite-hard/golden_hour__{p}__s0-0": why for p in recomputed}
    assert run_suite(run, SerialBackend(), cache)["jobs"]["reused"] == 2  # and now it is kept


def test_a_rewritten_checkpoint_recomputes_and_a_moved_one_is_reused(sources, tmp_path):
    net = tmp_path / "net.pt"  # the key reads its bytes only: a fake job never loads it
    net.write_bytes(b"weights one")
    cache = tmp_path / "cache"
    assert len(run_fake(suite(str(net)).jobs(), cache).computed) == 2
    assert len(run_fake(suite(str(net)).jobs(), cache).cached) == 2
    net.write_bytes(b"weights two")  # same path, other bytes
    log = run_fake(suite(str(net)).jobs(), cache)
    assert len(log.computed) == 2 and set(log.stale.values()) == {"checkpoint changed"}
    assert log.summary() == (
        "computed 2, reused 0 (2 of the computed were stale: checkpoint changed ×2)"
    )
    (job,) = suite(str(net), episodes=1).jobs()
    assert job.spec["policy_digest"] == sha256_file(net) and len(sha256_file(net)) == 64
    # the same bytes elsewhere (another checkout): the records are the same, so reused
    moved = tmp_path / "elsewhere" / "net.pt"
    moved.parent.mkdir()
    shutil.copy(net, moved)
    log = run_fake(suite(str(moved)).jobs(), cache)
    assert len(log.cached) == 2 and not log.computed


def test_a_changed_config_value_recomputes(sources, tmp_path):
    cache = tmp_path / "cache"
    run_fake(suite("smart_edf").jobs(), cache)
    longer = suite("smart_edf", overrides=("env.horizon=21",))
    job = longer.jobs()[0]
    # the key holds the resolved config, not the scenario's name
    assert job.spec["env"] == EnvConfig.scenario("golden_hour", horizon=21).to_dict()
    log = run_fake(longer.jobs(), cache)
    assert len(log.computed) == 2 and set(log.stale.values()) == {"config changed: horizon"}
    assert len(run_fake(longer.jobs(), cache).cached) == 2


def test_library_versions_and_older_files_are_named(sources, tmp_path, monkeypatch):
    assert {"ortools", "pyvrp", "numpy"} <= set(identity.code_identity("vrp")["libraries"])
    cache = tmp_path / "cache"
    run_fake(suite("vrp").jobs(), cache)
    real = identity.library_version
    monkeypatch.setattr(identity, "library_version", lambda d: "0.0" if d == "pyvrp" else real(d))
    stale = run_fake(suite("vrp").jobs(), cache).stale
    assert set(stale.values()) == {f"library changed: pyvrp {real('pyvrp')} -> 0.0"}
    # a file written before the code was part of the key
    job = suite("vrp", episodes=1).jobs()[0]
    old = Job(job.experiment, job.scenario, job.policy, job.seeds, {**job.spec, "code": None})
    save_result(tmp_path / "old" / f"{job.key}.json", old, fake(job.spec))
    log = run_fake([job], tmp_path / "old")
    assert log.stale == {job.key: "made before the policy code was part of the key"}


CHILD = """
import json, sys
from pathlib import Path
from ceda.experiments import identity
identity.PACKAGE = Path(sys.argv[1])
from ceda.experiments.suite import SuiteRun
job = SuiteRun("hard", ("golden_hour",), ("smart_edf",), 1, overrides=("env.horizon=20",))
print(json.dumps({"digest": job.jobs()[0].digest, "code": identity.code_identity("ceda")}))
"""


def test_the_key_is_the_same_in_another_process_and_install_location(sources, tmp_path):
    elsewhere = snapshot(tmp_path / "another" / "site-packages")  # same bytes, other place
    child = subprocess.run(
        [sys.executable, "-c", CHILD, str(elsewhere)],
        capture_output=True,
        text=True,
        check=True,
    )
    theirs = json.loads(child.stdout)
    job = suite("smart_edf", episodes=1).jobs()[0]
    assert theirs == {"digest": job.digest, "code": identity.code_identity("ceda")}
    code = theirs["code"]
    assert list(code["modules"]) == sorted(code["modules"])
    assert all(m.startswith("ceda/") for m in code["modules"])
    # a learned policy runs its network and executor too
    assert {"ceda/agents/set_policy.py", "ceda/agents/actions.py"} <= set(code["modules"])
