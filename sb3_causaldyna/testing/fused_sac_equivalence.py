"""The fused SAC update against SB3's ``SAC.train``, on any device: from identical weights, batches and
noise, the same number of updates must give the same parameters within float tolerance.

One implementation for ``tests/test_fast_update.py`` (on the CPU) and ``benchmarks/gpu_check.py`` (on CUDA).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_causaldyna.common.fused_sac.adam import set_optimizer_impl
from sb3_causaldyna.common.fused_sac.update import fast_path_supported, fused_sac_train
from sb3_causaldyna.common.matmul import matmul_backend_context

OBS_DIM, ACT_DIM, BATCH = 12, 4, 64


class _ZeroEnv(gym.Env):
    """A constant env: only its spaces matter (the updates run on given batches)."""

    observation_space = spaces.Box(-5, 5, (OBS_DIM,), np.float32)
    action_space = spaces.Box(-1, 1, (ACT_DIM,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(OBS_DIM, np.float32), {}

    def step(self, action):
        return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}


def small_sac(
    ent_coef: str | float = "auto", target_update_interval: int = 1, seed: int = 0, device: th.device | str = "cpu"
) -> SAC:
    """An SB3 SAC with 2 x 64 networks on a constant env, logging nowhere."""
    model = SAC(
        "MlpPolicy",
        _ZeroEnv(),
        learning_rate=1e-3,
        batch_size=BATCH,
        ent_coef=ent_coef,
        target_update_interval=target_update_interval,
        policy_kwargs={"net_arch": [64, 64]},
        seed=seed,
        device=device,
    )
    model.set_logger(configure(None, [""]))
    return model


def random_batches(n: int, nstep: bool, seed: int = 1, device: th.device | str = "cpu") -> list[ReplayBufferSamples]:
    """``n`` random batches (drawn on the CPU, then moved: the same data on every device); ``nstep``
    adds n-step ``discounts``."""
    g = th.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        disc = None
        if nstep:
            disc = 0.99 ** th.randint(1, 4, (BATCH, 1), generator=g).float()
        batch = ReplayBufferSamples(
            th.randn(BATCH, OBS_DIM, generator=g),
            th.rand(BATCH, ACT_DIM, generator=g) * 2 - 1,
            th.randn(BATCH, OBS_DIM, generator=g),
            (th.rand(BATCH, 1, generator=g) < 0.05).float(),
            th.randn(BATCH, 1, generator=g),
            disc,
        )
        out.append(ReplayBufferSamples(*(None if t is None else t.to(device) for t in batch)))
    return out


class ListBuffer:
    """Stands in for ``replay_buffer``: ``sample()`` returns the given batches in order."""

    def __init__(self, batches: list[ReplayBufferSamples]):
        self.batches, self.i = batches, 0

    def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:
        self.i += 1
        return self.batches[self.i - 1]


def sac_parameters(model: SAC) -> dict[str, th.Tensor]:
    """Copies of the policy's state dict and the entropy coefficient's log."""
    params = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    if model.log_ent_coef is not None:
        params["log_ent_coef"] = model.log_ent_coef.detach().clone()
    return params


@dataclass
class Equivalence:
    """How far the fused update ended from SB3's."""

    #: Largest absolute parameter difference fused vs SB3.
    max_abs_diff: float
    #: Largest absolute change of a parameter over the updates (the updates must move them).
    moved: float
    #: ``_n_updates`` of the SB3 and the fused model.
    n_updates: tuple[int, int]
    #: Parameters outside the tolerance, with ``assert_close``'s message.
    mismatches: dict[str, str] = field(default_factory=dict)
    #: Devices of all parameters and optimiser states of both models after the updates.
    devices: set[str] = field(default_factory=set)

    @property
    def ok(self) -> bool:
        return not self.mismatches and self.moved > 1e-2 and self.n_updates[0] == self.n_updates[1]


def _optimizer_devices(model: SAC) -> set[str]:
    opts = [model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer]
    found = {str(p.device) for p in model.policy.parameters()}
    for opt in opts:
        if opt is not None:
            found |= {str(v.device) for st in opt.state.values() for k, v in st.items() if k != "step"}
    return found


