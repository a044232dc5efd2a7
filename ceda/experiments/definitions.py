"""The paper's experiments (SPEC §7) as lists of jobs over the evaluation harness.

A job is one (experiment, scenario, policy, seed range) and a plain-data spec that
:func:`ceda.experiments.jobs.execute` runs. Its cache file is named by the first four
(``jobs/<experiment>/<scenario>__<policy>__s<first>-<last>.json``), and the spec's digest
(:func:`spec_digest`) is stored inside. The spec holds what makes the result: the
resolved config, the seeds, the checkpoint's sha256 and the code that runs
(:func:`ceda.experiments.identity.code_identity`), so a cached file made from another
config, checkpoint, policy or planner source is recomputed, never silently reused.

Episode ``i`` of a job range starting at seed ``S`` uses seed ``S + i`` (as
``ceda evaluate``), so every policy and every experiment meets the same episodes, and
splitting a range into chunks does not change any record.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ceda.config import PAPER_SCENARIOS, EnvConfig, apply_overrides
from ceda.env.observation import ABLATION_GROUPS
from ceda.errors import CedaError
from ceda.experiments.stats import mean_ci

EXPERIMENTS = ("baselines", "stress", "ablation", "curves", "trajectory", "fleet", "stats", "hard")
BASELINE_POLICIES = (
    "random",
    "naive_nnpw",
    "smart_edf",
    "smart_nnpw",
    "slf",
    "pds",
    "vrp",
    "oracle",
)
# the cross-layer stress grid: network axis × application-load axis (named scenarios)
STRESS_P_FAIL = (0.0, 0.3, 0.6)
STRESS_LOADS = (("light", "light_load"), ("baseline", "baseline"), ("heavy", "heavy_load"))
FLEET_SIZES = (2, 3, 4)
FLEET_SCENARIOS = ("baseline", "dense_patients")
FLEET_POLICIES = ("smart_edf", "vrp")
# the scenario of the ablation and of the trajectory figure (paper §5.2, §5.8)
REFERENCE_SCENARIO = "baseline"
QUICK_EPISODES = 4
FULL_EPISODES = 100
DEFAULT_CHUNK = 25


@dataclass(frozen=True)
class PolicyRef:
    """One policy as the jobs name it: a display label, a file-safe slug and what
    :func:`ceda.policies.resolve.resolve_policy` takes."""

    label: str
    slug: str
    spec: str
    execution: str = "centralized"
    ablate: tuple[str, ...] = ()
    digest: str | None = None  # a checkpoint file's sha256 (part of the cache key)
    learned: bool = False


def heuristic(name: str) -> PolicyRef:
    return PolicyRef(name, name, name)


@dataclass(frozen=True)
class Learned:
    """The learned policy of this reproduction and what it supports."""

    spec: str  # checkpoint path (absolute) or registered name
    source: str  # "--policy", "--run" or "shipped"
    digest: str | None
    modes: tuple[str, ...]  # execution modes it accepts
    groups: tuple[str, ...]  # the feature groups it can zero (ABLATION_GROUPS order)
    any_fleet: bool = False  # one network for every N (the token-set CEDA)

    @property
    def ablation(self) -> bool:
        return bool(self.groups)

    def ref(self, execution: str = "centralized", ablate: Sequence[str] = ()) -> PolicyRef:
        if ablate:
            label = "CEDA full" if list(ablate) == ["none"] else f"CEDA no {'+'.join(ablate)}"
            slug = "ceda-full" if list(ablate) == ["none"] else f"ceda-no-{'-'.join(ablate)}"
            groups = tuple(g for g in ablate if g != "none")
        else:
            label, slug, groups = f"CEDA ({execution})", f"ceda-{execution}", ()
        return PolicyRef(label, slug, self.spec, execution, groups, self.digest, learned=True)


@dataclass(frozen=True)
class Job:
    experiment: str
    scenario: str  # a scenario label (``heavy_load@p0.6``, ``dense_patients@N3``)
    policy: PolicyRef
    seeds: tuple[int, int]  # [first, stop)
    spec: dict[str, Any] = field(compare=False, hash=False)

    @property
    def key(self) -> str:
        first, stop = self.seeds
        return f"{self.experiment}/{self.scenario}__{self.policy.slug}__s{first}-{stop - 1}"

    @property
    def group(self) -> tuple[str, str, str]:
        """What chunks of one (experiment, scenario, policy) share."""
        return (self.experiment, self.scenario, self.policy.label)

    @property
    def digest(self) -> str:
        return spec_digest(self.spec)


def spec_digest(spec: dict[str, Any]) -> str:
    """The cache key of a job spec. An episodes job's checkpoint counts by its sha256
    (``policy_digest``), not by where the file lies: its records do not name the policy,
    so the same bytes under another path (another checkout) reuse the result."""
    if spec.get("kind") == "episodes" and spec.get("policy_digest"):
        spec = {k: v for k, v in spec.items() if k != "policy"}
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_digest(path: str | Path) -> str:
    """A short sha256 prefix of a file, for names (cache keys use :func:`sha256_file`)."""
    return sha256_file(path)[:16]


def checkpoint_ref(label: str, slug: str, spec: str, **kw: Any) -> PolicyRef:
    """A ref to ``spec`` (a registered name or a checkpoint) carrying a checkpoint's
    sha256: the file is hashed now, once per plan, so a rewritten file is a new key."""
    from ceda.policies.resolve import SHIPPED, is_checkpoint, shipped_checkpoint

    digest = None
    if is_checkpoint(spec):
        digest = sha256_file(shipped_checkpoint(spec) if spec in SHIPPED else spec)
    return PolicyRef(label, slug, spec, digest=digest, learned=digest is not None, **kw)


def episodes_spec(
    cfg: EnvConfig, ref: PolicyRef, first: int, stop: int, num_envs: int
) -> dict[str, Any]:
    """The spec of episodes ``first .. stop - 1`` of ``ref`` on ``cfg`` (see
    :func:`ceda.experiments.jobs.episodes_job`), with the code that makes them."""
    from ceda.experiments.identity import code_identity

    return {
        "kind": "episodes",
        "env": cfg.to_dict(),
        "policy": ref.spec,
        "policy_digest": ref.digest,
        "execution": ref.execution,
        "ablate": list(ref.ablate),
        "episodes": stop - first,
        "seed": first,
        # part of the spec (so of the cache key): a fixed batch gives the network the
        # same batch shapes whatever the backend
        "num_envs": num_envs,
        "code": code_identity(ref.spec, "episodes"),
    }


@dataclass
class Options:
    """What ``ceda reproduce`` was asked for (plain values; the CLI fills it)."""

    out: Path
    quick: bool = False
    episodes: int | None = None  # per (experiment, scenario, policy)
    seed: int = 0
    policy: str | None = None
    run: Path | None = None
    fleet_policies: dict[int, str] = field(default_factory=dict)
    overrides: tuple[str, ...] = ()
    only: tuple[str, ...] = ()  # empty: every experiment
    chunk: int | None = None
    num_envs: int = 8

    @property
    def episodes_per_job(self) -> int:
        if self.episodes is not None:
            return self.episodes
        return QUICK_EPISODES if self.quick else FULL_EPISODES

    @property
    def chunk_size(self) -> int:
        if self.chunk is not None:
            return self.chunk
        # quick runs are one job per combination; full runs are cut so that an
        # interruption loses little and the pool stays busy to the end
        return self.episodes_per_job if self.quick else DEFAULT_CHUNK


@dataclass
class Plan:
    options: Options
    experiments: tuple[str, ...]  # what is reported
    learned: Learned | None
    primary: PolicyRef  # the learned policy (centralized) or smart_edf
    jobs: list[Job]
    notes: list[str]
    fleet_learned: dict[int, PolicyRef]

    def jobs_of(self, experiment: str) -> list[Job]:
        return [j for j in self.jobs if j.experiment == experiment]

    def selected(self, experiment: str) -> bool:
        return experiment in self.experiments


# --------------------------------------------------------------------------- configs


def scenario_config(name: str, overrides: Sequence[str] = (), **changes: Any) -> EnvConfig:
    """A named scenario, then the ``--set`` overrides, then the experiment's own variable
    (``p_fail`` of a stress cell, ``num_drones`` of a fleet size), which always wins."""
    cfg = EnvConfig.scenario(name)
    if overrides:
        cfg = apply_overrides(cfg, list(overrides), prefix="env")
    return cfg.replace(**changes) if changes else cfg


def seed_ranges(seed: int, episodes: int, chunk: int) -> list[tuple[int, int]]:
    return [(seed + a, seed + min(a + chunk, episodes)) for a in range(0, episodes, chunk)]


def episode_jobs(
    experiment: str, scenario: str, cfg: EnvConfig, ref: PolicyRef, opts: Options
) -> list[Job]:
    ranges = seed_ranges(opts.seed, opts.episodes_per_job, opts.chunk_size)
    return [
        Job(experiment, scenario, ref, (a, b), episodes_spec(cfg, ref, a, b, opts.num_envs))
        for a, b in ranges
    ]


# --------------------------------------------------------------------------- policies


def resolve_learned(opts: Options, notes: list[str]) -> Learned | None:
    """``--policy``; else ``RUN/best.pt`` of ``--run``; else a registered ``ceda``
    policy; else none (the experiments that need one are skipped with a note)."""
    from ceda.policies.base import available
    from ceda.policies.resolve import SHIPPED, resolve_policy, shipped_checkpoint

    cfg = scenario_config(REFERENCE_SCENARIO, opts.overrides)
    if opts.policy is not None:
        path = Path(opts.policy)
        if opts.policy in SHIPPED:
            path = shipped_checkpoint(opts.policy)
            spec, source, digest = str(path), "--policy", sha256_file(path)
        elif path.is_file():
            spec, source, digest = str(path.resolve()), "--policy", sha256_file(path)
        elif opts.policy in available():
            spec, source, digest = opts.policy, "--policy", None
        else:
            raise CedaError(
                f"--policy {opts.policy!r}: no such checkpoint file (nor a registered policy)"
            )
        resolve_policy(spec, cfg)  # fits this world? (N, M, view) -> CheckpointError
    elif opts.run is not None and (opts.run / "best.pt").is_file():
        path = opts.run / "best.pt"
        spec, source, digest = str(path.resolve()), "--run", sha256_file(path)
        resolve_policy(spec, cfg)
    else:
        try:
            path = shipped_checkpoint("ceda")
            resolve_policy(str(path), cfg)
        except CedaError:
            notes.append(
                "No learned policy: pass --policy CHECKPOINT (or --run RUN_DIR with a best.pt) "
                "to evaluate CEDA; the CEDA rows, the ablation and CEDA in the fleet scaling "
                "are omitted, and smart_edf stands in for it in the stress grid, the "
                "trajectory figure and the pairwise tests."
            )
            return None
        spec, source, digest = str(path), "shipped", sha256_file(path)
    modes = ["centralized"]
    try:
        resolve_policy(spec, cfg, "decentralized")
        modes.append("decentralized")
    except CedaError as exc:
        notes.append(f"The learned policy {spec!r} has no decentralized execution here: {exc}")
    groups, refused = [], []
    for g in ABLATION_GROUPS:
        try:
            resolve_policy(spec, cfg, "centralized", (g,))
            groups.append(g)
        except CedaError as exc:
            refused.append(f"{g} ({exc})")
    if refused:
        notes.append(f"The learned policy {spec!r} cannot zero: {'; '.join(refused)}")
    return Learned(spec, source, digest, tuple(modes), tuple(groups), any_fleet(spec))


def any_fleet(spec: str) -> bool:
    """Does one network play every fleet size (a token-set checkpoint)?"""
    from ceda.policies.resolve import is_set_checkpoint

    path = Path(spec)
    return path.is_file() and is_set_checkpoint(path)


def resolve_fleet(opts: Options, learned: Learned | None) -> dict[int, PolicyRef]:
    """CEDA per fleet size: ``--fleet-policy N=CHECKPOINT``, and the main learned policy
    for the size it was trained for."""
    from ceda.policies.resolve import resolve_policy

    out: dict[int, PolicyRef] = {}
    base = scenario_config(REFERENCE_SCENARIO, opts.overrides)
    if learned is not None and learned.any_fleet:
        out.update({n: learned.ref() for n in FLEET_SIZES})
    elif learned is not None and base.num_drones in FLEET_SIZES:
        out[base.num_drones] = learned.ref()
    for n, spec in sorted(opts.fleet_policies.items()):
        if n not in FLEET_SIZES:
            raise CedaError(
                f"--fleet-policy {n}=...: fleet sizes are {', '.join(map(str, FLEET_SIZES))}"
            )
        path = Path(spec)
        if not path.is_file():
            raise CedaError(f"--fleet-policy {n}={spec!r}: no such checkpoint file")
        resolve_policy(str(path.resolve()), base.replace(num_drones=n))
        out[n] = checkpoint_ref("CEDA (centralized)", "ceda-centralized", str(path.resolve()))
    return out


# --------------------------------------------------------------------------- experiments


def baselines_jobs(opts: Options, learned: Learned | None) -> list[Job]:
    """(a) every policy on the six paper scenarios; CEDA in both execution modes."""
    refs = [learned.ref(m) for m in learned.modes] if learned else []
    refs += [heuristic(p) for p in BASELINE_POLICIES]
    jobs: list[Job] = []
    for scenario in PAPER_SCENARIOS:
        cfg = scenario_config(scenario, opts.overrides)
        for ref in refs:
            jobs += episode_jobs("baselines", scenario, cfg, ref, opts)
    return jobs


def stress_label(load_scenario: str, p_fail: float) -> str:
    return f"{load_scenario}@p{p_fail:.1f}"


def stress_policies(primary: PolicyRef) -> list[PolicyRef]:
    # smart_edf rides along with a learned policy: the grid then also shows whether the
    # learned policy's edge survives the stress (the paper's question)
    return [primary, heuristic("smart_edf")] if primary.learned else [primary]


def stress_jobs(opts: Options, primary: PolicyRef) -> list[Job]:
    """(b) the 3 × 3 cross-layer stress grid: p_fail × application load."""
    jobs: list[Job] = []
    for _, load in STRESS_LOADS:
        for p in STRESS_P_FAIL:
            cfg = scenario_config(load, opts.overrides, p_fail=p)
            for ref in stress_policies(primary):
                jobs += episode_jobs("stress", stress_label(load, p), cfg, ref, opts)
    return jobs


def ablation_jobs(opts: Options, learned: Learned) -> list[Job]:
    """(c) zero one feature group at evaluation, same network (``none``: the full model)."""
    cfg = scenario_config(REFERENCE_SCENARIO, opts.overrides)
    jobs: list[Job] = []
    for group in ("none", *learned.groups):
        jobs += episode_jobs("ablation", REFERENCE_SCENARIO, cfg, learned.ref(ablate=[group]), opts)
    return jobs


def fleet_label(scenario: str, n: int) -> str:
    return f"{scenario}@N{n}"


def fleet_jobs(opts: Options, fleet_learned: dict[int, PolicyRef]) -> list[Job]:
    """(f) fleet sizes N ∈ {2, 3, 4} on baseline and dense_patients."""
    jobs: list[Job] = []
    for n in FLEET_SIZES:
        for scenario in FLEET_SCENARIOS:
            # landing zones: the default corners for N drones (a --set list of zones is for
            # the base fleet and cannot fit every N)
            cfg = scenario_config(scenario, opts.overrides, num_drones=n, landing_zones=None)
            refs = [heuristic(p) for p in FLEET_POLICIES]
            if n in fleet_learned:
                refs.insert(0, fleet_learned[n])
            for ref in refs:
                jobs += episode_jobs("fleet", fleet_label(scenario, n), cfg, ref, opts)
    return jobs


def trajectory_job(opts: Options, primary: PolicyRef, seed: int, rule: str = "") -> Job:
    """(e) one recorded episode of the primary policy on the reference scenario."""
    from ceda.experiments.identity import code_identity

    cfg = scenario_config(REFERENCE_SCENARIO, opts.overrides)
    spec = {
        "kind": "trace",
        "env": cfg.to_dict(),
        "policy": primary.spec,
        "policy_digest": primary.digest,
        "seed": seed,
        "scenario": REFERENCE_SCENARIO,
        "rule": rule,  # how the episode was chosen (the figure's caption)
        "code": code_identity(primary.spec, "trace"),
    }
    return Job("trajectory", REFERENCE_SCENARIO, primary, (seed, seed + 1), spec)


def choose_episode(records: Sequence[dict[str, Any]], first_seed: int) -> tuple[int, str]:
    """The representative episode (paper Fig. 6 shows a full mission success): the most
    deliveries first (the mission), then every drone landed, then the highest η, then the
    fewest steps; the lowest seed on ties. Returns its seed and the rule, for the caption."""
    if not records:
        return first_seed, "the first episode (no evaluated episodes to choose from)"

    def score(i: int) -> tuple[float, float, float, float, int]:
        r = records[i]
        return (r["delivered"], r["landed_all"], r["eta"] or 0.0, -r["steps"], -i)

    best = max(range(len(records)), key=score)
    return first_seed + best, (
        f"the best of the {len(records)} evaluated {REFERENCE_SCENARIO} episodes "
        "(most deliveries, then all drones landed, highest η, fewest steps)"
    )


def build_plan(opts: Options) -> Plan:
    """Validate ``opts`` and list every job (the trajectory job comes later: its seed is
    chosen from the evaluated episodes). Raises :class:`CedaError` on bad input."""
    unknown = [e for e in opts.only if e not in EXPERIMENTS]
    if unknown:
        raise CedaError(
            f"--only {','.join(unknown)}: unknown experiment; choose from {', '.join(EXPERIMENTS)}"
        )
    if opts.episodes is not None and opts.episodes < 1:
        raise CedaError(f"--episodes {opts.episodes} must be >= 1")
    if opts.chunk is not None and opts.chunk < 1:
        raise CedaError(f"--chunk {opts.chunk} must be >= 1")
    if opts.seed < 0:
        raise CedaError(f"--seed {opts.seed} must be >= 0")
    experiments = tuple(e for e in EXPERIMENTS if not opts.only or e in opts.only)
    scenario_config(REFERENCE_SCENARIO, opts.overrides)  # bad --set -> ConfigError now
    notes: list[str] = []
    if opts.run is not None:
        from ceda.experiments.curves import read_csv

        if not opts.run.is_dir():
            raise CedaError(f"--run {str(opts.run)!r} is not a folder")
        if not read_csv(opts.run / "episodes.csv"):
            raise CedaError(f"--run {str(opts.run)!r}: episodes.csv holds no finished episode")
    elif "curves" in experiments:
        notes.append(
            "No --run RUN_DIR: the training-curve figures (reward, landing, deliveries, "
            "efficiency and battery, the training panels of triage fairness) are omitted."
        )
    learned = resolve_learned(opts, notes)
    primary = learned.ref() if learned else heuristic("smart_edf")
    fleet_learned = resolve_fleet(opts, learned)

    jobs: list[Job] = []
    if "baselines" in experiments or "stats" in experiments:
        jobs += baselines_jobs(opts, learned)
    elif "trajectory" in experiments:
        # the trajectory's episode is chosen among the primary policy's baseline episodes
        cfg = scenario_config(REFERENCE_SCENARIO, opts.overrides)
        jobs += episode_jobs("baselines", REFERENCE_SCENARIO, cfg, primary, opts)
    if "stress" in experiments:
        jobs += stress_jobs(opts, primary)
    if "ablation" in experiments:
        if learned is not None and learned.ablation:
            jobs += ablation_jobs(opts, learned)
        elif learned is not None:
            notes.append("The awareness ablation is omitted: the learned policy cannot ablate.")
        else:
            notes.append("The awareness ablation is omitted: it needs a learned policy.")
    if "fleet" in experiments:
        jobs += fleet_jobs(opts, fleet_learned)
        missing = [n for n in FLEET_SIZES if n not in fleet_learned]
        if missing:
            notes.append(
                "Fleet scaling shows CEDA only for N = "
                + (", ".join(str(n) for n in sorted(fleet_learned)) or "none")
                + f"; a network is tied to its fleet size, so N = "
                f"{', '.join(map(str, missing))} need their own checkpoints "
                "(--fleet-policy N=CHECKPOINT)."
            )
    if "hard" in experiments:  # the hard suite, beyond the paper (docs/benchmark.md)
        jobs += hard_jobs(opts, learned, notes)
    if opts.overrides:
        notes.append(
            "Every scenario was changed by --set "
            + " ".join(opts.overrides)
            + ": the numbers are not the paper's configuration."
        )
    return Plan(opts, experiments, learned, primary, jobs, notes, fleet_learned)


# ------------------------------------------------------------------- the hard suite
# (here, not in ceda.experiments.suite, so the suite runner, the report and this module
# import in one direction)

# the online policies the calibration takes the best of: every registered policy that
# does not read the future (issue 25, item 4), no floor, no learned policy
# (tests/test_hard_suite.py checks it against the registry's ``reads``)
ONLINE = (
    "naive_nnpw",
    "smart_edf",
    "smart_nnpw",
    "slf",
    "pds",
    "vrp",
    "pyvrp",
    "smart_edf+relocate",
    "smart_nnpw+relocate",
    "slf+relocate",
    "pds+relocate",
    "vrp+relocate",
    "pyvrp+relocate",
    "pyvrp_msa",
)
REFERENCE = "oracle"
FLOORS = ("random", "random_targets")


def calibration(by_policy: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """Best online policy (highest mean η among :data:`ONLINE`) and the oracle's margin
    over it on the same episodes: the mean of the paired per-episode differences with its
    95 % CI. ``None`` unless the oracle and at least one online policy ran."""
    online = [n for n in ONLINE if n in by_policy]
    if REFERENCE not in by_policy or not online:
        return None

    def etas(name: str) -> np.ndarray:
        return np.array([r["eta"] for r in by_policy[name]["episodes"]], dtype=np.float64)

    best = max(online, key=lambda n: float(etas(n).mean()))
    gap = mean_ci(list(etas(REFERENCE) - etas(best)))
    floors = {n: float(etas(n).mean()) for n in FLOORS if n in by_policy}
    return {
        "best_online": best,
        "best_online_eta": float(etas(best).mean()),
        "oracle_eta": float(etas(REFERENCE).mean()),
        "gap": gap,
        "floors": floors,
    }


# what `ceda reproduce` runs on the hard suite: the floors, every online policy, the oracle
HARD_POLICIES = ("random", "random_targets", *ONLINE, REFERENCE)


def hard_jobs(opts: Any, learned: Any, notes: list[str]) -> list[Job]:
    """The ``hard`` experiment of ``ceda reproduce``: :data:`HARD_POLICIES` (and the
    learned policy where its input size fits the world) on every hard scenario, with the
    reproduction's episodes, seeds, chunks and ``--set`` overrides."""
    from ceda.config import HARD_SCENARIOS
    from ceda.policies.resolve import resolve_policy

    jobs: list[Job] = []
    unfit: list[str] = []
    for scenario in HARD_SCENARIOS:
        cfg = scenario_config(scenario, opts.overrides)
        refs = [heuristic(p) for p in HARD_POLICIES]
        if learned is not None:
            try:
                resolve_policy(learned.spec, cfg)
                refs.insert(0, learned.ref())
            except CedaError as exc:
                sizes = re.findall(
                    r"num_(?:drones|patients): checkpoint has \d+, config needs \d+", str(exc)
                )
                unfit.append(f"{scenario} ({'; '.join(sizes) or exc})")
        for ref in refs:
            jobs += episode_jobs("hard", scenario, cfg, ref, opts)
    if unfit:
        notes.append(
            f"The learned policy {learned.spec!r} is not in the hard-suite section where its "
            "input size does not fit the world: " + "; ".join(unfit) + "."
        )
    return jobs
