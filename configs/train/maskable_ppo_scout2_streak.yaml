# MaskablePPO in the regime where the choice of poses matters most (docs/results/regime, the study of
# scout sizes): the Nside-2 scout at budget 120, so the policy chooses about 82 of the 120 images,
# with the reward's streak term (env.streak_weight), the figure the policies differ in there.
# The same network and budget class as maskable_ppo_2core; two shared CPU cores, under an hour.
# ctgym train --config configs/train/maskable_ppo_scout2_streak.yaml --out runs/train/maskable_ppo_scout2_streak
name: maskable_ppo_scout2_streak
env:
  config: fast
  overrides: {sphere.scout_nside: 2, env.streak_weight: 1.0}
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
  net_arch: [64, 64]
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
