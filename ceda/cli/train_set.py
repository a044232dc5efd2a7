"""``ceda train-set``: the token-set CEDA over a distribution of worlds (issue 16)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ceda.cli.common import check_checkpoint_file, check_output_dir, fail, interrupted
from ceda.errors import CedaError


def _resumed_config(opts: dict[str, Any]) -> Any:
    """The saved config of the run in ``--out``, with what a resume may change."""
    import inspect
    import json

    from ceda.agents.set_train import SetTrainConfig
    from ceda.config import from_dict

    out, rounds, minutes = opts["out"], opts["rounds"], opts["minutes"]
    checkpoint_minutes = opts["checkpoint_minutes"]
    # what only starts a run would be ignored by --resume: refuse it (a value equal
    # to the default cannot be told from none, and passes)
    defaults = inspect.signature(train_set_cmd).parameters
    given = [
        "--" + name.replace("_", "-")
        for name in _FRESH_ONLY
        if opts[name] != defaults[name].default
    ]
    if given:
        raise CedaError(
            "--resume continues the run with its saved config: drop "
            f"{', '.join(given)} (only --rounds, --minutes and --checkpoint-minutes "
            "apply)"
        )
    if not (out / "checkpoint.pt").is_file():
        raise CedaError(f"cannot resume: {str(out / 'checkpoint.pt')!r} does not exist")
    saved_at = out / "config.json"
    if not saved_at.is_file():
        raise CedaError(f"cannot resume: {str(saved_at)!r} (the run's config) does not exist")
    try:
        data = json.loads(saved_at.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CedaError(f"cannot resume: {str(saved_at)!r} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CedaError(f"cannot resume: {str(saved_at)!r} does not hold a config")
    # the saved config whole (its world distribution and reward included), with
    # what a resume may change set before it is checked (so a run saved with the
    # "minutes": NaN of old versions resumes with --minutes)
    data |= {"rounds": rounds, "minutes": minutes}
    if checkpoint_minutes is not None:
        data["checkpoint_minutes"] = checkpoint_minutes
    return from_dict(SetTrainConfig, data)


def _fresh_config(opts: dict[str, Any]) -> Any:
    """A new run's config from the options (the world distribution named by --worlds)."""
    from ceda.agents.set_train import SetTrainConfig
    from ceda.agents.worlds import DISTRIBUTIONS

    out, worlds, init = opts["out"], opts["worlds"], opts["init"]
    checkpoint_minutes = opts["checkpoint_minutes"]
    if (out / "checkpoint.pt").exists():
        raise CedaError(f"{str(out)!r} already holds a run: pass --resume to continue it")
    if worlds not in DISTRIBUTIONS:
        raise CedaError(f"--worlds {worlds!r} is unknown: choose one of {', '.join(DISTRIBUTIONS)}")
    if init is not None:
        check_checkpoint_file(init, "--init")
    extra = {} if checkpoint_minutes is None else {"checkpoint_minutes": checkpoint_minutes}
    same = ("rounds", "minutes", "num_envs", "seed", "eps_start", "eval_episodes", "eval_every")
    return SetTrainConfig(
        **{k: opts[k] for k in (*same, "calm_stages", "home_waits")},
        distribution=DISTRIBUTIONS[worlds],
        init="" if init is None else str(init),
        **extra,
    )


def register(app: typer.Typer) -> None:
    """Add `ceda train-set` to the `ceda` app."""
    app.command("train-set")(train_set_cmd)


# the options that only a new run reads (a resumed run keeps its saved config)
_FRESH_ONLY = (
    "num_envs",
    "seed",
    "worlds",
    "init",
    "eps_start",
    "eval_episodes",
    "eval_every",
    "calm_stages",
    "home_waits",
)


def train_set_cmd(
    out: Annotated[Path, typer.Option(help="Run folder (config, CSV logs, checkpoints).")],
    rounds: Annotated[int, typer.Option(help="World draws, --num-envs episodes each.")] = 400,
    minutes: Annotated[float, typer.Option(help="Stop after this much training (0: none).")] = 0.0,
    num_envs: Annotated[int, typer.Option(help="Episodes played together per round.")] = 16,
    seed: Annotated[int, typer.Option(help="Training seed.")] = 0,
    worlds: Annotated[
        str, typer.Option(help="The world distribution: v1 (the shipped run's), v2 or v3.")
    ] = "v1",
    init: Annotated[
        Path | None, typer.Option(help="Start from this token-set checkpoint's weights.")
    ] = None,
    eps_start: Annotated[float, typer.Option(help="Exploration rate at the start.")] = 1.0,
    eval_episodes: Annotated[
        int, typer.Option(help="Validation episodes per scenario at each evaluation.")
    ] = 4,
    eval_every: Annotated[
        int, typer.Option(help="Rounds between validation evaluations (each checkpoints).")
    ] = 20,
    checkpoint_minutes: Annotated[
        float | None,
        typer.Option(
            help="Also checkpoint after the first round this long after the last checkpoint "
            "(wall minutes; a kill loses about this much at most; default 2, or the run's "
            "with --resume)."
        ),
    ] = None,
    calm_stages: Annotated[
        bool, typer.Option(help="Staging and hold cells avoid wind cells.")
    ] = False,
    home_waits: Annotated[
        bool, typer.Option(help='"land" while patients are to come waits by the own zone.')
    ] = False,
    resume: Annotated[
        bool,
        typer.Option(
            help="Continue the run in --out from its last checkpoint (its saved config; "
            "--rounds, --minutes and --checkpoint-minutes apply)."
        ),
    ] = False,
    quiet: Annotated[bool, typer.Option(help="No per-round line.")] = False,
) -> None:
    """Train the token-set CEDA (any M and N, positioning choices) over a world distribution."""
    opts = dict(locals())  # the options as given, before any other local is bound
    from ceda.agents.set_train import train_set

    try:
        # the run folder is checked before anything is made or trained
        check_output_dir(out, "--out")
        cfg = _resumed_config(opts) if resume else _fresh_config(opts)
        c = train_set(cfg, out, resume=resume, quiet=quiet)
    except KeyboardInterrupt:
        interrupted(out)
    except CedaError as exc:
        fail(exc)
    typer.echo(
        f"{c.rounds_done} rounds, {c.episodes} episodes, {c.updates} updates, "
        f"{c.wall_s:.0f} s; best validation score {c.best_score:.3f} at round {c.best_round}"
    )
