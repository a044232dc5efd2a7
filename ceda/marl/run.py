"""BenchMARL's hydra entry point with this project's tasks registered::

    python -m ceda.marl.run algorithm=mappo task=ceda/golden_hour seed=0 \
        experiment.max_n_frames=600000

Everything else is BenchMARL's: its algorithms, models and experiment configs, and
``key=value`` overrides as ``benchmarl/run.py`` takes them.
"""

from __future__ import annotations

import warnings

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from ceda.errors import CedaError
from ceda.marl.benchmarl_task import register


@hydra.main(version_base=None, config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    from benchmarl.hydra_config import load_experiment_from_hydra

    task_name = HydraConfig.get().runtime.choices.task
    print(f"\nAlgorithm: {HydraConfig.get().runtime.choices.algorithm}, Task: {task_name}")
    print(OmegaConf.to_yaml(cfg))
    try:
        experiment = load_experiment_from_hydra(cfg, task_name=task_name)
    except CedaError as exc:  # a bad task field: one line, no traceback
        raise SystemExit(f"error: {exc}") from None
    experiment.run()


register()
# BenchMARL looks for a TaskConfig dataclass inside its own package; ours is
# ceda.marl.benchmarl_task.TaskConfig, checked when the task is made
warnings.filterwarnings("ignore", message="TaskConfig python dataclass not found")

if __name__ == "__main__":
    main()
