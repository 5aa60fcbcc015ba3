"""The world model's settings, ``model_kwargs`` of MBPO and CausalDyna: defaults, checks, names.

As SB3 groups the policy's network settings in ``policy_kwargs``, the ensemble's (its size, networks,
fit, and how its predictions enter a rollout) are one ``model_kwargs`` mapping. The algorithm keeps
each setting in the attribute of the flat constructor argument it replaced (``model_epoch_size``,
``ensemble_size``, ...), so files saved before ``model_kwargs`` load unchanged.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from torch import nn

from sb3_causaldyna.common.checks import check_bool, check_int, is_number
from sb3_causaldyna.common.model_env import REWARD_FROM
from sb3_causaldyna.common.observation_roles import check_model_options

#: ``model_kwargs`` keys and their defaults: the paper's model, MBPO's ensemble sizes and the fit that
#: ``results/benchmarks/model_refit_rules.md`` measured (see the MBPO docstring for each).
MODEL_KWARGS_DEFAULTS: dict[str, Any] = {
    "ensemble_size": 7,
    "n_elites": None,
    "net_arch": [200, 200, 200],
    "activation_fn": nn.SiLU,
    "learning_rate": 3e-4,
    "weight_decay": 1e-5,
    "batch_size": 256,
    "holdout_ratio": 0.2,
    "holdout_eval_size": 5000,
    "max_epochs": 6,
    "epoch_size": 4000,
    "patience": 2,
    "first_fit_max_epochs": 300,
    "first_fit_patience": 5,
    "max_seconds": None,
    "prefit_baseline": False,
    "property_features": None,
    "property_structure": "input",
    "derived_entries": None,
    "reward_from": "sample",
    "deterministic_rollouts": False,
    "reinit_freq": None,
}

#: ``model_property_structure``: properties as network inputs, or a prediction affine in their features.
PROPERTY_STRUCTURES = ("input", "linear")

#: Keys whose attribute (and former flat argument) has no ``model_`` prefix.
_UNPREFIXED = ("ensemble_size", "n_elites", "holdout_ratio")


def attribute_name(key: str) -> str:
    """The algorithm's attribute holding ``model_kwargs[key]`` (the flat argument's name before ``model_kwargs``)."""
    return key if key in _UNPREFIXED else f"model_{key}"


#: Former flat constructor argument -> its ``model_kwargs`` key.
FLAT_MODEL_ARGUMENTS: dict[str, str] = {attribute_name(key): key for key in MODEL_KWARGS_DEFAULTS}


def flat_argument_pointer(name: str, value: Any) -> str:
    """The one-line pointer for a former flat argument: where the setting goes now."""
    key = FLAT_MODEL_ARGUMENTS[name]
    return f"{name}={value!r}: the world model's settings go in model_kwargs, e.g. model_kwargs=dict({key}={value!r})"


def refuse_flat_model_arguments(kwargs: Mapping[str, Any]) -> None:
    """Refuse the first former flat world-model argument in ``kwargs`` (constructor or ``load`` keywords)
    with :func:`flat_argument_pointer`."""
    for name in FLAT_MODEL_ARGUMENTS.keys() & kwargs.keys():
        raise ValueError(flat_argument_pointer(name, kwargs[name]))


def moved_to_model_kwargs(hyperparams: Mapping[str, Any]) -> dict[str, Any]:
    """``hyperparams`` as recorded before ``model_kwargs`` (flat world-model keys, e.g. a runner cell's
    ``config.json``) in today's form: the flat keys moved into ``model_kwargs``; anything else unchanged."""
    flat = {k: v for k, v in hyperparams.items() if k in FLAT_MODEL_ARGUMENTS}
    if not flat:
        return dict(hyperparams)
    moved = {k: v for k, v in hyperparams.items() if k not in flat}
    moved["model_kwargs"] = {**{FLAT_MODEL_ARGUMENTS[k]: v for k, v in flat.items()}, **(moved.get("model_kwargs") or {})}
    return moved


def _check_choice(key: str, value: Any, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"model_kwargs[{key!r}]={value!r}: allowed are {list(allowed)}")


def _check_bool(key: str, value: Any) -> None:
    check_bool(f"model_kwargs[{key!r}]", value)


def _check_positive_number(key: str, value: Any, or_none: bool = False) -> None:
    if or_none and value is None:
        return
    if not is_number(value) or not value > 0 or value == float("inf"):
        raise ValueError(f"model_kwargs[{key!r}]={value!r} must be a finite number > 0" + (" or None" if or_none else ""))


