"""Hyperparameters of the experiments, read from the package's rl-zoo3 YAML files.

``sb3_causaldyna/hyperparams/<algo>.yml`` maps an env id to an rl-zoo3 entry. Keys are handled as
rl-zoo3 does where it makes sense for these experiments:

- ``n_timesteps`` -- the default budget; ``policy`` -- the policy name (default ``"MlpPolicy"``);
- ``n_envs`` -- number of training envs (a ``DummyVecEnv``); ``env_kwargs`` -- kwargs of ``gym.make``;
- ``policy_kwargs`` / ``replay_buffer_kwargs`` -- strings are ``eval``'d (with ``nn`` = ``torch.nn``), as rl-zoo3 does;
- ``train_freq`` -- a list becomes a tuple; a ``"lin_<x>"`` string becomes a linear schedule from ``x``;
- ``normalize: false`` is accepted, anything else under ``normalize`` is rejected: the counterfactual
  interventions and the FSR evaluation need observations in the env's own units;
- ``frame_stack``, ``env_wrapper``, ``vec_env_wrapper``, ``callback``, ``monitor_kwargs``,
  ``normalize_kwargs``, ``noise_type``, ``noise_std`` are rejected with an error;
- every other key is a constructor kwarg of the algorithm and must be one of its parameters
  (a typo fails at load time, not after hours of training).

The algorithm classes come from a name table imported lazily (:data:`ALGORITHMS`), so the YAML of
an algorithm can be read without importing it.
"""

from __future__ import annotations

import ast
import contextlib
import copy
import difflib
import importlib
import inspect
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

#: algorithm name -> (module, class), imported on first use.
ALGORITHMS: dict[str, tuple[str, str]] = {
    "causaldyna": ("sb3_causaldyna", "CausalDyna"),
    "mbpo": ("sb3_causaldyna", "MBPO"),
    "sac": ("stable_baselines3", "SAC"),
}

#: rl-zoo3 keys that are not constructor kwargs and that this module handles.
ZOO_KEYS = frozenset({"n_timesteps", "policy", "n_envs", "env_kwargs", "normalize"})

#: rl-zoo3 keys these experiments cannot honour, with the reason.
REJECTED_KEYS: dict[str, str] = {
    "frame_stack": "frame stacking changes the observation layout the property interventions rely on",
    "env_wrapper": "wrappers would be applied to training but not to the FSR evaluation envs",
    "vec_env_wrapper": "wrappers would be applied to training but not to the FSR evaluation envs",
    "callback": "the runner installs its own evaluation and checkpoint callbacks",
    "monitor_kwargs": "the runner owns the Monitor wrapper",
    "normalize_kwargs": "observation normalisation is not supported (see `normalize`)",
    "noise_type": "action noise is for off-policy deterministic policies (TD3/DDPG), not SAC-based ones",
    "noise_std": "action noise is for off-policy deterministic policies (TD3/DDPG), not SAC-based ones",
}

#: Parameters a class inherits but refuses. MBPO is CausalDyna with no counterfactual rollouts: it
#: accepts CausalDyna's kwargs through ``**kwargs`` but rejects the counterfactual ones.
NOT_APPLICABLE: dict[str, frozenset[str]] = {"mbpo": frozenset({"counterfactual_ratio", "counterfactual_space"})}

#: Kwargs the runner sets itself for every cell.
RUNNER_KWARGS = frozenset({"env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model"})

HYPERPARAMS_DIR = Path(__file__).resolve().parent.parent / "hyperparams"


def get_algorithm_class(name: str) -> type:
    """The algorithm class for a name of :data:`ALGORITHMS`, imported now.

    :raises ValueError: for an unknown name.
    :raises ImportError: if the class cannot be imported (e.g. not written yet).
    """
    if name not in ALGORITHMS:
        raise ValueError(f"algorithm {name!r} is unknown; allowed are {sorted(ALGORITHMS)}")
    module, cls_name = ALGORITHMS[name]
    try:
        return getattr(importlib.import_module(module), cls_name)
    except (ImportError, AttributeError) as exc:
        raise ImportError(f"algorithm {name!r} needs `from {module} import {cls_name}`, which fails: {exc}") from exc


