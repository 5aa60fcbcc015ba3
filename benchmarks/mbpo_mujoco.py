"""MBPO against SB3 SAC on Gymnasium's MuJoCo tasks, at the MBPO paper's settings (issue 12, item 7).

Each run trains one algorithm on one task with one seed, with the hyperparameters of
``sb3_causaldyna/hyperparams/mujoco/<algo>.yml`` (MBPO at the paper's settings, SAC at the same SAC
settings and updates per env step), and evaluates the deterministic policy every ``--eval-freq``
env steps (``--eval-episodes`` episodes on a separate env). It writes, under
``--out/<algo>/seed_<seed>/``:

- ``curve.csv``: ``timesteps, mean_return, std_return, episodes, wall_s``;
- ``run.json``: the command, seed, hyperparameters, wall time, env steps/s, versions, machine and
  the final model statistics.

Each run is checkpointed under ``checkpoint/`` (model, replay buffer and curve; every
``--checkpoint-interval-s`` seconds of wall time, 15 minutes by default, every ``--checkpoint-freq`` env
steps if given, and at the end, with the
experiment runner's checkpoint store: the last two kept, each verified by size and SHA-256 on load).
Rerunning a command skips the (algorithm, seed) runs that finished at that budget (their ``run.json``);
a run stopped part-way resumes from its latest checkpoint, and a finished run asked for a larger
``--timesteps`` continues from its final one. A resumed run draws a fresh random stream from the
checkpoint on (``seed + num_timesteps``, as the runner does), so it is not bit-identical to an
uninterrupted one. ``report`` reads every run under ``--out`` and writes ``curves.png`` (return vs env steps: each seed,
and the mean over seeds per algorithm) and ``summary.md`` (mean ± sample SD, a per-run table, the published
reference points). Needs the mujoco extra
(``pip install -e ".[mujoco]"``). The runs at the paper's budgets are long (MBPO makes 100k model
rollouts per refit and 10-20 SAC updates per env step): prefer a GPU (``--device cuda``)::

    python benchmarks/mbpo_mujoco.py run --env InvertedPendulum-v5 --algos mbpo sac --seeds 0 1 2 --timesteps 15000
    python benchmarks/mbpo_mujoco.py run --env Hopper-v5 --algos mbpo sac --seeds 0 --timesteps 30000 --device cuda
    python benchmarks/mbpo_mujoco.py report --out results/experiments/mbpo-mujoco/InvertedPendulum-v5
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_causaldyna.experiments.cell import (
    DEFAULT_CHECKPOINT_INTERVAL_S,
    CellCheckpointCallback,
    Checkpoint,
    CheckpointStore,
    build_model,
)
from sb3_causaldyna.experiments.config import load_config, split_overrides
from sb3_causaldyna.experiments.records import machine_description, software_versions, source_commit, write_csv, write_json
from sb3_causaldyna.hyperparams.schema import HYPERPARAMS_DIR, parse_overrides

MUJOCO_HYPERPARAMS = HYPERPARAMS_DIR / "mujoco"
CURVE_FIELDS = ["timesteps", "mean_return", "std_return", "episodes", "wall_s"]


class ReturnCurve(BaseCallback):
    """Evaluate the deterministic policy every ``eval_freq`` env steps; write the curve as it grows.

    :param eval_env: the evaluation env.
    :param eval_freq: env steps between evaluations.
    :param n_episodes: episodes per evaluation.
    :param path: CSV file of the curve (rewritten after every evaluation).
    :param rows: the curve so far (a resumed run's, from its checkpoint).
    :param wall_time_before: the run's wall time before this session (seconds), added to ``wall_s``.
    """

    def __init__(
        self,
        eval_env: gym.Env,
        eval_freq: int,
        n_episodes: int,
        path: Path,
        rows: list[dict[str, float]] | None = None,
        wall_time_before: float = 0.0,
    ):
        super().__init__()
        self.eval_env, self.eval_freq, self.n_episodes, self.path = eval_env, int(eval_freq), int(n_episodes), path
        self.rows: list[dict[str, float]] = list(rows or [])
        self.start = time.perf_counter() - wall_time_before

    def curve_frame(self) -> pd.DataFrame:
        """The curve so far (what a checkpoint saves)."""
        return pd.DataFrame(self.rows, columns=CURVE_FIELDS)

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq == 0:
            returns, _ = evaluate_policy(
                self.model, self.eval_env, self.n_episodes, deterministic=True, return_episode_rewards=True
            )
            self.rows.append(
                {
                    "timesteps": self.num_timesteps,
                    "mean_return": float(np.mean(returns)),
                    "std_return": float(np.std(returns)),
                    "episodes": len(returns),
                    "wall_s": round(time.perf_counter() - self.start, 1),
                }
            )
            write_csv(self.path, self.curve_frame())
        return True


def run_one(args: argparse.Namespace, algo: str, seed: int, overrides: dict[str, Any]) -> dict[str, Any]:
    """Train and evaluate one (algorithm, seed); return its record (also written to ``run.json``)."""
    import torch as th

    th.set_num_threads(args.num_threads)
    config = load_config(algo, args.env, overrides, directory=args.hyperparams_dir)
    timesteps = args.timesteps or config.n_timesteps
    out = Path(args.out) / algo / f"seed_{seed}"
    out.mkdir(parents=True, exist_ok=True)
    env = Monitor(gym.make(args.env, **config.env_kwargs))
    eval_env = Monitor(gym.make(args.env, **config.env_kwargs))
    eval_env.reset(seed=10_000 + seed)
    store = CheckpointStore(out / "checkpoint")
    resumed: Checkpoint | None = None
    rows: list[dict[str, float]] = []
    if store.latest() is None:
        model = build_model(config, env, seed, args.device)
    else:
        model, resumed, rows, notes = store.load(config.algorithm_class, env, args.device)
        for note in notes:
            print(f"{algo} seed {seed}: WARNING: {note}", flush=True)
        # a fresh stream for the continued part, as the experiment runner does
        model.set_random_seed(seed + int(model.num_timesteps))
        print(f"{algo} seed {seed}: resuming from {resumed.directory.name} ({model.num_timesteps} steps)", flush=True)
    wall_before = resumed.wall_time_s if resumed is not None else 0.0
    start_steps = int(model.num_timesteps)
    if start_steps > timesteps:
        raise SystemExit(f"{out}: its checkpoint is at {start_steps} steps, beyond --timesteps {timesteps}")
    curve = ReturnCurve(eval_env, args.eval_freq, args.eval_episodes, out / "curve.csv", rows, wall_before)
    checkpoint = CellCheckpointCallback(
        store,
        curve,
        wall_before,
        save_freq=args.checkpoint_freq,
        save_interval_s=args.checkpoint_interval_s,
        previous=resumed,
    )
    if timesteps > start_steps:
        model.learn(
            timesteps - start_steps,
            callback=[curve, checkpoint],
            reset_num_timesteps=resumed is None,
            progress_bar=args.progress,
        )
        checkpoint.save(model)  # the final state: a later, larger --timesteps continues from it
    wall = checkpoint.wall_time_s
    commit = source_commit()
    # an earlier run.json of this run (finished at a smaller budget) holds its sessions; a session cut off
    # before its end leaves none of its own, and the next one's from_timesteps shows where it resumed
    earlier = finished_run(Path(args.out), algo, seed, None) or {}
    sessions = [*earlier.get("sessions", []), {"from_timesteps": start_steps, "to_timesteps": timesteps, "commit": commit}]
    record = {
        "command": shlex.join([sys.executable, *sys.argv]),
        "commit": commit,
        "env": args.env,
        "algo": algo,
        "seed": seed,
        "timesteps": timesteps,
        "eval_freq": args.eval_freq,
        "eval_episodes": args.eval_episodes,
        "hyperparams_file": str(Path(args.hyperparams_dir) / f"{algo}.yml"),
        "hyperparams": config.entry,
        "overrides": overrides,
        "wall_s": round(wall, 1),
        "sessions": sessions,
        "env_steps_per_s": round(timesteps / wall, 2),
        "device": str(model.device),
        "final_mean_return": curve.rows[-1]["mean_return"] if curve.rows else None,
        "model_stats": getattr(model, "model_stats", None),
        "timings_s": getattr(model, "timings", None),
        "versions": software_versions(),
        "machine": machine_description(),
    }
    write_json(out / "run.json", record)
    return record


def finished_run(out: Path, algo: str, seed: int, timesteps: int | None) -> dict[str, Any] | None:
    """The ``run.json`` of a run that finished with ``timesteps`` env steps (any, when ``None``), else ``None``.

    A rerun of the same command skips what finished; a run stopped part-way has no ``run.json`` and resumes
    from its checkpoint.
    """
    path = out / algo / f"seed_{seed}" / "run.json"
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    return record if timesteps is None or record.get("timesteps") == timesteps else None


# Where the published MBPO stands, for the comparison (issue 12, item 7). The paper's Fig. 2 curves are not
# available here as numbers (the authors share them as pickles on a drive this machine cannot reach); these points
# come from the project's MBPO research notes (shared/reference/research-mbpo.md, section 6) and are approximate:
# (env steps, return, source). They are drawn as black markers and listed in the summary, labelled as such.
PAPER_REFERENCE: dict[str, list[tuple[int, float, str]]] = {
    "InvertedPendulum-v5": [
        (15_000, 1000.0, "MBPO paper, Fig. 2: solved (1,000) within about 15k steps (ballpark, from memory)")
    ],
    "Hopper-v5": [
        (75_000, 3100.0, "x35f's PyTorch MBPO (jiangsy/mbpo_pytorch#5): about 3,100 at 75k"),
        (112_500, 3000.0, "MBPO paper, Fig. 2: about 3,000 by 100k-125k steps (ballpark, from memory)"),
    ],
}
# Returns whose first crossing the per-run table reports (InvertedPendulum's 1,000 is its maximum: solved).
THRESHOLDS: dict[str, tuple[float, ...]] = {"InvertedPendulum-v5": (1000.0,), "Hopper-v5": (1000.0, 2000.0, 3000.0)}


def read_runs(out: Path) -> dict[str, list[tuple[int, pd.DataFrame, dict[str, Any] | None]]]:
    """algo -> [(seed, curve, run.json or ``None`` while unfinished)] for every ``curve.csv`` under ``out``."""
    runs: dict[str, list[tuple[int, pd.DataFrame, dict[str, Any] | None]]] = {}
    for path in sorted(out.glob("*/seed_*/curve.csv")):
        frame = pd.read_csv(path)
        if len(frame):
            record_path = path.parent / "run.json"
            record = json.loads(record_path.read_text()) if record_path.is_file() else None
            seed = int(path.parent.name.removeprefix("seed_"))
            runs.setdefault(path.parent.parent.name, []).append((seed, frame, record))
    return runs


def first_crossing(frame: pd.DataFrame, threshold: float) -> int | None:
    """The first evaluated env step whose mean return reaches ``threshold``, or ``None``."""
    hit = frame.loc[frame["mean_return"] >= threshold, "timesteps"]
    return int(hit.iloc[0]) if len(hit) else None


def report(out: Path, env_id: str | None = None) -> str:
    """Write ``curves.png`` and ``summary.md`` for the runs under ``out``; return the summary.

    :param out: the runs' folder (``<algo>/seed_<n>/``).
    :param env_id: the task, for its reference points and thresholds (default: the folder's name).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = read_runs(out)
    if not runs:
        raise SystemExit(f"report: no */seed_*/curve.csv under {out}")
    env_id = env_id or out.name
    thresholds = THRESHOLDS.get(env_id, ())
    fig, ax = plt.subplots(figsize=(6, 4))
    lines = [
        f"# {out.name}: return vs env steps (deterministic evaluation)",
        "",
        "Mean ± sample standard deviation over seeds, at the last step every seed has reached.",
        "",
        "| algo | seeds | steps | final return (mean ± std over seeds) |",
        "|---|---:|---:|---:|",
    ]
    for algo, seeds in sorted(runs.items()):
        n = min(len(frame) for _, frame, _ in seeds)
        steps = seeds[0][1]["timesteps"].to_numpy()[:n]
        values = np.stack([frame["mean_return"].to_numpy()[:n] for _, frame, _ in seeds])
        mean = values.mean(0)
        # each seed thin (an unfinished one as far as it got), the mean over seeds thick where all have reached
        label = f"{algo} (1 seed)" if len(seeds) == 1 else f"{algo} (mean of {len(seeds)} seeds)"
        (line,) = ax.plot(steps, mean, linewidth=2, label=label)
        for _, frame, _ in seeds:
            ax.plot(frame["timesteps"], frame["mean_return"], color=line.get_color(), linewidth=0.8, alpha=0.45)
        # the sample SD of one seed is undefined: say so rather than print a spread of 0
        spread = f" ± {values[:, -1].std(ddof=1):.1f}" if len(seeds) > 1 else " (one seed: no SD)"
        lines.append(f"| {algo} | {len(seeds)} | {int(steps[-1])} | {mean[-1]:.1f}{spread} |")
    header = " | ".join(f"first >= {t:,.0f}" for t in thresholds)
    lines += [
        "",
        "Per run:",
        "",
        f"| algo | seed | status | steps | final return | {header + ' | ' if header else ''}best return | wall s | env steps/s |",
        "|---|---:|---|---:|---:|" + "---:|" * len(thresholds) + "---:|---:|---:|",
    ]
    for algo, seeds in sorted(runs.items()):
        for seed, frame, record in seeds:
            crossings = "".join(f" {first_crossing(frame, t) or 'never'} |" for t in thresholds)
            status = "finished" if record is not None else "unfinished"
            wall = float(frame["wall_s"].iloc[-1])
            lines.append(
                f"| {algo} | {seed} | {status} | {int(frame['timesteps'].iloc[-1])} | {frame['mean_return'].iloc[-1]:.1f} |"
                f"{crossings} {frame['mean_return'].max():.1f} | {wall:,.0f} | "
                f"{(record or {}).get('env_steps_per_s', round(frame['timesteps'].iloc[-1] / wall, 2) if wall else '')} |"
            )
    reference = PAPER_REFERENCE.get(env_id, [])
    if reference:
        # points far beyond the runs' budget are listed, not drawn: they would squeeze the curves into a corner
        last = max(int(frame["timesteps"].iloc[-1]) for seeds in runs.values() for _, frame, _ in seeds)
        drawn = [r for r in reference if r[0] <= 1.25 * last]
        lines += ["", "Published reference points (approximate; within this plot's range drawn as black stars):", ""]
        lines += [
            f"- {steps:,} steps: {value:,.0f} ({source}){'' if steps <= 1.25 * last else '; beyond this plot'}"
            for steps, value, source in reference
        ]
        if drawn:
            ax.plot([r[0] for r in drawn], [r[1] for r in drawn], "k*", markersize=9, label="published (approx.)")
    ax.set_xlabel("env steps")
    ax.set_ylabel("return")
    ax.set_title(out.name)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=120)
    plt.close(fig)
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train and evaluate (algo, seed) runs one after the other")
    run.add_argument("--env", default="InvertedPendulum-v5")
    run.add_argument("--algos", nargs="+", default=["mbpo", "sac"], choices=["mbpo", "sac"])
    run.add_argument("--seeds", nargs="+", type=int, default=[0])
    run.add_argument("--timesteps", type=int, default=None, help="default: the YAML's n_timesteps")
    run.add_argument("--eval-freq", type=int, default=1000)
    run.add_argument("--eval-episodes", type=int, default=5)
    run.add_argument(
        "--hyperparams", nargs="*", default=[], metavar="KEY=VALUE", help="overrides, applied where they are parameters"
    )
    run.add_argument("--hyperparams-dir", default=str(MUJOCO_HYPERPARAMS))
    run.add_argument("--device", default="auto")
    run.add_argument("--num-threads", type=int, default=1)
    run.add_argument("--progress", action="store_true")
    run.add_argument(
        "--checkpoint-interval-s",
        type=float,
        default=DEFAULT_CHECKPOINT_INTERVAL_S,
        help="wall-time seconds between checkpoints (default: 15 minutes; 0: none by time)",
    )
    run.add_argument("--checkpoint-freq", type=int, default=None, help="env steps between checkpoints (default: none by steps)")
    run.add_argument("--out", default=None, help="default: results/experiments/mbpo-mujoco/<env>")
    rep = sub.add_parser("report", help="plot and summarise the runs under --out")
    rep.add_argument("--out", required=True)
    rep.add_argument("--env", default=None, help="the task, for its published reference points (default: the folder's name)")
    args = parser.parse_args(argv)
    if args.command == "report":
        print(report(Path(args.out), args.env))
        return
    args.out = args.out or f"results/experiments/mbpo-mujoco/{args.env}"
    args.checkpoint_interval_s = args.checkpoint_interval_s or None
    overrides = split_overrides(parse_overrides(args.hyperparams), args.algos)
    for algo in args.algos:
        for seed in args.seeds:
            record = finished_run(Path(args.out), algo, seed, args.timesteps)
            if record is not None:
                print(f"{algo} seed {seed}: finished earlier ({record['timesteps']} steps), skipped")
                continue
            record = run_one(args, algo, seed, overrides[algo])
            print(
                f"{algo} seed {seed}: final return {record['final_mean_return']}, {record['wall_s']} s, {record['env_steps_per_s']} steps/s"
            )
    print(report(Path(args.out), args.env))


if __name__ == "__main__":
    main()
