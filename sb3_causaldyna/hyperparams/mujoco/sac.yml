# SB3 SAC at the SAC settings of mbpo.yml beside it (the MBPO paper's, Janner et al. 2019) and at the
# same number of updates per env step, for benchmarks/mbpo_mujoco.py. Sources as in mbpo.yml:
#   [cfg] jannerm/mbpo examples/config/<task>/0.py; [base] examples/development/base.py
# The model-based keys of mbpo.yml do not apply to SAC; everything else is the same value.

InvertedPendulum-v5:
  n_timesteps: !!float 2e4            # [cfg] as mbpo.yml
  policy: "MlpPolicy"
  policy_kwargs: "dict(net_arch=[256, 256])"  # [base]
  learning_rate: !!float 3e-4         # [base]
  batch_size: 256                     # [base]
  gamma: 0.99                         # [cfg]
  tau: 0.005                          # [cfg]
  target_update_interval: 1           # [base]
  ent_coef: "auto"                    # [base]
  target_entropy: -0.05               # [cfg]
  buffer_size: 1000000                # [base]
  learning_starts: 5000               # [base] as mbpo.yml (the value in effect in the authors' code)
  train_freq: 1                       # [cfg]
  gradient_steps: 10                  # [cfg] the same 10 updates per env step as MBPO

Hopper-v5:
  n_timesteps: !!float 1.25e5         # as mbpo.yml
  policy: "MlpPolicy"
  policy_kwargs: "dict(net_arch=[256, 256])"  # [base]
  learning_rate: !!float 3e-4         # [base]
  batch_size: 256                     # [base]
  gamma: 0.99                         # [cfg]
  tau: 0.005                          # [cfg]
  target_update_interval: 1           # [base]
  ent_coef: "auto"                    # [base]
  target_entropy: -1.0                # [cfg]
  buffer_size: 1000000                # [base]
  learning_starts: 5000               # [base]
  train_freq: 1                       # [cfg]
  gradient_steps: 20                  # [cfg] the same 20 updates per env step as MBPO
