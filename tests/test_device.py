"""Device-cleanliness on the CPU (what can be checked without a GPU; ``benchmarks/gpu_check.py`` runs the
same checks on CUDA): every tensor a trained model holds and every model-based path's output on the
declared device, save/load with ``device="cpu"`` and ``device="auto"``, and the GPU check end to end."""

from __future__ import annotations

import json
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from benchmark_scripts import load_benchmark
from conftest import learned, tiny
from stable_baselines3.common.utils import get_device

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.testing.devices import device_mismatches, model_tensors, path_outputs


@pytest.fixture(scope="module")
def trained() -> CausalDyna:
    """A tiny CausalDyna trained on the CPU through two refits."""
    return learned(tiny(CausalDyna, device="cpu"))


def _covered(names: list[str]) -> set[str]:
    return {name.split(".")[0].split("[")[0] for name in names}


@pytest.mark.parametrize("cls, precision", [(CausalDyna, "float32"), (MBPO, "float32"), (CausalDyna, "bfloat16")])
def test_every_tensor_and_path_output_is_on_the_declared_device(cls, precision, trained):
    model = trained if (cls, precision) == (CausalDyna, "float32") else learned(tiny(cls, device="cpu", precision=precision))
    assert model.device == th.device("cpu") and model.model_buffer.size() > 0
    held = list(model_tensors(model))
    outputs = list(path_outputs(model))
    # What the audit covers: SAC's state, the model's state and buffers, and every model-based path.
    assert {"policy", "log_ent_coef", "actor", "critic", "ent_coef_optimizer", "model_optimizer"} <= _covered(
        [n for n, _, _ in held]
    )
    assert {"dynamics_model", "model_buffer"} <= _covered([n for n, _, _ in held])
    assert "dynamics_model.dynamic_idx" in {n for n, _, _ in held}  # non-persistent buffers too
    assert {"real_batch", "mixed_batch", "branch_start_states", "rollout_actions", "model_step"} == _covered(
        [n for n, _ in outputs]
    )
    # Fused Adam (the SAC update's and the ensemble's) keeps its step counters next to the parameters.
    steps = [(n, t, want) for n, t, want in held if n.endswith(".step")]
    assert steps and all(want == th.device("cpu") for n, _, want in steps if n.startswith(("actor", "critic", "model_optimizer")))
    assert all(t.dtype == th.float32 for _, t, _ in steps)
    assert device_mismatches(model) == {}


def test_the_audit_finds_a_tensor_on_another_device(trained):
    model = trained
    rewards = model.model_buffer.rewards
    try:
        model.model_buffer.rewards = th.empty_like(rewards, device="meta")
        assert device_mismatches(model, run_paths=False) == {"model_buffer.rewards": "meta"}
    finally:
        model.model_buffer.rewards = rewards
    assert device_mismatches(model, run_paths=False) == {}


def test_path_outputs_leave_the_random_streams_as_they_were(trained):
    model = trained
    rng_state = model._model_rng.bit_generator.state
    th_state = th.get_rng_state()
    list(path_outputs(model))
    assert model._model_rng.bit_generator.state == rng_state
    assert th.equal(th.get_rng_state(), th_state)


def _state(model) -> dict[str, th.Tensor]:
    out = {f"policy.{k}": v for k, v in model.policy.state_dict().items()}
    out.update({f"dynamics.{k}": v for k, v in model.dynamics_model.state_dict().items()})
    for i, st in model.model_optimizer.state_dict()["state"].items():
        out.update({f"model_optimizer.{i}.{k}": v for k, v in st.items()})
    for i, st in model.actor.optimizer.state_dict()["state"].items():
        out.update({f"actor_optimizer.{i}.{k}": v for k, v in st.items()})
    return {k: v.detach().cpu() for k, v in out.items()}


@pytest.mark.parametrize("device", ["cpu", "auto"])
def test_load_onto_a_device_keeps_the_state_and_trains_there(device, trained, tmp_path):
    path, buffer = tmp_path / "model.zip", tmp_path / "buffer.pkl"
    trained.save(path)
    trained.save_replay_buffer(buffer)
    loaded = CausalDyna.load(path, env=gym.make("PuckMass-v0"), device=device)
    assert loaded.device == get_device(device)
    before, after = _state(trained), _state(loaded)
    assert before.keys() == after.keys()
    assert all(th.equal(before[k], after[k].to(before[k].dtype)) for k in before), "load changed the state"
    assert device_mismatches(loaded, run_paths=False) == {}
    obs = trained.replay_buffer.observations[:16, 0]
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], trained.predict(obs, deterministic=True)[0], atol=1e-6)
    # Trained on after the load: a refit (the model buffer is regenerated), rollouts, SAC updates.
    loaded.load_replay_buffer(buffer)
    fits = loaded.n_model_fits
    learned(loaded, 60, reset=False)
    assert loaded.n_model_fits > fits and loaded.model_buffer.size() > 0
    assert device_mismatches(loaded) == {}


