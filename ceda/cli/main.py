"""``ceda`` console script: every command has ``--help``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ceda.cli.common import (
    ConfigOpt,
    ScenarioOpt,
    SetOpt,
    build_env_config,
    check_output_dir,
    check_output_file,
    check_policy_spec,
    fail,
    json_clean,
)
from ceda.config import EnvConfig, write_text_atomic
from ceda.errors import CedaError

# the shared helpers live in ceda.cli.common; build_env_config and _fail (the old name of
# fail) stay importable from here for code written against this module
__all__ = ["app", "build_env_config", "main"]
_fail = fail

app = typer.Typer(
    help="CEDA: cooperative multi-drone medical delivery (environment, policies, evaluation).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.command("config")
def config_cmd(
    scenario: ScenarioOpt = "baseline",
    set_: SetOpt = None,
    config: ConfigOpt = None,
    out: Annotated[
        Path | None, typer.Option(help="Write the YAML here instead of printing.")
    ] = None,
) -> None:
    """Print (or save) the resolved environment config as YAML."""
    import yaml

    try:
        check_output_file(out, "--out")
        cfg = build_env_config(scenario, set_, config)
    except CedaError as exc:
        fail(exc)
    text = yaml.safe_dump({"env": cfg.to_dict()}, sort_keys=False)
    if out is None:
        typer.echo(text, nl=False)
    else:
        write_text_atomic(out, text)
        typer.echo(f"wrote {out}")


@app.command("demo")
def demo_cmd(
    episodes: Annotated[int, typer.Option(min=1, help="Episodes per policy.")] = 50,
    seed: Annotated[
        int, typer.Option(min=0, help="Seed of episode 0 (episode i uses seed+i).")
    ] = 0,
    scenario: ScenarioOpt = "baseline",
    set_: SetOpt = None,
    out: Annotated[
        Path, typer.Option(help="Folder for the table (JSON) and the trajectory figure.")
    ] = Path("demo"),
) -> None:
    """The shipped CEDA policy against Naive NNPW, Smart EDF and Smart NNPW: a metrics
    table on seeded episodes, and the trajectories of CEDA's most typical episode."""
    from ceda.cli.tables import comparison_table, print_table
    from ceda.experiments.evaluate import run_episodes
    from ceda.experiments.figures import trajectory
    from ceda.experiments.stats import summarize
    from ceda.policies.resolve import resolve_policy
    from ceda.replay.trace import record_episode

    try:
        check_output_dir(out, "--out")
        cfg = build_env_config(scenario, set_)
        names = ["ceda", "naive_nnpw", "smart_edf", "smart_nnpw"]
        policies = {name: resolve_policy(name, cfg) for name in names}
    except CedaError as exc:
        fail(exc)
    summaries, records = {}, {}
    for name, pol in policies.items():
        records[name] = run_episodes(pol, cfg, episodes, seed=seed)
        summaries[name] = summarize(records[name])
    print_table(
        comparison_table(
            summaries,
            title=f"{scenario}: {episodes} episodes, seeds {seed}..{seed + episodes - 1} "
            "(mean ± 95% CI)",
        )
    )
    # the most typical CEDA episode: η nearest the median (the earliest on a tie)
    etas = np.array([r["eta"] for r in records["ceda"]], dtype=float)
    k = int(np.argmin(np.abs(etas - np.median(etas))))
    trace = record_episode("ceda", cfg, seed + k, scenario=scenario)
    out.mkdir(parents=True, exist_ok=True)
    rec = records["ceda"][k]
    caption = (
        f"CEDA on {scenario}, episode seed {seed + k} (median η of {episodes}): "
        f"η {rec['eta']:.2f}, delivered {rec['delivered']}/{rec['spawned']}"
    )
    figures = trajectory(trace.to_dict(), out / "trajectory", caption, label="CEDA")
    table = {"scenario": scenario, "episodes": episodes, "seed": seed, "summaries": summaries}
    write_text_atomic(out / "demo.json", json.dumps(json_clean(table), indent=2) + "\n")
    typer.echo(f"wrote {out / 'demo.json'} and {', '.join(str(f) for f in figures)}")


