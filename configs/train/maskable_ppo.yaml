# MaskablePPO (sb3-contrib) with the sphere-convolution features extractor on the fast scale.
# ctgym train --config configs/train/maskable_ppo.yaml --out runs/train/maskable_ppo
name: maskable_ppo
env:
  config: fast                     # env config: tiny, fast, paper or a YAML path
  overrides: {}                    # dotted env config overrides, e.g. {acquisition.budget: 100}
  train_samples: random:train:0-63 # a pool of 64 training samples, one drawn per episode
  val_samples: random:val          # validation: its first eval.episodes members, fixed
algorithm: maskable_ppo            # maskable_ppo | ppo | dqn
total_timesteps: 100000
n_envs: 2
vec_env: subprocess                # subprocess | dummy
seed: 0
device: cpu
policy:
  channels: 32
  layers: 2
  net_arch: [64, 64]
hyperparameters:                   # Stable-Baselines3's names (see ctgym.agents.config.PPOParams)
  learning_rate: 3.0e-4
  n_steps: 128
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
eval:
  freq: 4096                       # env steps between validations (all envs together)
  episodes: 8
checkpoint:
  freq: 8192
