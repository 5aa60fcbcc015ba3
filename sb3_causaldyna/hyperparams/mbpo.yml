# MBPO (rl-zoo3 format: entry = env id): CausalDyna without counterfactual property generation.
# SAC settings as in sac.yml; model settings as in causaldyna.yml.
#
# PuckMass: the package's fast test env (no paper counterpart); small, fast settings.
PuckMass-v0:
  n_timesteps: !!float 3e4
  policy: "MlpPolicy"
  learning_rate: !!float 1e-3
  buffer_size: 50000
  learning_starts: 500
  batch_size: 256
  gamma: 0.98
  tau: 0.01
  train_freq: 1
  gradient_steps: 2
  policy_kwargs: "dict(net_arch=[64, 64])"
  real_ratio: 0.2
  model_train_freq: 250
  rollout_length: 5
  ensemble_size: 5
  n_elites: 3
  model_net_arch: [64, 64, 64]

PuckMassUnbalanced-v0:
  n_timesteps: !!float 3e4
  policy: "MlpPolicy"
  learning_rate: !!float 1e-3
  buffer_size: 50000
  learning_starts: 500
  batch_size: 256
  gamma: 0.98
  tau: 0.01
  train_freq: 1
  gradient_steps: 2
  policy_kwargs: "dict(net_arch=[64, 64])"
  real_ratio: 0.2
  model_train_freq: 250
  rollout_length: 5
  ensemble_size: 5
  n_elites: 3
  model_net_arch: [64, 64, 64]
