"""The world model as the paper's structural causal model (its Fig. 2).

The state is ``s = [s_-m ; m]``. The ensemble predicts the change of the time-varying entries
``s_-m`` (and, when the env offers no reward function, the reward) from ``(s, a)``; the entries that
are constant within an episode (the properties ``m``, the goal, the object size) are inputs only and
are copied through unchanged. A counterfactual ``m_CF`` therefore stays exactly fixed over all K
steps of a rollout. Clocks (e.g. the time left) change by a known constant per step: they are
inputs too, and carried forward exactly (``next = obs + step``), never predicted.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_causaldyna.common.dynamics.ensemble import ProbabilisticEnsemble, soft_bound_logvar
from sb3_causaldyna.common.dynamics.features import InputFeatures
from sb3_causaldyna.common.dynamics.trainer import FitResult, fit_ensemble


class DynamicsModel(nn.Module):
    """Predicts ``(next_obs, reward)`` from ``(obs, action)`` with a probabilistic ensemble.

    :param obs_dim: observation width.
    :param action_dim: action width.
    :param constant_mask: boolean mask of the observation entries that are constant within an
        episode (copied through, never predicted).
    :param learn_reward: predict the reward too (when the env has no reward function).
    :param n_members: ensemble size.
    :param n_elites: members used for rollouts.
    :param net_arch: hidden widths.
    :param activation_fn: activation class.
    :param out_of_range_margin: a predicted entry further than this many data ranges outside the
        range seen in the training data marks the prediction as invalid.
    :param clock_steps: observation index -> change per step of the clock entries (carried forward
        exactly, never predicted); they must not be constant entries.
    :param input_features: observation index -> ``(kind, scale, offset)``: the ensemble sees the
        entry as ``kind`` of its physical value ``(observed - offset) / scale`` (see
        :class:`~sb3_causaldyna.common.dynamics.features.InputFeatures`), e.g. ``1 / m`` for a mass;
        the observation itself is unchanged. Only constant entries (properties) may have one.
    :param derived_indices: observation entries computed exactly from the other entries of the
        predicted next state (e.g. fingertips from joints): not predicted; a rollout's predictor
        recomputes them with its ``derive`` function.
    :param linear_features: observation index -> ``(kind, scale, offset)`` of the entries (properties)
        the prediction is *affine* in: they are not inputs of the network; the mean is
        ``f(s', a) + sum_p phi_p g_p(s', a)`` with ``phi_p`` the entry's feature (``kind`` of its
        physical value, e.g. ``1 / m``) and ``s'`` the other entries. A force acting as ``F / m`` is then
        exactly representable, and the response to an unseen mass extrapolates linearly in ``1 / m``.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        constant_mask: np.ndarray,
        learn_reward: bool,
        n_members: int = 7,
        n_elites: int = 5,
        net_arch: Sequence[int] = (200, 200, 200),
        activation_fn: type[nn.Module] = nn.SiLU,
        out_of_range_margin: float = 1.0,
        clock_steps: Mapping[int, float] | None = None,
        input_features: Mapping[int, tuple[str, float, float]] | None = None,
        linear_features: Mapping[int, tuple[str, float, float]] | None = None,
        derived_indices: Sequence[int] = (),
    ):
        super().__init__()
        constant_mask = np.asarray(constant_mask, dtype=bool)
        self.obs_dim, self.action_dim, self.learn_reward = int(obs_dim), int(action_dim), bool(learn_reward)
        self.n_elites = int(n_elites)
        self.out_of_range_margin = float(out_of_range_margin)
        clocks = dict(sorted((int(i), float(v)) for i, v in (clock_steps or {}).items()))
        if any(constant_mask[i] for i in clocks):
            raise ValueError(f"clock_steps={clocks!r}: a clock cannot also be a constant entry")
        self.input_features = InputFeatures(input_features)
        if any(not constant_mask[i] for i in self.input_features.spec):
            raise ValueError(
                f"input_features={dict(input_features or {})!r}: only constant entries (properties) can have an input feature"
            )
        linear = dict(sorted((int(i), spec) for i, spec in (linear_features or {}).items()))
        if any(not constant_mask[i] or i in self.input_features.spec for i in linear):
            raise ValueError(
                f"linear_features={linear!r}: only constant entries (properties) without an input feature can enter linearly"
            )
        # phi of the linear entries (identities included: an observed value is affine in the physical one).
        self.linear_features = InputFeatures(linear)
        keep = np.setdiff1d(np.arange(self.obs_dim), list(linear))
        self.register_buffer("net_obs_idx", th.as_tensor(keep, dtype=th.long), persistent=False)
        self.register_buffer("linear_idx", th.as_tensor(list(linear), dtype=th.long), persistent=False)
        derived = sorted(int(i) for i in derived_indices)
        if any(constant_mask[i] or i in clocks for i in derived):
            raise ValueError(f"derived_indices={derived!r}: a derived entry cannot be a constant entry or a clock")
        self.register_buffer("derived_idx", th.as_tensor(derived, dtype=th.long), persistent=False)
        predicted = ~constant_mask
        predicted[list(clocks)] = False
        predicted[derived] = False
        # Index buffers follow from the constructor's arguments: not persistent, so the state dict
        # holds float tensors only (SB3's set_parameters contract).
        self.register_buffer("dynamic_idx", th.as_tensor(np.flatnonzero(predicted), dtype=th.long), persistent=False)
        self.register_buffer("clock_idx", th.as_tensor(list(clocks), dtype=th.long), persistent=False)
        self.register_buffer("clock_step", th.as_tensor(list(clocks.values()), dtype=th.float32), persistent=False)
        self.n_dynamic = int(self.dynamic_idx.numel())
        self.ensemble = ProbabilisticEnsemble(
            self.obs_dim + self.action_dim,
            self.n_dynamic + int(self.learn_reward),
            n_members,
            net_arch,
            activation_fn,
            n_elites,
            n_linear=len(linear),
        )
        self.register_buffer("obs_low", th.full((self.n_dynamic,), -float("inf")))
        self.register_buffer("obs_high", th.full((self.n_dynamic,), float("inf")))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # Checkpoints written before the index buffers became non-persistent carry dynamic_idx.
        state_dict.pop(prefix + "dynamic_idx", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def step_clocks(self, obs: th.Tensor) -> th.Tensor:
        """The clock entries one step after ``obs``: ``obs[:, clock_idx] + clock_step``."""
        return obs[:, self.clock_idx] + self.clock_step

    # ----------------------------------------------------------------------------------------
    def targets(self, obs: th.Tensor, next_obs: th.Tensor, reward: th.Tensor) -> th.Tensor:
        """Training targets: the change of the dynamic entries (and the reward)."""
        delta = next_obs[:, self.dynamic_idx] - obs[:, self.dynamic_idx]
        return th.cat([delta, reward.reshape(-1, 1)], 1) if self.learn_reward else delta

    def fit(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        next_obs: th.Tensor,
        rewards: th.Tensor,
        optimizer: th.optim.Optimizer,
        rng: np.random.Generator,
        **kwargs,
    ) -> FitResult:
        """Fit the ensemble on real transitions (see :func:`~sb3_causaldyna.common.dynamics.trainer.fit_ensemble`).

        :raises ValueError: when a transition holds a non-finite value (before anything changes: one
            such row would turn the normalisers, the ensemble and its Adam moments into NaN for good).
        """
        _check_finite_rows(obs=obs, actions=actions, next_obs=next_obs, rewards=rewards)
        dyn = next_obs[:, self.dynamic_idx]
        span = (dyn.max(0).values - dyn.min(0).values).clamp_min(1e-6)
        self.obs_low.copy_(dyn.min(0).values - self.out_of_range_margin * span)
        self.obs_high.copy_(dyn.max(0).values + self.out_of_range_margin * span)
        inputs = self.model_inputs(obs, actions)
        return fit_ensemble(self.ensemble, optimizer, inputs, self.targets(obs, next_obs, rewards), rng, self.n_elites, **kwargs)

    def model_inputs(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The ensemble's raw (not yet normalised) input ``[obs with its input features ; actions]``, or
        for a property-linear model ``[the other entries ; actions ; the linear entries' features]``."""
        if not self.linear_idx.numel():
            return th.cat([self.input_features(obs), actions], 1)
        phi = self.linear_features(obs)[:, self.linear_idx]
        return th.cat([self.input_features(obs)[:, self.net_obs_idx], actions, phi], 1)

    def predictor(
        self, compute_dtype: th.dtype | None = None, derive: Callable[[th.Tensor], th.Tensor] | None = None
    ) -> ElitePredictor:
        """The current elites prepared for many sampling steps (see :class:`ElitePredictor`)."""
        return ElitePredictor(self, compute_dtype, derive)

    @th.no_grad()
    def elite_means(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Every elite's mean prediction, ``[n_elites, batch, n_dynamic (+1 reward)]``, in normalised
        target units (``target_mean`` / ``target_std`` give the raw change and reward)."""
        elites = self.ensemble.elites
        x = self.ensemble.normalize_inputs(self.model_inputs(obs, actions)).expand(elites.numel(), -1, -1)
        mean, _ = self.ensemble(x, elites)
        return mean

    @th.no_grad()
    def disagreement(self, obs: th.Tensor, actions: th.Tensor) -> float:
        """Mean (over samples and predicted entries) std of the elites' mean predictions, in
        normalised target units: the ensemble's epistemic uncertainty on these inputs."""
        if obs.shape[0] == 0:
            return float("nan")
        return float(self.elite_means(obs, actions).std(0).mean()) if self.ensemble.elites.numel() > 1 else 0.0


class ElitePredictor:
    """The elites of a :class:`DynamicsModel`, prepared once for the many steps of a rollout.

    The elites' weights are gathered once (not at every step), the input normalisation is folded
    into the first layer (``((x - mu) / sd) @ W + b = x @ (W / sd) + (b - (mu / sd) @ W)``) and the
    target de-normalisation into the mean head, so a step is the matrix products, the activations
    and the Gaussian draw. Predictions equal :meth:`ProbabilisticEnsemble.forward` followed by the
    de-normalisation up to float rounding. It is a snapshot: build a new one after each fit.

    :param model: the fitted dynamics model.
    :param compute_dtype: run the hidden layers in this dtype (e.g. ``torch.bfloat16``; reduced
        precision); the output layer, the draw and the state stay float32. ``None``: float32.
    :param derive: ``derive(next_obs) -> next_obs`` with the model's derived entries recomputed (the
        env's ``compute_derived_entries``); needed when the model has derived entries.
    """

    def __init__(
        self, model: DynamicsModel, compute_dtype: th.dtype | None = None, derive: Callable[[th.Tensor], th.Tensor] | None = None
    ):
        if model.derived_idx.numel() and derive is None:
            raise ValueError(
                f"derive=None: the model does not predict its derived entries {model.derived_idx.tolist()}, so a "
                "function recomputing them from the predicted state is needed"
            )
        self.derive = derive if model.derived_idx.numel() else None
        ens = model.ensemble
        elites = ens.elites
        self.n_members = int(elites.numel())
        self.dynamic_idx, self.n_dynamic, self.learn_reward = model.dynamic_idx, model.n_dynamic, model.learn_reward
        self.model = model
        self.obs_low, self.obs_high = model.obs_low, model.obs_high
        self.activation = ens.activation
        out = ens.output_dim
        d = self.net_input_dim = ens.net_input_dim
        with th.no_grad():
            inv_std = 1.0 / ens.input_std[:d]
            w0, b0 = ens.hidden[0].weight[elites], ens.hidden[0].bias[elites]
            self.layers = [(w0 * inv_std[:, None], b0 - ((ens.input_mean[:d] * inv_std) @ w0).unsqueeze(1))]
            self.layers += [(layer.weight[elites], layer.bias[elites]) for layer in ens.hidden[1:]]
            if compute_dtype is not None:
                self.layers = [(w.to(compute_dtype), b.to(compute_dtype)) for w, b in self.layers]
            wh, bh = ens.head.weight[elites], ens.head.bias[elites]
            t_std, t_mean = ens.target_std, ens.target_mean
            self.head_weight = th.cat([wh[..., :out] * t_std, wh[..., out : 2 * out]], -1)
            self.head_bias = th.cat([bh[..., :out] * t_std + t_mean, bh[..., out : 2 * out]], -1)
            # A property-linear ensemble: its coefficients g_p in raw target units, and the
            # normalisation of the linear columns (applied at every step: they skip the first layer).
            self.n_linear = ens.n_linear
            if self.n_linear:
                scale = t_std.repeat(self.n_linear)
                self.linear_weight, self.linear_bias = wh[..., 2 * out :] * scale, bh[..., 2 * out :] * scale
                self.linear_mean, self.linear_std = ens.input_mean[d:], ens.input_std[d:]
            self.max_logvar, self.min_logvar = ens.max_logvar[elites], ens.min_logvar[elites]
            self.log_target_std = th.log(t_std)
        self.out_dim = out
        self.compute_dtype = compute_dtype

    def step(
        self, obs: th.Tensor, actions: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor | None, th.Tensor]:
        """One sampled step; row ``i`` of ``n`` uses elite ``i // ceil(n / n_elites)``, so callers
        that want a random elite per sample pass the rows in random order.

        :param deterministic: return the elites' mean predictions instead of a Gaussian draw.

        :return: ``(next_obs, reward or None, valid)``: ``reward`` is ``None`` when the model predicts
            none; ``valid`` is False where the prediction is non-finite or further than
            ``out_of_range_margin`` data ranges outside the training data.
        """
        return self._predict(obs, actions, deterministic)[:3]

    def step_with_mean(
        self, obs: th.Tensor, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor | None, th.Tensor, th.Tensor, th.Tensor | None]:
        """:meth:`step` (the same Gaussian draw), and also the mean prediction the draw is taken
        around: ``(next_obs, reward, valid, mean_next_obs, mean_reward)`` (rewards ``None`` when the
        model predicts none). Rollouts that judge a transition on the mean (``model_reward_from="mean"``)
        store the sampled state and score it on the mean."""
        return self._predict(obs, actions, False, with_mean=True)

    def _predict(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        deterministic: bool,
        with_mean: bool = False,
        noise: th.Tensor | None = None,
    ) -> tuple:
        """:meth:`step` (``with_mean``: :meth:`step_with_mean`); ``noise``: the Gaussian draw's standard normals
        ``[n_elites, ceil(n / n_elites), out_dim]`` given instead of drawn (``randn_like``, the same stream), so
        that the step can be traced without a random op (``benchmarks/profile_model_fit.py`` compiles it)."""
        n, m = obs.shape[0], self.n_members
        per = -(-n // m)
        x = self.model.model_inputs(obs, actions)
        if per * m != n:
            x = th.cat([x, x.new_zeros(per * m - n, x.shape[1])])
        x = x.view(m, per, -1)
        h = x[..., : self.net_input_dim] if self.n_linear else x
        if self.compute_dtype is not None:
            h = h.to(self.compute_dtype)
        for weight, bias in self.layers:
            h = _activation_inplace(self.activation, th.baddbmm(bias, h, weight))
        h = h.float()
        out = th.baddbmm(self.head_bias, h, self.head_weight)
        mean, raw_logvar = out[..., : self.out_dim], out[..., self.out_dim :]
        if self.n_linear:
            phi = (x[..., self.net_input_dim :] - self.linear_mean) / self.linear_std
            g = th.baddbmm(self.linear_bias, h, self.linear_weight).unflatten(-1, (self.n_linear, self.out_dim))
            mean = mean + (phi.unsqueeze(-1) * g).sum(-2)
        logvar = soft_bound_logvar(raw_logvar, self.min_logvar, self.max_logvar)
        centre = mean
        if noise is not None:
            mean = mean + noise * th.exp(0.5 * logvar + self.log_target_std)
        elif not deterministic:
            mean = mean + th.randn_like(mean).mul_(th.exp(0.5 * logvar + self.log_target_std))
        draw = mean.reshape(per * m, -1)[:n]
        next_obs, reward = self._next_state(obs, draw)
        dyn = next_obs[:, self.dynamic_idx]
        valid = th.isfinite(draw).all(1) & ((dyn >= self.obs_low) & (dyn <= self.obs_high)).all(1)
        if not with_mean:
            return next_obs, reward, valid
        return (next_obs, reward, valid, *self._next_state(obs, centre.reshape(per * m, -1)[:n]))

    def _next_state(self, obs: th.Tensor, out: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """The next state (and reward, or ``None``) that de-normalised outputs ``out`` ``[n, out_dim]`` give."""
        next_obs = obs.clone()
        next_obs[:, self.dynamic_idx] = obs[:, self.dynamic_idx] + out[:, : self.n_dynamic]
        if self.model.clock_idx.numel():
            next_obs[:, self.model.clock_idx] = self.model.step_clocks(obs)
        if self.derive is not None:
            next_obs[:, self.model.derived_idx] = self.derive(next_obs)[:, self.model.derived_idx]
        return next_obs, (out[:, self.n_dynamic] if self.learn_reward else None)


def _check_finite_rows(**data: th.Tensor) -> None:
    """Refuse transitions (``name -> [N, ...]`` tensors, one row per transition) with a non-finite value."""
    bad = th.zeros(next(iter(data.values())).shape[0], dtype=th.bool, device=next(iter(data.values())).device)
    for value in data.values():
        bad |= ~th.isfinite(value.reshape(value.shape[0], -1)).all(1)
    if not bool(bad.any()):
        return
    rows = th.nonzero(bad).flatten().tolist()
    first = rows[0]
    entries = [f"{name}={value[first].tolist()}" for name, value in data.items() if not bool(th.isfinite(value[first]).all())]
    raise ValueError(
        f"the model fit's data holds non-finite values in {len(rows)} of {bad.numel()} transitions (rows {rows[:10]}"
        f"{' ...' if len(rows) > 10 else ''}; row {first}: {', '.join(entries)}); the model is not fit on them "
        "(nothing was changed). Transitions from an env are checked where they enter the replay buffer: these "
        "entered another way (a replay buffer loaded or written directly)."
    )


def _activation_inplace(activation: nn.Module, h: th.Tensor) -> th.Tensor:
    """``activation(h)``, in place for SiLU and ReLU (the predictor runs without autograd)."""
    if type(activation) is nn.SiLU:
        return F.silu(h, inplace=True)
    if type(activation) is nn.ReLU:
        return h.relu_()
    return activation(h)
