# The best primitive-move variant measured here (issue 14, docs/training.md, "The
# guided preset"): the paper's five actions and the paper's observation, plus what the
# imitation study found missing (docs/model-card.md, "Why imitation plateaus"): the
# first move of the hazard-aware path toward each active patient and home, and the
# previous action (ceda/agents/features.py). Learner: the improved preset's (Double DQN,
# Huber, 8 worlds, the abandon term) with legal-move masking. The paper preset stays
# exactly SPEC §6.
preset: guided
scenario: baseline
episodes: 12000            # at most the paper's budget; the issue also caps it at 3 h
num_envs: 8
updates_per_step: 0.5
learning_starts: 2000
hidden: [256, 256, 128]
dueling: false
buffer_size: 200000
batch_size: 256
gamma: 0.99
lr: 3.0e-4
lr_schedule: constant
lr_final: 0.1
loss: huber
double_dqn: true
n_step: 1
mask_landed: true
mask_actions: true         # never a move into a seen obstacle, never LAND off the zone
give_way: true             # no move onto the nearest drone, drones 1.. keep a cell away
no_reversal: true          # never undo the previous move (37 % of greedy moves did, without it)
obs_features: guidance
grad_clip: 1.0
target_update_episodes: 10
eps_start: 1.0
eps_end: 0.05
eps_fraction: 0.3
eval_every: 200
checkpoint_every: 100
env:
  reward:
    abandon: 100.0
