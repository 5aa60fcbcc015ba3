"""The reward and termination of model transitions, as torch callables ``fn(obs, action, next_obs)``.

A model rollout needs both for every predicted transition (mbrl-lib's ``ModelEnv`` takes them the
same way). They come from the env where it declares them, as numpy methods on ``env.unwrapped``:
``compute_transition_reward(obs, action, next_obs)`` (the task reward) and
``compute_termination(obs, action, next_obs)``; a termination function can also be given, or be one
of the built-in ones of Gymnasium's MuJoCo tasks (:mod:`~sb3_causaldyna.common.termination`). The
action is in the env's units.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_causaldyna.common.termination import TerminationFn, mujoco_termination_fn

#: ``fn(obs, action, next_obs) -> [n]`` on torch tensors (the action in the env's units).
TransitionFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]

#: The env methods model transitions read (numpy, vectorised over a batch).
REWARD_METHOD = "compute_transition_reward"
TERMINATION_METHOD = "compute_termination"
#: ``compute_derived_entries(obs) -> obs``: the observation with the layout's derived entries recomputed.
DERIVED_METHOD = "compute_derived_entries"


def env_transition_fn(env: VecEnv, name: str, dtype: th.dtype) -> TransitionFn:
    """The env's numpy method ``name(obs, action, next_obs)`` as a torch function (output ``dtype``,
    on the inputs' device).

    With a ``DummyVecEnv`` (also under ``VecNormalize`` and other wrappers) it is the first env's own
    bound method, taken once; other VecEnvs go through ``env_method``.
    """
    method = _env_method(env, name)
    np_dtype = th.empty(0, dtype=dtype).numpy().dtype

    def fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        out = method(obs.cpu().numpy(), action.cpu().numpy(), next_obs.cpu().numpy())
        return th.as_tensor(np.asarray(out, dtype=np_dtype), device=obs.device)

    return fn


def env_derive_fn(env: VecEnv) -> Callable[[th.Tensor], th.Tensor]:
    """The env's ``compute_derived_entries(obs) -> obs`` (numpy) as a torch function (float32, on the input's device)."""
    method = _env_method(env, DERIVED_METHOD)

    def fn(obs: th.Tensor) -> th.Tensor:
        return th.as_tensor(np.asarray(method(obs.cpu().numpy()), dtype=np.float32), device=obs.device)

    return fn


def _env_method(env: VecEnv, name: str) -> Callable[..., Any]:
    """The first env's method ``name``: its own bound method under a ``DummyVecEnv`` (also behind
    wrappers such as ``VecNormalize``), taken once; through ``env_method`` for other VecEnvs."""
    venv = env
    while isinstance(venv, VecEnvWrapper):
        venv = venv.venv
    if isinstance(venv, DummyVecEnv):
        return venv.envs[0].get_wrapper_attr(name)

    def method(*args: np.ndarray) -> np.ndarray:
        return env.env_method(name, *args, indices=[0])[0]

    return method


def resolve_termination_fn(
    termination_fn: TerminationFn | None, env: VecEnv | None, env_attr: Callable[[str], Any]
) -> TerminationFn | None:
    """The termination function of model transitions: ``termination_fn`` if given, else the env's
    ``compute_termination``, else the built-in one of a Gymnasium MuJoCo task (by id), else ``None``.

    :param termination_fn: the user's function, or ``None``.
    :param env: the training VecEnv (``None``: no env method).
    :param env_attr: reads an attribute of the (first, unwrapped) env, ``None`` when it has none.
    """
    if termination_fn is not None:
        return termination_fn
    if env is not None and env.has_attr(TERMINATION_METHOD):
        # has_attr, not get_attr: a SubprocVecEnv would pickle the bound method (and its env).
        return env_transition_fn(env, TERMINATION_METHOD, th.bool)
    spec = env_attr("spec")
    return mujoco_termination_fn(getattr(spec, "id", None), env_attr)


__all__ = [
    "DERIVED_METHOD",
    "REWARD_METHOD",
    "TERMINATION_METHOD",
    "TransitionFn",
    "env_derive_fn",
    "env_transition_fn",
    "resolve_termination_fn",
]
