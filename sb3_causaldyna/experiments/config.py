"""Hyperparameters of the experiments: the package's rl-zoo3 YAML entries, resolved for the runner.

The rules (which keys an entry may hold, which ones the runner refuses and why, how values are
converted) are those of ``causaldyna-train`` too and live in :mod:`sb3_causaldyna.hyperparams.schema`;
this module applies them to one experiment: it reads an entry, applies the command line's
overrides to the methods that have the key, and keeps the entry as the cells record it.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_causaldyna.hyperparams.schema import (
    ALGORITHMS,
    ENTRY_KEYS,
    RUNNER,
    allowed_keys,
    check_entry,
    get_algorithm_class,
    hyperparams_file,
    merge_overrides,
    preprocess_entry,
    read_entry,
    refusal,
    unknown_key_hint,
)


def split_overrides(overrides: Mapping[str, Any], algos: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Which overrides apply to which algorithm (a key applies where it is a parameter).

    A key of another known algorithm is accepted and applied to none, so that a command can be
    rerun on a subset of its methods unchanged.

    :raises ValueError: if the runner refuses a key, or a key is a parameter of no known algorithm (most likely a typo).
    :return: algo -> the overrides applied to it.
    """
    keys = {algo: allowed_keys(algo) for algo in algos}
    known = set().union(*keys.values())
    for other in set(ALGORITHMS) - set(algos):
        with contextlib.suppress(ImportError):  # an algorithm that cannot be imported cannot vouch for a key
            known |= allowed_keys(other)
    for key, value in overrides.items():
        reasons = [r for r in (refusal(algo, key, value, RUNNER) for algo in algos) if r]
        if key in ENTRY_KEYS and reasons:
            raise ValueError(f"--hyperparams {key}={value!r}: not supported: {reasons[0]}")
        if key not in known:
            raise ValueError(
                f"--hyperparams {key}=...: not a parameter of any of {sorted(ALGORITHMS)}{unknown_key_hint(key, known)}"
            )
    return {algo: {k: v for k, v in overrides.items() if k in keys[algo]} for algo in algos}


@dataclass
class AlgoConfig:
    """Everything needed to build one algorithm for one env, resolved from YAML and overrides.

    :param algo: name in :data:`~sb3_causaldyna.hyperparams.schema.ALGORITHMS`.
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
        """Constructor kwargs, ``policy`` included (default ``"MlpPolicy"``), converted by rl-zoo3's preprocessing
        (:func:`~sb3_causaldyna.hyperparams.schema.preprocess_entry`)."""
        return {"policy": "MlpPolicy", **preprocess_entry(self.algo, self.env_id, self.entry)}


def load_config(
    algo: str,
    env_id: str,
    overrides: Mapping[str, Any] | None = None,
    directory: str | Path | None = None,
) -> AlgoConfig:
    """Read and validate the entry of ``env_id`` for ``algo``, with ``overrides`` applied on top.

    :param algo: name in :data:`~sb3_causaldyna.hyperparams.schema.ALGORITHMS` (the class is imported to check the keys).
    :param env_id: the YAML entry key.
    :param overrides: key -> value, applied as given (filter them first with :func:`split_overrides`).
    :param directory: folder of the YAML files (default: the package's).
    :raises ValueError: for refused or unknown keys, or a bad ``n_envs``.
    """
    entry = merge_overrides(read_entry(algo, env_id, directory), copy.deepcopy(dict(overrides or {})))
    where = f"{hyperparams_file(algo, directory)} [{env_id}]"
    check_entry(algo, entry, where, RUNNER)
    if int(entry.get("n_envs", 1)) < 1:
        raise ValueError(f"{where}: n_envs={entry['n_envs']!r} must be >= 1")
    config = AlgoConfig(algo, env_id, entry, dict(overrides or {}))
    config.model_kwargs()  # fail now on a policy_kwargs string that does not evaluate
    return config
