"""``matmul_backend="onednn"``: float32 matrix products on oneDNN, at float32 accuracy, only inside ``train()``,
refused where it would reduce precision or cannot apply."""

import contextlib

import pytest
import torch as th
from conftest import learned, tiny

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common import matmul
from sb3_causaldyna.common.dynamics.ensemble import ProbabilisticEnsemble
from sb3_causaldyna.common.matmul import (
    check_onednn_float32,
    matmul_backend_context,
    probe_relative_error,
    validate_matmul_backend,
)
from sb3_causaldyna.testing.fused_sac_equivalence import compare_with_sb3

th.set_num_threads(1)

UNAVAILABLE = check_onednn_float32()
needs_onednn = pytest.mark.skipif(UNAVAILABLE is not None, reason=f"oneDNN float32 products: {UNAVAILABLE}")


def _flag() -> str:
    return th.backends.mkldnn.matmul.fp32_precision


def test_the_probe_tells_float32_from_bfloat16_products():
    # The rule that refuses the option must be able to fail: bfloat16 products err 100x above its limit.
    assert probe_relative_error(contextlib.nullcontext) < matmul._PROBE_TOLERANCE / 10
    assert probe_relative_error(lambda: th.autocast("cpu", dtype=th.bfloat16)) > matmul._PROBE_TOLERANCE * 10


@needs_onednn
def test_onednn_products_are_float32_accurate_and_the_flag_is_restored():
    before = _flag()
    assert probe_relative_error(matmul._allow_onednn) < matmul._PROBE_TOLERANCE
    with pytest.raises(RuntimeError, match="inside"), matmul_backend_context("onednn"):
        assert _flag() == "bf16"
        raise RuntimeError("inside")
    assert _flag() == before
    with matmul_backend_context("default"):
        assert _flag() == before


@pytest.mark.parametrize(
    "value, device, message",
    [
        ("mkl", "cpu", r"matmul_backend='mkl' must be one of \['default', 'onednn'\]"),
        ("onednn", "cuda", r"matmul_backend='onednn' chooses the CPU's matrix library; the model's device is 'cuda'"),
    ],
)
def test_bad_values_and_devices_are_refused(value, device, message):
    with pytest.raises(ValueError, match=message):
        validate_matmul_backend(value, device)
    if value == "mkl":  # the constructor names it before SB3 builds anything
        with pytest.raises(ValueError, match=message):
            tiny(matmul_backend=value)


def test_refused_where_onednn_would_round_to_bfloat16_and_a_saved_model_loads_with_default(monkeypatch, tmp_path):
    model = tiny(MBPO, matmul_backend="onednn") if UNAVAILABLE is None else None
    reason = "oneDNN rounds float32 products to bfloat16 on this CPU (simulated)"
    monkeypatch.setattr(matmul, "check_onednn_float32", lambda: reason)
    with pytest.raises(ValueError, match=r"matmul_backend='onednn' is not available here: .*\(simulated\)"):
        tiny(matmul_backend="onednn")
    if model is not None:  # saved where it holds, loaded where it does not: refused, unless overridden
        model.save(tmp_path / "m.zip")
        with pytest.raises(ValueError, match=r"load\(path, matmul_backend='default'\)"):
            MBPO.load(tmp_path / "m.zip")
        assert MBPO.load(tmp_path / "m.zip", matmul_backend="default").matmul_backend == "default"


@needs_onednn
def test_fused_update_on_onednn_matches_sb3_default():
    result = compare_with_sb3("auto", 1, False, "fused", matmul_backend="onednn")
    assert result.moved > 1e-2 and result.ok, result.mismatches
    assert result.max_abs_diff > 0  # a different library did the products (equal within float tolerance only)


@needs_onednn
def test_ensemble_gradients_on_onednn_match_the_default():
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(20, 12, n_members=7, net_arch=(200, 200, 200))
    x, y = th.randn(7, 256, 20), th.randn(7, 256, 12)

    def gradients() -> list[th.Tensor]:
        ens.zero_grad()
        ens.nll_loss(x, y).backward()
        return [p.grad.clone() for p in ens.parameters()]

    default = gradients()
    with matmul_backend_context("onednn"):
        onednn = gradients()
    for a, b in zip(default, onednn, strict=True):
        th.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


@needs_onednn
def test_train_runs_the_refit_and_the_updates_on_onednn_and_nothing_else(monkeypatch):
    seen = {"refit": set(), "update": set()}
    model = tiny(matmul_backend="onednn", seed=1)
    refit, update = type(model).refit_and_rollout, type(model)._uses_fused_update

    def recording_refit(self):
        seen["refit"].add(_flag())
        return refit(self)

    def recording_update(self):
        seen["update"].add(_flag())
        return update(self)

    monkeypatch.setattr(CausalDyna, "refit_and_rollout", recording_refit)
    monkeypatch.setattr(CausalDyna, "_uses_fused_update", recording_update)
    before = _flag()
    learned(model, 450)
    assert seen == {"refit": {"bf16"}, "update": {"bf16"}}
    assert _flag() == before  # nothing outside train()


