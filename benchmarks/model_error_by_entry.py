"""Which observation entries does a trained world model predict, and does it predict the block's motion?

A diagnostic for model-based runs on the TriFinger tasks. ``causaldyna-experiment model-error`` gives
one number per property value (the mean over all dynamic entries); this script splits the one-step
error of a saved CausalDyna / MBPO model by observation field, on real transitions of the model's own
policy:

- per field, the MSE of the elites' mean predicted change in the model's normalised target units
  (1.0 = the variance of its training targets), and the same for the "no change" prediction, so that a
  field the model does not beat "nothing moves" stands out;
- for the block (``object_position``), in metres: the mean true displacement per step and the mean
  error of the predicted displacement, on all steps and on the steps where the block moved more than
  1 mm (contact), where predicting the pushes is what a model of pushing is for;
- the reward the model's transitions carry: each weighted reward term computed on the predicted next
  observation (as the model rollouts compute it) against the same term on the true one (mean absolute
  value, mean absolute error, correlation), since the policy learns from 80% model rewards; and the same
  with the fingertips computed from the predicted joints by forward kinematics, to see how much of the
  error is the fingertips' own.

Usage::

    python benchmarks/model_error_by_entry.py /work/runs/pushing-ood/causaldyna/seed_0/checkpoint/step_100000/model.zip \\
        --env PushingMass-v0 --episodes 5 --out results/experiments/pushing-ood-pilot/model_error_by_entry_causaldyna
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from block_trajectories import diagnostic_arguments, load_any, parse_diagnostic_arguments

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna import MBPO
from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.experiments.analysis import real_transitions
from sb3_causaldyna.experiments.records import machine_description, source_commit
from sb3_causaldyna_envs.trifinger import rewards

#: A step moves the block when its centre moves more than this (metres).
MOVING_M = 1e-3


def load_model_based(path: str) -> MBPO:
    """The saved CausalDyna or MBPO model."""
    model = load_any(path)
    if not isinstance(model, MBPO):
        raise ValueError(f"{path}: a {type(model).__name__} model has no world model")
    return model


def predicted_next(
    dynamics: DynamicsModel, obs: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The elites' mean predicted next observation, its normalised change (dynamic entries) and, for a model
    with a reward output, its mean predicted reward (``None`` otherwise)."""
    ensemble, n, idx = dynamics.ensemble, dynamics.n_dynamic, dynamics.dynamic_idx.cpu().numpy()
    normalised = dynamics.elite_means(th.as_tensor(obs), th.as_tensor(actions)).mean(0)
    raw = (normalised * ensemble.target_std + ensemble.target_mean).numpy()
    nxt = obs.copy()
    nxt[:, idx] += raw[:, :n]
    return nxt, normalised[:, :n].numpy(), (raw[:, n] if dynamics.learn_reward else None)