def _make_policies(
    names: list[str], cfg: EnvConfig, execution: str, groups: tuple[str, ...]
) -> dict[str, object]:
    """Registered names and checkpoint paths -> policies (``both``: two per checkpoint)."""
    from ceda.policies.resolve import is_checkpoint, resolve_policy

    modes = ("centralized", "decentralized") if execution == "both" else (execution,)
    out: dict[str, object] = {}
    for name in names:
        if not is_checkpoint(name):
            out[name] = resolve_policy(name, cfg)
            continue
        for mode in modes:
            label = name if len(modes) == 1 else f"{name}:{mode}"
            out[label] = resolve_policy(name, cfg, mode, groups)
    return out


def _split(value: str | None, option: str) -> list[str]:
    """A comma-separated option's items; one that names nothing (``,``) is refused rather
    than read as 'all'."""
    if value is None:
        return []
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise CedaError(f"{option} {value!r} names nothing: give comma-separated names")
    return items


def _learned_options(names: list[str], execution: str, ablate: str | None) -> tuple[str, ...]:
    """Check --execution and --ablate, which only a checkpoint reads: a bad value, or
    either one given with no checkpoint to apply it to, is refused (not ignored)."""
    from ceda.agents.policy import EXECUTIONS
    from ceda.env.observation import ABLATION_GROUPS
    from ceda.policies.resolve import is_checkpoint

    allowed = (*EXECUTIONS, "both")
    if execution not in allowed:
        raise CedaError(f"--execution {execution!r} is unknown: choose one of {', '.join(allowed)}")
    groups = tuple(_split(ablate, "--ablate"))
    for g in groups:
        if g not in ABLATION_GROUPS:
            raise CedaError(f"--ablate {g!r} is unknown: choose from {', '.join(ABLATION_GROUPS)}")
    if not any(is_checkpoint(n) for n in names):
        given = [f"--execution {execution}"] if execution != "centralized" else []
        given += [f"--ablate {ablate}"] if groups else []
        if given:
            verb = "apply" if len(given) > 1 else "applies"
            which = f"{names[0]!r} is not one" if len(names) == 1 else f"none of {names} is"
            raise CedaError(
                f"{' and '.join(given)} {verb} to learned policies (checkpoints) only: {which}"
            )
    return groups


