"""Learning curves of FSR on the training and the test distribution, as an SB3 callback."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import pandas as pd
from stable_baselines3.common.callbacks import BaseCallback

from sb3_causaldyna.common.atomic import atomic_path
from sb3_causaldyna.common.checks import check_int
from sb3_causaldyna.evaluation.experimental_protocols import check_protocol, infer_protocol, learning_curve_plan
from sb3_causaldyna.evaluation.fractional_success import LAST_N_STEPS, evaluate_plan_details

EnvSource = str | Callable[[], gym.Env] | gym.Env


def make_eval_env(source: EnvSource, env_kwargs: Mapping[str, Any] | None = None) -> gym.Env:
    """A single evaluation env from an env id (with ``env_kwargs``), a factory, or an env instance."""
    if isinstance(source, gym.Env):
        return source
    if isinstance(source, str):
        return gym.make(source, **dict(env_kwargs or {}))
    if callable(source):
        return source()
    raise TypeError(f"eval_env={source!r}: expected an env id, a factory or a gym.Env")


def write_csv_atomic(path: str | os.PathLike, frame: pd.DataFrame) -> None:
    """Write a DataFrame as CSV through a temporary file and ``os.replace``: a kill mid-write keeps the old file."""
    with atomic_path(path) as tmp:
        frame.to_csv(tmp, index=False)


class FractionalSuccessCallback(BaseCallback):
    """Evaluate the FSR every ``eval_freq`` env steps on the training and on the test distribution.

    What is evaluated is decided by the protocol (see
    :func:`~sb3_causaldyna.evaluation.experimental_protocols.learning_curve_plan`):

    - ``"ood"``: ``fsr_train`` (training distribution) and ``fsr_test`` (``test_distributions``, the unseen range);
    - ``"unbalanced"``: ``fsr_train``, ``fsr_head``, ``fsr_tail`` and ``fsr_all`` (all values equally weighted).

    Each group is logged as ``eval/<group>`` (e.g. ``eval/fsr_train``), appended to :attr:`curve`
    (a list of dicts with ``timesteps`` and one ``fsr_<group>`` per group) and, if ``csv_path`` is
    given, the whole curve is rewritten there after every evaluation. So that progress shows before
    the FSR moves, each point also records the mean episode return (``return_<group>``, logged for
    every group) and, for envs that report them (``info["episode_reward_terms"]``), the mean episode
    sum of each reward term (``reward_<term>_<group>``); the curve keeps those of the ``train`` group.

    Evaluations happen at the first step at or after every multiple of ``eval_freq`` (exactly at
    the multiple with one env), plus once before training when the curve is empty, so a curve starts
    at the untrained policy (what AUCRatio needs). To continue a curve after a resume, pass the rows
    so far as ``curve``: the next evaluation is then the next multiple of ``eval_freq`` after its last row.

    :param eval_env: env id (made with ``gym.make(eval_env, **env_kwargs)``), factory or env. It must
        be a separate env from the training one.
    :param eval_freq: env steps between evaluations.
    :param n_episodes: episodes per value (finite distributions) or draws (continuous ones) per group.
    :param protocol: ``"ood"`` or ``"unbalanced"`` (default: read from the env's preset).
    :param property_name: the varied property (default: the one in ``test_distributions``).
    :param env_kwargs: kwargs of ``gym.make`` when ``eval_env`` is an id.
    :param deterministic: deterministic actions.
    :param seed: seed of the evaluation episodes and of the draws from continuous distributions
        (the same at every evaluation, so points differ only by the policy).
    :param csv_path: where to write the curve (``None``: memory only).
    :param curve: rows of a curve to continue.
    :param evaluate_at_start: evaluate before the first step when ``curve`` is empty.
    :param last_n: steps averaged at the end of each episode.
    :param verbose: 1 prints each evaluation.
    """

    def __init__(
        self,
        eval_env: EnvSource,
        eval_freq: int,
        n_episodes: int = 10,
        protocol: str | None = None,
        property_name: str | None = None,
        env_kwargs: Mapping[str, Any] | None = None,
        deterministic: bool = True,
        seed: int = 0,
        csv_path: str | os.PathLike | None = None,
        curve: Sequence[Mapping[str, Any]] | None = None,
        evaluate_at_start: bool = True,
        last_n: int = LAST_N_STEPS,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        check_int("eval_freq", eval_freq, 1)
        check_int("last_n", last_n, 1)
        self.eval_env = make_eval_env(eval_env, env_kwargs)
        self.eval_freq = int(eval_freq)
        self.protocol = check_protocol(protocol) if protocol is not None else infer_protocol(self.eval_env, property_name)
        self.plan = learning_curve_plan(self.eval_env, self.protocol, n_episodes, property_name, seed)
        self.deterministic = deterministic
        self.seed = seed
        self.csv_path = csv_path
        self.curve: list[dict[str, Any]] = [dict(row) for row in (curve or [])]
        self.evaluate_at_start = evaluate_at_start
        self.last_n = last_n

    @property
    def columns(self) -> list[str]:
        """Curve columns holding FSR, e.g. ``["fsr_train", "fsr_test"]``."""
        return [f"fsr_{group}" for group in self.plan.groups]

    @property
    def next_eval_step(self) -> int:
        """The multiple of ``eval_freq`` at which the next evaluation happens."""
        last = int(self.curve[-1]["timesteps"]) if self.curve else 0
        return (last // self.eval_freq + 1) * self.eval_freq

    def _on_training_start(self) -> None:
        if self.evaluate_at_start and not self.curve:
            self.evaluate(self.model.num_timesteps)

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_eval_step:
            self.evaluate(self.num_timesteps)
        return True

    def evaluate(self, timesteps: int) -> dict[str, Any]:
        """Evaluate the current policy now, record it at ``timesteps`` and return the new curve row."""
        start = time.perf_counter()
        details = evaluate_plan_details(self.model, self.eval_env, self.plan, self.deterministic, self.seed, self.last_n)
        fsr = details["fsr"]
        row = {"timesteps": int(timesteps), **{f"fsr_{g}": v for g, v in fsr.items()}, "eval_time_s": time.perf_counter() - start}
        for measure in (m for m in details if m != "fsr"):
            row[f"{measure}_train"] = details[measure]["train"]
        self.curve.append(row)
        for measure, groups in details.items():
            for group, value in groups.items():
                self.logger.record(f"eval/{measure}_{group}", value)
        self.logger.record("time/total_timesteps", int(timesteps), exclude="tensorboard")
        self.logger.dump(int(timesteps))
        if self.verbose >= 1:
            print(f"Eval num_timesteps={timesteps}: " + ", ".join(f"fsr_{g}={v:.3f}" for g, v in fsr.items()))
        if self.csv_path is not None:
            write_csv_atomic(self.csv_path, self.curve_frame())
        return row

    def curve_frame(self) -> pd.DataFrame:
        """The curve so far as a DataFrame: ``timesteps``, the FSR columns, ``eval_time_s``, then the
        return and reward-term columns (absent from rows of curves written before they existed)."""
        extra = list(dict.fromkeys(k for row in self.curve for k in row if k.startswith(("return_", "reward_"))))
        return pd.DataFrame(self.curve, columns=["timesteps", *self.columns, "eval_time_s", *extra])
