"""Where a model's tensors live: every parameter, buffer, optimiser state and model-buffer tensor of an
SB3 SAC / MBPO / CausalDyna model, and the outputs of its model-based paths run once (a mixed batch,
counterfactual start states, policy actions under ``precision``, one model step with its rewards and
terminations). :func:`device_mismatches` lists those not on the model's device
(``tests/test_device.py``, ``benchmarks/gpu_check.py``).
"""

from __future__ import annotations

import copy
from collections.abc import Iterator

import torch as th


def _same_device(actual: th.device, expected: th.device) -> bool:
    """``cuda`` (no index) stands for the current CUDA device, as SB3's ``get_device("cuda")`` returns it."""
    if actual.type != expected.type:
        return False
    return actual.index is None or expected.index is None or actual.index == expected.index


def _optimizer_tensors(name: str, optimizer: th.optim.Optimizer) -> Iterator[tuple[str, th.Tensor, th.device | None]]:
    """An optimiser's state tensors, each with the device it must be on (``None``: any)."""
    index = {id(p): i for i, p in enumerate(p for g in optimizer.param_groups for p in g["params"])}
    for group in optimizer.param_groups:
        for p in group["params"]:
            for key, value in optimizer.state.get(p, {}).items():
                if not isinstance(value, th.Tensor):
                    continue
                # torch hosts the step counters of a non-fused, non-capturable Adam on the CPU on purpose.
                if key == "step" and not (group.get("fused") or group.get("capturable")):
                    yield f"{name}.state[{index[id(p)]}].{key}", value, None
                else:
                    yield f"{name}.state[{index[id(p)]}].{key}", value, p.device


def model_tensors(model) -> Iterator[tuple[str, th.Tensor, th.device | None]]:
    """Every tensor a model holds, named, with the device it must be on (``None``: any).

    :param model: an SB3 SAC, or an MBPO / CausalDyna.
    """
    for name, t in model.policy.named_parameters():
        yield f"policy.{name}", t, model.device
    for name, t in model.policy.named_buffers():
        yield f"policy.{name}", t, model.device
    for attr in ("log_ent_coef", "ent_coef_tensor"):
        t = getattr(model, attr, None)
        if isinstance(t, th.Tensor):
            yield attr, t, model.device
    optimizers = {
        "actor.optimizer": model.actor.optimizer,
        "critic.optimizer": model.critic.optimizer,
        "ent_coef_optimizer": model.ent_coef_optimizer,
        "model_optimizer": getattr(model, "model_optimizer", None),
    }
    for name, opt in optimizers.items():
        if opt is not None:
            yield from _optimizer_tensors(name, opt)
    dynamics = getattr(model, "dynamics_model", None)
    if dynamics is not None:
        for name, t in dynamics.named_parameters():
            yield f"dynamics_model.{name}", t, model.device
        for name, t in dynamics.named_buffers():  # the non-persistent index buffers too
            yield f"dynamics_model.{name}", t, model.device
    model_buffer = getattr(model, "model_buffer", None)
    if model_buffer is not None:
        from sb3_causaldyna.common.model_buffer import FIELDS

        for name in FIELDS:
            yield f"model_buffer.{name}", getattr(model_buffer, name), model.device


@th.no_grad()
def path_outputs(model, n: int = 16) -> Iterator[tuple[str, th.Tensor]]:
    """The outputs of the model-based paths, run once on ``n`` real transitions: a real and a mixed
    batch, counterfactual start states (CausalDyna), policy actions (under ``precision``), one model
    step (rewards, terminations, truncations). Needs a fitted MBPO / CausalDyna with a filled model
    buffer. The generators are left as they were (``_model_rng`` and torch's), so training goes on
    with the same random stream.
    """
    devices = []
    if model.device.type == "cuda":  # "cuda" without an index is the current device
        devices = [model.device.index if model.device.index is not None else th.cuda.current_device()]
    rng = copy.deepcopy(model._model_rng)
    try:
        yield from _run_paths(model, n, devices)
    finally:
        model._model_rng = rng


def _run_paths(model, n: int, devices: list[int]) -> Iterator[tuple[str, th.Tensor]]:
    from sb3_causaldyna.common.batch_mix import MixedReplayView
    from sb3_causaldyna.common.model_env import ModelEnv

    with th.random.fork_rng(devices=devices):
        real = model.replay_buffer.sample(n, env=model._vec_normalize_env)
        for field, t in real._asdict().items():
            if t is not None:
                yield f"real_batch.{field}", t
        mixed = MixedReplayView(model.replay_buffer, model.model_buffer, model.real_ratio, model.gamma)
        for i, batch in enumerate(mixed.sample_batches(2, n, model._vec_normalize_env)):
            for field, t in batch._asdict().items():
                if t is not None:
                    yield f"mixed_batch[{i}].{field}", t
        states, _ = model._branch_start_states(real.observations.clone())
        yield "branch_start_states", states
        actions = model._rollout_actions(states)
        yield "rollout_actions", actions
        model._resolve_transition_fns()
        model_env = ModelEnv(
            model.dynamics_model.predictor(model.compute_dtype),
            model.action_space,
            model._reward_fn,
            model._termination,
            model.clocks,
        )
        for field, t in model_env.step(states, actions)._asdict().items():
            if t is not None:
                yield f"model_step.{field}", t


def device_mismatches(model, run_paths: bool = True) -> dict[str, str]:
    """The model's tensors (:func:`model_tensors`) and, with ``run_paths``, the outputs of its model-based
    paths (:func:`path_outputs`) that are not on ``model.device``: name -> the device found.

    :param model: an SB3 SAC, or an MBPO / CausalDyna (``run_paths`` needs one that has fitted its model).
    :param run_paths: also run the paths.
    """
    found = {
        name: t.device
        for name, t, expected in model_tensors(model)
        if expected is not None and not _same_device(t.device, expected)
    }
    if run_paths and hasattr(model, "dynamics_model"):
        found.update({name: t.device for name, t in path_outputs(model) if not _same_device(t.device, model.device)})
    return {name: str(device) for name, device in found.items()}


__all__ = ["device_mismatches", "model_tensors", "path_outputs"]
