"""Run a plan's jobs with a cache on disk, then write the report.

The pipeline imports the report (``ceda.experiments.report``), never the other way round.

Each finished job is written at once (atomically) to ``DIR/jobs/<key>.json`` with its
spec and the spec's digest; a rerun loads every file whose digest still matches and
computes the rest, so an interrupted ``ceda reproduce`` resumes where it stopped. The
spec holds the code identity of the policy (:mod:`ceda.experiments.identity`): a file
made by other code is stale, recomputed, and the run log says why
(:attr:`RunLog.stale`). Jobs with identical specs (the baseline scenario at p_fail 0.3 is
also a stress-grid cell) are computed once.
"""

from __future__ import annotations

import json
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ceda.config import write_text_atomic
from ceda.errors import CedaError
from ceda.experiments.definitions import (
    REFERENCE_SCENARIO,
    Job,
    Options,
    Plan,
    build_plan,
    choose_episode,
    trajectory_job,
)
from ceda.experiments.identity import why_stale
from ceda.experiments.jobs import plain
from ceda.experiments.report import records_of, write_report

JOB_FORMAT = "ceda-reproduce-job"
JOB_VERSION = 2  # 2: the spec holds the code identity

# (job, "cached" | "computed" | "failed") after each job
OnJob = Callable[[Job, str], None]


class Interrupted(CedaError):
    """The run stopped before every job finished (what finished is cached)."""


class JobsFailed(CedaError):
    """Some jobs raised; the message names them."""


@dataclass
class RunLog:
    computed: list[str] = field(default_factory=list)
    cached: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    # computed jobs whose cached file was made from another spec: key -> why
    stale: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0
    job_wall_s: float = 0.0  # summed over computed jobs (CPU-side cost)

    def to_dict(self) -> dict[str, Any]:
        return {
            "computed": self.computed,
            "cached": self.cached,
            "stale": self.stale,
            "failed": self.failed,
            "wall_s": self.wall_s,
            "job_wall_s": self.job_wall_s,
        }

    def counts(self) -> dict[str, Any]:
        """What a run's document records of its jobs."""
        return {"computed": len(self.computed), "reused": len(self.cached), "stale": self.stale}

    def summary(self) -> str:
        return jobs_summary(len(self.computed), len(self.cached), self.stale, len(self.failed))


def jobs_summary(computed: int, reused: int, stale: Mapping[str, str], failed: int = 0) -> str:
    """One line: ``computed N, reused M`` and why the stale files were recomputed."""
    text = f"computed {computed}, reused {reused}"
    if stale:
        why = Counter(stale.values()).most_common()
        shown = "; ".join(f"{reason} ×{n}" for reason, n in why[:3])
        more = f"; {len(why) - 3} other reasons" if len(why) > 3 else ""
        text += f" ({len(stale)} of the computed were stale: {shown}{more})"
    if failed:
        text += f", failed {failed}"
    return text


def job_path(cache: Path, job: Job) -> Path:
    return cache / f"{job.key}.json"


