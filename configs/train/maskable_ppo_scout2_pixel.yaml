# MaskablePPO with the pixel head (policy.head: pixel) in the Nside-2 scout regime at budget 120:
# each pixel's logit comes from its own sphere features, so the policy can prefer pixels by their
# score (the pooled head of maskable_ppo_scout2_streak cannot, and learned one fixed tour), and the
# observation says where the arm stands (env.distance_obs), so it can trade quality for motion:
# the reward adds the streak term and charges 2e-4 per second of motion (60 s, about 30 % of the
# sampler's measurement time, cost 0.012, the size of a 5 % streak difference).
# ctgym train --config configs/train/maskable_ppo_scout2_pixel.yaml --out runs/train/maskable_ppo_scout2_pixel
name: maskable_ppo_scout2_pixel
env:
  config: fast
  overrides:
    sphere.scout_nside: 2
    env.streak_weight: 1.0
    env.distance_obs: true
    env.motion_cost_per_s: 2.0e-4
  train_samples: random:train:0-63
  val_samples: random:val
  measurement_store: data/fast-pool
algorithm: maskable_ppo
total_timesteps: 8192
n_envs: 2
vec_env: subprocess
seed: 0
device: cpu
policy:
  channels: 32
  layers: 2
  net_arch: [64]
  head: pixel
hyperparameters:
  learning_rate: 3.0e-4
  n_steps: 128
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
eval:
  freq: 4096
  episodes: 8
checkpoint:
  freq: 2048
