"""SB3's ``EvalCallback`` measuring the paper's metric: what ``causaldyna-train --eval-freq`` uses."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from sb3_causaldyna.common.atomic import atomic_path, save_atomically

#: The ``info`` key of an episode's last step holding its fractional success (the paper's episode FSR).
EPISODE_FSR_KEY = "episode_fractional_success"


#: What SB3's ``EvalCallback`` prints when the mean reward beats its best (verbose >= 1).
SB3_NEW_BEST_LINE = "New best mean reward!"
#: Where SB3's own (non-atomic) write of ``evaluations.npz`` goes instead: ``<log_path><suffix>.npz``, removed after it.
SB3_SCRATCH_SUFFIX = ".sb3-scratch"


class _DropLine:
    """Stands in for ``sys.stdout``: writes through everything but ``print(line)``.

    Every other attribute is the target's (``isatty``, ``encoding``, ...), ``rich_proxied_file`` included: under
    SB3's progress bar in a terminal, ``sys.stdout`` is rich's ``FileProxy``, whose console finds the real file
    through it (without it the console would write back into this object, and round again).
    """

    def __init__(self, target: TextIO, line: str):
        self._target = target
        self._line = line
        self._dropping_newline = False

    def write(self, text: str) -> int:
        if text == self._line:  # print() writes its text, then the end ("\n") as a second write
            self._dropping_newline = True
            return len(text)
        dropped, self._dropping_newline = self._dropping_newline and text == "\n", False
        return len(text) if dropped else self._target.write(text)

    def flush(self) -> None:
        self._target.flush()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._target, name)


@contextlib.contextmanager
def _dropped_stdout_line(line: str) -> Iterator[None]:
    """Within the block, ``print(line)`` prints nothing; all other output goes to ``sys.stdout`` as before."""
    with contextlib.redirect_stdout(_DropLine(sys.stdout, line)):
        yield


class FractionalSuccessEvalCallback(EvalCallback):
    """:class:`~stable_baselines3.common.callbacks.EvalCallback` that also records the episodes' fractional success
    and keeps the best model by it.

    The property envs put ``info["episode_fractional_success"]`` (mean fractional success over the
    episode's last 20 steps) and ``info["is_success"]`` on the last step of every episode. At every
    evaluation this callback

    - adds ``fractional_success`` (one row of per-episode FSRs per evaluation, like ``results``) to
      ``evaluations.npz``, beside SB3's ``results``, ``ep_lengths`` and ``successes`` (``is_success``),
      so that ``python -m rl_zoo3.plots.all_plots -k fractional_success`` (or ``-k successes``) plots it;
    - logs ``eval/fractional_success`` (and SB3 logs ``eval/success_rate``);
    - saves ``best_model.zip`` when the mean FSR beats the best so far (the reward when the env
      reports no FSR), and only then calls ``callback_on_new_best``; it prints "New best mean fractional
      success!" then (verbose >= 1), and SB3's "New best mean reward!", which follows the reward, is not printed.

    It takes :class:`~stable_baselines3.common.callbacks.EvalCallback`'s arguments. :attr:`best_score` is
    the best mean FSR so far (the best mean reward for envs without FSR).
    """

    def __init__(
        self,
        eval_env: Any,
        callback_on_new_best: BaseCallback | None = None,
        best_model_save_path: str | None = None,
        **kwargs: Any,
    ):
        # SB3's _on_step keeps the best model by reward: it gets neither the path nor the
        # callback, and this class does both by FSR after each evaluation
        super().__init__(eval_env, **kwargs)
        self.fsr_best_model_save_path = best_model_save_path
        self.fsr_callback_on_new_best = callback_on_new_best
        if callback_on_new_best is not None:
            callback_on_new_best.parent = self
        self._fsr_buffer: list[float] = []
        self.evaluations_fractional_success: list[list[float]] = []
        self.best_score = -np.inf
        self.last_mean_fractional_success: float | None = None

    def _init_callback(self) -> None:
        super()._init_callback()
        if self.fsr_best_model_save_path is not None:
            os.makedirs(self.fsr_best_model_save_path, exist_ok=True)
        if self.fsr_callback_on_new_best is not None:
            self.fsr_callback_on_new_best.init_callback(self.model)

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        super()._log_success_callback(locals_, globals_)
        if not locals_["done"]:
            return
        fsr = locals_["info"].get(EPISODE_FSR_KEY)
        if fsr is None:
            return
        self._fsr_buffer.append(float(fsr))
        if len(self._fsr_buffer) == self.n_eval_episodes:
            # the last episode of this evaluation (evaluate_policy calls back for counted episodes
            # only): record now, so that the logger dump at the end of SB3's evaluation carries it
            self.logger.record("eval/fractional_success", float(np.mean(self._fsr_buffer)))

    def _on_step(self) -> bool:
        evaluating = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if evaluating:
            self._fsr_buffer = []
        # SB3 writes evaluations.npz in place (np.savez on the final name: an interrupt mid-write leaves a
        # truncated file); it writes a scratch copy here, and the file itself is replaced atomically below.
        log_path = self.log_path
        if evaluating and log_path is not None:
            self.log_path = log_path + SB3_SCRATCH_SUFFIX
        try:
            # SB3 prints "New best mean reward!" by reward; the best model here is kept by FSR, and this class says so
            with _dropped_stdout_line(SB3_NEW_BEST_LINE):
                continue_training = super()._on_step()
        finally:
            self.log_path = log_path
            if evaluating and log_path is not None:
                Path(log_path + SB3_SCRATCH_SUFFIX + ".npz").unlink(missing_ok=True)
        if not evaluating:
            return continue_training

        if self._fsr_buffer:
            score = float(np.mean(self._fsr_buffer))
            self.last_mean_fractional_success = score
            self.evaluations_fractional_success.append(list(self._fsr_buffer))
        else:
            score = self.last_mean_reward
        if self.log_path is not None:
            self._save_evaluations()
        if self._fsr_buffer and self.verbose >= 1:
            print(f"Mean fractional success: {score:.2f}")
        if score > self.best_score:
            if self.verbose >= 1:
                print("New best mean fractional success!" if self._fsr_buffer else "New best mean reward!")
            if self.fsr_best_model_save_path is not None:
                # Atomically: an interrupt mid-write must not destroy the best model so far.
                save_atomically(self.model, os.path.join(self.fsr_best_model_save_path, "best_model"))
            self.best_score = score
            if self.fsr_callback_on_new_best is not None:
                continue_training = self.fsr_callback_on_new_best.on_step() and continue_training
        return continue_training

    def _save_evaluations(self) -> None:
        """``evaluations.npz`` as SB3 writes it, plus ``fractional_success`` (when the env reports it),
        replaced atomically: an interrupt mid-write leaves the previous evaluations readable."""
        assert self.log_path is not None
        extra: dict[str, Any] = {}
        if self.evaluations_fractional_success:
            extra["fractional_success"] = self.evaluations_fractional_success
        if self.evaluations_successes:
            extra["successes"] = self.evaluations_successes
        # np.savez appends ".npz" to a name without it, as SB3's log_path is; a file object is written as given.
        with atomic_path(self.log_path + ".npz") as tmp, open(tmp, "wb") as f:
            np.savez(
                f,
                timesteps=self.evaluations_timesteps,
                results=self.evaluations_results,
                ep_lengths=self.evaluations_length,
                **extra,
            )