def read_job(path: Path) -> dict[str, Any] | None:
    """A cache file's payload, or ``None`` if missing, torn or not a job file."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("format") == JOB_FORMAT else None


def load_cached(path: Path, digest: str) -> dict[str, Any] | None:
    """The cached result, or ``None`` if missing, torn, or made from another spec."""
    data = read_job(path)
    if data is None or data.get("digest") != digest or "result" not in data:
        return None
    return data["result"]


def stale_reason(path: Path, job: Job) -> str | None:
    """Why the file at ``path`` does not answer for ``job``; ``None`` when there is none."""
    if not path.exists():
        return None
    data = read_job(path)
    if data is None:
        return "unreadable, or an older format"
    return why_stale(data.get("spec") or {}, job.spec)


def save_result(path: Path, job: Job, result: dict[str, Any]) -> None:
    payload = {
        "format": JOB_FORMAT,
        "version": JOB_VERSION,
        "key": job.key,
        "digest": job.digest,
        "experiment": job.experiment,
        "scenario": job.scenario,
        "policy": job.policy.label,
        "seeds": list(job.seeds),
        "spec": job.spec,
        "result": plain(result),
    }
    write_text_atomic(path, json.dumps(payload, allow_nan=False, separators=(",", ":")))


def run_jobs(
    jobs: Sequence[Job],
    cache: Path,
    backend: Any,
    log: RunLog,
    *,
    fresh: bool = False,
    stop_after: int | None = None,
    on_job: OnJob | None = None,
) -> dict[str, dict[str, Any]]:
    """Results by job key: cached where valid, computed through ``backend`` otherwise.

    ``stop_after`` stops once that many jobs have been computed in this whole run (counted
    in ``log``): a test hook that simulates an interruption at a job boundary.
    """
    results: dict[str, dict[str, Any]] = {}
    by_digest: dict[str, list[Job]] = defaultdict(list)
    stale: dict[str, str] = {}
    for job in jobs:
        hit = None if fresh else load_cached(job_path(cache, job), job.digest)
        if hit is not None:
            results[job.key] = hit
            log.cached.append(job.key)
            if on_job:
                on_job(job, "cached")
        else:
            reason = None if fresh else stale_reason(job_path(cache, job), job)
            if reason is not None:
                stale[job.key] = reason
            by_digest[job.digest].append(job)
    # identical specs across experiments: a cached twin answers for the others
    for digest, group in list(by_digest.items()):
        twin = next((results[j.key] for j in jobs if j.digest == digest and j.key in results), None)
        if twin is not None:
            for job in group:
                save_result(job_path(cache, job), job, twin)
                results[job.key] = twin
                log.cached.append(job.key)
                if on_job:
                    on_job(job, "cached")
            del by_digest[digest]
    todo = list(by_digest.values())
    if not todo:
        return results
    if stop_after is not None and len(log.computed) >= stop_after:
        raise Interrupted(f"stopped before any new job ({stop_after} computed)")
    outcomes = backend.run([group[0].spec for group in todo])
    try:
        for outcome in outcomes:
            group = todo[outcome.index]
            if outcome.error is not None:
                for job in group:
                    log.failed[job.key] = outcome.error
                    if on_job:
                        on_job(job, "failed")
                continue
            assert outcome.result is not None
            log.job_wall_s += float(outcome.result.get("wall_s", 0.0))
            for job in group:
                save_result(job_path(cache, job), job, outcome.result)
                results[job.key] = plain(outcome.result)
                log.computed.append(job.key)
                if job.key in stale:
                    log.stale[job.key] = stale[job.key]
                if on_job:
                    on_job(job, "computed")
            if stop_after is not None and len(log.computed) >= stop_after:
                raise Interrupted(f"stopped after {len(log.computed)} computed jobs (--stop-after)")
    finally:
        close = getattr(outcomes, "close", None)
        if close is not None:
            close()  # cancel what has not started
    return results


@dataclass
class Outcome:
    plan: Plan
    log: RunLog
    results: dict[str, dict[str, Any]]
    files: list[Path]
    trajectory: Job | None
    backend: str


def reproduce(
    opts: Options,
    backend_factory: Callable[[], Any],
    *,
    fresh: bool = False,
    stop_after: int | None = None,
    on_plan: Callable[[Plan, int], None] | None = None,
    on_job: OnJob | None = None,
    command: str = "",
    plan: Plan | None = None,
) -> Outcome:
    """Plan (unless ``plan`` is given), run (cached), and write every figure, table and
    ``report.md`` into ``opts.out``. ``on_plan(plan, total_jobs)`` fires before the first
    job."""
    t0 = time.perf_counter()
    if plan is None:
        plan = build_plan(opts)
    out = Path(opts.out)
    cache = out / "jobs"
    log = RunLog()
    needs_trajectory = plan.selected("trajectory")
    if on_plan:
        on_plan(plan, len(plan.jobs) + int(needs_trajectory))
    backend = backend_factory()
    traj: Job | None = None
    describe = getattr(backend, "describe", lambda: backend.name)()
    try:
        results = run_jobs(
            plan.jobs, cache, backend, log, fresh=fresh, stop_after=stop_after, on_job=on_job
        )
        if needs_trajectory:
            groups = records_of(plan.jobs, results)
            base = groups.get(("baselines", REFERENCE_SCENARIO, plan.primary.label), [])
            seed, rule = choose_episode(base, opts.seed)
            traj = trajectory_job(opts, plan.primary, seed, rule)
            results.update(
                run_jobs(
                    [traj], cache, backend, log, fresh=fresh, stop_after=stop_after, on_job=on_job
                )
            )
    finally:
        log.wall_s = time.perf_counter() - t0
        write_text_atomic(cache / "last_run.json", json.dumps(log.to_dict(), indent=1))
        backend.close()
    if log.failed:
        first = next(iter(log.failed.items()))
        raise JobsFailed(
            f"{len(log.failed)} job(s) failed (listed in {cache / 'last_run.json'}); "
            f"first: {first[0]}: {first[1]}"
        )
    files = write_report(plan, results, traj, log, out, backend=describe, command=command)
    log.wall_s = time.perf_counter() - t0
    write_text_atomic(cache / "last_run.json", json.dumps(log.to_dict(), indent=1))
    return Outcome(plan, log, results, files, traj, describe)
