"""Training configuration of the CEDA agent: one typed, validated dataclass per run.

The two presets live as YAML beside this module (``presets/paper.yaml``,
``presets/improved.yaml``); every field can be overridden with ``--set key=value``
(``--set lr=3e-4``, ``--set env.p_fail=0.6``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ceda.config import (
    EnvConfig,
    apply_overrides,
    from_dict,
    load_yaml_mapping,
    to_dict,
)
from ceda.errors import ConfigError

PRESET_DIR = Path(__file__).with_name("presets")
PRESETS = ("paper", "improved", "guided", "targets")


def _check(name: str, value: float, low: float, high: float = math.inf) -> None:
    if not (low <= value <= high):
        hi = "inf" if high == math.inf else f"{high:g}"
        raise ConfigError(f"{name} = {value!r} is out of range: allowed [{low:g}, {hi}]")


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of one training run (SPEC §6). Defaults are the paper's."""

    preset: str = "paper"
    scenario: str = "baseline"
    seed: int = 0
    episodes: int = 12_000
    max_env_steps: int = 0  # stop once this many world-steps are collected (0: no limit)
    # collection
    num_envs: int = 1  # worlds stepped together by the batched core
    updates_per_step: float = 1.0  # gradient updates per collected world-step
    learning_starts: int = 128  # transitions in the buffer before the first update
    # network
    hidden: tuple[int, ...] = (256, 256, 128)
    dueling: bool = False
    # learning
    buffer_size: int = 50_000
    batch_size: int = 128
    gamma: float = 0.99
    lr: float = 1e-4
    lr_schedule: Literal["constant", "linear", "cosine"] = "constant"
    lr_final: float = 0.1  # final lr as a fraction of lr (linear/cosine)
    loss: Literal["mse", "huber"] = "mse"
    double_dqn: bool = False
    n_step: int = 1
    # paper: a landed drone's TD term leaves the loss and its landing step does not
    # bootstrap; False keeps learning the landed drone's value of the rest of the episode
    # (the shared death penalties it still receives), so landing early is not free
    mask_landed: bool = True
    # beyond the paper: never choose (or bootstrap through) a move the drone's own obstacle
    # view shows blocked, or LAND away from its landing zone (ceda/agents/masking.py)
    mask_actions: bool = False
    # beyond the paper, with mask_actions: no move onto the nearest drone's cell, and every
    # drone but drone 0 keeps out of the cells next to it (ceda/agents/masking.py)
    give_way: bool = False
    # beyond the paper, with mask_actions and obs_features = guidance: never undo the
    # previous move (ceda/agents/masking.py)
    no_reversal: bool = False
    # what the network's outputs mean (ceda/agents/actions.py): "primitive" moves (the
    # paper) or "targets" (a patient slot, wait at home, land; flown by the baselines'
    # hazard-aware path follower), beyond the paper
    action_space: Literal["primitive", "targets"] = "primitive"
    # targets only: a world re-decides when a drone's legal choices change (a patient
    # spawns, is served or expires; a drone lands) and at least every this many steps
    decide_every: int = 25
    # beyond the paper: what the network reads besides the world's observation
    # (ceda/agents/features.py): "none" (the paper) or "guidance" (primitive moves only:
    # the first move toward each active patient and home, and the previous action)
    obs_features: Literal["none", "guidance"] = "none"
    grad_clip: float = 1.0
    target_update_episodes: int = 10  # K, hard copy every K finished episodes
    # exploration: exponential from eps_start to eps_end over eps_fraction of the episodes
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.95
    # beyond the paper: an exploratory choice is held for a geometric number of steps with
    # this mean (temporally extended ε-greedy), or until it turns illegal; 1 is the
    # paper's one-step ε-greedy. Target choices need it: one random target per step only
    # dithers around the start cell
    explore_hold: float = 1.0
    # bookkeeping
    eval_every: int = 200  # episodes between greedy evaluations (0: only at the end)
    eval_episodes: int = 20
    # greedy evaluation episode i uses seed eval_seed + i: validation seeds by default, so
    # best.pt is chosen on worlds no report uses (reports use seeds 0–99)
    eval_seed: int = 100_000
    checkpoint_every: int = 50  # episodes between checkpoints
    save_replay: bool = True  # store the replay buffer with each checkpoint (exact resume)
    threads: int = 1  # torch intra-op threads (1 is fastest on a busy 2-core machine)
    env: EnvConfig = field(default_factory=EnvConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.preset, str) or not self.preset:
            raise ConfigError(f"preset = {self.preset!r} must be a non-empty name")
        ints = {
            "seed": (0, 2**31 - 1),
            "episodes": (1, math.inf),
            "max_env_steps": (0, math.inf),
            "num_envs": (1, 4096),
            "learning_starts": (1, math.inf),
            "buffer_size": (1, 10**8),
            "batch_size": (1, 1 << 16),
            "n_step": (1, 100),
            "target_update_episodes": (1, math.inf),
            "eval_every": (0, math.inf),
            "eval_episodes": (1, math.inf),
            "eval_seed": (0, 2**31 - 1),
            "checkpoint_every": (1, math.inf),
            "threads": (1, 256),
            "decide_every": (1, 100_000),
        }
        for name, (lo, hi) in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{name} = {value!r} must be an integer")
            _check(name, value, lo, hi)
        _check("updates_per_step", self.updates_per_step, 0.0, 1000.0)
        _check("gamma", self.gamma, 0.0, 1.0)
        _check("lr", self.lr, 1e-12, 1.0)
        _check("lr_final", self.lr_final, 0.0, 1.0)
        _check("grad_clip", self.grad_clip, 0.0)
        _check("eps_start", self.eps_start, 0.0, 1.0)
        _check("eps_end", self.eps_end, 0.0, self.eps_start)
        _check("eps_fraction", self.eps_fraction, 1e-9, 1.0)
        _check("explore_hold", self.explore_hold, 1.0, 10_000.0)
        if self.action_space not in ("primitive", "targets"):
            raise ConfigError(
                f"action_space = {self.action_space!r} is unknown: choose primitive or targets"
            )
        if self.mask_actions and self.action_space != "primitive":
            raise ConfigError(
                "mask_actions = true applies to action_space = primitive only "
                "(target choices are always masked to active patients)"
            )
        if self.give_way and not self.mask_actions:
            raise ConfigError("give_way = true needs mask_actions = true (it is part of the mask)")
        if self.no_reversal and not (self.mask_actions and self.obs_features == "guidance"):
            raise ConfigError(
                "no_reversal = true needs mask_actions = true and obs_features = guidance "
                "(the guidance extras carry the previous action)"
            )
        if self.obs_features not in ("none", "guidance"):
            raise ConfigError(
                f"obs_features = {self.obs_features!r} is unknown: choose none or guidance"
            )
        if self.obs_features != "none" and self.action_space != "primitive":
            raise ConfigError(
                f"obs_features = {self.obs_features} applies to action_space = primitive only"
            )
        if not self.hidden or any(isinstance(h, bool) or h < 1 for h in self.hidden):
            raise ConfigError(f"hidden = {self.hidden!r} must be a list of sizes >= 1")
        if self.batch_size > self.buffer_size:
            raise ConfigError(
                f"batch_size = {self.batch_size} must not exceed buffer_size = {self.buffer_size}"
            )
        if not isinstance(self.env, EnvConfig):
            raise ConfigError(f"env must be an EnvConfig, got {type(self.env).__name__}")

    @property
    def obs_dim(self) -> int:
        """Floats the network reads per drone: the world's observation and the extras."""
        from ceda.agents.features import extra_dim

        return self.env.obs_dim + extra_dim(self.obs_features, self.env.num_patients)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return from_dict(cls, data)

    def replace(self, **changes: Any) -> TrainConfig:
        return apply_overrides(self, changes)


