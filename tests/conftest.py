"""Shared by the tests: the tiny algorithm settings, and helpers to train and inspect tiny models.

The test modules import the names they use (``from conftest import TINY, learned, tiny``): one copy
of the tiny configurations, as SB3's tests keep one per algorithm.
"""

from __future__ import annotations

import copy
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.hyperparams.schema import TINY_MODEL_BASED, merge_overrides

# A test run started in the background (`nohup ... &`, a script's `&`) inherits SIGINT ignored, and so would every
# process it starts: the Ctrl-C tests need Python's own handler, as a terminal or a CI runner gives it. (An
# ignored SIGINT survives exec; a handler does not, so the processes the tests start get the default again.)
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

th.set_num_threads(1)

#: Tiny model-based settings on PuckMass-v0 (the package's smoke-test settings; copied so a test may edit them).
TINY: dict[str, Any] = copy.deepcopy(TINY_MODEL_BASED)

#: SAC at the same SAC settings.
TINY_SAC: dict[str, Any] = {k: TINY[k] for k in ("learning_starts", "gradient_steps", "batch_size", "policy_kwargs")}

#: The package's algorithms (SAC is SB3's own, the baseline where it applies).
MODEL_BASED = [CausalDyna, MBPO]


@pytest.fixture(autouse=True, scope="session")
def mujoco_log_in_tmp(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path | None]:
    """MuJoCo's warnings go to ``<pytest's tmp folder>/MUJOCO_LOG.TXT``, not to the working directory (the repo root).

    Without a handler MuJoCo prints each warning and appends it to ``MUJOCO_LOG.TXT`` in the working directory
    (``HalfCheetah-v5``'s model warns that ``settotalmass`` is deprecated); with one, it calls the handler instead.
    """
    try:
        import mujoco
    except ImportError:
        yield None
        return
    log = tmp_path_factory.getbasetemp() / "MUJOCO_LOG.TXT"

    def write(text: str) -> None:
        with open(log, "a") as f:
            f.write(f"WARNING: {text}\n")

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(write)
    yield log
    mujoco.set_mju_user_warning(previous)


def tiny(cls: type = CausalDyna, env: Any = "PuckMass-v0", **kwargs: Any) -> Any:
    """A tiny ``cls`` (CausalDyna, MBPO or SAC) on ``env``; ``kwargs`` override the tiny settings."""
    if isinstance(env, str):  # an env object: the constructor's defaults under TINY, not the task's settings
        env = gym.make(env)
    # model_kwargs given here update the tiny ones key by key (as the front-ends' overrides do).
    return cls("MlpPolicy", env, **merge_overrides(TINY_SAC if cls is SAC else TINY, kwargs))


def learned(model: Any, steps: int = 450, reset: bool = True) -> Any:
    """``model`` after ``learn(steps)``, logging nowhere."""
    model.set_logger(configure(None, []))
    model.learn(steps, reset_num_timesteps=reset)
    return model


class BranchRecorder:
    """Records which branch every stored model transition belongs to, refit by refit.

    The model buffer keeps no branch index (the rollout engine hands it to the store); with the
    default ``model_retain_refits=1`` the buffer's rows are the latest refit's transitions in store
    order, so :meth:`latest` lines up with them.
    """

    def __init__(self, model: Any):
        self.model = model
        self.by_refit: dict[int, list[th.Tensor]] = {}
        store = model._store_rollout_step

        def recording(rollout: Any) -> None:
            self.by_refit.setdefault(model.n_model_fits, []).append(rollout.branch.clone())
            store(rollout)

        model._store_rollout_step = recording

    def latest(self) -> th.Tensor:
        """Branch index of every transition of the latest refit, in the order they were stored."""
        return th.cat(self.by_refit[self.model.n_model_fits])

    def close(self) -> None:
        # the instance attribute shadowed the method; a saved model must not pickle the recorder
        self.model.__dict__.pop("_store_rollout_step", None)


@pytest.fixture
def record_branches():
    """``record_branches(model)`` -> a :class:`BranchRecorder` on ``model``, removed after the test."""
    recorders: list[BranchRecorder] = []

    def attach(model: Any) -> BranchRecorder:
        recorders.append(BranchRecorder(model))
        return recorders[-1]

    yield attach
    for recorder in recorders:
        recorder.close()
