"""Fractional success rate (FSR) of a policy, per episode, per property value and per group.

The paper (section 5.1) defines the FSR of an episode as the mean of the per-step fractional
success (overlap of object and target) over its last 20 steps. Envs report the per-step value as
``info["fractional_success"]``; the property of an episode is set with
``env.reset(options={name: value})``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import pandas as pd

from sb3_causaldyna.common.checks import check_int, non_finite_entries
from sb3_causaldyna.evaluation.experimental_protocols import EvaluationPlan, varied_property
from sb3_causaldyna_envs.base import FSR_LAST_STEPS

#: Steps at the end of an episode over which the paper averages the fractional success.
LAST_N_STEPS = FSR_LAST_STEPS


class Predictor(Protocol):
    """Anything with SB3's ``predict``: an algorithm, a policy, or a scripted controller."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[Any, Any]: ...


def episode_fractional_success(step_successes: Sequence[float], last_n: int = LAST_N_STEPS) -> float:
    """FSR of one episode: the mean of the per-step fractional success over its last ``last_n`` steps.

    An episode shorter than ``last_n`` steps is averaged over all its steps.

    :param step_successes: ``info["fractional_success"]`` of every ``step()`` of the episode, in order
        (not the value of ``reset()``: no action has been taken yet).
    :param last_n: number of final steps to average.
    """
    check_int("last_n", last_n, 1)
    if len(step_successes) == 0:
        raise ValueError("an episode needs at least one step")
    successes = np.asarray(step_successes, dtype=float)
    bad = non_finite_entries("step_successes", successes)
    if bad:
        raise ValueError(f"step_successes has non-finite entries {', '.join(bad)}; a fractional success is a number in [0, 1]")
    return float(np.mean(successes[-last_n:]))


def run_episode(
    policy: Predictor,
    env: gym.Env,
    property_name: str,
    value: float,
    seed: int | None = None,
    deterministic: bool = True,
    last_n: int = LAST_N_STEPS,
) -> dict[str, float]:
    """Run one episode with ``property_name`` set to ``value`` and return its FSR.

    :param policy: the controller (``predict`` is called on single, unbatched observations).
    :param env: a single (non-vectorised) env following the property-env contract.
    :param property_name: the property to set for this episode.
    :param value: its value.
    :param seed: seed of ``env.reset`` (start state and goal).
    :param deterministic: deterministic actions.
    :param last_n: steps averaged at the end of the episode.
    :return: ``{"value", "applied_value", "fsr", "length", "return"}``, plus ``reward_<term>`` for
        each term of the env's ``info["episode_reward_terms"]`` (its per-episode sums) when it reports them.
    :raises RuntimeError: if the env did not apply the requested value.
    """
    obs, _ = env.reset(seed=seed, options={property_name: value})
    applied = float(env.unwrapped.properties[property_name])
    if not np.isclose(applied, value):
        raise RuntimeError(
            f"{type(env.unwrapped).__name__} ignored reset(options={{{property_name!r}: {value}}}): the episode has {applied}"
        )
    successes: list[float] = []
    total_reward = 0.0
    done = False
    while not done:
        action, _ = policy.predict(obs, deterministic=deterministic)
        obs, reward, terminated, truncated, info = env.step(action)
        successes.append(float(info["fractional_success"]))
        total_reward += float(reward)
        done = terminated or truncated
    return {
        "value": float(value),
        "applied_value": applied,
        "fsr": episode_fractional_success(successes, last_n),
        "length": len(successes),
        "return": total_reward,
        **{f"reward_{term}": float(v) for term, v in info.get("episode_reward_terms", {}).items()},
    }


def sweep_fractional_success(
    policy: Predictor,
    env: gym.Env,
    property_name: str | None = None,
    values: Sequence[float] | None = None,
    n_episodes: int = 10,
    deterministic: bool = True,
    seed: int = 0,
    last_n: int = LAST_N_STEPS,
) -> pd.DataFrame:
    """FSR of a policy at every value of a property sweep (the paper's Fig. 3 / Fig. 5 data).

    Episode ``j`` of every value is reset with seed ``seed + j``, so all values see the same start
    states and goals (common random numbers: differences between values come from the property).

    :param policy: the controller.
    :param env: a single env following the property-env contract.
    :param property_name: the swept property (default: the env's varied property).
    :param values: the values (default: ``env.unwrapped.evaluation_values[property_name]``).
    :param n_episodes: episodes per value.
    :param deterministic: deterministic actions.
    :param seed: base seed of the episodes.
    :param last_n: steps averaged at the end of each episode.
    :return: one row per episode: ``property, value, applied_value, episode, seed, fsr, length, return``.
    """
    check_int("n_episodes", n_episodes, 1)
    check_int("last_n", last_n, 1)
    name = varied_property(env, property_name)
    if values is None:
        if name not in env.unwrapped.evaluation_values:
            raise ValueError(f"{type(env.unwrapped).__name__} has no evaluation_values[{name!r}]; pass values=")
        values = env.unwrapped.evaluation_values[name]
    if len(values) == 0:
        raise ValueError(f"values={values!r}: a sweep needs at least one value of {name!r}")
    rows = []
    for value in values:
        for j in range(n_episodes):
            row = run_episode(policy, env, name, float(value), seed=seed + j, deterministic=deterministic, last_n=last_n)
            rows.append({"property": name, **row, "episode": j, "seed": seed + j})
    return pd.DataFrame(rows)


def evaluate_plan_details(
    policy: Predictor,
    env: gym.Env,
    plan: EvaluationPlan,
    deterministic: bool = True,
    seed: int = 0,
    last_n: int = LAST_N_STEPS,
) -> dict[str, dict[str, float]]:
    """Run the episodes of an :class:`EvaluationPlan`; return each measure of each of its groups.

    Episodes are reset with seeds ``seed, seed + 1, ...`` in plan order.

    :return: measure -> group -> value, for the measures ``fsr``, ``return`` and ``reward_<term>``
        (the env's per-episode reward-term sums, when it reports them), each the plan's weighted
        mean over the values of the group.
    """
    per_value: list[dict[str, float]] = []
    episode = 0
    for value, n in zip(plan.values, plan.episodes, strict=True):
        rows = pd.DataFrame(
            [run_episode(policy, env, plan.property_name, value, seed + episode + k, deterministic, last_n) for k in range(n)]
        )
        episode += n
        per_value.append(rows.drop(columns=["value", "applied_value", "length"]).mean().to_dict())
    means = pd.DataFrame(per_value)
    return {
        measure: {group: float(np.dot(weights, means[measure])) for group, weights in plan.groups.items()} for measure in means
    }


def evaluate_plan(
    policy: Predictor,
    env: gym.Env,
    plan: EvaluationPlan,
    deterministic: bool = True,
    seed: int = 0,
    last_n: int = LAST_N_STEPS,
) -> dict[str, float]:
    """Run the episodes of an :class:`EvaluationPlan` and return the FSR of each of its groups.

    Episodes are reset with seeds ``seed, seed + 1, ...`` in plan order.

    :return: group name -> FSR.
    """
    return evaluate_plan_details(policy, env, plan, deterministic, seed, last_n)["fsr"]
