# Your own rl-zoo3 hyperparameter file for causaldyna-train (-conf / --conf-file): the top-level key
# is the env id; rl-zoo3's keys (n_timesteps, policy, env_kwargs, ...) and CausalDyna's constructor
# parameters sit under it. A key CausalDyna does not know ends the run with a one-line error.
#
# This entry trains on PuckMass-v0 with masses U[0.5, 1.5] and imagines masses U[1.5, 4.0] (what the
# env's "ood" preset declares, written out here to show the forms): smaller and faster than the
# package's own file (sb3_causaldyna/hyperparams/causaldyna.yml).
PuckMass-v0:
  n_timesteps: !!float 2e4
  policy: "MlpPolicy"
  env_kwargs:                        # gym.make keywords: the training distribution of the mass
    mass: {low: 0.5, high: 1.5}
  policy_kwargs: "dict(net_arch=[64, 64])"
  learning_rate: !!float 1e-3
  buffer_size: 50000
  learning_starts: 400
  batch_size: 256
  gamma: 0.98
  tau: 0.01
  train_freq: 1
  gradient_steps: 2
  # CausalDyna: the share of counterfactual rollouts (the paper's alpha), K, and M
  counterfactual_ratio: 0.2
  rollout_length: 5
  counterfactual_space: {mass: {low: 1.5, high: 4.0}}
  # the world model: a 5-member ensemble of 3 x 64, refit every 250 env steps
  real_ratio: 0.2
  model_train_freq: 250
  model_kwargs:
    ensemble_size: 5
    n_elites: 3
    net_arch: [64, 64, 64]
