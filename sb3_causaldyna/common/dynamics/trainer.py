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
    data = _split_data(model, inputs, targets, rng, holdout_ratio, holdout_eval_size)
    best = _initial_best(model, data, compute_dtype, prefit_baseline)
    # Every parameter has the member dimension first, so a member's snapshot is a slice of it.
    snapshot = {k: p.detach().clone() for k, p in model.named_parameters()}
    # Minibatches are drawn with replacement from each member's bootstrap, so an epoch is a fixed
    # number of updates: with a small buffer, a "pass over the data" would be a handful of updates
    # and early stopping would end the fit before the model has learned anything.
    steps_per_epoch = max(1, math.ceil((data.n_train if epoch_size is None else epoch_size) / batch_size))
    progress = _FitProgress()
    while progress.epochs < max_epochs:
        progress.epochs += 1
        _train_epoch(model, optimizer, data, rng, steps_per_epoch, batch_size, compute_dtype, progress)
        best, improved = _snapshot_improved_members(model, data, snapshot, best, min_improvement, compute_dtype)
        progress.epochs_since_improvement = 0 if improved else progress.epochs_since_improvement + 1
        if progress.epochs_since_improvement >= patience:
            break
        if max_seconds is not None and time.perf_counter() - start > max_seconds:
            break
    _restore_best(model, snapshot, best, n_elites)
    return _fit_result(model, data, best, progress, start)


@dataclass
class _FitData:
    """The normalised tensors of one fit: the training split, what early stopping evaluates, each member's bootstrap."""

    x_train: th.Tensor
    y_train: th.Tensor
    #: the holdout subset the error is measured on (the training split when there is no holdout).
    x_hold: th.Tensor
    y_hold: th.Tensor
    #: ``[n_members, n_train]`` indices into the training split.
    bootstrap: th.Tensor
    n_train: int
    n_holdout: int
    device: th.device


@dataclass
class _FitProgress:
    """The counters of one fit, updated epoch by epoch."""

    epochs: int = 0
    updates: int = 0
    skipped: int = 0
    #: the last epoch's mean minibatch loss per member (NaN when it took no step).
    train_loss: float = float("nan")
    epochs_since_improvement: int = 0


def _split_data(
    model: ProbabilisticEnsemble,
    inputs: th.Tensor,
    targets: th.Tensor,
    rng: np.random.Generator,
    holdout_ratio: float,
    holdout_eval_size: int | None,
) -> _FitData:
    """Split into holdout and training part, fit the normalisers on the training part, draw the bootstraps.

    :param model: the ensemble (its normalisers are set here).
    :param inputs: raw ``[N, input_dim]`` inputs.
    :param targets: raw ``[N, target_dim]`` targets.
    :param rng: the fit's random generator (one permutation, then one bootstrap draw).
    :param holdout_ratio: fraction of the samples held out.
    :param holdout_eval_size: how many holdout samples the error is measured on (``None``: all).
    """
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
    bootstrap = th.as_tensor(rng.integers(0, n_train, size=(model.n_members, n_train)), device=inputs.device)
    return _FitData(x_train, y_train, x_hold, y_hold, bootstrap, n_train, n_holdout, inputs.device)


def _initial_best(
    model: ProbabilisticEnsemble, data: _FitData, compute_dtype: th.dtype | None, prefit_baseline: bool
) -> th.Tensor:
    """Each member's error to beat: its holdout error before the fit, or (without ``prefit_baseline``) infinity."""
    # "best" starts at the current (warm-started) model's holdout error: a finite value, so the
    # relative-improvement test never divides inf by inf.
    with autocast(data.device, compute_dtype):
        best = model.mse(data.x_hold, data.y_hold).float()
    if not prefit_baseline:
        best = th.full_like(best, math.inf)
    return best


def _train_epoch(
    model: ProbabilisticEnsemble,
    optimizer: th.optim.Optimizer,
    data: _FitData,
    rng: np.random.Generator,
    steps_per_epoch: int,
    batch_size: int,
    compute_dtype: th.dtype | None,
    progress: _FitProgress,
) -> None:
    """One epoch: ``steps_per_epoch`` minibatch updates, each member on its own bootstrap.

    Counts the updates and the skipped (non-finite) minibatches in ``progress`` and sets its ``train_loss``.
    """
    n_members = model.n_members
    losses = []
    for _ in range(steps_per_epoch):
        pick = th.as_tensor(rng.integers(0, data.n_train, size=(n_members, batch_size)), device=data.device)
        rows = th.gather(data.bootstrap, 1, pick).flatten()
        # index_select on the flat rows: a fraction of the time of x_train[rows] on the CPU.
        xb = data.x_train.index_select(0, rows).view(n_members, batch_size, -1)
        yb = data.y_train.index_select(0, rows).view(n_members, batch_size, -1)
        with autocast(data.device, compute_dtype):
            loss = model.nll_loss(xb, yb)
        # Never an optimiser step on a non-finite loss (finite data can still overflow): its NaN
        # gradients would turn the parameters and Adam's moments into NaN for good. On the GPU the
        # check is a second host synchronisation per minibatch, beside the copy of the indices above
        # (its cost there not measured yet).
        if not bool(th.isfinite(loss)):
            progress.skipped += 1
            continue
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.detach())
        progress.updates += 1
    progress.train_loss = float(th.stack(losses).mean()) / n_members if losses else float("nan")


def _snapshot_improved_members(
    model: ProbabilisticEnsemble,
    data: _FitData,
    snapshot: dict[str, th.Tensor],
    best: th.Tensor,
    min_improvement: float,
    compute_dtype: th.dtype | None,
) -> tuple[th.Tensor, bool]:
    """Measure the holdout error; snapshot the members that improved on ``best`` by more than ``min_improvement``.

    :return: the updated best errors, and whether any member improved.
    """
    with autocast(data.device, compute_dtype):
        current = model.mse(data.x_hold, data.y_hold).float()
    # (Against an infinite best, i.e. without a pre-fit baseline, any finite error improves.)
    relative = (best - current) / best.abs().clamp_min(1e-12) > min_improvement
    improved = th.where(th.isinf(best), th.isfinite(current), relative)
    if not bool(improved.any()):
        return best, False
    best = th.where(improved, current, best)
    params = dict(model.named_parameters())
    for k, saved in snapshot.items():
        saved[improved] = params[k].detach()[improved]
    return best, True


def _restore_best(model: ProbabilisticEnsemble, snapshot: dict[str, th.Tensor], best: th.Tensor, n_elites: int) -> None:
    """Restore every member to its best snapshot and record the errors the elites are chosen by."""
    model.load_state_dict({**model.state_dict(), **snapshot})
    model.n_elites = int(n_elites)
    # The elites are the n_elites members with the lowest holdout error (ProbabilisticEnsemble.elites).
    model.holdout_error.copy_(best)


def _fit_result(model: ProbabilisticEnsemble, data: _FitData, best: th.Tensor, progress: _FitProgress, start: float) -> FitResult:
    """The :class:`FitResult` of a fit that began at ``start`` (``time.perf_counter()``)."""
    return FitResult(
        epochs=progress.epochs,
        updates=progress.updates,
        train_loss=progress.train_loss,
        holdout_mse=float(best[model.elites].mean()),
        holdout_mse_per_member=[float(v) for v in best],
        elites=[int(i) for i in model.elites],
        seconds=time.perf_counter() - start,
        n_train=data.n_train,
        n_holdout=data.n_holdout,
        n_holdout_eval=int(data.x_hold.shape[0]) if data.n_holdout > 0 else 0,
        skipped_updates=progress.skipped,
    )