def load_preset(
    preset: str | Path = "paper",
    scenario: str | None = None,
    overrides: list[str] | dict[str, Any] | None = None,
) -> TrainConfig:
    """A preset by name (or a YAML file path), on a scenario, with ``key=value`` overrides.

    A preset YAML holds the run's fields and optionally an ``env:`` mapping of
    environment overrides applied on top of the scenario.
    """
    path = Path(preset)
    if str(preset) in PRESETS:
        path = PRESET_DIR / f"{preset}.yaml"
    elif path.suffix not in (".yaml", ".yml"):
        raise ConfigError(f"preset {str(preset)!r} is unknown: choose one of {', '.join(PRESETS)}")
    data = load_yaml_mapping(path)
    env_over = data.pop("env", None) or {}
    if not isinstance(env_over, dict):
        raise ConfigError(f"preset {str(path)!r}: 'env' must be a mapping")
    scen = scenario or data.get("scenario", "baseline")
    data["scenario"] = scen
    env = apply_overrides(
        EnvConfig.scenario(scen), {f"env.{k}": v for k, v in _flatten(env_over).items()}, "env"
    )
    cfg = from_dict(TrainConfig, {**data, "env": env.to_dict()})
    if overrides:
        cfg = apply_overrides(cfg, overrides)
    return cfg


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, f"{key}."))
        else:
            out[key] = v
    return out
