"""The hyperparameter schema of both front-ends: ``causaldyna-train`` (rl-zoo3) and ``causaldyna-experiment``.

Both read the rl-zoo3 YAML files beside this module (``sb3_causaldyna/hyperparams/<algo>.yml``: env id -> entry)
and follow the rules kept here, once:

- :data:`ALGORITHMS`: the algorithm names and their classes (imported on first use, so that a file
  can be read without importing its algorithm);
- :data:`ENTRY_KEYS`: the keys of an entry that rl-zoo3 consumes itself, each with who refuses it
  and why (the model-based algorithms, or the experiment runner, which builds its envs and callbacks
  itself); every other key must be a constructor parameter of the algorithm, so that a typo fails
  before anything is built (:func:`check_entry`);
- :func:`preprocess_entry`: an entry's constructor kwargs, converted by rl-zoo3's own preprocessing
  (``lin_<x>`` schedules, ``policy_kwargs`` strings, ``train_freq`` lists, a custom policy's
  dotted name), which is what ``causaldyna-train`` applies;
- :data:`EVAL_SEED` and :data:`GROUP_LABELS`: the seed and the names of the fractional-success
  evaluations (the runner's learning curves and sweeps, the zoo's final evaluation), so that the
  numbers of both front-ends are measured on the same episodes and read the same.
"""

from __future__ import annotations

import argparse
import ast
import copy
import difflib
import importlib
import inspect
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from sb3_causaldyna.common.checks import check_budget

# ------------------------------------------------------------------------------------ algorithms


@dataclass(frozen=True)
class Algorithm:
    """Where an algorithm's class lives, and whether it is model-based.

    :param module: the module to import the class from.
    :param class_name: the class's name in it.
    :param model_based: whether it fits a dynamics model (CausalDyna, MBPO): such algorithms refuse
        observation transforms (:attr:`EntryKey.model_based`).
    """

    module: str
    class_name: str
    model_based: bool


#: Algorithm name (``--algo`` of both front-ends) -> where its class lives.
ALGORITHMS: dict[str, Algorithm] = {
    "causaldyna": Algorithm("sb3_causaldyna", "CausalDyna", model_based=True),
    "mbpo": Algorithm("sb3_causaldyna", "MBPO", model_based=True),
    "sac": Algorithm("stable_baselines3", "SAC", model_based=False),
}


def get_algorithm_class(name: str) -> type:
    """The algorithm class for a name of :data:`ALGORITHMS`, imported now.

    :param name: the algorithm name.
    :raises ValueError: for an unknown name.
    :raises ImportError: if the class cannot be imported.
    """
    if name not in ALGORITHMS:
        raise ValueError(f"algorithm {name!r} is unknown; allowed are {sorted(ALGORITHMS)}")
    algorithm = ALGORITHMS[name]
    try:
        return getattr(importlib.import_module(algorithm.module), algorithm.class_name)
    except (ImportError, AttributeError) as exc:
        raise ImportError(
            f"algorithm {name!r} needs `from {algorithm.module} import {algorithm.class_name}`, which fails: {exc}"
        ) from exc


def is_model_based(name: str) -> bool:
    """Whether ``name`` is a model-based algorithm of :data:`ALGORITHMS` (``False`` for any other name)."""
    return name in ALGORITHMS and ALGORITHMS[name].model_based


# ------------------------------------------------------------------------------------ the files

#: The package's hyperparameter files, ``<algo>.yml``.
HYPERPARAMS_DIR = Path(__file__).resolve().parent


def hyperparams_file(algo: str, directory: str | Path | None = None) -> Path:
    """Path of the YAML file of ``algo`` (in ``directory``, default: the package's ``hyperparams/``)."""
    return Path(directory or HYPERPARAMS_DIR) / f"{algo}.yml"


def read_entry(algo: str, env_id: str, directory: str | Path | None = None) -> dict[str, Any]:
    """The raw YAML entry of ``env_id`` for ``algo`` (a copy).

    :raises FileNotFoundError: if the file is missing.
    :raises KeyError: if it has no such entry.
    """
    path = hyperparams_file(algo, directory)
    if not path.is_file():
        raise FileNotFoundError(f"no hyperparameter file for {algo!r}: {path}")
    with open(path) as f:
        entries = yaml.safe_load(f) or {}
    if env_id not in entries:
        raise KeyError(f"{path} has no entry for {env_id!r}; it has {sorted(entries)}")
    return copy.deepcopy(dict(entries[env_id]))


# ------------------------------------------------------------------------------------ the keys

#: The front-ends, by their program names.
ZOO = "causaldyna-train"
RUNNER = "causaldyna-experiment"
FRONT_ENDS = (ZOO, RUNNER)

