"""A bootstrap ensemble of probabilistic networks, batched over members in every layer.

Every layer holds its weights as one ``[members, in, out]`` tensor, so a forward pass of all
members (or of any subset, e.g. the elites, each on its own slice of the batch) is one batched
matrix product per layer, with no Python loop over members.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_causaldyna.common.precision import float32_forward


def soft_bound_logvar(raw_logvar: th.Tensor, min_logvar: th.Tensor, max_logvar: th.Tensor) -> th.Tensor:
    """Clamp a raw log-variance softly (and differentiably) between ``min_logvar`` and ``max_logvar``."""
    logvar = max_logvar - F.softplus(max_logvar - raw_logvar)
    return min_logvar + F.softplus(logvar - min_logvar)


class EnsembleLinear(nn.Module):
    """A linear layer with an independent weight matrix per ensemble member.

    :param n_members: number of members.
    :param in_features: input width.
    :param out_features: output width.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.zeros(n_members, 1, out_features))
        self.reset_parameters()

    @th.no_grad()
    def reset_parameters(self) -> None:
        """Fresh weights (from torch's global generator) and zero biases."""
        # Truncated normal with std 1/(2 sqrt(fan_in)), as the MBPO/PETS models use.
        std = 1.0 / (2.0 * math.sqrt(self.weight.shape[1]))
        nn.init.trunc_normal_(self.weight, std=std, a=-2 * std, b=2 * std)
        self.bias.zero_()

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """:param x: ``[n, batch, in]`` where ``n`` is the number of members used.
        :param members: indices of the members to use (all when ``None``).
        """
        weight, bias = (self.weight, self.bias) if members is None else (self.weight[members], self.bias[members])
        return th.baddbmm(bias, x, weight)


