# CausalDyna, in rl-zoo3's format: top-level key = env id; rl-zoo3 keys (n_timesteps, policy, ...)
# and CausalDyna constructor parameters. The default --conf-file of `causaldyna-train --algo causaldyna`,
# also read by `causaldyna-experiment`.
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

PushingFriction-v0: &paper
  n_timesteps: !!float 6e5           # [5.2] 600k steps in Pushing Friction and Pushing Mass
  policy: "MlpPolicy"
  policy_kwargs: "dict(net_arch=[256, 256])"  # [A] actor and critic 2 x 256; ReLU [A] is SB3's default activation
  learning_rate: !!float 1e-4        # [B] policy learning rate (actor, critic, entropy coefficient; Adam [5.2])
  batch_size: 256                    # [B] policy batch size
  train_freq: 1                      # [B] "updated for 5 iterations per real environment step"
  gradient_steps: 5                  # [B]
  learning_starts: 5000              # [ours] random-action warm-up of 20 episodes (250 steps each): the first model fit gets 4000 training / 1000 holdout transitions
  gamma: 0.99                        # [ours] SB3's default (not in the paper)
  tau: 0.005                         # [ours] SB3's default (not in the paper)
  ent_coef: "auto"                   # [ours] SB3's default: SAC's automatic entropy tuning
  buffer_size: 100000                # [B] real replay buffer D_r of MBPO and CausalDyna: 100k
  real_ratio: 0.2                    # [5.2] 20% of each policy batch from the real buffer, the rest from model rollouts
  rollout_length: 10                 # [5.2] K = 10
  model_kwargs: &paper_model         # the paper's world model (the constructor's defaults)
    ensemble_size: 7                 # [5.2] bootstrap ensemble of 7 (Swish activation [A]: the constructor's default)
    n_elites: 7                      # [5.2] "we randomly pick one model from the ensemble" (no elite selection is mentioned)
    net_arch: [200, 200, 200]        # [A] world model 3 x 200
    learning_rate: !!float 3e-4      # [B]
    batch_size: 256                  # [B]
    holdout_ratio: 0.2               # [B] random 80% / 20% train / holdout split of D_r
    patience: 2                      # [ours] "until converge is evaluated on the holdout set" [B]: stop after 2 epochs without a 1% holdout improvement of any member (MBPO's rule with patience 2; warm refits every 250 steps, see results/benchmarks/model_fit_caps.md)
    max_epochs: 6                    # [ours] bounds the time of one refit (the constructor's default)
    epoch_size: 4000                 # [ours] samples per member per epoch (the constructor's default)
  model_train_freq: 250              # [B] "we train the model once for every 250 real environment steps"
  # n_rollouts: not set [ours]: the constructor's default generates enough rollouts for each model transition to be drawn about once per refit
  counterfactual_ratio: 0.2          # [5.2] alpha of Alg. 2: 20% of the rollouts counterfactual (out-of-distribution)

PushingMass-v0: &mass
  <<: *paper                         # [5.2] same settings as Pushing Friction, but for the world model:
  # [ours] the world model of issue 33 on the mass tasks measured (results/benchmarks/world_model_lr_pushing.md,
  # 20k PushingMass transitions): per-member holdout MSE 0.604 -> 0.460, one-step joint-position error
  # 0.60 -> 0.25, reach-reward correlation on model transitions 0.41 (on sampled states, the paper's) -> 0.84
  # (on the mean), and a pushed block at 0.1 kg (trained on 0.015-0.045) predicted to move 216 mm (truth
  # 326; the paper's model 163); in the 150k
  # PushingMassUnbalanced MBPO cell its holdout MSE was 0.34 at 70k against the paper model's 0.48. It costs
  # 0.81x CausalDyna's env steps/s (results/benchmarks/model_option_cost.md). The paper's model:
  # model_kwargs=dict() in Python, or these seven keys at their values in the PushingFriction-v0 entry.
  model_kwargs:
    <<: *paper_model
    learning_rate: !!float 1e-3      # [ours] lr 3e-4 [B] underfits at 250-step refits (holdout 0.56 at 200 minibatches)
    epoch_size: 2560                 # [ours] a fixed budget: 20 epochs of 10 minibatches, 200 per warm refit,
    max_epochs: 20                   #        each member's best snapshot kept (the property-linear model needs it:
    patience: 20                     #        holdout 0.588 at the paper's budget)
    property_structure: "linear"     # [ours] affine in 1/m: F/m exactly representable, unseen masses extrapolated linearly
    property_features: "env"         # [ours] phi(mass) = 1/m, as the env layout declares
    reward_from: "mean"              # [ours] rewards on the mean prediction (the stored state stays sampled)

PickingMass-v0:
  <<: *paper                         # the paper's world model: the mass model above is not measured here yet
  n_timesteps: !!float 1.2e6         # [5.2] 1.2M steps in Picking Mass

PushingMassUnbalanced-v0:
  <<: *mass
  n_timesteps: !!float 6e5           # [5.3] "all the models on all the 3 settings are trained for 600 thousand steps"
  counterfactual_ratio: 0.667        # [5.3] alpha = 2/3 in the unbalanced experiment

PushingFrictionUnbalanced-v0: &unbalanced
  <<: *paper
  n_timesteps: !!float 6e5           # [5.3] "all the models on all the 3 settings are trained for 600 thousand steps"
  counterfactual_ratio: 0.667        # [5.3] alpha = 2/3 in the unbalanced experiment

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
  real_ratio: 0.2
  model_train_freq: 250
  rollout_length: 5
  model_kwargs:
    ensemble_size: 5
    n_elites: 3
    net_arch: [64, 64, 64]
    # The world model of issue 33, chosen on 8 seeds per method (results/experiments/puck-ood-model-linear/):
    # CausalDyna's unseen FSR 0.573 +- 0.234 -> 0.783 +- 0.059 (exact Mann-Whitney p = 0.003), now above MBPO's
    # 0.642 +- 0.147 (p = 0.038); MBPO's own unseen FSR fell from 0.716 +- 0.088 (p = 0.16). The paper's model:
    # delete these six keys.
    property_structure: "linear"     # affine in 1/m: F/m exactly representable, unseen masses extrapolated linearly
    property_features: "env"         # phi(mass) = 1/m, as the env layout declares
    reward_from: "mean"              # rewards on the mean prediction (the stored state stays sampled)
    epoch_size: null                 # MBPO's refit rule: full passes over the training split ...
    patience: 5                      # ... until 5 epochs without a 1% holdout gain ...
    max_epochs: 100                  # ... at most 100 epochs (about 1 s per refit at 10k puck transitions)
  counterfactual_ratio: 0.2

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
  model_kwargs:
    ensemble_size: 5
    n_elites: 3
    net_arch: [64, 64, 64]
  counterfactual_ratio: 0.667
