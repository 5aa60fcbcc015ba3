"""Which library computes the float32 matrix products on the CPU (``matmul_backend``).

PyTorch's CPU wheels hand float32 ``mm``/``addmm``/``bmm`` to Intel MKL. On AMD CPUs MKL takes its
AVX2 code path even where the core has AVX-512, so a 256 x 256 x 256 product runs at about half of
what the core can do; oneDNN, which the same wheels carry, has AVX-512 kernels that run on any
x86 CPU that has the instructions (``results/benchmarks/matmul_backend.md``: 1.6-2.1x on the SAC
networks' and the ensemble's forward and backward, AVX-512 AMD EPYC). Torch routes float32 products
to oneDNN only when oneDNN is *allowed* to round them to bfloat16
(``torch.backends.mkldnn.matmul.fp32_precision = "bf16"``). On this project's AVX-512 AMD EPYC, which has
no bfloat16 matrix unit (AMX), oneDNN kept float32 (relative error 7.7e-7 on the probe against MKL's 3.6e-7);
a CPU with AMX may round. So :func:`check_onednn_float32` measures it on a probe that bfloat16 rounding
cannot pass, and ``matmul_backend="onednn"`` is refused where it fails, not silently reduced.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator

import torch as th
from stable_baselines3.common.callbacks import BaseCallback

#: Allowed values of ``matmul_backend``.
MATMUL_BACKENDS = ("default", "onednn")

# Largest error allowed on the probe, relative to its largest value: float32 products err by ~1e-6
# there (MKL and oneDNN alike, AVX-512 AMD EPYC), products of bfloat16-rounded inputs by ~1e-3.
_PROBE_TOLERANCE = 1e-5


def _flag():
    """torch's switch, or None where this torch has none."""
    matmul = getattr(getattr(th.backends, "mkldnn", None), "matmul", None)
    return matmul if matmul is not None and hasattr(matmul, "fp32_precision") else None


@contextlib.contextmanager
def _allow_onednn() -> Iterator[None]:
    flag = _flag()
    previous = flag.fp32_precision
    flag.fp32_precision = "bf16"
    try:
        yield
    finally:
        flag.fp32_precision = previous


def probe_relative_error(context: Callable[[], contextlib.AbstractContextManager]) -> float:
    """Largest error of float32 products computed inside ``context()`` against float64, relative to the
    largest value, over the shapes the package multiplies (a batch of one, the SAC networks' 256-wide
    layers, the ensemble's batched products), forward and backward, on inputs with detail below
    bfloat16's resolution."""
    generator = th.Generator().manual_seed(0)
    worst = 0.0
    for lead, (m, k, n) in (((), (1, 65, 256)), ((), (256, 65, 256)), ((), (256, 256, 256)), ((7,), (256, 64, 200))):
        a = 1.0 + 1e-4 * th.randn(*lead, m, k, generator=generator)
        b = th.randn(*lead, k, n, generator=generator, requires_grad=True)
        with context():
            out = a @ b
            (grad_b,) = th.autograd.grad(out.sum(), b)
        exact = a.double() @ b.detach().double()
        exact_grad = a.double().transpose(-1, -2) @ th.ones_like(exact)
        scale = max(float(exact.abs().max()), float(exact_grad.abs().max()))
        error = max(float((out.detach().double() - exact).abs().max()), float((grad_b.double() - exact_grad).abs().max()))
        worst = max(worst, error / scale)
    return worst


@functools.cache
def check_onednn_float32() -> str | None:
    """None where oneDNN computes float32 products at float32 accuracy on this CPU, else why not."""
    if _flag() is None or not th.backends.mkldnn.is_available():
        return f"this torch ({th.__version__}) has no oneDNN float32 matmul switch (torch.backends.mkldnn.matmul)"
    error = probe_relative_error(_allow_onednn)
    if error > _PROBE_TOLERANCE:
        return (
            f"oneDNN rounds float32 products to bfloat16 on this CPU (relative error {error:.1e} on the probe, "
            f"allowed {_PROBE_TOLERANCE:.0e}): it would reduce precision"
        )
    return None


def check_matmul_backend(matmul_backend: str) -> None:
    """Raise ``ValueError`` naming ``matmul_backend`` if it is not one of :data:`MATMUL_BACKENDS` (the check that
    needs no device, made before SB3 builds anything)."""
    if matmul_backend not in MATMUL_BACKENDS:
        raise ValueError(f"matmul_backend={matmul_backend!r} must be one of {list(MATMUL_BACKENDS)}")


def validate_matmul_backend(matmul_backend: str, device: th.device | str) -> None:
    """Raise ``ValueError`` naming ``matmul_backend`` if it is unknown or cannot hold here."""
    check_matmul_backend(matmul_backend)
    if matmul_backend == "default":
        return
    if th.device(device).type != "cpu":
        raise ValueError(
            f"matmul_backend={matmul_backend!r} chooses the CPU's matrix library; the model's device is "
            f"{th.device(device).type!r} (use 'default' there)"
        )
    reason = check_onednn_float32()
    if reason is not None:
        raise ValueError(
            f"matmul_backend={matmul_backend!r} is not available here: {reason}; use 'default' "
            "(load(path, matmul_backend='default') for a model saved with it)"
        )


def matmul_backend_context(matmul_backend: str) -> contextlib.AbstractContextManager:
    """The block's float32 CPU matrix products run on ``matmul_backend`` (validated beforehand); torch's
    previous setting is restored after it."""
    return _allow_onednn() if matmul_backend == "onednn" else contextlib.nullcontext()


class MatmulBackendCallback(BaseCallback):
    """``matmul_backend`` for an algorithm without the parameter (SB3's ``SAC``): its ``train()`` calls run on
    ``matmul_backend``'s float32 products, as MBPO's and CausalDyna's do with ``matmul_backend=...``.

    SB3's ``learn()`` (off-policy, as SAC's and TD3's, and on-policy, as PPO's) calls ``train()`` between a rollout's
    end and the next rollout's start, so the products are switched there (``on_rollout_end``) and back at the next
    rollout and at the end of training: acting, evaluations in callbacks and everything after ``learn()`` keep
    torch's default. Use it as
    ``SAC(...).learn(n, callback=MatmulBackendCallback("onednn"))``; the experiment runner adds it to SAC cells run
    with ``--hyperparams matmul_backend=onednn``.

    :param matmul_backend: ``"default"`` (nothing changes) or ``"onednn"``; refused as ``matmul_backend=`` is
        (an unknown value at once, one that cannot hold on the model's device when training starts).
    """

    def __init__(self, matmul_backend: str, verbose: int = 0):
        super().__init__(verbose)
        check_matmul_backend(matmul_backend)
        self.matmul_backend = matmul_backend
        self._active: contextlib.ExitStack | None = None

    def _init_callback(self) -> None:
        validate_matmul_backend(self.matmul_backend, self.model.device)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.restore()
        stack = contextlib.ExitStack()
        stack.enter_context(matmul_backend_context(self.matmul_backend))
        self._active = stack

    def _on_rollout_start(self) -> None:
        self.restore()

    def _on_training_end(self) -> None:
        self.restore()

    def restore(self) -> None:
        """Give torch's previous products back now (e.g. after a ``learn()`` that raised, which ends no training)."""
        if self._active is not None:
            self._active.close()
            self._active = None


__all__ = [
    "MATMUL_BACKENDS",
    "MatmulBackendCallback",
    "check_matmul_backend",
    "check_onednn_float32",
    "probe_relative_error",
    "matmul_backend_context",
    "validate_matmul_backend",
]
