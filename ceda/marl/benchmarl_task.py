"""The world as a BenchMARL task (needs the ``[marl]`` extra).

:class:`CedaTask` enumerates the paper's ``baseline`` and the hard suite's five scenarios;
each member's config (``ceda/marl/conf/task/ceda/<scenario>.yaml``) says the action space,
the reward and how choices are held. From Python::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from ceda.marl.benchmarl_task import CedaTask

    Experiment(
        task=CedaTask.GOLDEN_HOUR.get_from_yaml(),
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=ExperimentConfig.get_from_yaml(),
    ).run()

and from BenchMARL's hydra command line, through ``python -m ceda.marl.run
algorithm=mappo task=ceda/golden_hour`` (:mod:`ceda.marl.run`).

Seeds: BenchMARL gives its training and its evaluation env the experiment's seed ``s``;
the task plays episode seeds ``10^9 + 10^6·s + i`` (the training namespace of ``ceda
train-set``), so nothing a library trains on is an evaluation seed (0–99) or a validation
seed (10^5+). Reported numbers come from :mod:`ceda.marl.policy` on the evaluation seeds.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from benchmarl.environments import Task, TaskClass, task_config_registry
from benchmarl.utils import _read_yaml_config
from torchrl.data import Composite
from torchrl.envs import EnvBase

from ceda.agents.worlds import scenario_config
from ceda.config import HARD_SCENARIOS, SCENARIOS, RewardConfig
from ceda.errors import ConfigError
from ceda.marl.drivers import SPACES

CONF = Path(__file__).parent / "conf"
TRAINING_SEEDS = 10**9  # first episode seed of the training namespace
REWARDS = {
    # the reward `ceda train-set` learns from (no shaping toward the nearest patient, no
    # clean-cell bonus, the abandon charge): the default, so the comparison is like for like
    "ceda": RewardConfig(shaping=0.0, clean=0.0, abandon=100.0),
    "paper": RewardConfig(),  # SPEC §4 as written
}


@dataclass
class TaskConfig:
    scenario: str
    action_space: str = "choice"
    reward: str = "ceda"
    decide_every: int = 10
    mask_actions: bool = True  # primitive space only

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ConfigError(
                f"scenario = {self.scenario!r} is unknown: choose from {list(SCENARIOS)}"
            )
        if self.action_space not in SPACES:
            raise ConfigError(f"action_space = {self.action_space!r}: choose one of {list(SPACES)}")
        if self.reward not in REWARDS:
            raise ConfigError(f"reward = {self.reward!r}: choose one of {list(REWARDS)}")
        if (
            isinstance(self.decide_every, bool)
            or not isinstance(self.decide_every, int)
            or (self.decide_every < 1)
        ):
            raise ConfigError(f"decide_every = {self.decide_every!r} is out of range [1, inf)")


def task_config(config: dict[str, Any]) -> TaskConfig:
    """A task's config dict checked field by field (unknown and missing fields named)."""
    names = [f.name for f in fields(TaskConfig)]
    unknown = sorted(set(config) - set(names))
    if unknown:
        raise ConfigError(f"task field(s) {unknown} are unknown: the fields are {names}")
    if "scenario" not in config:
        raise ConfigError(f"task field 'scenario' is missing: choose from {list(SCENARIOS)}")
    return TaskConfig(**config)


def make_env(cfg: TaskConfig, num_envs: int, seed: int | None, device: Any) -> EnvBase:
    from ceda.marl.torchrl_env import CedaTorchEnv

    world = scenario_config(cfg.scenario, REWARDS[cfg.reward])
    options: dict[str, Any] = (
        {"decide_every": cfg.decide_every}
        if cfg.action_space == "choice"
        else {"mask_actions": cfg.mask_actions}
    )
    first = TRAINING_SEEDS + 10**6 * int(seed or 0)
    return CedaTorchEnv(world, num_envs, cfg.action_space, seed=first, device=device, **options)


class CedaClass(TaskClass):
    def __init__(self, name: str, config: dict[str, Any]) -> None:
        super().__init__(name, config)
        task_config(self.config)  # a bad field is refused here, by name, from any loader

    def task_config(self) -> TaskConfig:
        return task_config(self.config)

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device):
        cfg = self.task_config()
        return lambda: make_env(cfg, num_envs, seed, device)

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return env.config.horizon  # a choice is held one world step at least

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return copy.deepcopy(env.group_map)

    def _only(self, env: EnvBase, key: str) -> Composite:
        spec = env.full_observation_spec_unbatched.clone()  # BenchMARL's specs are per world
        for k in list(spec.keys()):
            if k != "agents":
                del spec[k]
        for k in list(spec["agents"].keys()):
            if k != key:
                del spec["agents"][k]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._only(env, "observation")

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return self._only(env, "action_mask")

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    @staticmethod
    def env_name() -> str:
        return "ceda"

    @staticmethod
    def log_info(batch) -> dict[str, float]:
        steps = batch.get(("next", "world_steps"))
        return {"world_steps": float(steps.sum())}


class CedaTask(Task):
    """The paper's ``baseline`` and the hard suite, with the configs in ``CONF/task/ceda``."""

    BASELINE = None
    GOLDEN_HOUR = None
    SURGE = None
    INCIDENT_CLUSTERS = None
    WIDE_AREA = None
    BLACKOUT = None

    @staticmethod
    def associated_class():
        return CedaClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        path = path or str(CONF / "task" / "ceda" / f"{self.name.lower()}.yaml")
        return self.get_task(config=_read_yaml_config(path))


assert {t.name.lower() for t in CedaTask} == {"baseline", *HARD_SCENARIOS}


def register() -> None:
    """Make ``task=ceda/<scenario>`` known to BenchMARL's hydra loader."""
    for task in CedaTask:
        task_config_registry[f"ceda/{task.name.lower()}"] = task
