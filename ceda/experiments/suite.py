"""Every named policy on every scenario of a suite (``ceda evaluate --suite``).

A suite is a named list of scenarios (:data:`ceda.config.SUITES`: ``paper``, the six of
SPEC §7; ``hard``, the worlds of docs/benchmark.md). The run is cut into jobs of one
(scenario, policy, seed range), the same jobs ``ceda reproduce`` runs
(:func:`ceda.experiments.jobs.execute`), cached one file each under ``CACHE/suite-NAME/``
with the digest of their spec: an interrupted run resumes where it stopped, and a cached
file made from another config, checkpoint or policy code is recomputed (the document's
``jobs`` says how many were computed and reused, and why a stale one was recomputed).
Episode ``i`` uses seed ``seed + i`` in every scenario and for every policy.

The result is one JSON document (:data:`SUITE_FORMAT`) holding each scenario's config,
each (scenario, policy)'s SPEC §5 summary and records, and the calibration of the suite:
per scenario, the best online policy (:data:`ONLINE`) and the oracle's margin over it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ceda.config import SUITES, EnvConfig, apply_overrides, write_text_atomic
from ceda.errors import CedaError
from ceda.experiments.definitions import (
    Job,
    calibration,
    checkpoint_ref,
    episodes_spec,
    seed_ranges,
)
from ceda.experiments.stats import summarize

SUITE_FORMAT = "ceda-suite"
SUITE_VERSION = 1
DEFAULT_CHUNK = 25


def suite_scenarios(suite: str, only: Sequence[str] = ()) -> tuple[str, ...]:
    """The scenarios of ``suite`` (all, or the ``only`` subset in suite order)."""
    if suite not in SUITES:
        raise CedaError(f"suite = {suite!r} is unknown: choose one of {', '.join(SUITES)}")
    names = SUITES[suite]
    bad = [s for s in only if s not in names]
    if bad:
        raise CedaError(
            f"scenario {bad[0]!r} is not in the {suite!r} suite: choose from {', '.join(names)}"
        )
    return tuple(s for s in names if s in only) if only else names


@dataclass(frozen=True)
class SuiteRun:
    """What to run: ``policies`` (registered names or checkpoints) on ``scenarios``."""

    suite: str
    scenarios: tuple[str, ...]
    policies: tuple[str, ...]
    episodes: int
    seed: int = 0
    num_envs: int = 8
    chunk: int = DEFAULT_CHUNK
    overrides: tuple[str, ...] = ()

    def config(self, scenario: str) -> EnvConfig:
        cfg = EnvConfig.scenario(scenario)
        if self.overrides:
            cfg = apply_overrides(cfg, list(self.overrides), prefix="env")
        return cfg

    def check(self) -> None:
        """Fail before any job runs if a policy cannot play a scenario (a checkpoint
        whose input size does not fit its world says which field differs)."""
        from ceda.policies.base import make_policy
        from ceda.policies.resolve import is_checkpoint, resolve_policy

        for name in self.policies:
            if not is_checkpoint(name):
                make_policy(name)  # an unknown name says so, with the registered ones
        if self.episodes < 1:
            raise CedaError(f"episodes = {self.episodes} must be >= 1")
        if self.chunk < 1:
            raise CedaError(f"chunk = {self.chunk} must be >= 1")
        for scenario in self.scenarios:
            cfg = self.config(scenario)
            for name in self.policies:
                try:
                    resolve_policy(name, cfg)
                except CedaError as exc:
                    raise CedaError(
                        f"policy {name!r} cannot play scenario {scenario!r}: {exc}"
                    ) from None

    def jobs(self) -> list[Job]:
        out = []
        for scenario in self.scenarios:
            cfg = self.config(scenario)
            for name in self.policies:
                slug = Path(name).stem if name.endswith(".pt") else name
                ref = checkpoint_ref(name, slug, name)
                for first, stop in seed_ranges(self.seed, self.episodes, self.chunk):
                    spec = episodes_spec(cfg, ref, first, stop, self.num_envs)
                    out.append(Job(f"suite-{self.suite}", scenario, ref, (first, stop), spec))
        return out


def run_suite(
    run: SuiteRun,
    backend: Any,
    cache: Path | None,
    on_job: Callable[[Job, str], None] | None = None,
) -> dict[str, Any]:
    """Run (or load from ``cache``) every job of ``run`` and return the suite document."""
    from ceda.experiments.pipeline import JobsFailed, RunLog, run_jobs

    jobs = run.jobs()
    log = RunLog()
    if cache is None:  # nothing kept between runs: compute in memory
        import tempfile

        with tempfile.TemporaryDirectory(prefix="ceda-suite-") as tmp:
            results = run_jobs(jobs, Path(tmp), backend, log, on_job=on_job)
    else:
        results = run_jobs(jobs, cache, backend, log, on_job=on_job)
    if log.failed:
        key, error = next(iter(log.failed.items()))
        raise JobsFailed(f"{len(log.failed)} job(s) failed; first: {key}: {error}")
    records: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for job in sorted(jobs, key=lambda j: j.seeds):
        by_policy = records.setdefault(job.scenario, {})
        by_policy.setdefault(job.policy.label, []).extend(results[job.key]["records"])
    return document(run, records, log.counts())


def document(
    run: SuiteRun,
    records: dict[str, dict[str, list[dict[str, Any]]]],
    jobs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The suite JSON: configs, summaries, records, the calibration and ``jobs`` (how
    many were computed and reused from the cache, and why stale ones were recomputed)."""
    results = {
        scenario: {
            name: {
                "summary": summarize(records[scenario][name]),
                "episodes": records[scenario][name],
            }
            for name in run.policies
        }
        for scenario in run.scenarios
    }
    return {
        "format": SUITE_FORMAT,
        "version": SUITE_VERSION,
        "suite": run.suite,
        "scenarios": list(run.scenarios),
        "policies": list(run.policies),
        "episodes": run.episodes,
        "seed": run.seed,
        "seeds": [run.seed, run.seed + run.episodes - 1],
        "num_envs": run.num_envs,
        "overrides": list(run.overrides),
        "configs": {s: run.config(s).to_dict() for s in run.scenarios},
        "calibration": {s: calibration(results[s]) for s in run.scenarios},
        "jobs": jobs or {"computed": 0, "reused": 0, "stale": {}},
        "results": results,
    }


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the one suite table: a row per policy, a column per scenario,
    cells ``η mean ± 95 % CI half-width``; then the best online policy and the gap."""

    def cell(s: dict[str, float]) -> str:
        if s["mean"] is None or math.isnan(s["mean"]):
            return "n/a"
        return f"{s['mean']:.3f} ± {(s['ci95_high'] - s['ci95_low']) / 2:.3f}"

    header = ["policy", *doc["scenarios"]]
    rows = [
        [name, *(cell(doc["results"][s][name]["summary"]["eta"]) for s in doc["scenarios"])]
        for name in doc["policies"]
    ]
    cal = [doc["calibration"].get(s) for s in doc["scenarios"]]
    if all(c is not None for c in cal):
        rows.append(["best online", *(c["best_online"] for c in cal)])
        rows.append(["oracle − best online", *(cell(c["gap"]) for c in cal)])
    return header, rows


def write_document(path: Path, doc: dict[str, Any]) -> None:
    from ceda.experiments.jobs import plain

    # one line per (scenario, policy) record list would still be megabytes: compact JSON;
    # benchmarks/suite_table.py renders what people read
    write_text_atomic(path, json.dumps(plain(doc), separators=(",", ":"), allow_nan=False) + "\n")


def load_document(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise CedaError(f"cannot read the suite results {str(p)!r}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != SUITE_FORMAT:
        raise CedaError(f"{str(p)!r} is not a `ceda evaluate --suite` result ({SUITE_FORMAT})")
    return doc


def default_cache(json_out: Path | None) -> Path | None:
    """Where a suite run caches its jobs unless told: beside its JSON (``x.json`` ->
    ``x.jobs/``); nowhere when there is no JSON either."""
    return None if json_out is None else json_out.with_suffix(".jobs")


def evaluate_suite(
    run: SuiteRun,
    workers: int = 1,
    cache: Path | None = None,
    json_out: Path | None = None,
    quiet: bool = False,
) -> dict[str, Any]:
    """``ceda evaluate --suite``: check, run with a progress bar (cached), print the one
    table, write the JSON. Raises :class:`CedaError` on bad input."""
    from rich.progress import Progress

    from ceda.cli.tables import print_table
    from ceda.experiments.backends import make_backend
    from ceda.experiments.pipeline import jobs_summary

    run.check()
    cache = cache if cache is not None else default_cache(json_out)
    jobs = run.jobs()
    backend = make_backend("local", workers)
    try:
        with Progress(transient=True, disable=quiet) as progress:
            task = progress.add_task(f"{run.suite} suite", total=len(jobs))
            doc = run_suite(run, backend, cache, on_job=lambda job, _: progress.advance(task))
    finally:
        backend.close()
    print_table(rich_table(doc))
    if not quiet:
        where = f" (cache {cache})" if cache is not None else ""
        print(f"jobs: {jobs_summary(**doc['jobs'])}{where}")
    if json_out is not None:
        write_document(json_out, doc)
    return doc


WIDE = 8  # scenarios beyond which the printed table has a row per scenario


def rich_table(doc: dict[str, Any]) -> Any:
    from rich.table import Table

    last = doc["seed"] + doc["episodes"] - 1
    table = Table(
        title=f"{doc['suite']} suite: η, {doc['episodes']} episodes per scenario, seeds "
        f"{doc['seed']}..{last} (mean ± 95% CI)"
    )
    header, rows = table_rows(doc)
    if len(header) - 1 > WIDE:  # many scenarios (the random suite's 60): a row each
        header, rows = (
            ["scenario", *(r[0] for r in rows)],
            [[header[j], *(r[j] for r in rows)] for j in range(1, len(header))],
        )
    for i, col in enumerate(header):
        table.add_column(col, justify="left" if i == 0 else "right", style="bold" if i == 0 else "")
    for row in rows:
        table.add_row(*row)
    return table
