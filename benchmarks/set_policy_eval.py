"""The token-set CEDA against the planners: issue 16's targets, measured (model card).

Jobs, in this order (each cached in ``--cache`` as it finishes, so a stopped run resumes;
a cache file counts only while its spec's digest matches: the resolved world, the seeds,
the checkpoint's sha256 and the code that runs, ``ceda.experiments.identity``):

1. ``hard``: every hard-suite scenario, centralized and decentralized execution;
2. ``paper``: the paper's six scenarios, centralized;
3. ``held_out``: the generalization grid (``ceda.agents.worlds.HELD_OUT``: parameters no
   training world used), the set policy and the online planners ``--planners``;
4. ``ablation``: the hard suite with the triage or the timer features zeroed.

Episode i of a job uses seed ``--seed + i`` (evaluation seeds 0–99 by default), the same
episodes the committed baseline tables used (``docs/results/suite_hard.json``,
``suite_paper.json``), so differences against them are paired per episode.

    python benchmarks/set_policy_eval.py --policy runs/set_v1/best.pt --episodes 100 \
        --workers 2 --out docs/results/set_policy_eval.json
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ceda.agents.worlds import HELD_OUT
from ceda.config import (
    HARD_SCENARIOS,
    PAPER_SCENARIOS,
    SCENARIOS,
    EnvConfig,
    from_dict,
    write_text_atomic,
)
from ceda.experiments.definitions import Job, checkpoint_ref, episodes_spec
from ceda.experiments.stats import mean_ci, summarize

KEYS = ("eta", "delivered", "unserved_w3", "landed_all", "drone_collisions")
NUM_ENVS = 25  # worlds per batch (part of the cache key)


def world(scenario: str) -> EnvConfig:
    if scenario in HELD_OUT:
        base, fields = HELD_OUT[scenario]
        return from_dict(EnvConfig, {**SCENARIOS[base], **fields})
    return from_dict(EnvConfig, SCENARIOS[scenario])


@functools.cache
def policy_name(policy: str) -> str:
    """A checkpoint by its stem and content (two runs' ``best.pt`` must not share cached
    episodes), a registered policy by its name."""
    if not policy.endswith(".pt"):
        return policy
    from ceda.experiments.definitions import file_digest

    return f"{Path(policy).stem}-{file_digest(policy)[:12]}"


def result_key(
    part: str, scenario: str, name: str, execution: str = "centralized", abl: str = "none"
) -> str:
    """A row of the result JSON (and the name of its cache file)."""
    return f"{part}__{scenario}__{name}__{execution}__{abl}"


class EvalJob(Job):
    """A ``ceda reproduce`` job whose cache file keeps this script's flat name."""

    @property
    def key(self) -> str:
        ref = self.policy
        abl = "+".join(ref.ablate) or "none"
        return result_key(self.experiment, self.scenario, ref.slug, ref.execution, abl)


def jobs(policy: str, planners: list[str], episodes: int, seed: int) -> list[EvalJob]:
    out = []

    def add(
        part: str,
        scenario: str,
        pol: str = policy,
        execution: str = "centralized",
        ablate: Sequence[str] = (),
    ) -> None:
        ref = checkpoint_ref(pol, policy_name(pol), pol, execution=execution, ablate=tuple(ablate))
        spec = episodes_spec(world(scenario), ref, seed, seed + episodes, NUM_ENVS)
        out.append(EvalJob(part, scenario, ref, (seed, seed + episodes), spec))

    for s in HARD_SCENARIOS:
        add("hard", s)
        add("hard", s, execution="decentralized")
    for s in PAPER_SCENARIOS:
        add("paper", s)
    for s in HELD_OUT:
        add("held_out", s)
        for p in planners:
            add("held_out", s, pol=p)
    for s in HARD_SCENARIOS:
        for g in ("triage", "timers"):
            add("ablation", s, ablate=(g,))
    return out


def paired(a: list[dict], b: list[dict]) -> dict[str, float]:
    d = [x["eta"] - y["eta"] for x, y in zip(a, b, strict=True)]
    return mean_ci(d)


def best_online(suite: dict, scenario: str) -> tuple[str, list[dict]]:
    online = {p: r for p, r in suite["results"][scenario].items() if p not in ("oracle",)}
    name = max(online, key=lambda p: online[p]["summary"]["eta"]["mean"])
    return name, online[name]["episodes"]


@functools.cache
def committed_suite(name: str) -> dict:
    return json.loads(Path(f"docs/results/suite_{name}.json").read_text())


def assemble(done: dict[str, list[dict]], todo: list[EvalJob], planners: list[str]) -> dict:
    table: dict[str, Any] = {}
    for job in todo:
        k = job.key
        if k not in done:
            continue
        recs = done[k]
        row = {m: summarize(recs)[m] for m in KEYS}
        part = job.experiment
        suite = (
            committed_suite("hard")
            if part in ("hard", "ablation")
            else committed_suite("paper")
            if part == "paper"
            else None
        )
        if suite is not None and len(recs) == suite["episodes"]:
            name, ref = best_online(suite, job.scenario)
            row["best_online"] = name
            row["best_online_eta"] = float(np.mean([r["eta"] for r in ref]))
            row["minus_best_online"] = paired(recs, ref)
        if part == "held_out" and job.policy.spec not in planners:
            ref = {p: done.get(result_key("held_out", job.scenario, p)) for p in planners}
            ref = {p: r for p, r in ref.items() if r is not None and len(r) == len(recs)}
            if ref:
                name = max(ref, key=lambda p: np.mean([r["eta"] for r in ref[p]]))
                row["best_online"] = name
                row["best_online_eta"] = float(np.mean([r["eta"] for r in ref[name]]))
                row["minus_best_online"] = paired(recs, ref[name])
                naive = ref.get("naive_nnpw")
                if naive is not None:
                    row["minus_naive_nnpw"] = paired(recs, naive)
        table[k] = row
    return table


