"""Checkpoints: one ``torch.save`` dict loaded with ``weights_only=True``.

A checkpoint holds the network, target and optimizer states, the training progress
(episode counter, schedule position), the RNG states, the full run config and the
package version, plus a *signature* (observation layout, N, M, network shape) checked
against the config it is used with, so a mismatch says exactly what differs.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import torch

from ceda.config import EnvConfig, write_bytes_atomic
from ceda.env.types import NUM_ACTIONS
from ceda.errors import CedaError

FORMAT = "ceda-dqn"
FORMAT_VERSION = 1


class CheckpointError(CedaError):
    """A checkpoint that is missing, corrupted or does not fit the config."""


def signature(
    env: EnvConfig,
    hidden: tuple[int, ...],
    dueling: bool,
    num_actions: int = NUM_ACTIONS,
    obs_features: str = "none",
) -> dict[str, Any]:
    """What a network's weights depend on (``obs_features`` beyond "none" adds its name
    and its floats: ceda/agents/features.py)."""
    from ceda.agents.features import extra_dim

    obs_dim = env.obs_dim + extra_dim(obs_features, env.num_patients)
    sig = {
        "num_drones": env.num_drones,
        "num_patients": env.num_patients,
        "view_size": env.view_size,
        "obs_dim": obs_dim,
        "input_dim": env.num_drones * obs_dim,
        "num_actions": int(num_actions),
        "hidden": [int(h) for h in hidden],
        "dueling": bool(dueling),
    }
    if obs_features != "none":
        sig["obs_features"] = obs_features
    return sig


def differences(expected: dict[str, Any], found: dict[str, Any]) -> list[str]:
    keys = sorted(set(expected) | set(found))
    return [
        f"{k}: checkpoint has {found.get(k)!r}, config needs {expected.get(k)!r}"
        for k in keys
        if expected.get(k) != found.get(k)
    ]


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Serialize and write atomically (a crash mid-write leaves the old file intact)."""
    from ceda import __version__

    data = {"format": FORMAT, "format_version": FORMAT_VERSION, "ceda_version": __version__}
    data.update(payload)
    buf = io.BytesIO()
    torch.save(data, buf)
    write_bytes_atomic(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and validate the envelope; raise :class:`CheckpointError` with the reason."""
    p = Path(path)
    if p.is_dir():
        raise CheckpointError(f"checkpoint {str(p)!r} is a folder, not a file")
    if not p.is_file():
        raise CheckpointError(f"checkpoint {str(p)!r} does not exist")
    with p.open("rb") as fh:
        if fh.read(4) != b"PK\x03\x04":  # torch.save writes a zip; else the unpickler says '101'
            raise CheckpointError(
                f"checkpoint {str(p)!r} is not a checkpoint (not a file torch.save wrote)"
            )
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"checkpoint {str(p)!r} is truncated or corrupted ({first})"
        ) from None
    except Exception as exc:  # the unpickler raises its own types for foreign content
        raise CheckpointError(
            f"checkpoint {str(p)!r} cannot be read safely (weights_only): {exc}"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {str(p)!r} is not a CEDA DQN checkpoint")
    if data.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {str(p)!r} has format version {data.get('format_version')!r}; "
            f"this ceda reads version {FORMAT_VERSION}"
        )
    # a token-set network (ceda.agents.set_policy) carries its own sizes instead
    set_net = data.get("kind") == "set"
    for key in ("model", "d", "heads") if set_net else ("config", "signature", "model"):
        if key not in data:
            raise CheckpointError(f"checkpoint {str(p)!r} lacks its {key!r} entry")
    if isinstance(data.get("config"), str):
        data["config"] = json.loads(data["config"])
    return data


def check_signature(data: dict[str, Any], expected: dict[str, Any], path: str | Path) -> None:
    diff = differences(expected, data["signature"])
    if diff:
        raise CheckpointError(
            f"checkpoint {str(path)!r} does not fit this config: " + "; ".join(diff)
        )
