"""CausalDyna: Dyna-style SAC with counterfactual property interventions in model rollouts."""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper
from torch import nn

from sb3_causaldyna.buffers import MixedReplayView, ModelReplayBuffer, real_terminal_count, real_transitions
from sb3_causaldyna.counterfactual import CounterfactualSpace, build_counterfactual_space
from sb3_causaldyna.dynamics.model import DynamicsModel
from sb3_causaldyna.dynamics.trainer import FitResult
from sb3_causaldyna.precision import PRECISIONS, autocast, float32_layers, sac_output_layers
from sb3_causaldyna.sac_update import fast_path_supported, fused_sac_train, set_optimizer_impl
from sb3_causaldyna.squashed_gaussian import actor_sample
from sb3_causaldyna.termination import TerminationFn, mujoco_termination_fn
from sb3_causaldyna_envs.layout import parse_clock
from sb3_causaldyna_envs.properties import DistributionLike

_REWARD_METHOD = "compute_transition_reward"
_TERMINATION_METHOD = "compute_termination"
#: Env steps per epoch of a rollout-length schedule (MBPO's epoch).
ROLLOUT_SCHEDULE_EPOCH = 1000

SelfCausalDyna = TypeVar("SelfCausalDyna", bound="CausalDyna")


class CausalDyna(SAC):
    """CausalDyna (Zhu, Li and Elhoseiny): SAC trained on a mix of real transitions and short
    rollouts of a learned probabilistic ensemble, a share of which start from real states whose
    object properties ``m`` were replaced by counterfactual values ``m_CF`` drawn from ``M``.

    Every ``model_train_freq`` env steps the ensemble is refit on the real buffer (random 80/20
    holdout split, early stopping), the model buffer is emptied and ``n_rollouts`` rollouts of
    ``rollout_length`` steps are generated, ``counterfactual_ratio`` of them counterfactual. Each
    SAC update then draws ``real_ratio`` of its batch from the real buffer and the rest from the
    model buffer. With ``counterfactual_ratio=0`` this is MBPO (see :class:`~sb3_causaldyna.MBPO`).

    The properties, the entries constant within an episode and ``M`` are read from the env
    (``env.unwrapped.observation_layout`` and ``counterfactual_space``, as the tasks of
    ``sb3_causaldyna_envs`` declare them) unless given explicitly; the reward of model transitions
    comes from the env's ``compute_transition_reward(obs, action, next_obs)`` when it has one,
    otherwise from a reward head of the model. Clock entries (the layout's ``clocks``, or
    ``clock_indices``) are carried forward exactly and end a branch where the real episode is
    truncated; a termination function (``termination_fn``, the env's ``compute_termination``, or
    the built-in one of a Gymnasium MuJoCo task) marks terminal model transitions.

    :param policy: policy (``"MlpPolicy"``, a policy class), or an env id, in which case the policy
        is ``"MlpPolicy"``: ``CausalDyna("PickingMass-v0")`` works.
    :param env: the environment (env id, ``gym.Env`` or ``VecEnv``).
    :param learning_rate: SAC learning rate (actor, critic, entropy), the paper's 1e-4.
    :param buffer_size: size of the real replay buffer (the paper's 100k).
    :param learning_starts: random-action steps before learning (and the first model fit).
    :param gradient_steps: SAC updates per env step (the paper's 5).
    :param counterfactual_ratio: the paper's ``alpha``: share of rollouts whose properties are
        replaced by draws from ``M``, in [0, 1]. (Not named ``alpha``: in SAC that is the entropy
        coefficient, ``ent_coef`` in SB3.)
    :param rollout_length: ``K``, steps per model rollout (>= 1), or MBPO's linear schedule
        ``[start_epoch, end_epoch, start_length, end_length]`` in epochs of 1000 env steps: ``K`` is
        ``start_length`` up to ``start_epoch``, ``end_length`` from ``end_epoch`` on, linearly
        interpolated (rounded down) in between, and set at every refit.
    :param counterfactual_space: ``M``: ``"env"`` (what the env declares), ``None`` (no
        intervention) or a mapping property name -> distribution (``Uniform``, ``Choice``,
        ``Fixed``, a number, or the dict forms of :func:`~sb3_causaldyna_envs.as_distribution`).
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
        :mod:`sb3_causaldyna.termination`), else none (every model transition has ``done = 0``;
        a warning if the real data holds terminal transitions).
    :param model_train_freq: env steps between refits of the model (and regenerations of the
        model buffer).
    :param n_rollouts: ``N_f``, rollouts per refit; default: enough for each model transition to
        be drawn about once before the next refit
        (``gradient_steps * model_train_freq * batch_size * (1 - real_ratio) / rollout_length``).
    :param real_ratio: share of real transitions in each SAC batch, in (0, 1].
    :param ensemble_size: members of the bootstrap ensemble.
    :param n_elites: members used in rollouts, the ones with the lowest holdout error (default: the
        whole ensemble, as the paper draws one member of the ensemble per step).
    :param model_net_arch: hidden widths of each member (the paper's 3 x 200).
    :param model_activation_fn: activation of the model (Swish / SiLU, as the paper).
    :param model_learning_rate: Adam learning rate of the model.
    :param model_weight_decay: Adam weight decay of the model.
    :param model_batch_size: minibatch size per member.
    :param holdout_ratio: share of the real buffer held out for early stopping, in (0, 1); the
        model trains on the rest.
    :param model_holdout_eval_size: the holdout error is evaluated after every epoch on a random
        subset of this many holdout samples (drawn once per fit); ``None``: the whole holdout.
    :param model_max_epochs: cap on epochs per warm refit.
    :param model_epoch_size: samples per member in one epoch (minibatches drawn with replacement
        from its bootstrap resample); ``None``: one pass over the training split (MBPO's epoch).
    :param model_patience: epochs without a >1% holdout improvement of any member before a warm
        refit stops.
    :param model_first_fit_max_epochs: cap on epochs of the first fit (and of the first fit after
        ``load()``), which runs to convergence: until no member improves its holdout error by more
        than 1% for ``model_first_fit_patience`` epochs.
    :param model_first_fit_patience: patience of the first fit.
    :param model_max_seconds: optional wall-clock cap per fit, first fit included (makes runs
        non-reproducible).
    :param model_prefit_baseline: ``False`` (default): MBPO's official rule, the first epoch of a
        fit always counts as an improvement, so every member keeps at least one epoch of training on
        the new data and the model follows the policy's changing state distribution. ``True``: early
        stopping measures each member's improvement against its holdout error before the fit, so a
        member whose epochs never improve it by 1% keeps its previous weights (on ``PushingMass-v0``
        this froze the model at its first fit: ``results/benchmarks/model_refit_rules.md``).
    :param model_retain_refits: the model buffer keeps the rollouts of this many refits (FIFO);
        1 (default): it is emptied at every refit, as the CausalDyna paper does; MBPO keeps one epoch
        of 1000 env steps, ``1000 // model_train_freq`` refits.
    :param fast_update: run the SAC updates with :func:`~sb3_causaldyna.sac_update.fused_sac_train`
        (same result as SB3's ``SAC.train`` within float tolerance, checked by
        ``tests/test_fast_update.py``: critic weight gradients skipped in the actor backward, batches
        sampled at once, no per-step ``.item()``, fused Adam kernels); ``False``: SB3's ``SAC.train``.
        gSDE and batch norm always use SB3's path.
    :param precision: ``"float32"`` (default) or ``"bfloat16"``: run the hidden layers' matrix
        products of the SAC update, the model fit and the rollouts in bfloat16 (``torch.autocast``);
        output layers, parameters, optimiser states and buffers stay float32 (see
        :mod:`sb3_causaldyna.precision`). Reduced precision, off by default: see
        ``results/bf16_comparison/`` for its speed and its effect on learning.
    :param kwargs: everything else :class:`~stable_baselines3.SAC` accepts.
    """

    #: Rollouts run through their K steps this many at a time (activations stay in the CPU cache).
    rollout_chunk_size: int = 4096

    def __init__(
        self,
        policy: str | type = "MlpPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 100_000,
        learning_starts: int = 5000,
        gradient_steps: int = 5,
        counterfactual_ratio: float = 0.2,
        rollout_length: int | Sequence[int] = 10,
        counterfactual_space: str | Mapping[str, DistributionLike] | None = "env",
        property_indices: Mapping[str, int] | None = None,
        constant_indices: Sequence[int] | None = None,
        clock_indices: Mapping[int, tuple[float, float | None]] | None = None,
        termination_fn: TerminationFn | None = None,
        model_train_freq: int = 250,
        n_rollouts: int | None = None,
        real_ratio: float = 0.2,
        ensemble_size: int = 7,
        n_elites: int | None = None,
        model_net_arch: Sequence[int] = (200, 200, 200),
        model_activation_fn: type[nn.Module] = nn.SiLU,
        model_learning_rate: float = 3e-4,
        model_weight_decay: float = 1e-5,
        model_batch_size: int = 256,
        holdout_ratio: float = 0.2,
        model_holdout_eval_size: int | None = 5000,
        model_max_epochs: int = 6,
        model_epoch_size: int | None = 4000,
        model_patience: int = 2,
        model_first_fit_max_epochs: int = 300,
        model_first_fit_patience: int = 5,
        model_max_seconds: float | None = None,
        model_prefit_baseline: bool = False,
        model_retain_refits: int = 1,
        fast_update: bool = True,
        precision: str = "float32",
        _init_setup_model: bool = True,
        **kwargs: Any,
    ):
        # CausalDyna("PickingMass-v0") or CausalDyna(env): the first argument is the env.
        is_env_id = isinstance(policy, str) and policy not in self.policy_aliases
        if env is None and (is_env_id or not isinstance(policy, (str, type))):
            policy, env = "MlpPolicy", policy
        _check_range("counterfactual_ratio", counterfactual_ratio, 0.0, 1.0, "in [0, 1]")
        rollout_length = _check_rollout_length(rollout_length)
        _check_int("model_train_freq", model_train_freq, 1)
        _check_int("ensemble_size", ensemble_size, 1)
        _check_int("model_batch_size", model_batch_size, 1)
        _check_int("model_max_epochs", model_max_epochs, 1)
        if model_epoch_size is not None:
            _check_int("model_epoch_size", model_epoch_size, 1)
        _check_int("model_patience", model_patience, 1)
        _check_int("model_first_fit_max_epochs", model_first_fit_max_epochs, 1)
        _check_int("model_first_fit_patience", model_first_fit_patience, 1)
        _check_int("model_retain_refits", model_retain_refits, 1)
        if model_holdout_eval_size is not None:
            _check_int("model_holdout_eval_size", model_holdout_eval_size, 1)
        if not isinstance(model_prefit_baseline, bool):
            raise ValueError(f"model_prefit_baseline={model_prefit_baseline!r} must be True or False")
        if termination_fn is not None and not callable(termination_fn):
            raise ValueError(
                f"termination_fn={termination_fn!r} must be a callable (obs, action, next_obs) -> bool tensor, or None"
            )
        if clock_indices is not None and not isinstance(clock_indices, Mapping):
            raise ValueError(f"clock_indices={clock_indices!r}: expected a mapping observation index -> (step, end)")
        if n_rollouts is not None:
            _check_int("n_rollouts", n_rollouts, 1)
        if not (isinstance(real_ratio, (int, float)) and 0.0 < real_ratio <= 1.0):
            raise ValueError(f"real_ratio={real_ratio!r} must be in (0, 1]")
        if not (isinstance(holdout_ratio, (int, float)) and 0.0 < holdout_ratio < 1.0):
            raise ValueError(f"holdout_ratio={holdout_ratio!r} must be in (0, 1)")
        if n_elites is None:
            n_elites = ensemble_size
        _check_int("n_elites", n_elites, 1)
        if n_elites > ensemble_size:
            raise ValueError(f"n_elites={n_elites!r} must be <= ensemble_size={ensemble_size!r}")
        if not (isinstance(model_learning_rate, (int, float)) and model_learning_rate > 0):
            raise ValueError(f"model_learning_rate={model_learning_rate!r} must be > 0")
        if model_max_seconds is not None and not model_max_seconds > 0:
            raise ValueError(f"model_max_seconds={model_max_seconds!r} must be > 0 or None")
        if precision not in PRECISIONS:
            raise ValueError(f"precision={precision!r} must be one of {sorted(PRECISIONS)}")
        if kwargs.get("optimize_memory_usage"):
            raise ValueError("optimize_memory_usage=True is not supported: the model is fit on (obs, next_obs) pairs")

        self.counterfactual_ratio = float(counterfactual_ratio)
        self.rollout_length = rollout_length
        self.counterfactual_space_spec = counterfactual_space
        self.property_indices_spec = None if property_indices is None else dict(property_indices)
        self.constant_indices_spec = None if constant_indices is None else [int(i) for i in constant_indices]
        self.clock_indices_spec = None if clock_indices is None else dict(clock_indices)
        self.termination_fn = termination_fn
        self.model_train_freq = int(model_train_freq)
        self.n_rollouts_spec = n_rollouts
        self.real_ratio = float(real_ratio)
        self.ensemble_size = int(ensemble_size)
        self.n_elites = int(n_elites)
        self.model_net_arch = [int(w) for w in model_net_arch]
        self.model_activation_fn = model_activation_fn
        self.model_learning_rate = float(model_learning_rate)
        self.model_weight_decay = float(model_weight_decay)
        self.model_batch_size = int(model_batch_size)
        self.holdout_ratio = float(holdout_ratio)
        self.model_holdout_eval_size = None if model_holdout_eval_size is None else int(model_holdout_eval_size)
        self.model_max_epochs = int(model_max_epochs)
        self.model_epoch_size = None if model_epoch_size is None else int(model_epoch_size)
        self.model_patience = int(model_patience)
        self.model_first_fit_max_epochs = int(model_first_fit_max_epochs)
        self.model_first_fit_patience = int(model_first_fit_patience)
        self.model_max_seconds = model_max_seconds
        self.model_prefit_baseline = bool(model_prefit_baseline)
        self.model_retain_refits = int(model_retain_refits)
        self.fast_update = bool(fast_update)
        self.precision = precision
        # Resolved from the env in _setup_model (and restored from the zip on load).
        self._metadata_resolved = False
        self.counterfactual_space: CounterfactualSpace | None = None
        self.constant_mask: np.ndarray | None = None
        #: observation index -> (step, end) of the clock entries.
        self.clocks: dict[int, tuple[float, float | None]] = {}
        self.use_env_reward = False
        self.n_rollouts = 0
        self.current_rollout_length = rollout_length if isinstance(rollout_length, int) else rollout_length[2]
        self._warned_no_termination = False
        self._last_model_fit = -1
        self.n_model_fits = 0
        self.model_stats: dict[str, float] = {}
        self.timings = {"model_fit": 0.0, "rollout": 0.0, "policy_update": 0.0}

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
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------------------ set-up
    def _setup_model(self) -> None:
        super()._setup_model()
        if not (isinstance(self.observation_space, spaces.Box) and len(self.observation_space.shape) == 1):
            raise ValueError(f"observation_space={self.observation_space}: CausalDyna needs a flat Box observation space")
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"action_space={self.action_space}: CausalDyna needs a Box action space")
        if not self._metadata_resolved:
            self._resolve_env_metadata()
        # Saved through JSON by SB3, which turns the integer keys into strings.
        self.clocks = {int(i): (float(step), None if end is None else float(end)) for i, (step, end) in self.clocks.items()}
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
        ).to(self.device)
        # The fused Adam kernel: the same update rule as the default one, ~4x cheaper per step on
        # the CPU here for the ensemble's [members, in, out] tensors.
        self.model_optimizer = th.optim.Adam(
            self.dynamics_model.parameters(),
            lr=self.model_learning_rate,
            weight_decay=self.model_weight_decay,
            fused=True if self.device.type in ("cpu", "cuda") else None,
        )
        self.model_buffer = ModelReplayBuffer(self._model_buffer_capacity(), obs_dim, act_dim, self.device)
        # load() restores the generator saved with the model (SB3 sets the saved attributes before
        # calling _setup_model): a resumed run continues the model's random stream.
        if getattr(self, "_model_rng", None) is None:
            self._model_rng = np.random.default_rng(self.seed)
        # The first fit, and the first after load(), runs to convergence (model_first_fit_*).
        self._first_fit_pending = True
        # The model buffer is never saved: regenerate it at the next train() (also after load()).
        self._model_buffer_stale = True
        ends = [(i, step, end) for i, (step, end) in self.clocks.items() if end is not None]
        self._clock_end_idx = th.as_tensor([i for i, _, _ in ends], dtype=th.long, device=self.device)
        self._clock_end_value = th.as_tensor([end for _, _, end in ends], dtype=th.float32, device=self.device)
        self._clock_end_step = th.as_tensor([step for _, step, _ in ends], dtype=th.float32, device=self.device)
        self._reward_fn: Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor] | None = None
        self._termination: TerminationFn | None = None

    def _env_attr(self, name: str) -> Any:
        """An attribute of the (first) env, or ``None`` when it has none."""
        if self.env is None:
            return None
        try:
            return self.env.get_attr(name, indices=[0])[0]
        except AttributeError:
            return None

    def _resolve_env_metadata(self) -> None:
        obs_dim = self.observation_space.shape[0]
        layout = self._env_attr("observation_layout")
        env_indices = layout.property_indices if layout is not None else None
        env_space = self._env_attr("counterfactual_space")
        self.counterfactual_space = build_counterfactual_space(
            self.counterfactual_space_spec,
            self.property_indices_spec,
            env_indices,
            env_space,
            obs_dim,
            layout if layout is not None and layout.size == obs_dim else None,
        )
        if self.counterfactual_space is None and self.counterfactual_ratio > 0:
            warnings.warn(
                f"{type(self).__name__}: the env declares no properties / counterfactual space and none was given "
                "(counterfactual_space, property_indices): training as MBPO, without counterfactual rollouts",
                stacklevel=3,
            )
        mask = np.zeros(obs_dim, dtype=bool)
        if self.constant_indices_spec is not None:
            bad = [i for i in self.constant_indices_spec if not 0 <= i < obs_dim]
            if bad:
                raise ValueError(f"constant_indices={self.constant_indices_spec!r}: index {bad[0]} is outside [0, {obs_dim - 1}]")
            mask[self.constant_indices_spec] = True
        elif layout is not None and layout.size == obs_dim:
            mask |= layout.constant_mask
        indices = self.property_indices_spec or (env_indices or {})
        for idx in indices.values():
            mask[int(idx)] = True
        self.clocks = self._resolve_clocks(layout, mask)
        if (mask | np.isin(np.arange(obs_dim), list(self.clocks))).all():
            raise ValueError(
                "constant_indices: every observation entry is constant or a clock; nothing is left for the model to predict"
            )
        self.constant_mask = mask
        self.use_env_reward = self.env is not None and self._env_attr(_REWARD_METHOD) is not None
        k = self._rollout_length_at(0)
        self.n_rollouts = self._default_n_rollouts(k) if self.n_rollouts_spec is None else int(self.n_rollouts_spec)
        self._metadata_resolved = True

    def _resolve_clocks(self, layout: Any, constant_mask: np.ndarray) -> dict[int, tuple[float, float | None]]:
        """``clock_indices`` if given, else the env layout's clocks (checked against the observation)."""
        obs_dim = constant_mask.shape[0]
        if self.clock_indices_spec is None:
            return dict(layout.clock_indices) if layout is not None and layout.size == obs_dim else {}
        clocks = {}
        for idx, spec in self.clock_indices_spec.items():
            if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)) or not 0 <= int(idx) < obs_dim:
                raise ValueError(f"clock_indices: key {idx!r} must be an observation index in [0, {obs_dim - 1}]")
            if constant_mask[int(idx)]:
                raise ValueError(f"clock_indices: index {idx} is also a constant or property entry; a clock changes every step")
            clocks[int(idx)] = parse_clock(spec, f"clock_indices[{idx}]")
        return clocks

    def _rollout_length_at(self, timesteps: int) -> int:
        """``K`` after ``timesteps`` env steps (constant, or MBPO's linear schedule over epochs)."""
        if isinstance(self.rollout_length, int):
            return self.rollout_length
        start_epoch, end_epoch, start_len, end_len = self.rollout_length
        progress = (timesteps // ROLLOUT_SCHEDULE_EPOCH - start_epoch) / (end_epoch - start_epoch)
        return int(start_len + min(max(progress, 0.0), 1.0) * (end_len - start_len))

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
        self: SelfCausalDyna,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfCausalDyna:
        """SAC's ``learn``; the TensorBoard run is named after the class (``CausalDyna_1``,
        ``MBPO_1``) unless ``tb_log_name`` is given."""
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=type(self).__name__ if tb_log_name is None else tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        due = self._model_buffer_stale or self.num_timesteps - self._last_model_fit >= self.model_train_freq
        # A fit needs at least one minibatch of real data (e.g. right after load() without its
        # replay buffer); until then the batches are real data only.
        if due and self.replay_buffer.size() * self.replay_buffer.n_envs >= self.model_batch_size:
            self.refit_and_rollout()
        real_buffer = self.replay_buffer
        self.replay_buffer = MixedReplayView(real_buffer, self.model_buffer, self.real_ratio, self.gamma)  # type: ignore[assignment]
        start = time.perf_counter()
        try:
            with self._autocast(), self._float32_outputs():
                if self.fast_update and fast_path_supported(self)[0]:
                    set_optimizer_impl([self.actor.optimizer, self.critic.optimizer, self.ent_coef_optimizer], "fused")
                    fused_sac_train(self, gradient_steps, batch_size)
                else:
                    super().train(gradient_steps, batch_size)
        finally:
            self.replay_buffer = real_buffer
        self.timings["policy_update"] += time.perf_counter() - start
        for key, seconds in self.timings.items():
            self.logger.record(f"time/{key}_s", seconds)

    @property
    def compute_dtype(self) -> th.dtype | None:
        """The reduced-precision compute dtype of ``precision`` (``None`` for float32)."""
        return PRECISIONS[getattr(self, "precision", "float32")]

    def _autocast(self):
        """``torch.autocast`` to :attr:`compute_dtype`, or nothing for float32."""
        return autocast(self.device, self.compute_dtype)

    def _float32_outputs(self):
        """Keep the policy's output layers in float32 under :meth:`_autocast`."""
        return float32_layers(sac_output_layers(self.policy) if self.compute_dtype is not None else [])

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
            prefit_baseline=getattr(self, "model_prefit_baseline", True),
        )

    def fit_model(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor) -> FitResult:
        """Fit the ensemble on real transitions: to convergence the first time (and the first time
        after ``load()``), with the warm-refit caps after that."""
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
        self.timings["model_fit"] += time.perf_counter() - start
        self._last_model_fit = self.num_timesteps
        self.n_model_fits += 1
        start = time.perf_counter()
        self._update_rollout_length()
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
        self.logger.record("model/elites", " ".join(map(str, fit.elites)), exclude=("tensorboard", "csv", "json"))

    def _update_rollout_length(self) -> None:
        """Set ``K`` (and, by default, ``N_f``) for this refit; resize the model buffer to match."""
        self.current_rollout_length = self._rollout_length_at(self.num_timesteps)
        if self.n_rollouts_spec is None:
            self.n_rollouts = self._default_n_rollouts(self.current_rollout_length)
        self.model_buffer.resize(self._model_buffer_capacity())

    # ------------------------------------------------------------------------------ model transitions
    def _env_function(self, name: str, dtype: th.dtype) -> Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]:
        """The env's numpy ``name(obs, action, next_obs)`` as a torch function on the model's device.

        With a ``DummyVecEnv`` (also under ``VecNormalize`` and other wrappers) it is the first
        env's own bound method, taken once; other VecEnvs go through ``env_method``.
        """
        venv = self.env
        while isinstance(venv, VecEnvWrapper):
            venv = venv.venv
        if isinstance(venv, DummyVecEnv):
            method = venv.envs[0].get_wrapper_attr(name)
        else:
            env = self.env

            def method(*args: np.ndarray) -> np.ndarray:
                return env.env_method(name, *args, indices=[0])[0]

        np_dtype = th.empty(0, dtype=dtype).numpy().dtype

        def fn(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
            out = method(obs.cpu().numpy(), action.cpu().numpy(), next_obs.cpu().numpy())
            return th.as_tensor(np.asarray(out, dtype=np_dtype), device=obs.device)

        return fn

    def _resolve_transition_fns(self) -> None:
        """Resolve the reward and termination functions of model transitions (once per refit), as
        torch callables; warn once if the real data has terminal transitions and none is known."""
        self._reward_fn = self._env_function(_REWARD_METHOD, th.float32) if self.use_env_reward else None
        if self.termination_fn is not None:
            self._termination = self.termination_fn
        elif self.env is not None and self.env.has_attr(_TERMINATION_METHOD):
            # has_attr, not get_attr: a SubprocVecEnv would pickle the bound method (and its env).
            self._termination = self._env_function(_TERMINATION_METHOD, th.bool)
        else:
            spec = self._env_attr("spec")
            self._termination = mujoco_termination_fn(getattr(spec, "id", None), self._env_attr)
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

    def _env_actions(self, actions: th.Tensor) -> th.Tensor:
        """Actions from the buffer's [-1, 1] scale to the env's units (SB3's ``unscale_action``, in torch)."""
        low = th.as_tensor(self.action_space.low, device=actions.device)
        high = th.as_tensor(self.action_space.high, device=actions.device)
        return low + 0.5 * (actions + 1.0) * (high - low)

    def _terminated(self, obs: th.Tensor, env_actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """Terminal flags ``[n]`` (bool) of model transitions."""
        if self._termination is None:
            return th.zeros(obs.shape[0], dtype=th.bool, device=obs.device)
        done = th.as_tensor(self._termination(obs, env_actions, next_obs), device=obs.device)
        if done.shape != (obs.shape[0],):
            raise ValueError(
                f"termination_fn returned shape {tuple(done.shape)} for a batch of {obs.shape[0]}; expected ({obs.shape[0]},)"
            )
        return done.bool()

    def _clock_ended(self, next_obs: th.Tensor) -> th.Tensor:
        """True where a clock has reached its end value (within half a step, or past it)."""
        if self._clock_end_idx.numel() == 0:
            return th.zeros(next_obs.shape[0], dtype=th.bool, device=next_obs.device)
        past = (next_obs[:, self._clock_end_idx] - self._clock_end_value) * th.sign(self._clock_end_step)
        return (past >= -0.5 * self._clock_end_step.abs()).any(1)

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

    @th.no_grad()
    def generate_rollouts(self, start_pool: th.Tensor) -> dict[str, float]:
        """The paper's Alg. 1, batched: ``n_rollouts`` branches of ``K`` steps from start states
        drawn from ``start_pool``, the first ``round(counterfactual_ratio * n)`` of them with their
        properties replaced by draws from ``M``.

        A branch ends at its first non-finite or out-of-range prediction, which is not stored, and
        after a stored transition that terminates (``done = 1``) or reaches a clock's end value
        (truncation, ``done = 0``). Branches run in chunks of ``rollout_chunk_size`` through all K
        steps, so that a chunk's activations stay in the CPU cache; at every step a chunk's rows are
        shuffled, which gives each sample a random elite (see :meth:`ElitePredictor.step`).
        """
        self._resolve_transition_fns()
        n, k = self.n_rollouts, self.current_rollout_length
        start = start_pool[self._start_indices(start_pool.shape[0], n)]
        n_cf = int(round(self.counterfactual_ratio * n)) if self.counterfactual_space else 0
        if n_cf:
            start[:n_cf] = self.counterfactual_space.intervene(start[:n_cf], self._model_rng)
        stats = {"rollouts": float(n), "counterfactual_rollout_share": n_cf / n}
        probe = 1024
        for name, states in (("counterfactual", start[:n_cf][:probe]), ("factual", start[n_cf:][:probe])):
            stats[f"disagreement_{name}"] = self.dynamics_model.disagreement(states, self._rollout_actions(states))
        if self.model_retain_refits == 1:
            # The CausalDyna paper's model buffer: emptied at every refit.
            self.model_buffer.reset()
        predictor = self.dynamics_model.predictor(self.compute_dtype)
        # Counted as tensors: no device synchronisation per step.
        zero = th.zeros((), dtype=th.long, device=self.device)
        stored, stored_cf, terminated, truncated, ended_early = zero, zero, zero, zero, zero
        for lo in range(0, n, self.rollout_chunk_size):
            state = start[lo : lo + self.rollout_chunk_size]
            branch = th.arange(lo, lo + state.shape[0], device=self.device)
            for step in range(k):
                order = th.randperm(state.shape[0], device=self.device)
                state, branch = state[order], branch[order]
                actions = self._rollout_actions(state)
                next_state, reward, valid = predictor.step(state, actions)
                env_actions = self._env_actions(actions)
                if reward is None:
                    reward = self._reward_fn(state, env_actions, next_state)
                keep = valid & th.isfinite(reward)
                if not bool(keep.all()):
                    state, actions, env_actions, next_state, reward, branch = (
                        t[keep] for t in (state, actions, env_actions, next_state, reward, branch)
                    )
                done = self._terminated(state, env_actions, next_state)
                self.model_buffer.add_batch(state, actions, next_state, reward, done.float(), branch < n_cf, branch)
                stored = stored + state.shape[0]
                stored_cf = stored_cf + (branch < n_cf).sum()
                ended = done | self._clock_ended(next_state)
                terminated = terminated + done.sum()
                truncated = truncated + (ended & ~done).sum()
                ended_early = ended_early + ended.sum() * (k - 1 - step)
                alive = ~ended
                next_state, branch = next_state[alive], branch[alive]
                if next_state.shape[0] == 0:
                    break
                state = next_state
        n_stored, planned = int(stored), float(n * k)
        stats["transitions"] = float(n_stored)
        # Planned transitions lost to invalid predictions (not those of branches that ended).
        stats["invalid_share"] = 1.0 - (n_stored + int(ended_early)) / planned
        stats["counterfactual_share"] = int(stored_cf) / n_stored if n_stored else 0.0
        stats["terminated_share"] = int(terminated) / n_stored if n_stored else 0.0
        stats["truncated_share"] = int(truncated) / n_stored if n_stored else 0.0
        return stats

    # ------------------------------------------------------------------------------ save / load
    def _excluded_save_params(self) -> list[str]:
        # _reward_fn / _termination may hold the env's bound methods: resolved again at every refit.
        return [
            *super()._excluded_save_params(),
            "model_buffer",
            "dynamics_model",
            "model_optimizer",
            "_reward_fn",
            "_termination",
            "_clock_end_idx",
            "_clock_end_value",
            "_clock_end_step",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "dynamics_model", "model_optimizer"], variables


def _check_rollout_length(value: Any) -> int | tuple[int, int, int, int]:
    """``rollout_length``: an integer >= 1, or MBPO's ``[start_epoch, end_epoch, start_length, end_length]``."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        _check_int("rollout_length", value, 1)
        return int(value)
    message = (
        f"rollout_length={value!r} must be an integer >= 1 or a schedule [start_epoch, end_epoch, start_length, "
        "end_length] of integers with 0 <= start_epoch < end_epoch and lengths >= 1"
    )
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 4:
        raise ValueError(message)
    if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in value):
        raise ValueError(message)
    start_epoch, end_epoch, start_len, end_len = (int(v) for v in value)
    if not (0 <= start_epoch < end_epoch and start_len >= 1 and end_len >= 1):
        raise ValueError(message)
    return start_epoch, end_epoch, start_len, end_len


def _check_range(name: str, value: Any, low: float, high: float, allowed: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise ValueError(f"{name}={value!r} must be {allowed}")


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}={value!r} must be an integer >= {minimum}")
