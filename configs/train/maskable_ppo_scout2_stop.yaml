# The 10^5-step run: MaskablePPO with the pixel head in the Nside-2 scout regime at budget 120,
# where a policy chooses about 83 of its images and the worst trajectory's error is 46 % above the
# sampler's (docs/signal.md), free to stop. The reward: the gain of the loop grid's quality_ref, the
# streak term (weight 1), and measurement time charged at 2e-4 per second, motion
# (motion_cost_per_s) and exposure alike (image_cost = 2e-4 x the 1 s exposure), so stopping or
# a shorter move is worth what the time it saves costs. The loop updates every 4 acquisitions
# (env.update_every, docs/training.md). Longer than a session on 2 cores: it goes on with
# ctgym train --config configs/train/maskable_ppo_scout2_stop.yaml --out agents/training/maskable_ppo_scout2_stop \
#     --resume agents/training/maskable_ppo_scout2_stop/checkpoints/model_<steps>_steps.zip
name: maskable_ppo_scout2_stop
env:
  config: fast
  overrides:
    sphere.scout_nside: 2
    env.streak_weight: 1.0
    env.distance_obs: true
    env.motion_cost_per_s: 2.0e-4
    env.image_cost: 2.0e-4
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
  freq: 8192
  episodes: 8
checkpoint:
  freq: 2048
