"""Turn what a user types after ``--policy`` into a policy: a registered name, a shipped
CEDA policy (``ceda``, ``ceda-targets``), or a checkpoint path (``runs/NAME/best.pt``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ceda.config import EnvConfig
from ceda.errors import CedaError
from ceda.policies.base import Policy, available, make_policy

# trained policies that ship with the package (docs/model-card.md)
SHIPPED = {
    # the token-set network for any M and N, with positioning (docs/ceda-set.md)
    "ceda": Path(__file__).with_name("shipped") / "ceda.pt",
    # the earlier fixed-slot network on target choices, N = 2 and M = 8 only
    # (docs/model-card.md, "ceda-targets")
    "ceda-targets": Path(__file__).with_name("shipped") / "ceda_targets.pt",
    # the paper's algorithm on primitive moves, guided preset (docs/model-card.md,
    # "ceda-paper"), N = 2 and M = 8 only
    "ceda-paper": Path(__file__).with_name("shipped") / "ceda_paper.pt",
    # the token-set network with the "follow the plan" choice (smart_nnpw+relocate's
    # target), taught by the oracle (DAgger; docs/ceda-plan.md), any N and M
    "ceda-plan": Path(__file__).with_name("shipped") / "ceda_plan.pt",
}


def shipped_checkpoint(name: str) -> Path:
    """The checkpoint file of a shipped policy (``ceda``, ``ceda-targets``, ``ceda-paper``,
    ``ceda-plan``)."""
    if name not in SHIPPED:
        raise CedaError(f"{name!r} is not a shipped policy: choose one of {', '.join(SHIPPED)}")
    path = SHIPPED[name]
    if not path.is_file():
        raise CedaError(
            f"the shipped policy {name!r} is missing its checkpoint {str(path)!r} "
            "(reinstall the package)"
        )
    return path


def is_set_checkpoint(path: Path) -> bool:
    """Is ``path`` a token-set CEDA checkpoint (:mod:`ceda.agents.set_policy`)?"""
    from ceda.agents.checkpoint import load_checkpoint

    return load_checkpoint(path).get("kind") == "set"


def is_checkpoint(spec: str) -> bool:
    return spec in SHIPPED or spec.endswith(".pt") or Path(spec).is_file()


def resolve_policy(
    spec: str,
    env_config: EnvConfig,
    execution: str = "centralized",
    ablate: Sequence[str] = (),
) -> Policy:
    """A policy for ``env_config``; checkpoints are checked against it (N, M, layout)."""
    if not is_checkpoint(spec):
        if ablate or execution != "centralized":
            raise CedaError(
                f"--execution/--ablate apply to the learned policy only, not to {spec!r}"
            )
        if Path(spec).is_dir():
            raise CedaError(
                f"policy {spec!r} is a folder, not a checkpoint file"
                + (
                    f" (a run folder: name {spec.rstrip('/')}/best.pt)"
                    if (Path(spec) / "best.pt").is_file()
                    else ""
                )
            )
        if spec not in available():
            raise CedaError(
                f"policy {spec!r} is unknown: choose one of {', '.join([*SHIPPED, *available()])}"
                ", or a checkpoint path (.pt)"
            )
        return make_policy(spec)
    from ceda.agents.policy import EXECUTIONS, CedaPolicy
    from ceda.env.observation import ABLATION_GROUPS

    if execution not in EXECUTIONS:
        raise CedaError(
            f"execution {execution!r} is unknown: choose one of {', '.join(EXECUTIONS)}"
        )
    for g in ablate:
        if g not in ABLATION_GROUPS:
            raise CedaError(
                f"ablation group {g!r} is unknown: choose from {', '.join(ABLATION_GROUPS)}"
            )
    path = shipped_checkpoint(spec) if spec in SHIPPED else Path(spec)
    if is_set_checkpoint(path):  # the token-set network fits any M and N
        from ceda.agents.set_policy import SetPolicy

        policy: Policy = SetPolicy.from_checkpoint(path, execution, ablate)  # type: ignore[arg-type]
        if spec in SHIPPED:
            policy.name = spec if execution == "centralized" else f"{spec}[{execution}]"
        return policy
    policy = CedaPolicy.from_checkpoint(path, env_config, execution=execution, ablate=ablate)  # type: ignore[arg-type]
    if spec in SHIPPED:
        policy.name = spec if execution == "centralized" else f"{spec}[{execution}]"
    return policy
