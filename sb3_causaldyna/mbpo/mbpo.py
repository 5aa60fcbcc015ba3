"""MBPO (Janner et al., 2019) on SB3's SAC: Dyna-style training on a mix of real transitions and
short branched rollouts of a learned probabilistic ensemble. The model-based machinery of the
package lives here; CausalDyna (:class:`~sb3_causaldyna.CausalDyna`) adds its counterfactual
branches through one hook, :meth:`MBPO._branch_start_states`."""

from __future__ import annotations

import copy
import difflib
import io
import math
import os
import pathlib
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextvars import ContextVar
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.save_util import load_from_zip_file, open_path, recursive_getattr
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TensorDict
from stable_baselines3.common.vec_env import VecEnv

from sb3_causaldyna.common.atomic import write_zip_atomically
from sb3_causaldyna.common.batch_mix import MixedReplayView
from sb3_causaldyna.common.checks import (
    check_bool,
    check_budget,
    check_device,
    check_finite_transitions,
    check_int,
    check_range,
    non_finite_entries,
)
from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.common.dynamics.settings import attribute_name, refuse_flat_model_arguments, resolve_model_kwargs
from sb3_causaldyna.common.dynamics.trainer import FitResult
from sb3_causaldyna.common.fused_sac import fast_path_supported, fused_sac_train, set_optimizer_impl
from sb3_causaldyna.common.matmul import check_matmul_backend, matmul_backend_context, validate_matmul_backend
from sb3_causaldyna.common.model_buffer import ModelReplayBuffer
from sb3_causaldyna.common.model_env import ModelEnv
from sb3_causaldyna.common.non_finite import (
    SAC_LOSSES,
    NonFiniteError,
    check_update,
    non_finite_summary,
    parameter_screen,
    raise_if_update_non_finite,
    refuse_non_finite_save,
)
from sb3_causaldyna.common.observation_roles import ObservationRoles, resolve_observation_roles
from sb3_causaldyna.common.precision import PRECISIONS, autocast, float32_layers, sac_output_layers
from sb3_causaldyna.common.real_buffer import real_terminal_count, real_transitions
from sb3_causaldyna.common.rollouts import RolloutCounts, RolloutStep, branched_rollouts
from sb3_causaldyna.common.squashed_gaussian import actor_sample
from sb3_causaldyna.common.step_contract import StepContract
from sb3_causaldyna.common.termination import TerminationFn
from sb3_causaldyna.common.transition_functions import (
    DERIVED_METHOD,
    REWARD_METHOD,
    TransitionFn,
    env_derive_fn,
    env_transition_fn,
    resolve_termination_fn,
)
from sb3_causaldyna.hyperparams.task_settings import with_task_settings
from sb3_causaldyna.mbpo.rollout_schedule import RolloutLengthSchedule
from sb3_causaldyna.mbpo.saved_files import (
    FORMAT_VERSION_KEY,
    SAVE_FORMAT_VERSION,
    WORLD_MODEL_MEMBER,
    WORLD_MODEL_PARTS,
    check_saved_file,
    check_saved_parts,
    damaged_part_error,
    migrate_saved_attributes,
    saved_archive,
    saved_format_version,
    saved_world_model,
    unreadable_part,
    write_world_model,
)

#: CausalDyna's options of ``counterfactual_space="auto"``, which MBPO refuses as it refuses ``counterfactual_space``.
_AUTO_SPACE_KWARGS = ("counterfactual_temperature", "counterfactual_extension", "counterfactual_max_distinct")

SelfMBPO = TypeVar("SelfMBPO", bound="MBPO")

#: The model whose ``save()`` is writing SB3's part of its file: its ``get_parameters()`` leaves the world model out
#: then, which goes to its own member (``WORLD_MODEL_MEMBER``), so that SB3's ``SAC.load`` reads the file.
_SAVING_SB3_PART: ContextVar[Any] = ContextVar("sb3_causaldyna_saving_sb3_part", default=None)

#: ``load()`` of a file holding ``WORLD_MODEL_MEMBER`` hands the world model it read to the model under this
#: attribute (SB3's ``load`` sets its keyword arguments as attributes), for the ``set_parameters()`` call of SB3's
#: ``load``, which passes the ``.pth`` parts only.
_WORLD_MODEL_FROM_FILE = "_world_model_from_file"