@app.command("evaluate")
def evaluate_cmd(
    policy: Annotated[str, typer.Option(help="Policy name (see --list).")] = "smart_edf",
    scenario: ScenarioOpt = "baseline",
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes.")] = 20,
    seed: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="Seed of episode 0 (episode i uses seed+i); default 0, for --suite random "
            "4000000000 (its own namespace).",
        ),
    ] = None,
    set_: SetOpt = None,
    compare: Annotated[
        str | None, typer.Option(help="Comma-separated policies to run side by side.")
    ] = None,
    num_envs: Annotated[int, typer.Option(min=1, help="Worlds stepped in parallel.")] = 8,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results here.")] = None,
    list_: Annotated[bool, typer.Option("--list", help="List the policies and exit.")] = False,
    execution: Annotated[
        str,
        typer.Option(help="For checkpoints: centralized | decentralized | both (SPEC §6)."),
    ] = "centralized",
    ablate: Annotated[
        str | None,
        typer.Option(help="For checkpoints: comma-separated feature groups to zero."),
    ] = None,
    suite: Annotated[
        str | None,
        typer.Option(help="Every policy on every scenario of a suite: paper | hard | random."),
    ] = None,
    only: Annotated[
        str | None, typer.Option(help="With --suite: comma-separated scenarios of it.")
    ] = None,
    # None: not given (the suite's defaults are 1 and 25), so that giving one without
    # --suite can be refused instead of ignored
    workers: Annotated[
        int | None, typer.Option(min=1, help="With --suite: parallel jobs (default 1).")
    ] = None,
    cache: Annotated[
        Path | None,
        typer.Option(help="With --suite: job cache folder (default: beside --json)."),
    ] = None,
    chunk: Annotated[
        int | None, typer.Option(min=1, help="With --suite: episodes per job (default 25).")
    ] = None,
) -> None:
    """Run seeded episodes of one or more policies; print SPEC §5 metrics with 95% CIs.

    A policy is a registered name (``--list``), ``ceda`` (shipped) or a ``.pt`` checkpoint.
    ``--suite`` runs them on every scenario of a suite (resumable: finished jobs are
    cached) and prints one η table with the oracle's margin over the best online policy.
    """
    from rich.progress import Progress

    from ceda.cli.tables import comparison_table, metric_table, print_table
    from ceda.experiments.evaluate import run_episodes
    from ceda.experiments.stats import summarize
    from ceda.policies import available

    if list_:
        from ceda.policies.base import READS, reads
        from ceda.policies.resolve import SHIPPED

        # what each reads, so a reader sees which comparisons are fair
        rows = [(f"{n} (shipped)", READS["state"]) for n in SHIPPED]
        rows += [(n, READS[reads(n)]) for n in available()]
        width = max(len(n) for n, _ in rows)
        typer.echo("\n".join(f"{n:<{width}}  reads {r}" for n, r in sorted(rows)))
        return
    try:
        names = _split(compare, "--compare") if compare is not None else [policy]
        for name in names:
            check_policy_spec(name, "--compare" if compare is not None else "--policy")
        # every output path is checked before the first episode: a bad one would fail
        # only when the results are written, with the work lost
        check_output_file(json_out, "--json")
    except CedaError as exc:
        fail(exc)
    if seed is None:
        from ceda.random_suite import EPISODE_SEEDS

        seed = EPISODE_SEEDS if suite == "random" else 0
    if suite is not None:
        from ceda.experiments.suite import SuiteRun, default_cache, evaluate_suite, suite_scenarios

        try:
            if execution != "centralized" or ablate:
                raise CedaError("--execution/--ablate apply to one scenario, not to --suite")
            picked = _split(only, "--only")
            check_output_dir(cache if cache is not None else default_cache(json_out), "--cache")
            scenarios = suite_scenarios(suite, picked)
            run = SuiteRun(
                suite,
                scenarios,
                tuple(names),
                episodes,
                seed,
                num_envs,
                25 if chunk is None else chunk,
                tuple(set_ or ()),
            )
            evaluate_suite(run, 1 if workers is None else workers, cache, json_out)
        except CedaError as exc:
            fail(exc)
        if json_out is not None:
            typer.echo(f"wrote {json_out}")
        return
    try:
        if only is not None:
            raise CedaError(f"--only selects scenarios of a --suite: drop --only {only!r}")
        for option, value in (("--workers", workers), ("--cache", cache), ("--chunk", chunk)):
            if value is not None:
                raise CedaError(f"{option} {value} applies to --suite runs only: drop it")
        groups = _learned_options(names, execution, ablate)
        cfg = build_env_config(scenario, set_)
        policies = _make_policies(names, cfg, execution, groups)
    except CedaError as exc:
        fail(exc)
    names = list(policies)
    results: dict[str, dict] = {}
    with Progress(transient=True) as progress:
        for name, pol in policies.items():
            task = progress.add_task(f"{name}", total=episodes)
            records = run_episodes(
                pol,
                cfg,
                episodes,
                seed=seed,
                num_envs=num_envs,
                on_episode=lambda i, r, task=task: progress.advance(task),
            )
            results[name] = {"episodes": records, "summary": summarize(records)}
    title = f"{scenario}: {episodes} episodes, seeds {seed}..{seed + episodes - 1} (mean ± 95% CI)"
    if len(names) == 1:
        print_table(metric_table(results[names[0]]["summary"], title=f"{names[0]} on {title}"))
    else:
        print_table(comparison_table({n: r["summary"] for n, r in results.items()}, title=title))
    if json_out is not None:
        _write_results(json_out, names, scenario, cfg, seed, results)
        typer.echo(f"wrote {json_out}")


def _write_results(
    path: Path, names: list[str], scenario: str, cfg: Any, seed: int, results: dict[str, dict]
) -> None:
    """``evaluate --json``: one policy's records flat, several policies' under ``results``."""
    head = {"scenario": scenario, "config": cfg.to_dict(), "seed": seed}
    if len(names) == 1:
        payload = {"policy": names[0], **head, **results[names[0]]}
    else:
        payload = {"policies": names, **head, "results": results}
    write_text_atomic(path, json.dumps(json_clean(payload), indent=1, allow_nan=False))


