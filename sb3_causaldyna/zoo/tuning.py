"""Optuna studies that survive killed workers, resume without repeating trials and never mix budgets.

- :func:`open_storage` opens the ``--storage`` of rl-zoo3 (a ``*.log`` journal file or an RDB URL:
  SQLite, PostgreSQL, MySQL) with Optuna's heartbeat: every running trial records a heartbeat every
  ``heartbeat_interval`` seconds, and a trial whose last one is older than twice that (a worker that
  was killed or lost its machine) is set to ``FAIL`` by the next worker that starts a trial, then
  queued again with the same parameters (``max_retry`` times, Optuna's
  :class:`~optuna.storages.RetryHeartbeatStaleTrialCallback`). Optuna implements heartbeats for RDB
  storages only; :class:`JournalFileStorageWithHeartbeat` adds them to the journal file, and repairs a
  journal whose last record was cut short before it appends (:func:`repair_torn_record`).
- :func:`resumed_sampler_seed`: a study resumed with the same ``--seed`` gets a sampler seed of its
  own, so that it does not draw the parameters of the study's first trials again.
- :func:`comparable_settings` / :func:`check_comparable`: what must be equal for two trials to be
  ranked against each other (budget, evaluation schedule, fixed hyperparameters, envs); the default
  study name carries the budget and a digest of the rest, and a run that joins a named study with
  other settings is refused.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.exceptions import ExperimentalWarning, UpdateFinishedTrialError
from optuna.storages import BaseStorage, JournalStorage, RetryHeartbeatStaleTrialCallback
from optuna.storages._heartbeat import BaseHeartbeat
from optuna.storages.journal import JournalFileBackend
from optuna.storages.journal._file import get_lock_file
from optuna.trial import FrozenTrial, TrialState

#: Seconds between two heartbeats of a running trial (``--heartbeat-interval``). A trial is stale,
#: and failed, after twice this long without one (Optuna's default grace period).
DEFAULT_HEARTBEAT_INTERVAL = 60

#: How often a stale trial is rerun with the same parameters before it is left failed (a trial
#: that kills its worker every time, e.g. by running out of memory, must not be retried forever).
STALE_TRIAL_RETRIES = 1

#: Study user attribute holding :func:`comparable_settings` of the run that created the study.
SETTINGS_ATTR = "comparable_settings"

#: Trial user attribute naming the worker (``host:pid``) that ran the trial.
WORKER_ATTR = "worker"


class JournalFileStorageWithHeartbeat(JournalStorage, BaseHeartbeat):
    """Optuna's journal file storage with the heartbeat Optuna has for RDB storages only.

    A heartbeat is the system attribute ``"heartbeat"`` of the running trial (seconds since the
    epoch, by the clock of the worker), written every ``heartbeat_interval`` seconds by Optuna's own
    heartbeat thread while ``study.optimize`` runs the trial. A running trial is stale once the
    later of its last heartbeat and its start lies more than ``grace_period`` seconds in the past;
    Optuna's ``fail_stale_trials`` (run before each new trial) then fails it and calls
    ``heartbeat_stale_trial_callback``. Workers sharing the file on several machines need clocks
    that agree to well within ``grace_period``.

    :param path: the journal file (created with its folder if needed).
    :param heartbeat_interval: seconds between heartbeats, a positive integer.
    :param grace_period: seconds without heartbeat after which a running trial is stale (default
        ``2 * heartbeat_interval``).
    :param heartbeat_stale_trial_callback: called with ``(study, failed_trial)`` for every stale trial
        that was failed (e.g. :class:`~optuna.storages.RetryHeartbeatStaleTrialCallback`).
    """

    HEARTBEAT_KEY = "heartbeat"

    def __init__(
        self,
        path: str,
        heartbeat_interval: int,
        grace_period: int | None = None,
        heartbeat_stale_trial_callback: Callable[[optuna.Study, FrozenTrial], None] | None = None,
    ):
        if heartbeat_interval < 1:
            raise ValueError(f"heartbeat_interval={heartbeat_interval!r}: expected a positive integer (seconds)")
        if grace_period is not None and grace_period < 1:
            raise ValueError(f"grace_period={grace_period!r}: expected a positive integer (seconds) or None")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        backend = JournalFileBackend(path)
        repair_torn_record(path, backend)
        try:
            super().__init__(backend)
        except ValueError as exc:  # json.JSONDecodeError included
            raise _damaged_journal_error(path) from exc
        self.heartbeat_interval = int(heartbeat_interval)
        self.grace_period = int(grace_period) if grace_period is not None else 2 * self.heartbeat_interval
        self.heartbeat_stale_trial_callback = heartbeat_stale_trial_callback

    def record_heartbeat(self, trial_id: int) -> None:
        # another worker may have found the trial stale (this one was paused for longer than the grace
        # period) and failed it: its result can no longer be recorded, the heartbeat neither
        with contextlib.suppress(UpdateFinishedTrialError):
            self.set_trial_system_attr(trial_id, self.HEARTBEAT_KEY, time.time())

    def _get_stale_trial_ids(self, study_id: int) -> list[int]:
        now = time.time()
        stale = []
        for trial in self.get_all_trials(study_id, deepcopy=False, states=(TrialState.RUNNING,)):
            # a retried trial inherits the heartbeat of the one it retries: its start counts too
            started = trial.datetime_start.timestamp() if trial.datetime_start is not None else 0.0
            last_sign_of_life = max(float(trial.system_attrs.get(self.HEARTBEAT_KEY, 0.0)), started)
            if now - last_sign_of_life > self.grace_period:
                stale.append(trial._trial_id)
        return stale

    def get_heartbeat_interval(self) -> int | None:
        return self.heartbeat_interval

    def get_heartbeat_stale_trial_callback(self) -> Callable[[optuna.Study, FrozenTrial], None] | None:
        return self.heartbeat_stale_trial_callback


def repair_torn_record(path: str | Path, backend: JournalFileBackend) -> str | None:
    """Repair a journal file whose last record was cut short (a power loss or a full disk mid-write).

    Optuna reads such a file (it skips the partial line) but appends the next record onto it, and the
    merged line makes the study unloadable for good. Under the journal's own lock (a writer that is
    appending now holds it), a last line without its line end is completed when it is a whole record, and
    removed otherwise, with a warning.

    :param path: the journal file.
    :param backend: its Optuna backend (whose lock is taken).
    :return: what was done (for the warning), or ``None`` when the file ends with a whole record.
    """
    with get_lock_file(backend._lock), open(path, "rb+") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return None
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return None
        # The last line, read backwards in blocks (a journal may be large, a record is small).
        start, block = size, 1 << 16
        while start > 0:
            read_from = max(0, start - block)
            f.seek(read_from)
            newline = f.read(start - read_from).rfind(b"\n")
            if newline >= 0:
                start = read_from + newline + 1
                break
            start = read_from
        f.seek(start)
        tail = f.read()
        if _is_record(tail):
            f.seek(size)
            f.write(b"\n")
            done = f"its last record lacked its line end, which was added (the record is kept, {len(tail)} bytes)"
        else:
            f.truncate(start)
            done = f"its last record was cut short ({len(tail)} bytes, not a whole record) and was removed"
        f.flush()
        os.fsync(f.fileno())
    warnings.warn(
        f"Optuna journal {path}: {done}, so that the next record does not merge with it (a crash or a full disk "
        "while it was written). The study loads as it was before that record.",
        stacklevel=3,
    )
    return done


def _is_record(line: bytes) -> bool:
    """Whether a journal line holds one whole JSON record."""
    try:
        json.loads(line)
    except ValueError:
        return False
    return True


def _damaged_journal_error(path: str | Path) -> ValueError:
    """The error for a journal with a line that is not a record (Optuna says only "Invalid log format")."""
    with open(path, "rb") as f:
        bad = next(((n, line) for n, line in enumerate(f, start=1) if not _is_record(line)), None)
    if bad is None:
        return ValueError(f"Optuna journal {path}: Optuna cannot read it")
    number, line = bad
    shown = line[:80].decode("utf-8", "replace") + ("..." if len(line) > 80 else "")
    return ValueError(
        f"Optuna journal {path}: line {number} is not a journal record ({shown!r}), so the study cannot be loaded "
        "(a record cut short by a crash or a full disk, then appended to by a version without the repair). To load "
        f"the rest, keep a copy and delete that line: cp {path} {path}.bak && sed -i '{number}d' {path} (the "
        "records on that line are lost; a trial they belonged to may show an older state)"
    )


def open_storage(
    storage: str,
    heartbeat_interval: int = DEFAULT_HEARTBEAT_INTERVAL,
    max_retry: int = STALE_TRIAL_RETRIES,
    attempts: int = 5,
) -> BaseStorage:
    """The Optuna storage of a ``--storage`` value, with heartbeats and retries of stale trials.

    ``*.log`` is a journal file (rl-zoo3's convention), anything else an RDB URL
    (``sqlite:///study.db``, ``postgresql://user@host:5432/db``, ...). Workers started together on a
    new database all try to create its tables, and all but one fail ("table ... already exists"):
    opening is retried, by which time the tables exist.

    :param storage: the ``--storage`` value.
    :param heartbeat_interval: seconds between heartbeats of a running trial; stale after twice that.
    :param max_retry: reruns of a stale trial with its parameters.
    :param attempts: tries for an RDB URL.
    """
    with warnings.catch_warnings():
        # Optuna marks the heartbeat and the retry callback experimental; they are what it recommends for this
        warnings.simplefilter("ignore", ExperimentalWarning)
        retry = RetryHeartbeatStaleTrialCallback(max_retry=max_retry)
        if storage.endswith(".log"):
            return JournalFileStorageWithHeartbeat(storage, heartbeat_interval, heartbeat_stale_trial_callback=retry)
        from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError

        kwargs = {"heartbeat_interval": heartbeat_interval, "heartbeat_stale_trial_callback": retry}
        for attempt in range(attempts - 1):
            try:
                return optuna.storages.RDBStorage(storage, **kwargs)
            except (OperationalError, IntegrityError, ProgrammingError):
                time.sleep(0.2 * (attempt + 1))
        return optuna.storages.RDBStorage(storage, **kwargs)


def fail_stale_trials(study: optuna.Study) -> None:
    """Fail (and queue for a retry) the study's stale trials now, as Optuna does before each new trial.

    Run when a worker starts, so that a killed worker's trial no longer counts as running towards
    ``--max-total-trials``.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)


def resumed_sampler_seed(seed: int, n_existing_trials: int) -> int:
    """The sampler seed of a run that joins a study which already has ``n_existing_trials`` trials.

    A new study uses ``seed`` itself (rl-zoo3's behaviour, reproducible). A resumed one seeded with
    ``seed`` again would draw exactly the parameters of the first trials again (the random sampler
    and TPE's start-up trials replay their random stream), so it gets a seed derived from both
    numbers: reproducible, and different for every resume point.

    :param seed: ``--seed``.
    :param n_existing_trials: trials in the study, in any state, before this run adds one.
    """
    if n_existing_trials == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(n_existing_trials)]).generate_state(1)[0])


