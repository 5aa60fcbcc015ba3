"""Parts MBPO and CausalDyna share (as ``sb3_contrib.common`` holds those of sb3-contrib's algorithms).

Only what the algorithms use lives here: the front-ends' hyperparameter schema is
:mod:`sb3_causaldyna.hyperparams.schema`, the checks only tests and benchmarks run are
:mod:`sb3_causaldyna.testing`, and CausalDyna's own parts are under :mod:`sb3_causaldyna.causaldyna`.

- :mod:`~sb3_causaldyna.common.dynamics`: the probabilistic ensemble, its fit, and the world model
  as the paper's structural causal model;
- :mod:`~sb3_causaldyna.common.model_env` and :mod:`~sb3_causaldyna.common.rollouts`: the fitted
  model as a batched env of model transitions, and the branched rollouts run on it;
- :mod:`~sb3_causaldyna.common.model_buffer` and :mod:`~sb3_causaldyna.common.batch_mix`: the model
  buffer (an SB3 buffer) and the real/model mix of SAC's batches;
- :mod:`~sb3_causaldyna.common.observation_roles`: which observation entries are properties,
  constants and clocks, and the counterfactual space ``M``
  (:mod:`~sb3_causaldyna.common.counterfactual`);
- :mod:`~sb3_causaldyna.common.transition_functions` and :mod:`~sb3_causaldyna.common.termination`:
  the reward and termination of model transitions;
- :mod:`~sb3_causaldyna.common.samples` and :mod:`~sb3_causaldyna.common.real_buffer`: SB3's
  ``ReplayBufferSamples`` split and joined, and SB3's ``ReplayBuffer`` read for the model fit;
- :mod:`~sb3_causaldyna.common.fused_sac`: the fused SAC update, and
  :mod:`~sb3_causaldyna.common.squashed_gaussian`: SAC's actor sampling it (and the rollouts) use;
- :mod:`~sb3_causaldyna.common.precision`: ``precision="bfloat16"``;
- :mod:`~sb3_causaldyna.common.checks`: argument checks with SB3-like messages.
"""