class MBPO(SAC):
    """Model-based policy optimisation (Janner et al., 2019) on SAC, as the CausalDyna paper's baseline.

    Every ``model_train_freq`` env steps the ensemble is refit on the real buffer (random 80/20
    holdout split, early stopping), the model buffer is emptied (or, with ``model_retain_refits`` >
    1, keeps the last refits' rollouts) and ``n_rollouts`` branches of ``rollout_length`` model steps
    are run from real start states, the current policy acting. Each SAC update then draws
    ``real_ratio`` of its batch from the real buffer and the rest from the model buffer.

    The model is the paper's structural causal model: it predicts the change of the time-varying
    entries only; the properties and the other entries constant within an episode are inputs,
    copied through. Which entries those are is read from the env
    (``env.unwrapped.observation_layout``, as the tasks of ``sb3_causaldyna_envs`` declare it) unless
    given explicitly. The reward of model transitions comes from the env's
    ``compute_transition_reward(obs, action, next_obs)`` when it has one, otherwise from a reward head
    of the model. Clock entries (the layout's ``clocks``, or ``clock_indices``) are carried forward
    exactly and end a branch where the real episode is truncated; a termination function
    (``termination_fn``, the env's ``compute_termination``, or the built-in one of a Gymnasium MuJoCo
    task) marks terminal model transitions.

    :param policy: policy (``"MlpPolicy"``, a policy class), or an env id, in which case the policy
        is ``"MlpPolicy"``: ``MBPO("PickingMass-v0")`` works.
    :param env: the environment (env id, ``gym.Env`` or ``VecEnv``).
    :param learning_rate: SAC learning rate (actor, critic, entropy), the paper's 1e-4.
    :param buffer_size: size of the real replay buffer (the paper's 100k).
    :param learning_starts: random-action steps before learning (and the first model fit).
    :param gradient_steps: SAC updates per env step (the paper's 5).
    :param rollout_length: ``K``, steps per model rollout (>= 1), or MBPO's linear schedule
        ``[start_epoch, end_epoch, start_length, end_length]`` in epochs of 1000 env steps: ``K`` is
        ``start_length`` up to ``start_epoch``, ``end_length`` from ``end_epoch`` on, linearly
        interpolated (rounded down) in between, and set at every refit.
    :param property_indices: property name -> observation index, for envs that declare no layout.
    :param constant_indices: observation indices constant within an episode (copied through by the
        model); default: the env layout's constant entries, else the property indices.
    :param clock_indices: observation index -> ``(step, end)`` of the clock entries, for envs that
        declare no layout (default: the layout's ``clocks``): the change per env step and the value
        at which the episode is truncated (``None``: never), in observation units. The model
        carries clocks forward exactly (``next = obs + step``), never predicts them, and ends a
        branch after the transition that reaches ``end`` (stored with ``done = 0``: truncation is
        not termination).
    :param termination_fn: ``termination_fn(obs, action, next_obs) -> bool tensor [n]``, on torch
        tensors on the model's device (action in the env's units): True for terminal transitions,
        which model rollouts store with ``done = 1`` and end there. Default: the env's
        ``compute_termination(obs, action, next_obs)`` (numpy, like ``compute_transition_reward``),
        else the built-in function of a Gymnasium MuJoCo task (see
        :mod:`sb3_causaldyna.common.termination`), else none (every model transition has ``done = 0``;
        a warning if the real data holds terminal transitions).
    :param model_train_freq: env steps between refits of the model (and regenerations of the
        model buffer).
    :param n_rollouts: ``N_f``, rollouts per refit; default: enough for each model transition to
        be drawn about once before the next refit
        (``gradient_steps * model_train_freq * batch_size * (1 - real_ratio) / rollout_length``).
    :param real_ratio: share of real transitions in each SAC batch, in (0, 1].
    :param model_retain_refits: the model buffer keeps the rollouts of this many refits (FIFO);
        1 (default): it is emptied at every refit, as the CausalDyna paper does; MBPO keeps one epoch
        of 1000 env steps, ``1000 // model_train_freq`` refits.
    :param model_kwargs: the world model's settings (as ``policy_kwargs`` holds the policy's), any of
        the keys below; the others keep their defaults (the paper's model). The flat arguments these
        replaced (``model_epoch_size``, ``ensemble_size``, ...) are refused with a pointer to this form.

        - ``ensemble_size`` (``7``): members of the bootstrap ensemble.
        - ``n_elites`` (``None``): members used in rollouts, the ones with the lowest holdout error (default: the
          whole ensemble, as the paper draws one member of the ensemble per step).
        - ``net_arch`` (``[200, 200, 200]``): hidden widths of each member (the paper's 3 x 200).
        - ``activation_fn`` (``nn.SiLU``): activation of the model (Swish / SiLU, as the paper).
        - ``learning_rate`` (``0.0003``): Adam learning rate of the model.
        - ``weight_decay`` (``1e-05``): Adam weight decay of the model.
        - ``batch_size`` (``256``): minibatch size per member.
        - ``holdout_ratio`` (``0.2``): share of the real buffer held out for early stopping, in (0, 1); the
          model trains on the rest.
        - ``holdout_eval_size`` (``5000``): the holdout error is evaluated after every epoch on a random
          subset of this many holdout samples (drawn once per fit); ``None``: the whole holdout.
        - ``max_epochs`` (``6``): cap on epochs per warm refit.
        - ``epoch_size`` (``4000``): samples per member in one epoch (minibatches drawn with replacement
          from its bootstrap resample); ``None``: one pass over the training split (MBPO's epoch).
        - ``patience`` (``2``): epochs without a >1% holdout improvement of any member before a warm
          refit stops.
        - ``first_fit_max_epochs`` (``300``): cap on epochs of the first fit (and of the first fit after
          ``load()``), which runs to convergence: until no member improves its holdout error by more
          than 1% for ``first_fit_patience`` epochs.
        - ``first_fit_patience`` (``5``): patience of the first fit.
        - ``max_seconds`` (``None``): optional wall-clock cap per fit, first fit included (makes runs
          non-reproducible).
        - ``prefit_baseline`` (``False``): ``False`` (default): MBPO's official rule, the first epoch of a
          fit always counts as an improvement, so every member keeps at least one epoch of training on
          the new data and the model follows the policy's changing state distribution. ``True``: early
          stopping measures each member's improvement against its holdout error before the fit, so a
          member whose epochs never improve it by 1% keeps its previous weights (on ``PushingMass-v0``
          this froze the model at its first fit: ``results/benchmarks/model_refit_rules.md``).
        - ``property_features`` (``None``): what the model sees of each property: ``None`` (default: its
          observed value, the paper's model), ``"env"`` (the transform the env layout declares, e.g.
          ``1 / m`` for a mass, see ``ObservationLayout.property_features``) or a mapping property
          name -> ``"identity"``, ``"inverse"`` or ``"log"`` of its physical value. The observation, the
          buffers and the counterfactual intervention are unchanged: only the ensemble's input is.
        - ``property_structure`` (``'input'``): how the properties enter the model: ``"input"`` (default: as
          inputs of the network, through ``property_features``) or ``"linear"``: the prediction is
          affine in each property's feature, ``f(s', a) + sum_p phi_p(m_p) g_p(s', a)``, the network
          seeing the other entries ``s'`` only; with ``property_features="env"`` (``phi = 1 / m``
          for a mass) a force acting as ``F / m`` is exactly representable and extrapolates to unseen masses.
        - ``derived_entries`` (``None``): ``"env"``: the entries the env layout declares derived (the
          TriFinger fingertips, the forward kinematics of the joints) are not predicted but recomputed
          from each predicted state by the env's ``compute_derived_entries``; ``None`` (default, the
          paper's model): every time-varying entry is predicted.
        - ``reward_from`` (``'sample'``): ``"sample"`` (default, the paper's and MBPO's): a model transition's
          reward and termination are computed on its sampled next state; ``"mean"``: on the elite's mean
          prediction, while the stored next state stays sampled (model noise stays out of the reward).
        - ``deterministic_rollouts`` (``False``): rollouts step the elites' mean predictions, with no Gaussian
          draw (default ``False``).
        - ``reinit_freq`` (``None``): every this many refits the ensemble starts afresh (new weights, a new
          optimiser state) and is fit to convergence with the first fit's settings; ``None`` (default):
          always warm-started.

    :param fast_update: run the SAC updates with :func:`~sb3_causaldyna.common.fused_sac.fused_sac_train`
        (same result as SB3's ``SAC.train`` within float tolerance, checked by
        ``tests/test_fast_update.py``: critic weight gradients skipped in the actor backward, batches
        sampled at once, no per-step ``.item()``, fused Adam kernels); ``False``: SB3's ``SAC.train``.
        gSDE and batch norm always use SB3's path.
    :param precision: ``"float32"`` (default) or ``"bfloat16"``: run the hidden layers' matrix
        products of the SAC update, the model fit and the rollouts in bfloat16 (``torch.autocast``);
        output layers, parameters, optimiser states and buffers stay float32 (see
        :mod:`sb3_causaldyna.common.precision`). Reduced precision, off by default: see
        ``results/bf16_comparison/`` for its effect on learning.
    :param matmul_backend: ``"default"`` (torch's: MKL on x86 CPUs) or ``"onednn"``: the float32 matrix
        products of :meth:`train` (the SAC updates, the model fit, the rollouts) run on oneDNN's kernels,
        at float32 accuracy (results equal the default's to float32 rounding, not bit for bit). On AVX-512 AMD CPUs,
        where MKL takes its AVX2 path, the SAC update runs 1.5x and the model fit 1.6x faster
        (``results/benchmarks/matmul_backend.md``). CPU only; refused where oneDNN would round the products to
        bfloat16 (as it may on CPUs with AMX), measured on a probe (:mod:`sb3_causaldyna.common.matmul`).
    :param kwargs: everything else :class:`~stable_baselines3.SAC` accepts.
    """

    #: Rollouts run through their K steps this many at a time (activations stay in the CPU cache).
    rollout_chunk_size: int = 4096
    #: Whether the class has counterfactual rollouts (CausalDyna); decides which saved files it loads.
    has_counterfactual_rollouts: ClassVar[bool] = False
    #: ``save`` writes atomically (:func:`~sb3_causaldyna.common.atomic.save_atomically` need not wrap it).
    saves_atomically: ClassVar[bool] = True
    #: Constructor arguments kept under another attribute (the resolved value has the name): ``load(path, n_rollouts=...)``
    #: sets that attribute, as SB3's ``load`` sets an argument's own attribute.
    argument_attributes: ClassVar[dict[str, str]] = {
        "n_rollouts": "n_rollouts_spec",
        "property_indices": "property_indices_spec",
        "constant_indices": "constant_indices_spec",
        "clock_indices": "clock_indices_spec",
    }
    #: Saved tensors that may be infinite by design (the model's bounds, the holdout error of a member
    #: never evaluated): a save refuses a NaN there, and any non-finite value elsewhere.
    infinite_by_design: ClassVar[tuple[str, ...]] = (
        "dynamics_model.obs_low",
        "dynamics_model.obs_high",
        "dynamics_model.ensemble.holdout_error",
    )

    @with_task_settings
    def __init__(
        self,
        policy: str | type = "MlpPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 100_000,
        learning_starts: int = 5000,
        gradient_steps: int = 5,
        rollout_length: int | Sequence[int] = 10,
        property_indices: Mapping[str, int] | None = None,
        constant_indices: Sequence[int] | None = None,
        clock_indices: Mapping[int, tuple[float, float | None]] | None = None,
        termination_fn: TerminationFn | None = None,
        model_train_freq: int = 250,
        n_rollouts: int | None = None,
        real_ratio: float = 0.2,
        model_retain_refits: int = 1,
        model_kwargs: Mapping[str, Any] | None = None,
        fast_update: bool = True,
        precision: str = "float32",
        matmul_backend: str = "default",
        _init_setup_model: bool = True,
        **kwargs: Any,
    ):
        # MBPO("PickingMass-v0") or MBPO(env): the first argument is the env.
        is_env_id = isinstance(policy, str) and policy not in self.policy_aliases
        if env is None and is_env_id:
            _check_env_id(policy, self.policy_aliases)
        if env is None and (is_env_id or not isinstance(policy, (str, type))):
            policy, env = "MlpPolicy", policy
        rollout_schedule, model_settings = _checked_arguments(
            owner=type(self).__name__, rollout_length=rollout_length, model_kwargs=model_kwargs,
            model_train_freq=model_train_freq, model_retain_refits=model_retain_refits, termination_fn=termination_fn,
            constant_indices=constant_indices, clock_indices=clock_indices, n_rollouts=n_rollouts, real_ratio=real_ratio,
            fast_update=fast_update, precision=precision, matmul_backend=matmul_backend, kwargs=kwargs,
        )  # fmt: skip
        self._set_model_based_attributes(
            rollout_schedule=rollout_schedule, property_indices=property_indices, constant_indices=constant_indices,
            clock_indices=clock_indices, termination_fn=termination_fn, model_train_freq=model_train_freq,
            n_rollouts=n_rollouts, real_ratio=real_ratio, model_kwargs=model_kwargs, model_settings=model_settings,
            model_retain_refits=model_retain_refits, fast_update=fast_update, precision=precision,
            matmul_backend=matmul_backend,
        )  # fmt: skip
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            gradient_steps=gradient_steps,
            _init_setup_model=False,
            **kwargs,
        )
        check_int("buffer_size", buffer_size, 1)
        _check_sac_settings(self)
        self._check_buffer_holds_a_minibatch(buffer_size)
        if _init_setup_model:
            self._setup_model()

    def _set_model_based_attributes(
        self,
        rollout_schedule: RolloutLengthSchedule,
        property_indices: Mapping[str, int] | None,
        constant_indices: Sequence[int] | None,
        clock_indices: Mapping[int, tuple[float, float | None]] | None,
        termination_fn: TerminationFn | None,
        model_train_freq: int,
        n_rollouts: int | None,
        real_ratio: float,
        model_kwargs: Mapping[str, Any] | None,
        model_settings: Mapping[str, Any],
        model_retain_refits: int,
        fast_update: bool,
        precision: str,
        matmul_backend: str,
    ) -> None:
        """The settings given and the state the env and the first refit fill in, before SB3's ``__init__``."""
        #: ``rollout_length`` as given (saved in this form); :attr:`rollout_schedule` answers ``K``.
        self.rollout_length = rollout_schedule.value
        self.rollout_schedule = rollout_schedule
        self.property_indices_spec = None if property_indices is None else dict(property_indices)
        # As given (an index list is checked against the observation with the env): int() would make 1.5 an index.
        self.constant_indices_spec = None if constant_indices is None else list(constant_indices)
        self.clock_indices_spec = None if clock_indices is None else dict(clock_indices)
        self.termination_fn = termination_fn
        self.model_train_freq = int(model_train_freq)
        self.n_rollouts_spec = n_rollouts
        self.real_ratio = float(real_ratio)
        #: the user's ``model_kwargs`` as given; each setting (defaults filled in) is kept in the
        #: attribute of its former flat argument (``settings.attribute_name``), as saved files hold it.
        self.model_kwargs = None if model_kwargs is None else dict(model_kwargs)
        for key, value in model_settings.items():
            setattr(self, attribute_name(key), value)
        self.model_retain_refits = int(model_retain_refits)
        #: observation indices the model recomputes (the env's derived entries) instead of predicting.
        self.derived_indices: list[int] = []
        #: observation index -> (kind, scale, offset) of the properties the model sees transformed.
        self.input_features: dict[int, tuple[str, float, float]] = {}
        #: the same of the properties the model's prediction is affine in (``model_kwargs["property_structure"]="linear"``).
        self.linear_features: dict[int, tuple[str, float, float]] = {}
        self.fast_update = bool(fast_update)
        self.precision = precision
        self.matmul_backend = matmul_backend
        # Resolved from the env in _setup_model (and restored from the zip on load).
        self._metadata_resolved = False
        self.constant_mask: np.ndarray | None = None
        #: observation index -> (step, end) of the clock entries.
        self.clocks: dict[int, tuple[float, float | None]] = {}
        self.use_env_reward = False
        self.n_rollouts = 0
        self.current_rollout_length = rollout_schedule(0)
        self._warned_no_termination = False
        self._warned_learning_starts = False
        self._warned_invalid_counterfactuals = False
        #: The world model's random generator: ``None`` until ``_setup_model`` seeds it (``load()`` sets the saved one).
        self._model_rng: np.random.Generator | None = None
        #: The format of the attributes (``load()`` sets the file's, which ``_setup_model`` migrates).
        self.save_format_version = SAVE_FORMAT_VERSION
        self._last_model_fit = -1
        self.n_model_fits = 0
        self.model_stats: dict[str, float] = {}
        self.timings = {"model_fit": 0.0, "rollout": 0.0, "policy_update": 0.0}

    def _check_buffer_holds_a_minibatch(self, buffer_size: int) -> None:
        """Refuse a real replay buffer smaller than the model's minibatch (no model would ever be fit)."""
        # SB3's ReplayBuffer holds buffer_size // n_envs steps of every env; the model is fit once it
        # holds a minibatch (train()), so a smaller buffer would silently never fit a model.
        n_envs = getattr(self, "n_envs", None) or 1  # (no env: set by load() or set_env())
        capacity = max(buffer_size // n_envs, 1) * n_envs
        if capacity < self.model_batch_size:
            raise ValueError(
                f"buffer_size={buffer_size!r} must be >= model_kwargs['batch_size']={self.model_batch_size!r}: the model is fit "
                f"once the real replay buffer holds a minibatch, and this one holds at most {capacity} transitions"
                + (f" ({n_envs} envs)" if n_envs > 1 else "")
            )

    # ------------------------------------------------------------------------------ set-up
    @classmethod
    def _wrap_env(cls, env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:  # type: ignore[override]
        """SB3's ``_wrap_env`` (in ``__init__``, ``load`` and ``set_env``), refusing an action space that is
        not a Box with a clear message before SB3's bare ``AssertionError``. A single env (not a ``VecEnv``)
        is first wrapped in :class:`~sb3_causaldyna.common.step_contract.StepContract`, so that a step that
        returns a non-scalar reward or a wrongly shaped observation is named before SB3's wrappers fail on it."""
        if isinstance(env, gym.Env) and not isinstance(env, VecEnv):
            env = StepContract(env)
        env = super()._wrap_env(env, verbose, monitor_wrapper)
        if not isinstance(env.action_space, spaces.Box):
            raise ValueError(
                f"action_space={env.action_space}: {cls.__name__} supports only Box (continuous) action spaces, as "
                f"SAC does, not {type(env.action_space).__name__}"
            )
        return env

    def _setup_model(self) -> None:
        # load(): the attributes SB3 set from a file of an older format brought to this one (a new model: nothing).
        migrate_saved_attributes(self)
        # load() sets its keyword arguments as attributes, past __init__'s checks: the same checks, before anything is built.
        self._check_settings()
        # Here, not in __init__: the device is resolved, and load() (whose file may come from another CPU) passes too.
        validate_matmul_backend(self.matmul_backend, self.device)
        # Built again after load(), from the saved value (a schedule comes back from JSON as a list).
        self.rollout_schedule = RolloutLengthSchedule.from_value(self.rollout_length)
        self.rollout_length = self.rollout_schedule.value
        # Before SB3 builds the policy: a CNN (CnnPolicy, NatureCNN) fails inside a conv layer on a flat observation.
        name = type(self).__name__
        if not (isinstance(self.observation_space, spaces.Box) and len(self.observation_space.shape) == 1):
            raise ValueError(f"observation_space={self.observation_space}: {name} needs a flat Box observation space")
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"action_space={self.action_space}: {name} needs a Box action space")
        _check_policy(name, self.policy_class, self.policy_kwargs)
        super()._setup_model()
        self._setup_optimizer_kernels()
        if not self._metadata_resolved:
            self._resolve_env_metadata()
        elif self.env is not None:
            # load(path, env=...): what the given env declares, not what the saved one did.
            self._adopt_env_metadata()
        # Saved through JSON by SB3, which turns the integer keys into strings.
        self.clocks = _clock_map(self.clocks)
        self.input_features = _feature_map(self.input_features)
        self.linear_features = _feature_map(self.linear_features)
        obs_dim, act_dim = self.observation_space.shape[0], self.action_space.shape[0]
        self.dynamics_model = DynamicsModel(
            obs_dim,
            act_dim,
            self.constant_mask,
            learn_reward=not self.use_env_reward,
            n_members=self.ensemble_size,
            n_elites=self.n_elites,
            net_arch=self.model_net_arch,
            activation_fn=self.model_activation_fn,
            clock_steps={i: step for i, (step, _) in self.clocks.items()},
            input_features=self.input_features,
            linear_features=self.linear_features,
            derived_indices=self.derived_indices,
        ).to(self.device)
        # The fused Adam kernel: the same update rule as the default one, much cheaper per step on
        # the CPU for the ensemble's [members, in, out] tensors.
        self.model_optimizer = th.optim.Adam(
            self.dynamics_model.parameters(),
            lr=self.model_learning_rate,
            weight_decay=self.model_weight_decay,
            fused=True if self.device.type in ("cpu", "cuda") else None,
        )
        self.model_buffer = ModelReplayBuffer(
            self._model_buffer_capacity(), self.observation_space, self.action_space, self.device
        )
        # load() restores the generator saved with the model (SB3 sets the saved attributes before
        # calling _setup_model): a resumed run continues the model's random stream.
        if self._model_rng is None:
            self._model_rng = np.random.default_rng(self.seed)
        # The first fit, and the first after load(), runs to convergence (model_first_fit_*).
        self._first_fit_pending = True
        # The model buffer is never saved: regenerate it at the next train() (also after load()).
        self._model_buffer_stale = True
        self._reward_fn: TransitionFn | None = None
        self._derive_fn: Callable[[th.Tensor], th.Tensor] | None = None
        self._termination: TerminationFn | None = None

    def _check_settings(self) -> None:
        """The model-based settings, as ``__init__`` checks its arguments, read from the attributes (``load()`` sets
        its keyword arguments there; ``model_kwargs`` it checks itself)."""
        _checked_arguments(
            owner=type(self).__name__, rollout_length=self.rollout_length, model_kwargs=None,
            model_train_freq=self.model_train_freq, model_retain_refits=self.model_retain_refits,
            termination_fn=self.termination_fn, constant_indices=self.constant_indices_spec,
            clock_indices=self.clock_indices_spec, n_rollouts=self.n_rollouts_spec, real_ratio=self.real_ratio,
            fast_update=self.fast_update, precision=self.precision, matmul_backend=self.matmul_backend, kwargs={},
        )  # fmt: skip

    def _env_attr(self, name: str) -> Any:
        """An attribute of the (first) env, or ``None`` when it has none."""
        if self.env is None:
            return None
        try:
            return self.env.get_attr(name, indices=[0])[0]
        except AttributeError:
            return None

    def _observation_roles(self, **counterfactual: Any) -> ObservationRoles:
        """The roles of the observation entries (:func:`~sb3_causaldyna.common.observation_roles.resolve_observation_roles`)
        for this env and these arguments; ``counterfactual`` (CausalDyna's) asks for ``M`` too."""
        return resolve_observation_roles(
            self.observation_space.shape[0],
            self._env_attr("observation_layout"),
            property_indices=self.property_indices_spec,
            constant_indices=self.constant_indices_spec,
            clock_indices=self.clock_indices_spec,
            property_features=self.model_property_features,
            derived_entries=self.model_derived_entries,
            **counterfactual,
        )

    def _resolve_env_metadata(self) -> None:
        self._set_observation_roles(self._observation_roles())

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``, then the new env's metadata read as :meth:`load` reads it
        (:meth:`_adopt_env_metadata`: its reward function, clocks and, for CausalDyna, ``M``), so the
        model transitions follow the env the model now trains on.

        :param env: the new environment (same spaces, checked by SB3).
        :param force_reset: as SB3's.
        """
        super().set_env(env, force_reset=force_reset)
        # (No ensemble yet: a model built with _init_setup_model=False reads the env's metadata in _setup_model.)
        if self._metadata_resolved and getattr(self, "dynamics_model", None) is not None:
            self._adopt_env_metadata()

    def _adopt_env_metadata(self) -> None:
        """On ``load(path, env=...)``: resolve the metadata against the given env, as ``__init__`` does.

        What the saved ensemble's shape depends on stays as saved, with a warning where the env
        declares otherwise: which entries it predicts (the constant entries and clocks; a file of an
        earlier version may predict an entry the env now declares a clock) and whether it predicts
        the reward. A different clock step or end is adopted, with a warning.

        :raises ValueError: when the saved ensemble has no reward head and the env no reward function.
        """
        saved_mask = np.asarray(self.constant_mask, dtype=bool)
        saved_env_reward, n_rollouts = self.use_env_reward, self.n_rollouts
        saved_clocks = _clock_map(self.clocks)
        # (Files saved before input features existed hold none: their ensemble saw the raw values.)
        saved_features = _feature_map(self.input_features), _feature_map(self.linear_features)
        saved_derived = [int(i) for i in self.derived_indices]
        self._resolve_env_metadata()
        # The run's N_f is the one its last refit set (a rollout-length schedule changes it).
        self.n_rollouts = n_rollouts
        name = type(self).__name__
        if saved_env_reward and not self.use_env_reward:
            env_id = getattr(self._env_attr("spec"), "id", None)
            raise ValueError(
                f"{name}.load(..., env={env_id or self.env!r}): the saved world model does not fit this env: its "
                f"ensemble has no reward head (its env had {REWARD_METHOD}(obs, action, next_obs)) and this env has no "
                f"{REWARD_METHOD}, so model transitions would have no reward. Load it with an env that has one, or "
                "train a new model"
            )
        notes = []
        if self.use_env_reward and not saved_env_reward:
            self.use_env_reward = False
            notes.append(f"the saved ensemble predicts the reward and keeps doing so (this env's {REWARD_METHOD} is not used)")
        clocks = _clock_map(self.clocks)
        if not np.array_equal(saved_mask, self.constant_mask) or set(saved_clocks) != set(clocks):
            notes.append(
                f"the saved ensemble keeps its constant entries {np.flatnonzero(saved_mask).tolist()} and clocks "
                f"{saved_clocks}; this env declares {np.flatnonzero(self.constant_mask).tolist()} and {clocks}"
            )
            self.constant_mask, self.clocks = saved_mask, saved_clocks
        elif clocks != saved_clocks:
            notes.append(f"this env's clocks {clocks} replace the saved {saved_clocks}")
        if (_feature_map(self.input_features), _feature_map(self.linear_features)) != saved_features:
            notes.append(
                f"the saved ensemble keeps its property features (input, linear) {saved_features}; this env gives "
                f"{(self.input_features, self.linear_features)}"
            )
            self.input_features, self.linear_features = saved_features
        if self.derived_indices != saved_derived:
            notes.append(
                f"the saved ensemble keeps its derived entries {saved_derived}; this env declares {self.derived_indices}"
            )
            self.derived_indices = saved_derived
        if notes:
            warnings.warn(f"{name}.load(): {'; '.join(notes)}", stacklevel=5)

    def _set_observation_roles(self, roles: ObservationRoles) -> None:
        self.constant_mask = roles.constant_mask
        self.clocks = roles.clocks
        linear = self.model_property_structure == "linear"
        self.input_features = {} if linear else roles.input_features
        self.linear_features = dict(roles.property_features) if linear else {}
        self.derived_indices = list(roles.derived)
        # Options that find nothing to act on in this env say so rather than do nothing silently.
        idle = []
        if linear and not self.linear_features:
            idle.append("model_kwargs['property_structure']='linear' (the env declares no property)")
        if self.model_property_features is not None and not linear and not self.input_features:
            idle.append(
                f"model_kwargs['property_features']={self.model_property_features!r} (every property's feature is the identity)"
            )
        if self.model_derived_entries is not None and not self.derived_indices:
            idle.append(
                f"model_kwargs['derived_entries']={self.model_derived_entries!r} (the env layout declares no derived entry)"
            )
        if idle:
            warnings.warn(f"{type(self).__name__}: {'; '.join(idle)}: the model is the same as without it", stacklevel=4)
        if self.derived_indices and self._env_attr(DERIVED_METHOD) is None:
            raise ValueError(
                f"model_kwargs['derived_entries']={self.model_derived_entries!r}: the env declares derived entries "
                f"{self.derived_indices} but no {DERIVED_METHOD}(obs) to recompute them"
            )
        self.use_env_reward = self.env is not None and self._env_attr(REWARD_METHOD) is not None
        k = self.rollout_schedule(0)
        self.n_rollouts = self._default_n_rollouts(k) if self.n_rollouts_spec is None else int(self.n_rollouts_spec)
        self._metadata_resolved = True

    def _default_n_rollouts(self, rollout_length: int) -> int:
        n_envs = self.n_envs or 1
        per_call = self.train_freq.frequency * (n_envs if self.train_freq.unit.value == "step" else 1)
        updates = (self.gradient_steps if self.gradient_steps > 0 else per_call) * self.model_train_freq / max(per_call, 1)
        needed = updates * self.batch_size * (1.0 - self.real_ratio) / rollout_length
        return max(1, math.ceil(needed))

    def _model_buffer_capacity(self) -> int:
        return self.model_retain_refits * self.n_rollouts * self.current_rollout_length

    # ------------------------------------------------------------------------------ training
    def learn(
        self: SelfMBPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMBPO:
        """SAC's ``learn``; the TensorBoard run is named after the class (``CausalDyna_1``,
        ``MBPO_1``) unless ``tb_log_name`` is given.

        Unlike SB3, which accepts 0 (and a negative number) and trains nothing, ``total_timesteps`` must be >= 1:
        the budget rule of every front-end of the package (``causaldyna-train -n``, a YAML entry's ``n_timesteps``,
        ``causaldyna-experiment --timesteps``).

        :param total_timesteps: env steps to train for (counted from ``num_timesteps`` when ``reset_num_timesteps=False``).
        :raises ValueError: for a budget that is not a whole number >= 1.
        """
        check_budget("total_timesteps", total_timesteps)
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=type(self).__name__ if tb_log_name is None else tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _setup_learn(self, total_timesteps: int, *args: Any, **kwargs: Any) -> tuple[int, Any]:
        steps_before = self.num_timesteps
        total_timesteps, callback = super()._setup_learn(total_timesteps, *args, **kwargs)
        if self.num_timesteps != steps_before and self.n_model_fits:
            # learn(reset_num_timesteps=True) counts env steps from 0 again: the last refit keeps its distance from
            # now (it may lie "before 0"), or a second learn() would refit only once past the first one's last refit.
            self._last_model_fit -= steps_before - self.num_timesteps
        # SB3's time/time_elapsed and time/fps count from the start of this learn() call (also after load()):
        # time/<part>_s too, while self.timings keeps the totals since construction (saved with the model)
        self._timings_at_learn_start = dict(self.timings)
        # SB3 trains only once num_timesteps > learning_starts: a learn() that ends before says nothing.
        if total_timesteps <= self.learning_starts and not self._warned_learning_starts:
            warnings.warn(
                f"{type(self).__name__}.learn() ends at {total_timesteps} env steps, not past learning_starts="
                f"{self.learning_starts}: these steps only collect random-action transitions, and neither the "
                "model nor the policy is trained. Learn for more steps, or lower learning_starts.",
                stacklevel=4,
            )
            self._warned_learning_starts = True
        return total_timesteps, callback

    def _store_transition(
        self,
        replay_buffer: Any,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's ``_store_transition``, refusing a non-finite observation, action or reward before it
        enters the replay buffer (:func:`~sb3_causaldyna.common.checks.check_finite_transitions`)."""
        # What SB3 stores: the unnormalised values, and the final observation of a finished episode.
        if self._vec_normalize_env is not None:
            obs, next_obs = self._last_original_obs, self._vec_normalize_env.get_original_obs()
            stored_reward = self._vec_normalize_env.get_original_reward()
        else:
            obs, next_obs, stored_reward = self._last_obs, new_obs, reward
        final = [i for i, done in enumerate(dones) if done and infos[i].get("terminal_observation") is not None]
        if final:
            next_obs = np.array(next_obs, copy=True)
            for i in final:
                next_obs[i] = infos[i]["terminal_observation"]
        check_finite_transitions(
            type(self).__name__, self.num_timesteps, obs=obs, next_obs=next_obs, action=buffer_action, reward=stored_reward
        )
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        with matmul_backend_context(self.matmul_backend):
            self._train(gradient_steps, batch_size)

    def _train(self, gradient_steps: int, batch_size: int) -> None:
        """:meth:`train`'s work, on the float32 matrix library of ``matmul_backend``."""
        due = self._model_buffer_stale or self.num_timesteps - self._last_model_fit >= self.model_train_freq
        # A fit needs at least one minibatch of real data (e.g. right after load() without its
        # replay buffer); until then the batches are real data only.
        if due and self.replay_buffer.size() * self.replay_buffer.n_envs >= self.model_batch_size:
            self.refit_and_rollout()
        mixed = MixedReplayView(self.replay_buffer, self.model_buffer, self.real_ratio, self.gamma)
        start = time.perf_counter()
        with self._autocast(), self._float32_outputs():
            if self._uses_fused_update():
                batches = mixed.sample_batches(gradient_steps, batch_size, self._vec_normalize_env) if gradient_steps > 0 else []
                fused_sac_train(self, gradient_steps, batch_size, batches=batches)
            else:
                # SB3's SAC.train samples self.replay_buffer: it runs on the model as seen with the mixed view for
                # its replay buffer, so that it samples the mix while the model's replay_buffer stays the real one.
                try:
                    super().train.__func__(_WithReplayBuffer(self, mixed), gradient_steps, batch_size)
                except ValueError as exc:
                    # SB3's actor builds a torch Normal, which refuses a NaN mean naming no cause: name it.
                    raise_if_update_non_finite(self, gradient_steps, {}, cause=exc, counted=False)
                    raise
                if gradient_steps > 0:
                    # SB3 logged the call's mean losses (host floats): one synchronisation more per call, for the screen.
                    logged = {
                        name: self.logger.name_to_value[f"train/{name}"]
                        for name in SAC_LOSSES
                        if f"train/{name}" in self.logger.name_to_value
                    }
                    check_update(self, gradient_steps, [*logged.values(), float(parameter_screen(self))], logged)
        self.timings["policy_update"] += time.perf_counter() - start
        at_start = getattr(self, "_timings_at_learn_start", {})  # train() called outside learn(): the totals
        for key, seconds in self.timings.items():
            self.logger.record(f"time/{key}_s", seconds - at_start.get(key, 0.0))

    def _uses_fused_update(self) -> bool:
        """Whether the SAC updates run :func:`~sb3_causaldyna.common.fused_sac.fused_sac_train`: ``fast_update``, and
        nothing it does not reproduce (gSDE, batch norm)."""
        return self.fast_update and fast_path_supported(self)[0]

    def _setup_optimizer_kernels(self) -> None:
        """Put the SAC optimisers on the kernels of the update that steps them: the fused Adam kernel for
        :meth:`_uses_fused_update`, else SB3's default. Once where the optimisers are built (``_setup_model``) and
        where their state is replaced (``set_parameters``, which ``load()`` calls, restores the saved kernel flags)."""
        impl = "fused" if self._uses_fused_update() else "default"
        set_optimizer_impl([self.actor.optimizer, self.critic.optimizer, self.ent_coef_optimizer], impl)

    @property
    def compute_dtype(self) -> th.dtype | None:
        """The reduced-precision compute dtype of ``precision`` (``None`` for float32)."""
        return PRECISIONS[self.precision]

    def _autocast(self):
        """``torch.autocast`` to :attr:`compute_dtype`, or nothing for float32."""
        return autocast(self.device, self.compute_dtype)

    def _float32_outputs(self):
        """Keep the policy's output layers in float32 under :meth:`_autocast`."""
        return float32_layers(sac_output_layers(self.policy) if self.compute_dtype is not None else [])

    # ------------------------------------------------------------------------------ model fit
    def model_fit_kwargs(self, first: bool) -> dict[str, Any]:
        """Keyword arguments of :meth:`DynamicsModel.fit` for the first fit (to convergence) or a warm refit."""
        return dict(
            holdout_ratio=self.holdout_ratio,
            holdout_eval_size=self.model_holdout_eval_size,
            batch_size=self.model_batch_size,
            epoch_size=self.model_epoch_size,
            max_epochs=self.model_first_fit_max_epochs if first else self.model_max_epochs,
            patience=self.model_first_fit_patience if first else self.model_patience,
            max_seconds=self.model_max_seconds,
            compute_dtype=self.compute_dtype,
            prefit_baseline=self.model_prefit_baseline,
        )

    def fit_model(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor) -> FitResult:
        """Fit the ensemble on real transitions: to convergence the first time (and the first time
        after ``load()``), with the warm-refit caps after that."""
        reinit_freq = self.model_reinit_freq
        if reinit_freq is not None and self.n_model_fits > 0 and self.n_model_fits % reinit_freq == 0:
            # A fresh ensemble, fit to convergence as the first: no drift carried over from old data.
            self.dynamics_model.ensemble.reset_parameters()
            self.model_optimizer.state.clear()
            self._first_fit_pending = True
        first = self._first_fit_pending
        fit = self.dynamics_model.fit(
            obs, actions, next_obs, rewards, self.model_optimizer, self._model_rng, **self.model_fit_kwargs(first)
        )
        self._first_fit_pending = False
        return fit

    def refit_and_rollout(self) -> None:
        """Refit the ensemble on the real buffer, then refill the model buffer with fresh rollouts."""
        start = time.perf_counter()
        dev = self.device
        obs, actions, next_obs, rewards = (
            th.as_tensor(a, device=dev, dtype=th.float32) for a in real_transitions(self.replay_buffer)
        )
        first = self._first_fit_pending
        fit = self.fit_model(obs, actions, next_obs, rewards)
        if fit.skipped_updates and not fit.updates:
            # Every minibatch non-finite: the ensemble learned nothing from the data, and would run its
            # rollouts on stale (or, at the first fit, random) weights as if it had.
            raise NonFiniteError(
                f"{type(self).__name__}: the model fit at num_timesteps={self.num_timesteps} took no optimiser step: "
                f"the loss of each of its {fit.skipped_updates} minibatches was non-finite (its weights and optimiser "
                "state are as before the fit). The real data is finite (it is checked where it enters the replay "
                "buffer) but of a magnitude that overflows float32 in the model's normalisation or loss: an "
                "observation or reward near 3.4e38, or a spread of values beyond float32's range."
            )
        self.timings["model_fit"] += time.perf_counter() - start
        self._last_model_fit = self.num_timesteps
        self.n_model_fits += 1
        start = time.perf_counter()
        self._prepare_rollouts()
        rollout_stats = self.generate_rollouts(obs)
        self.timings["rollout"] += time.perf_counter() - start
        self._model_buffer_stale = False
        self.model_stats = {
            "train_loss": fit.train_loss,
            "holdout_mse": fit.holdout_mse,
            "epochs": fit.epochs,
            "updates": fit.updates,
            "fit_seconds": fit.seconds,
            "first_fit": float(first),
            "n_fits": self.n_model_fits,
            "rollout_length": float(self.current_rollout_length),
            **rollout_stats,
        }
        for key, value in self.model_stats.items():
            self.logger.record(f"model/{key}", value)
        # Not in model_stats (whose keys the pinned behaviour fixes): minibatches with a non-finite loss.
        self.logger.record("model/skipped_updates", fit.skipped_updates)
        if fit.skipped_updates:
            warnings.warn(
                f"{type(self).__name__}: the model fit at num_timesteps={self.num_timesteps} skipped {fit.skipped_updates} "
                f"of {fit.skipped_updates + fit.updates} minibatches whose loss was non-finite (no optimiser step on "
                "them; the ensemble and its optimiser state stay finite). Real data of extreme magnitude can cause it.",
                stacklevel=2,
            )
        self.logger.record("model/elites", " ".join(map(str, fit.elites)), exclude=("tensorboard", "csv", "json"))

    def _prepare_rollouts(self) -> None:
        """The step between a refit's fit and its rollouts: set what the rollouts draw from. MBPO: ``K`` (and, by
        default, ``N_f``) for this refit, the model buffer resized to match; CausalDyna also rebuilds ``M`` there
        (``counterfactual_space="auto"``)."""
        self.current_rollout_length = self.rollout_schedule(self.num_timesteps)
        # (From the spec too: one given to load() replaces the saved run's N_f; otherwise it is the same value.)
        self.n_rollouts = (
            self._default_n_rollouts(self.current_rollout_length) if self.n_rollouts_spec is None else int(self.n_rollouts_spec)
        )
        self.model_buffer.resize(self._model_buffer_capacity())

    # ------------------------------------------------------------------------------ rollouts
    def _resolve_transition_fns(self) -> None:
        """Resolve the reward and termination functions of model transitions (once per refit), as
        torch callables; warn once if the real data has terminal transitions and none is known."""
        self._reward_fn = env_transition_fn(self.env, REWARD_METHOD, th.float32) if self.use_env_reward else None
        self._derive_fn = env_derive_fn(self.env) if self.derived_indices else None
        self._termination = resolve_termination_fn(self.termination_fn, self.env, self._env_attr)
        if self._termination is None and not self._warned_no_termination:
            n_terminal = real_terminal_count(self.replay_buffer)
            if n_terminal:
                warnings.warn(
                    f"{type(self).__name__}: the real replay buffer holds {n_terminal} terminal transitions (done without "
                    "a time-out), but no termination function is known for this env, so every model transition has "
                    "done = 0. Give one: termination_fn=fn(obs, action, next_obs) -> bool tensor (torch, action in "
                    "the env's units), or declare compute_termination(obs, action, next_obs) on the env (numpy, like "
                    "compute_transition_reward).",
                    stacklevel=2,
                )
                self._warned_no_termination = True

    @th.no_grad()
    def _rollout_actions(self, obs: th.Tensor) -> th.Tensor:
        """Actions of the current (stochastic) policy, in the buffer's [-1, 1] scale."""
        if self._vec_normalize_env is not None:
            obs = th.as_tensor(self._vec_normalize_env.normalize_obs(obs.cpu().numpy()), device=self.device, dtype=th.float32)
        with self._autocast(), self._float32_outputs():
            return actor_sample(self.actor, obs, with_log_prob=False)[0].float()

    def _start_indices(self, pool_size: int, n: int) -> th.Tensor:
        """Indices of the ``n`` real start states of a refit's rollouts (drawn with replacement)."""
        return th.as_tensor(self._model_rng.integers(0, pool_size, n), device=self.device)

    def _branch_start_states(self, states: th.Tensor) -> tuple[th.Tensor, int]:
        """The hook on the start states of a refit's branches: MBPO keeps the real states.

        :param states: ``[n, obs_dim]`` real start states (a fresh tensor the hook may change).
        :return: the start states, and how many of the first of them are counterfactual (MBPO: 0).
        """
        return states, 0

    def _store_rollout_step(self, rollout: RolloutStep) -> None:
        """Write one step of the rollouts into the model buffer."""
        step = rollout.step
        self.model_buffer.extend(
            step.obs, step.next_obs, step.actions, step.rewards, step.terminated.float(), rollout.counterfactual
        )

    @th.no_grad()
    def generate_rollouts(self, start_pool: th.Tensor) -> dict[str, float]:
        """Fill the model buffer: ``n_rollouts`` branches of ``K`` model steps from start states
        drawn from ``start_pool``, passed through :meth:`_branch_start_states` first.

        A branch ends at its first non-finite or out-of-range prediction, which is not stored, and
        after a stored transition that terminates (``done = 1``) or reaches a clock's end value
        (truncation, ``done = 0``); see :func:`~sb3_causaldyna.common.rollouts.branched_rollouts`.

        :return: the rollouts' statistics (logged under ``model/``).
        """
        self._resolve_transition_fns()
        n, k = self.n_rollouts, self.current_rollout_length
        start, n_cf = self._branch_start_states(start_pool[self._start_indices(start_pool.shape[0], n)])
        stats = {"rollouts": float(n), "counterfactual_rollout_share": n_cf / n}
        # The elites' disagreement on (a sample of) each kind of branch start.
        probe = 1024
        for name, states in (("counterfactual", start[:n_cf][:probe]), ("factual", start[n_cf:][:probe])):
            stats[f"disagreement_{name}"] = self.dynamics_model.disagreement(states, self._rollout_actions(states))
        if self.model_retain_refits == 1:
            # The CausalDyna paper's model buffer: emptied at every refit.
            self.model_buffer.reset()
        model_env = ModelEnv(
            self.dynamics_model.predictor(self.compute_dtype, self._derive_fn),
            self.action_space,
            self._reward_fn,
            self._termination,
            self.clocks,
            reward_from=self.model_reward_from,
            deterministic=self.model_deterministic_rollouts,
        )
        counts = branched_rollouts(
            model_env, self._rollout_actions, start, k, self._store_rollout_step, n_cf, self.rollout_chunk_size
        )
        n_stored, planned = counts.transitions, float(n * k)
        stats["transitions"] = float(n_stored)
        # Planned transitions lost to invalid predictions (not those of branches that ended).
        stats["invalid_share"] = 1.0 - (n_stored + counts.ended_early) / planned
        stats["counterfactual_share"] = counts.counterfactual / n_stored if n_stored else 0.0
        stats["terminated_share"] = counts.terminated / n_stored if n_stored else 0.0
        stats["truncated_share"] = counts.truncated / n_stored if n_stored else 0.0
        if n_cf:
            self._check_counterfactual_branches(counts, n, n_cf)
        return stats

    def _check_counterfactual_branches(self, counts: RolloutCounts, n: int, n_cf: int) -> None:
        """Log the share of counterfactual branches whose first prediction was invalid
        (``model/counterfactual_invalid_share``), and warn once when it is half of them or more while most factual
        branches are valid: ``M`` then lies so far from the data the model was fit on that the run trains (nearly)
        as MBPO, without saying so. (Where the factual branches fail as well, the model is at fault, not ``M``:
        ``model/invalid_share`` shows it.)"""
        share = 1.0 - counts.started_counterfactual / n_cf
        # Not in model_stats (whose keys the pinned behaviour fixes).
        self.logger.record("model/counterfactual_invalid_share", share)
        factual = 1.0 - (counts.started - counts.started_counterfactual) / (n - n_cf) if n > n_cf else None
        if share < 0.5 or (factual is not None and factual >= 0.5):
            return
        if self._warned_invalid_counterfactuals:
            return
        # (M is CausalDyna's: MBPO has none, though a subclass's hook may mark branches counterfactual without one.)
        space = getattr(self, "counterfactual_space", None)
        compared = "" if factual is None else f"; of the factual ones {factual:.0%}"
        warnings.warn(
            f"{type(self).__name__}: {share:.0%} of the {n_cf} counterfactual branches of the refit at num_timesteps="
            f"{self.num_timesteps} were invalid from their first step (a prediction non-finite or beyond the range of "
            f"the data the model was fit on{compared}), so they add no transition: M "
            f"({getattr(space, 'distributions', space)}) lies too far from the data, and the run trains (nearly) as "
            "MBPO. Bring M closer to the training properties; model/counterfactual_invalid_share logs the share at "
            "every refit. (Warned once.)",
            stacklevel=2,
        )
        self._warned_invalid_counterfactuals = True

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, refusing an observation with a NaN or inf (torch's ``Normal`` then raised an error naming
        no cause).

        :param observation: the observation (``[obs_dim]``) or a batch (``[n, obs_dim]``).
        :param state: as SB3's (no recurrent state here).
        :param episode_start: as SB3's.
        :param deterministic: the mean action instead of a sample.
        :raises ValueError: naming the non-finite entries.
        """
        if not isinstance(observation, dict):
            values = np.asarray(observation)
            if values.dtype.kind in "fc" and not np.isfinite(values).all():
                entries = non_finite_entries("observation", values)
                shown = ", ".join(entries[:5]) + (f", ... ({len(entries)} in all)" if len(entries) > 5 else "")
                raise ValueError(
                    f"{type(self).__name__}.predict(): the observation holds non-finite values ({shown}; entries of "
                    "the flattened array): the policy cannot act on them. Wrap the env in "
                    "stable_baselines3.common.vec_env.VecCheckNan to find where they come from"
                )
        return super().predict(observation, state, episode_start, deterministic)

    # ------------------------------------------------------------------------------ save / load
    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """SB3's ``save``, written atomically: to a temporary file beside ``path``, renamed onto it once
        complete and flushed to disk (:func:`~sb3_causaldyna.common.atomic.write_zip_atomically`), so an
        interrupt or a full disk mid-write leaves the previous file at ``path`` intact (and no partial
        temporary file). A model holding a NaN or inf is refused
        (:class:`~sb3_causaldyna.common.non_finite.NonFiniteError`), writing nothing.

        The file is SB3's zip file of the SAC parts (policy, optimisers, entropy coefficient, attributes), which
        SB3's ``SAC.load`` reads, plus the world model (ensemble and its optimiser) in one member,
        ``world_model.pt`` (format 2, :mod:`~sb3_causaldyna.mbpo.saved_files`).

        :param path: where to save (``.zip`` appended when it has no suffix, as SB3 does), or a file object.
        :param exclude: attributes not to save, in addition to the default ones.
        :param include: attributes to save although they are excluded by default.
        """
        refuse_non_finite_save(self, f"{type(self).__name__}.save({path!r})")
        write_zip_atomically(lambda target: self._write_file(target, exclude, include), path)

    def _write_file(self, target: Any, exclude: Iterable[str] | None, include: Iterable[str] | None) -> None:
        """Write the file :meth:`save` describes to ``target`` (a path or a file object, as SB3's ``save`` takes).

        SB3's part is written in memory first and the world model's member added to it there, so that a write-only
        file object (which a zip file cannot be appended to) gets the same file as a path.
        """
        buffer = io.BytesIO()
        token = _SAVING_SB3_PART.set(self)
        try:
            super().save(buffer, exclude=exclude, include=include)
        finally:
            _SAVING_SB3_PART.reset(token)
        write_world_model(buffer, {part: recursive_getattr(self, part).state_dict() for part in WORLD_MODEL_PARTS})
        # SB3's opening of a target: '.zip' appended to a path without a suffix, a folder saved beside (warning).
        file = open_path(target, "w", verbose=0, suffix="zip")
        try:
            file.write(buffer.getbuffer())
        finally:
            if isinstance(target, (str, pathlib.Path)):
                file.close()

    def get_parameters(self) -> dict[str, dict]:
        """SB3's: the state dict of every module and optimiser by name, the world model's (``dynamics_model``,
        ``model_optimizer``) included; :meth:`set_parameters` takes what it returns.

        :return: part name -> state dict.
        """
        params = super().get_parameters()
        if _SAVING_SB3_PART.get() is self:
            # save(): SB3 writes these as `.pth` parts, which SAC.load would not load; they get their own member.
            for part in WORLD_MODEL_PARTS:
                del params[part]
        return params

    def set_parameters(
        self,
        load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | TensorDict,
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters``, all or nothing: the names, and every state dict on a copy of its module or
        optimiser, are checked before anything changes (SB3 replaced the policy and the ensemble's normalisers, then
        raised at a later part that did not fit). A part that does not fit raises torch's error (``RuntimeError`` of
        a module, ``ValueError`` of an optimiser) prefixed with its name, and the model is as before.

        :param load_path_or_dict: a file saved by ``save()`` (of any format: the world model in its own member or in
            ``.pth`` parts), or a mapping part name -> state dict, as ``get_parameters()`` returns.
        :param exact_match: as SB3's: every part and every entry must be given (else only the given ones change).
        :param device: where a file's tensors are loaded.
        :raises NonFiniteError: when a tensor given holds a NaN or inf (the model's bounds may be infinite).
        """
        if isinstance(load_path_or_dict, dict):
            params = load_path_or_dict
        else:
            params = load_from_zip_file(load_path_or_dict, device=device, load_data=False)[1]
            params = {**params, **(saved_world_model(load_path_or_dict, device) or {})}
        # load() of a file of format 2: SB3's load passes the `.pth` parts; load() read the world model's member.
        from_file = self.__dict__.pop(_WORLD_MODEL_FROM_FILE, None)
        if from_file is not None:
            params = {**params, **from_file}
        name = f"{type(self).__name__}.set_parameters()"
        expected = set(self._get_torch_save_params()[0])
        if exact_match and set(params) != expected:
            missing, unknown = sorted(expected - set(params)), sorted(set(params) - expected)
            raise ValueError(
                f"{name}: the parts given do not match the model's (missing: {missing}, unknown: {unknown}; expected "
                f"{sorted(expected)}): nothing was changed"
            )
        # The same rule as save(): a NaN or inf would make every prediction NaN (bounds may be infinite).
        shown = non_finite_summary(params, skip=self.infinite_by_design)
        if shown:
            raise NonFiniteError(f"{name}: the parameters given hold non-finite values ({shown}): nothing was changed")
        objects = {}
        for part in params:
            try:
                objects[part] = recursive_getattr(self, part)
            except Exception as exc:
                raise ValueError(f"{name}: {part!r} is not a part of the model: nothing was changed") from exc
        # One copy with a shared memo: the optimisers' copies hold the copied modules' parameters.
        for part, target in copy.deepcopy(objects).items():
            try:
                if isinstance(target, th.optim.Optimizer):
                    target.load_state_dict(params[part])
                else:
                    target.load_state_dict(params[part], strict=exact_match)
            except (RuntimeError, ValueError) as exc:
                raise type(exc)(f"{name}: {part!r} does not fit the model, nothing was changed: {exc}") from exc
        super().set_parameters(params, exact_match=exact_match, device=device)
        self._setup_optimizer_kernels()

    def _excluded_save_params(self) -> list[str]:
        # _reward_fn / _termination may hold the env's bound methods: resolved again at every refit.
        return [
            *super()._excluded_save_params(),
            "model_buffer",
            "dynamics_model",
            "model_optimizer",
            "_reward_fn",
            "_termination",
            "_derive_fn",
            "_timings_at_learn_start",
            "rollout_schedule",  # built again from rollout_length
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, *WORLD_MODEL_PARTS], variables

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMBPO],
        path: str | pathlib.Path | Any,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMBPO:
        """SB3's ``load``, refusing a file of the other algorithm: an MBPO file does not load as
        CausalDyna, nor a CausalDyna file as MBPO. (Files of version 0.1, where MBPO was CausalDyna
        without counterfactual rollouts, load into either.) A file without the world model (e.g. SAC's)
        is refused, naming the missing part.

        The file's format version (``save_format_version`` in its data, see :mod:`~sb3_causaldyna.mbpo.saved_files`)
        is read first: a newer format than this code reads is refused, naming both versions; an older one is
        migrated to the current attributes. The world model comes from the file's ``world_model.pt`` (format 2), or
        from its ``dynamics_model.pth`` and ``model_optimizer.pth`` (formats 0 and 1), all parts set at once by
        :meth:`set_parameters`.

        With ``env``, the env's metadata (reward function, properties, test distributions, clocks)
        is read again, as at construction (see :meth:`_adopt_env_metadata`): a different ``M`` or
        clock is adopted with a warning; what the saved ensemble's shape depends on (the entries it
        predicts, its reward head) stays as saved, with a warning where the env differs; an env
        without a reward function for an ensemble without a reward head is refused, as SB3 refuses
        other spaces. ``model_kwargs=dict(...)`` changes those world-model settings (e.g. the fit's; the
        ensemble's shape must match the saved one), the others stay as saved.

        A path that does not exist, a file that is truncated or damaged (not a zip, no ``data`` part, a part
        whose CRC does not match) or holds a part that is not a tensor file raises a ``FileNotFoundError`` /
        ``ValueError`` naming the file and the part, where SB3 reports ``<path>.zip.zip``, a bare
        ``AssertionError`` or torch's hint to load unsafely."""
        refuse_flat_model_arguments(kwargs)
        if not cls.has_counterfactual_rollouts:
            refuse_counterfactual_arguments(cls.__name__, kwargs)
        for argument, attribute in cls.argument_attributes.items():
            if argument in kwargs:
                kwargs[attribute] = kwargs.pop(argument)
        # model_kwargs=dict(...) sets those settings (SB3's load sets attributes by their names), the
        # others stay as saved.
        given = dict(kwargs.pop("model_kwargs", None) or {})
        settings = resolve_model_kwargs(given)
        kwargs.update({attribute_name(key): settings[key] for key in given})
        if isinstance(path, (str, os.PathLike)):
            check_saved_file(cls.__name__, path)
        saved = saved_archive(path)
        if saved is not None:
            # The file's format version (refusing a newer one) goes to _setup_model, which migrates an older one.
            kwargs[FORMAT_VERSION_KEY] = saved_format_version(saved[0], path)
            check_saved_parts(cls, *saved, path)
            # Format 2 on: SB3's load reads the `.pth` parts only; the world model is set with them (set_parameters).
            if WORLD_MODEL_MEMBER in saved[1]:
                kwargs[_WORLD_MODEL_FROM_FILE] = saved_world_model(path, device)
        try:
            model = super().load(
                path,
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
        except Exception as exc:
            damaged = unreadable_part(path) if isinstance(path, (str, os.PathLike)) else None
            if damaged is not None:
                raise damaged_part_error(path, *damaged) from exc
            # SB3's fallback for DQN files of SB3 < 2.4 turns the ValueError of set_parameters() (a part that does
            # not fit) into KeyError('policy.optimizer'), which SAC has not: the ValueError says what is wrong.
            if isinstance(exc, KeyError) and isinstance(exc.__context__, ValueError):
                raise exc.__context__ from None
            raise
        if given:
            model.model_kwargs = {**(model.model_kwargs or {}), **given}
        # SB3's load sets keyword arguments as attributes, past __init__'s checks: the same checks here.
        _check_sac_settings(model)
        return model


class _WithReplayBuffer:
    """``model`` with ``replay_buffer`` standing for another buffer: every other attribute, read or written, is the
    model's. SB3's ``SAC.train`` runs on it to sample the real/model mix (``self.replay_buffer.sample``) while it
    updates the model's networks, counters and logger; the model itself is not changed to do so.

    :param model: the algorithm.
    :param replay_buffer: what ``replay_buffer`` is here (the :class:`~sb3_causaldyna.common.batch_mix.MixedReplayView`).
    """

    def __init__(self, model: SAC, replay_buffer: Any):
        object.__setattr__(self, "_model", model)
        object.__setattr__(self, "replay_buffer", replay_buffer)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._model, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._model, name, value)


