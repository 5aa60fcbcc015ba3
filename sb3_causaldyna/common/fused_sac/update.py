"""A fused SAC update: the same result as SB3's ``SAC.train``, with less work per gradient step.

:func:`fused_sac_train` runs ``gradient_steps`` SAC updates on SB3's own objects (policy, actor,
critic, critic target, optimisers, entropy coefficient and its optimiser, ``target_update_interval``,
n-step ``discounts``), on the batches it is given, and performs the same floating-point operations
on the parameters as ``SAC.train``, except for work whose result SB3 throws away:

- the critic's parameters are frozen (``requires_grad_(False)``) during the actor-loss backward,
  so autograd computes only the gradient with respect to the actions, not the critic's weight
  gradients. SB3 computes those and discards them: ``critic.optimizer.zero_grad()`` clears them
  before the next critic backward, and the critic optimiser never steps on them;
- the actor samples through :func:`~sb3_causaldyna.common.squashed_gaussian.actor_sample` (SB3's
  operations without its distribution objects and argument validation: bit-identical);
- the entropy coefficient's gradient, ``-mean(log_prob + target_entropy)``, is set directly
  rather than computed by an autograd pass over one scalar (SB3's optimiser still steps on it;
  bit-identical for power-of-2 batch sizes, last-bit rounding otherwise);
- losses are kept as tensors and logged once per call (no per-step ``.item()``); a non-finite loss, or a
  non-finite parameter after the call, raises :class:`~sb3_causaldyna.common.non_finite.NonFiniteError`
  naming the step (checked on the logged means and a sum of the parameters, in the same transfer);
- the target update is one ``torch._foreach`` multiply-add over all parameters (the same two
  operations per tensor as ``polyak_update``);
- fused Adam optimisers (:func:`~sb3_causaldyna.common.fused_sac.adam.set_optimizer_impl`) are
  stepped by :class:`~sb3_causaldyna.common.fused_sac.adam.AdamKernelStep`.

Without batches it draws them from ``model.replay_buffer`` with :func:`sample_batches`, all at once.

Features this path does not implement are routed to ``SAC.train`` by :func:`fast_path_supported`:
gSDE (``use_sde``), batch-norm statistics, dict observations.

``tests/test_fast_update.py`` checks that, from identical weights and batches, 100 updates give
the parameters of SB3's ``SAC.train`` (``ent_coef`` auto and fixed, ``target_update_interval``,
n-step discounts).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize
from torch.nn import functional as F

from sb3_causaldyna.common.fused_sac.adam import AdamKernelStep
from sb3_causaldyna.common.non_finite import check_update, parameter_screen
from sb3_causaldyna.common.samples import split_samples
from sb3_causaldyna.common.squashed_gaussian import actor_sample


def fast_path_supported(model: SAC) -> tuple[bool, str]:
    """Whether :func:`fused_sac_train` reproduces ``SAC.train`` for this model (and why not)."""
    if model.use_sde:
        return False, "use_sde"
    if len(model.batch_norm_stats) > 0:
        return False, "batch norm"
    if not isinstance(model.observation_space, spaces.Box):
        return False, "non-Box observation space"
    return True, ""


def sample_batches(
    buffer: Any, gradient_steps: int, batch_size: int, env: VecNormalize | None = None
) -> list[ReplayBufferSamples]:
    """``gradient_steps`` batches of ``batch_size`` from an SB3 replay buffer.

    SB3's ``ReplayBuffer`` and ``NStepReplayBuffer`` are drawn from once, ``gradient_steps *
    batch_size`` transitions split into batches: the same distribution as ``gradient_steps`` calls of
    ``buffer.sample(batch_size)`` (indices i.i.d. uniform in both). Other buffers are sampled once
    per step.
    """
    if type(buffer) is ReplayBuffer or type(buffer).__name__ == "NStepReplayBuffer":
        return split_samples(buffer.sample(batch_size * gradient_steps, env=env), gradient_steps)
    return [buffer.sample(batch_size, env=env) for _ in range(gradient_steps)]


def fused_sac_train(
    model: SAC,
    gradient_steps: int,
    batch_size: int = 64,
    batches: Sequence[ReplayBufferSamples] | None = None,
) -> None:
    """``gradient_steps`` SAC updates of ``model``, equivalent to ``SAC.train(model, ...)``.

    :param model: an SB3 ``SAC`` (or subclass) for which :func:`fast_path_supported` holds.
    :param gradient_steps: number of updates.
    :param batch_size: minibatch size.
    :param batches: one batch per gradient step (default: :func:`sample_batches` on ``model.replay_buffer``).
    """
    if gradient_steps <= 0:
        return
    batches = _prepare_update(model, gradient_steps, batch_size, batches)
    update = _SACGradientStep(model)
    # The loop calls one bound method per step: the step reads its set-up from slots, no set-up is repeated.
    step = update.step
    for gradient_step in range(gradient_steps):
        step(batches[gradient_step], gradient_step)
    _finish_update(model, gradient_steps, update)


def _prepare_update(
    model: SAC, gradient_steps: int, batch_size: int, batches: Sequence[ReplayBufferSamples] | None
) -> Sequence[ReplayBufferSamples]:
    """Training mode, the learning rates of this call, and one batch per gradient step (drawn here when not given)."""
    model.policy.set_training_mode(True)
    optimizers = [model.actor.optimizer, model.critic.optimizer]
    if model.ent_coef_optimizer is not None:
        optimizers.append(model.ent_coef_optimizer)
    model._update_learning_rate(optimizers)
    if batches is None:
        batches = sample_batches(model.replay_buffer, gradient_steps, batch_size, model._vec_normalize_env)
    if len(batches) != gradient_steps:
        raise ValueError(f"batches: {len(batches)} batches for gradient_steps={gradient_steps}; one per gradient step is needed")
    return batches


class _SACGradientStep:
    """SAC's gradient steps on ``model``'s networks, one :meth:`step` call each, and the losses they log.

    Built once per :func:`fused_sac_train` call: the Adam steps, the critic parameters frozen during
    the actor-loss backward, the constants. Its attributes are slots, so the per-step reads are no dict
    look-ups.

    :param model: the SAC model, after :func:`_prepare_update` (the Adam steps check the optimisers, learning rates
        included, when they are built).
    """

    __slots__ = (
        "actor",
        "actor_losses",
        "actor_opt",
        "critic",
        "critic_losses",
        "critic_opt",
        "critic_params",
        "critic_target",
        "ent_coef_losses",
        "ent_coef_tensor",
        "ent_coefs",
        "ent_step",
        "frozen",
        "gamma",
        "interval",
        "log_ent_coef",
        "target_entropy",
        "target_params",
        "tau",
    )

    def __init__(self, model: SAC):
        actor, critic, ent_opt = model.actor, model.critic, model.ent_coef_optimizer
        self.actor, self.critic, self.critic_target = actor, critic, model.critic_target
        self.actor_opt, self.critic_opt = AdamKernelStep(actor.optimizer), AdamKernelStep(critic.optimizer)
        # SB3 learns the entropy coefficient when it has both its optimiser and its log; otherwise it is fixed.
        learns_ent_coef = ent_opt is not None and model.log_ent_coef is not None
        self.ent_step = AdamKernelStep(ent_opt) if learns_ent_coef else None
        self.ent_coef_tensor = None if learns_ent_coef else model.ent_coef_tensor
        self.log_ent_coef = model.log_ent_coef
        actor_ids = {id(p) for p in actor.parameters()}
        # With a shared features extractor, the actor loss must still reach the extractor.
        self.frozen = [p for p in critic.parameters() if id(p) not in actor_ids and p.requires_grad]
        self.critic_params = list(critic.parameters())
        self.target_params = list(model.critic_target.parameters())
        self.tau, self.gamma, self.interval = model.tau, model.gamma, model.target_update_interval
        self.target_entropy = model.target_entropy
        self.ent_coefs: list[th.Tensor] = []
        self.ent_coef_losses: list[th.Tensor] = []
        self.actor_losses: list[th.Tensor] = []
        self.critic_losses: list[th.Tensor] = []

    def step(self, data: ReplayBufferSamples, gradient_step: int) -> None:
        """One update on ``data``: entropy coefficient, critic, actor, and the target every ``target_update_interval`` steps.

        :param data: the step's batch.
        :param gradient_step: the step's index in this call (counted from 0, as in ``SAC.train``).
        """
        actor, critic, log_ent_coef = self.actor, self.critic, self.log_ent_coef
        discounts = data.discounts if data.discounts is not None else self.gamma

        actions_pi, log_prob = actor_sample(actor, data.observations)
        log_prob = log_prob.reshape(-1, 1)

        if self.ent_step is not None:
            ent_coef = th.exp(log_ent_coef.detach())
            # SB3's loss -(log_ent_coef * c).mean(), c = (log_prob + target_entropy).detach(), has the
            # gradient -mean(c): set it directly instead of running autograd for one scalar.
            grad = -(log_prob.detach() + self.target_entropy).mean().reshape(log_ent_coef.shape)
            self.ent_coef_losses.append(log_ent_coef.detach() * grad)
            log_ent_coef.grad = grad
            self.ent_step.step()
        else:
            ent_coef = self.ent_coef_tensor
        self.ent_coefs.append(ent_coef.detach())

        with th.no_grad():
            next_actions, next_log_prob = actor_sample(actor, data.next_observations)
            next_q_values = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
            next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
            next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
            target_q_values = data.rewards + (1 - data.dones) * discounts * next_q_values

        current_q_values = critic(data.observations, data.actions)
        critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
        self.critic_losses.append(critic_loss.detach())
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        for p in self.frozen:
            p.requires_grad_(False)
        try:
            q_values_pi = th.cat(critic(data.observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            self.actor_losses.append(actor_loss.detach())
            self.actor_opt.zero_grad()
            actor_loss.backward()
        finally:
            for p in self.frozen:
                p.requires_grad_(True)
        self.actor_opt.step()

        if gradient_step % self.interval == 0:
            with th.no_grad():
                th._foreach_mul_(self.target_params, 1 - self.tau)
                th._foreach_add_(self.target_params, self.critic_params, alpha=self.tau)


def _finish_update(model: SAC, gradient_steps: int, update: _SACGradientStep) -> None:
    """Count the updates, check them for non-finite values and log the means of the step losses."""
    model._n_updates += gradient_steps
    logger = model.logger
    logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
    logged = {
        "train/ent_coef": update.ent_coefs,
        "train/actor_loss": update.actor_losses,
        "train/critic_loss": update.critic_losses,
    }
    if update.ent_coef_losses:
        logged["train/ent_coef_loss"] = update.ent_coef_losses
    # One device-to-host transfer for all the means (on a GPU each float() would be a synchronisation of its own),
    # with the parameter screen of the non-finite guard: a NaN or inf loss makes its mean non-finite, a
    # non-finite parameter the screen, and only then are the per-step losses read to name the step.
    per_step = {key: th.stack(values) for key, values in logged.items()}
    *means, screen = th.stack([*(values.mean() for values in per_step.values()), parameter_screen(model)]).tolist()
    check_update(model, gradient_steps, [*means, screen], {key[len("train/") :]: v for key, v in per_step.items()})
    for key, mean in zip(logged, means, strict=True):
        logger.record(key, mean)


__all__ = ["fast_path_supported", "fused_sac_train", "sample_batches"]
