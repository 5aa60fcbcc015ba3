"""The contract every task of this package follows, and which CausalDyna reads.

:class:`PropertyEnv` is a Gymnasium env whose observation contains time-invariant object
properties. It exposes, on ``env.unwrapped``:

- ``observation_layout``: an :class:`~sb3_causaldyna_envs.layout.ObservationLayout`;
- ``property_distributions``: the training distribution of each property (name -> distribution);
- ``test_distributions``: the test distribution of each varied property (name -> distribution): the
  out-of-distribution test range, or the tail values, of the active preset. Evaluations on the test
  distribution read it, and CausalDyna's counterfactual space ``M`` defaults to it;
- ``evaluation_values``: the grid of values an evaluation sweep uses, name -> tuple;
- ``compute_transition_reward(obs, action, next_obs)``: the task reward, vectorised over a batch
  (not named ``compute_reward``: SB3 reads that name on ``env.unwrapped`` as the goal-env API
  ``compute_reward(achieved_goal, desired_goal, info)`` and HER would call it with those).

Properties are drawn from their distributions at every ``reset()``; ``reset(options={"mass": v})``
sets one for that episode only.

Every step's ``info`` holds ``fractional_success``; the last step of an episode also holds
``is_success`` (SB3's success flag, read by its ``Monitor``, ``EvalCallback`` and ``rollout/success_rate``)
and ``episode_fractional_success``, the paper's score of the episode (see :func:`episode_end_info`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from sb3_causaldyna_envs.layout import ObservationLayout
from sb3_causaldyna_envs.properties import DistributionLike, PropertyDistribution, as_distribution

#: Steps at the end of an episode over which the paper averages the fractional success (its section 5.1).
FSR_LAST_STEPS: int = 20


def episode_end_info(step_successes: Sequence[float], success_threshold: float) -> dict[str, Any]:
    """What an env adds to the ``info`` of an episode's last step.

    :param step_successes: the fractional success after every step of the episode, in order.
    :param success_threshold: ``is_success`` is True when the last step's fractional success exceeds it.
    :return: ``{"is_success": bool, "episode_fractional_success": mean of the last`` :data:`FSR_LAST_STEPS` ``steps}``.
    """
    tail = step_successes[-FSR_LAST_STEPS:]
    return {
        "is_success": bool(step_successes[-1] > success_threshold),
        "episode_fractional_success": float(np.mean(tail)),
    }


@dataclass(frozen=True)
class PropertyPreset:
    """A named experimental setting of the properties.

    :param train: training distribution per property (properties not named keep the env default).
    :param test: test distribution per varied property (the unseen range, or the tail values).
    :param evaluation_values: values an evaluation sweep visits, per property.
    """

    train: Mapping[str, PropertyDistribution]
    test: Mapping[str, PropertyDistribution]
    evaluation_values: Mapping[str, tuple[float, ...]] = field(default_factory=dict)


class PropertyEnv(gym.Env):
    """Base class of the envs with observed, per-episode object properties.

    Subclasses define ``observation_layout``, ``default_properties`` (every property in the
    observation, with its default value), ``presets`` and the simulation itself through
    :meth:`_reset_simulation` and :meth:`step`.

    :param preset: name of a preset in ``presets`` (``None`` keeps every property at its default).
    :param test_distributions: overrides the preset's test distributions (name -> distribution-like).
    :param properties: per-property training distributions (number, distribution or dict form),
        overriding the preset, e.g. ``mass=Uniform(0.01, 0.05)``.
    """

    observation_layout: ClassVar[ObservationLayout]
    default_properties: ClassVar[Mapping[str, float]]
    presets: ClassVar[Mapping[str, PropertyPreset]] = {}
    default_preset: ClassVar[str | None] = None

    def __init__(
        self, preset: str | None = None, test_distributions: Mapping[str, DistributionLike] | None = None, **properties: Any
    ):
        super().__init__()
        if "counterfactual_space" in properties:
            raise ValueError(
                f"counterfactual_space={properties['counterfactual_space']!r} is not an env argument: the env's test "
                "distributions are test_distributions=..., and CausalDyna's counterfactual space M is "
                "CausalDyna(counterfactual_space=...), which defaults to them"
            )
        if test_distributions is not None and not isinstance(test_distributions, Mapping):
            raise ValueError(
                f"test_distributions={test_distributions!r}: expected a mapping property name -> distribution "
                "(e.g. {'mass': {'low': 0.045, 'high': 0.1}}) or None"
            )
        preset = self.default_preset if preset == "default" else preset
        if preset is not None and preset not in self.presets:
            raise ValueError(f"preset={preset!r} is unknown; allowed are {sorted(self.presets)} or None")
        self.preset = preset
        chosen = self.presets[preset] if preset is not None else PropertyPreset({}, {})
        self._check_property_names(properties, "gym.make")
        dists = {name: as_distribution(v, name) for name, v in self.default_properties.items()}
        dists.update(chosen.train)
        dists.update({name: as_distribution(v, name) for name, v in properties.items()})
        self.property_distributions: dict[str, PropertyDistribution] = dists
        if test_distributions is None:
            self.test_distributions: dict[str, PropertyDistribution] = dict(chosen.test)
        else:
            self._check_property_names(test_distributions, "test_distributions")
            self.test_distributions = {
                n: as_distribution(v, n, f"test_distributions[{n!r}]") for n, v in test_distributions.items()
            }
        self.evaluation_values: dict[str, tuple[float, ...]] = dict(chosen.evaluation_values)
        self.properties: dict[str, float] = {n: float(d.support[0]) for n, d in dists.items()}

    # ----------------------------------------------------------------------------------------
    def _check_property_names(self, names: Mapping[str, Any], where: str) -> None:
        unknown = sorted(set(names) - set(self.default_properties))
        if unknown:
            raise ValueError(
                f"{where}: unknown property {unknown[0]!r} for {type(self).__name__}; "
                f"allowed are {sorted(self.default_properties)}"
            )

    def sample_properties(self, options: Mapping[str, Any] | None = None) -> dict[str, float]:
        """Draw this episode's properties, applying per-episode overrides from ``options``."""
        if options is not None and not isinstance(options, Mapping):
            raise ValueError(
                f"reset(options={options!r}): options must be a dict property name -> value (e.g. {{'mass': 0.05}}) or None"
            )
        options = dict(options or {})
        self._check_property_names(options, "reset(options=...)")
        values = {}
        for name, dist in self.property_distributions.items():
            if name in options:
                values[name] = float(as_distribution(options[name], name, f"options[{name!r}]").sample(self.np_random))
            else:
                values[name] = float(dist.sample(self.np_random))
        return values

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.properties = self.sample_properties(options)
        obs, info = self._reset_simulation(self.properties)
        return obs, info

    def _reset_simulation(self, properties: dict[str, float]) -> tuple[np.ndarray, dict]:
        """Start an episode with the given property values; return ``(obs, info)``."""
        raise NotImplementedError

    def _check_action(self, action: Any) -> np.ndarray:
        """``action`` as a float array of the action space's shape.

        :raises ValueError: for an action of another shape (``None`` included) or with a non-finite
            entry: it would otherwise propagate NaN into every later observation and reward.
        """
        shape = self.action_space.shape
        array = np.asarray(action, dtype=np.float64) if action is not None else None
        if array is None or array.shape != shape:
            got = "None" if array is None else f"shape {array.shape}"
            raise ValueError(
                f"action={action!r}: {got}, expected shape {shape} ({type(self).__name__}.action_space={self.action_space})"
            )
        if not np.isfinite(array).all():
            bad = np.flatnonzero(~np.isfinite(array)).tolist()
            raise ValueError(f"action={action!r}: entries {bad} are not finite; every entry must be a finite number")
        return array

    def compute_transition_reward(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """The reward of a batch of transitions, from the observations alone.

        :param obs: ``[batch, obs_dim]`` observations before the step.
        :param action: ``[batch, act_dim]`` actions in the action space's units.
        :param next_obs: ``[batch, obs_dim]`` observations after the step.
        :return: ``[batch]`` rewards, equal to what ``step()`` returns.
        """
        raise NotImplementedError
