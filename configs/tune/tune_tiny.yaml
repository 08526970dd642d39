# A smoke study on the tiny scale: two trials of tiny_smoke (256 steps each, validations at 128
# and 256), ASHA comparing them at 128 steps. Checks the tool end to end.
# ctgym tune --config configs/tune/tune_tiny.yaml --out runs/tune/tiny
base: tiny_smoke                   # a training YAML: built-in name or path
space:                             # dotted training-YAML keys -> loguniform / uniform: [lo, hi], choice: [...]
  hyperparameters.learning_rate: {loguniform: [1.0e-4, 3.0e-3]}
  hyperparameters.ent_coef: {uniform: [0.0, 0.02]}
  env.overrides.env.streak_weight: {uniform: [0.0, 1.0]}  # trained on; validated on the base's (0)
num_samples: 2
scheduler:                         # ASHA, in env steps (all envs together, as total_timesteps)
  type: asha
  grace_period: 128
  reduction_factor: 2
  max_t: 256
metric: validation_return          # the mean return of a trial's latest validation
mode: max
resources_per_trial: {cpu: 1}
seed: 0                            # seed of the sampling of the space