def _clock_map(clocks: Mapping[Any, Any]) -> dict[int, tuple[float, float | None]]:
    """Clocks as ``index -> (step, end)`` (saved through JSON by SB3: string keys, lists)."""
    return {int(i): (float(step), None if end is None else float(end)) for i, (step, end) in clocks.items()}


def _feature_map(features: Mapping[Any, Any]) -> dict[int, tuple[str, float, float]]:
    """Input features as ``index -> (kind, scale, offset)`` (saved through JSON by SB3: string keys, lists)."""
    return {int(i): (str(kind), float(scale), float(offset)) for i, (kind, scale, offset) in features.items()}


def _check_env_id(name: str, policy_aliases: Mapping[str, Any]) -> None:
    """``MBPO(name)`` with no env: ``name`` must be a registered env id (or ``"module:EnvId"``, which
    Gymnasium imports), else neither reading of it works and the message names both."""
    if name in gym.registry or ":" in name:
        return
    close = difflib.get_close_matches(name, [*policy_aliases, *gym.registry], n=1)
    raise ValueError(
        f"policy={name!r} with no env: neither a policy alias ({sorted(policy_aliases)}) nor a registered env id"
        + (f"; did you mean {close[0]!r}?" if close else "")
    )


def _check_policy(owner: str, policy_class: type, policy_kwargs: Mapping[str, Any]) -> None:
    """Refuse a policy with a CNN or dict-observation features extractor, before SB3 builds it (a conv layer
    fails on the flat observation): the world model predicts flat observation vectors, with ``MlpPolicy``."""
    from stable_baselines3.common.torch_layers import CombinedExtractor, NatureCNN
    from stable_baselines3.sac.policies import CnnPolicy, MultiInputPolicy

    extractor = (policy_kwargs or {}).get("features_extractor_class")
    if isinstance(policy_class, type) and issubclass(policy_class, (CnnPolicy, MultiInputPolicy)):
        raise ValueError(
            f"policy={policy_class.__name__}: {owner} supports MlpPolicy (or another policy on flat observations) only: "
            "its world model predicts flat Box observations, which a CNN or a dict-observation policy cannot take"
        )
    if isinstance(extractor, type) and issubclass(extractor, (NatureCNN, CombinedExtractor)):
        raise ValueError(
            f"policy_kwargs['features_extractor_class']={extractor.__name__}: {owner} needs a features extractor for "
            "flat Box observations (the default FlattenExtractor, or an MLP), not an image or dict-observation one"
        )


