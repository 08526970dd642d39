# A study of maskable_ppo on the fast scale: the learning rate, the entropy coefficient, the
# network's width and the training reward's weights (env.streak_weight, env.motion_cost_per_s;
# every trial is validated on the base's reward, so the returns compare). 16 trials of up to 100k
# steps, validations every 4096; ASHA keeps the best half at 8192, 16384, 32768 and 65536 steps.
# ctgym tune --config configs/tune/tune_maskable_ppo.yaml --out runs/tune/maskable_ppo [--ray-address ADDRESS]
base: maskable_ppo
space:
  hyperparameters.learning_rate: {loguniform: [5.0e-5, 1.0e-3]}
  hyperparameters.ent_coef: {loguniform: [1.0e-4, 5.0e-2]}
  policy.channels: {choice: [16, 32, 64]}
  policy.net_arch: {choice: [[64], [64, 64], [128, 128]]}
  env.overrides.env.streak_weight: {uniform: [0.0, 2.0]}
  env.overrides.env.motion_cost_per_s: {loguniform: [1.0e-5, 1.0e-3]}
num_samples: 16
scheduler:
  type: asha
  grace_period: 8192
  reduction_factor: 2
metric: validation_return
mode: max
resources_per_trial: {cpu: 2}      # maskable_ppo's two subprocess envs
seed: 0
