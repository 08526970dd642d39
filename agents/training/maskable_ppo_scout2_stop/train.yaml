name: maskable_ppo_scout2_stop
env:
  config: fast
  overrides:
    sphere.scout_nside: 2
    env.streak_weight: 1.0
    env.distance_obs: true
    env.motion_cost_per_s: 0.0002
    env.image_cost: 0.0002
    env.stop_action: true
    env.update_every: 4
  train_samples: random:train:0-63
  val_samples: random:val
  measurement_store: data/fast-pool
algorithm: maskable_ppo
total_timesteps: 100000
n_envs: 2
vec_env: subprocess
seed: 0
device: cpu
policy:
  channels: 32
  layers: 2
  net_arch:
  - 64
  head: pixel
hyperparameters:
  learning_rate: 0.0003
  n_steps: 128
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
eval:
  freq: 8192
  episodes: 8
  overrides: {}
checkpoint:
  freq: 2048
