"""``ceda train-imitate``: the token-set CEDA taught by the clairvoyant planner (DAgger)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from ceda.cli.common import check_checkpoint_file, check_output_dir, fail, interrupted
from ceda.errors import CedaError


def register(app: typer.Typer) -> None:
    """Add `ceda train-imitate` to the `ceda` app."""
    app.command("train-imitate")(train_imitate_cmd)


def train_imitate_cmd(
    out: Annotated[Path, typer.Option(help="Run folder (config, rounds.csv, checkpoints).")],
    rounds: Annotated[int, typer.Option(help="DAgger rounds (label jobs, then a fit).")] = 10,
    minutes: Annotated[float, typer.Option(help="Stop after this much wall time (0: none).")] = 0.0,
    jobs: Annotated[int, typer.Option(help="Label jobs per round, each a fresh world.")] = 8,
    episodes_per_job: Annotated[int, typer.Option(help="Episodes per label job.")] = 2,
    seed: Annotated[int, typer.Option(help="Training seed.")] = 0,
    expert: Annotated[
        str, typer.Option(help="Whose decisions are imitated: oracle, pyvrp+relocate, ...")
    ] = "oracle",
    planner: Annotated[
        str,
        typer.Option(
            help='A scheduler whose target is one more choice, "follow the plan" '
            "(smart_nnpw+relocate; empty: none)."
        ),
    ] = "",
    fallback: Annotated[
        str,
        typer.Option(help="Who labels the drones the expert leaves idle (without --planner)."),
    ] = "smart_nnpw+relocate",
    init: Annotated[
        Path | None, typer.Option(help="Start from this token-set checkpoint's weights.")
    ] = None,
    workers: Annotated[int, typer.Option(help="Label jobs run at once.")] = 2,
    backend: Annotated[str, typer.Option(help="local (process pool) or ray.")] = "local",
    resume: Annotated[
        bool,
        typer.Option(
            help="Continue the run in --out (its saved config; --rounds, --minutes "
            "and --workers apply)."
        ),
    ] = False,
    quiet: Annotated[bool, typer.Option(help="No per-round line.")] = False,
) -> None:
    """Train the token-set CEDA to imitate a planner's decisions (DAgger, Fenchel–Young loss)."""
    from ceda.agents.imitation import ImitationConfig, train_imitation
    from ceda.config import from_dict

    try:
        check_output_dir(out, "--out")
        if resume:
            if not (out / "checkpoint.pt").is_file():
                raise CedaError(f"cannot resume: {str(out / 'checkpoint.pt')!r} does not exist")
            saved = out / "config.json"
            try:
                data = json.loads(saved.read_text())
            except (OSError, ValueError) as exc:
                msg = f"cannot resume: {str(saved)!r} is not a run's config: {exc}"
                raise CedaError(msg) from None
            if not isinstance(data, dict):
                raise CedaError(f"cannot resume: {str(saved)!r} does not hold a config")
            data = {k: v for k, v in data.items() if k not in ("sha256_16",)}
            data |= {"rounds": rounds, "minutes": minutes, "workers": workers}
            cfg = from_dict(ImitationConfig, data)
        else:
            if (out / "checkpoint.pt").exists():
                raise CedaError(f"{str(out)!r} already holds a run: pass --resume to continue it")
            if init is not None:
                check_checkpoint_file(init, "--init")
            cfg = ImitationConfig(
                seed=seed,
                rounds=rounds,
                minutes=minutes,
                jobs_per_round=jobs,
                episodes_per_job=episodes_per_job,
                expert=expert,
                planner=planner,
                fallback=fallback,
                init="" if init is None else str(init),
                workers=workers,
                backend=backend,
            )
        c = train_imitation(cfg, out, resume=resume, quiet=quiet)
    except KeyboardInterrupt:
        interrupted(out)
    except CedaError as exc:
        fail(exc)
    typer.echo(
        f"{c.rounds_done} rounds, {c.episodes} episodes, {c.rows} labelled decisions, "
        f"{c.updates} updates, {c.wall_s:.0f} s; best validation score {c.best_score:.3f} "
        f"at round {c.best_round}"
    )
