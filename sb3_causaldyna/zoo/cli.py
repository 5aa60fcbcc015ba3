"""Command-line entry points: rl-zoo3's train / enjoy / record_video with the package's algorithms and envs.

Each entry point registers ``causaldyna`` and ``mbpo`` with rl-zoo3 (:func:`register_algorithms`),
imports :mod:`sb3_causaldyna_envs` (which registers the task ids), then hands over to rl-zoo3's own
entry point with the remaining arguments, so every rl-zoo3 flag works as documented there.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import runpy
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NoReturn

import rl_zoo3.enjoy
import rl_zoo3.train
from rl_zoo3.utils import ALGOS

import sb3_causaldyna_envs  # noqa: F401  (registers the task ids with Gymnasium)
from sb3_causaldyna._startup import EXIT_SIGINT, started
from sb3_causaldyna.common.checks import check_budget
from sb3_causaldyna.hyperparams.schema import unknown_key_hint
from sb3_causaldyna.zoo.exp_manager import (
    SETUP_ERRORS,
    CausalDynaExperimentManager,
    ConfigurationError,
    OptimizationInterrupted,
    one_line_message,
    replaced,
)
from sb3_causaldyna.zoo.registry import register_algorithms
from sb3_causaldyna.zoo.tuning import DEFAULT_HEARTBEAT_INTERVAL
from sb3_causaldyna.zoo.wrappers import EpisodeFSRRecorder

#: Set to 1 to get Python's traceback instead of the one-line error message.
TRACEBACK_ENV_VAR = "CAUSALDYNA_TRACEBACK"

DEFAULT_FINAL_EVAL_EPISODES = 10

TRAIN_HELP = f"""\
causaldyna-train: rl-zoo3's train (all its options below) with the algorithms causaldyna and mbpo.
  - default --conf-file: the package's hyperparams/<algo>.yml (causaldyna.yml, mbpo.yml, sac.yml)
  - --optimize: objective = mean fractional success on the env's test distribution (test_distributions);
    default --storage <log-folder>/<algo>/optuna/<study>.log and
    --study-name <algo>_<env>_<n_timesteps>-steps_<digest of the other settings trials share>,
    so rerunning the same command resumes the study; a study with other settings is refused
  - -n N: the budget in env steps, N >= 1 (rl-zoo3 reads N <= 0 as the YAML's n_timesteps: refused here);
    without -n the YAML's n_timesteps, which must be >= 1 too
  - python -m rl_zoo3.train cannot take --algo causaldyna / mbpo (rl-zoo3 fixes the choices before it imports
    --gym-packages): this command takes the same options
  - --progress alone shows the progress bar and the final lines; add --verbose 1 for SB3's logger tables
Extra options of causaldyna-train:
  --final-eval-episodes N   episodes per group of the final fractional-success evaluation
                            (default {DEFAULT_FINAL_EVAL_EPISODES}; 0 skips it)
  --heartbeat-interval S    --optimize: seconds between heartbeats of a running trial; a trial without
                            one for 2*S seconds (its worker died) is failed and run again once
                            (default {DEFAULT_HEARTBEAT_INTERVAL})
Errors are reported in one line; set {TRACEBACK_ENV_VAR}=1 for the traceback.
"""


def _fail(prog: str, message: str, exc: BaseException | None = None) -> NoReturn:
    """Report a usage / configuration error in one line and exit with status 2 (as argparse does)."""
    if exc is not None and os.environ.get(TRACEBACK_ENV_VAR) == "1":
        raise exc
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


@contextlib.contextmanager
def _argv(prog: str, args: Sequence[str]) -> Iterator[None]:
    """rl-zoo3's entry points parse ``sys.argv``: set it for the call, and restore it after."""
    saved = sys.argv
    sys.argv = [prog, *args]
    try:
        yield
    finally:
        sys.argv = saved


def _pop_option(args: list[str], option: str, default: str) -> tuple[list[str], str]:
    """Remove ``option VALUE`` / ``option=VALUE`` from ``args`` (an option rl-zoo3's parser does not know)."""
    value, rest, i = default, [], 0
    while i < len(args):
        if args[i] == option:
            if i + 1 >= len(args):
                raise ConfigurationError(f"{option} expects a value")
            value, i = args[i + 1], i + 2
            continue
        if args[i].startswith(option + "="):
            value = args[i].split("=", 1)[1]
        else:
            rest.append(args[i])
        i += 1
    return rest, value


#: rl-zoo3's option for hyperparameter overrides (``key:value`` items).
HYPERPARAMS_FLAGS = ("-params", "--hyperparams")


def _merged_hyperparams(args: list[str]) -> list[str]:
    """``-params`` given more than once as one ``-params`` (rl-zoo3 keeps only the last one's items, silently).

    :raises ConfigurationError: for a key given twice (rl-zoo3 keeps the last value, silently), as the runner does.
    """
    rest, items, i = [], [], 0
    while i < len(args):
        if args[i] not in HYPERPARAMS_FLAGS:
            rest.append(args[i])
            i += 1
            continue
        i += 1
        while i < len(args) and not args[i].startswith("-"):
            items.append(args[i])
            i += 1
    keys = [item.split(":")[0] for item in items]
    repeated = sorted({key for key in keys if keys.count(key) > 1})
    if repeated:
        raise ConfigurationError(f"-params: {', '.join(map(repr, repeated))} given twice; give each key once")
    flags = sum(a in HYPERPARAMS_FLAGS for a in args)
    return [*rest, "-params", *items] if flags > 1 else args


def _with_default_folder(args: list[str]) -> list[str]:
    """enjoy / record_video read models from ``-f``: default to ``logs``, where train writes (rl-zoo3 defaults to its hub folder)."""
    if any(a in ("-f", "--folder") or a.startswith("--folder=") for a in args):
        return args
    return ["-f", "logs", *args]


class _TrainCall:
    """One ``train`` call: builds the manager rl-zoo3 asks for and remembers it."""

    def __init__(self, **manager_kwargs: Any):
        self.manager_kwargs = manager_kwargs
        self.manager: CausalDynaExperimentManager | None = None

    def make_manager(self, *args: Any, **kwargs: Any) -> CausalDynaExperimentManager:
        self.manager = CausalDynaExperimentManager(*args, **self.manager_kwargs, **kwargs)
        return self.manager


def _int_option(args: list[str], option: str, default: int, minimum: int) -> tuple[list[str], int]:
    """Remove ``option VALUE`` from ``args`` and return it as an integer >= ``minimum``."""
    args, text = _pop_option(args, option, str(default))
    try:
        value = int(text)
    except ValueError:
        value = minimum - 1
    if value < minimum:
        raise ConfigurationError(f"{option} {text!r}: expected an integer >= {minimum}")
    return args, value


class _SilentParser(argparse.ArgumentParser):
    """A parser that raises instead of printing a usage and exiting (for reading one option ahead of rl-zoo3)."""

    def error(self, message: str) -> NoReturn:
        raise argparse.ArgumentError(None, message)


def _peek_option(args: Sequence[str], *names: str) -> str | None:
    """The value of an option as rl-zoo3's parser will read it (``-n5``, ``--n-timesteps=5``, abbreviations), or ``None``.

    Read ahead of rl-zoo3, silently: bad syntax (a missing value) is left to rl-zoo3's parser to report.
    """
    parser = _SilentParser(add_help=False)
    parser.add_argument(*names, dest="value", default=None)
    try:
        return parser.parse_known_args(list(args))[0].value
    except argparse.ArgumentError:
        return None


def _check_budget_option(args: Sequence[str]) -> None:
    """A ``-n`` / ``--n-timesteps`` on the command line must be a budget >= 1 (the package's one budget rule).

    rl-zoo3 reads ``-n`` <= 0 as "train the YAML's ``n_timesteps``", so ``-n -5`` would silently train the
    full budget; its default (-1, no ``-n``) still means the YAML's. A value that is not an integer is left to
    rl-zoo3's parser, which refuses it.

    :raises ConfigurationError: ``-n=<value> must be ...`` (:data:`~sb3_causaldyna.common.checks.BUDGET_RULE`).
    """
    text = _peek_option(args, "-n", "--n-timesteps")
    try:
        value = None if text is None else int(text)
    except ValueError:
        return
    if value is not None:
        try:
            check_budget("-n", value)
        except ValueError as exc:
            raise ConfigurationError(str(exc)) from exc


def _check_algo_option(args: Sequence[str]) -> None:
    """``--algo`` must name a registered algorithm: one line, not argparse's usage of every rl-zoo3 option first.

    :raises ConfigurationError: naming the value, the closest algorithm and the allowed ones.
    """
    algo = _peek_option(args, "--algo")
    if algo is not None and algo not in ALGOS:
        allowed = sorted(ALGOS)
        raise ConfigurationError(f"--algo {algo!r}: unknown (allowed are {allowed}){unknown_key_hint(algo, allowed)}")


def _quiet_by_default(args: list[str]) -> list[str]:
    """``--progress`` without a verbosity: the bar and the final lines, not SB3's logger table at every log interval.

    ``-verbose N`` (rl-zoo3's single-dash style) is accepted as ``--verbose N``.
    """
    args = ["--verbose" if a == "-verbose" else a for a in args]
    explicit = any(a == "--verbose" or a.startswith("--verbose=") for a in args)
    if "--progress" in args and not explicit:
        return [*args, "--verbose", "0"]
    return args


def train_main(argv: Sequence[str] | None = None) -> None:
    """``causaldyna-train``: rl-zoo3's ``train`` (training, or ``--optimize``) for causaldyna, mbpo, sac, ...

    :param argv: the arguments (default: ``sys.argv[1:]``).
    :raises SystemExit: with status 2 and a one-line message for a configuration error.
    """
    started()  # from here on Ctrl-C is handled below
    prog = "causaldyna-train"
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        args, final_eval_episodes = _int_option(args, "--final-eval-episodes", DEFAULT_FINAL_EVAL_EPISODES, 0)
        args, heartbeat_interval = _int_option(args, "--heartbeat-interval", DEFAULT_HEARTBEAT_INTERVAL, 1)
        args = _merged_hyperparams(args)
        register_algorithms()
        _check_algo_option(args)
        _check_budget_option(args)
    except ConfigurationError as exc:
        _fail(prog, str(exc))
    if "-h" in args or "--help" in args:
        print(TRAIN_HELP)
    args = _quiet_by_default(args)
    call = _TrainCall(final_eval_episodes=final_eval_episodes, heartbeat_interval=heartbeat_interval)
    # train() builds its ExperimentManager from a module-level name: point it at ours for this call.
    with _argv(prog, args), replaced(rl_zoo3.train, "ExperimentManager", call.make_manager):
        try:
            rl_zoo3.train.train()
        except ConfigurationError as exc:
            _fail(prog, str(exc), exc)
        except (ValueError, AssertionError, ImportError) as exc:
            # before the manager exists, train() is still checking its arguments (e.g. an unknown --env);
            # afterwards an error is a genuine failure of training and keeps its traceback
            if call.manager is not None:
                raise
            _fail(prog, one_line_message(exc), exc)
        except KeyboardInterrupt as exc:
            # (rl-zoo3 catches Ctrl-C during training itself and saves the model; --optimize says how to resume)
            print(f"{prog}: {exc if isinstance(exc, OptimizationInterrupted) else 'interrupted (Ctrl-C)'}", file=sys.stderr)
            raise SystemExit(EXIT_SIGINT) from None


def _run_tool(prog: str, args: Sequence[str], run: Callable[[], Any]) -> None:
    started()  # Ctrl-C is rl-zoo3's from here on
    register_algorithms()
    try:
        _check_algo_option(args)
    except ConfigurationError as exc:
        _fail(prog, str(exc))
    with _argv(prog, _with_default_folder(list(args))):
        try:
            run()
        except SETUP_ERRORS as exc:
            _fail(prog, one_line_message(exc), exc)


def enjoy_main(argv: Sequence[str] | None = None) -> None:
    """``causaldyna-enjoy``: rl-zoo3's ``enjoy`` (``-f`` defaults to ``logs``), ending with the episodes' mean
    fractional success (the paper's metric) after rl-zoo3's mean reward.

    :param argv: the arguments (default: ``sys.argv[1:]``).
    """
    recorders: list[EpisodeFSRRecorder] = []
    create_test_env = rl_zoo3.enjoy.create_test_env

    def recorded_test_env(*args: Any, **kwargs: Any) -> EpisodeFSRRecorder:
        recorders.append(EpisodeFSRRecorder(create_test_env(*args, **kwargs)))
        return recorders[-1]

    # enjoy() builds its env from a module-level name
    with replaced(rl_zoo3.enjoy, "create_test_env", recorded_test_env):
        _run_tool("causaldyna-enjoy", sys.argv[1:] if argv is None else argv, rl_zoo3.enjoy.enjoy)
    for recorder in recorders:
        summary = recorder.summary()
        if summary is not None:
            print(summary)


def record_video_main(argv: Sequence[str] | None = None) -> None:
    """``causaldyna-record-video``: rl-zoo3's ``record_video`` (``-f`` defaults to ``logs``).

    ``rl_zoo3.record_video`` is a script (its code runs under ``if __name__ == "__main__"``), so it
    is run as ``__main__`` with :func:`runpy.run_module`; the algorithms registered here are visible to it
    because it imports the same ``ALGOS`` dict.

    :param argv: the arguments (default: ``sys.argv[1:]``).
    """
    _run_tool(
        "causaldyna-record-video",
        sys.argv[1:] if argv is None else argv,
        lambda: runpy.run_module("rl_zoo3.record_video", run_name="__main__"),
    )


def plot_main(argv: Sequence[str] | None = None) -> None:
    """``causaldyna-plot`` (:func:`sb3_causaldyna.zoo.plot.plot_main`).

    Imported when called: ``python -m sb3_causaldyna.zoo.plot`` must find the module not yet imported by the package
    (runpy warns otherwise).
    """
    from sb3_causaldyna.zoo import plot

    plot.plot_main(argv)


COMMANDS: dict[str, Callable[[Sequence[str] | None], None]] = {
    "train": train_main,
    "enjoy": enjoy_main,
    "record-video": record_video_main,
    "plot": plot_main,
}


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m sb3_causaldyna.zoo {train,enjoy,record-video,plot} ...``."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in COMMANDS:
        usage = "usage: python -m sb3_causaldyna.zoo {" + ",".join(COMMANDS) + "} [rl-zoo3 options]"
        if args and args[0] in ("-h", "--help"):
            print(usage)
            return
        print(usage, file=sys.stderr)
        raise SystemExit(2)
    COMMANDS[args[0]](args[1:])