def _plain(value: Any) -> Any:
    """A JSON-able form of a hyperparameter value (classes and callables by name, the rest by ``repr``)."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    return repr(value)


def comparable_settings(
    n_timesteps: int,
    n_evaluations: int,
    n_eval_episodes: int,
    hyperparams: Mapping[str, Any],
    tuned: set[str] | frozenset[str],
    env_kwargs: Mapping[str, Any],
    eval_env_kwargs: Mapping[str, Any],
) -> dict[str, Any]:
    """What two trials must share for their objective values to be comparable.

    :param n_timesteps: the training budget of every trial.
    :param n_evaluations: evaluations per trial (pruning points; the objective is the last one).
    :param n_eval_episodes: episodes per evaluation.
    :param hyperparams: the fixed hyperparameters (the entry after ``-params``, as read).
    :param tuned: the names the sampler sets (their fixed values do not matter).
    :param env_kwargs: the training env's kwargs.
    :param eval_env_kwargs: the evaluation env's kwargs (they decide the test distribution).
    """
    fixed = {k: v for k, v in hyperparams.items() if k not in tuned and k != "n_timesteps"}
    return {
        "n_timesteps": int(n_timesteps),
        "n_evaluations": int(n_evaluations),
        "n_eval_episodes": int(n_eval_episodes),
        "hyperparameters": _plain(fixed),
        "env_kwargs": _plain(dict(env_kwargs)),
        "eval_env_kwargs": _plain(dict(eval_env_kwargs)),
    }


def settings_digest(settings: Mapping[str, Any]) -> str:
    """Eight hex digits identifying ``settings`` (stable across processes and machines)."""
    return hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:8]


def default_study_name(algo: str, env_name: str, settings: Mapping[str, Any]) -> str:
    """``<algo>_<env>_<n_timesteps>-steps_<digest of the other settings>``: a run with another budget,
    evaluation schedule or fixed hyperparameter opens a study of its own instead of joining this one."""
    return f"{algo}_{env_name}_{settings['n_timesteps']}-steps_{settings_digest(settings)}"


def differences(recorded: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """``key: recorded -> current`` for every entry that differs (one level into ``hyperparameters``)."""
    lines = []
    for key in sorted(set(recorded) | set(current)):
        old, new = recorded.get(key), current.get(key)
        if old == new:
            continue
        if isinstance(old, Mapping) and isinstance(new, Mapping):
            lines += [
                f"{key}.{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)
            ]
        else:
            lines.append(f"{key}: {old!r} -> {new!r}")
    return lines


def check_comparable(study: optuna.Study, settings: Mapping[str, Any]) -> None:
    """Record ``settings`` on a study that has none, or refuse to join one whose trials ran with others.

    :raises ValueError: naming the study and every setting that differs.
    """
    recorded = study.user_attrs.get(SETTINGS_ATTR)
    if recorded == settings:
        return
    if recorded is None or not study.get_trials(deepcopy=False):
        study.set_user_attr(SETTINGS_ATTR, dict(settings))
        return
    changed = differences(recorded, settings)
    if changed:
        raise ValueError(
            f"study {study.study_name!r} holds trials run with other settings, whose objective values cannot be ranked "
            f"against this run's ({'; '.join(changed)}): use the study's settings, or another --study-name"
        )
