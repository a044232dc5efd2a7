"""``ceda reproduce``: the paper's whole evaluation (SPEC §7) from one command.

The work is planned as cached jobs (``ceda.experiments.definitions``), run on a backend
(``ceda.experiments.backends``) and rendered into figures, CSV tables and ``report.md``
(``ceda.experiments.report``). Rerunning the same command after an interruption computes
only the jobs that had not finished.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from ceda.cli.common import check_output_dir, check_policy_spec, fail
from ceda.errors import CedaError

if TYPE_CHECKING:
    from ceda.experiments.definitions import Options


def parse_fleet(values: list[str] | None) -> dict[int, str]:
    out: dict[int, str] = {}
    for v in values or []:
        n, sep, path = v.partition("=")
        if not sep or not n.strip().isdigit() or not path.strip():
            raise CedaError(
                f"--fleet-policy {v!r} must look like N=CHECKPOINT, e.g. 3=runs/n3/best.pt"
            )
        check_policy_spec(path.strip(), f"--fleet-policy {v!r}:")
        out[int(n)] = path.strip()
    return out


def parse_list(value: str | None) -> tuple[str, ...]:
    return tuple(x.strip() for x in value.split(",") if x.strip()) if value else ()


def command_line(opts: Options, backend: str, address: str | None, workers: int | None) -> str:
    """The command that reproduces this report (rebuilt from the parsed options, so it is
    the same whether typed in a shell or invoked from a test)."""
    parts = ["ceda", "reproduce", "--out", str(opts.out)]
    if opts.quick:
        parts.append("--quick")
    for name, value in (
        ("--backend", backend if backend != "local" else None),
        ("--address", address),
        ("--workers", workers),
        ("--policy", opts.policy),
        ("--run", opts.run),
        ("--episodes", opts.episodes),
        ("--seed", opts.seed or None),
        ("--only", ",".join(opts.only) or None),
        ("--chunk", opts.chunk),
    ):
        if value is not None:
            parts += [name, str(value)]
    for n, path in sorted(opts.fleet_policies.items()):
        parts += ["--fleet-policy", f"{n}={path}"]
    for ov in opts.overrides:
        parts += ["--set", ov]
    return " ".join(shlex.quote(p) for p in parts)


def reproduce_cmd(
    out: Annotated[
        Path, typer.Option(help="Folder for figures, tables, report.md and the job cache.")
    ],
    quick: Annotated[
        bool, typer.Option(help="Few episodes per job (4; full episodes): a few minutes in all.")
    ] = False,
    backend: Annotated[str, typer.Option(help="local (process pool) | ray.")] = "local",
    address: Annotated[
        str | None, typer.Option(help="Ray cluster address (else a local Ray instance).")
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, help="Parallel jobs (default: this machine's cores).")
    ] = None,
    policy: Annotated[
        str | None,
        typer.Option(help="The learned policy: a checkpoint (runs/NAME/best.pt)."),
    ] = None,
    run: Annotated[
        Path | None,
        typer.Option(help="A `ceda train` run folder: training curves (and its best.pt)."),
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(min=1, help="Episodes per (experiment, scenario, policy).")
    ] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of episode 0 (episode i: seed+i).")] = 0,
    only: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated subset: baselines, stress, ablation, curves, trajectory, "
            "fleet, stats, hard."
        ),
    ] = None,
    fleet_policy: Annotated[
        list[str] | None,
        typer.Option(help="CEDA checkpoint for a fleet size, N=PATH (repeatable)."),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Override every scenario, e.g. --set env.horizon=200 (labelled)."
        ),
    ] = None,
    chunk: Annotated[
        int | None, typer.Option(min=1, help="Episodes per job (default 25; --quick: all).")
    ] = None,
    num_envs: Annotated[int, typer.Option(min=1, help="Worlds stepped together per job.")] = 8,
    fresh: Annotated[bool, typer.Option(help="Ignore the job cache and recompute all.")] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
    stop_after: Annotated[
        int | None, typer.Option(hidden=True, help="Test hook: stop after N computed jobs.")
    ] = None,
) -> None:
    """Run the paper's evaluation: every figure (PNG + SVG), CSV tables and report.md."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from ceda.experiments.backends import BACKENDS, make_backend
    from ceda.experiments.definitions import Options, build_plan
    from ceda.experiments.pipeline import Interrupted, JobsFailed, reproduce

    try:
        if backend not in BACKENDS:
            raise CedaError(f"backend {backend!r} is unknown: choose one of {', '.join(BACKENDS)}")
        if address and backend != "ray":
            raise CedaError("--address applies to --backend ray only")
        check_output_dir(out, "--out")
        if policy is not None:
            check_policy_spec(policy, "--policy")
        opts = Options(
            out=out,
            quick=quick,
            episodes=episodes,
            seed=seed,
            policy=policy,
            run=run,
            fleet_policies=parse_fleet(fleet_policy),
            overrides=tuple(set_ or ()),
            only=parse_list(only),
            chunk=chunk,
            num_envs=num_envs,
        )
        # everything that can be wrong with the input fails here, before the progress bar
        # and before any worker starts: one line, exit 2
        plan = build_plan(opts)
        runner = make_backend(backend, workers, address)
    except CedaError as exc:
        fail(exc)

    progress = Progress(
        TextColumn("[bold]reproduce"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("jobs"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.description}"),
        disable=quiet,
    )
    task = progress.add_task("", total=None)

    def on_plan(plan: object, total: int) -> None:
        progress.update(task, total=total)

    def on_job(job: object, status: str) -> None:
        progress.update(task, advance=1, description=f"{status}: {job.key}")  # type: ignore[attr-defined]

    command = command_line(opts, backend, address, workers)
    try:
        with progress:
            result = reproduce(
                opts,
                lambda: runner,
                fresh=fresh,
                stop_after=stop_after,
                on_plan=on_plan,
                on_job=on_job,
                command=command,
                plan=plan,
            )
    except Interrupted as exc:
        typer.echo(
            f"interrupted ({exc}); finished jobs are cached in {out / 'jobs'}: rerun to continue"
        )
        raise typer.Exit(130) from None
    except KeyboardInterrupt:
        typer.echo(f"interrupted: finished jobs are cached in {out / 'jobs'}; rerun to continue")
        raise typer.Exit(130) from None
    except JobsFailed as exc:
        fail(exc, 1)
    except CedaError as exc:
        fail(exc)
    log = result.log
    typer.echo(
        f"done: jobs {log.summary()}, {log.wall_s:.1f} s ({result.backend}); "
        f"report {out / 'report.md'}"
    )


def register(app: typer.Typer) -> None:
    """Add this module's command(s) to the `ceda` app."""
    app.command("reproduce")(reproduce_cmd)


# --------------------------------------------------------------------------- ceda train


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` -> ``[0, 1, 2]`` (distinct non-negative integers)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts or not all(p.isdigit() for p in parts):
        raise CedaError(f"--seeds {text!r} must be comma-separated seeds, e.g. 0,1,2")
    seeds = [int(p) for p in parts]
    if len(set(seeds)) != len(seeds):
        raise CedaError(f"--seeds {text!r} names a seed twice")
    return seeds


def train_seeds(
    seeds_text: str,
    backend: str,
    preset: str | None,
    episodes: int | None,
    out: Path,
    scenario: str | None,
    seed: int | None,
    overrides: list[str] | None,
    resume: bool,
    quiet: bool,
) -> None:
    """``ceda train --seeds 0,1,2``: one run per seed in ``OUT/seed_S``, as parallel jobs
    on the chosen backend. Each is exactly ``ceda train --seed S --out OUT/seed_S``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from ceda.agents.config import load_preset
    from ceda.agents.train import load_run_config
    from ceda.experiments.backends import BACKENDS, available_cpus, make_backend

    specs = []
    try:
        if backend not in BACKENDS:
            raise CedaError(f"backend {backend!r} is unknown: choose one of {', '.join(BACKENDS)}")
        if seed is not None:
            raise CedaError("--seeds and --seed exclude each other: list every seed in --seeds")
        seeds = parse_seeds(seeds_text)
        if resume and (preset is not None or scenario is not None or overrides):
            raise CedaError(
                "--resume continues each seed's run with its saved config: drop --preset, "
                "--scenario and --set (only --episodes may extend the runs)"
            )
        for s in seeds:
            folder = out / f"seed_{s}"
            if resume:
                cfg = load_run_config(folder)
                if episodes is not None:
                    cfg = cfg.replace(episodes=episodes)
            else:
                if (folder / "checkpoint.pt").exists():
                    raise CedaError(
                        f"{str(folder)!r} already holds a run: pass --resume to continue it, "
                        "or choose another --out"
                    )
                extra = list(overrides or [])
                if episodes is not None:
                    extra.append(f"episodes={episodes}")
                cfg = load_preset(preset or "paper", scenario, extra).replace(seed=s)
            specs.append(
                {
                    "kind": "train",
                    "config": cfg.to_dict(),
                    "out": str(folder.resolve()),
                    "resume": resume,
                }
            )
        runner = make_backend(backend, min(len(specs), available_cpus()))
    except CedaError as exc:
        fail(exc)
    progress = Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("seeds"),
        disable=quiet,
    )
    task = progress.add_task("", total=len(specs))
    failed = []
    try:
        with progress:
            for outcome in runner.run(specs):
                s = seeds[outcome.index]
                if outcome.error is not None:
                    failed.append(f"seed {s}: {outcome.error}")
                    progress.console.print(f"seed {s}: failed: {outcome.error}", soft_wrap=True)
                else:
                    c = (outcome.result or {})["counters"]
                    progress.console.print(
                        f"seed {s}: {c['episodes_done']} episodes, {c['env_steps']} env steps in "
                        f"{c['wall_s']:.0f} s; best greedy eta {c['best_eta']:.3f} at episode "
                        f"{c['best_episode']}; {out / f'seed_{s}'}",
                        soft_wrap=True,
                    )
                progress.advance(task)
    except KeyboardInterrupt:
        typer.echo(
            f"interrupted: each seed's checkpoint is in {out}/seed_S; continue with "
            f"--resume --seeds {seeds_text}"
        )
        raise typer.Exit(130) from None
    finally:
        runner.close()
    if failed:
        fail(CedaError(f"{len(failed)} of {len(specs)} seeds failed; first: {failed[0]}"), 1)
    typer.echo(f"done: {len(specs)} seeds trained into {out}/seed_*")