def hyperparams_file(algo: str, directory: str | Path | None = None) -> Path:
    """Path of the YAML file of ``algo`` (in ``directory``, default: the package's ``hyperparams/``)."""
    return Path(directory or HYPERPARAMS_DIR) / f"{algo}.yml"


def read_entry(algo: str, env_id: str, directory: str | Path | None = None) -> dict[str, Any]:
    """The raw YAML entry of ``env_id`` for ``algo``.

    :raises FileNotFoundError: if the file is missing. :raises KeyError: if it has no such entry.
    """
    path = hyperparams_file(algo, directory)
    if not path.is_file():
        raise FileNotFoundError(f"no hyperparameter file for {algo!r}: {path}")
    with open(path) as f:
        entries = yaml.safe_load(f) or {}
    if env_id not in entries:
        raise KeyError(f"{path} has no entry for {env_id!r}; it has {sorted(entries)}")
    return copy.deepcopy(dict(entries[env_id]))


#: ``key=value`` or ``key:value`` (rl-zoo3's ``-params`` form): the key is a Python name, so the first
#: ``=`` or ``:`` after it separates (``policy_kwargs:dict(net_arch=[8])`` and ``policy_kwargs=dict(...)`` both work).
_OVERRIDE = re.compile(r"\s*(?P<key>[A-Za-z_][A-Za-z0-9_]*)\s*[=:](?P<value>.*)", re.DOTALL)