def test_the_library_benchmark_runs_each_row_and_its_record_names_the_command(monkeypatch, tmp_path):
    from benchmark_scripts import load_benchmark

    bench = load_benchmark("matmul_backends")
    cases = bench.torch_cases()
    assert {"SAC MLP fwd+bwd", "ensemble baddbmm fwd+bwd", "mm 256 x 256 x 256"} <= set(cases)
    assert bench.other_cases()["numpy"].keys() == {k for k in cases if k.startswith("mm ")}
    monkeypatch.setattr("sys.argv", ["matmul_backends.py", "--reps", "1", "--calls", "1", "--out", str(tmp_path / "m")])
    bench.main()
    text = (tmp_path / "m.md").read_text()
    assert "- command: `python benchmarks/matmul_backends.py --reps 1 --calls 1 --out" in text
    assert ("torch onednn" in text) == (UNAVAILABLE is None)  # the column, where oneDNN holds


class _FlagProbe(matmul.BaseCallback):
    """Records torch's switch at every env step of the collection."""

    def __init__(self):
        super().__init__()
        self.during_collection: set[str] = set()

    def _on_step(self) -> bool:
        self.during_collection.add(_flag())
        return True


@needs_onednn
def test_the_callback_puts_sb3_sacs_train_on_onednn_and_nothing_else(monkeypatch):
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "Pendulum-v1", learning_starts=20, batch_size=16, policy_kwargs={"net_arch": [8]}, seed=0)
    during_train = []
    original = SAC.train

    def train(self, gradient_steps, batch_size=64):
        during_train.append(_flag())
        return original(self, gradient_steps, batch_size)

    monkeypatch.setattr(SAC, "train", train)
    before, probe = _flag(), _FlagProbe()
    model.learn(60, callback=[matmul.MatmulBackendCallback("onednn"), probe])
    assert len(during_train) == 40 and set(during_train) == {"bf16"}  # every train() call, on oneDNN
    assert probe.during_collection == {before}  # acting and the callbacks' steps keep torch's default
    assert _flag() == before  # and so does everything after learn()
    # A learn() that raises ends no training: restore() gives the switch back (the runner calls it).
    callback = matmul.MatmulBackendCallback("onednn")
    monkeypatch.setattr(SAC, "train", lambda self, *a, **k: (_ for _ in ()).throw(RuntimeError("boom")))
    with pytest.raises(RuntimeError, match="boom"):
        model.learn(30, callback=callback, reset_num_timesteps=False)
    assert _flag() == "bf16"
    callback.restore()
    assert _flag() == before


def test_the_callback_refuses_what_matmul_backend_refuses(monkeypatch):
    from stable_baselines3 import SAC

    with pytest.raises(ValueError, match="matmul_backend='mkl'"):
        matmul.MatmulBackendCallback("mkl")
    monkeypatch.setattr(matmul, "check_onednn_float32", lambda: "a probe error of 1e-3")
    model = SAC("MlpPolicy", "Pendulum-v1", learning_starts=5, policy_kwargs={"net_arch": [8]})
    with pytest.raises(ValueError, match="matmul_backend='onednn' is not available here: a probe error"):
        model.learn(10, callback=matmul.MatmulBackendCallback("onednn"))


@needs_onednn
@pytest.mark.parametrize("algo", ["PPO", "TD3"])
def test_the_callback_works_for_other_sb3_algorithms_too(algo, monkeypatch):
    """On-policy (PPO) and other off-policy (TD3) learn() loops also call train() between a rollout's end and the next
    rollout's start: the callback puts exactly their train() on oneDNN."""
    import stable_baselines3 as sb3

    cls = getattr(sb3, algo)
    kwargs = {"n_steps": 32, "batch_size": 16, "n_epochs": 1} if algo == "PPO" else {"learning_starts": 20, "batch_size": 16}
    model = cls("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}, seed=0, **kwargs)
    during_train, original = [], cls.train

    def train(self, *args, **kw):
        during_train.append(_flag())
        return original(self, *args, **kw)

    monkeypatch.setattr(cls, "train", train)
    before, probe = _flag(), _FlagProbe()
    model.learn(64, callback=[matmul.MatmulBackendCallback("onednn"), probe])
    assert during_train and set(during_train) == {"bf16"}
    assert probe.during_collection == {before} and _flag() == before