_OWN_UNITS = (
    "the dynamics model, the env reward of model transitions and the counterfactual property values work in the env's "
    "own observation units"
)
_RAW_EVALUATION = (
    "its training and fractional-success evaluation envs show the env's own observations (no observation transform), "
    "which a policy trained on transformed ones cannot act on"
)
_NO_WRAPPER = "it builds its training and evaluation envs without wrappers (causaldyna-train applies them to both)"


@dataclass(frozen=True)
class EntryKey:
    """A key of an rl-zoo3 entry that rl-zoo3 consumes itself (it is not a constructor parameter).

    A value of ``None`` or ``False`` is the same as no key, and always accepted.

    :param meaning: what rl-zoo3 does with it.
    :param model_based: why the model-based algorithms refuse another value (``None``: they accept it).
    :param runner: why ``causaldyna-experiment`` refuses another value, for every algorithm (``None``: it honours it).
    """

    meaning: str
    model_based: str | None = None
    runner: str | None = None


#: rl-zoo3's entry keys (rl-zoo3 2.x ``ExperimentManager._preprocess_hyperparams``) and who refuses them.
ENTRY_KEYS: dict[str, EntryKey] = {
    "n_timesteps": EntryKey("the default budget in env steps (-n / --timesteps override it)"),
    "n_envs": EntryKey("the number of training envs"),
    "env_kwargs": EntryKey("keyword arguments of gym.make, for training and evaluation"),
    "normalize": EntryKey("VecNormalize of observations and rewards", model_based=_OWN_UNITS, runner=_RAW_EVALUATION),
    "frame_stack": EntryKey(
        "VecFrameStack",
        model_based="it changes the observation layout that the property interventions and the model rely on",
        runner=_RAW_EVALUATION,
    ),
    "env_wrapper": EntryKey("gymnasium wrappers around each env", runner=_NO_WRAPPER),
    "vec_env_wrapper": EntryKey("a VecEnv wrapper around the training envs", runner=_NO_WRAPPER),
    "callback": EntryKey("extra callbacks of learn()", runner="it installs its own evaluation and checkpoint callbacks"),
    "monitor_kwargs": EntryKey("keyword arguments of the Monitor wrapper", runner="it owns the Monitor wrapper"),
    "noise_type": EntryKey("action noise", runner="it builds no action noise (SAC explores through its stochastic policy)"),
    "noise_std": EntryKey("action noise", runner="it builds no action noise (SAC explores through its stochastic policy)"),
}

#: Constructor parameters every front-end sets itself, from its command line: not allowed in an entry.
FRONT_END_KWARGS = frozenset({"env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model"})

#: Names users reach for that are something else here.
KEY_HINTS: dict[str, str] = {
    "alpha": "the paper's alpha (the share of counterfactual rollouts) is `counterfactual_ratio` here; "
    "SAC's entropy coefficient is `ent_coef`",
}


def _flat_model_argument_hint(key: str) -> str | None:
    """The pointer to ``model_kwargs`` for a former flat world-model argument (``model_epoch_size``, ...)."""
    from sb3_causaldyna.common.dynamics.settings import FLAT_MODEL_ARGUMENTS

    if key not in FLAT_MODEL_ARGUMENTS:
        return None
    return f"the world model's settings go in model_kwargs, e.g. model_kwargs: {{{FLAT_MODEL_ARGUMENTS[key]}: ...}}"


