"""The paper's figures as PNG files, with the mean and a spread over seeds for every method.

- :func:`plot_fsr_sweep` -- FSR vs property value, with the seen/unseen boundary (Fig. 3);
- :func:`plot_learning_curves` -- FSR vs env steps, AUCRatio in the legend (Fig. 4 / Fig. 6);
- :func:`plot_head_tail` -- head vs tail FSR bars (Fig. 5).

All take long-form DataFrames with ``method`` and ``seed`` columns and use matplotlib's Agg backend.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # files only: no display on the machines that run experiments
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from sb3_causaldyna.evaluation.metrics import auc_ratio, mean_std  # noqa: E402

SPREADS = ("std", "minmax")

#: Fixed colours so that a method looks the same in every figure.
METHOD_COLORS = {"causaldyna": "tab:red", "mbpo": "tab:blue", "sac": "tab:green"}


def _color(method: str, i: int) -> str:
    return METHOD_COLORS.get(method, f"C{(i + 3) % 10}")


def _band(table: pd.DataFrame, spread: str) -> tuple[pd.Series, pd.Series, pd.Series]:
    """Mean, lower and upper band over the columns (seeds) of ``table`` (rows: x values)."""
    if spread not in SPREADS:
        raise ValueError(f"spread={spread!r} is unknown; allowed are {list(SPREADS)}")
    mean = table.mean(axis=1)
    if spread == "std":
        std = table.std(axis=1, ddof=0).fillna(0.0)
        return mean, mean - std, mean + std
    return mean, table.min(axis=1), table.max(axis=1)


def _spread_label(spread: str) -> str:
    return "mean ± std over seeds" if spread == "std" else "mean, min-max over seeds"


def _style_fsr_axes(ax, spread: str) -> None:
    """FSR on the y axis, a light grid, and a legend titled by the spread shown."""
    ax.set_ylabel("fractional success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title=_spread_label(spread), title_fontsize=7)


def _save(fig, out_path: str | os.PathLike) -> str:
    fig.tight_layout()
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return str(out_path)


def plot_fsr_sweep(
    sweep: pd.DataFrame,
    out_path: str | os.PathLike,
    boundaries: Sequence[float] = (),
    legend_values: Mapping[str, float] | None = None,
    legend_name: str = "unseen",
    property_name: str | None = None,
    title: str | None = None,
    spread: str = "std",
) -> str:
    """FSR vs property value (paper Fig. 3).

    :param sweep: rows ``method, seed, value, fsr`` (per episode or per value: episodes are averaged per seed first).
    :param out_path: PNG file to write.
    :param boundaries: x positions of the vertical seen/unseen boundary lines.
    :param legend_values: method -> number shown in its legend entry (e.g. its unseen FSR).
    :param legend_name: what that number is.
    :param property_name: x-axis label (default: the ``property`` column, else "property value").
    :param title: figure title.
    :param spread: ``"std"`` or ``"minmax"`` band over seeds.
    :return: ``out_path``.
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    per_seed = sweep.groupby(["method", "seed", "value"])["fsr"].mean().reset_index()
    for i, method in enumerate(dict.fromkeys(sweep["method"])):  # the caller's order, not alphabetical
        rows = per_seed[per_seed["method"] == method]
        table = rows.pivot(index="value", columns="seed", values="fsr").sort_index()
        mean, low, high = _band(table, spread)
        label = (
            method
            if not legend_values or method not in legend_values
            else f"{method} ({legend_name} {legend_values[method]:.2f})"
        )
        color = _color(method, i)
        ax.plot(mean.index, mean.values, "o-", color=color, label=label)
        ax.fill_between(mean.index, low.values, high.values, color=color, alpha=0.2)
    for x in boundaries:
        ax.axvline(x, color="black", linewidth=1.5)
        ax.text(
            x,
            0.97,
            " seen | unseen ",
            transform=ax.get_xaxis_transform(),
            ha="center",
            va="top",
            fontsize=8,
            bbox={"facecolor": "white", "edgecolor": "none"},
        )
    if property_name is None:
        property_name = str(sweep["property"].iloc[0]) if "property" in sweep else "property value"
    ax.set_xlabel(property_name)
    _style_fsr_axes(ax, spread)
    if title:
        ax.set_title(title)
    return _save(fig, out_path)