#: Names users reach for that are something else here.
KEY_HINTS: dict[str, str] = {
    "alpha": "the paper's alpha (the share of counterfactual rollouts) is `counterfactual_ratio` here; "
    "SAC's entropy coefficient is `ent_coef`",
}


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Parse ``key=value`` (or rl-zoo3's ``key:value``) strings of the command line.

    Values are Python literals (``0.5``, ``[64, 64]``, ``True``, ``"x"``); anything else stays a
    string (so ``policy_kwargs=dict(net_arch=[32])`` is ``eval``'d later like the YAML's).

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


def unknown_key_hint(key: str, allowed: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` (or a fixed hint such as ``alpha``'s) for an unknown key; ``""`` without one."""
    if key in KEY_HINTS:
        return f"; {KEY_HINTS[key]}"
    close = difflib.get_close_matches(key, sorted(allowed), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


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


def applicable_keys(algo: str) -> frozenset[str]:
    """Keys an entry may hold for ``algo``: rl-zoo3 keys plus its class's constructor parameters."""
    return (constructor_parameters(get_algorithm_class(algo)) - RUNNER_KWARGS - NOT_APPLICABLE.get(algo, frozenset())) | ZOO_KEYS


def split_overrides(overrides: Mapping[str, Any], algos: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Which overrides apply to which algorithm (a key applies where it is a parameter).

    A key of another known algorithm is accepted and applied to none, so that a command can be
    rerun on a subset of its methods unchanged.

    :raises ValueError: if a key is a parameter of no known algorithm (most likely a typo).
    :return: algo -> the overrides applied to it.
    """
    keys = {algo: applicable_keys(algo) for algo in algos}
    known = set().union(*keys.values())
    for other in set(ALGORITHMS) - set(algos):
        with contextlib.suppress(ImportError):  # an algorithm not importable yet cannot vouch for a key
            known |= applicable_keys(other)
    for key in overrides:
        if key in REJECTED_KEYS:
            raise ValueError(f"--hyperparams {key}=...: not supported: {REJECTED_KEYS[key]}")
        if key not in known:
            raise ValueError(
                f"--hyperparams {key}=...: not a parameter of any of {sorted(ALGORITHMS)}{unknown_key_hint(key, known)}"
            )
    return {algo: {k: v for k, v in overrides.items() if k in keys[algo]} for algo in algos}


@dataclass
class AlgoConfig:
    """Everything needed to build one algorithm for one env, resolved from YAML and overrides.

    :param algo: name in :data:`ALGORITHMS`.
    :param env_id: the env id (the YAML entry's key).
    :param entry: the YAML entry after overrides (JSON-friendly: what the records store).
    :param overrides: the overrides that were applied.
    """

    algo: str
    env_id: str
    entry: dict[str, Any]
    overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def n_timesteps(self) -> int | None:
        return None if self.entry.get("n_timesteps") is None else int(float(self.entry["n_timesteps"]))

    @property
    def policy(self) -> str:
        return str(self.entry.get("policy", "MlpPolicy"))

    @property
    def n_envs(self) -> int:
        return int(self.entry.get("n_envs", 1))

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return dict(self.entry.get("env_kwargs") or {})

    @property
    def algorithm_class(self) -> type:
        return get_algorithm_class(self.algo)

    def model_kwargs(self) -> dict[str, Any]:
        """Constructor kwargs, converted as rl-zoo3 does (eval of kwargs strings, schedules, tuples)."""
        import torch.nn as nn  # the name rl-zoo3's eval of policy_kwargs sees

        kwargs = {k: copy.deepcopy(v) for k, v in self.entry.items() if k not in ZOO_KEYS}
        for key in ("policy_kwargs", "replay_buffer_kwargs"):
            if isinstance(kwargs.get(key), str):
                kwargs[key] = eval(kwargs[key], {"nn": nn, "dict": dict})
        if isinstance(kwargs.get("train_freq"), list):
            kwargs["train_freq"] = tuple(kwargs["train_freq"])
        for key, value in kwargs.items():
            if isinstance(value, str) and value.startswith("lin_"):
                from rl_zoo3.utils import linear_schedule

                kwargs[key] = linear_schedule(float(value[len("lin_") :]))
        return kwargs


def load_config(
    algo: str,
    env_id: str,
    overrides: Mapping[str, Any] | None = None,
    directory: str | Path | None = None,
) -> AlgoConfig:
    """Read and validate the entry of ``env_id`` for ``algo``, with ``overrides`` applied on top.

    :param algo: name in :data:`ALGORITHMS` (the class is imported to check the keys).
    :param env_id: the YAML entry key.
    :param overrides: key -> value, applied as given (filter them first with :func:`split_overrides`).
    :param directory: folder of the YAML files (default: the package's).
    :raises ValueError: for rejected or unknown keys.
    """
    entry = read_entry(algo, env_id, directory)
    entry.update(copy.deepcopy(dict(overrides or {})))
    allowed = applicable_keys(algo)
    where = f"{hyperparams_file(algo, directory)} [{env_id}]"
    for key in entry:
        if key in REJECTED_KEYS:
            raise ValueError(f"{where}: key {key!r} is not supported: {REJECTED_KEYS[key]}")
        if key in RUNNER_KWARGS:
            raise ValueError(f"{where}: key {key!r} is set by the runner for every cell; remove it")
        if key not in allowed:
            raise ValueError(
                f"{where}: key {key!r} is neither an rl-zoo3 key nor a parameter of {algo}{unknown_key_hint(key, allowed)}; "
                f"allowed are {sorted(allowed)}"
            )
    if entry.get("normalize") not in (None, False):
        raise ValueError(
            f"{where}: normalize={entry['normalize']!r} is not supported: property interventions and FSR evaluation need raw observations"
        )
    if int(entry.get("n_envs", 1)) < 1:
        raise ValueError(f"{where}: n_envs={entry['n_envs']!r} must be >= 1")
    config = AlgoConfig(algo, env_id, entry, dict(overrides or {}))
    config.model_kwargs()  # fail now on a policy_kwargs string that does not evaluate
    return config
