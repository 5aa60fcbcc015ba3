# SAC baseline, in rl-zoo3's format: top-level key = env id; rl-zoo3 keys and SAC constructor parameters.
# The default --conf-file of `causaldyna-train --algo sac`, also read by `causaldyna-experiment`.
#
# Sources (paper: Zhu, Li and Elhoseiny, CausalDyna):
#   [5.2]  paper section 5.2, "Hyperparameters" (out-of-distribution experiments)
#   [5.3]  paper section 5.3, "Hyperparameter" (unbalanced experiments: "the remaining hyperparameters
#          are the same as in the previous experiment")
#   [A]    paper Appendix A, Table 1 (architectures)
#   [B]    paper Appendix B (buffer sizes, world-model and policy training)
#   [ours] not given by the paper: our choice, with the reason
#
# The SAC settings are the same in causaldyna.yml, mbpo.yml and sac.yml (except SAC's buffer size, [B])
# and the model settings the same in causaldyna.yml and mbpo.yml, so the three methods differ only by
# what the paper compares.
#
# Settings: <Task>-v0 is the out-of-distribution preset, <Task>Unbalanced-v0 the 90/5/5 one (both
# registered by sb3_causaldyna_envs). `--env-kwargs preset:"'unbalanced'"` also selects a preset, but the
# entry used is still the one of the id given, so prefer the Unbalanced ids.

PushingMass-v0: &paper
  n_timesteps: !!float 6e5           # [5.2] 600k steps in Pushing Mass and Pushing Friction
  policy: "MlpPolicy"
  policy_kwargs: "dict(net_arch=[256, 256])"  # [A] actor and critic 2 x 256; ReLU [A] is SB3's default activation
  learning_rate: !!float 1e-4        # [B] policy learning rate (actor, critic, entropy coefficient; Adam [5.2])
  batch_size: 256                    # [B] policy batch size
  train_freq: 1                      # [B] "updated for 5 iterations per real environment step"
  gradient_steps: 5                  # [B]
  learning_starts: 5000              # [ours] the same random-action warm-up as causaldyna.yml and mbpo.yml (20 episodes of 250 steps)
  gamma: 0.99                        # [ours] SB3's default (not in the paper)
  tau: 0.005                         # [ours] SB3's default (not in the paper)
  ent_coef: "auto"                   # [ours] SB3's default: SAC's automatic entropy tuning
  buffer_size: 1000000               # [B] 1M for SAC: "SAC with 100k-size replay buffer cannot be trained well"

PushingFriction-v0:
  <<: *paper                         # [5.2] same settings as Pushing Mass

PickingMass-v0:
  <<: *paper
  n_timesteps: !!float 1.2e6         # [5.2] 1.2M steps in Picking Mass

PushingMassUnbalanced-v0: &unbalanced
  <<: *paper
  n_timesteps: !!float 6e5           # [5.3] "all the models on all the 3 settings are trained for 600 thousand steps"

PushingFrictionUnbalanced-v0:
  <<: *unbalanced

PickingMassUnbalanced-v0:
  <<: *unbalanced                    # [5.3] 600k steps for Picking Mass too in the unbalanced experiment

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