@app.command("train")
def train_cmd(
    preset: Annotated[
        str | None, typer.Option(help="paper | improved | path to a preset YAML.")
    ] = None,
    episodes: Annotated[int | None, typer.Option(min=1, help="Training episodes.")] = None,
    out: Annotated[Path, typer.Option(help="Run folder (created).")] = Path("runs/ceda"),
    scenario: Annotated[str | None, typer.Option(help="Scenario to train on.")] = None,
    seed: Annotated[int | None, typer.Option(min=0, help="Training seed.")] = None,
    set_: SetOpt = None,
    resume: Annotated[
        bool, typer.Option(help="Continue the run in --out from its last checkpoint.")
    ] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
    seeds: Annotated[
        str | None,
        typer.Option(help="Train several seeds, e.g. 0,1,2: one run each in OUT/seed_S."),
    ] = None,
    backend: Annotated[
        str, typer.Option(help="Where --seeds runs train: local (process pool) | ray.")
    ] = "local",
) -> None:
    """Train the CEDA agent (SPEC §6); logs, checkpoints and best.pt go to --out."""
    from ceda.agents.config import load_preset
    from ceda.agents.train import load_run_config, train

    try:
        check_output_dir(out, "--out")
    except CedaError as exc:
        fail(exc)
    if seeds is not None:
        from ceda.cli.reproduce import train_seeds

        train_seeds(seeds, backend, preset, episodes, out, scenario, seed, set_, resume, quiet)
        return
    if backend != "local":
        fail(CedaError("--backend applies to multi-seed training (--seeds) only"))
    try:
        if resume:
            if preset is not None or scenario is not None or set_ or seed is not None:
                raise CedaError(
                    "--resume continues the run with its saved config: drop --preset, "
                    "--scenario, --seed and --set (only --episodes may extend the run)"
                )
            cfg = load_run_config(out)
            if episodes is not None:
                cfg = cfg.replace(episodes=episodes)
        else:
            if (out / "checkpoint.pt").exists():
                raise CedaError(
                    f"{str(out)!r} already holds a run: pass --resume to continue it, "
                    "or choose another --out"
                )
            extra = list(set_ or [])
            if episodes is not None:
                extra.append(f"episodes={episodes}")
            if seed is not None:
                extra.append(f"seed={seed}")
            cfg = load_preset(preset or "paper", scenario, extra)
    except CedaError as exc:
        fail(exc)
    try:
        result = train(cfg, out, resume=resume, show_progress=not quiet)
    except KeyboardInterrupt:
        typer.echo(f"interrupted: checkpoint saved in {out}; continue with --resume")
        raise typer.Exit(130) from None
    except CedaError as exc:
        fail(exc)
    c = result.counters
    typer.echo(
        f"done: {c.episodes_done} episodes, {c.env_steps} env steps, {c.updates} updates in "
        f"{c.wall_s:.0f} s; best greedy eta {c.best_eta:.3f} at episode {c.best_episode}; "
        f"run folder {out}"
    )


@app.command("curves")
def curves_cmd(
    run: Annotated[Path, typer.Argument(help="A `ceda train` run folder.")],
    out: Annotated[Path | None, typer.Option(help="PNG path (default RUN/curves.png).")] = None,
    window: Annotated[int, typer.Option(min=1, help="Moving-mean window (episodes).")] = 50,
) -> None:
    """Plot a run's learning curves (reward, η, delivered, landing, length, loss)."""
    from ceda.experiments.curves import plot_training

    try:
        check_output_file(out, "--out")
        path = plot_training(run, out or run / "curves.png", window)
    except CedaError as exc:
        fail(exc)
    typer.echo(f"wrote {path}")


@app.command("bench")
def bench_cmd(
    quick: Annotated[bool, typer.Option(help="Fewer repeats and steps.")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write results as JSON.")] = None,
    section: Annotated[
        list[str] | None,
        typer.Option(help="Only these sections: env, policies, training, evaluation."),
    ] = None,
) -> None:
    """Benchmark suite: env steps/s, policy decisions/s, training and evaluation speed."""
    from ceda.bench import run_suite

    try:
        check_output_file(json_out, "--json")
        run_suite(quick=quick, json_path=json_out, sections=tuple(section or ()))
    except (CedaError, ValueError) as exc:
        fail(exc)


def _register_modules() -> None:
    # commands that live in their own modules
    from ceda.cli import fly, replay, reproduce, train_imitate, train_set

    fly.register(app)
    replay.register(app)
    reproduce.register(app)
    train_set.register(app)
    train_imitate.register(app)


_register_modules()


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