def _checked_arguments(
    owner: str,
    rollout_length: int | Sequence[int],
    model_kwargs: Mapping[str, Any] | None,
    model_train_freq: int,
    model_retain_refits: int,
    termination_fn: TerminationFn | None,
    constant_indices: Sequence[int] | None,
    clock_indices: Mapping[int, tuple[float, float | None]] | None,
    n_rollouts: int | None,
    real_ratio: float,
    fast_update: bool,
    precision: str,
    matmul_backend: str,
    kwargs: Mapping[str, Any],
) -> tuple[RolloutLengthSchedule, dict[str, Any]]:
    """``MBPO.__init__``'s own arguments checked, in this order, before SB3 builds anything (``kwargs``: SAC's).

    :return: the rollout-length schedule and the world model's settings (defaults filled in).
    """
    refuse_counterfactual_arguments(owner, kwargs)
    refuse_flat_model_arguments(kwargs)
    rollout_schedule = RolloutLengthSchedule.from_value(rollout_length)
    model_settings = resolve_model_kwargs(model_kwargs)
    check_int("model_train_freq", model_train_freq, 1)
    check_int("model_retain_refits", model_retain_refits, 1)
    if termination_fn is not None and not callable(termination_fn):
        raise ValueError(f"termination_fn={termination_fn!r} must be a callable (obs, action, next_obs) -> bool tensor, or None")
    if constant_indices is not None and (
        isinstance(constant_indices, (str, bytes)) or not isinstance(constant_indices, Sequence)
    ):
        raise ValueError(f"constant_indices={constant_indices!r}: expected a sequence of observation indices")
    if clock_indices is not None and not isinstance(clock_indices, Mapping):
        raise ValueError(f"clock_indices={clock_indices!r}: expected a mapping observation index -> (step, end)")
    if n_rollouts is not None:
        check_int("n_rollouts", n_rollouts, 1)
    check_range("real_ratio", real_ratio, 0.0, 1.0, "in (0, 1]", low_open=True)
    # bool("no") is True: a string or a number here is a mistake, not a switch.
    check_bool("fast_update", fast_update)
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} must be one of {sorted(PRECISIONS)}")
    check_matmul_backend(matmul_backend)
    check_device(owner, kwargs.get("device", "auto"))
    if kwargs.get("optimize_memory_usage"):
        raise ValueError("optimize_memory_usage=True is not supported: the model is fit on (obs, next_obs) pairs")
    return rollout_schedule, model_settings


