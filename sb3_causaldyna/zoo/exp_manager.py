"""rl-zoo3's ExperimentManager with this package's defaults, checks, tuning objective and final evaluation.

:class:`CausalDynaExperimentManager` changes only what the package needs and leaves everything else
(flags, log layout, callbacks, Optuna study, report) to rl-zoo3:

- the default ``--conf-file`` is the package's ``hyperparams/<algo>.yml`` when it has one;
- hyperparameter entries are checked before anything is built, by the rules the experiment runner
  shares (:mod:`sb3_causaldyna.hyperparams.schema`: unknown keys, keys rl-zoo3 sets itself, settings
  the model-based algorithms cannot honour), and errors raised while setting up
  (bad values, a missing entry, ...) become a :class:`ConfigurationError` with a one-line message;
- ``--optimize`` persists by default in an Optuna journal file in the log folder, with a study name
  derived from algo, env, budget and a digest of the other settings trials must share, so the same
  command resumes an interrupted study and another budget opens a study of its own; a named study
  run with other settings is refused; running trials send heartbeats, so that a killed worker's
  trial is failed and retried, and a resumed study's sampler is seeded anew
  (:mod:`sb3_causaldyna.zoo.tuning`);
- each run claims its run folder ``<env>_<id>`` atomically, so runs started together in one log
  folder never share one, and a run that fails while setting up (a bad value, ``-tb`` without
  tensorboard) leaves none behind;
- the eval callback records the episodes' fractional success in ``evaluations.npz`` and keeps
  ``best_model.zip`` by it, and ``monitor.csv`` gets ``is_success`` and ``episode_fractional_success``;
- the evaluation env of ``--optimize`` draws the properties from the test distribution and scores
  episodes by their fractional success (:class:`~sb3_causaldyna.zoo.wrappers.CounterfactualFSRWrapper`);
- after training, the final model is evaluated with :mod:`sb3_causaldyna.evaluation` and the mean
  fractional success is printed and written to ``final_fractional_success.json``, on the episodes of the
  experiment runner's evaluations (the same seed,
  :data:`~sb3_causaldyna.hyperparams.schema.EVAL_SEED`), so that the numbers are comparable.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import socket
import threading
import types
from collections.abc import Iterator, Mapping
from typing import Any

import gymnasium as gym
import optuna
import rl_zoo3.exp_manager
import yaml
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS, get_latest_run_id
from stable_baselines3.common import logger as sb3_logger
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_causaldyna.common.atomic import atomic_path, save_atomically
from sb3_causaldyna.evaluation import evaluate_plan, infer_protocol, learning_curve_plan, make_eval_env
from sb3_causaldyna.hyperparams.schema import (
    EVAL_SEED,
    GROUP_LABELS,
    ZOO,
    check_entry,
    evaluate_model_kwargs,
    hyperparams_file,
    merge_overrides,
)
from sb3_causaldyna.zoo import tuning
from sb3_causaldyna.zoo.callbacks import FractionalSuccessEvalCallback
from sb3_causaldyna.zoo.wrappers import CounterfactualFSRWrapper
from sb3_causaldyna_envs import PropertyEnv

#: What goes wrong while reading, checking and building a configuration (reported in one line).
SETUP_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    TypeError,
    KeyError,
    AssertionError,
    SyntaxError,
    NameError,
    ImportError,
    OSError,
    yaml.YAMLError,
)

FINAL_EVAL_FILE = "final_fractional_success.json"

#: ``info`` keys of an episode's last step that the training env's ``Monitor`` writes to ``monitor.csv``.
MONITOR_INFO_KEYWORDS = ("is_success", "episode_fractional_success")


class ConfigurationError(ValueError):
    """A problem with the command line or a hyperparameter file, with a message meant for the user."""


def default_conf_file(algo: str) -> str | None:
    """The package's hyperparameter file for ``algo`` (``None`` when it has none: rl-zoo3's default then)."""
    path = hyperparams_file(algo)
    return str(path) if path.is_file() else None


def default_storage(log_folder: str, algo: str, study_name: str) -> str:
    """Journal file used when ``--storage`` is not given (rl-zoo3 opens a ``.log`` path as a JournalStorage)."""
    return os.path.join(log_folder, algo, "optuna", f"{study_name}.log")


@contextlib.contextmanager
def replaced(owner: Any, name: str, value: Any) -> Iterator[None]:
    """Set ``owner.name`` to ``value`` for the duration of the block (rl-zoo3 looks names up at call time)."""
    saved = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, saved)


class OptimizationInterrupted(KeyboardInterrupt):
    """``--optimize`` stopped by Ctrl-C (rl-zoo3 returns as if the study had finished); the message says how many
    trials finished and how to resume."""


@contextlib.contextmanager
def _noting_sigint() -> Iterator[Any]:
    """Within the block SIGINT raises ``KeyboardInterrupt`` (as Python's default handler does) and is noted in the
    context value's ``received``: rl-zoo3 catches the interrupt of ``study.optimize`` and returns as if the study
    had finished. (Outside the main thread, where no handler can be set, nothing is noted.)"""
    note = types.SimpleNamespace(received=False)

    def handler(signum: int, frame: Any) -> None:
        note.received = True
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread
        previous = None
    try:
        yield note
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


class _OptunaInStorage:
    """Stands in for the ``optuna`` module inside ``rl_zoo3.exp_manager`` while it optimises.

    rl-zoo3 opens ``--storage`` itself, from the string, with neither heartbeat nor retries; here
    ``create_study`` opens the study in the storage the manager opened instead, and every other
    name is the real module's.
    """

    def __init__(self, storage: optuna.storages.BaseStorage):
        self._storage = storage

    def create_study(self, *args: Any, **kwargs: Any) -> optuna.Study:
        return optuna.create_study(*args, **{**kwargs, "storage": self._storage})

    def __getattr__(self, name: str) -> Any:
        return getattr(optuna, name)


def check_hyperparameters(algo: str, hyperparams: Mapping[str, Any], where: str) -> None:
    """Check the keys of an rl-zoo3 entry (after ``-params`` and ``--trial-id`` were merged in).

    The rules are :func:`~sb3_causaldyna.hyperparams.schema.check_entry`'s for ``causaldyna-train``,
    the same as the experiment runner's except for what only the runner refuses (wrappers, callbacks, ...).

    :param algo: the rl-zoo3 algorithm name (``ALGOS[algo]`` is the class).
    :param hyperparams: the entry.
    :param where: where the entry comes from, for the message.
    :raises ConfigurationError: for a key that is neither an rl-zoo3 key nor a constructor parameter,
        a key rl-zoo3 sets itself, or a setting the algorithm cannot honour.
    """
    try:
        check_entry(algo, hyperparams, where, ZOO, algorithm_class=ALGOS[algo])
    except ValueError as exc:
        raise ConfigurationError(str(exc)) from exc


def one_line_message(exc: BaseException) -> str:
    """The message of an exception on one line, prefixed by its type unless it is a ``ValueError``."""
    text = str(exc).strip() or repr(exc)
    if isinstance(exc, KeyError) and exc.args:
        text = f"missing key {exc.args[0]!r}"
    if not isinstance(exc, ValueError):
        text = f"{type(exc).__name__}: {text}"
    return " ".join(text.split())


class CausalDynaExperimentManager(ExperimentManager):
    """rl-zoo3's :class:`~rl_zoo3.exp_manager.ExperimentManager` for this package (see the module docstring).

    It takes rl-zoo3's arguments unchanged (``rl_zoo3.train.train()`` builds it), plus:

    :param final_eval_episodes: episodes per value (finite distributions) or draws (continuous ones)
        of the final FSR evaluation, per group; 0 skips it.
    :param heartbeat_interval: ``--optimize``: seconds between heartbeats of a running trial; a trial
        without one for twice as long (its worker was killed) is failed and retried.

    After training, :attr:`final_fractional_success` holds the final evaluation (group -> mean FSR).
    """

    def __init__(
        self,
        *args: Any,
        final_eval_episodes: int = 10,
        heartbeat_interval: int = tuning.DEFAULT_HEARTBEAT_INTERVAL,
        **kwargs: Any,
    ):
        super().__init__(*args, **kwargs)
        if kwargs.get("config") is None:
            conf = default_conf_file(self.algo)
            if conf is not None:
                self.config = conf
                # args.yml then says which file was used, so the run can be reproduced
                self.args.conf_file = conf
        self.final_eval_episodes = int(final_eval_episodes)
        self.heartbeat_interval = int(heartbeat_interval)
        self.final_fractional_success: dict[str, float] | None = None
        self._uuid_str = kwargs.get("uuid_str", "")
        self._created_run_folder = False
        self._saved_hyperparams: dict[str, Any] = {}
        # --n-jobs runs trials in threads: create_envs swaps env_wrapper for the optimisation eval env
        # (under the lock), and each thread collects the test episodes of its own trial.
        self._env_lock = threading.RLock()
        self._trial_local = threading.local()
        self._test_distribution: dict[str, Any] | None = None
        self._sampler_seed: int | None = None

    # ------------------------------------------------------------------------------ setting up
    @property
    def _entry_description(self) -> str:
        extra = " with -params" if self.custom_hyperparams else ""
        return f"{self.config} [{self.env_name.gym_id}]{extra}"

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        # rl-zoo3 replaces an entry's key by the -params value; model_kwargs is merged key by key instead
        # (merge_overrides), so rl-zoo3 reads the entry without it and the merge follows.
        custom = self.custom_hyperparams
        if custom and "model_kwargs" in custom:
            self.custom_hyperparams = {k: v for k, v in custom.items() if k != "model_kwargs"}
        # rl-zoo3 prints the file's name and the whole entry whatever the verbosity; with --verbose 0 (what
        # --progress alone means) they stay in the run folder's config.yml and args.yml, off the console
        quiet = contextlib.redirect_stdout(io.StringIO()) if self.verbose < 1 else contextlib.nullcontext()
        try:
            with quiet:
                hyperparams, saved_hyperparams = super().read_hyperparameters()
        finally:
            self.custom_hyperparams = custom
        if custom and "model_kwargs" in custom:
            hyperparams = merge_overrides(hyperparams, {"model_kwargs": custom["model_kwargs"]})
            saved_hyperparams = {**saved_hyperparams, "model_kwargs": hyperparams["model_kwargs"]}
        check_hyperparameters(self.algo, hyperparams, self._entry_description)
        if self.n_timesteps <= 0 and "n_timesteps" not in hyperparams:
            raise ConfigurationError(f"{self._entry_description}: no n_timesteps; add it to the entry or pass -n")
        self._saved_hyperparams = dict(saved_hyperparams)
        return hyperparams, saved_hyperparams

    def create_log_folder(self) -> None:
        """Claim the run folder ``<env>_<id>`` by creating it, taking the next id while it exists.

        rl-zoo3 picks ``<latest id + 1>`` when the manager is built, by listing the log folder, so
        two runs starting at once in one log folder would pick the same one and write into each
        other's files. ``os.mkdir`` fails for all but one of them; the others list again.
        ``--optimize`` writes nothing there (trials log nothing, the report goes to ``<log folder>/<algo>``),
        so it gets none: an empty one would be taken for the latest run by enjoy and the plots.
        """
        if self.optimize_hyperparameters:
            return
        os.makedirs(self.log_path, exist_ok=True)
        while True:
            try:
                os.mkdir(self.save_path)
                break
            except FileExistsError:
                run_id = get_latest_run_id(self.log_path, self.env_name) + 1
                self.save_path = os.path.join(self.log_path, f"{self.env_name}_{run_id}{self._uuid_str}")
        self._created_run_folder = True
        self.params_path = f"{self.save_path}/{self.env_name}"
        os.makedirs(self.params_path, exist_ok=True)

    def _remove_run_folder(self) -> None:
        """A run that never started leaves no run folder behind (it would shift the run ids and show up in rl_zoo3.plots)."""
        if self._created_run_folder:
            shutil.rmtree(self.save_path, ignore_errors=True)
            self._created_run_folder = False

    def setup_experiment(self) -> tuple[BaseAlgorithm, dict[str, Any]] | None:
        if self.tensorboard_log is not None and not self.optimize_hyperparameters and sb3_logger.SummaryWriter is None:
            # SB3 would find out when learn() starts, after the run folder was made, with a traceback
            raise ConfigurationError(
                f"-tb {os.path.dirname(self.tensorboard_log)!r}: tensorboard cannot be imported; pip install tensorboard"
            )
        try:
            results = super().setup_experiment()
            if results is None:
                self._check_construction()
                self._test_distribution = self._read_test_distribution()
        except BaseException as exc:
            self._remove_run_folder()
            if isinstance(exc, SETUP_ERRORS) and not isinstance(exc, ConfigurationError):
                where = f"(hyperparameters: {self._entry_description})"
                raise ConfigurationError(f"{self.algo} on {self.env_name.gym_id}: {one_line_message(exc)} {where}") from exc
            raise
        return results

    def _check_construction(self) -> None:
        """Build the algorithm once with the file's values: a bad value fails now, not as a pruned trial each time.

        rl-zoo3's objective turns the ``ValueError`` of a bad fixed value into a pruned trial, so without
        this check a study would run (and prune) every trial with it.
        """
        env = self.create_envs(1, no_log=True)
        try:
            # on the CPU: only the checks of the constructors matter here, not where the networks live
            ALGOS[self.algo](env=env, seed=None, verbose=0, device="cpu", **self._hyperparams)
        finally:
            env.close()

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> tuple[dict[str, Any], Any, list, Any]:
        user_monitor_kwargs = "monitor_kwargs" in hyperparams
        result = super()._preprocess_hyperparams(hyperparams)
        evaluate_model_kwargs(result[0])
        if self._eval_env_kwargs_args is None:
            # rl-zoo3 means "eval env kwargs = env kwargs unless --eval-env-kwargs is given", but leaves the
            # eval env without the entry's env_kwargs when none are given on the command line: the
            # evaluation (and the tuning objective) must see the same env as training.
            self.eval_env_kwargs = self.env_kwargs
        if not user_monitor_kwargs and self._is_property_env():
            # monitor.csv gets the episode's success flag and FSR: rl_zoo3.plots.plot_train -y success reads
            # the former, pandas / SB3's load_results both
            self.monitor_kwargs = {"info_keywords": MONITOR_INFO_KEYWORDS}
        return result

    def _is_property_env(self) -> bool:
        """Whether the env follows the package's property-env contract (and reports fractional success)."""
        env = gym.make(self.env_name.gym_id, **self.env_kwargs)
        try:
            return isinstance(env.unwrapped, PropertyEnv)
        finally:
            env.close()

    def create_callbacks(self) -> None:
        # rl-zoo3 builds its eval callback from the module-level name, always with verbose=1: ours keeps the
        # best model by fractional success, records it in evaluations.npz, and is as verbose as the run
        def eval_callback(*args: Any, **kwargs: Any) -> FractionalSuccessEvalCallback:
            return FractionalSuccessEvalCallback(*args, **{"verbose": min(self.verbose, 1), **kwargs})

        with replaced(rl_zoo3.exp_manager, "EvalCallback", eval_callback):
            super().create_callbacks()

    def _make_single_eval_env(self) -> gym.Env:
        env = make_eval_env(self.env_name.gym_id, self.eval_env_kwargs)
        return self.env_wrapper(env) if self.env_wrapper is not None else env

    def _read_test_distribution(self) -> dict[str, Any] | None:
        env = make_eval_env(self.env_name.gym_id, self.eval_env_kwargs)
        try:
            test = getattr(env.unwrapped, "test_distributions", None)
            return dict(test) if test else None
        finally:
            env.close()

    # ------------------------------------------------------------------------------ envs
    def create_envs(self, n_envs: int, eval_env: bool = False, no_log: bool = False) -> VecEnv:
        # --optimize has no run folder to write a monitor.csv into (see create_log_folder)
        no_log = no_log or self.optimize_hyperparameters
        with self._env_lock:
            if not (eval_env and self.optimize_hyperparameters and self._test_distribution):
                return super().create_envs(n_envs, eval_env, no_log)
            user_wrapper = self.env_wrapper
            records = getattr(self._trial_local, "records", None)

            def wrap(env: gym.Env) -> gym.Env:
                return CounterfactualFSRWrapper(user_wrapper(env) if user_wrapper is not None else env, records=records)

            self.env_wrapper = wrap
            try:
                return super().create_envs(n_envs, eval_env, no_log)
            finally:
                self.env_wrapper = user_wrapper

    # ------------------------------------------------------------------------------ tuning
    def objective(self, trial: optuna.Trial) -> float:
        # which worker ran the trial (a retried trial names the worker that reran it)
        trial.set_user_attr(tuning.WORKER_ATTR, f"{socket.gethostname()}:{os.getpid()}")
        records: list[dict[str, float]] = []
        self._trial_local.records = records
        try:
            return super().objective(trial)
        finally:
            self._trial_local.records = None
            if records:
                # the evidence of what the objective measured: property values and FSR of every test episode
                trial.set_user_attr("test_episodes", records)

    def _create_sampler(self, sampler_method: str) -> optuna.samplers.BaseSampler:
        if self._sampler_seed is None:
            return super()._create_sampler(sampler_method)
        seed, self.seed = self.seed, self._sampler_seed
        try:
            return super()._create_sampler(sampler_method)
        finally:
            self.seed = seed

    def _tuned_names(self) -> set[str]:
        """The constructor kwargs the sampler sets (drawn once from a throw-away in-memory study)."""
        verbosity = optuna.logging.get_verbosity()
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        try:
            trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
        finally:
            optuna.logging.set_verbosity(verbosity)
        additional_args = {
            "using_her_replay_buffer": False,
            "her_kwargs": self._hyperparams.get("replay_buffer_kwargs", {}),
        }
        sampled = HYPERPARAMS_SAMPLER[self.algo](trial, self.n_actions, self.n_envs, additional_args)
        return set(sampled) | set(trial.params)

    def comparable_settings(self) -> dict[str, Any]:
        """What the trials of one study share (:func:`~sb3_causaldyna.zoo.tuning.comparable_settings`)."""
        return tuning.comparable_settings(
            self.n_timesteps,
            self.n_evaluations,
            self.n_eval_episodes,
            self._saved_hyperparams,
            self._tuned_names(),
            self.env_kwargs,
            self.eval_env_kwargs,
        )

    def hyperparameters_optimization(self) -> None:
        settings = self.comparable_settings()
        self.study_name = self.study_name or tuning.default_study_name(self.algo, str(self.env_name), settings)
        self.storage = self.storage or default_storage(self.log_folder, self.algo, self.study_name)
        try:
            storage = tuning.open_storage(self.storage, heartbeat_interval=self.heartbeat_interval)
            study = optuna.create_study(storage=storage, study_name=self.study_name, load_if_exists=True, direction="maximize")
        except Exception as exc:  # optuna / SQLAlchemy raise many types for a bad URL or file
            raise ConfigurationError(f"--storage {self.storage!r}: {one_line_message(exc)}") from exc
        try:
            tuning.check_comparable(study, settings)
        except ValueError as exc:
            raise ConfigurationError(str(exc)) from exc
        if self._test_distribution:
            objective = f"mean fractional success on the test distribution (test_distributions) {self._test_distribution}"
        else:
            objective = "mean episode return (the env declares no test_distributions)"
        if "objective" not in study.user_attrs:
            study.set_user_attr("objective", objective)
        # a killed worker's trial is failed (and queued again) now, not when this worker's first trial ends,
        # so that it does not count as running towards --max-total-trials
        tuning.fail_stale_trials(study)
        n_existing = len(study.get_trials(deepcopy=False))
        self._sampler_seed = tuning.resumed_sampler_seed(self.seed, n_existing)
        resumed = f", resumed with {n_existing} trials (sampler seed {self._sampler_seed})" if n_existing else ""
        print(
            f"Optuna study {self.study_name!r} in {self.storage}{resumed} (the same command resumes it); objective: {objective}"
        )
        with replaced(rl_zoo3.exp_manager, "optuna", _OptunaInStorage(storage)), _noting_sigint() as sigint:
            try:
                super().hyperparameters_optimization()
            except ValueError:  # rl-zoo3 then reads study.best_trial, which an interrupted study may not have
                if not sigint.received:
                    raise
        if sigint.received:
            finished = optuna.load_study(storage=storage, study_name=self.study_name).get_trials(
                deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)
            )
            raise OptimizationInterrupted(
                f"interrupted (Ctrl-C): the study {self.study_name!r} in {self.storage} has {len(finished)} finished "
                "trials; the same command resumes it"
            )
        best = optuna.load_study(storage=storage, study_name=self.study_name).best_trial
        print(f"Best trial {best.number}: objective {best.value:.3f} ({objective}); params {best.params}")

    # ------------------------------------------------------------------------------ final evaluation
    def save_trained_model(self, model: BaseAlgorithm) -> None:
        """rl-zoo3's ``save_trained_model`` (the model, its replay buffer with ``--save-replay-buffer``,
        the ``VecNormalize`` statistics), each file written atomically
        (:mod:`sb3_causaldyna.common.atomic`): an interrupt or a full disk keeps the previous file; then
        the final evaluation."""
        print(f"Saving to {self.save_path}")
        save_atomically(model, f"{self.save_path}/{self.env_name}")
        if hasattr(model, "save_replay_buffer") and self.save_replay_buffer:
            print("Saving replay buffer")
            with atomic_path(os.path.join(self.save_path, "replay_buffer.pkl")) as tmp:
                model.save_replay_buffer(tmp)
        if self.normalize:
            # The running averages, which evaluating the agent needs.
            vec_normalize = model.get_vec_normalize_env()
            if vec_normalize is None:
                raise ValueError("normalize is set but the model has no VecNormalize env to save the statistics of")
            with atomic_path(os.path.join(self.params_path, "vecnormalize.pkl")) as tmp:
                vec_normalize.save(tmp)
        if self.final_eval_episodes > 0:
            self.final_fractional_success = self.evaluate_final_model(model)
        print(f"Saved model: {self.save_path}/{self.env_name}.zip")

    def evaluate_final_model(self, model: BaseAlgorithm) -> dict[str, float] | None:
        """FSR of ``model`` on the training distribution and on the test distribution(s) of the env's protocol.

        Uses :func:`~sb3_causaldyna.evaluation.learning_curve_plan` (the groups of the learning
        curves: ``train`` and ``test`` for out-of-distribution presets; ``train``, ``head``, ``tail``
        and ``all`` for unbalanced ones), prints the results and writes them to
        ``<save_path>/final_fractional_success.json``.

        :return: group -> mean FSR, or ``None`` when the env has no FSR (it is not a property env).
        """
        if self.normalize or self.frame_stack:
            print("Final fractional success: skipped (normalize / frame_stack: the model expects transformed observations)")
            return None
        env = self._make_single_eval_env()
        try:
            if not hasattr(env.unwrapped, "property_distributions"):
                print(f"Final fractional success: skipped ({self.env_name.gym_id} is not a property env)")
                return None
            protocol = infer_protocol(env)
            plan = learning_curve_plan(env, protocol, self.final_eval_episodes, seed=EVAL_SEED)
            fsr = evaluate_plan(model, env, plan, deterministic=self.deterministic_eval, seed=EVAL_SEED)
        finally:
            env.close()
        by_group = {
            group: sum(n for n, weight in zip(plan.episodes, plan.groups[group], strict=True) if weight > 0) for group in fsr
        }
        for group, value in fsr.items():
            episodes = f"{by_group[group]} episode{'s' * (by_group[group] != 1)}"
            print(f"Final mean fractional success ({episodes}, {GROUP_LABELS.get(group, group)}): {value:.2f}")
        # n_episodes: all the episodes run; n_episodes_by_group: those each printed mean is over (groups may share episodes)
        result = {
            "protocol": protocol,
            "n_episodes": plan.n_episodes,
            "n_episodes_by_group": by_group,
            "seed": EVAL_SEED,
            "fractional_success": fsr,
        }
        with atomic_path(os.path.join(self.save_path, FINAL_EVAL_FILE)) as tmp, open(tmp, "w") as f:
            json.dump(result, f, indent=2)
        return fsr
