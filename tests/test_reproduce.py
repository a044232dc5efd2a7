"""`ceda reproduce`: every figure, table and section; the job cache and resumption; the Ray
backend and its agreement with the local one; bad input.

The default-suite runs use 2 full-roster episodes per job with a 40-step horizon (labelled
as such in the report) and a tiny checkpoint, so the whole evaluation takes seconds; the
slow test runs the real ``--quick`` configuration.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ceda.cli.main import app
from ceda.config import EnvConfig
from ceda.experiments.backends import LocalBackend, SerialBackend
from ceda.experiments.definitions import (
    Job,
    Options,
    choose_episode,
    heuristic,
    seed_ranges,
    spec_digest,
)
from ceda.experiments.jobs import episodes_job
from ceda.experiments.pipeline import load_cached, save_result
from ceda.experiments.stats_tests import class_unserved_rates, holm, kruskal_test, mann_whitney

runner = CliRunner()
FAST = ["--quick", "--episodes", "2", "--set", "env.horizon=40"]
FIGURES = (
    "training_curves",
    "efficiency_battery",
    "triage_fairness",
    "baselines_comparison",
    "stress_heatmaps",
    "ablation",
    "trajectory",
    "fleet_scaling",
)
TABLES = {
    "baselines.csv": ["scenario", "policy", "episodes", "eta", "eta_ci95_low", "unserved_w3"],
    "stress.csv": ["policy", "load", "p_fail", "eta", "landed_all", "unserved_w3"],
    "ablation.csv": ["condition", "eta_change_vs_full", "eta", "battery_mean", "landed_all"],
    "fleet.csv": ["scenario", "num_drones", "policy", "eta", "delivered"],
    "triage_classes.csv": ["policy", "delivered_w3", "unserved_w1"],
    "training_summary.csv": ["metric"],
    "delivery_histogram.csv": ["delivered", "share"],
    "trajectory.csv": ["t", "drone", "x", "y", "battery", "landed"],
    "trajectory_events.csv": ["t", "event", "patient", "weight"],
    "stats_kruskal.csv": ["data", "p (3 classes)", "p (W1 vs W2)"],
    "stats_mannwhitney.csv": ["scenario", "policy y", "U", "p", "p (Holm)"],
    "paper_comparison.csv": ["experiment", "quantity", "paper", "ours"],
    "episodes.csv": ["experiment", "scenario", "policy", "episode_seed", "eta", "battery_0"],
}
SECTIONS = (
    "## 1. Training curves",
    "## 2. Efficiency and battery",
    "## 3. Triage fairness",
    "## 4. Baseline comparison",
    "## 5. Cross-layer stress",
    "## 6. Awareness ablation",
    "## 7. Representative episode",
    "## 8. Fleet scaling",
    "## 9. Statistical tests",
    "## 10. The paper's numbers side by side",
)


def train_tiny(out: Path) -> Path:
    """A 4-episode run of a [16] network on the default world (N = 2, M = 8), so its
    checkpoint fits every paper scenario; short episodes keep it to a second or two."""
    from ceda.agents.config import TrainConfig
    from ceda.agents.train import train

    cfg = TrainConfig.from_dict(
        dict(
            episodes=4,
            num_envs=2,
            batch_size=8,
            learning_starts=8,
            buffer_size=500,
            hidden=[16],
            updates_per_step=0.25,
            eval_every=0,
            eval_episodes=2,
            checkpoint_every=2,
            target_update_episodes=3,
            env=EnvConfig(horizon=60).to_dict(),
        )
    )
    train(cfg, out, show_progress=False)
    return out


def last_run(out: Path) -> dict:
    return json.loads((out / "jobs" / "last_run.json").read_text())


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    return train_tiny(tmp_path_factory.mktemp("tiny") / "run")


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory, tiny_run) -> Path:
    out = tmp_path_factory.mktemp("reproduce") / "report"
    result = runner.invoke(
        app, ["reproduce", "--out", str(out), *FAST, "--run", str(tiny_run), "--workers", "1"]
    )
    assert result.exit_code == 0, result.output
    assert "done:" in result.output
    return out


def not_blank(png: Path) -> bool:
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    return img.ndim == 3 and float(img[..., :3].std()) > 0.05


def read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


# --------------------------------------------------------------------------- the report


def test_quick_reproduce_writes_every_figure_table_and_section(quick_report):
    out = quick_report
    for stem in FIGURES:
        png, svg = out / f"{stem}.png", out / f"{stem}.svg"
        assert png.is_file() and svg.is_file(), stem
        assert not_blank(png), f"{stem}.png looks blank"
        assert svg.read_text().lstrip().startswith("<?xml"), stem
    for name, columns in TABLES.items():
        header, rows = read_rows(out / name)
        missing = [c for c in columns if c not in header]
        assert not missing, f"{name} lacks {missing}"
        assert rows, f"{name} has no rows"
    _, base = read_rows(out / "baselines.csv")
    # six scenarios x (CEDA centralized + decentralized + 8 registered policies)
    assert len(base) == 60
    assert {r["policy"] for r in base} >= {"CEDA (centralized)", "CEDA (decentralized)", "vrp"}
    _, stress = read_rows(out / "stress.csv")
    assert len(stress) == 2 * 9  # CEDA and smart_edf on the 3 x 3 grid
    _, abl = read_rows(out / "ablation.csv")
    assert [r["condition"] for r in abl] == [
        "full",
        "no network",
        "no hazard",
        "no battery",
        "no triage",
        "no timers",
    ]
    _, fleet = read_rows(out / "fleet.csv")
    assert {int(r["num_drones"]) for r in fleet} == {2, 3, 4}
    report = (out / "report.md").read_text()
    for title in SECTIONS:
        start = report.index(title)
        body = report[start : start + 200]
        assert "Not run" not in body and "Not drawn" not in body, title
    for stem in FIGURES:
        assert f"]({stem}.png)" in report
    assert "Kruskal–Wallis" in report and "Mann–Whitney" in report and "Holm" in report
    assert "0.74–0.81" in report  # the paper's CEDA η range stands beside ours
    assert "--set env.horizon=40" in report  # a shortened horizon is labelled
    assert "quick run" in report


def test_rerun_computes_only_missing_jobs(quick_report, tiny_run):
    jobs = quick_report / "jobs"
    total = len(last_run(quick_report)["computed"]) + len(last_run(quick_report)["cached"])
    # jobs without an identical twin elsewhere (a twin would answer for them)
    gone = [
        "baselines/sparse_patients__oracle__s0-1",
        "ablation/baseline__ceda-no-battery__s0-1",
        "trajectory/baseline__ceda-centralized__s0-0",
    ]
    assert all((jobs / f"{k}.json").is_file() for k in gone), sorted(jobs.rglob("*.json"))[:5]
    for key in gone:
        (jobs / f"{key}.json").unlink()
    result = runner.invoke(
        app,
        ["reproduce", "--out", str(quick_report), *FAST, "--run", str(tiny_run), "--workers", "1"],
    )
    assert result.exit_code == 0, result.output
    log = last_run(quick_report)
    assert sorted(log["computed"]) == sorted(gone)
    assert len(log["cached"]) == total - len(gone)
    assert f"done: jobs computed {len(gone)}, reused {total - len(gone)}," in result.output


def test_interrupted_run_resumes_with_the_unfinished_jobs(tmp_path):
    out = tmp_path / "r"
    args = ["reproduce", "--out", str(out), *FAST, "--only", "stress", "--workers", "1"]
    first = runner.invoke(app, [*args, "--stop-after", "4"])
    assert first.exit_code == 130, first.output
    assert "rerun to continue" in first.output
    done = last_run(out)["computed"]
    assert len(done) == 4
    assert len(list((out / "jobs" / "stress").glob("*.json"))) == 4
    assert not (out / "report.md").exists()
    second = runner.invoke(app, args)
    assert second.exit_code == 0, second.output
    log = last_run(out)
    assert sorted(log["cached"]) == sorted(done)
    # the 3 x 3 grid for the shipped CEDA policy and smart_edf
    assert len(list((out / "jobs" / "stress").glob("*.json"))) == 18
    assert len(log["computed"]) == 18 - 4 and not set(log["computed"]) & set(done)
    assert (out / "stress_heatmaps.png").is_file()


def test_ray_backend_matches_the_local_numbers(quick_report, tiny_run, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    policy = str((tiny_run / "best.pt").resolve())
    args = ["reproduce", "--out", str(out), *FAST, "--only", "stress", "--policy", policy]
    result = runner.invoke(app, [*args, "--backend", "ray", "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert "ray" in (out / "report.md").read_text()
    ray_jobs = sorted((out / "jobs" / "stress").glob("*.json"))
    assert len(ray_jobs) == 18
    for path in ray_jobs:
        local = json.loads((quick_report / "jobs" / "stress" / path.name).read_text())
        remote = json.loads(path.read_text())
        assert remote["digest"] == local["digest"], path.name
        assert remote["result"]["records"] == local["result"]["records"], path.name


@pytest.mark.slow
def test_process_pool_matches_serial_execution(tiny_run):
    cfg = EnvConfig(horizon=40).to_dict()
    base = {"kind": "episodes", "env": cfg, "episodes": 3, "seed": 5, "num_envs": 8}
    specs = [
        {**base, "policy": str(tiny_run / "best.pt"), "execution": "decentralized", "ablate": []},
        {**base, "policy": "smart_edf", "execution": "centralized", "ablate": []},
    ]
    serial = {o.index: o.result["records"] for o in SerialBackend().run(specs)}
    pool = LocalBackend(2)
    try:
        outcomes = list(pool.run(specs))
    finally:
        pool.close()
    assert all(o.error is None for o in outcomes), [o.error for o in outcomes]
    assert {o.index: o.result["records"] for o in outcomes} == serial


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--backend", "spark"], "backend 'spark' is unknown"),
        (["--policy", "no/such/best.pt"], "no such checkpoint file"),
        (["--run", "no/such/run"], "is not a folder"),
        (["--only", "everything"], "unknown experiment"),
        (["--address", "127.0.0.1:6379"], "--address applies to --backend ray only"),
        (["--set", "env.p_fail=7"], "env.p_fail = 7"),
        (["--fleet-policy", "three=x.pt"], "must look like N=CHECKPOINT"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, extra, message):
    result = runner.invoke(app, ["reproduce", "--out", str(tmp_path / "o"), *FAST, *extra])
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], result.output
    assert not (tmp_path / "o" / "jobs").exists()


def test_bad_run_folder_and_mismatched_checkpoint(tmp_path, tiny_run):
    empty = tmp_path / "empty"
    empty.mkdir()
    result = runner.invoke(app, ["reproduce", "--out", str(tmp_path / "o"), "--run", str(empty)])
    assert result.exit_code == 2 and "episodes.csv" in result.output, result.output
    # a 2-drone network offered for the 3-drone fleet
    fp = f"3={tiny_run / 'best.pt'}"
    result = runner.invoke(
        app, ["reproduce", "--out", str(tmp_path / "o"), *FAST, "--fleet-policy", fp]
    )
    assert result.exit_code == 2 and "does not fit" in result.output, result.output


# --------------------------------------------------------------------------- pieces


def test_chunks_do_not_change_the_records():
    cfg = EnvConfig(horizon=40).to_dict()
    spec = {"kind": "episodes", "env": cfg, "policy": "smart_nnpw", "execution": "centralized"}
    whole = episodes_job({**spec, "episodes": 3, "seed": 2, "num_envs": 8})["records"]
    parts = []
    for first, stop in seed_ranges(2, 3, 2):
        job = {**spec, "episodes": stop - first, "seed": first, "num_envs": 8}
        parts += episodes_job(job)["records"]
    assert seed_ranges(2, 3, 2) == [(2, 4), (4, 5)]
    assert parts == whole


def test_cache_is_keyed_by_the_spec_digest(tmp_path):
    spec = {"kind": "episodes", "policy": "smart_edf", "seed": 0}
    job = Job("baselines", "baseline", heuristic("smart_edf"), (0, 2), spec)
    path = tmp_path / f"{job.key}.json"
    save_result(path, job, {"records": [{"eta": float("nan")}], "wall_s": 1.0})
    assert load_cached(path, job.digest) == {"records": [{"eta": None}], "wall_s": 1.0}
    assert load_cached(path, spec_digest({**spec, "seed": 1})) is None  # another spec: stale
    path.write_text(path.read_text()[:-5])  # a torn file is recomputed, not trusted
    assert load_cached(path, job.digest) is None


def flaky(spec: dict) -> dict:
    if spec["seed"] == 1:
        raise RuntimeError("boom")
    return {"records": [{"eta": 1.0}], "wall_s": 0.0}


def test_a_failing_job_is_reported_and_the_others_are_kept(tmp_path):
    from ceda.experiments.pipeline import RunLog, run_jobs

    jobs = [
        Job("stress", f"cell{i}", heuristic("smart_edf"), (i, i + 1), {"kind": "x", "seed": i})
        for i in range(3)
    ]
    log = RunLog()
    results = run_jobs(jobs, tmp_path, SerialBackend(flaky), log)
    assert sorted(results) == [jobs[0].key, jobs[2].key]
    assert list(log.failed) == [jobs[1].key] and "RuntimeError: boom" in log.failed[jobs[1].key]
    assert (tmp_path / f"{jobs[2].key}.json").is_file()
    assert not (tmp_path / f"{jobs[1].key}.json").exists()


def test_options_defaults():
    assert Options(Path("o"), quick=True).episodes_per_job == 4
    assert Options(Path("o")).episodes_per_job == 100
    assert Options(Path("o")).chunk_size == 25
    assert Options(Path("o"), quick=True).chunk_size == 4


def test_representative_episode_rule():
    recs = [
        {"landed_all": 0.0, "delivered": 8, "eta": 1.0, "steps": 300},
        {"landed_all": 1.0, "delivered": 7, "eta": 0.9, "steps": 400},
        {"landed_all": 1.0, "delivered": 7, "eta": 0.9, "steps": 350},
    ]
    assert choose_episode(recs, 10)[0] == 10  # the mission (deliveries) comes first
    assert choose_episode(recs[1:], 10)[0] == 11  # then landing and η, then fewer steps
    assert choose_episode([], 3)[0] == 3


def test_holm_matches_hand_computation():
    adj = holm([0.01, 0.04, 0.03, None])
    # sorted 0.01, 0.03, 0.04 with m = 3: 0.03, max(0.03, 0.06), max(0.06, 0.04)
    assert adj[:3] == pytest.approx([0.03, 0.06, 0.06])
    assert np.isnan(adj[3])
    assert holm([]) == []


def test_tests_report_identical_values_instead_of_a_p_value():
    k = kruskal_test({"W1": [0.0, 0.0], "W2": [0.0, 0.0]})
    assert np.isnan(k["p"]) and "identical" in k["note"]
    k = kruskal_test({"W1": [0.0, 0.1, 0.0], "W2": [0.9, 1.0, 0.8]})
    assert 0.0 < k["p"] < 0.1
    m = mann_whitney([1.0, 1.0, 0.9, 1.0], [0.1, 0.2, 0.0, 0.1])
    assert m["effect"] == pytest.approx(1.0) and m["p"] < 0.05
    assert "identical" in mann_whitney([1.0], [1.0])["note"]
    rates = class_unserved_rates(
        [
            {
                "delivered_w1": 1,
                "unserved_w1": 1,
                "delivered_w2": 0,
                "unserved_w2": 0,
                "delivered_w3": 0,
                "unserved_w3": 2,
            }
        ]
    )
    assert rates == {1: [0.5], 2: [], 3: [1.0]}


# --------------------------------------------------------------------------- slow


@pytest.mark.slow
def test_real_quick_configuration(tmp_path, tiny_run):
    """``--quick`` as documented: 4 full episodes per job, the paper's horizons."""
    out = tmp_path / "quick"
    result = runner.invoke(app, ["reproduce", "--out", str(out), "--quick", "--run", str(tiny_run)])
    assert result.exit_code == 0, result.output
    report = (out / "report.md").read_text()
    assert "full episodes | yes" in report
    for stem in FIGURES:
        assert not_blank(out / f"{stem}.png"), stem
    _, base = read_rows(out / "baselines.csv")
    assert all(r["episodes"] == "4" for r in base)
    shutil.rmtree(out / "jobs")


def test_help_lists_the_options():
    result = runner.invoke(app, ["reproduce", "--help"])
    assert result.exit_code == 0
    for opt in ("--quick", "--backend", "--address", "--policy", "--run", "--episodes", "--seed"):
        assert opt in result.output
    assert "--stop-after" not in result.output  # a test hook, hidden
    result = runner.invoke(app, ["train", "--help"])
    assert "--seeds" in result.output and "--backend" in result.output
