# A smoke training on the tiny scale (minutes on 2 cores): checks the tool end to end.
# ctgym train --config configs/train/tiny_smoke.yaml --out runs/train/tiny_smoke
name: tiny_smoke
env:
  config: tiny
  train_samples: random:train:0-7
  val_samples: random:val
algorithm: maskable_ppo
total_timesteps: 256
n_envs: 2
vec_env: dummy
seed: 0
policy:
  channels: 8
  layers: 2
  net_arch: [32]
hyperparameters:
  learning_rate: 1.0e-3
  n_steps: 64
  batch_size: 32
  n_epochs: 4
eval:
  freq: 128
  episodes: 2
checkpoint:
  freq: 128