def _gpu_check():
    return load_benchmark("gpu_check")


def test_gpu_check_runs_end_to_end_on_the_cpu(tmp_path, monkeypatch):
    gpu_check = _gpu_check()
    monkeypatch.setattr(sys, "path", list(sys.path))  # the speed check puts benchmarks/ on it
    tiny_flags = "--device cpu --tiny --steps 450 --learning-starts 300 --resume-steps 120 --bf16-train-steps 100"
    tiny_flags += " --bench-steps 305 --bench-learning-starts 300 --equivalence-calls 4"
    tiny_flags += " --update-fill 600 --update-steps 3 --update-reps 2"
    argv = [*tiny_flags.split(), "--out", str(tmp_path / "check")]
    assert gpu_check.main(argv) == 0
    res = json.loads((tmp_path / "check.json").read_text())
    assert (
        res["ok"]
        and res["device"] == "cpu"
        and set(res["checks"]) == {"fused_update", "causaldyna_run", "bfloat16_run", "speed", "update_variants"}
    )
    assert res["command"].startswith("python benchmarks/gpu_check.py --device cpu")
    assert res["commit"] and res["machine"]["cpu_count"] >= 1 and res["machine"]["gpu"] is None
    fused = res["checks"]["fused_update"]["cases"]
    assert len(fused) == 6 and all(c["ok"] and c["devices"] == ["cpu"] and c["n_updates"] == [20, 20] for c in fused)
    run = res["checks"]["causaldyna_run"]
    assert run["env_steps"] == 450 and run["mismatches"] == {} and run["model_stats"]["counterfactual_share"] > 0
    assert [(r["from"], r["to"]) for r in run["round_trip"]] == [("cpu", "cpu"), ("cpu", "cpu")]
    assert all(r["refits_after_load"] >= 1 and not r["differences"] for r in run["round_trip"])
    bf16 = res["checks"]["bfloat16_run"]
    assert bf16["ok"] and bf16["settings"]["precision"] == "bfloat16" and bf16["env_steps"] == 400 and bf16["mismatches"] == {}
    speed = res["checks"]["speed"]
    assert set(speed["runs"]) == {"sac", "causaldyna"} and all(r["env_steps_per_s"] > 0 for r in speed["runs"].values())
    variants = res["checks"]["update_variants"]
    # On the CPU: no CUDA-graph variant; the compiled update ran (compiled) and equals the fused one.
    assert set(variants["ms_per_update_median"]) == {"sb3", "fused", "compiled"} and not variants["errors"]
    assert all(len(t) == 2 and min(t) > 0 for t in variants["ms_per_update_all"].values())
    assert 0 <= variants["max_parameter_difference_vs_fused_20_updates"]["compiled"] <= gpu_check.COMPILED_TOLERANCE
    md = (tmp_path / "check.md").read_text()
    assert "all checks passed" in md and "CausalDyna / SB3 SAC" in md and res["command"] in md
    assert "## 4. One SAC update on `cpu`" in md and "| compiled |" in md


@pytest.mark.skipif(th.cuda.is_available(), reason="checks the refusal where CUDA is missing")
def test_gpu_check_refuses_cuda_where_there_is_none(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        _gpu_check().main(["--out", str(tmp_path / "check")])
    assert exc.value.code == 2
    assert "--device cuda: CUDA is not available here" in capsys.readouterr().err
    assert not (tmp_path / "check.json").exists()


def test_gpu_check_fails_a_compiled_update_that_differs_from_the_fused_one(monkeypatch):
    gpu_check = _gpu_check()
    monkeypatch.setattr(sys, "path", list(sys.path))
    args = gpu_check.parse_args(["--device", "cpu", "--update-fill", "600", "--update-steps", "2", "--update-reps", "1"])
    profile_update = load_benchmark("profile_update")  # the module the check imports (sys.modules)

    monkeypatch.setattr(profile_update, "trainer", lambda base, variant: lambda n: None)
    monkeypatch.setattr(profile_update, "compiled_difference", lambda base, steps, mode: 10 * gpu_check.COMPILED_TOLERANCE)
    result = gpu_check.check_update_variants(args, th.device("cpu"))
    assert not result["ok"] and result["max_parameter_difference_vs_fused_20_updates"] == {"compiled": 1e-3}
    monkeypatch.setattr(profile_update, "compiled_difference", lambda base, steps, mode: 0.0)
    assert gpu_check.check_update_variants(args, th.device("cpu"))["ok"]
