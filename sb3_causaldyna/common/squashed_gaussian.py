"""SB3's SAC actor sampling (tanh-squashed diagonal Gaussian) without its distribution objects.

``Actor.action_log_prob`` builds a ``SquashedDiagGaussianDistribution`` and a
``torch.distributions.Normal`` at every call, and ``Normal`` validates its arguments and the sample
(extra reductions and Python work). :func:`actor_sample` performs the same tensor operations in the
same order on the actor's own layers, and draws the same noise from the global generator, so its
actions and log-probabilities are bit-identical to SB3's (``tests/test_fast_update.py``), without
that overhead. Actors this does not reproduce (gSDE, a
subclass that overrides how the distribution is built, a different action distribution) go through
SB3's own methods.
"""

from __future__ import annotations

import math

import torch as th
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, Actor

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


def direct_sampling_supported(actor: th.nn.Module) -> bool:
    """Whether :func:`actor_sample` reproduces this actor's own sampling."""
    cls = type(actor)
    return (
        isinstance(actor, Actor)
        and not actor.use_sde
        and type(actor.action_dist) is SquashedDiagGaussianDistribution
        and cls.get_action_dist_params is Actor.get_action_dist_params
        and cls.action_log_prob is Actor.action_log_prob
        and cls.forward is Actor.forward
    )


def _mlp(layers: th.nn.Sequential, x: th.Tensor) -> th.Tensor:
    """``layers(x)``; without autograd, a ReLU right after a Linear acts in place on the Linear's fresh
    output (same values, no new activation tensor; never on a tensor the caller may hold)."""
    if th.is_grad_enabled():
        return layers(x)
    after_linear = False
    for layer in layers:
        x = x.relu_() if after_linear and type(layer) is th.nn.ReLU else layer(x)
        after_linear = type(layer) is th.nn.Linear
    return x


def actor_sample(actor: Actor, obs: th.Tensor, with_log_prob: bool = True) -> tuple[th.Tensor, th.Tensor | None]:
    """Stochastic actions of an SB3 SAC ``actor`` (and their log-probabilities), as
    ``actor.action_log_prob(obs)`` / ``actor(obs)`` compute them.

    :param actor: an SB3 SAC actor.
    :param obs: observations, already preprocessed as the actor expects.
    :param with_log_prob: also return the log-probabilities (``None`` otherwise).
    :return: ``(actions, log_prob)`` with actions in [-1, 1] and ``log_prob`` of shape ``[batch]``.
    """
    if not direct_sampling_supported(actor):
        if with_log_prob:
            return actor.action_log_prob(obs)
        return actor(obs, deterministic=False), None
    latent = _mlp(actor.latent_pi, actor.extract_features(obs, actor.features_extractor))
    mean = actor.mu(latent)
    std = th.clamp(actor.log_std(latent), LOG_STD_MIN, LOG_STD_MAX).exp()
    gaussian = mean + th.randn_like(mean) * std
    actions = th.tanh(gaussian)
    if not with_log_prob:
        return actions, None
    # Normal.log_prob, summed over action dims, minus the tanh correction (SB3's formula).
    log_prob = (-((gaussian - mean) ** 2) / (2 * std**2) - std.log() - _LOG_SQRT_2PI).sum(dim=1)
    log_prob = log_prob - th.log(1 - actions**2 + actor.action_dist.epsilon).sum(dim=1)
    return actions, log_prob


__all__ = ["actor_sample", "direct_sampling_supported"]
