# The shipped agent (agents/pretrained/): MaskablePPO with the sphere-convolution features
# extractor at `fast`, on a budget two shared CPU cores finish in about an hour. The measurement data
# set is filled as training goes (or beforehand: ctgym dataset build --config fast
# --samples random:train:0-63 --out data/fast-pool); it changes no figure, only the time.
# ctgym train --config configs/train/maskable_ppo_2core.yaml --out runs/train/maskable_ppo_2core
name: maskable_ppo_2core
env:
  config: fast
  overrides: {}
  train_samples: random:train:0-63
  val_samples: random:val
  measurement_store: data/fast-pool
algorithm: maskable_ppo
total_timesteps: 6144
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
  freq: 2048
  episodes: 8
checkpoint:
  freq: 2048
