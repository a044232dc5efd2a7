# `python -m ceda.marl.run algorithm=mappo task=ceda/golden_hour`: BenchMARL's own
# config.yaml, with its conf folder on the search path and this project's tasks beside it
defaults:
  - experiment: base_experiment
  - algorithm: ???
  - task: ???
  - model: layers/mlp
  - model@critic_model: layers/mlp
  - _self_

hydra:
  searchpath:
    - pkg://benchmarl.conf

experiment:
  loggers: [csv]  # wandb is not part of the extra
  render: false

seed: 0
