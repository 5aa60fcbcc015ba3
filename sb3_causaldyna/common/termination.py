"""Termination functions of model transitions, vectorised in torch.

A termination function maps a batch ``(obs, action, next_obs)`` (``[n, dim]`` tensors, the action in
the env's units) to a boolean ``[n]`` tensor: True where the transition ends the episode by
termination (a terminal state, not a time limit). Model rollouts store those transitions with
``done = 1`` and end the branch there.

Built in for Gymnasium's MuJoCo tasks with terminal states (``Hopper``, ``Walker2d``, ``Ant``,
``Humanoid``, ``InvertedPendulum``, ``InvertedDoublePendulum``; ``HalfCheetah`` never terminates),
written from the tasks' documented ``v5`` termination rules (``v4`` has the same ones), read off
the observation. The health ranges and the ``exclude_current_positions_from_observation`` and
``terminate_when_unhealthy`` settings are read from the env, so non-default ``gym.make`` arguments
are honoured.

One difference from the simulator is unavoidable: ``Hopper`` also terminates when a joint velocity
leaves ``healthy_state_range`` (+-100), but its observation clips velocities to +-10, so that case
cannot be seen in ``next_obs`` (``tests/test_termination.py`` checks the functions against the
simulators' own ``terminated`` flags).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import torch as th

TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]

#: Tasks whose termination is built in (base name of the Gymnasium id).
MUJOCO_TASKS = ("Hopper", "Walker2d", "Ant", "Humanoid", "InvertedPendulum", "InvertedDoublePendulum", "HalfCheetah")
#: Versions of those ids whose observation layout and rules the built-in functions follow.
MUJOCO_VERSIONS = ("4", "5")
#: Height of the double pendulum's tip above the cart for upright poles: two links of 0.6 m
#: (``inverted_double_pendulum.xml``); the episode terminates when the tip is at 1 m or lower.
DOUBLE_PENDULUM_LINK = 0.6


def _inside(x: th.Tensor, bounds: tuple[float, float], inclusive: bool = False) -> th.Tensor:
    low, high = bounds
    return (x >= low) & (x <= high) if inclusive else (x > low) & (x < high)


def never_terminates(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """No terminal states (``HalfCheetah``, or ``terminate_when_unhealthy=False``)."""
    return th.zeros(next_obs.shape[0], dtype=th.bool, device=next_obs.device)


def hopper_terminated(
    obs: th.Tensor,
    action: th.Tensor,
    next_obs: th.Tensor,
    z_index: int = 0,
    healthy_z_range: tuple[float, float] = (0.7, math.inf),
    healthy_angle_range: tuple[float, float] = (-0.2, 0.2),
    healthy_state_range: tuple[float, float] = (-100.0, 100.0),
) -> th.Tensor:
    """Hopper: unhealthy unless the torso height and angle are inside their (open) ranges and
    every entry after the height (angles and velocities) is inside ``healthy_state_range``."""
    z, angle = next_obs[:, z_index], next_obs[:, z_index + 1]
    state = next_obs[:, z_index + 1 :]
    healthy = _inside(z, healthy_z_range) & _inside(angle, healthy_angle_range) & _inside(state, healthy_state_range).all(1)
    return ~healthy


def walker2d_terminated(
    obs: th.Tensor,
    action: th.Tensor,
    next_obs: th.Tensor,
    z_index: int = 0,
    healthy_z_range: tuple[float, float] = (0.8, 2.0),
    healthy_angle_range: tuple[float, float] = (-1.0, 1.0),
) -> th.Tensor:
    """Walker2d: unhealthy unless the torso height and angle are inside their (open) ranges."""
    z, angle = next_obs[:, z_index], next_obs[:, z_index + 1]
    return ~(_inside(z, healthy_z_range) & _inside(angle, healthy_angle_range))


def ant_terminated(
    obs: th.Tensor,
    action: th.Tensor,
    next_obs: th.Tensor,
    z_index: int = 0,
    healthy_z_range: tuple[float, float] = (0.2, 1.0),
) -> th.Tensor:
    """Ant: unhealthy unless the state is finite and the torso height is in the (closed) range."""
    return ~(th.isfinite(next_obs).all(1) & _inside(next_obs[:, z_index], healthy_z_range, inclusive=True))


def humanoid_terminated(
    obs: th.Tensor,
    action: th.Tensor,
    next_obs: th.Tensor,
    z_index: int = 0,
    healthy_z_range: tuple[float, float] = (1.0, 2.0),
) -> th.Tensor:
    """Humanoid: unhealthy unless the torso height is inside the (open) range."""
    return ~_inside(next_obs[:, z_index], healthy_z_range)


def inverted_pendulum_terminated(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """InvertedPendulum: a non-finite observation, or the pole more than 0.2 rad from upright."""
    return ~th.isfinite(next_obs).all(1) | (next_obs[:, 1].abs() > 0.2)


def inverted_double_pendulum_terminated(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """InvertedDoublePendulum: the tip at 1 m or lower. The observation holds ``sin`` and ``cos``
    of both hinge angles (entries 1-4); the tip's height is ``l cos(a1) + l cos(a1 + a2)``."""
    sin1, sin2, cos1, cos2 = (next_obs[:, i] for i in range(1, 5))
    tip_height = DOUBLE_PENDULUM_LINK * (cos1 + cos1 * cos2 - sin1 * sin2)
    return tip_height <= 1.0


def mujoco_termination_fn(env_id: str | None, get_attr: Callable[[str], Any]) -> TerminationFn | None:
    """The built-in termination function for a Gymnasium MuJoCo task id, or ``None``.

    :param env_id: the env's id (``env.spec.id``), e.g. ``"Hopper-v5"``.
    :param get_attr: reads an attribute of the (unwrapped) env, ``None`` when it has none; used for
        the health ranges and observation options the env was made with.
    """
    if not env_id:
        return None
    name, _, version = str(env_id).rpartition("-v")
    if name not in MUJOCO_TASKS or version not in MUJOCO_VERSIONS:
        return None
    if name == "HalfCheetah" or get_attr("_terminate_when_unhealthy") is False:
        return never_terminates
    if name == "InvertedPendulum":
        return inverted_pendulum_terminated
    if name == "InvertedDoublePendulum":
        return inverted_double_pendulum_terminated
    # Hopper and Walker2d drop x from the observation by default, Ant and Humanoid x and y.
    excluded = 1 if name in ("Hopper", "Walker2d") else 2
    exclude_positions = get_attr("_exclude_current_positions_from_observation")
    kwargs: dict[str, Any] = {"z_index": 0 if exclude_positions in (None, True) else excluded}
    for key in ("healthy_z_range", "healthy_angle_range", "healthy_state_range"):
        value = get_attr(f"_{key}")
        if value is not None:
            kwargs[key] = tuple(float(v) for v in value)
    fn = {"Hopper": hopper_terminated, "Walker2d": walker2d_terminated, "Ant": ant_terminated, "Humanoid": humanoid_terminated}[
        name
    ]
    accepted = fn.__code__.co_varnames[: fn.__code__.co_argcount]
    return functools.partial(fn, **{k: v for k, v in kwargs.items() if k in accepted})
