"""What the TriFinger reset's carried-over contacts did to evaluations: the same policies, the same plan, twice.

Until the fix (``Arena.reset`` parks the block for one collision pass), Bullet's contact manifolds survived a
reset: a block put back where the previous episode left it (an episode that never moved it, or ended within
~20 steps) started warm on the floor, so an episode depended on the one before. This script evaluates each
policy on the learning-curve plan the runner uses (``learning_curve_plan``, the runner's evaluation seed), once
with the old reset (no parking: the contacts carried over) and once with the current one, in one process,
episode by episode, and writes how many episodes and group measures differ, and by how much.

Policies: saved models (any file SB3's ``SAC.load`` reads: SAC, MBPO and CausalDyna files, e.g. the runner's
checkpoints); with ``--scripted``, the scripted pusher of ``benchmarks/scripted_pusher.py`` (noise-free),
which moves the block in every episode; with ``--hold``, a constant action 0 (each joint at the middle of its
target range), a stand-in for a policy that does not reach the block.

Usage::

    python benchmarks/reset_carryover.py --models runs/.../checkpoint/step_290000/model.zip --scripted
"""

from __future__ import annotations

import argparse
import datetime
import shlex
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p
import torch as th
from bench_training import write_record  # noqa: E402  (benchmarks/ is on sys.path: scripts run from it)
from scripted_pusher import ScriptedPusher  # noqa: E402

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids)
from sb3_causaldyna.evaluation import EvaluationPlan, episode_fractional_success, learning_curve_plan
from sb3_causaldyna.experiments.records import machine_description, software_versions, source_commit
from sb3_causaldyna_envs.trifinger import scene

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "results/benchmarks/reset_carryover"
#: The runner's evaluation seed (``sb3_causaldyna.experiments.cell.EVAL_SEED``) and episodes per value.
EVAL_SEED, EVAL_EPISODES = 10_000, 10
MODES = ("carried_over", "fresh")


