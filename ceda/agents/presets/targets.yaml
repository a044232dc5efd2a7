# The improved preset with target choices instead of primitive moves (beyond the paper,
# ceda/agents/actions.py): the network picks a patient slot, "wait at home" or "land"
# for each drone at events (held in between), and the baselines' hazard-aware path
# follower flies it.
# This is the preset of the shipped policy (docs/model-card.md).
preset: targets
scenario: baseline
episodes: 600
num_envs: 8                # collect from 8 worlds at once through the batched core
updates_per_step: 0.03125  # one update per 4 batched steps of the 8 worlds; measured:
                           # 4x as many (0.125) overfit the few decision transitions
learning_starts: 500        # decision transitions (one per held choice)
hidden: [256, 256, 128]
dueling: false             # measured: worse on the small world (0.24 with vs 0.35 without)
buffer_size: 200000
batch_size: 256
gamma: 0.99
lr: 3.0e-4
lr_schedule: constant      # measured: cosine made no difference
lr_final: 0.1
loss: huber
double_dqn: true
n_step: 1                  # measured: 3-step returns hurt (0.24 vs 0.46)
action_space: targets
# a landed drone keeps learning the shared penalties of the rest of the episode:
# with the paper's masking, landing at once (+R_land, then nothing) is a trap
mask_landed: false
grad_clip: 1.0
target_update_episodes: 10
eps_start: 1.0
eps_end: 0.05
eps_fraction: 0.3
decide_every: 25           # choices are held between events, re-decided at least every 25 steps
env:
  reward:
    # training reward only (evaluation metrics do not depend on it): an early
    # termination charges each patient left unserved like a death, closing the paper
    # reward's loophole where landing at once (R_land, then no more death penalties)
    # beats trying
    abandon: 100.0