class ProbabilisticEnsemble(nn.Module):
    """Gaussian ensemble: each member maps a normalised input to a mean and a bounded log-variance
    of a normalised target.

    The log-variance is clamped softly between learned per-member bounds (initialised at -10 and
    0.5), which keeps variances finite away from the data while staying differentiable.

    :param input_dim: input width.
    :param output_dim: target width.
    :param n_members: ensemble size.
    :param net_arch: hidden layer widths.
    :param activation_fn: activation class (Swish / SiLU by default, as the paper).
    :param n_elites: how many members are kept as elites after a fit (all by default).
    :param n_linear: the last ``n_linear`` input columns are not fed to the network: the mean is
        affine in them, ``mean = f(x') + sum_p x_p g_p(x')`` with ``x'`` the other columns (a
        property-linear model: the prediction's dependence on such a property is linear, so it
        extrapolates linearly beyond the values seen; the log-variance depends on ``x'`` only).
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        n_members: int = 7,
        net_arch: Sequence[int] = (200, 200, 200),
        activation_fn: type[nn.Module] = nn.SiLU,
        n_elites: int | None = None,
        n_linear: int = 0,
    ):
        super().__init__()
        self.input_dim, self.output_dim, self.n_members = int(input_dim), int(output_dim), int(n_members)
        self.n_linear = int(n_linear)
        if not 0 <= self.n_linear < self.input_dim:
            raise ValueError(f"n_linear={n_linear!r} must be in [0, input_dim={input_dim})")
        #: Width of the network's input (the columns before the linear ones).
        self.net_input_dim = self.input_dim - self.n_linear
        widths = [self.net_input_dim, *[int(w) for w in net_arch]]
        self.hidden = nn.ModuleList(EnsembleLinear(n_members, a, b) for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.activation = activation_fn()
        # Mean, log-variance, then one coefficient vector g_p per linear column.
        self.head = EnsembleLinear(n_members, widths[-1], (2 + self.n_linear) * self.output_dim)
        self.max_logvar = nn.Parameter(th.full((n_members, 1, self.output_dim), 0.5))
        self.min_logvar = nn.Parameter(th.full((n_members, 1, self.output_dim), -10.0))
        self.n_elites = self.n_members if n_elites is None else int(n_elites)
        # Normalisers (set from the training split at every fit) and each member's holdout error
        # (which defines the elites); float buffers, so they travel with state_dict() through
        # save/load and any float tensor of the right shape is a valid state (SB3's set_parameters
        # contract: no integer buffer).
        self.register_buffer("input_mean", th.zeros(self.input_dim))
        self.register_buffer("input_std", th.ones(self.input_dim))
        self.register_buffer("target_mean", th.zeros(self.output_dim))
        self.register_buffer("target_std", th.ones(self.output_dim))
        self.register_buffer("holdout_error", th.zeros(self.n_members))

    @th.no_grad()
    def reset_parameters(self) -> None:
        """A fresh ensemble: new weights (torch's global generator), the initial log-variance bounds
        and holdout errors; the normalisers are set again by the next fit."""
        for layer in (*self.hidden, self.head):
            layer.reset_parameters()
        self.max_logvar.fill_(0.5)
        self.min_logvar.fill_(-10.0)
        self.holdout_error.zero_()

    @property
    def elites(self) -> th.Tensor:
        """Indices (sorted) of the ``n_elites`` members with the lowest :attr:`holdout_error`
        (ties: the lower index; before any fit: the first ``n_elites``)."""
        return th.sort(th.argsort(self.holdout_error, stable=True)[: self.n_elites]).values

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # Checkpoints written before the elites were derived from holdout_error stored them as an
        # integer buffer: turn them into an error that selects the same members.
        legacy = state_dict.pop(prefix + "elites", None)
        if legacy is not None and prefix + "holdout_error" not in state_dict:
            error = th.ones(self.n_members, device=legacy.device)
            error[legacy.long()] = 0.0
            state_dict[prefix + "holdout_error"] = error
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _features(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        h = x[..., : self.net_input_dim] if self.n_linear else x
        for layer in self.hidden:
            h = self.activation(layer(h, members))
        return h

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """Mean and log-variance of the normalised target for normalised inputs ``x: [n, batch, in]``."""
        h = self._features(x, members)
        # The output layer in float32 even under autocast (see sb3_causaldyna.common.precision).
        out = float32_forward(h, lambda v: self.head(v, members))
        o = self.output_dim
        mean, raw_logvar = self.linear_mean(out[..., :o], out[..., 2 * o :], x), out[..., o : 2 * o]
        max_lv = self.max_logvar if members is None else self.max_logvar[members]
        min_lv = self.min_logvar if members is None else self.min_logvar[members]
        return mean, soft_bound_logvar(raw_logvar, min_lv, max_lv)

    def linear_mean(self, mean: th.Tensor, coefficients: th.Tensor, x: th.Tensor) -> th.Tensor:
        """``mean + sum_p x_p g_p``: the network's mean plus each linear column of ``x`` times its
        coefficients (``coefficients``: ``[..., n_linear * output_dim]``); ``mean`` when there are none."""
        if not self.n_linear:
            return mean
        g = coefficients.unflatten(-1, (self.n_linear, self.output_dim))
        return mean + (x[..., self.net_input_dim :].unsqueeze(-1).to(g.dtype) * g).sum(-2)

    def set_normalizers(self, inputs: th.Tensor, targets: th.Tensor) -> None:
        """Standardise inputs and targets by the statistics of ``inputs``/``targets`` (``[N, dim]``).

        Entries that do not vary (e.g. a property held fixed in training) keep a unit scale, so
        a counterfactual value there becomes a finite, if large, z-score instead of a division by 0.
        """
        for data, mean, std in ((inputs, self.input_mean, self.input_std), (targets, self.target_mean, self.target_std)):
            m, s = data.mean(0), data.std(0)
            mean.copy_(m)
            std.copy_(th.where(s > 1e-6, s, th.ones_like(s)))

    def normalize_inputs(self, x: th.Tensor) -> th.Tensor:
        return (x - self.input_mean) / self.input_std

    def nll_loss(self, x: th.Tensor, y: th.Tensor) -> th.Tensor:
        """Gaussian negative log-likelihood (without the constant) summed over members, plus the
        penalty that keeps the learned log-variance bounds tight.

        :param x: normalised inputs ``[members, batch, in]``.
        :param y: normalised targets ``[members, batch, out]``.
        """
        mean, logvar = self(x)
        nll = ((mean - y) ** 2 * th.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
        return nll + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())

    @th.no_grad()
    def mse(self, x: th.Tensor, y: th.Tensor, chunk: int = 512) -> th.Tensor:
        """Per-member mean squared error of the mean prediction on one shared normalised set ``[N, dim]``.

        Chunks keep the ``[members, chunk, width]`` activations in the CPU cache, and only the mean
        half of the output layer runs (the log-variance is not needed): together they make this
        evaluation, run after every epoch of a fit, a fraction of a full forward pass.
        """
        total = th.zeros(self.n_members, device=x.device)
        # Only the mean part of the output layer (and the linear coefficients): no log-variance here.
        o = self.output_dim
        if self.n_linear:
            keep = th.cat([th.arange(o), th.arange(2 * o, (2 + self.n_linear) * o)]).to(x.device)
            weight, bias = self.head.weight.index_select(-1, keep), self.head.bias.index_select(-1, keep)
        else:
            weight, bias = self.head.weight[..., :o], self.head.bias[..., :o]
        for start in range(0, x.shape[0], chunk):
            xc = x[start : start + chunk].expand(self.n_members, -1, -1)
            out = float32_forward(self._features(xc), lambda v: th.baddbmm(bias, v, weight))
            mean = self.linear_mean(out[..., :o], out[..., o:], xc)
            total += ((mean - y[start : start + chunk]) ** 2).mean(-1).sum(-1)
        return total / max(x.shape[0], 1)
