"""``benchmarks/gemm_floor.py``: its FLOP count, its phase clock, its product log and a short end-to-end run on
PuckMass (the timed floor on the paper's task is a benchmark, ``results/benchmarks/gemm_floor.md``)."""

import json
import time

import pytest
import torch as th
from benchmark_scripts import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("gemm_floor")


def _signature(t: th.Tensor) -> tuple:
    return tuple(t.shape), t.stride(), str(t.dtype)


def test_flops_of_each_product_kind(bench):
    a, b, bias = th.randn(4, 3), th.randn(3, 5), th.randn(5)
    ba, bb = th.randn(2, 4, 3), th.randn(2, 3, 5)
    assert bench.product_flops("aten.mm.default", (_signature(a), _signature(b))) == 2 * 4 * 3 * 5
    assert bench.product_flops("aten.addmm.default", (_signature(bias), _signature(a), _signature(b))) == 2 * 4 * 3 * 5
    assert bench.product_flops("aten.bmm.default", (_signature(ba), _signature(bb))) == 2 * 2 * 4 * 3 * 5
    bbias = th.randn(2, 1, 5)
    assert bench.product_flops("aten.baddbmm.default", (_signature(bbias), _signature(ba), _signature(bb))) == 2 * 2 * 4 * 3 * 5


def test_operands_take_the_recorded_strides_even_broadcast_ones(bench):
    bias = th.randn(5).expand(4, 5)  # stride 0 along the rows, as a broadcast bias
    made = bench._operand(tuple(bias.shape), bias.stride(), th.float32)
    assert made.shape == bias.shape and made.stride() == (0, 1)
    transposed = th.randn(6, 3).t()
    made = bench._operand(tuple(transposed.shape), transposed.stride(), th.float32)
    assert made.stride() == transposed.stride()
    assert (
        bench.replay_seconds(
            "aten.addmm.default", (_signature(bias), _signature(th.randn(4, 3)), _signature(th.randn(3, 5))), "none", 2, 2
        )
        > 0
    )


def test_the_clock_times_phases_exclusively_and_the_log_files_products_under_them(bench):
    clock = bench.PhaseClock()

    def inner():
        time.sleep(0.05)
        return th.randn(8, 4) @ th.randn(4, 2)

    def outer():
        th.randn(8, 4).mm(th.randn(4, 3))
        nested = clock.wrap("model fit", inner)
        return nested()

    wrapped = clock.wrap("SAC updates", outer)
    clock.reset()
    wrapped()
    clock.stop()
    assert clock.seconds["model fit"] >= 0.05
    assert clock.seconds["SAC updates"] < 0.05  # the nested sleep is not the outer phase's
    log = bench.MatrixProductLog(clock)
    with log:
        wrapped()
    phases = {key[0]: key for key in log.products}
    assert set(phases) == {"SAC updates", "model fit"}
    assert phases["model fit"][2][0][0] == (8, 4) and phases["SAC updates"][2][1][0] == (4, 3)
    assert log.ops["SAC updates"] > 1  # the randn calls are counted too
    assert set(log.product_seconds) == {"SAC updates", "model fit"} and all(v > 0 for v in log.product_seconds.values())
    assert log.product_seconds["model fit"] < 0.05  # the product, not the sleep beside it


def test_end_to_end_on_the_puck(bench, tmp_path):
    reference = tmp_path / "vs_sbx.json"
    reference.write_text(json.dumps({"date": "x", "table": [
        {"variant": "sbx", "env_steps_per_s": 40.0}, {"variant": "causaldyna-onednn", "env_steps_per_s": 20.0}]}))  # fmt: skip
    out = tmp_path / "floor"
    argv = ["--env", "PuckMass-v0", "--warm-steps", "500", "--matmul-backend", "default", "--inner", "1", "--reps", "1", "--cycles", "2",
            "--reference", str(reference), "--out", str(out)]  # fmt: skip
    assert bench.main(argv) == 0
    result = json.loads(out.with_suffix(".json").read_text())
    phases = result["phases"]
    for name in ("SAC updates", "model fit", "rollouts"):
        assert phases[name]["matrix_products_per_env_step"] > 0 and phases[name]["floor_ms_per_env_step"] > 0
    # two gradient steps per env step of the entry, each with more than a dozen products
    assert phases["SAC updates"]["matrix_products_per_env_step"] > 24
    assert 0 < result["floor_ms_per_env_step"] < result["measured_ms_per_env_step"]
    # products timed in place: each cycle's, below its measured step; the medians of the two cycles
    assert len(result["in_situ_ms_per_env_step_each_cycle"]) == len(result["measured_ms_per_env_step_each_cycle"]) == 2
    assert 0 < result["in_situ_ms_per_env_step"] < result["measured_ms_per_env_step"]
    assert all(phases[p]["in_situ_ms_per_env_step"] > 0 for p in ("SAC updates", "model fit", "rollouts"))
    assert result["best_library_floor_ms_per_env_step"] <= result["floor_ms_per_env_step"]
    assert result["reference"]["reference_ms_per_env_step"] == pytest.approx(25.0)
    text = out.with_suffix(".md").read_text()
    assert "x sbx's whole env step" in text and "aten." in text and "products in place" in text
    with pytest.raises(SystemExit, match="a multiple of model_train_freq"):
        bench.main(["--env", "PuckMass-v0", "--warm-steps", "510", "--out", str(out)])
