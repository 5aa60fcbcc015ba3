"""What "train" and "test" mean for each experimental protocol of the paper (section 5).

Two protocols exist, matching the two presets of every task:

- ``"ood"`` (section 5.2): the policy trains on a range of a property and is tested beyond it. The
  *seen* values are those inside the support of the training distribution, the *unseen* values
  those outside; the test distribution of the learning curves is the env's ``test_distributions``
  (the unseen test range).
- ``"unbalanced"`` (section 5.3): the training distribution is a :class:`Choice` with one *head*
  value (the most probable) and *tail* values (the others), and the policy is tested on all of them.

Everything here reads only the env contract of :mod:`sb3_causaldyna_envs.base`
(``property_distributions``, ``test_distributions``, ``evaluation_values``, ``preset``), never an
algorithm's counterfactual space (CausalDyna's ``M`` may differ from the test distributions).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_causaldyna.common.checks import check_int
from sb3_causaldyna_envs.properties import Choice, Fixed, PropertyDistribution

PROTOCOLS = ("ood", "unbalanced")

#: Relative tolerance when deciding whether a sweep value lies inside the training support
#: (grids written as decimals, e.g. 1.5, must count as seen when the support ends at 1.5).
_SUPPORT_RTOL = 1e-9


def check_property_env(env: Any) -> None:
    """``env`` must be one env (not a ``VecEnv``) whose unwrapped env declares its properties.

    Every evaluation resets one env with ``options={property: value}`` and reads its declared distributions; a
    ``VecEnv`` or an env without them would otherwise fail later with an ``AttributeError`` that names neither.

    :raises ValueError: naming what ``env`` is and what is allowed.
    """
    from stable_baselines3.common.vec_env import VecEnv

    if isinstance(env, VecEnv):
        raise ValueError(
            f"env={type(env).__name__} (a VecEnv): the evaluation runs episodes on one env, whose property it sets at "
            "each reset; pass a single gym.Env (e.g. gym.make(env_id)), not a vectorised one"
        )
    base = getattr(env, "unwrapped", None)
    missing = [a for a in ("property_distributions", "test_distributions", "evaluation_values") if not hasattr(base, a)]
    if missing:
        raise ValueError(
            f"env={type(base).__name__ if base is not None else type(env).__name__} declares no {', '.join(missing)}: "
            "the evaluation needs an env following the property-env contract (sb3_causaldyna_envs.PropertyEnv)"
        )


def varied_property(env: gym.Env, property_name: str | None = None) -> str:
    """The property an experiment varies: ``property_name`` if given, else the only one in ``test_distributions``.

    :param env: an env following the :class:`~sb3_causaldyna_envs.base.PropertyEnv` contract (wrapped or not).
    :param property_name: an explicit choice, checked against the env's properties.
    :return: the property name.
    """
    check_property_env(env)
    base = env.unwrapped
    if property_name is not None:
        if property_name not in base.property_distributions:
            raise ValueError(
                f"property_name={property_name!r} is not a property of {type(base).__name__}; allowed are {sorted(base.property_distributions)}"
            )
        return property_name
    candidates = sorted(base.test_distributions) or sorted(base.evaluation_values)
    if len(candidates) != 1:
        raise ValueError(
            f"{type(base).__name__} varies {candidates or 'no property'} (from test_distributions / evaluation_values); "
            "pass property_name= to choose one"
        )
    return candidates[0]


def infer_protocol(env: gym.Env, property_name: str | None = None) -> str:
    """The protocol of an env: its ``preset`` when that is ``"ood"`` or ``"unbalanced"``, else read from the distribution.

    A training distribution that is a :class:`Choice` with unequal probabilities is "unbalanced";
    anything else is "ood".
    """
    base = env.unwrapped
    preset = getattr(base, "preset", None)
    if preset in PROTOCOLS:
        return preset
    dist = base.property_distributions[varied_property(env, property_name)]
    if isinstance(dist, Choice) and len(set(dist.probs)) > 1:
        return "unbalanced"
    return "ood"


def check_protocol(protocol: str) -> str:
    """Return ``protocol`` or raise a ``ValueError`` naming the allowed ones."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol={protocol!r} is unknown; allowed are {list(PROTOCOLS)}")
    return protocol


def training_support(env: gym.Env, property_name: str) -> tuple[float, float]:
    """Smallest and largest value of the training distribution of ``property_name``."""
    return tuple(float(v) for v in env.unwrapped.property_distributions[property_name].support)


def head_and_tail(env: gym.Env, property_name: str) -> tuple[float, tuple[float, ...]]:
    """The head value (most probable under training) and the tail values (the other training values).

    :raises ValueError: if the training distribution is not a :class:`Choice` of several values.
    """
    dist = env.unwrapped.property_distributions[property_name]
    if not isinstance(dist, Choice) or len(dist.values) < 2:
        raise ValueError(
            f"head/tail needs a training distribution with several values (a Choice); {property_name!r} has {dist!r}"
        )
    head = float(dist.values[int(np.argmax(dist.probs))])
    return head, tuple(float(v) for v in dist.values if float(v) != head)


def support_position(values: np.ndarray, low: float, high: float) -> np.ndarray:
    """Where each value lies relative to a training support ``[low, high]``: -1 below, 0 inside, +1 above.

    The ends count as inside, with a relative tolerance (a grid value written as 1.5 is seen when
    the support ends at 1.5).
    """
    values = np.asarray(values, dtype=float)
    tol = _SUPPORT_RTOL * max(abs(low), abs(high), 1.0)
    return np.where(values < low - tol, -1, np.where(values > high + tol, 1, 0))