def markdown(result: dict) -> str:
    """The tables of docs/ceda-set.md, from this script's JSON."""
    res = result["results"]
    name = result.get("name", Path(result["policy"]).stem)  # files before the digest: stem

    def get(part: str, s: str, ex: str = "centralized", abl: str = "none") -> dict | None:
        return res.get(result_key(part, s, name, ex, abl))

    def ci(x: dict) -> str:
        return f"{x['mean']:.3f} ± {x['mean'] - x['ci95_low']:.3f}"

    lines = [
        "| scenario | η CEDA (centralized) | η decentralized | best online | η best online "
        "| CEDA − best online (paired 95 % CI) | η no triage | η no timers |",
        "|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for s in HARD_SCENARIOS:
        c, d = get("hard", s), get("hard", s, "decentralized")
        t, m = get("ablation", s, abl="triage"), get("ablation", s, abl="timers")
        if c is None:
            continue
        lines.append(
            f"| `{s}` | {ci(c['eta'])} | {ci(d['eta']) if d else '—'} "
            f"| {c.get('best_online', '—')} "
            f"| {c.get('best_online_eta', float('nan')):.3f} "
            f"| {ci(c['minus_best_online']) if 'minus_best_online' in c else '—'} "
            f"| {ci(t['eta']) if t else '—'} | {ci(m['eta']) if m else '—'} |"
        )
    lines += [
        "",
        "| scenario | η CEDA | best heuristic | η best | CEDA − best (paired) |",
        "|---|---:|---|---:|---:|",
    ]
    for s in PAPER_SCENARIOS:
        c = get("paper", s)
        if c is not None and "minus_best_online" in c:
            lines.append(
                f"| `{s}` | {ci(c['eta'])} | {c['best_online']} | "
                f"{c['best_online_eta']:.3f} | {ci(c['minus_best_online'])} |"
            )
    lines += [
        "",
        "| held-out point | what changed | η CEDA | "
        + " | ".join(f"η {p}" for p in result["planners"])
        + " | CEDA − best planner (paired) |",
        "|---|---|---:|" + "---:|" * len(result["planners"]) + "---:|",
    ]
    for s, (base, fields) in HELD_OUT.items():
        c = get("held_out", s)
        if c is None:
            continue
        ps = [res.get(result_key("held_out", s, p)) for p in result["planners"]]
        cells = " | ".join(f"{x['eta']['mean']:.3f}" if x else "—" for x in ps)
        what = f"{base}, " + ", ".join(f"{k} {v}" for k, v in fields.items())
        diff = ci(c["minus_best_online"]) if "minus_best_online" in c else "—"
        lines.append(f"| `{s}` | {what} | {ci(c['eta'])} | {cells} | {diff} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--planners", default="naive_nnpw,smart_edf,smart_nnpw")
    ap.add_argument("--parts", default="hard,paper,held_out,ablation")
    ap.add_argument("--planners-only", action="store_true", help="only the planners' jobs")
    ap.add_argument("--cache", default="/tmp/set_eval_cache")
    ap.add_argument("--tables", help="write the markdown tables here (from --out) and stop")
    ap.add_argument("--out", default="docs/results/set_policy_eval.json")
    a = ap.parse_args()
    if a.tables:
        write_text_atomic(Path(a.tables), markdown(json.loads(Path(a.out).read_text())))
        return
    planners = [p for p in a.planners.split(",") if p]
    parts = set(a.parts.split(","))
    todo = [j for j in jobs(a.policy, planners, a.episodes, a.seed) if j.experiment in parts]
    if a.planners_only:
        todo = [j for j in todo if j.policy.spec != a.policy]
    run(a, planners, todo)


def run(a: argparse.Namespace, planners: list[str], todo: list[EvalJob]) -> None:
    """Run (or reuse from ``--cache``) every job; rewrite ``--out`` after each new one."""
    from ceda.experiments.backends import make_backend
    from ceda.experiments.pipeline import RunLog, job_path, load_cached, run_jobs

    cache = Path(a.cache)
    done: dict[str, list[dict]] = {}
    log = RunLog()

    def write() -> None:
        result = {
            "policy": a.policy,
            "name": policy_name(a.policy),
            "episodes": a.episodes,
            "seed": a.seed,
            "planners": planners,
            "held_out": {k: v for k, v in HELD_OUT.items()},
            "jobs": log.counts(),
            "results": assemble(done, todo, planners),
        }
        write_text_atomic(Path(a.out), json.dumps(result, indent=1, default=str) + "\n")

    def on_job(job: Job, state: str) -> None:
        if state == "failed":
            print(f"{job.key}: failed: {log.failed[job.key]}", flush=True)
            return
        cached = load_cached(job_path(cache, job), job.digest)
        assert cached is not None  # run_jobs wrote it before telling
        done[job.key] = cached["records"]
        if state == "computed":
            write()
            eta = np.mean([r["eta"] for r in done[job.key] if r["eta"] is not None])
            print(f"{job.key}: eta {eta:.3f}", flush=True)

    backend = make_backend("local", a.workers)
    try:
        run_jobs(todo, cache, backend, log, on_job=on_job)
    finally:
        backend.close()
    write()
    print(f"jobs: {log.summary()} (cache {cache})", flush=True)
    if log.failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
