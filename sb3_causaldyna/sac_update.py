"""A fused SAC update: the same result as SB3's ``SAC.train``, with less work per gradient step.

:func:`fused_sac_train` runs ``gradient_steps`` SAC updates on SB3's own objects (policy, actor,
critic, critic target, optimisers, entropy coefficient and its optimiser, ``target_update_interval``,
n-step ``discounts``) and performs the same floating-point operations on the parameters as
``SAC.train``, except for work whose result SB3 throws away:

- the critic's parameters are frozen (``requires_grad_(False)``) during the actor-loss backward,
  so autograd computes only the gradient with respect to the actions, not the critic's weight
  gradients. SB3 computes those and discards them: ``critic.optimizer.zero_grad()`` clears them
  before the next critic backward, and the critic optimiser never steps on them;
- the batches of all gradient steps are sampled at once (one index draw per buffer);
- the actor samples through :func:`~sb3_causaldyna.squashed_gaussian.actor_sample` (SB3's
  operations without its distribution objects and argument validation: bit-identical);
- the entropy coefficient's gradient, ``-mean(log_prob + target_entropy)``, is set directly
  rather than computed by an autograd pass over one scalar (SB3's optimiser still steps on it;
  bit-identical for power-of-2 batch sizes, last-bit rounding otherwise);
- losses are kept as tensors and logged once per call (no per-step ``.item()``);
- the target update is one ``torch._foreach`` multiply-add over all parameters (the same two
  operations per tensor as ``polyak_update``).

Optionally (:func:`set_optimizer_impl`, which CausalDyna does with ``"fused"``), the
actor/critic/entropy Adam optimisers are switched to ``foreach`` or ``fused`` kernels: the same
update rule, different kernels (results equal within float tolerance, not bit for bit). Fused Adam
optimisers are then stepped by :class:`AdamKernelStep`, which calls the fused kernel on the
optimiser's own state without ``Optimizer.step``'s Python overhead (bit-identical to ``step()``).

Features this path does not implement are routed to ``SAC.train`` by :func:`fast_path_supported`:
gSDE (``use_sde``), batch-norm statistics, dict observations.

``tests/test_fast_update.py`` checks that, from identical weights and batches, 100 updates give
the parameters of SB3's ``SAC.train`` (``ent_coef`` auto and fixed, ``target_update_interval``,
n-step discounts).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch.nn import functional as F
from torch.optim import optimizer as optim_module

from sb3_causaldyna.buffers import MixedReplayView, concat_samples
from sb3_causaldyna.squashed_gaussian import actor_sample

OPTIMIZER_IMPLS = ("default", "foreach", "fused")


def fast_path_supported(model: SAC) -> tuple[bool, str]:
    """Whether :func:`fused_sac_train` reproduces ``SAC.train`` for this model (and why not)."""
    if model.use_sde:
        return False, "use_sde"
    if len(model.batch_norm_stats) > 0:
        return False, "batch norm"
    if not isinstance(model.observation_space, spaces.Box):
        return False, "non-Box observation space"
    return True, ""


def set_optimizer_impl(optimizers: Sequence[th.optim.Optimizer], impl: str) -> None:
    """Switch Adam-like optimisers to the ``foreach`` or ``fused`` kernels (or back to the default)."""
    if impl not in OPTIMIZER_IMPLS:
        raise ValueError(f"optimizer_impl={impl!r} must be one of {OPTIMIZER_IMPLS}")
    for opt in optimizers:
        if opt is None:
            continue
        for group in [opt.defaults, *opt.param_groups]:
            if "foreach" in group:
                group["foreach"] = True if impl == "foreach" else None
            if "fused" in group:
                group["fused"] = True if impl == "fused" else None


class AdamKernelStep:
    """``optimizer.step()`` / ``zero_grad()`` of a fused ``torch.optim.Adam``, calling its kernel
    directly on the optimiser's own parameters and state.

    ``Optimizer.step`` spends about as long in Python (grouping the tensors, hooks, profiler
    ranges) as the fused kernel takes: 0.23 vs 0.13 ms per step for SAC's critic here. This runs
    the same two operations as ``torch.optim.adam._fused_adam`` (increment the step counters, one
    ``torch._fused_adam_`` call), so the parameters and the state are exactly those ``step()``
    gives. Anything else (another optimiser, several parameter groups, amsgrad, maximize,
    decoupled weight decay, a tensor learning rate, hooks, state not initialised yet, a missing
    gradient, a torch whose kernel signature differs) goes through the optimiser's own ``step()``.

    :param optimizer: the optimiser; its learning rate and hyperparameters are read at every step.
    """

    def __init__(self, optimizer: th.optim.Optimizer):
        self.optimizer = optimizer
        self.params: list[th.Tensor] = [p for group in optimizer.param_groups for p in group["params"]]
        self._state: tuple[list[th.Tensor], list[th.Tensor], list[th.Tensor]] | None = None
        if _kernel_step_possible(optimizer, self.params):
            states = [optimizer.state[p] for p in self.params]
            self._state = tuple([st[k] for st in states] for k in ("exp_avg", "exp_avg_sq", "step"))

    def zero_grad(self) -> None:
        if self._state is None:
            self.optimizer.zero_grad()
        else:
            for p in self.params:
                p.grad = None

    def step(self) -> None:
        grads = [p.grad for p in self.params]
        if self._state is None or any(g is None for g in grads):
            self.optimizer.step()
            return
        group = self.optimizer.param_groups[0]
        exp_avgs, exp_avg_sqs, steps = self._state
        beta1, beta2 = group["betas"]
        th._foreach_add_(steps, 1)
        try:
            th._fused_adam_(
                self.params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=group["lr"],
                beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"],
                maximize=False, grad_scale=None, found_inf=None,
            )  # fmt: skip
        except (TypeError, RuntimeError):  # another torch's kernel signature: undo, use step()
            th._foreach_sub_(steps, 1)
            self._state = None
            self.optimizer.step()


def _kernel_step_possible(optimizer: th.optim.Optimizer, params: list[th.Tensor]) -> bool:
    if not params or type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
        return False
    if not hasattr(th, "_fused_adam_"):
        return False
    group = optimizer.param_groups[0]
    if not group.get("fused") or group.get("amsgrad") or group.get("maximize") or group.get("differentiable"):
        return False
    if group.get("capturable") or group.get("decoupled_weight_decay") or isinstance(group["lr"], th.Tensor):
        return False
    if getattr(optimizer, "grad_scale", None) is not None or getattr(optimizer, "found_inf", None) is not None:
        return False
    hooks = (optimizer._optimizer_step_pre_hooks, optimizer._optimizer_step_post_hooks)
    global_hooks = (optim_module._global_optimizer_pre_hooks, optim_module._global_optimizer_post_hooks)
    if any(len(h) for h in (*hooks, *global_hooks)):
        return False
    first = params[0]
    for p in params:
        st = optimizer.state.get(p)
        if not st or not {"exp_avg", "exp_avg_sq", "step"} <= st.keys() or not isinstance(st["step"], th.Tensor):
            return False
        # The fused kernel wants its step counters next to the parameters (state loaded from a
        # non-fused optimiser may hold them on the CPU).
        if st["step"].device != p.device or st["exp_avg"].device != p.device:
            return False
        if p.device != first.device or p.dtype != first.dtype or p.is_complex():
            return False
    return True


def sample_batches(buffer, gradient_steps: int, batch_size: int, env=None) -> list[ReplayBufferSamples]:
    """``gradient_steps`` batches of ``batch_size``, drawn with one index draw per buffer.

    Same distribution as ``gradient_steps`` calls of ``buffer.sample(batch_size)`` (indices are
    i.i.d. uniform in both); a :class:`MixedReplayView` keeps its real/model split in every batch.
    Other buffers fall back to one ``sample`` call per step.
    """
    if isinstance(buffer, MixedReplayView):
        n_real, n_model = buffer.split(batch_size)
        real = _chunks(sample_batches(buffer.real, 1, n_real * gradient_steps, env)[0], gradient_steps)
        if n_model == 0:
            return real
        model = _chunks(buffer.model.sample(n_model * gradient_steps, env=env), gradient_steps)
        return [concat_samples(r, m, buffer.gamma) for r, m in zip(real, model, strict=True)]
    if type(buffer) is ReplayBuffer or type(buffer).__name__ == "NStepReplayBuffer":
        return _chunks(buffer.sample(batch_size * gradient_steps, env=env), gradient_steps)
    return [buffer.sample(batch_size, env=env) for _ in range(gradient_steps)]


def _chunks(data: ReplayBufferSamples, n: int) -> list[ReplayBufferSamples]:
    fields = [None if f is None else f.chunk(n) for f in data]
    return [ReplayBufferSamples(*(None if f is None else f[i] for f in fields)) for i in range(n)]


def fused_sac_train(
    model: SAC,
    gradient_steps: int,
    batch_size: int = 64,
    batches: Sequence[ReplayBufferSamples] | Callable[[int, int], Sequence[ReplayBufferSamples]] | None = None,
    freeze_critic: bool = True,
) -> None:
    """``gradient_steps`` SAC updates of ``model``, equivalent to ``SAC.train(model, ...)``.

    :param model: an SB3 ``SAC`` (or subclass) for which :func:`fast_path_supported` holds.
    :param gradient_steps: number of updates.
    :param batch_size: minibatch size.
    :param batches: the batches to use (default: :func:`sample_batches` on ``model.replay_buffer``).
    :param freeze_critic: skip the critic's weight gradients in the actor backward (identical
        parameters; ``False`` only for measuring what it saves).
    """
    if gradient_steps <= 0:
        return
    policy, actor, critic, critic_target = model.policy, model.actor, model.critic, model.critic_target
    policy.set_training_mode(True)
    optimizers = [actor.optimizer, critic.optimizer]
    ent_opt = model.ent_coef_optimizer
    if ent_opt is not None:
        optimizers.append(ent_opt)
    model._update_learning_rate(optimizers)
    if batches is None:
        batches = sample_batches(model.replay_buffer, gradient_steps, batch_size, model._vec_normalize_env)
    elif callable(batches):
        batches = batches(gradient_steps, batch_size)

    actor_opt, critic_opt = AdamKernelStep(actor.optimizer), AdamKernelStep(critic.optimizer)
    ent_step = AdamKernelStep(ent_opt) if ent_opt is not None else None
    actor_ids = {id(p) for p in actor.parameters()}
    # With a shared features extractor, the actor loss must still reach the extractor.
    frozen = [p for p in critic.parameters() if id(p) not in actor_ids and p.requires_grad] if freeze_critic else []
    critic_params = list(critic.parameters())
    target_params = list(critic_target.parameters())
    tau = model.tau
    gamma = model.gamma
    interval = model.target_update_interval
    target_entropy = model.target_entropy
    log_ent_coef = model.log_ent_coef

    ent_coefs, ent_coef_losses, actor_losses, critic_losses = [], [], [], []
    for gradient_step in range(gradient_steps):
        data = batches[gradient_step]
        discounts = data.discounts if data.discounts is not None else gamma

        actions_pi, log_prob = actor_sample(actor, data.observations)
        log_prob = log_prob.reshape(-1, 1)

        if ent_opt is not None and log_ent_coef is not None:
            ent_coef = th.exp(log_ent_coef.detach())
            # SB3's loss -(log_ent_coef * c).mean(), c = (log_prob + target_entropy).detach(), has the
            # gradient -mean(c): set it directly instead of running autograd for one scalar.
            grad = -(log_prob.detach() + target_entropy).mean().reshape(log_ent_coef.shape)
            ent_coef_losses.append(log_ent_coef.detach() * grad)
            log_ent_coef.grad = grad
            ent_step.step()
        else:
            ent_coef = model.ent_coef_tensor
        ent_coefs.append(ent_coef.detach())

        with th.no_grad():
            next_actions, next_log_prob = actor_sample(actor, data.next_observations)
            next_q_values = th.cat(critic_target(data.next_observations, next_actions), dim=1)
            next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
            next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
            target_q_values = data.rewards + (1 - data.dones) * discounts * next_q_values

        current_q_values = critic(data.observations, data.actions)
        critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
        critic_losses.append(critic_loss.detach())
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()

        for p in frozen:
            p.requires_grad_(False)
        try:
            q_values_pi = th.cat(critic(data.observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            actor_losses.append(actor_loss.detach())
            actor_opt.zero_grad()
            actor_loss.backward()
        finally:
            for p in frozen:
                p.requires_grad_(True)
        actor_opt.step()

        if gradient_step % interval == 0:
            with th.no_grad():
                th._foreach_mul_(target_params, 1 - tau)
                th._foreach_add_(target_params, critic_params, alpha=tau)

    model._n_updates += gradient_steps
    logger = model.logger
    logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
    logger.record("train/ent_coef", float(th.stack(ent_coefs).mean()))
    logger.record("train/actor_loss", float(th.stack(actor_losses).mean()))
    logger.record("train/critic_loss", float(th.stack(critic_losses).mean()))
    if ent_coef_losses:
        logger.record("train/ent_coef_loss", float(th.stack(ent_coef_losses).mean()))


__all__ = ["OPTIMIZER_IMPLS", "AdamKernelStep", "fast_path_supported", "fused_sac_train", "sample_batches", "set_optimizer_impl"]