def _check_net_arch(value: Any) -> list[int]:
    """``net_arch``: the hidden widths, a non-empty sequence of integers >= 1."""
    # No hidden layer (a linear model) is refused: the predictor folds the input normalisation into
    # the first hidden layer, and a linear model of the dynamics is not the paper's model.
    if (
        isinstance(value, (str, bytes))
        or not isinstance(value, Sequence)
        or not value
        or any(isinstance(w, bool) or not isinstance(w, (int, np.integer)) or w < 1 for w in value)
    ):
        raise ValueError(
            f"model_kwargs['net_arch']={value!r} must be a non-empty list of hidden layer widths, integers >= 1 "
            "(e.g. [200, 200, 200])"
        )
    return [int(w) for w in value]


def resolve_model_kwargs(model_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """Every ``model_kwargs`` setting, the given ones checked and the others at their defaults.

    :param model_kwargs: the user's settings (``None``: all defaults).
    :return: one entry per key of :data:`MODEL_KWARGS_DEFAULTS`, ``n_elites`` resolved to a number.
    :raises ValueError: for something not a mapping, an unknown key (with the closest key, or the
        pointer for a flat name such as ``model_epoch_size``) or a bad value, naming the key and what is allowed.
    """
    if model_kwargs is None:
        model_kwargs = {}
    if not isinstance(model_kwargs, Mapping):
        raise ValueError(f"model_kwargs={model_kwargs!r} must be a dict of world-model settings, e.g. dict(ensemble_size=5)")
    for key in model_kwargs:
        if key not in MODEL_KWARGS_DEFAULTS:
            if key in FLAT_MODEL_ARGUMENTS:
                hint = f"; did you mean {FLAT_MODEL_ARGUMENTS[key]!r}?"
            else:
                close = difflib.get_close_matches(str(key), sorted(MODEL_KWARGS_DEFAULTS), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else f"; allowed are {sorted(MODEL_KWARGS_DEFAULTS)}"
            raise ValueError(f"model_kwargs: unknown key {key!r}{hint}")
    s = {**MODEL_KWARGS_DEFAULTS, **model_kwargs}
    for key in ("ensemble_size", "batch_size", "max_epochs", "patience", "first_fit_max_epochs", "first_fit_patience"):
        check_int(f"model_kwargs[{key!r}]", s[key], 1)
    for key in ("epoch_size", "holdout_eval_size", "reinit_freq"):
        if s[key] is not None:
            check_int(f"model_kwargs[{key!r}]", s[key], 1)
    if s["n_elites"] is None:
        s["n_elites"] = s["ensemble_size"]
    check_int("model_kwargs['n_elites']", s["n_elites"], 1)
    if s["n_elites"] > s["ensemble_size"]:
        raise ValueError(
            f"model_kwargs['n_elites']={s['n_elites']!r} must be <= model_kwargs['ensemble_size']={s['ensemble_size']!r}"
        )
    s["net_arch"] = _check_net_arch(s["net_arch"])
    if not (isinstance(s["activation_fn"], type) and issubclass(s["activation_fn"], nn.Module)):
        raise ValueError(
            f"model_kwargs['activation_fn']={s['activation_fn']!r} must be a torch.nn.Module class, such as "
            "torch.nn.SiLU (the default) or torch.nn.ReLU: the class, not its name or an instance"
        )
    _check_positive_number("learning_rate", s["learning_rate"])
    _check_positive_number("max_seconds", s["max_seconds"], or_none=True)
    wd = s["weight_decay"]
    if not is_number(wd) or not 0 <= wd < float("inf"):
        raise ValueError(f"model_kwargs['weight_decay']={wd!r} must be a finite number >= 0")
    ratio = s["holdout_ratio"]
    if not (is_number(ratio) and 0.0 < ratio < 1.0):
        raise ValueError(f"model_kwargs['holdout_ratio']={ratio!r} must be in (0, 1)")
    for key in ("prefit_baseline", "deterministic_rollouts"):
        _check_bool(key, s[key])
    _check_choice("property_structure", s["property_structure"], PROPERTY_STRUCTURES)
    _check_choice("reward_from", s["reward_from"], REWARD_FROM)
    check_model_options(s["property_features"], s["derived_entries"])
    features = s["property_features"]
    s["property_features"] = dict(features) if isinstance(features, Mapping) else features
    # Plain numbers (a numpy scalar, an int learning rate) stored as the types the fit expects.
    for key in ("learning_rate", "weight_decay", "holdout_ratio"):
        s[key] = float(s[key])
    for key in (
        "ensemble_size",
        "n_elites",
        "batch_size",
        "max_epochs",
        "patience",
        "first_fit_max_epochs",
        "first_fit_patience",
    ):
        s[key] = int(s[key])
    for key in ("epoch_size", "holdout_eval_size", "reinit_freq"):
        s[key] = None if s[key] is None else int(s[key])
    return s


__all__ = [
    "FLAT_MODEL_ARGUMENTS",
    "MODEL_KWARGS_DEFAULTS",
    "PROPERTY_STRUCTURES",
    "attribute_name",
    "flat_argument_pointer",
    "moved_to_model_kwargs",
    "refuse_flat_model_arguments",
    "resolve_model_kwargs",
]
