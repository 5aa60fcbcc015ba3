"""CausalDyna: Dyna-style SAC with counterfactual property interventions in model rollouts."""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from torch import nn

from sb3_causaldyna.buffers import MixedReplayView, ModelReplayBuffer, real_transitions
from sb3_causaldyna.counterfactual import CounterfactualSpace, build_counterfactual_space
from sb3_causaldyna.dynamics.model import DynamicsModel
from sb3_causaldyna.precision import PRECISIONS, autocast, float32_layers, sac_output_layers
from sb3_causaldyna.sac_update import fast_path_supported, fused_sac_train, set_optimizer_impl
from sb3_causaldyna.squashed_gaussian import actor_sample
from sb3_causaldyna_envs.properties import DistributionLike

_REWARD_METHOD = "compute_transition_reward"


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
    otherwise from a reward head of the model.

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
    :param rollout_length: ``K``, steps per model rollout (>= 1).
    :param counterfactual_space: ``M``: ``"env"`` (what the env declares), ``None`` (no
        intervention) or a mapping property name -> distribution (``Uniform``, ``Choice``,
        ``Fixed``, a number, or the dict forms of :func:`~sb3_causaldyna_envs.as_distribution`).
    :param property_indices: property name -> observation index, for envs that declare no layout.
    :param constant_indices: observation indices constant within an episode (copied through by the
        model); default: the env layout's constant entries, else the property indices.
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
    :param holdout_ratio: share of the real buffer held out for early stopping, in (0, 1).
    :param model_max_epochs: cap on epochs per refit.
    :param model_epoch_size: samples per member in one epoch (minibatches drawn with replacement
        from its bootstrap resample).
    :param model_patience: epochs without a >1% holdout improvement of any member before stopping.
    :param model_max_seconds: optional wall-clock cap per refit (makes runs non-reproducible).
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
        rollout_length: int = 10,
        counterfactual_space: str | Mapping[str, DistributionLike] | None = "env",
        property_indices: Mapping[str, int] | None = None,
        constant_indices: Sequence[int] | None = None,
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
        model_max_epochs: int = 6,
        model_epoch_size: int = 4000,
        model_patience: int = 2,
        model_max_seconds: float | None = None,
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
        _check_int("rollout_length", rollout_length, 1)
        _check_int("model_train_freq", model_train_freq, 1)
        _check_int("ensemble_size", ensemble_size, 1)
        _check_int("model_batch_size", model_batch_size, 1)
        _check_int("model_max_epochs", model_max_epochs, 1)
        _check_int("model_epoch_size", model_epoch_size, 1)
        _check_int("model_patience", model_patience, 1)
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
        self.rollout_length = int(rollout_length)
        self.counterfactual_space_spec = counterfactual_space
        self.property_indices_spec = None if property_indices is None else dict(property_indices)
        self.constant_indices_spec = None if constant_indices is None else [int(i) for i in constant_indices]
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
        self.model_max_epochs = int(model_max_epochs)
        self.model_epoch_size = int(model_epoch_size)
        self.model_patience = int(model_patience)
        self.model_max_seconds = model_max_seconds
        self.fast_update = bool(fast_update)
        self.precision = precision
        # Resolved from the env in _setup_model (and restored from the zip on load).
        self._metadata_resolved = False
        self.counterfactual_space: CounterfactualSpace | None = None
        self.constant_mask: np.ndarray | None = None
        self.use_env_reward = False
        self.n_rollouts = 0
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
        ).to(self.device)
        # The fused Adam kernel: the same update rule as the default one, ~4x cheaper per step on
        # the CPU here for the ensemble's [members, in, out] tensors.
        self.model_optimizer = th.optim.Adam(
            self.dynamics_model.parameters(),
            lr=self.model_learning_rate,
            weight_decay=self.model_weight_decay,
            fused=True if self.device.type in ("cpu", "cuda") else None,
        )
        self.model_buffer = ModelReplayBuffer(self.n_rollouts * self.rollout_length, obs_dim, act_dim, self.device)
        self._model_rng = np.random.default_rng(self.seed)
        # The model buffer is never saved: regenerate it at the next train() (also after load()).
        self._model_buffer_stale = True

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
        if mask.all():
            raise ValueError("constant_indices: every observation entry is constant; nothing is left for the model to predict")
        self.constant_mask = mask
        self.use_env_reward = self.env is not None and self._env_attr(_REWARD_METHOD) is not None
        self.n_rollouts = self._default_n_rollouts() if self.n_rollouts_spec is None else int(self.n_rollouts_spec)
        self._metadata_resolved = True

    def _default_n_rollouts(self) -> int:
        n_envs = self.n_envs or 1
        per_call = self.train_freq.frequency * (n_envs if self.train_freq.unit.value == "step" else 1)
        updates = (self.gradient_steps if self.gradient_steps > 0 else per_call) * self.model_train_freq / max(per_call, 1)
        needed = updates * self.batch_size * (1.0 - self.real_ratio) / self.rollout_length
        return max(1, math.ceil(needed))

    # ------------------------------------------------------------------------------ training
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

    def refit_and_rollout(self) -> None:
        """Refit the ensemble on the real buffer, then replace the model buffer with fresh rollouts."""
        start = time.perf_counter()
        dev = self.device
        obs, actions, next_obs, rewards = (
            th.as_tensor(a, device=dev, dtype=th.float32) for a in real_transitions(self.replay_buffer)
        )
        fit = self.dynamics_model.fit(
            obs,
            actions,
            next_obs,
            rewards,
            self.model_optimizer,
            self._model_rng,
            holdout_ratio=self.holdout_ratio,
            batch_size=self.model_batch_size,
            epoch_size=self.model_epoch_size,
            max_epochs=self.model_max_epochs,
            patience=self.model_patience,
            max_seconds=self.model_max_seconds,
            compute_dtype=self.compute_dtype,
        )
        self.timings["model_fit"] += time.perf_counter() - start
        self._last_model_fit = self.num_timesteps
        self.n_model_fits += 1
        start = time.perf_counter()
        rollout_stats = self.generate_rollouts(obs)
        self.timings["rollout"] += time.perf_counter() - start
        self._model_buffer_stale = False
        self.model_stats = {
            "train_loss": fit.train_loss,
            "holdout_mse": fit.holdout_mse,
            "epochs": fit.epochs,
            "updates": fit.updates,
            "fit_seconds": fit.seconds,
            "n_fits": self.n_model_fits,
            **rollout_stats,
        }
        for key, value in self.model_stats.items():
            self.logger.record(f"model/{key}", value)
        self.logger.record("model/elites", " ".join(map(str, fit.elites)), exclude=("tensorboard", "csv", "json"))

    @th.no_grad()
    def _rollout_actions(self, obs: th.Tensor) -> th.Tensor:
        """Actions of the current (stochastic) policy, in the buffer's [-1, 1] scale."""
        if self._vec_normalize_env is not None:
            obs = th.as_tensor(self._vec_normalize_env.normalize_obs(obs.cpu().numpy()), device=self.device, dtype=th.float32)
        with self._autocast(), self._float32_outputs():
            return actor_sample(self.actor, obs, with_log_prob=False)[0].float()

    def _env_rewards(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        env_actions = self.policy.unscale_action(actions.cpu().numpy())
        rewards = self.env.env_method(_REWARD_METHOD, obs.cpu().numpy(), env_actions, next_obs.cpu().numpy(), indices=[0])[0]
        return th.as_tensor(np.asarray(rewards, dtype=np.float32), device=self.device)

    @th.no_grad()
    def generate_rollouts(self, start_pool: th.Tensor) -> dict[str, float]:
        """The paper's Alg. 1, batched: ``n_rollouts`` branches of ``rollout_length`` steps from
        start states drawn from ``start_pool``, the first ``round(counterfactual_ratio * n)`` of
        them with their properties replaced by draws from ``M``.

        A branch ends at its first non-finite or out-of-range prediction, which is not stored.
        Branches run in chunks of ``rollout_chunk_size`` through all K steps, so that a chunk's
        activations stay in the CPU cache; at every step a chunk's rows are shuffled, which gives
        each sample a random elite (see :meth:`ElitePredictor.step`).
        """
        n = self.n_rollouts
        start = start_pool[th.as_tensor(self._model_rng.integers(0, start_pool.shape[0], n), device=self.device)]
        n_cf = int(round(self.counterfactual_ratio * n)) if self.counterfactual_space else 0
        if n_cf:
            start[:n_cf] = self.counterfactual_space.intervene(start[:n_cf], self._model_rng)
        self.model_buffer.reset()
        stats = {"rollouts": float(n), "counterfactual_rollout_share": n_cf / n}
        probe = 1024
        for name, states in (("counterfactual", start[:n_cf][:probe]), ("factual", start[n_cf:][:probe])):
            stats[f"disagreement_{name}"] = self.dynamics_model.disagreement(states, self._rollout_actions(states))
        predictor = self.dynamics_model.predictor(self.compute_dtype)
        for lo in range(0, n, self.rollout_chunk_size):
            state = start[lo : lo + self.rollout_chunk_size]
            branch = th.arange(lo, lo + state.shape[0], device=self.device)
            for _ in range(self.rollout_length):
                order = th.randperm(state.shape[0], device=self.device)
                state, branch = state[order], branch[order]
                actions = self._rollout_actions(state)
                next_state, reward, valid = predictor.step(state, actions)
                if reward is None:
                    reward = self._env_rewards(state, actions, next_state)
                keep = valid & th.isfinite(reward)
                if not bool(keep.all()):
                    state, actions, next_state, reward, branch = (t[keep] for t in (state, actions, next_state, reward, branch))
                self.model_buffer.add_batch(state, actions, next_state, reward, th.zeros_like(reward), branch < n_cf, branch)
                if state.shape[0] == 0:
                    break
                state = next_state
        stored = self.model_buffer.size()
        stats["transitions"] = float(stored)
        stats["invalid_share"] = 1.0 - stored / float(n * self.rollout_length)
        stats["counterfactual_share"] = float(self.model_buffer.counterfactual[:stored].float().mean()) if stored else 0.0
        return stats

    # ------------------------------------------------------------------------------ save / load
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "model_buffer", "dynamics_model", "model_optimizer"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "dynamics_model", "model_optimizer"], variables


def _check_range(name: str, value: Any, low: float, high: float, allowed: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise ValueError(f"{name}={value!r} must be {allowed}")


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}={value!r} must be an integer >= {minimum}")
