"""Fitting the ensemble: holdout split, bootstrap, early stopping with per-member snapshots, elites."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch as th

from sb3_causaldyna.common.dynamics.ensemble import ProbabilisticEnsemble
from sb3_causaldyna.common.precision import autocast


@dataclass
class FitResult:
    """What one fit did (logged by the algorithm)."""

    epochs: int
    updates: int
    train_loss: float
    holdout_mse: float
    holdout_mse_per_member: list[float]
    elites: list[int]
    seconds: float
    n_train: int
    n_holdout: int
    n_holdout_eval: int
    #: minibatches whose loss was non-finite: no optimiser step was taken on them.
    skipped_updates: int = 0


def fit_ensemble(
    model: ProbabilisticEnsemble,
    optimizer: th.optim.Optimizer,
    inputs: th.Tensor,
    targets: th.Tensor,
    rng: np.random.Generator,
    n_elites: int,
    holdout_ratio: float = 0.2,
    holdout_eval_size: int | None = 5000,
    batch_size: int = 256,
    epoch_size: int | None = 4000,
    max_epochs: int = 6,
    patience: int = 2,
    min_improvement: float = 0.01,
    max_seconds: float | None = None,
    compute_dtype: th.dtype | None = None,
    prefit_baseline: bool = False,
) -> FitResult:
    """Fit ``model`` on ``(inputs, targets)`` (raw ``[N, dim]`` tensors on the model's device).

    The data is split at random into a holdout of ``int(N * holdout_ratio)`` samples and a training
    part of the rest. Each member trains on its own bootstrap resample of the training part. After
    every epoch (``epoch_size`` samples per member, drawn with replacement from its bootstrap
    resample; ``None``: one pass, ``ceil(n_train / batch_size)`` minibatches) each member's holdout
    MSE is measured, on a random subset of ``holdout_eval_size`` holdout samples (the same subset
    throughout the fit; ``None`` or a holdout no larger: all of it); a member that improved by more than
    ``min_improvement`` (relative) is snapshotted. Training stops after ``patience`` epochs in
    which no member improved, or at ``max_epochs`` / ``max_seconds``; then every member is restored
    to its best snapshot and the ``n_elites`` best become the elites. Without ``prefit_baseline``
    (the default, MBPO's official code, whose snapshots start at 1e10) every member's first epoch
    counts as an improvement, so each member keeps at least one epoch of training; with it the first
    epoch must already beat the model's holdout error before the fit, so a member that never improves
    by ``min_improvement`` keeps its previous weights. ``compute_dtype`` (e.g.
    ``torch.bfloat16``) runs the forward passes under ``torch.autocast`` (reduced precision). A
    minibatch whose loss is non-finite takes no optimiser step (counted in ``skipped_updates``).
    """
    start = time.perf_counter()
    n = inputs.shape[0]
    n_holdout = int(n * holdout_ratio) if n > 1 else 0
    perm = th.as_tensor(rng.permutation(n), device=inputs.device)
    hold_idx, train_idx = perm[:n_holdout], perm[n_holdout:]
    # The holdout is already in random order: its head is a random subset (no extra draws, so a
    # holdout no larger than holdout_eval_size gives the same stream as evaluating it whole).
    eval_idx = hold_idx if holdout_eval_size is None else hold_idx[:holdout_eval_size]
    model.set_normalizers(inputs[train_idx], targets[train_idx])
    x_all = model.normalize_inputs(inputs)
    y_all = (targets - model.target_mean) / model.target_std
    x_train, y_train = x_all[train_idx], y_all[train_idx]
    # With too little data for a holdout, early stopping watches the training data instead.
    x_hold, y_hold = (x_all[eval_idx], y_all[eval_idx]) if n_holdout > 0 else (x_train, y_train)
    n_train = x_train.shape[0]
    n_members = model.n_members
    bootstrap = th.as_tensor(rng.integers(0, n_train, size=(n_members, n_train)), device=inputs.device)

    # "best" starts at the current (warm-started) model's holdout error: a finite value, so the
    # relative-improvement test never divides inf by inf.
    with autocast(inputs.device, compute_dtype):
        best = model.mse(x_hold, y_hold).float()
    if not prefit_baseline:
        best = th.full_like(best, math.inf)
    # Every parameter has the member dimension first, so a member's snapshot is a slice of it.
    snapshot = {k: p.detach().clone() for k, p in model.named_parameters()}
    epochs_since_improvement, updates, skipped, epochs, train_loss = 0, 0, 0, 0, float("nan")
    # Minibatches are drawn with replacement from each member's bootstrap, so an epoch is a fixed
    # number of updates: with a small buffer, a "pass over the data" would be a handful of updates
    # and early stopping would end the fit before the model has learned anything.
    steps_per_epoch = max(1, math.ceil((n_train if epoch_size is None else epoch_size) / batch_size))
    while epochs < max_epochs:
        epochs += 1
        losses = []
        for _ in range(steps_per_epoch):
            pick = th.as_tensor(rng.integers(0, n_train, size=(n_members, batch_size)), device=inputs.device)
            rows = th.gather(bootstrap, 1, pick).flatten()
            # index_select on the flat rows: a fraction of the time of x_train[rows] on the CPU.
            xb = x_train.index_select(0, rows).view(n_members, batch_size, -1)
            yb = y_train.index_select(0, rows).view(n_members, batch_size, -1)
            with autocast(inputs.device, compute_dtype):
                loss = model.nll_loss(xb, yb)
            # Never an optimiser step on a non-finite loss (finite data can still overflow): its NaN
            # gradients would turn the parameters and Adam's moments into NaN for good. On the GPU the
            # check is a second host synchronisation per minibatch, beside the copy of the indices above
            # (its cost there not measured yet).
            if not bool(th.isfinite(loss)):
                skipped += 1
                continue
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(loss.detach())
            updates += 1
        train_loss = float(th.stack(losses).mean()) / n_members if losses else float("nan")
        with autocast(inputs.device, compute_dtype):
            current = model.mse(x_hold, y_hold).float()
        # (Against an infinite best, i.e. without a pre-fit baseline, any finite error improves.)
        relative = (best - current) / best.abs().clamp_min(1e-12) > min_improvement
        improved = th.where(th.isinf(best), th.isfinite(current), relative)
        if bool(improved.any()):
            best = th.where(improved, current, best)
            params = dict(model.named_parameters())
            for k, saved in snapshot.items():
                saved[improved] = params[k].detach()[improved]
            epochs_since_improvement = 0
        else:
            epochs_since_improvement += 1
        if epochs_since_improvement >= patience:
            break
        if max_seconds is not None and time.perf_counter() - start > max_seconds:
            break
    model.load_state_dict({**model.state_dict(), **snapshot})
    model.n_elites = int(n_elites)
    # The elites are the n_elites members with the lowest holdout error (ProbabilisticEnsemble.elites).
    model.holdout_error.copy_(best)
    return FitResult(
        epochs=epochs,
        updates=updates,
        train_loss=train_loss,
        holdout_mse=float(best[model.elites].mean()),
        holdout_mse_per_member=[float(v) for v in best],
        elites=[int(i) for i in model.elites],
        seconds=time.perf_counter() - start,
        n_train=n_train,
        n_holdout=n_holdout,
        n_holdout_eval=int(x_hold.shape[0]) if n_holdout > 0 else 0,
        skipped_updates=skipped,
    )