def sweep_value_groups(env: gym.Env, property_name: str, values: np.ndarray, protocol: str) -> dict[str, np.ndarray]:
    """Split the values of a sweep into the two groups a protocol reports.

    :param env: the env (its training distribution decides the split).
    :param property_name: the swept property.
    :param values: the swept values.
    :param protocol: ``"ood"`` -> ``{"seen": mask, "unseen": mask}`` (inside / outside the training
        support); ``"unbalanced"`` -> ``{"head": mask, "tail": mask}`` (the head value / every other value).
    :return: group name -> boolean mask over ``values``.
    """
    values = np.asarray(values, dtype=float)
    if check_protocol(protocol) == "ood":
        seen = support_position(values, *training_support(env, property_name)) == 0
        return {"seen": seen, "unseen": ~seen}
    head, _ = head_and_tail(env, property_name)
    is_head = np.isclose(values, head)
    return {"head": is_head, "tail": ~is_head}


@dataclass(frozen=True)
class EvaluationPlan:
    """Episodes to run and how to weight them into named FSR groups.

    Groups share episodes: each distinct value in ``values`` is evaluated once with ``episodes[i]``
    episodes, and the FSR of a group is ``sum_i weights[group][i] * mean FSR of value i``.

    :param property_name: the property set per episode through ``reset(options=...)``.
    :param values: the property values to evaluate.
    :param episodes: episodes per value.
    :param groups: group name -> weight per value (non-negative, summing to 1).
    """

    property_name: str
    values: tuple[float, ...]
    episodes: tuple[int, ...]
    groups: dict[str, tuple[float, ...]]

    @property
    def n_episodes(self) -> int:
        """Total number of episodes one evaluation runs."""
        return int(sum(self.episodes))


def _distribution_points(dist: PropertyDistribution, n_episodes: int, rng: np.random.Generator) -> list[tuple[float, int, float]]:
    """``(value, episodes, weight)`` triples that estimate the mean FSR under ``dist`` with ``n_episodes`` per value or draw.

    A finite distribution is evaluated exactly (each value ``n_episodes`` times, weighted by its
    probability); a continuous one by ``n_episodes`` draws, one episode each, weighted equally.
    """
    if isinstance(dist, Fixed):
        return [(dist.value, n_episodes, 1.0)]
    if isinstance(dist, Choice):
        return [(float(v), n_episodes, float(p)) for v, p in zip(dist.values, dist.probs, strict=True) if p > 0]
    draws = np.atleast_1d(dist.sample(rng, size=n_episodes))
    return [(float(v), 1, 1.0 / n_episodes) for v in draws]


def learning_curve_plan(
    env: gym.Env, protocol: str, n_episodes: int, property_name: str | None = None, seed: int = 0
) -> EvaluationPlan:
    """The evaluation a learning-curve point runs, for a protocol.

    - ``"ood"``: ``train`` = the training distribution, ``test`` = ``test_distributions`` (the unseen range).
    - ``"unbalanced"``: ``train`` = the training distribution (head-heavy, exact probabilities),
      ``head`` = the head value, ``tail`` = the tail values equally weighted, ``all`` = every training
      value equally weighted (the paper's Fig. 6 average).

    Continuous distributions are represented by ``n_episodes`` draws made once here (seeded), so every
    point of a learning curve is evaluated on the same values and the curve is not noisier than the policy.

    :param env: the evaluation env.
    :param protocol: ``"ood"`` or ``"unbalanced"``.
    :param n_episodes: episodes per value (finite distributions) or number of draws (continuous ones).
    :param property_name: the varied property (default: :func:`varied_property`).
    :param seed: seed of the draws.
    """
    check_int("n_episodes", n_episodes, 1)
    name = varied_property(env, property_name)
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    if check_protocol(protocol) == "ood":
        if name not in base.test_distributions:
            raise ValueError(
                f"protocol 'ood' needs test_distributions[{name!r}] (the unseen test range); the env has {sorted(base.test_distributions)}"
            )
        group_points = {
            "train": _distribution_points(base.property_distributions[name], n_episodes, rng),
            "test": _distribution_points(base.test_distributions[name], n_episodes, rng),
        }
    else:
        head, tail = head_and_tail(env, name)
        everything = (head, *tail)
        group_points = {
            "train": _distribution_points(base.property_distributions[name], n_episodes, rng),
            "head": [(head, n_episodes, 1.0)],
            "tail": [(v, n_episodes, 1.0 / len(tail)) for v in tail],
            "all": [(v, n_episodes, 1.0 / len(everything)) for v in everything],
        }
    # merge equal values across groups so that shared episodes run once
    index: dict[float, int] = {}
    values: list[float] = []
    episodes: list[int] = []
    for points in group_points.values():
        for value, n, _ in points:
            if value not in index:
                index[value] = len(values)
                values.append(value)
                episodes.append(n)
            episodes[index[value]] = max(episodes[index[value]], n)
    groups = {}
    for group, points in group_points.items():
        weights = np.zeros(len(values))
        for value, _, w in points:
            weights[index[value]] += w
        groups[group] = tuple(float(w) for w in weights / weights.sum())
    return EvaluationPlan(name, tuple(values), tuple(episodes), groups)
