"""Optuna tuning that survives killed workers, on the default journal file and on a real PostgreSQL server.

The PostgreSQL tests start a throw-away cluster of their own (``initdb`` / ``pg_ctl`` of Debian's
``postgresql`` package, which ``.ci/run`` installs) on a free loopback port, and stop it at the end.
They skip when no server binaries can be found, except under CI (``CI`` set), where they fail.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState
from test_zoo import ENV_ID, OPTIMIZE, check_ok, cli, cli_env, command_prefix, optimize_args, run_train_main, train_args

from sb3_causaldyna.zoo import tuning

HEARTBEAT = 1  # --heartbeat-interval of the tests' workers: stale after 2 s without a heartbeat
# env steps per trial of the killed-worker test (one study: its name holds the budget): long enough that a trial
# seen running is still running 0.3 s later, when it is killed (300 steps ended in between on a faster machine)
TRIAL_STEPS = 1500


def _unavailable(reason: str) -> None:
    """Skip a test whose server cannot be had here; under CI it must run, so fail instead."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI is set: the test must run; .ci/run installs the postgresql package)")
    pytest.skip(reason)


def _postgres_bin_dir() -> Path | None:
    """The folder of ``initdb`` / ``pg_ctl``: on the PATH, or Debian's ``/usr/lib/postgresql/<version>/bin``."""
    found = shutil.which("initdb")
    if found:
        return Path(found).resolve().parent
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    return Path(candidates[-1]).parent if candidates else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    """A PostgreSQL server of its own on 127.0.0.1 for this module, and the URL of an empty database on it."""
    try:
        import psycopg  # noqa: F401  (the driver SQLAlchemy >= 2.1 uses for postgresql:// URLs)
    except ImportError:
        _unavailable("psycopg is not installed (pip install -e '.[test]' or '.[postgresql]')")
    bin_dir = _postgres_bin_dir()
    if bin_dir is None:
        _unavailable("no PostgreSQL server binaries (initdb) on the PATH or in /usr/lib/postgresql/*/bin")
    # initdb and postgres refuse to run as root: as root, run them as Debian's postgres user
    as_user: list[str] = []
    folder = tempfile.mkdtemp(prefix="causaldyna-pg-")
    if os.geteuid() == 0:
        try:
            import pwd

            user = pwd.getpwnam("postgres")
        except KeyError:
            shutil.rmtree(folder)
            _unavailable("running as root and there is no 'postgres' user to run the server as")
        os.chown(folder, user.pw_uid, user.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, port = os.path.join(folder, "data"), _free_port()

    def run(*command: str) -> None:
        subprocess.run([*as_user, *command], check=True, capture_output=True, text=True, timeout=120)

    run(str(bin_dir / "initdb"), "-D", data, "-U", "optuna", "--auth=trust", "-E", "UTF8", "--no-sync")
    options = f"-p {port} -k {folder} -c listen_addresses=127.0.0.1 -c fsync=off"
    run(str(bin_dir / "pg_ctl"), "-D", data, "-o", options, "-l", os.path.join(folder, "server.log"), "-w", "-t", "60", "start")
    try:
        run(str(bin_dir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "optuna", "studies")
        yield f"postgresql://optuna@127.0.0.1:{port}/studies"
    finally:
        subprocess.run([*as_user, str(bin_dir / "pg_ctl"), "-D", data, "-m", "immediate", "-w", "stop"], capture_output=True)
        shutil.rmtree(folder, ignore_errors=True)


# ------------------------------------------------------------------------------------ units
@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_journal_heartbeat_fails_a_stale_trial_and_queues_it_again(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    storage = tuning.open_storage(str(tmp_path / "study.log"), heartbeat_interval=HEARTBEAT)
    assert storage.get_heartbeat_interval() == HEARTBEAT
    study = optuna.create_study(storage=storage, study_name="s")
    trial = study.ask()
    x = trial.suggest_float("x", 0.0, 1.0)
    storage.record_heartbeat(trial._trial_id)
    tuning.fail_stale_trials(study)
    assert [t.state for t in study.get_trials()] == [TrialState.RUNNING]  # alive: left alone

    later = time.time() + 2 * HEARTBEAT + 1  # the worker died: no heartbeat for longer than the grace period
    monkeypatch.setattr(tuning.time, "time", lambda: later)
    tuning.fail_stale_trials(study)
    monkeypatch.undo()
    failed, retry = study.get_trials()
    assert failed.state == TrialState.FAIL
    assert retry.state == TrialState.WAITING and retry.params == {"x": x}
    assert retry.system_attrs["failed_trial"] == failed.number  # RetryHeartbeatStaleTrialCallback's record
    # the next trial of any worker is the retry, with the same parameters
    assert study.ask().number == retry.number


def test_resumed_sampler_seed() -> None:
    assert tuning.resumed_sampler_seed(5, 0) == 5  # a new study: --seed, as rl-zoo3 does
    seeds = {tuning.resumed_sampler_seed(5, n) for n in range(1, 50)}
    assert len(seeds) == 49 and 5 not in seeds
    assert tuning.resumed_sampler_seed(5, 3) == tuning.resumed_sampler_seed(5, 3)  # reproducible


def test_comparable_settings_name_and_refusal() -> None:
    def settings(n_timesteps: int = 300, **hyperparams) -> dict:
        return tuning.comparable_settings(
            n_timesteps, 2, 3, {"learning_starts": 200, "rollout_length": 5, **hyperparams}, {"rollout_length"}, {}, {}
        )

    base = settings()
    assert settings(rollout_length=9) == base  # a tuned parameter's fixed value does not matter
    names = {tuning.default_study_name("causaldyna", ENV_ID, s) for s in (base, settings(400), settings(learning_starts=100))}
    assert len(names) == 3
    assert tuning.default_study_name("causaldyna", ENV_ID, base).startswith(f"causaldyna_{ENV_ID}_300-steps_")

    study = optuna.create_study(study_name="shared")
    tuning.check_comparable(study, base)
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=1)
    tuning.check_comparable(study, base)  # the same settings join
    with pytest.raises(ValueError, match=r"'shared'.*n_timesteps: 300 -> 400"):
        tuning.check_comparable(study, settings(400))
    with pytest.raises(ValueError, match=r"hyperparameters.learning_starts: 200 -> 100"):
        tuning.check_comparable(study, settings(learning_starts=100))


# ------------------------------------------------------------------------------------ through the CLI
def test_study_name_carries_the_budget_and_a_named_study_refuses_another(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    check_ok(cli("train", *optimize_args(1, "--pruner", "none", "--seed", "0"), cwd=tmp_path))
    journals = list((tmp_path / "logs" / "causaldyna" / "optuna").glob("*.log"))
    assert [j.name.split("_300-steps_")[0] for j in journals] == [f"causaldyna_{ENV_ID}"]
    # nothing but the study and the report: --optimize leaves no (empty) run folder
    assert not list((tmp_path / "logs" / "causaldyna").glob(f"{ENV_ID}_*"))

    monkeypatch.chdir(tmp_path)
    named = ["--storage", str(journals[0]), "--study-name", journals[0].stem]
    err = run_train_main(optimize_args(1, *named, n=400), capsys)
    assert journals[0].stem in err and "n_timesteps: 300 -> 400" in err
    study = optuna.load_study(study_name=journals[0].stem, storage=tuning.open_storage(str(journals[0])))
    assert len(study.trials) == 1  # the refused run added nothing


def _load(storage: str | optuna.storages.BaseStorage, name: str) -> optuna.Study | None:
    try:
        return optuna.load_study(study_name=name, storage=storage)
    except KeyError:  # not created yet
        return None


def _trials_of(study: optuna.Study | None, pid: int, state: TrialState) -> list[optuna.trial.FrozenTrial]:
    if study is None:
        return []
    return [t for t in study.get_trials() if t.state == state and t.user_attrs.get(tuning.WORKER_ATTR, "").endswith(f":{pid}")]


@pytest.mark.parametrize("backend", ["journal", "postgresql"])
def test_killed_worker_trial_is_failed_retried_and_resume_samples_new_parameters(
    backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    """A worker is SIGKILLed during a trial, and the same command resumes the study.

    The killed trial must be failed (not RUNNING forever, not counted by --max-total-trials), rerun
    once with its parameters, and the resumed worker (same --seed) must not draw the parameters of
    the study's first trials again. On PostgreSQL a second worker shares the study meanwhile (on
    the journal file, test_zoo.py's two-worker test covers sharing).
    """
    storage: str | optuna.storages.BaseStorage | None = None
    if backend == "postgresql":
        url = request.getfixturevalue("postgres_url")
        name = f"shared_{os.getpid()}_{int(time.time() * 1000)}"
        where = ["--storage", url, "--study-name", name]
        storage = optuna.storages.RDBStorage(url)  # creates the tables before the workers race to
    else:
        where = []
    common = ["--pruner", "none", "--heartbeat-interval", str(HEARTBEAT)]

    def start(seed: int, *extra: str, log: str, n: int = TRIAL_STEPS) -> subprocess.Popen:
        out = open(tmp_path / log, "w")  # noqa: SIM115  (closed with the process, in finish)
        args = train_args("causaldyna", *OPTIMIZE, *common, *where, "--seed", str(seed), *extra, n=n)
        process = subprocess.Popen(
            [*command_prefix("train"), *args], cwd=tmp_path, stdout=out, stderr=subprocess.STDOUT, env=cli_env()
        )
        process.log = out  # type: ignore[attr-defined]
        return process

    def finish(process: subprocess.Popen, timeout: float = 240) -> str:
        process.wait(timeout=timeout)
        process.log.close()  # type: ignore[attr-defined]
        return Path(process.log.name).read_text()  # type: ignore[attr-defined]

    def study() -> optuna.Study | None:
        nonlocal storage, name
        if storage is None:
            journals = list((tmp_path / "logs" / "causaldyna" / "optuna").glob("*.log"))
            if not journals:
                return None
            name, storage = journals[0].stem, tuning.open_storage(str(journals[0]))
        return _load(storage, name)

    victim = start(5, "--n-trials", "3", log="victim.log")
    workers = [victim, *([start(6, "--n-trials", "1", log="other.log")] if backend == "postgresql" else [])]
    try:
        deadline, running = time.monotonic() + 180, []
        while not running and time.monotonic() < deadline and victim.poll() is None:
            time.sleep(0.1)
            running = _trials_of(study(), victim.pid, TrialState.RUNNING)
        assert running, f"the victim never ran a trial:\n{finish(victim)[-3000:]}"
        time.sleep(0.3)  # its heartbeat thread has written at least once
        os.kill(victim.pid, signal.SIGKILL)
        killed_at = time.monotonic()
        finish(victim)
        # the trial it was running when it died (its first, or a later one if the first was quick)
        (killed,) = _trials_of(study(), victim.pid, TrialState.RUNNING)
        for worker in workers[1:]:
            output = finish(worker)
            assert worker.returncode == 0, output[-3000:]
    finally:
        for worker in workers:
            if worker.poll() is None:
                worker.kill()
    n_complete = len(study().get_trials(states=(TrialState.COMPLETE,)))

    # the same command resumes the study, capped at two more counted (complete / running / pruned) trials
    time.sleep(max(0.0, 2 * HEARTBEAT + 0.5 - (time.monotonic() - killed_at)))
    resumed = start(5, "--max-total-trials", str(n_complete + 2), log="resumed.log")
    output = finish(resumed)
    assert resumed.returncode == 0, output[-3000:]
    assert "resumed with" in output

    trials = study().get_trials()
    states = [t.state for t in trials]
    assert trials[killed.number].state == TrialState.FAIL and states.count(TrialState.FAIL) == 1, states
    # nothing left running or waiting, and the failed trial did not count: two more complete trials
    assert states.count(TrialState.COMPLETE) == n_complete + 2 and len(trials) == n_complete + 3, states
    retries = [t for t in trials if t.system_attrs.get("failed_trial") == killed.number]
    assert len(retries) == 1 and retries[0].state == TrialState.COMPLETE and retries[0].params == killed.params
    # every other trial drew new parameters: the resumed worker did not replay seed 5's first draws
    others = [t for t in trials if t.number != retries[0].number]
    params = [tuple(sorted(t.params.items())) for t in others]
    assert len(set(params)) == len(params), params
    assert _trials_of(study(), resumed.pid, TrialState.COMPLETE), "the resumed worker ran no trial"
    assert len({t.user_attrs[tuning.WORKER_ATTR] for t in trials}) == len(workers) + 1  # every process ran trials


# --- a torn last record in the journal (issue 37.4) ----------------------------------------------------------------


def _journal_study(path: Path, n_trials: int) -> int:
    """Open (or create) the study ``s`` in journal ``path``, run ``n_trials`` trials; the number of trials after."""
    study = optuna.create_study(storage=tuning.open_storage(str(path)), study_name="s", load_if_exists=True)
    study.optimize(lambda trial: trial.suggest_float("x", 0, 1), n_trials=n_trials)
    return len(study.trials)


@pytest.mark.parametrize("torn", ["cut short", "no line end"])
def test_a_torn_last_journal_record_is_repaired_before_the_next_append(tmp_path, torn):
    path = tmp_path / "study.log"
    assert _journal_study(path, 2) == 2
    record = b'{"op_code":5,"worker_id":"w","trial_id":1,"user_attr":{"a":1}}'
    intact = path.read_bytes()
    # a power loss or a full disk while the next record was written
    path.write_bytes(intact + (record[:25] if torn == "cut short" else record))
    with pytest.warns(UserWarning, match=r"study\.log: its last record (was cut short \(25 bytes|lacked its line end)"):
        assert _journal_study(path, 1) == 3  # the append after the repair does not merge with the torn record
    assert _journal_study(path, 1) == 4  # and the study still loads
    data = path.read_bytes()
    assert all(json.loads(line) for line in data.splitlines())
    if torn == "no line end":  # a whole record only lacking its line end is kept
        assert data.startswith(intact + record + b"\n")
    else:  # the partial one is gone
        assert data.startswith(intact) and not data[len(intact) :].startswith(record[:25])


def test_a_journal_damaged_in_the_middle_is_refused_with_the_fix(tmp_path):
    path = tmp_path / "study.log"
    _journal_study(path, 1)
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join([*lines[:2], b'{"op_code":5,"wor{"op_code":4}\n', *lines[2:]]))
    with pytest.raises(ValueError, match=r"line 3 is not a journal record .* sed -i '3d' .*study\.log"):
        tuning.open_storage(str(path))


# ------------------------------------------------------------------------------------ Ctrl-C
@pytest.mark.parametrize("finished", [0, 1])
def test_ctrl_c_during_a_study_exits_130_saying_how_to_resume(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch, finished: int
) -> None:
    """rl-zoo3 catches Ctrl-C in study.optimize, reports and returned as if the study had finished (exit 0)."""
    from sb3_causaldyna.zoo import CausalDynaExperimentManager, train_main

    calls = []

    def objective(self, trial):  # a trial per call; Ctrl-C in trial number `finished`
        calls.append(trial.number)
        if len(calls) > finished:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)  # (the handler interrupts this)
        return 0.5

    monkeypatch.setattr(CausalDynaExperimentManager, "objective", objective)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        train_main(optimize_args(3))
    assert info.value.code == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("causaldyna-train: interrupted (Ctrl-C): the study ") and "Traceback" not in "\n".join(err)
    assert f"has {finished} finished trials; the same command resumes it" in err[-1]
    assert calls == list(range(finished + 1))