def compare_with_sb3(
    ent_coef: str | float = "auto",
    target_update_interval: int = 1,
    nstep: bool = False,
    optimizer_impl: str = "fused",
    device: th.device | str = "cpu",
    n_calls: int = 20,
    steps_per_call: int = 5,
    sb3_calls_first: int = 0,
    rtol: float = 1e-4,
    atol: float = 1e-5,
    matmul_backend: str = "default",
) -> Equivalence:
    """Run ``n_calls`` train() calls of ``steps_per_call`` updates with SB3's ``SAC.train`` on one
    model and :func:`fused_sac_train` on an identical copy (same batches, same noise), and compare.

    :param ent_coef: SAC's ``ent_coef`` (``"auto"``, ``"auto_<init>"`` or a number).
    :param target_update_interval: SAC's ``target_update_interval`` (the index is local to a call).
    :param nstep: batches with n-step ``discounts``.
    :param optimizer_impl: the fused copy's Adam kernels (see :func:`set_optimizer_impl`).
    :param device: torch device of both models and the batches.
    :param n_calls: train() calls.
    :param steps_per_call: gradient steps per call.
    :param sb3_calls_first: the copy's first calls also go through ``SAC.train`` with SB3's default
        Adam, before it switches to ``optimizer_impl`` and the fused update: the optimiser state it
        then steps was created by the default kernel (on CUDA: step counters on the CPU).
    :param rtol: relative tolerance.
    :param atol: absolute tolerance.
    :param matmul_backend: the fused copy's float32 matrix library (``MBPO``'s ``matmul_backend``); SB3's runs
        on torch's default.
    """
    if not 0 <= sb3_calls_first < n_calls:
        raise ValueError(f"sb3_calls_first={sb3_calls_first!r} must be in [0, n_calls={n_calls}): the fused update must run")
    ref = small_sac(ent_coef, target_update_interval, device=device)
    fast = copy.deepcopy(ref)
    fast.set_logger(ref.logger)
    if not fast_path_supported(fast)[0]:
        raise ValueError(f"the fused update does not support this model: {fast_path_supported(fast)[1]}")
    optimizers = [fast.actor.optimizer, fast.critic.optimizer, fast.ent_coef_optimizer]
    batches = random_batches(n_calls * steps_per_call, nstep, device=device)
    before = sac_parameters(ref)
    if any(not th.equal(before[k], v) for k, v in sac_parameters(fast).items()):
        raise RuntimeError("the copy does not start from the reference's parameters")

    ref.replay_buffer = ListBuffer(batches)
    th.manual_seed(7)  # every device's generator
    for _ in range(n_calls):
        SAC.train(ref, steps_per_call, BATCH)
    fast.replay_buffer = ListBuffer(batches[: sb3_calls_first * steps_per_call])
    th.manual_seed(7)
    for call in range(n_calls):
        if call < sb3_calls_first:
            SAC.train(fast, steps_per_call, BATCH)
            continue
        if call == sb3_calls_first:
            set_optimizer_impl(optimizers, optimizer_impl)
        with matmul_backend_context(matmul_backend):
            fused_sac_train(fast, steps_per_call, BATCH, batches=batches[steps_per_call * call : steps_per_call * (call + 1)])
    a, b = sac_parameters(ref), sac_parameters(fast)
    result = Equivalence(
        max_abs_diff=max(float((a[k] - b[k]).abs().max()) for k in a),
        moved=max(float((a[k] - before[k]).abs().max()) for k in a),
        n_updates=(ref._n_updates, fast._n_updates),
        devices=_optimizer_devices(ref) | _optimizer_devices(fast),
    )
    for key in a:
        try:
            th.testing.assert_close(b[key], a[key], rtol=rtol, atol=atol)
        except AssertionError as exc:
            result.mismatches[key] = str(exc)
    return result


#: The cases ``tests/test_fast_update.py`` and ``benchmarks/gpu_check.py`` check:
#: ``(ent_coef, target_update_interval, nstep, optimizer_impl, sb3_calls_first)``.
CASES: list[tuple[str | float, int, bool, str, int]] = [
    ("auto", 1, False, "default", 0),
    ("auto", 1, False, "fused", 0),
    (0.1, 1, False, "default", 0),
    (0.1, 1, False, "fused", 0),
    ("auto_0.5", 2, True, "fused", 0),
    ("auto", 1, False, "fused", 4),
]


__all__ = ["BATCH", "CASES", "Equivalence", "ListBuffer", "compare_with_sb3", "random_batches", "sac_parameters", "small_sac"]
