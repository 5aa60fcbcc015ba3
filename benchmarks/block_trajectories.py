"""Where does a trained TriFinger policy move the block? A diagnostic for runs whose FSR stays at 0.

Loads a saved model (any SB3 algorithm of this package), runs deterministic episodes on a task with
the evaluation seeds of the experiment runner, and records the block's start, end and largest
displacement, its closest approach to the goal, the end-of-episode fractional success and the
episode's reward-term sums, how often the block is tilted (rolled rather than slid) and how often its
observed quaternion flips sign (PyBullet's ``q`` and ``-q`` are the same orientation; a flip is a jump in
the observation that no model of the state can predict). A policy that never touches the block, one that
pushes it but not towards the goal, one that rolls it, and one that reaches the goal and loses it look
different here, while their FSR is the same 0.

Usage::

    python benchmarks/block_trajectories.py /work/runs/pushing-ood/sac/seed_0/checkpoint/step_100000/model.zip \\
        --env PushingMass-v0 --episodes 10 --out results/experiments/pushing-ood-pilot/block_trajectories_sac
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.experiments.records import machine_description, source_commit
from sb3_causaldyna.hyperparams.schema import EVAL_SEED


def load_any(path: str) -> BaseAlgorithm:
    """The saved model, whichever of SAC, MBPO and CausalDyna wrote it."""
    from stable_baselines3 import SAC

    errors = []
    for cls in (CausalDyna, MBPO, SAC):
        try:
            return cls.load(path, device="cpu")
        except (ValueError, KeyError, RuntimeError) as exc:
            errors.append(f"{cls.__name__}: {exc}")
    raise ValueError(f"{path}: no algorithm of this package loads it ({'; '.join(errors)})")


#: A block whose own z axis is more than this far from vertical is tilted (degrees).
TILT_DEG = 25.0


def tilt_deg(quaternions: np.ndarray) -> np.ndarray:
    """Angle between the block's own z axis and the vertical, per ``(x, y, z, w)`` quaternion (degrees)."""
    x, y = quaternions[:, 0], quaternions[:, 1]
    return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))


def sign_flips(quaternions: np.ndarray) -> int:
    """Steps where the observed quaternion jumps to (nearly) minus its previous value."""
    q0, q1 = quaternions[:-1], quaternions[1:]
    return int(np.sum((np.abs(q1 - q0).max(axis=1) > 0.5) & (np.abs(q1 + q0).max(axis=1) < 0.5)))


def episode_record(model: BaseAlgorithm, env: gym.Env, seed: int) -> dict:
    """One deterministic episode: the block's path relative to its start and to the goal (metres)."""
    layout = env.unwrapped.observation_layout
    block, goal = layout.slice("object_position"), layout.slice("goal_position")
    orientation = layout.slice("object_orientation")
    obs, _ = env.reset(seed=seed)
    physical = [layout.to_physical(obs[None])[0]]
    info: dict = {}
    done = False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        physical.append(layout.to_physical(obs[None])[0])
        done = terminated or truncated
    path = np.asarray(physical)
    start, goal_xy = path[0, block][:2], path[0, goal][:2]
    xy = path[:, block][:, :2]
    to_goal = np.linalg.norm(xy - goal_xy, axis=1)
    return {
        "seed": seed,
        "steps": len(path) - 1,
        "block_start_xy": start.round(4).tolist(),
        "block_end_xy": xy[-1].round(4).tolist(),
        "goal_xy": goal_xy.round(4).tolist(),
        "largest_displacement_m": float(np.linalg.norm(xy - start, axis=1).max()),
        "start_distance_to_goal_m": float(to_goal[0]),
        "closest_distance_to_goal_m": float(to_goal.min()),
        "end_distance_to_goal_m": float(to_goal[-1]),
        "fractional_success_end": float(info.get("fractional_success", float("nan"))),
        "tilted_share": float(np.mean(tilt_deg(path[1:, orientation]) > TILT_DEG)),
        "quaternion_sign_flips": sign_flips(path[:, orientation]),
        "reward_terms": {k: float(v) for k, v in info.get("episode_reward_terms", {}).items()},
    }


def diagnostic_arguments(doc: str, source: str, source_help: str, episodes: int) -> argparse.ArgumentParser:
    """The command line the pilot's diagnostics share: ``source --env --episodes --seed --out``."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument(source, help=source_help)
    parser.add_argument("--env", default="PushingMass-v0")
    parser.add_argument("--episodes", type=int, default=episodes, help="real episodes")
    parser.add_argument("--seed", type=int, default=EVAL_SEED, help="seed of the first episode (the runner's evaluation seed)")
    parser.add_argument("--out", required=True, help="output path without suffix (.json and .md are written)")
    return parser


def parse_diagnostic_arguments(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parsed and checked arguments; one torch thread, as the runner's cells use."""
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes {args.episodes}: must be >= 1")
    th.set_num_threads(1)
    return args


def main(argv: list[str] | None = None) -> int:
    parser = diagnostic_arguments(__doc__, "model", "a saved model .zip", episodes=10)
    args = parse_diagnostic_arguments(parser, argv)
    model = load_any(args.model)
    env = gym.make(args.env)
    rows = [episode_record(model, env, args.seed + k) for k in range(args.episodes)]
    record = {
        "command": "python " + " ".join(shlex.quote(a) for a in sys.argv),
        "commit": source_commit(),
        "model": args.model,
        "algorithm": type(model).__name__,
        "num_timesteps": int(model.num_timesteps),
        "env": args.env,
        "episodes": rows,
        "machine": machine_description(),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(record, indent=2))
    lines = [
        f"# Block trajectories: {record['algorithm']} after {record['num_timesteps']:,} env steps on {args.env}",
        "",
        f"`{record['command']}`; commit {record['commit']}; deterministic actions; metres in the arena's x-y plane.",
        "",
        f"| seed | block start -> end | goal | largest displacement | distance to goal: start / closest / end | FS at the end | steps tilted > {TILT_DEG:.0f} deg | quaternion sign flips |",
        "|---:|---|---|---:|---|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['block_start_xy']} -> {r['block_end_xy']} | {r['goal_xy']} | {r['largest_displacement_m']:.3f} | "
            f"{r['start_distance_to_goal_m']:.3f} / {r['closest_distance_to_goal_m']:.3f} / {r['end_distance_to_goal_m']:.3f} | "
            f"{r['fractional_success_end']:.2f} | {r['tilted_share']:.0%} | {r['quaternion_sign_flips']} |"
        )
    moved = np.mean([r["largest_displacement_m"] for r in rows])
    closer = np.mean([r["start_distance_to_goal_m"] - r["end_distance_to_goal_m"] for r in rows])
    tilted = np.mean([r["tilted_share"] for r in rows])
    flips = sum(r["quaternion_sign_flips"] for r in rows)
    steps = sum(r["steps"] for r in rows)
    lines += [
        "",
        f"Mean largest displacement {moved:.3f} m; mean change of the distance to the goal {-closer:+.3f} m; block tilted "
        f"more than {TILT_DEG:.0f} deg in {tilted:.0%} of the steps; {flips} quaternion sign flips in {steps} steps.",
    ]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
