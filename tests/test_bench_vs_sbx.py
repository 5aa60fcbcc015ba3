"""``benchmarks/bench_vs_sbx.py``'s plan and table (the timed runs themselves are a benchmark, not a test)."""

import pytest
from benchmark_scripts import load_benchmark


def test_pairs_rotate_so_that_partners_change_from_round_to_round():
    bench = load_benchmark("bench_vs_sbx")
    plan = bench.rounds_of_pairs(["sac", "sbx", "mbpo", "causaldyna"], rounds=2, cores=2)
    assert plan == [[["sac", "sbx"], ["mbpo", "causaldyna"]], [["sbx", "mbpo"], ["causaldyna", "sac"]]]
    partners = [{frozenset(group) for group in groups} for groups in plan]
    assert not partners[0] & partners[1]


def test_the_table_takes_medians_over_rounds_and_ratios_to_sb3_sac():
    bench = load_benchmark("bench_vs_sbx")

    def run(algo, sps, update_s):
        wall = 100.0
        split = {"env_step_s": 2.0, "sac_update_s": update_s, "model_fit_s": 0.0, "rollout_s": 0.0, "other_s": 1.0}
        return {"algo": algo, "env_steps_per_s": sps, "timed_wall_s": wall, "split_s": split, "gradient_steps_timed": 5000}

    runs = [run("sac", 10.0, 90.0), run("sac", 12.0, 80.0), run("sac", 20.0, 70.0), run("sbx", 18.0, 50.0)]
    table = {row["variant"]: row for row in bench.median_table(runs, ["sac", "sbx", "mbpo"])}
    assert set(table) == {"sac", "sbx"}  # no run, no row
    assert table["sac"]["env_steps_per_s"] == 12.0 and table["sac"]["update_ms"] == pytest.approx(16.0)
    assert table["sbx"]["vs_sb3_sac"] == pytest.approx(1.5) and table["sac"]["vs_sb3_sac"] == 1.0
    assert "SBX SAC" in bench.render_md(
        {
            "command": "c",
            "date": "d",
            "commit": "x",
            "machine": "m",
            "settings": "s",
            "wall_s": 60,
            "table": list(table.values()),
            "plan": [[["sac", "sbx"]]],
        }
    )


def test_the_callback_variant_times_sb3_sac_with_its_train_on_onednn(monkeypatch):
    """``sac-onednn-callback``: SB3's SAC with MatmulBackendCallback; every timed train() on oneDNN, acting not."""
    import argparse
    import sys

    import torch as th
    from stable_baselines3 import SAC

    from sb3_causaldyna.common.matmul import check_onednn_float32

    if check_onednn_float32() is not None:
        pytest.skip(f"oneDNN float32 products: {check_onednn_float32()}")
    monkeypatch.setattr(sys, "path", list(sys.path))
    bench = load_benchmark("bench_training")
    flags, original = [], SAC.train

    def train(self, gradient_steps, batch_size=64):
        flags.append(th.backends.mkldnn.matmul.fp32_precision)
        return original(self, gradient_steps, batch_size)

    monkeypatch.setattr(SAC, "train", train)
    args = argparse.Namespace(
        env="PuckMass-v0", steps=110, learning_starts=100, seed=0, fast_update=None, model_kwargs=None,
        worker="sac-onednn-callback", device="cpu",
    )  # fmt: skip
    out = bench.worker(args)
    assert out["algo"] == "sac-onednn-callback" and out["matmul_backend"] == "onednn" and out["env_steps_per_s"] > 0
    assert flags and set(flags) == {"bf16"} and th.backends.mkldnn.matmul.fp32_precision != "bf16"