def constructor_parameters(cls: type) -> frozenset[str]:
    """Names of the keyword parameters of ``cls.__init__``, following ``**kwargs`` up the MRO."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(vars(klass)["__init__"]).parameters.values()
        names.update(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name != "self")
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            break
    return frozenset(names)


def allowed_keys(algo: str, algorithm_class: type | None = None) -> frozenset[str]:
    """The keys an entry of ``algo`` may hold: rl-zoo3's entry keys and the class's constructor parameters.

    :param algo: the algorithm name.
    :param algorithm_class: its class (default: :func:`get_algorithm_class`; the zoo passes rl-zoo3's,
        which knows more algorithms).
    """
    cls = algorithm_class or get_algorithm_class(algo)
    return (constructor_parameters(cls) - FRONT_END_KWARGS) | frozenset(ENTRY_KEYS)


def refusal(algo: str, key: str, value: Any, front_end: str) -> str | None:
    """Why ``front_end`` refuses ``key: value`` of an rl-zoo3 key for ``algo``; ``None`` if it honours it.

    :param algo: the algorithm name.
    :param key: the entry key.
    :param value: its value (``None`` and ``False`` are always accepted).
    :param front_end: :data:`ZOO` or :data:`RUNNER`.
    :raises ValueError: for an unknown front-end.
    """
    if front_end not in FRONT_ENDS:
        raise ValueError(f"front_end={front_end!r}: allowed are {list(FRONT_ENDS)}")
    rule = ENTRY_KEYS.get(key)
    if rule is None or value is None or value is False:
        return None
    if is_model_based(algo) and rule.model_based:
        return f"{algo} does not support it: {rule.model_based}"
    if front_end == RUNNER and rule.runner:
        return f"{RUNNER} does not support it: {rule.runner}"
    return None


def unknown_key_hint(key: str, allowed: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` (or a fixed hint such as ``alpha``'s) for an unknown key; ``""`` without one."""
    if key in KEY_HINTS:
        return f"; {KEY_HINTS[key]}"
    flat = _flat_model_argument_hint(key)
    if flat:
        return f"; {flat}"
    close = difflib.get_close_matches(key, sorted(allowed), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def _algorithms_with_parameter(key: str, exclude: str) -> list[str]:
    """The algorithms of :data:`ALGORITHMS` other than ``exclude`` whose constructor takes ``key``
    (e.g. ``counterfactual_ratio``, CausalDyna's and not its base MBPO's)."""
    return [name for name in ALGORITHMS if name != exclude and key in constructor_parameters(get_algorithm_class(name))]


def check_entry(algo: str, entry: Mapping[str, Any], where: str, front_end: str, algorithm_class: type | None = None) -> None:
    """Check the keys of an entry (after the command line's overrides were merged in) for one front-end.

    :param algo: the algorithm name.
    :param entry: the entry.
    :param where: where the entry comes from (file and env id), for the message.
    :param front_end: :data:`ZOO` or :data:`RUNNER`.
    :param algorithm_class: the algorithm's class (default: :func:`get_algorithm_class`).
    :raises ValueError: naming the key for a key the front-end sets itself, a key that does not apply to
        ``algo``, a key that is neither an rl-zoo3 key nor a constructor parameter (with the closest
        allowed one), or a setting the algorithm or the front-end cannot honour (with the reason).
    """
    cls = algorithm_class or get_algorithm_class(algo)
    allowed = allowed_keys(algo, cls)
    for key, value in entry.items():
        if key in FRONT_END_KWARGS:
            raise ValueError(f"{where}: key {key!r} is set by {front_end} itself (from its command line); remove it")
        if key not in allowed:
            owners = _algorithms_with_parameter(key, exclude=algo)
            if owners:
                raise ValueError(f"{where}: key {key!r} does not apply to {algo}: it is a parameter of {', '.join(owners)}")
            hint = unknown_key_hint(key, allowed) or f"; allowed are {sorted(allowed)}"
            raise ValueError(f"{where}: unknown key {key!r}: neither an rl-zoo3 key nor a parameter of {cls.__name__}{hint}")
        reason = refusal(algo, key, value, front_end)
        if reason:
            raise ValueError(f"{where}: {key}={value!r} is not supported: {reason}")
    if entry.get("n_timesteps") is not None:  # the budget rule of every front-end (SB3's learn() and rl-zoo3 accept <= 0)
        check_budget(f"{where}: n_timesteps", entry["n_timesteps"])


# ------------------------------------------------------------------------------------ values

#: ``key=value`` or ``key:value`` (rl-zoo3's ``-params`` form): the key is a Python name, so the first
#: ``=`` or ``:`` after it separates (``policy_kwargs:dict(net_arch=[8])`` and ``policy_kwargs=dict(...)`` both work).
_OVERRIDE = re.compile(r"\s*(?P<key>[A-Za-z_][A-Za-z0-9_]*)\s*[=:](?P<value>.*)", re.DOTALL)


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Parse ``key=value`` (or rl-zoo3's ``key:value``) strings of the command line.

    Values are Python literals (``0.5``, ``[64, 64]``, ``True``, ``"x"``); anything else stays a
    string (so ``policy_kwargs=dict(net_arch=[32])`` is evaluated later, as the YAML's strings are).

    :raises ValueError: for an item without a key and a separator, or a key given twice.
    """
    out: dict[str, Any] = {}
    for item in items:
        match = _OVERRIDE.fullmatch(item)
        if match is None:
            raise ValueError(f"--hyperparams {item!r}: expected key=value or key:value (e.g. learning_starts=1000)")
        key, value = match["key"], match["value"].strip()
        if key in out:
            raise ValueError(f"--hyperparams: {key!r} is given twice")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def preprocess_entry(algo: str, env_id: str, entry: Mapping[str, Any]) -> dict[str, Any]:
    """The constructor kwargs of an entry, converted by rl-zoo3 as ``causaldyna-train`` converts them.

    rl-zoo3's ``ExperimentManager._preprocess_hyperparams`` turns ``"lin_<x>"`` (and numbers) of
    ``learning_rate`` into schedules, evaluates ``policy_kwargs`` / ``replay_buffer_class`` /
    ``replay_buffer_kwargs`` strings (``nn`` is ``torch.nn``), makes a ``train_freq`` list a tuple and a
    dotted ``policy`` name a class, and removes the keys of :data:`ENTRY_KEYS`. It runs here on a manager
    made for the call, which reads and writes nothing: rl-zoo3 has no other entry point for it, and a copy
    of its rules would drift from the zoo's.

    :param algo: the algorithm name (rl-zoo3's manager records it; the conversion does not depend on it).
    :param env_id: a registered env id (rl-zoo3's manager looks it up).
    :param entry: the entry (not modified); the budget ``n_timesteps`` is the front-end's and ignored.
    :return: the kwargs, ``policy`` included when the entry has it.
    """
    from rl_zoo3.exp_manager import ExperimentManager

    manager = ExperimentManager(argparse.Namespace(), algo, env_id, log_folder=os.devnull, verbose=0)
    # rl-zoo3 reads the budget from the entry when no -n is given (and removes it): give it one it can read
    hyperparams = {**copy.deepcopy(dict(entry)), "n_timesteps": 0}
    kwargs, *_ = manager._preprocess_hyperparams(hyperparams)
    return evaluate_model_kwargs(kwargs)


def evaluate_model_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` with a ``model_kwargs`` string evaluated (``nn`` is ``torch.nn``, as rl-zoo3 evaluates
    ``policy_kwargs``) and its keys and values checked
    (:func:`~sb3_causaldyna.common.dynamics.settings.resolve_model_kwargs`); modified in place and returned."""
    if kwargs.get("model_kwargs") is not None:
        from sb3_causaldyna.common.dynamics.settings import resolve_model_kwargs

        kwargs["model_kwargs"] = _evaluated(kwargs["model_kwargs"])
        resolve_model_kwargs(kwargs["model_kwargs"])
    return kwargs


def _evaluated(value: Any) -> Any:
    if not isinstance(value, str):
        return value
    from torch import nn

    return eval(value, {"nn": nn, "dict": dict})  # as rl-zoo3 evaluates policy_kwargs strings


def merge_overrides(entry: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``entry`` with ``overrides`` applied: each replaces the entry's value, except ``model_kwargs``,
    which updates the entry's ``model_kwargs`` key by key when both are dicts (``dict(...)`` strings are
    evaluated first), so that ``-params model_kwargs:"dict(epoch_size=None)"`` keeps the entry's other
    world-model settings. Shallow: the values are not copied."""
    merged = {**entry, **overrides}
    if "model_kwargs" in overrides and entry.get("model_kwargs") is not None:
        base, given = _evaluated(entry["model_kwargs"]), _evaluated(overrides["model_kwargs"])
        if isinstance(base, Mapping) and isinstance(given, Mapping):
            merged["model_kwargs"] = {**base, **given}
    return merged


# ------------------------------------------------------------------------------------ evaluation

#: Seed of every fractional-success evaluation of both front-ends (the runner's learning curves and final
#: sweeps, the zoo's final evaluation): the same for every method and training seed, so that all models
#: meet the same start states, goals and property draws, and the two front-ends' numbers are comparable.
EVAL_SEED = 10_000

#: Names of the evaluation groups of :func:`~sb3_causaldyna.evaluation.learning_curve_plan` (the
#: learning curves' ``fsr_<group>`` columns), as both front-ends print them.
GROUP_LABELS: dict[str, str] = {
    "train": "training distribution",
    "test": "test distribution",
    "head": "head value",
    "tail": "tail values",
    "all": "all values, equally weighted",
}


# ------------------------------------------------------------------------------------ smoke tests

#: Tiny model-based settings (CausalDyna, MBPO) for checks that must run in seconds on one CPU core: the
#: test suite's and ``benchmarks/gpu_check.py --tiny``'s. Small networks and batches, one SAC update per
#: env step, learning from step 300, a refit every 100 steps (the first to convergence, capped at 20
#: epochs). Not for learning anything but the tests' toy tasks.
TINY_MODEL_BASED: dict[str, Any] = dict(
    learning_starts=300,
    gradient_steps=1,
    batch_size=64,
    model_kwargs=dict(ensemble_size=3, n_elites=2, net_arch=(32, 32), max_epochs=3, epoch_size=512, first_fit_max_epochs=20),
    model_train_freq=100,
    rollout_length=4,
    n_rollouts=200,
    policy_kwargs=dict(net_arch=[32, 32]),
)