def error_by_field(model: MBPO, env_unwrapped, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> dict:
    """Per-field normalised MSE (model and "no change"), the block's displacement errors in metres and the
    reward terms' errors."""
    layout = env_unwrapped.observation_layout
    dynamics = model.dynamics_model
    ensemble, n, idx = dynamics.ensemble, dynamics.n_dynamic, dynamics.dynamic_idx.cpu().numpy()
    mean, std = ensemble.target_mean[:n].numpy(), ensemble.target_std[:n].numpy()
    target = (next_obs[:, idx] - obs[:, idx] - mean) / std
    no_change = (0.0 - mean) / std
    pred_next, pred, _ = predicted_next(dynamics, obs, actions)
    column = {int(i): k for k, i in enumerate(idx)}
    fields = {}
    for name, sl in layout.slices.items():
        cols = [column[i] for i in range(sl.start, sl.stop) if i in column]
        if not cols:
            continue  # constant or copied forward (clocks, properties, goal): not predicted
        fields[name] = {
            "model_mse": float(((pred[:, cols] - target[:, cols]) ** 2).mean()),
            "no_change_mse": float(((no_change[cols] - target[:, cols]) ** 2).mean()),
        }
    block = layout.slice("object_position")
    start_xyz = layout.to_physical(obs)[:, block]
    true_xyz = layout.to_physical(next_obs)[:, block] - start_xyz
    pred_xyz = layout.to_physical(pred_next)[:, block] - start_xyz
    true_norm = np.linalg.norm(true_xyz, axis=1)
    err_norm = np.linalg.norm(pred_xyz - true_xyz, axis=1)
    moving = true_norm > MOVING_M
    block_m = {
        "steps": int(len(obs)),
        "moving_steps": int(moving.sum()),
        "mean_true_displacement_m": float(true_norm.mean()),
        "mean_error_m": float(err_norm.mean()),
        "moving_mean_true_displacement_m": float(true_norm[moving].mean()) if moving.any() else None,
        "moving_mean_error_m": float(err_norm[moving].mean()) if moving.any() else None,
        "moving_mean_predicted_displacement_m": float(np.linalg.norm(pred_xyz[moving], axis=1).mean()) if moving.any() else None,
    }
    return {
        "fields": fields,
        "block": block_m,
        "reward_terms": reward_term_errors(env_unwrapped, obs, next_obs, pred_next),
        # the same with the fingertips computed from the predicted joint positions instead of predicted
        "reward_terms_fingertips_from_joints": reward_term_errors(
            env_unwrapped, obs, next_obs, fingertips_from_joints(env_unwrapped, pred_next)
        ),
    }


def fingertips_from_joints(task_env, obs: np.ndarray) -> np.ndarray:
    """``obs`` with its fingertip positions replaced by PyBullet's forward kinematics of its joint positions.

    Uses (and afterwards resets) the env's own robot: call it between episodes, not during one.
    """
    layout = task_env.observation_layout
    physical = layout.to_physical(obs)
    joints, tips = layout.slice("joint_positions"), layout.slice("fingertip_positions")
    for row in physical:
        task_env.robot.reset(row[joints])
        row[tips] = task_env.robot.fingertip_positions().ravel()
    task_env.robot.reset()
    return layout.to_observation(physical).astype(np.float32)


def reward_term_errors(task_env, obs: np.ndarray, next_obs: np.ndarray, pred_next: np.ndarray) -> dict:
    """Each weighted reward term on the predicted next observation against the true one."""
    physical = task_env.observation_layout.to_physical

    def terms(nxt: np.ndarray) -> np.ndarray:
        return rewards.weighted_terms(
            task_env.task,
            physical(obs),
            physical(nxt),
            type(task_env).observation_layout,
            task_env.dense_reward_weights,
            task_env.fractional_reward_weight,
            task_env.dt,
        )

    true, pred = terms(next_obs), terms(pred_next)
    names = (*rewards.TERM_NAMES[task_env.task], "fractional_success")
    columns = {name: (true[:, k], pred[:, k]) for k, name in enumerate(names) if np.any(true[:, k]) or np.any(pred[:, k])}
    columns["total"] = (true.sum(1), pred.sum(1))  # terms with weight 0 are left out above
    out = {}
    for name, (t, q) in columns.items():
        corr = float(np.corrcoef(t, q)[0, 1]) if t.std() > 0 and q.std() > 0 else None
        out[name] = {"mean_abs_true": float(np.abs(t).mean()), "mean_abs_error": float(np.abs(q - t).mean()), "correlation": corr}
    return out


def term_table(terms: dict) -> list[str]:
    """Markdown rows of :func:`reward_term_errors`' result."""
    rows = ["| term | mean abs (true) | mean abs error | correlation |", "|---|---:|---:|---:|"]
    for name, v in terms.items():
        corr = "n/a" if v["correlation"] is None else f"{v['correlation']:.2f}"
        rows.append(f"| {name} | {v['mean_abs_true']:.5f} | {v['mean_abs_error']:.5f} | {corr} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = diagnostic_arguments(__doc__, "model", "a saved CausalDyna or MBPO .zip", episodes=5)
    parser.add_argument("--stochastic", action="store_true", help="sample actions (as in training) instead of the mean")
    args = parse_diagnostic_arguments(parser, argv)
    model = load_model_based(args.model)
    env = gym.make(args.env)
    data = real_transitions(model, env, args.episodes, args.seed, deterministic=not args.stochastic)
    result = error_by_field(model, env.unwrapped, *data)
    env.close()
    command = "python benchmarks/model_error_by_entry.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    record = {"command": command, "commit": source_commit(), "machine": machine_description(), **result}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    b = result["block"]
    lines = [
        f"# World-model one-step error by observation field: {Path(args.model).name} on {args.env}",
        "",
        f"`{command}`; commit {record['commit']}; {args.episodes} real episodes of the model's "
        f"{'sampled' if args.stochastic else 'deterministic'} policy, {b['steps']} transitions.",
        "",
        "MSE of the elites' mean predicted change in the model's normalised target units (1.0 = the variance of "
        'its training targets), against predicting "no change":',
        "",
        "| field | model | no change | model / no change |",
        "|---|---:|---:|---:|",
        *(
            f"| {name} | {v['model_mse']:.3f} | {v['no_change_mse']:.3f} | {v['model_mse'] / max(v['no_change_mse'], 1e-12):.2f} |"
            for name, v in result["fields"].items()
        ),
        "",
        f"The block's centre, metres per step: mean true displacement {b['mean_true_displacement_m']:.5f}, mean error "
        f"of the predicted displacement {b['mean_error_m']:.5f} (all {b['steps']} steps).",
    ]
    if b["moving_steps"]:
        lines.append(
            f"On the {b['moving_steps']} steps where the block moved more than {MOVING_M * 1000:.0f} mm: true "
            f"{b['moving_mean_true_displacement_m']:.5f}, predicted {b['moving_mean_predicted_displacement_m']:.5f}, "
            f"error {b['moving_mean_error_m']:.5f}."
        )
    lines += [
        "",
        "The reward terms of the model's transitions (each computed on the predicted next observation, as the rollouts do) "
        "against the same terms on the true one, per step:",
        "",
        *term_table(result["reward_terms"]),
        "",
        "The same with the fingertip positions computed from the predicted joint positions by PyBullet's forward "
        "kinematics instead of predicted (not what the package's rollouts do; a check of how much of the error is the fingertips'):",
        "",
        *term_table(result["reward_terms_fingertips_from_joints"]),
    ]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
