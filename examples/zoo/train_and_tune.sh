#!/usr/bin/env bash
# Train CausalDyna on PuckMass-v0 from this folder's YAML file with causaldyna-train (rl-zoo3's train),
# replay the model, then tune counterfactual_ratio and rollout_length with Optuna (--optimize).
#
#   bash examples/zoo/train_and_tune.sh      # the YAML's 20k steps, 1 run + 5 trials: ~15 min on one core
#   CAUSALDYNA_EXAMPLE_TIMESTEPS=600 CAUSALDYNA_EXAMPLE_TRIALS=1 bash examples/zoo/train_and_tune.sh
#
# Logs go to $CAUSALDYNA_EXAMPLE_LOGS (default: ./logs), in rl-zoo3's layout: logs/causaldyna/PuckMass-v0_1/.
set -euo pipefail

conf="$(cd "$(dirname "$0")" && pwd)/causaldyna_puckmass.yml"
# no -n: the YAML's n_timesteps (a budget must be >= 1: causaldyna-train refuses -n <= 0, which rl-zoo3 reads as the YAML's)
budget=()
if [ -n "${CAUSALDYNA_EXAMPLE_TIMESTEPS:-}" ]; then budget=(-n "$CAUSALDYNA_EXAMPLE_TIMESTEPS"); fi
trials="${CAUSALDYNA_EXAMPLE_TRIALS:-5}"
logs="${CAUSALDYNA_EXAMPLE_LOGS:-logs}"

# 1. One training run: evaluations every 2,000 steps (rl-zoo3's EvalCallback), the final fractional
#    success on the training and the test distribution at the end (final_fractional_success.json).
causaldyna-train --algo causaldyna --env PuckMass-v0 -conf "$conf" ${budget[@]+"${budget[@]}"} --seed 0 --num-threads 1 \
  -f "$logs" --eval-freq 2000 --eval-episodes 5 --final-eval-episodes 5

# 2. Replay the model just trained (rl-zoo3's enjoy; --exp-id 0: the latest run) for 200 steps, without a window.
causaldyna-enjoy --algo causaldyna --env PuckMass-v0 -f "$logs" --exp-id 0 --no-render -n 200

# 3. Tuning: each trial trains with the YAML's settings plus a sampled counterfactual_ratio (0 to 1)
#    and rollout_length (1 to 20); its score is the mean fractional success on the env's test
#    distribution (masses from test_distributions), which is also what the median pruner compares.
#    The study lives in an Optuna journal file under $logs/causaldyna/optuna/: rerunning resumes it.
causaldyna-train --algo causaldyna --env PuckMass-v0 -conf "$conf" ${budget[@]+"${budget[@]}"} --seed 0 --num-threads 1 \
  -f "$logs" --optimize --n-trials "$trials" --n-evaluations 2 --eval-episodes 5 --sampler tpe --pruner median
