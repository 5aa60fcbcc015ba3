# SAC baseline (rl-zoo3 format: entry = env id). Read by `causaldyna-experiment` and `causaldyna-train`.
# The SAC settings are the same in causaldyna.yml and mbpo.yml so that the three methods differ only
# by the model-based part.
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
