"""Guards against non-finite training: the SAC updates, and what a save or a checkpoint writes.

Finite data can still overflow: an observation entry of 3e38 passes the input checks
(:func:`~sb3_causaldyna.common.checks.check_finite_transitions`), and the critic's squared error of it
is inf, so one update turns the networks into NaN. The guards here stop training at the update that
went non-finite, naming it, and refuse to save or checkpoint non-finite weights, so the last good file
stays the last good file.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import torch as th

#: The SAC losses SB3 logs (``train/<name>``), checked after every ``train()`` call.
SAC_LOSSES = ("critic_loss", "actor_loss", "ent_coef_loss", "ent_coef")


class NonFiniteError(ValueError):
    """Training produced, or a save would write, a NaN or an infinite value."""


def non_finite_tensors(tensors: Any, prefix: str = "", skip: Iterable[str] = ()) -> list[str]:
    """``name (k of n entries non-finite, e.g. nan)`` of every floating tensor in ``tensors`` holding a NaN or inf.

    :param tensors: a tensor, or (nested) mappings / sequences of them (a state dict, an optimiser's state).
    :param prefix: the name of ``tensors``.
    :param skip: names of tensors that may be infinite by design (bounds), checked for NaN only.
    """
    skip = set(skip)
    found: list[str] = []

    def visit(value: Any, name: str) -> None:
        if isinstance(value, th.Tensor):
            if not value.is_floating_point() or value.numel() == 0:
                return
            value = value.detach()
            bad = th.isnan(value) if name in skip else ~th.isfinite(value)
            n_bad = int(bad.sum())
            if n_bad:
                example = float(value[bad].reshape(-1)[0])
                found.append(f"{name} ({n_bad} of {value.numel()} entries non-finite, e.g. {example})")
        elif isinstance(value, Mapping):
            for key, item in value.items():
                visit(item, f"{name}.{key}" if name else str(key))
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                visit(item, f"{name}[{i}]")

    visit(tensors, prefix)
    return found


def non_finite_summary(tensors: Any, skip: Iterable[str] = ()) -> str | None:
    """The first five of :func:`non_finite_tensors` (and how many more), for a message; ``None`` when all are finite."""
    bad = non_finite_tensors(tensors, skip=skip)
    if not bad:
        return None
    return "; ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")


def sac_tensors(model: Any) -> dict[str, th.Tensor]:
    """The tensors a SAC update changes: the policy's parameters (actor, critic, critic target) and ``log_ent_coef``."""
    named = {f"policy.{name}": p for name, p in model.policy.named_parameters()}
    if getattr(model, "log_ent_coef", None) is not None:
        named["log_ent_coef"] = model.log_ent_coef
    return named


def parameter_screen(model: Any) -> th.Tensor:
    """The sum of every parameter :func:`sac_tensors` names, on the model's device: NaN or inf when one is.

    A cheap screen (one reduction per tensor, no host synchronisation of its own): a finite sum means
    every parameter is finite; a non-finite one (also reached by finite parameters so large that the
    sum overflows) is told apart by :func:`raise_if_update_non_finite`.
    """
    return th.stack([p.detach().float().sum() for p in sac_tensors(model).values()]).sum()


def raise_if_update_non_finite(
    model: Any, gradient_steps: int, losses: Mapping[str, Any], cause: BaseException | None = None, counted: bool = True
) -> None:
    """Raise :class:`NonFiniteError` if a loss of the last ``train()`` call or a parameter after it is non-finite.

    :param model: the algorithm, after (or during) its ``train()`` call of ``gradient_steps`` updates.
    :param gradient_steps: the updates of the call.
    :param losses: name -> the losses of each gradient step (a tensor ``[gradient_steps]``) or their mean.
    :param cause: the error SB3's update raised (a torch ``Normal`` refusing a NaN mean), chained to the message.
    :param counted: whether ``model._n_updates`` counts the call's updates already (SB3 adds them at its end).
    :raises NonFiniteError: naming the step (``num_timesteps`` and the gradient step), the losses and the
        parameters that are non-finite.
    """
    bad_losses: list[tuple[int, str]] = []
    for name, value in losses.items():
        per_step = th.as_tensor(value).detach().float().reshape(-1).cpu()
        bad = (~th.isfinite(per_step)).nonzero().flatten()
        if len(bad) == 0:
            continue
        first = int(bad[0])
        if per_step.numel() > 1:
            text = f"{name}={float(per_step[first])} (first at gradient step {first + 1} of {gradient_steps})"
        else:
            text = f"{name}={float(per_step[0])} (the mean over the call's gradient steps)"
        bad_losses.append((first, text))
    bad_params = non_finite_tensors(sac_tensors(model))
    if not bad_losses and not bad_params:
        return
    last = int(model._n_updates) + (0 if counted else gradient_steps)
    found = []
    if bad_losses:
        # The earliest first: the loss that went non-finite before the others.
        found.append(f"non-finite losses: {', '.join(text for _, text in sorted(bad_losses, key=lambda b: b[0]))}")
    if bad_params:
        found.append(
            f"non-finite parameters after the update: {'; '.join(bad_params[:5])}"
            + (f" and {len(bad_params) - 5} more" if len(bad_params) > 5 else "")
        )
    raise NonFiniteError(
        f"{type(model).__name__}: the SAC update at num_timesteps={model.num_timesteps} (gradient steps "
        f"{last - gradient_steps + 1}..{last} of the run) went non-finite: {'; '.join(found)}. Training stopped "
        "there: one non-finite update spreads NaN to every parameter, and a save or checkpoint of this model is "
        "refused, so the last one written stays finite. Data finite but of extreme magnitude (an observation or "
        "reward near float32's limit 3.4e38, whose squared error overflows) or a learning rate far too large can "
        "cause it."
    ) from cause


def check_update(model: Any, gradient_steps: int, screened: Iterable[float], losses: Mapping[str, Any]) -> None:
    """After a ``train()`` call: :func:`raise_if_update_non_finite` when a screened value is not finite.

    :param model: the algorithm.
    :param gradient_steps: the updates of the call.
    :param screened: values already on the host: the logged mean losses and :func:`parameter_screen`.
    :param losses: name -> the losses of each gradient step or their mean (read only when a value is not finite).
    """
    if all(math.isfinite(value) for value in screened):
        return
    raise_if_update_non_finite(model, gradient_steps, losses)


def refuse_non_finite_save(model: Any, where: str) -> None:
    """Refuse to save or checkpoint a model holding a NaN or inf (parameters, optimiser states, variables).

    :param model: an SB3 algorithm; its ``infinite_by_design`` (names of tensors that may be infinite, such
        as bounds) are checked for NaN only.
    :param where: what refuses (``"MBPO.save('model.zip')"``), for the message.
    :raises NonFiniteError: naming the tensors.
    """
    _, variables = model._get_torch_save_params()
    tensors = {**model.get_parameters(), **{name: getattr(model, name, None) for name in variables}}
    shown = non_finite_summary(tensors, skip=getattr(model, "infinite_by_design", ()))
    if shown:
        raise NonFiniteError(
            f"{where}: refused, the model at num_timesteps={model.num_timesteps} holds non-finite values ({shown}): "
            "it would predict NaN, and writing it would replace the last good file. Nothing was written."
        )


__all__ = [
    "SAC_LOSSES",
    "NonFiniteError",
    "check_update",
    "non_finite_summary",
    "non_finite_tensors",
    "parameter_screen",
    "raise_if_update_non_finite",
    "refuse_non_finite_save",
    "sac_tensors",
]
