# DQN (Stable-Baselines3) for comparison: epsilon-greedy training learns from the env's
# invalid-action penalty; evaluation and ctgym.agents.load take the masked argmax of Q.
# ctgym train --config configs/train/dqn.yaml --out runs/train/dqn
name: dqn
env:
  config: fast
  train_samples: random:train:0-63
  val_samples: random:val
algorithm: dqn
total_timesteps: 100000
n_envs: 2
vec_env: subprocess
seed: 0
policy:
  channels: 32
  layers: 2
  net_arch: [64, 64]
hyperparameters:                   # see ctgym.agents.config.DQNParams
  learning_rate: 1.0e-4
  buffer_size: 50000
  learning_starts: 500
  batch_size: 32
  train_freq: 4
  target_update_interval: 1000
  exploration_fraction: 0.2
  exploration_final_eps: 0.05
eval:
  freq: 4096
  episodes: 8
checkpoint:
  freq: 8192