@contextmanager
def carried_over_contacts() -> Iterator[None]:
    """The reset before the fix: block and goal placed, no collision pass (the contact manifolds survive)."""

    def old_reset(self: Any, block_position: np.ndarray, goal_position: np.ndarray, goal_orientation: np.ndarray) -> None:
        p.resetBasePositionAndOrientation(self.block, list(block_position), [0, 0, 0, 1], physicsClientId=self.client)
        p.resetBaseVelocity(self.block, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        p.resetBasePositionAndOrientation(self.goal, list(goal_position), list(goal_orientation), physicsClientId=self.client)

    current = scene.Arena.reset
    scene.Arena.reset = old_reset
    try:
        yield
    finally:
        scene.Arena.reset = current


def model_policy(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    from stable_baselines3 import SAC

    model = SAC.load(path, device="cpu")
    return lambda obs: model.predict(obs, deterministic=True)[0]


def evaluate(
    policy: Callable[[np.ndarray], np.ndarray], reset_policy: Callable[[], None], env_id: str, plan: EvaluationPlan
) -> list[dict]:
    """Every episode of the runner's learning-curve ``plan``, in plan order, in one env (as the runner's callback)."""
    env = gym.make(env_id)
    rows, episode = [], 0
    for value, n in zip(plan.values, plan.episodes, strict=True):
        for _ in range(n):
            obs, _ = env.reset(seed=EVAL_SEED + episode, options={plan.property_name: value})
            reset_policy()
            successes, total, done = [], 0.0, False
            while not done:
                obs, reward, terminated, truncated, info = env.step(policy(obs))
                successes.append(info["fractional_success"])
                total += float(reward)
                done = terminated or truncated
            rows.append({"value": value, "episode": episode, "fsr": episode_fractional_success(successes), "return": total})
            episode += 1
    env.close()
    return rows


def group_means(rows: list[dict], plan: EvaluationPlan, measure: str) -> dict[str, float]:
    per_value, start = [], 0
    for n in plan.episodes:
        per_value.append(float(np.mean([r[measure] for r in rows[start : start + n]])))
        start += n
    return {group: float(np.dot(weights, per_value)) for group, weights in plan.groups.items()}


def compare(name: str, make_policy: Callable[[], tuple[Callable, Callable]], env_id: str, episodes: int) -> dict[str, Any]:
    plan_env = gym.make(env_id)
    plan = learning_curve_plan(plan_env, "unbalanced", episodes, seed=EVAL_SEED)
    plan_env.close()
    results, seconds = {}, {}
    for mode in MODES:
        policy, reset_policy = make_policy()
        start = time.perf_counter()
        if mode == "carried_over":
            with carried_over_contacts():
                results[mode] = evaluate(policy, reset_policy, env_id, plan)
        else:
            results[mode] = evaluate(policy, reset_policy, env_id, plan)
        seconds[mode] = time.perf_counter() - start
    old, new = results["carried_over"], results["fresh"]
    differ = [i for i, (a, b) in enumerate(zip(old, new, strict=True)) if a["fsr"] != b["fsr"] or a["return"] != b["return"]]
    return {
        "policy": name,
        "episodes": len(new),
        "episodes_differing": len(differ),
        "first_differing_episodes": differ[:10],
        "max_abs_fsr_difference": max(abs(a["fsr"] - b["fsr"]) for a, b in zip(old, new, strict=True)),
        "max_abs_return_difference": max(abs(a["return"] - b["return"]) for a, b in zip(old, new, strict=True)),
        "groups": {mode: {measure: group_means(results[mode], plan, measure) for measure in ("fsr", "return")} for mode in MODES},
        "seconds": seconds,
        "rows": results,
    }


def render(result: dict[str, Any]) -> str:
    lines = [
        "# TriFinger reset: evaluations with the contacts carried over (before the fix) and with fresh ones",
        "",
        f"`{result['command']}`",
        "",
        f"Commit {result['commit']}, {result['date']}, {result['machine']}; env `{result['env_id']}`, the runner's "
        f"learning-curve plan (unbalanced, {result['episodes_per_value']} episodes per value, seeds from {EVAL_SEED}), deterministic "
        "actions, both evaluations in one process.",
        "",
        "| policy | episodes | differing | max abs FSR diff | max abs return diff | group | FSR carried over | FSR fresh "
        "| return carried over | return fresh |",
        "|---|---:|---:|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in result["policies"]:
        for k, group in enumerate(r["groups"]["fresh"]["fsr"]):
            head = (
                f"| {r['policy']} | {r['episodes']} | {r['episodes_differing']} | {r['max_abs_fsr_difference']:.4f} | "
                f"{r['max_abs_return_difference']:.4f} "
                if k == 0
                else "| | | | | "
            )
            old, new = r["groups"]["carried_over"], r["groups"]["fresh"]
            lines.append(
                f"{head}| {group} | {old['fsr'][group]:.4f} | {new['fsr'][group]:.4f} | {old['return'][group]:.3f} | "
                f"{new['return'][group]:.3f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", nargs="*", type=Path, default=[], help="saved models (any file SAC.load reads)")
    ap.add_argument("--scripted", action="store_true", help="also the noise-free scripted pusher")
    ap.add_argument("--hold", action="store_true", help="also a policy whose action is 0 at every step")
    ap.add_argument("--env", default="PushingMassUnbalanced-v0")
    ap.add_argument("--episodes", type=int, default=EVAL_EPISODES, help="episodes per value (the runner's: 10)")
    ap.add_argument("--out", default=str(DEFAULT_OUT.relative_to(ROOT)))
    args = ap.parse_args(argv)
    if not (args.models or args.scripted or args.hold):
        ap.error("give --models, --scripted, --hold or several")
    th.set_num_threads(1)
    policies: list[tuple[str, Callable[[], tuple[Callable, Callable]]]] = [
        (str(path), lambda path=path: (model_policy(path), lambda: None)) for path in args.models
    ]
    if args.scripted:

        def scripted() -> tuple[Callable, Callable]:
            pusher = ScriptedPusher(gym.make(args.env))
            return pusher, pusher.reset

        policies.append(("scripted pusher (no noise)", scripted))
    if args.hold:
        rest = np.zeros(9, np.float32)  # every joint at the middle of its target range, the whole episode
        policies.append(("constant action 0", lambda: (lambda obs: rest, lambda: None)))
    machine = machine_description()
    result = {
        "command": "python benchmarks/reset_carryover.py "
        + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": source_commit(),
        "machine": f"{machine.get('cpu_model')}, {machine.get('cpu_count')} cores",
        "versions": software_versions(),
        "env_id": args.env,
        "episodes_per_value": args.episodes,
        "policies": [compare(name, make, args.env, args.episodes) for name, make in policies],
    }
    write_record(args.out, result, render(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
