"""Argument checks with SB3-like messages: the parameter, the value and what is allowed."""

from __future__ import annotations

from typing import Any

import numpy as np


def check_bool(name: str, value: Any) -> None:
    """``value`` must be ``True`` or ``False`` (a numpy bool too), not a string or a number standing for one."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}={value!r} must be True or False")


def check_int(name: str, value: Any, minimum: int) -> None:
    """``value`` must be an integer (not a bool) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}={value!r} must be an integer >= {minimum}")


#: The one rule for a training budget, stated alike by every front-end: ``learn(total_timesteps)``, ``causaldyna-train -n``,
#: a YAML entry's ``n_timesteps`` and ``causaldyna-experiment --timesteps``. SB3 accepts 0 (and trains nothing), and
#: rl-zoo3 reads ``-n`` <= 0 as "the YAML's budget"; here a budget that trains nothing is refused, since it is a mistake
#: that would otherwise end as a run folder, a model and a final evaluation of an untrained policy.
BUDGET_RULE = "must be a whole number of env steps >= 1 (the training budget; a budget <= 0 would train nothing)"


def check_budget(name: str, value: Any) -> int:
    """``value`` must be a training budget: a whole number >= 1 (an integral float such as YAML's ``!!float 6e5`` too).

    :param name: the parameter as the user wrote it (``total_timesteps``, ``-n``, ``<file> [<env>]: n_timesteps``).
    :param value: the budget.
    :return: the budget as an ``int``.
    :raises ValueError: ``<name>=<value> must be ...`` (:data:`BUDGET_RULE`) for anything else.
    """
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if number and float(value).is_integer() and value >= 1:
        return int(value)
    raise ValueError(f"{name}={value!r} {BUDGET_RULE}")


def is_number(value: Any) -> bool:
    """Whether ``value`` is a real number: a Python or numpy integer or float, not a bool."""
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.integer, np.floating))


def check_range(name: str, value: Any, low: float, high: float, allowed: str, low_open: bool = False) -> None:
    """``value`` must be a number (not a bool; numpy numbers too) in ``[low, high]`` (``(low, high]`` with
    ``low_open``); ``allowed`` says so in the message. NaN is outside every range."""
    inside = is_number(value) and (low < value if low_open else low <= value) and value <= high
    if not inside:
        raise ValueError(f"{name}={value!r} must be {allowed}")


def check_device(owner: str, device: Any) -> None:
    """Refuse a CUDA ``device`` that this machine does not have (SB3's ``get_device`` falls back to the CPU silently).

    :param owner: who refuses (the class), for the message.
    :param device: the ``device`` argument (``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:1"``, a ``torch.device``).
    :raises ValueError: for ``cuda`` without CUDA, or a CUDA index beyond the devices there are.
    """
    import torch as th

    if isinstance(device, str) and device == "auto":
        return
    try:
        wanted = th.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device={device!r}: not a torch device ({exc}); give 'auto', 'cpu' or 'cuda'") from None
    if wanted.type != "cuda":
        return
    if not th.cuda.is_available():
        raise ValueError(
            f"device={device!r}: CUDA is not available here (torch {th.__version__}, CUDA build {th.version.cuda}); "
            f"{owner} would run on the CPU without a word, as SB3 falls back: give device='cpu', or 'auto' (CUDA where "
            "there is one)"
        )
    if wanted.index is not None and wanted.index >= th.cuda.device_count():
        raise ValueError(
            f"device={device!r}: this machine has {th.cuda.device_count()} CUDA device(s), 0 to {th.cuda.device_count() - 1}"
        )


def non_finite_entries(name: str, value: Any) -> list[str]:
    """``name=value`` (``name[i]=value`` for an array entry) of every non-finite entry of ``value``."""
    flat = np.asarray(value, dtype=np.float64)
    if flat.ndim == 0:
        return [] if np.isfinite(flat) else [f"{name}={float(flat)}"]
    flat = flat.reshape(-1)
    return [f"{name}[{i}]={flat[i]}" for i in np.flatnonzero(~np.isfinite(flat))]


def check_finite_transitions(owner: str, num_timesteps: int, **arrays: Any) -> None:
    """Refuse a step's transitions with a non-finite value, where they enter a replay buffer.

    Reported the way SB3's ``VecCheckNan`` reports an env's values: what holds which non-finite values.

    :param owner: who refuses (the algorithm's name), for the message.
    :param num_timesteps: the step of the transitions, for the message.
    :param arrays: name -> one row per env of what is stored (``obs=[n_envs, dim]``, ``reward=[n_envs]``, ...).
    :raises ValueError: naming the step, each env index with a non-finite value and its entries.
    """
    # np.isfinite on a few small arrays per step: cheap enough to run at every step.
    if all(np.isfinite(value).all() for value in arrays.values()):
        return
    n_envs = len(next(iter(arrays.values())))
    found = []
    for env in range(n_envs):
        entries = [entry for name, value in arrays.items() for entry in non_finite_entries(name, value[env])]
        if entries:
            found.append(f"env index {env}: {', '.join(entries)}")
    raise ValueError(
        f"{owner}: non-finite values in the transition of step num_timesteps={num_timesteps} ({'; '.join(found)}); "
        "refused before it enters the replay buffer, where one non-finite value turns the model fit and every SAC "
        "update into NaN. (next_obs of a finished episode is its final observation, info['terminal_observation'].) "
        "Wrap the env in stable_baselines3.common.vec_env.VecCheckNan to find where it comes from."
    )


__all__ = [
    "BUDGET_RULE",
    "check_budget",
    "check_device",
    "check_finite_transitions",
    "check_int",
    "check_range",
    "is_number",
    "non_finite_entries",
]
