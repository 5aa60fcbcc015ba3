"""counterfactual_space="auto": M from the property values of the real data (issue 18)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sb3_causaldyna.auto_space import RangeExtension, auto_distribution, describe
from sb3_causaldyna_envs import Choice


def buffer_values(values_per_episode, episode_length=40):
    return np.repeat(np.asarray(values_per_episode, dtype=np.float64), episode_length)


def test_rare_values_are_drawn_most_inverse_to_their_frequency():
    rng = np.random.default_rng(0)
    episodes = rng.choice([0.25, 1.0, 3.0], size=400, p=[0.05, 0.9, 0.05])
    dist = auto_distribution(buffer_values(episodes), n_episodes=400)
    assert isinstance(dist, Choice) and dist.values == (0.25, 1.0, 3.0)
    freq = np.array([np.mean(episodes == v) for v in dist.values])
    expected = (1 / freq) / (1 / freq).sum()
    np.testing.assert_allclose(dist.probs, expected)
    assert dist.probs[1] < 0.05 < 0.4 < min(dist.probs[0], dist.probs[2])
    # drawn with those frequencies
    draws = dist.sample(np.random.default_rng(1), size=20_000)
    for value, p in zip(dist.values, dist.probs, strict=True):
        assert abs(np.mean(draws == value) - p) < 4 * math.sqrt(p * (1 - p) / draws.size)
    # temperature 0: uniform over the values; 0.5: between
    assert auto_distribution(buffer_values(episodes), 400, temperature=0).probs == pytest.approx((1 / 3,) * 3)
    half = auto_distribution(buffer_values(episodes), 400, temperature=0.5).probs
    assert dist.probs[1] < half[1] < 1 / 3


def test_a_continuous_property_gets_the_range_beyond_what_was_seen():
    rng = np.random.default_rng(0)
    episodes = rng.uniform(0.5, 1.5, size=200)
    dist = auto_distribution(buffer_values(episodes), n_episodes=200, extension=1.0)
    low, high = episodes.min(), episodes.max()
    assert isinstance(dist, RangeExtension) and dist.log_scale and (dist.low, dist.high) == (low, high)
    draws = dist.sample(np.random.default_rng(2), size=20_000)
    below, above = draws < low, draws > high
    assert (below | above).all(), "only values the data never showed"
    assert abs(below.mean() - 0.5) < 0.02
    # log space, factor 2 each side: [low / 2, low) and (high, 2 high], uniform in log
    assert draws.min() >= low / 2 and draws.max() <= 2 * high
    np.testing.assert_allclose(np.median(np.log(draws[above] / high)), math.log(2) / 2, atol=0.02)
    assert dist.support == pytest.approx((low / 2, 2 * high))
    # a property that can be <= 0 is extended linearly
    lin = auto_distribution(buffer_values(rng.uniform(-1, 1, 50)), 50, extension=0.5)
    assert not lin.log_scale
    d = lin.sample(np.random.default_rng(3), size=5000)
    span = lin.high - lin.low
    assert d.min() >= lin.low - 0.5 * span - 1e-12 and d.max() <= lin.high + 0.5 * span + 1e-12
    assert ((d < lin.low) | (d > lin.high)).all()


def test_few_episodes_of_a_continuous_property_are_not_taken_for_a_discrete_one():
    few = np.random.default_rng(0).uniform(0.5, 1.5, size=4)
    assert isinstance(auto_distribution(buffer_values(few), n_episodes=4), RangeExtension)
    # the same 4 values recurring over 40 episodes are discrete
    assert isinstance(auto_distribution(buffer_values(np.tile(few, 10)), n_episodes=40), Choice)
    # one value (a property held fixed): M is that value
    assert auto_distribution(buffer_values([0.02] * 3), n_episodes=3).values == (0.02,)


def test_bad_input_and_description():
    with pytest.raises(ValueError, match="holds none"):
        auto_distribution(np.array([]), 0)
    with pytest.raises(ValueError, match="non-finite"):
        auto_distribution(np.array([1.0, np.nan]), 2)
    with pytest.raises(ValueError, match="needs low > 0"):
        RangeExtension(0.0, 1.0)
    with pytest.raises(ValueError, match="extension"):
        RangeExtension(0.1, 1.0, extension=0)
    assert describe(Choice((0.25, 3.0), (0.5, 0.5))) == "Choice(0.25: 0.500, 3: 0.500)"
    assert describe(RangeExtension(0.5, 1.5, 1.0)) == "RangeExtension([0.25, 0.5) | (1.5, 3] log)"
