# MBPO at the MBPO paper's own settings (Janner et al. 2019, "When to Trust Your Model"), for the
# comparison of our MBPO with the published one (benchmarks/mbpo_mujoco.py; `causaldyna-train --algo mbpo
# --env Hopper-v5 -conf sb3_causaldyna/hyperparams/mujoco/mbpo.yml` also reads it). Needs the mujoco extra
# (pip install -e ".[mujoco]"). sac.yml beside it has SB3 SAC at the same SAC settings and updates per step.
#
# Sources:
#   [cfg]  the authors' code, jannerm/mbpo: examples/config/<task>/0.py (per-task values)
#   [base] the same repository: examples/development/base.py (SAC and exploration defaults)
#   [model] the same repository: mbpo/models/constructor.py and bnn.py (the world model and its fit)
#   [approx] our package cannot express MBPO's value exactly: the nearest setting, and why
#   [ours] not an MBPO setting
#
# Caveats (the project's MBPO research notes, shared/reference/research-mbpo.md, section 3.1): the authors ran the v2 tasks (mujoco-py),
# we run v5 (same dynamics and rules, new bindings); the paper's appendix table may give Hopper's schedule
# as [20, 100, 1, 15] where the code has [20, 150, 1, 15] (unverified recollection; the code's value is used).

InvertedPendulum-v5:
  n_timesteps: !!float 2e4            # [cfg] n_epochs 80 x epoch_length 250 ("20k steps")
  policy: "MlpPolicy"
  policy_kwargs: "dict(net_arch=[256, 256])"  # [base] Gaussian policy and double Q, hidden (256, 256)
  learning_rate: !!float 3e-4         # [base] lr 3e-4 (policy, Q, entropy coefficient)
  batch_size: 256                     # [base] sampler batch_size 256
  gamma: 0.99                         # [cfg] discount
  tau: 0.005                          # [cfg] tau 5e-3
  target_update_interval: 1           # [base]
  ent_coef: "auto"                    # [base] SAC's automatic entropy tuning ...
  target_entropy: -0.05               # [cfg] ... towards target_entropy -0.05
  buffer_size: 1000000                # [base] SimpleReplayPool max_size 1e6
  learning_starts: 5000               # [base] the value in effect: the task config says n_initial_exploration_steps 500, but base.py deep-merges its MBPO entry (5000) over the config and the later value wins (softlearning's deep_update); -params learning_starts:500 gives the config's
  train_freq: 1                       # [cfg] train_every_n_steps 1
  gradient_steps: 10                  # [cfg] n_train_repeat 10 SAC updates per env step
  real_ratio: 0.05                    # [cfg] 5% real data in each SAC batch
  model_train_freq: 250               # [cfg]
  n_rollouts: 100000                  # [cfg] rollout_batch_size 100e3 start states per refit
  rollout_length: 1                   # [cfg] rollout_schedule [1, 15, 1, 1]: k = 1 throughout
  model_retain_refits: 1              # [cfg] model_retain_epochs 1 x epoch_length 250 / model_train_freq 250
  model_kwargs:
    ensemble_size: 7                 # [cfg] num_networks 7
    n_elites: 5                      # [cfg] num_elites 5 (one elite drawn per sample and step)
    net_arch: [200, 200, 200, 200]   # [model] 4 hidden layers (hidden_dim 200), swish (the default activation)
    learning_rate: !!float 1e-3      # [model] Adam, learning rate 1e-3
    weight_decay: !!float 5e-5       # [approx] MBPO: L2 decay per layer 2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4 (output); ours: one value for every parameter
    batch_size: 256                  # [model]
    holdout_ratio: 0.2               # [model] 20% holdout ...
    holdout_eval_size: 5000          # [approx] ... of at most 5,000 samples (max_logging), the rest trained on; ours trains on the 80% and evaluates 5,000 of the holdout
    epoch_size: null                 # [model] an epoch is one pass over the training split
    patience: 6                      # [model] stop when epochs_since_update > 5
    max_epochs: 1000                 # [approx] MBPO: no cap (max_epochs None, max_model_t None); ours must have one
    first_fit_patience: 6            # [model] the same rule for the first fit
    first_fit_max_epochs: 1000       # [approx] as max_epochs
    prefit_baseline: false           # [model] the snapshots start at 1e10 at every fit: each member's first epoch always counts as an improvement

Hopper-v5:
  n_timesteps: !!float 1.25e5         # [ours] the range of the paper's Fig. 2 for Hopper (the config's n_epochs is 1000, i.e. 1M steps)
  policy: "MlpPolicy"
  policy_kwargs: "dict(net_arch=[256, 256])"  # [base]
  learning_rate: !!float 3e-4         # [base]
  batch_size: 256                     # [base]
  gamma: 0.99                         # [cfg]
  tau: 0.005                          # [cfg]
  target_update_interval: 1           # [base]
  ent_coef: "auto"                    # [base]
  target_entropy: -1.0                # [cfg] target_entropy -1
  buffer_size: 1000000                # [base]
  learning_starts: 5000               # [base] n_initial_exploration_steps 5000 (MBPO's algorithm entry)
  train_freq: 1                       # [cfg] train_every_n_steps 1
  gradient_steps: 20                  # [cfg] n_train_repeat 20
  real_ratio: 0.05                    # [cfg]
  model_train_freq: 250               # [cfg]
  n_rollouts: 100000                  # [cfg] rollout_batch_size 100e3
  rollout_length: [20, 150, 1, 15]    # [cfg] rollout_schedule: k from 1 (epoch 20) to 15 (epoch 150), epochs of 1000 steps (epoch_length 1000)
  model_retain_refits: 4              # [cfg] model_retain_epochs 1 x epoch_length 1000 / model_train_freq 250 (FIFO)
  model_kwargs:
    ensemble_size: 7                 # [cfg]
    n_elites: 5                      # [cfg]
    net_arch: [200, 200, 200, 200]   # [model]
    learning_rate: !!float 1e-3      # [model]
    weight_decay: !!float 5e-5       # [approx] see InvertedPendulum-v5
    batch_size: 256                  # [model]
    holdout_ratio: 0.2               # [model]
    holdout_eval_size: 5000          # [approx] see InvertedPendulum-v5
    epoch_size: null                 # [model]
    patience: 6                      # [model]
    max_epochs: 1000                 # [approx]
    first_fit_patience: 6            # [model]
    first_fit_max_epochs: 1000       # [approx]
    prefit_baseline: false           # [model]
