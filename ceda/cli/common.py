"""What the ``ceda`` subcommands share: the config options, the env-config builder, the
one-line error exit and a JSON-safe copy.

It imports nothing from the command modules, so ``main`` (which registers them) and
``fly``, ``replay``, ``reproduce`` all import it without a circle.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, NoReturn

import typer

from ceda.config import EnvConfig, apply_overrides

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
        from ceda.config import load_yaml_mapping

        data = load_yaml_mapping(config)
        data = data.get("env", data)
        cfg = apply_overrides(cfg, {f"env.{k}": v for k, v in data.items()}, prefix="env")
    if overrides:
        cfg = apply_overrides(cfg, overrides, prefix="env")
    return cfg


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
