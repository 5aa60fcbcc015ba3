"""Each registered task's settings in the Python API, as the front-ends read them.

``CausalDyna("PuckMass-v0")`` and ``CausalDyna("MlpPolicy", "PuckMass-v0")`` take the package's settings
for that env id (its entry in ``sb3_causaldyna/hyperparams/<algo>.yml``, the one ``causaldyna-train`` and
``causaldyna-experiment`` use, converted by the same rules) for every argument the call does not pass: an
argument passed wins as a whole, ``model_kwargs`` too (as SB3's ``policy_kwargs``: the world-model settings
passed are the model's, with the constructor's defaults for the keys left out; merging them key by key with the
entry's could combine, e.g., a smaller ``ensemble_size`` with the entry's ``n_elites``). The entry's rl-zoo3 keys are not constructor
settings and do not apply (``n_timesteps``: the budget is ``learn()``'s argument). An env passed as an object,
a model built by ``load()``, an id with no entry and a class the front-ends do not name (SB3's ``SAC``, a
user's own subclass of no registered class) get the constructor's defaults.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import gymnasium as gym
from stable_baselines3.common.utils import ConstantSchedule

from sb3_causaldyna.hyperparams.schema import ALGORITHMS, preprocess_entry, read_entry

Init = TypeVar("Init", bound=Callable[..., None])

#: Set on the instance while the outermost decorated ``__init__`` runs: the inner ones pass their arguments on.
_APPLYING = "_applying_task_settings"


def algorithm_name(cls: type) -> str | None:
    """The front-ends' name of ``cls``, or of its nearest base class they name (``None``: none)."""
    for base in cls.__mro__:
        for name, algorithm in ALGORITHMS.items():
            if base.__name__ == algorithm.class_name and base.__module__.startswith(algorithm.module + "."):
                return name
    return None


def named_task(policy: Any, env: Any, policy_aliases: Mapping[str, Any]) -> str | None:
    """The registered env id a call names, as ``cls(env_id)`` or ``cls(policy, env_id)`` (else ``None``)."""
    if env is None and isinstance(policy, str) and policy not in policy_aliases:
        env = policy
    return env if isinstance(env, str) and env in gym.registry else None


def task_settings(algo: str, env_id: str) -> dict[str, Any]:
    """The constructor settings of the package's entry of ``env_id`` for ``algo`` (``{}`` when it has none)."""
    try:
        entry = read_entry(algo, env_id)
    except (FileNotFoundError, KeyError):
        return {}
    settings = preprocess_entry(algo, env_id, entry)
    # rl-zoo3 makes a constant learning rate a ConstantSchedule; the API keeps the number the entry gives
    return {key: value.val if isinstance(value, ConstantSchedule) else value for key, value in settings.items()}


def with_task_settings(init: Init) -> Init:
    """Decorate an algorithm's ``__init__``: a call naming a registered task gets the task's settings
    (:func:`task_settings`) for the arguments it does not pass. Only the outermost decorated ``__init__`` of a
    construction applies them (a subclass's ``super().__init__(...)`` passes every argument on)."""
    signature = inspect.signature(init)
    var_keyword = next((p.name for p in signature.parameters.values() if p.kind is p.VAR_KEYWORD), None)

    @functools.wraps(init)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> None:
        if getattr(self, _APPLYING, False):  # an inner __init__ of the construction: passed on as given
            return init(self, *args, **kwargs)
        algo = algorithm_name(type(self))
        if algo is None:
            return init(self, *args, **kwargs)
        given = signature.bind(self, *args, **kwargs).arguments
        given.pop(next(iter(signature.parameters)))  # self
        given.update(given.pop(var_keyword, {}) if var_keyword else {})
        env_id = named_task(given.get("policy"), given.get("env"), type(self).policy_aliases)
        settings = task_settings(algo, env_id) if env_id else {}
        if not settings:
            return init(self, *args, **kwargs)
        if given.get("env") is None:  # cls(env_id): the id is the env, the policy the entry's
            given.pop("policy")
            given["env"] = env_id
        setattr(self, _APPLYING, True)
        try:
            return init(self, **{**settings, **given})
        finally:
            delattr(self, _APPLYING)

    return wrapper  # type: ignore[return-value]


__all__ = ["algorithm_name", "named_task", "task_settings", "with_task_settings"]
