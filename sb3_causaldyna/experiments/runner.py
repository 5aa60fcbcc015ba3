"""``causaldyna-experiment``: the paper's experiments, one command per protocol.

::

    causaldyna-experiment ood --env PuckMass-v0 --algos causaldyna mbpo sac --seeds 0 1 2 --timesteps 30000 --out results/puck-ood
    causaldyna-experiment unbalanced --env PuckMass-v0 --out results/puck-unbalanced
    causaldyna-experiment report --out results/puck-ood

Env ids: the protocol picks the setting. With ``unbalanced``, a base id (``PuckMass-v0``) becomes
its ``...Unbalanced-v0`` variant; an id that already names a setting is taken as given and must
match the protocol (the env's preset is checked), so ``ood --env PuckMassUnbalanced-v0`` is refused.

Every cell (method x seed) gets the same budget, evaluation and checkpoint settings; hyperparameters
come from ``sb3_causaldyna/hyperparams/<algo>.yml`` (see :mod:`sb3_causaldyna.experiments.config`),
with ``--hyperparams key=value`` applied to every method that has the key. Cells run in parallel
processes, one torch thread each. Rerunning the same command skips finished cells and resumes the
others from their last checkpoint; a larger ``--timesteps`` extends finished cells.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from sb3_causaldyna.evaluation.protocols import check_protocol, infer_protocol, training_support, varied_property
from sb3_causaldyna.experiments.cell import THREAD_ENV_VARS, CellSpec, limit_threads, run_cell
from sb3_causaldyna.experiments.config import ALGORITHMS, load_config, parse_overrides, split_overrides
from sb3_causaldyna.experiments.records import available_cores, command_line, read_json, write_json
from sb3_causaldyna.experiments.report import build_report

#: Learning-curve evaluations per budget when ``--eval-freq`` is not given.
DEFAULT_EVALUATIONS = 25
#: Evaluations between checkpoints when ``--checkpoint-freq`` is not given.
DEFAULT_EVALS_PER_CHECKPOINT = 5


def resolve_env_id(env_id: str, protocol: str) -> str:
    """The env id a protocol runs on (see the module docstring for the rule).

    :raises ValueError: if the id names the other setting or the unbalanced variant is not registered.
    """
    import gymnasium as gym

    import sb3_causaldyna_envs  # noqa: F401  (registers the ids)

    check_protocol(protocol)
    match = re.fullmatch(r"(?P<prefix>.*?)(?P<name>[^:/]+?)(?P<unbalanced>Unbalanced)?-v(?P<version>\d+)", env_id)
    if match is None:
        return env_id
    if protocol == "ood" and match["unbalanced"]:
        raise ValueError(
            f"--env {env_id} is the unbalanced setting; use the `unbalanced` protocol, or the id without 'Unbalanced' for `ood`"
        )
    if protocol == "unbalanced" and not match["unbalanced"]:
        candidate = f"{match['prefix']}{match['name']}Unbalanced-v{match['version']}"
        if candidate not in gym.registry:
            raise ValueError(f"--env {env_id}: the unbalanced protocol needs {candidate}, which is not registered")
        return candidate
    return env_id


def _check_env(env_id: str, protocol: str, env_kwargs: dict[str, Any]) -> tuple[float, float]:
    """Make the env once: check that its setting matches the protocol; return the training support of its varied property."""
    import gymnasium as gym

    env = gym.make(env_id, **env_kwargs)
    try:
        found = infer_protocol(env)
        if found != protocol:
            raise ValueError(f"--env {env_id} is a {found!r} setting (from its preset / training distribution), not {protocol!r}")
        return training_support(env, varied_property(env))
    finally:
        env.close()


@contextlib.contextmanager
def _child_thread_env() -> Iterator[None]:
    """Thread limits in the environment the worker processes inherit (they must hold before torch is imported there)."""
    saved = {var: os.environ.get(var) for var in THREAD_ENV_VARS}
    os.environ.update({var: "1" for var in THREAD_ENV_VARS})
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def run_cells(specs: Sequence[CellSpec], n_jobs: int, verbose: int = 1) -> list[dict[str, Any]]:
    """Run cells, ``n_jobs`` at a time in separate processes (in this process when ``n_jobs == 1``)."""
    if n_jobs <= 1 or len(specs) <= 1:
        return [run_cell(spec, verbose) for spec in specs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    results: list[dict[str, Any]] = []
    # spawn, not fork: a forked child would inherit the parent's torch thread pools
    with (
        _child_thread_env(),
        ProcessPoolExecutor(min(n_jobs, len(specs)), mp_context=mp.get_context("spawn"), initializer=limit_threads) as pool,
    ):
        futures = [(spec, pool.submit(run_cell, spec, verbose)) for spec in specs]
        for spec, future in futures:
            try:
                results.append(future.result())
            except BrokenProcessPool as exc:  # a worker died (killed, out of memory): its checkpoint stays for the rerun
                results.append({"status": "failed", "error": f"{spec.name}: worker process died: {exc}"})
    return results


def run_experiment(
    protocol: str,
    env_id: str,
    out: str | Path,
    algos: Sequence[str] = ("causaldyna", "mbpo", "sac"),
    seeds: Sequence[int] = (0, 1, 2),
    timesteps: int | None = None,
    hyperparams: dict[str, Any] | None = None,
    n_jobs: int | None = None,
    eval_freq: int | None = None,
    eval_episodes: int = 10,
    sweep_episodes: int = 10,
    checkpoint_freq: int | None = None,
    device: str = "cpu",
    hyperparams_dir: str | Path | None = None,
    command: str | None = None,
    report: bool = True,
    verbose: int = 1,
) -> list[dict[str, Any]]:
    """Train and evaluate every (method, seed) cell of one protocol, then write the report.

    :param protocol: ``"ood"`` or ``"unbalanced"``.
    :param env_id: the env id (resolved by :func:`resolve_env_id`).
    :param out: the experiment folder.
    :param algos: method names of :data:`~sb3_causaldyna.experiments.config.ALGORITHMS`.
    :param seeds: training seeds.
    :param timesteps: the budget of every cell (default: the YAML's ``n_timesteps``, which must then agree between methods).
    :param hyperparams: overrides, applied to every method that has the key.
    :param n_jobs: parallel processes (default: the cores available).
    :param eval_freq: env steps between learning-curve points (default: 1/25 of the YAML budget of the first method).
    :param eval_episodes: episodes per value / draws per group at each point.
    :param sweep_episodes: episodes per value of the final sweep.
    :param checkpoint_freq: env steps between checkpoints (default: 5 evaluations).
    :param device: torch device of every cell.
    :param hyperparams_dir: folder of the YAML files (default: the package's).
    :param command: the command line to record (default: a description of this call).
    :param report: write the report at the end.
    :param verbose: 1 prints one line per cell event.
    :return: the result of every cell.
    """
    check_protocol(protocol)
    env_id = resolve_env_id(env_id, protocol)
    out = Path(out)
    if command is None:  # called from Python, not from main(): record the call
        command = f"run_experiment({protocol!r}, {env_id!r}, out={str(out)!r}, algos={list(algos)}, seeds={list(seeds)}, timesteps={timesteps!r}, hyperparams={hyperparams!r})"
    overrides = dict(hyperparams or {})
    if not algos or not seeds:
        raise ValueError("--algos and --seeds need at least one value each")
    if len(set(seeds)) != len(seeds) or len(set(algos)) != len(algos):
        raise ValueError(f"duplicate values in --algos {list(algos)} or --seeds {list(seeds)}")
    applied = split_overrides(overrides, algos)
    configs = {algo: load_config(algo, env_id, applied[algo], hyperparams_dir) for algo in algos}
    if timesteps is None:
        budgets = {algo: c.n_timesteps for algo, c in configs.items()}
        if None in budgets.values() or len(set(budgets.values())) != 1:
            raise ValueError(f"the YAML budgets (n_timesteps) differ or are missing: {budgets}; give --timesteps")
        timesteps = next(iter(budgets.values()))
    default_budget = configs[algos[0]].n_timesteps or timesteps
    for config in configs.values():  # the records show the budget actually used
        config.entry["n_timesteps"] = int(timesteps)
    eval_freq = int(eval_freq or max(1, default_budget // DEFAULT_EVALUATIONS))
    checkpoint_freq = int(checkpoint_freq or eval_freq * DEFAULT_EVALS_PER_CHECKPOINT)
    for name, value in (
        ("--timesteps", timesteps),
        ("--eval-freq", eval_freq),
        ("--eval-episodes", eval_episodes),
        ("--sweep-episodes", sweep_episodes),
        ("--checkpoint-freq", checkpoint_freq),
    ):
        if int(value) < 1:
            raise ValueError(f"{name}={value!r} must be >= 1")
    env_kwargs = {algo: c.env_kwargs for algo, c in configs.items()}
    if len({repr(sorted(k.items())) for k in env_kwargs.values()}) != 1:
        raise ValueError(f"env_kwargs differ between methods ({env_kwargs}): the methods would not solve the same task")
    support = _check_env(env_id, protocol, next(iter(env_kwargs.values())))

    out.mkdir(parents=True, exist_ok=True)
    record = read_json(out / "experiment.json") or {}
    for key, value in (("protocol", protocol), ("env_id", env_id)):
        if record.get(key, value) != value:
            raise ValueError(f"{out} holds a {record[key]!r} experiment ({key}), not {value!r}; use another --out")
    record.update(
        protocol=protocol,
        env_id=env_id,
        algos=list(dict.fromkeys([*record.get("algos", []), *algos])),
        seeds=sorted(set(record.get("seeds", [])) | set(seeds)),
        timesteps=timesteps,
        eval_freq=eval_freq,
        eval_episodes=eval_episodes,
        sweep_episodes=sweep_episodes,
        checkpoint_freq=checkpoint_freq,
        overrides=overrides,
        overrides_applied=applied,
        training_support=list(support),
        invocations=[
            *record.get("invocations", []),
            {"command": command, "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "timesteps": timesteps},
        ],
    )
    write_json(out / "experiment.json", record)

    specs = [
        CellSpec(
            str(out),
            protocol,
            env_id,
            configs[algo],
            seed,
            timesteps,
            eval_freq,
            eval_episodes,
            sweep_episodes,
            checkpoint_freq,
            device,
            command,
        )
        for seed in seeds
        for algo in algos
    ]
    results = run_cells(specs, n_jobs or available_cores(), verbose)
    if report:
        path = build_report(out)
        if verbose:
            print(f"report: {path}", flush=True)
    return results


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``causaldyna-experiment``."""
    parser = argparse.ArgumentParser(
        prog="causaldyna-experiment", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="protocol", required=True)
    for protocol, help_text in (
        ("ood", "out-of-distribution property (paper 5.2)"),
        ("unbalanced", "unbalanced training distribution (paper 5.3)"),
    ):
        p = sub.add_parser(protocol, help=help_text)
        p.add_argument(
            "--env",
            required=True,
            help="env id; a base id gets the protocol's variant (PuckMass-v0 -> PuckMassUnbalanced-v0 for unbalanced)",
        )
        p.add_argument("--algos", nargs="+", default=["causaldyna", "mbpo", "sac"], choices=sorted(ALGORITHMS))
        p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
        p.add_argument("--timesteps", type=int, default=None, help="budget of every cell (default: the YAML's n_timesteps)")
        p.add_argument("--out", required=True, help="experiment folder (rerun with the same one to resume)")
        p.add_argument(
            "--hyperparams",
            nargs="+",
            default=[],
            metavar="KEY=VALUE",
            help="overrides, applied to every method that has the key",
        )
        p.add_argument("--hyperparams-dir", default=None, help="folder of <algo>.yml (default: the package's)")
        p.add_argument("--n-jobs", type=int, default=None, help="parallel processes (default: the cores available)")
        p.add_argument(
            "--eval-freq",
            type=int,
            default=None,
            help=f"env steps between learning-curve points (default: YAML budget / {DEFAULT_EVALUATIONS})",
        )
        p.add_argument("--eval-episodes", type=int, default=10, help="episodes per value / draws per group at each point")
        p.add_argument("--sweep-episodes", type=int, default=10, help="episodes per value of the final sweep")
        p.add_argument(
            "--checkpoint-freq",
            type=int,
            default=None,
            help=f"env steps between checkpoints (default: {DEFAULT_EVALS_PER_CHECKPOINT} evaluations)",
        )
        p.add_argument("--device", default="cpu")
        p.add_argument("--no-report", action="store_true", help="skip the report at the end")
        p.add_argument("-q", "--quiet", action="store_true")
    p = sub.add_parser("report", help="(re)build the report of an experiment folder")
    p.add_argument("--out", required=True)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``causaldyna-experiment``; returns the exit status (1 if a cell failed)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.protocol == "report":
        print(build_report(args.out))
        return 0
    results = run_experiment(
        args.protocol,
        args.env,
        args.out,
        algos=args.algos,
        seeds=args.seeds,
        timesteps=args.timesteps,
        hyperparams=parse_overrides(args.hyperparams),
        n_jobs=args.n_jobs,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        sweep_episodes=args.sweep_episodes,
        checkpoint_freq=args.checkpoint_freq,
        device=args.device,
        hyperparams_dir=args.hyperparams_dir,
        command=command_line(argv),
        report=not args.no_report,
        verbose=0 if args.quiet else 1,
    )
    failed = [r for r in results if r.get("status") == "failed"]
    for r in failed:
        print(f"failed: {r.get('error')}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
