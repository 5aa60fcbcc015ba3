"""The fitted world model as a batched env of model transitions (as mbrl-lib's ``ModelEnv``).

:class:`ModelEnv` steps a batch of states with a batch of actions through the ensemble's elites
and gives each predicted transition its reward (the model's own reward head, or a reward
function), its termination (a termination function) and its truncation (a clock reaching its end
value). Predictions that are non-finite or far outside the training data are dropped, never
returned, so a rollout cannot store them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch as th
from gymnasium import spaces

from sb3_causaldyna.common.dynamics.model import ElitePredictor
from sb3_causaldyna.common.termination import TerminationFn
from sb3_causaldyna.common.transition_functions import TransitionFn

#: ``reward_from`` of :class:`ModelEnv`: what a model transition's reward and termination are computed on.
REWARD_FROM: tuple[str, ...] = ("sample", "mean")


class ModelStep(NamedTuple):
    """The valid transitions of one model step (rows of the input batch whose prediction is kept)."""

    #: ``[m, obs_dim]`` states the transitions start from.
    obs: th.Tensor
    #: ``[m, action_dim]`` actions in the policy's [-1, 1] scale.
    actions: th.Tensor
    #: ``[m, obs_dim]`` predicted next states.
    next_obs: th.Tensor
    #: ``[m]`` rewards.
    rewards: th.Tensor
    #: ``[m]`` True where the transition ends its episode by termination (``done = 1``).
    terminated: th.Tensor
    #: ``[m]`` True where a clock reached its end value (and the transition did not terminate): the
    #: real episode would be truncated here (``done = 0``).
    truncated: th.Tensor
    #: ``[n]`` which input rows are kept, or ``None`` when all of them are.
    kept: th.Tensor | None


class ModelEnv:
    """Model transitions from the elites of a fitted :class:`~sb3_causaldyna.common.dynamics.model.DynamicsModel`.

    :param predictor: the elites, prepared for many steps (``DynamicsModel.predictor()``, built after each fit).
    :param action_space: the env's ``Box`` action space: actions come in the policy's [-1, 1] scale
        and the reward and termination functions get them in the env's units (SB3's ``unscale_action``).
    :param reward_fn: ``reward_fn(obs, action, next_obs) -> [n]`` rewards (the env's task reward); ``None``
        when the model predicts the reward itself.
    :param termination_fn: ``termination_fn(obs, action, next_obs) -> [n]`` bool, True for terminal
        transitions; ``None``: no transition terminates.
    :param clocks: observation index -> ``(step, end)`` of the clock entries; a transition whose next
        state has a clock at (within half a step of) or past its ``end`` is truncated.
    :param reward_from: ``"sample"``: the reward and the termination of a transition are computed on
        its sampled next state (the paper's, MBPO's); ``"mean"``: on the elite's mean prediction, while
        the stored next state stays sampled, so the model's noise does not enter the reward (a dense
        reward of distances turns every sampled position error into reward noise).
    :param deterministic: the next state is the elite's mean prediction (no Gaussian draw at all).
    """

    def __init__(
        self,
        predictor: ElitePredictor,
        action_space: spaces.Box,
        reward_fn: TransitionFn | None,
        termination_fn: TerminationFn | None = None,
        clocks: Mapping[int, tuple[float, float | None]] | None = None,
        reward_from: str = "sample",
        deterministic: bool = False,
    ):
        if reward_fn is None and not predictor.learn_reward:
            raise ValueError("reward_fn=None: the dynamics model predicts no reward, so a reward function is needed")
        if reward_from not in REWARD_FROM:
            raise ValueError(f"reward_from={reward_from!r}: allowed are {list(REWARD_FROM)}")
        self.predictor, self.reward_fn, self.termination_fn = predictor, reward_fn, termination_fn
        # With deterministic steps the sample is the mean: nothing to tell apart.
        self.reward_on_mean, self.deterministic = reward_from == "mean" and not deterministic, bool(deterministic)
        device = predictor.head_weight.device
        self._action_low = th.as_tensor(action_space.low, device=device)
        self._action_high = th.as_tensor(action_space.high, device=device)
        ends = [(int(i), float(step), float(end)) for i, (step, end) in (clocks or {}).items() if end is not None]
        self._clock_idx = th.as_tensor([i for i, _, _ in ends], dtype=th.long, device=device)
        self._clock_end = th.as_tensor([end for _, _, end in ends], dtype=th.float32, device=device)
        self._clock_step = th.as_tensor([step for _, step, _ in ends], dtype=th.float32, device=device)

    def env_actions(self, actions: th.Tensor) -> th.Tensor:
        """Actions from the policy's [-1, 1] scale to the env's units (SB3's ``unscale_action``, in torch)."""
        return self._action_low + 0.5 * (actions + 1.0) * (self._action_high - self._action_low)

    def terminated(self, obs: th.Tensor, env_actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """Terminal flags ``[n]`` (bool) of transitions (actions in the env's units)."""
        if self.termination_fn is None:
            return th.zeros(obs.shape[0], dtype=th.bool, device=obs.device)
        done = th.as_tensor(self.termination_fn(obs, env_actions, next_obs), device=obs.device)
        if done.shape != (obs.shape[0],):
            raise ValueError(
                f"termination_fn returned shape {tuple(done.shape)} for a batch of {obs.shape[0]}; expected ({obs.shape[0]},)"
            )
        return done.bool()

    def clock_ended(self, next_obs: th.Tensor) -> th.Tensor:
        """True where a clock has reached its end value (within half a step, or past it)."""
        if self._clock_idx.numel() == 0:
            return th.zeros(next_obs.shape[0], dtype=th.bool, device=next_obs.device)
        past = (next_obs[:, self._clock_idx] - self._clock_end) * th.sign(self._clock_step)
        return (past >= -0.5 * self._clock_step.abs()).any(1)

    def step(self, obs: th.Tensor, actions: th.Tensor) -> ModelStep:
        """One model step of a batch: the predicted transitions that are valid, with their rewards and ends.

        Row ``i`` of the batch is predicted by elite ``i // ceil(n / n_elites)`` (see
        :meth:`ElitePredictor.step`): callers that want a random elite per sample pass the rows in
        random order.

        :param obs: ``[n, obs_dim]`` states.
        :param actions: ``[n, action_dim]`` actions in the policy's [-1, 1] scale.
        """
        if self.reward_on_mean:
            next_obs, rewards, valid, judged, mean_rewards = self.predictor.step_with_mean(obs, actions)
            rewards = mean_rewards
        else:
            next_obs, rewards, valid = self.predictor.step(obs, actions, deterministic=self.deterministic)
            judged = next_obs
        env_actions = self.env_actions(actions)
        if rewards is None:
            rewards = self.reward_fn(obs, env_actions, judged)
        keep = valid & th.isfinite(rewards)
        kept = None
        if not bool(keep.all()):
            obs, actions, env_actions, next_obs, rewards = (t[keep] for t in (obs, actions, env_actions, next_obs, rewards))
            judged = judged[keep] if self.reward_on_mean else next_obs
            kept = keep
        terminated = self.terminated(obs, env_actions, judged)
        truncated = self.clock_ended(next_obs) & ~terminated
        return ModelStep(obs, actions, next_obs, rewards, terminated, truncated, kept)


__all__ = ["REWARD_FROM", "ModelEnv", "ModelStep"]