def plot_learning_curves(
    curves: pd.DataFrame,
    out_path: str | os.PathLike,
    columns: Sequence[str] = ("fsr_train",),
    n_steps: int | None = None,
    auc_method: str = "previous",
    titles: Mapping[str, str] | None = None,
    suptitle: str | None = None,
    spread: str = "std",
) -> str:
    """FSR vs env steps, one panel per column, AUCRatio (mean ± std over seeds) in the legend (paper Fig. 4 / 6).

    :param curves: rows ``method, seed, timesteps, <columns>``; seeds of a method must share evaluation steps
        for the band (missing points are ignored in the mean).
    :param out_path: PNG file to write.
    :param columns: curve columns to plot, one panel each.
    :param n_steps: ``N`` of AUCRatio (default: the largest ``timesteps`` of each seed).
    :param auc_method: interpolation of :func:`~sb3_causaldyna.evaluation.metrics.auc_ratio`.
    :param titles: column -> panel title.
    :param suptitle: figure title.
    :param spread: ``"std"`` or ``"minmax"`` band over seeds.
    :return: ``out_path``.
    """
    fig, axes = plt.subplots(1, len(columns), figsize=(5.2 * len(columns), 4.0), squeeze=False)
    for ax, column in zip(axes[0], columns, strict=True):
        for i, (method, rows) in enumerate(curves.groupby("method", sort=False)):
            aucs = [
                auc_ratio(r["timesteps"], r[column], n_steps, auc_method)
                for _, r in rows.sort_values("timesteps").groupby("seed")
            ]
            mean_auc, std_auc = mean_std(aucs)
            table = rows.pivot_table(index="timesteps", columns="seed", values=column).sort_index()
            mean, low, high = _band(table, spread)
            color = _color(method, i)
            ax.plot(mean.index, mean.values, "-", color=color, label=f"{method} (AUCRatio {mean_auc:.2f} ± {std_auc:.2f})")
            ax.fill_between(mean.index, low.values, high.values, color=color, alpha=0.2)
        ax.set_title((titles or {}).get(column, column))
        ax.set_xlabel("env steps")
        _style_fsr_axes(ax, spread)
    if suptitle:
        fig.suptitle(suptitle)
    return _save(fig, out_path)


def plot_head_tail(
    summary: pd.DataFrame,
    out_path: str | os.PathLike,
    groups: Sequence[str] = ("head", "tail"),
    title: str | None = None,
    spread: str = "std",
) -> str:
    """Head vs tail FSR bars per method (paper Fig. 5), tail mean in the legend.

    :param summary: rows ``method, seed, head, tail`` (one row per seed).
    :param out_path: PNG file to write.
    :param groups: the columns shown as bar groups.
    :param title: figure title.
    :param spread: error bars: ``"std"`` or ``"minmax"`` over seeds.
    :return: ``out_path``.
    """
    methods = list(dict.fromkeys(summary["method"]))
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(groups))
    fig, ax = plt.subplots(figsize=(5.6, 4.0))
    for i, method in enumerate(methods):
        rows = summary[summary["method"] == method]
        table = rows[list(groups)].T  # rows: groups, columns: seeds
        mean, low, high = _band(table, spread)
        errors = np.vstack([mean - low, high - mean])
        tail_label = f" (tail {mean['tail']:.2f})" if "tail" in groups else ""
        ax.bar(
            x + (i - (len(methods) - 1) / 2) * width,
            mean.values,
            width,
            yerr=errors,
            capsize=3,
            color=_color(method, i),
            label=f"{method}{tail_label}",
        )
    ax.set_xticks(x, list(groups))
    ax.set_ylabel("fractional success rate")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, title=_spread_label(spread), title_fontsize=7)
    if title:
        ax.set_title(title)
    return _save(fig, out_path)