def refuse_counterfactual_arguments(owner: str, kwargs: Mapping[str, Any]) -> None:
    """MBPO's constructor and ``load`` refuse CausalDyna's arguments (SB3 would pass them to SAC, or set them)."""
    for name in ("counterfactual_ratio", "counterfactual_space", *_AUTO_SPACE_KWARGS):
        if name in kwargs:
            raise ValueError(f"{name}={kwargs[name]!r}: {owner} has no counterfactual rollouts; use CausalDyna for that")


def _check_sac_settings(model: SAC) -> None:
    """SAC's settings that SB3 takes as given: values that would train nothing (``gradient_steps=0``, ``train_freq=0``),
    NaN losses (``batch_size=0``) or nonsense, or fail later inside SB3 (``gradient_steps="5"``), are refused.
    What SB3 documents is accepted: ``gradient_steps=-1`` (as many updates as env steps collected), ``gamma=1``.

    :param model: the algorithm, after SB3's ``__init__`` stored the settings (``train_freq`` not yet converted).
    """
    gradient_steps = model.gradient_steps
    if not (isinstance(gradient_steps, (int, np.integer)) and not isinstance(gradient_steps, bool)) or not (
        gradient_steps >= 1 or gradient_steps == -1
    ):
        raise ValueError(
            f"gradient_steps={gradient_steps!r} must be an integer >= 1, or -1 (as many updates as env steps collected); "
            "with 0 neither the world model nor the policy would ever be trained"
        )
    check_int("batch_size", model.batch_size, 1)
    check_int("learning_starts", model.learning_starts, 0)
    train_freq = model.train_freq
    frequency = train_freq[0] if isinstance(train_freq, tuple) and train_freq else train_freq
    if isinstance(frequency, bool) or not isinstance(frequency, (int, np.integer)) or frequency < 1:
        raise ValueError(
            f"train_freq={train_freq!r} must be an integer >= 1, or a tuple (n, 'step') or (n, 'episode') with an "
            "integer n >= 1: train every n env steps or episodes"
        )
    check_range("tau", model.tau, 0.0, 1.0, "in (0, 1] (the soft update coefficient; 1: copy the critic)", low_open=True)
    check_range("gamma", model.gamma, 0.0, 1.0, "in [0, 1] (the discount factor)")
