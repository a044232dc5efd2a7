"""What the ``ceda`` subcommands share: the config options, the env-config builder, the
checks of input and output paths (made before any work starts), the one-line error exit
and a JSON-safe copy.

It imports nothing from the command modules, so ``main`` (which registers them) and
``fly``, ``replay``, ``reproduce`` all import it without a circle.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, NoReturn

import typer

from ceda.config import EnvConfig, apply_overrides
from ceda.errors import CedaError

ScenarioOpt = Annotated[str, typer.Option("--scenario", help="Named scenario (SPEC §7).")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config field, e.g. --set env.p_fail=0.6 (repeatable)."),
]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="YAML file with an 'env:' section (or env fields)."),
]


def build_env_config(
    scenario: str, overrides: list[str] | None, config: Path | None = None
) -> EnvConfig:
    """Scenario, then a YAML file, then ``--set`` overrides (later wins)."""
    cfg = EnvConfig.scenario(scenario)
    if config is not None:
        from ceda.config import load_env_yaml

        data = load_env_yaml(config)
        cfg = apply_overrides(cfg, {f"env.{k}": v for k, v in data.items()}, prefix="env")
    if overrides:
        cfg = apply_overrides(cfg, overrides, prefix="env")
    return cfg


def _check_parents(path: Path, option: str) -> None:
    # the nearest existing ancestor must be a folder we may write in: else the write (or
    # mkdir) would fail, with a traceback, only after the work was done
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise CedaError(
                    f"{option} {str(path)!r} cannot be created: {str(parent)!r} is a file"
                )
            if not os.access(parent, os.W_OK):
                raise CedaError(
                    f"{option} {str(path)!r} cannot be created: {str(parent)!r} is not writable"
                )
            return


def check_output_file(path: Path | None, option: str) -> None:
    """Refuse, before any work, a file path that cannot be written: an existing folder,
    a path below a file, an unwritable folder. ``None`` (not asked for) passes."""
    if path is None:
        return
    if path.is_dir():
        raise CedaError(f"{option} {str(path)!r} is a folder: name the file to write")
    _check_parents(path, option)


def check_output_dir(path: Path | None, option: str) -> None:
    """Refuse, before any work, a folder path that cannot be a folder: an existing file,
    a path below a file, an unwritable parent. ``None`` passes."""
    if path is None:
        return
    if path.exists() and not path.is_dir():
        raise CedaError(f"{option} {str(path)!r} is a file: name a folder")
    if not path.exists():
        _check_parents(path, option)


def check_input_file(path: Path, option: str) -> None:
    """A file to read: it exists and is not a folder (said as such, not 'does not exist')."""
    if path.is_dir():
        raise CedaError(f"{option} {str(path)!r} is a folder, not a file")
    if not path.exists():
        raise CedaError(f"{option} {str(path)!r} does not exist")


def check_checkpoint_file(path: Path, option: str) -> None:
    """A checkpoint to read: a file ``torch.save`` wrote (a zip archive). Checked here so a
    text or foreign file is named as such, not by the unpickler's bare byte value ('101');
    a damaged zip is left to the loader, which says it is truncated or corrupted."""
    if not path.exists():  # the words `ceda reproduce` has always used
        raise CedaError(f"{option} {str(path)!r}: no such checkpoint file")
    check_input_file(path, option)
    with path.open("rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":
        raise CedaError(f"{option} {str(path)!r} is not a checkpoint (not a file torch.save wrote)")


def check_policy_spec(spec: str, option: str) -> None:
    """A ``--policy`` value that names a checkpoint by path must be a checkpoint file
    (registered and shipped names pass)."""
    from ceda.policies.resolve import SHIPPED, is_checkpoint

    if spec not in SHIPPED and is_checkpoint(spec):
        check_checkpoint_file(Path(spec), option)


def fail(exc: Exception, code: int = 2) -> NoReturn:
    """Exit with one red line (what was wrong and what to do), no traceback.

    Code 2 is bad input (the CLI's convention); 1 is a run that failed.
    """
    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def json_clean(value: object) -> object:
    """JSON-safe copy: NaN becomes null."""
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: json_clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [json_clean(v) for v in value]
    return value


def interrupted(out: Path) -> NoReturn:
    """Ctrl-C during a training run: say how to continue it (or that nothing was saved),
    exit 130."""
    if (out / "checkpoint.pt").is_file():
        typer.echo(f"interrupted: continue from the last checkpoint with --resume --out {out}")
    else:
        typer.echo("interrupted before the first checkpoint: nothing to resume")
    raise typer.Exit(130)
