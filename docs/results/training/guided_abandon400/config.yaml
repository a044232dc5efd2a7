preset: guided
scenario: baseline
seed: 0
episodes: 12000
max_env_steps: 600000
num_envs: 8
updates_per_step: 0.5
learning_starts: 2000
hidden:
- 256
- 256
- 128
dueling: false
buffer_size: 200000
batch_size: 256
gamma: 0.99
lr: 0.0003
lr_schedule: constant
lr_final: 0.1
loss: huber
double_dqn: true
n_step: 1
mask_landed: true
mask_actions: true
give_way: true
no_reversal: true
action_space: primitive
decide_every: 25
obs_features: guidance
grad_clip: 1.0
target_update_episodes: 10
eps_start: 1.0
eps_end: 0.05
eps_fraction: 0.3
explore_hold: 1.0
eval_every: 50
eval_episodes: 20
eval_seed: 100000
checkpoint_every: 100
save_replay: true
threads: 1
env:
  width: 50
  height: 50
  num_obstacles: 200
  obstacle_layout: clustered
  map_seed: 0
  randomize_map: false
  num_drones: 2
  landing_zones: null
  start_cells: null
  horizon: 800
  num_patients: 8
  n_init: 4
  spawn_interval: 75
  spawn_layout: uniform
  num_clusters: 3
  cluster_radius: 4
  t_max: 250
  triage_probs:
  - 0.3333333333333333
  - 0.3333333333333333
  - 0.3333333333333333
  decay_a:
  - - 0.02
    - 0.05
  - - 0.05
    - 0.1
  - - 0.1
    - 0.2
  decay_b:
  - - 3.0
    - 5.0
  - - 2.0
    - 3.5
  - - 1.0
    - 2.5
  decay_rate_scale: 1.0
  theta_serious:
  - 0.4
  - 0.7
  theta_critical:
  - 0.1
  - 0.3
  theta_gap: 0.05
  battery_capacity: 100.0
  initial_battery: 1.0
  drain_base: 0.1
  drain_wind: 0.3
  low_battery: 20.0
  num_wind_zones: 3
  wind_radius: 2
  p_wind: 0.2
  num_signal_zones: 3
  signal_radius: 2
  p_fail: 0.3
  hazard_refresh: 30
  view_radius: 2
  monotone_delivery: true
  alpha: 0.5
  reward:
    step: 0.05
    clean: 0.02
    shaping: 0.5
    wind: 0.3
    signal: 0.3
    low_battery: 0.5
    closeness: 0.5
    close_radius: 4
    step_clip: 1.0
    goal: 100.0
    crash: 50.0
    battery_depleted: 200.0
    land: 100.0
    invalid_land: 2.0
    death: 100.0
    abandon: 400.0
