"""The package's algorithms and Optuna samplers, added to rl-zoo3's tables.

rl-zoo3 2.9.2 has no plugin mechanism for algorithms: ``train.py``, ``exp_manager.py``, ``enjoy.py``
and ``record_video.py`` all look algorithms up in the dict ``rl_zoo3.utils.ALGOS`` and Optuna samplers
in ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER`` / ``HYPERPARAMS_CONVERTER``, each imported *by
reference*. Updating those dicts in place (never rebinding the names) is therefore seen everywhere,
which is what :func:`register_algorithms` does.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import optuna
import rl_zoo3
from rl_zoo3 import hyperparams_opt

from sb3_causaldyna.hyperparams.schema import ALGORITHMS, get_algorithm_class

#: rl-zoo3 name -> algorithm class, for the algorithms this package adds: the model-based ones of
#: :data:`~sb3_causaldyna.hyperparams.schema.ALGORITHMS` (``sac`` is rl-zoo3's own).
ZOO_ALGOS: dict[str, type] = {name: get_algorithm_class(name) for name, algorithm in ALGORITHMS.items() if algorithm.model_based}

#: Ranges searched by ``--optimize``. The ratio spans MBPO (0) to "every rollout counterfactual" (1);
#: K from one-step rollouts to twice the paper's 10 (longer rollouts compound model error).
COUNTERFACTUAL_RATIO_RANGE = (0.0, 1.0)
ROLLOUT_LENGTH_RANGE = (1, 20)


def sample_rollout_length(trial: optuna.Trial) -> int:
    """``rollout_length`` (K of the paper), an integer in :data:`ROLLOUT_LENGTH_RANGE`."""
    return trial.suggest_int("rollout_length", *ROLLOUT_LENGTH_RANGE)


def sample_causaldyna_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler of CausalDyna: the counterfactual ratio and K only.

    Everything else comes from the hyperparameter file, so a study measures what these two change
    (rl-zoo3 applies the returned dict on top of the YAML entry).

    :param trial: the Optuna trial.
    :param n_actions: size of the action space (unused; part of rl-zoo3's sampler signature).
    :param n_envs: number of training envs (unused).
    :param additional_args: rl-zoo3's extra arguments (unused).
    :return: constructor kwargs ``counterfactual_ratio`` and ``rollout_length``.
    """
    return {
        "counterfactual_ratio": trial.suggest_float("counterfactual_ratio", *COUNTERFACTUAL_RATIO_RANGE),
        "rollout_length": sample_rollout_length(trial),
    }


def sample_mbpo_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler of MBPO: K only (MBPO has no counterfactual ratio), over the same range as CausalDyna.

    :param trial: the Optuna trial.
    :param n_actions: size of the action space (unused).
    :param n_envs: number of training envs (unused).
    :param additional_args: rl-zoo3's extra arguments (unused).
    :return: constructor kwarg ``rollout_length``.
    """
    return {"rollout_length": sample_rollout_length(trial)}


def convert_params(params: dict[str, Any]) -> dict[str, Any]:
    """``--trial-id`` converter: the sampled parameters already are constructor kwargs."""
    return dict(params)


SAMPLERS: dict[str, Callable[..., dict[str, Any]]] = {"causaldyna": sample_causaldyna_params, "mbpo": sample_mbpo_params}
CONVERTERS: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {"causaldyna": convert_params, "mbpo": convert_params}


def register_algorithms() -> None:
    """Make ``--algo causaldyna`` and ``--algo mbpo`` known to rl-zoo3 (train, enjoy, record_video, Optuna).

    Idempotent. Must run before rl-zoo3 builds its argument parsers (``choices=list(ALGOS)``).
    """
    rl_zoo3.ALGOS.update(ZOO_ALGOS)
    hyperparams_opt.HYPERPARAMS_SAMPLER.update(SAMPLERS)
    hyperparams_opt.HYPERPARAMS_CONVERTER.update(CONVERTERS)
