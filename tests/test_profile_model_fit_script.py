"""``benchmarks/profile_model_fit.py``'s core on a tiny model: its timings are taken and its equivalence checks
are real (an eager copy gives 0, other minibatches do not); the timed comparison itself is a benchmark."""

import json

import gymnasium as gym
import pytest
import torch as th
from benchmark_scripts import load_benchmark

import sb3_causaldyna_envs  # noqa: F401

TINY = {
    "ensemble_size": 3,
    "n_elites": 2,
    "net_arch": [16, 16],
    "batch_size": 32,
    "epoch_size": 64,
    "property_structure": "linear",
    "property_features": "env",
    "reward_from": "mean",
}


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("profile_model_fit")


@pytest.fixture(scope="module")
def tiny(bench):
    env = gym.make("PushingMass-v0")
    model, optimizer, algo = bench.make_model(env, TINY)
    data = bench.collect(env, 300)
    setup = bench.prepare(model, optimizer, data, dict(algo.model_fit_kwargs(first=False), max_epochs=1), 0)
    return setup, data


def test_the_core_times_both_sides_and_its_checks_are_exact(bench, tiny):
    setup, data = tiny
    before = {k: p.detach().clone() for k, p in setup.model.named_parameters()}
    # 51 rows for 2 elites: the padded last row of the prediction step is exercised too.
    obs, act = data["obs"][:51], data["act"][:51]
    res = bench.measure(setup, obs, act, ("eager",), ("eager",), reps=2, steps=2, rollout_steps=2, check_updates=5)
    for side in ("update", "rollout"):
        row = res[side]["eager"]
        assert len(row["ms_all"]) == 2 and min(row["ms_all"]) > 0 and row["speedup_vs_eager"] == 1.0
    # The eager update against an eager copy on the same minibatches, the step's copy against the package's step.
    assert res["update_equivalence"]["eager"]["max_abs_diff"] == 0.0
    assert res["update_equivalence"]["eager"]["max_abs_param"] > 0
    assert set(res["rollout_equivalence"]["eager"]) == {"next_obs", "valid", "mean_next_obs"}  # env reward: no reward head
    assert all(v == 0 for v in res["rollout_equivalence"]["eager"].values())
    # The timed updates ran on copies: the prepared model is unchanged.
    assert all(th.equal(before[k], p) for k, p in setup.model.named_parameters())


def test_the_checks_see_a_difference(bench, tiny):
    setup, data = tiny
    a, b = bench.copy_setup(setup), bench.copy_setup(setup)
    bench.eager_update(a, 1)(3)
    bench.eager_update(b, 2)(3)  # other minibatches
    assert bench.max_parameter_difference(a.model, b.model)[0] > 1e-6
    pred, obs, act = setup.model.predictor(), data["obs"][:10], data["act"][:10]
    step = bench.predict_with_noise(pred)
    assert bench.rollout_difference(pred, obs, act, lambda o, a_, noise: step(o, a_, noise + 1.0))["next_obs"] > 1e-4


def test_the_script_writes_its_report(bench, tmp_path):
    out = tmp_path / "fit"
    args = ["--fill", "200", "--steps", "2", "--reps", "2", "--rollout-batch", "40", "--rollout-steps", "2"]
    args += ["--check-updates", "3", "--variants", "eager", "--rollout-variants", "eager", "--profile"]
    threads = th.get_num_threads()
    try:
        bench.main([*args, "--model-kwargs", repr(TINY), "--out", str(out)])
    finally:
        th.set_num_threads(threads)  # the script holds torch to one thread
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["torch_threads"] == 1 and result["measure"]["update_equivalence"]["eager"]["max_abs_diff"] == 0.0
    shares = result["op_shares"]
    assert shares["bmm+baddbmm"] > 0 and sum(shares.values()) == pytest.approx(1.0, abs=1e-3)
    report = out.with_suffix(".md").read_text()
    assert "| eager |" in report and "two training processes" in report and "bmm + baddbmm" in report


def test_the_compiled_update_and_step_equal_the_eager_ones_within_float_tolerance(bench, tiny):
    # inductor on a tiny model: a few seconds of compilation.
    setup, data = tiny
    update = bench.update_difference(setup, "compiled", 5, 0)
    assert update["max_abs_diff"] < 1e-5 * update["max_abs_param"]
    pred, obs, act = setup.model.predictor(), data["obs"][:51], data["act"][:51]
    step = bench.rollout_difference(pred, obs, act, bench.rollout_predict(pred, "compiled"))
    assert step["valid"] == 0 and step["next_obs"] < 1e-5 and step["mean_next_obs"] < 1e-5
