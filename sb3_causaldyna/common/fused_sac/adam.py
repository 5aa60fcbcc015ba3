"""Adam on its fused kernel: switching SB3's optimisers to it, and stepping it without ``Optimizer.step``'s overhead.

:func:`set_optimizer_impl` switches Adam-like optimisers to the ``foreach`` or ``fused`` kernels: the
same update rule, other kernels (results equal within float tolerance, not bit for bit).
:class:`AdamKernelStep` steps a fused Adam by calling its kernel on the optimiser's own state
(bit-identical to ``step()``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch.optim import optimizer as optim_module

OPTIMIZER_IMPLS = ("default", "foreach", "fused")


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
        if impl == "fused":
            _steps_to_param_device(opt)


def _steps_to_param_device(optimizer: th.optim.Optimizer) -> None:
    """Move the ``step`` counters of existing state next to their parameters (float32).

    The default (non-fused, non-capturable) Adam keeps its step counters on the CPU even for CUDA
    parameters, while the fused kernel reads them on the parameters' device: without this, the state
    of an optimiser that has stepped on the default kernel (SB3's ``SAC.train``) cannot be stepped by
    the fused one. It is what ``Optimizer.load_state_dict`` does for a fused group.
    """
    for group in optimizer.param_groups:
        for p in group["params"]:
            st = optimizer.state.get(p)
            step = st.get("step") if st else None
            if isinstance(step, th.Tensor) and (step.device != p.device or step.dtype != th.float32):
                st["step"] = step.to(device=p.device, dtype=th.float32)


class AdamKernelStep:
    """``optimizer.step()`` / ``zero_grad()`` of a fused ``torch.optim.Adam``, calling its kernel
    directly on the optimiser's own parameters and state.

    For networks as small as SAC's, ``Optimizer.step`` spends about as long in Python (grouping the
    tensors, hooks, profiler ranges) as the fused kernel itself takes. This runs the same two operations as ``torch.optim.adam._fused_adam`` (increment the step counters, one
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


__all__ = ["OPTIMIZER_IMPLS", "AdamKernelStep", "set_optimizer_impl"]
