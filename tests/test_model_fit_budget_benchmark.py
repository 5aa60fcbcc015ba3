"""``benchmarks/model_fit_budget.py`` end to end on a synthetic TriFinger buffer with a known linear joint
response: the linear floor is exact there, and a member improves with more updates."""

import json
import pickle

import gymnasium as gym
import numpy as np
from benchmark_scripts import load_benchmark
from stable_baselines3.common.buffers import ReplayBuffer

import sb3_causaldyna_envs  # noqa: F401


def _synthetic_buffer(path, n=900, seed=0):
    env = gym.make("PushingMass-v0")
    layout = env.unwrapped.observation_layout
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(n, env.observation_space, env.action_space, device="cpu")
    obs = rng.normal(0, 0.3, (n, layout.size)).astype(np.float32)
    obs[:, layout.constant_mask] = obs[0, layout.constant_mask]
    act = rng.uniform(-1, 1, (n, 9)).astype(np.float32)
    nxt = obs + rng.normal(0, 0.01, obs.shape).astype(np.float32)
    nxt[:, layout.constant_mask] = obs[:, layout.constant_mask]
    q, qd = layout.slices["joint_positions"], layout.slices["joint_velocities"]
    nxt[:, q] = obs[:, q] + 0.1 * act - 0.2 * obs[:, q]  # a linear PD-like response, no noise
    nxt[:, qd] = obs[:, qd] + 0.3 * (act - obs[:, q])
    nxt[:, 0] = obs[:, 0] - 0.008
    for i in range(n):
        buffer.add(obs[i : i + 1], nxt[i : i + 1], act[i : i + 1], np.zeros(1), np.zeros(1), [{}])
    with open(path, "wb") as f:
        pickle.dump(buffer, f)


def test_model_fit_budget_fits_scores_and_reports(tmp_path):
    _synthetic_buffer(tmp_path / "buffer.pkl")
    bench = load_benchmark("model_fit_budget")
    out = tmp_path / "fit"
    args = ["--buffer", str(tmp_path / "buffer.pkl"), "--steps", "20", "600", "--replay", "--replay-start", "500"]
    bench.main([*args, "--replay-every", "200", "--out", str(out)])
    result = json.loads(out.with_suffix(".json").read_text())
    rows = {(r["model"], r["updates"]): r["errors"] for r in result["rows"]}
    assert rows[("linear least squares", 0)]["joint_positions"] < 1e-3  # exact for a linear response
    package = "member, NLL, lr 3e-4 (the package's)"
    assert rows[(package, 600)]["joint_positions"] < 0.5 * rows[(package, 20)]["joint_positions"]
    replays = [k for k in rows if k[1] == -2]
    assert len(replays) == 2 and all(rows[k]["joint_positions"] < 1.0 for k in replays)
    assert len(result["replay_curves"]) == 2
    report = out.with_suffix(".md").read_text()
    assert "| linear least squares |" in report and "Joint-position error along the replay" in report
