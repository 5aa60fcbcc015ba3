"""The paper's figures as PNG files, with the mean and a spread over seeds for every method.

- :func:`plot_fsr_sweep` -- FSR vs property value, with the seen/unseen boundaries (Fig. 3 / 5);
- :func:`plot_learning_curves` -- FSR vs env steps, AUCRatio in the legend (Fig. 4 / Fig. 6);
- :func:`plot_head_tail` -- head vs tail FSR bars (Fig. 5's numbers as bars).

Each has a ``draw_*`` counterpart that draws onto a given matplotlib ``Axes`` (to compose figures,
or to inspect what was drawn). The paper's numbers can be drawn beside ours: as dashed lines at its
group FSR (``paper_values``), as markers on the bars, or as a text note. All take long-form DataFrames
with ``method`` and ``seed`` columns and use matplotlib's Agg backend. The spread is the sample
standard deviation over seeds (``ddof=1``) or the min-max range, and every legend entry gives the
method's number of seeds.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # files only: no display on the machines that run experiments
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from sb3_causaldyna.evaluation.metrics import auc_ratio, seed_statistics  # noqa: E402

SPREADS = ("std", "minmax")

#: Fixed colours so that a method looks the same in every figure.
METHOD_COLORS = {"causaldyna": "tab:red", "mbpo": "tab:blue", "sac": "tab:green"}

#: x-axis labels of the properties of the TriFinger tasks (SI units; friction is a coefficient, without unit).
PROPERTY_AXIS_LABELS = {"mass": "object mass (kg)", "friction": "friction coefficient"}

#: Labels of the two sides of a seen/unseen boundary line: at the low end of the training range, at its high end.
BOUNDARY_LABELS = {"low": " unseen | seen ", "high": " seen | unseen "}


def property_axis_label(property_name: str) -> str:
    """The x-axis label of a property: with its unit where known (``"mass"`` -> ``"object mass (kg)"``), else the name."""
    return PROPERTY_AXIS_LABELS.get(property_name, property_name)


def _color(method: str, i: int) -> str:
    return METHOD_COLORS.get(method, f"C{(i + 3) % 10}")


def _band(table: pd.DataFrame, spread: str) -> tuple[pd.Series, pd.Series, pd.Series]:
    """Mean, lower and upper band over the columns (seeds) of ``table`` (rows: x values).

    ``"std"``: mean ± the sample standard deviation (``ddof=1``; no band for a single seed).
    """
    _check_spread(spread)
    mean = table.mean(axis=1)
    if spread == "std":
        std = table.std(axis=1, ddof=1).fillna(0.0)
        return mean, mean - std, mean + std
    return mean, table.min(axis=1), table.max(axis=1)


def _check_spread(spread: str) -> None:
    if spread not in SPREADS:
        raise ValueError(f"spread={spread!r} is unknown; allowed are {list(SPREADS)}")


def _spread_label(spread: str) -> str:
    return "mean ± sample SD over seeds (ddof=1)" if spread == "std" else "mean, min-max over seeds"


def _style_fsr_axes(ax: Axes, spread: str, legend_outside: bool = False) -> None:
    """FSR on the y axis, a light grid, and a legend titled by the spread shown (right of the axes if ``legend_outside``)."""
    ax.set_ylabel("fractional success rate (FSR)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    placement = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0)} if legend_outside else {"loc": "best"}
    ax.legend(fontsize=7, title=_spread_label(spread), title_fontsize=7, **placement)


#: Characters per line of a note under the axes, per inch of axes width (at font size 7).
_NOTE_CHARS_PER_INCH = 17


def _draw_note(ax: Axes, note: str | None) -> None:
    """A text note under the axes (the paper's statements, ours beside them), wrapped to the axes' width."""
    if not note:
        return
    width = max(40, int(ax.get_position().width * ax.figure.get_figwidth() * _NOTE_CHARS_PER_INCH))
    text = "\n".join(textwrap.fill(paragraph, width) for paragraph in note.split("\n"))
    # offset in points from the axes' bottom edge: below the tick labels and the x label whatever the axes' size
    ax.annotate(
        text, (0.0, 0.0), xycoords="axes fraction", xytext=(0, -34), textcoords="offset points", ha="left", va="top", fontsize=7
    )


def save_figure(fig: Figure, out_path: str | os.PathLike) -> str:
    """Write ``fig`` to ``out_path`` (PNG, 120 dpi, notes under the axes kept) and close it; return ``out_path``."""
    fig.tight_layout()
    fig.savefig(out_path, dpi=120, bbox_inches="tight")  # "tight": notes under the axes stay in the file
    plt.close(fig)
    return str(out_path)


def _n_seeds(frame: pd.DataFrame) -> int:
    return int(frame["seed"].nunique())


def draw_fsr_sweep(
    ax: Axes,
    sweep: pd.DataFrame,
    seen_range: tuple[float, float] | None = None,
    legend_values: Mapping[str, float] | None = None,
    legend_name: str = "unseen",
    property_name: str | None = None,
    spread: str = "std",
    paper_values: Mapping[str, float] | None = None,
    paper_span: tuple[float, float] | None = None,
    paper_label: str = "paper",
    note: str | None = None,
) -> None:
    """Draw FSR vs property value onto ``ax`` (paper Fig. 3); see :func:`plot_fsr_sweep`."""
    _check_spread(spread)
    per_seed = sweep.groupby(["method", "seed", "value"])["fsr"].mean().reset_index()
    methods = list(dict.fromkeys(sweep["method"]))  # the caller's order, not alphabetical
    for i, method in enumerate(methods):
        rows = per_seed[per_seed["method"] == method]
        table = rows.pivot(index="value", columns="seed", values="fsr").sort_index()
        mean, low, high = _band(table, spread)
        label = f"{method} (n={_n_seeds(rows)}"
        if legend_values and method in legend_values:
            label += f", {legend_name}: {legend_values[method]:.2f}"
        color = _color(method, i)
        ax.plot(mean.index, mean.values, "o-", color=color, label=label + ")")
        ax.fill_between(mean.index, low.values, high.values, color=color, alpha=0.2)
    x_min, x_max = float(per_seed["value"].min()), float(per_seed["value"].max())
    if seen_range is not None:
        low_end, high_end = (float(v) for v in seen_range)
        if low_end > high_end:
            raise ValueError(f"seen_range={seen_range!r} must be (low, high) with low <= high")
        # a boundary is drawn where the sweep has values on both sides of it; the unseen side is shaded
        for end, x in (("low", low_end), ("high", high_end)):
            if not x_min < x < x_max:
                continue
            ax.axvline(x, color="black", linewidth=1.5)
            ax.axvspan(*((x_min, x) if end == "low" else (x, x_max)), color="grey", alpha=0.08, linewidth=0)
            ax.text(
                x,
                0.97,
                BOUNDARY_LABELS[end],
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="top",
                fontsize=8,
                bbox={"facecolor": "white", "edgecolor": "none"},
            )
    if paper_values:
        x0, x1 = paper_span if paper_span is not None else (x_min, x_max)
        for i, method in enumerate(methods + [m for m in paper_values if m not in methods]):
            if method in paper_values:
                value = float(paper_values[method])
                ax.hlines(
                    value,
                    x0,
                    x1,
                    colors=_color(method, i),
                    linestyles="--",
                    linewidth=1.5,
                    label=f"{paper_label}: {method} {value:.2f}",
                )
    if property_name is None:
        property_name = property_axis_label(str(sweep["property"].iloc[0])) if "property" in sweep else "property value"
    ax.set_xlabel(property_name)
    _style_fsr_axes(ax, spread, legend_outside=True)
    _draw_note(ax, note)


def plot_fsr_sweep(
    sweep: pd.DataFrame,
    out_path: str | os.PathLike,
    seen_range: tuple[float, float] | None = None,
    legend_values: Mapping[str, float] | None = None,
    legend_name: str = "unseen",
    property_name: str | None = None,
    title: str | None = None,
    spread: str = "std",
    paper_values: Mapping[str, float] | None = None,
    paper_span: tuple[float, float] | None = None,
    paper_label: str = "paper",
    note: str | None = None,
) -> str:
    """FSR vs property value (paper Fig. 3), the seen/unseen boundaries labelled, the paper's numbers as dashed lines.

    :param sweep: rows ``method, seed, value, fsr`` (per episode or per value: episodes are averaged per
        seed first), optionally ``property``.
    :param out_path: PNG file to write.
    :param seen_range: ``(low, high)`` of the training distribution: a vertical line at each end that lies
        inside the swept values, labelled "unseen | seen" at the low end and "seen | unseen" at the high
        end, the unseen side shaded. ``None``: no boundary (e.g. the unbalanced protocol).
    :param legend_values: method -> number shown in its legend entry (e.g. its unseen FSR).
    :param legend_name: what that number is.
    :param property_name: x-axis label (default: :func:`property_axis_label` of the ``property`` column).
    :param title: figure title.
    :param spread: ``"std"`` (mean ± sample SD) or ``"minmax"`` band over seeds.
    :param paper_values: method -> the paper's ``legend_name`` FSR, drawn as a dashed line in the method's
        colour over ``paper_span``.
    :param paper_span: x range of the paper's lines (default: the whole sweep), e.g. the unseen range.
    :param paper_label: legend prefix of the paper's lines (e.g. "paper, 600k env steps").
    :param note: text under the axes (e.g. a paper statement without a number).
    :return: ``out_path``.
    """
    fig, ax = plt.subplots(figsize=(8.8, 4.6))
    draw_fsr_sweep(
        ax, sweep, seen_range, legend_values, legend_name, property_name, spread, paper_values, paper_span, paper_label, note
    )
    if title:
        ax.set_title(title, fontsize=10)
    return save_figure(fig, out_path)


def steps_label(steps: float) -> str:
    """An env-step count for an axis: ``500``, ``2.5k``, ``150k``, ``1.2M`` (short, so neighbouring ticks never run
    together, and one style from 1k on, so that an axis never mixes ``8,000`` with ``10k``)."""
    if abs(steps) >= 1_000_000:
        return f"{steps / 1_000_000:g}M"
    if abs(steps) >= 1000:
        return f"{steps / 1000:g}k"
    return f"{steps:g}"


def draw_learning_curves(
    ax: Axes,
    curves: pd.DataFrame,
    column: str,
    n_steps: int | None = None,
    auc_method: str = "previous",
    spread: str = "std",
    note: str | None = None,
) -> dict[str, list[float]]:
    """Draw one learning-curve panel onto ``ax``; see :func:`plot_learning_curves`.

    :return: method -> AUCRatio per seed, as shown in the legend.
    """
    _check_spread(spread)
    aucs_by_method = {}
    for i, (method, rows) in enumerate(curves.groupby("method", sort=False)):
        aucs = [
            auc_ratio(r["timesteps"], r[column], n_steps, auc_method) for _, r in rows.sort_values("timesteps").groupby("seed")
        ]
        aucs_by_method[str(method)] = aucs
        stats = seed_statistics(aucs)
        table = rows.pivot_table(index="timesteps", columns="seed", values=column).sort_index()
        mean, low, high = _band(table, spread)
        color = _color(str(method), i)
        auc_text = f"{stats.mean:.2f} ± {stats.sd:.2f}" if stats.n > 1 else f"{stats.mean:.2f}"
        ax.plot(mean.index, mean.values, "-", color=color, label=f"{method} (n={stats.n}, AUCRatio {auc_text})")
        ax.fill_between(mean.index, low.values, high.values, color=color, alpha=0.2)
    ax.set_xlabel("env steps")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: steps_label(x)))  # "100000120000" ran together at 150k
    _style_fsr_axes(ax, spread)
    _draw_note(ax, note)
    return aucs_by_method


def plot_learning_curves(
    curves: pd.DataFrame,
    out_path: str | os.PathLike,
    columns: Sequence[str] = ("fsr_train",),
    n_steps: int | None = None,
    auc_method: str = "previous",
    titles: Mapping[str, str] | None = None,
    suptitle: str | None = None,
    spread: str = "std",
    notes: Mapping[str, str] | None = None,
) -> str:
    """FSR vs env steps, one panel per column, AUCRatio (mean ± sample SD over seeds) and n in the legend (paper Fig. 4 / 6).

    :param curves: rows ``method, seed, timesteps, <columns>``; seeds of a method must share evaluation steps
        for the band (missing points are ignored in the mean).
    :param out_path: PNG file to write.
    :param columns: curve columns to plot, one panel each.
    :param n_steps: ``N`` of AUCRatio (default: the largest ``timesteps`` of each seed).
    :param auc_method: interpolation of :func:`~sb3_causaldyna.evaluation.metrics.auc_ratio`.
    :param titles: column -> panel title.
    :param suptitle: figure title.
    :param spread: ``"std"`` (mean ± sample SD) or ``"minmax"`` band over seeds.
    :param notes: column -> text under that panel (e.g. the paper's AUCRatio statement beside ours).
    :return: ``out_path``.
    """
    fig, axes = plt.subplots(1, len(columns), figsize=(5.4 * len(columns), 4.4), squeeze=False)
    for ax, column in zip(axes[0], columns, strict=True):
        draw_learning_curves(ax, curves, column, n_steps, auc_method, spread, (notes or {}).get(column))
        ax.set_title((titles or {}).get(column, column), fontsize=10)
    if suptitle:
        fig.suptitle(suptitle)
    return save_figure(fig, out_path)


def draw_head_tail(
    ax: Axes,
    summary: pd.DataFrame,
    groups: Sequence[str] = ("head", "tail"),
    spread: str = "std",
    paper_values: Mapping[str, Mapping[str, float | tuple[float, float]]] | None = None,
    paper_label: str = "paper",
) -> None:
    """Draw head vs tail FSR bars onto ``ax``; see :func:`plot_head_tail`."""
    _check_spread(spread)
    methods = list(dict.fromkeys(summary["method"]))
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(groups))
    paper_labelled = False
    for i, method in enumerate(methods):
        rows = summary[summary["method"] == method]
        table = rows[list(groups)].T  # rows: groups, columns: seeds
        mean, low, high = _band(table, spread)
        errors = np.vstack([mean - low, high - mean])
        tail_label = f", tail: {mean['tail']:.2f}" if "tail" in groups else ""
        positions = x + (i - (len(methods) - 1) / 2) * width
        color = _color(method, i)
        ax.bar(
            positions,
            mean.values,
            width,
            yerr=errors,
            capsize=3,
            error_kw={"ecolor": "0.3", "elinewidth": 1},
            color=color,
            label=f"{method} (n={_n_seeds(rows)}{tail_label})",
        )
        for j, group in enumerate(groups):
            value = (paper_values or {}).get(method, {}).get(group)
            if value is None:
                continue
            # a number: a white diamond; a range (e.g. head = tail + a gap of 0.2-0.3): a thick black line between two
            label = None if paper_labelled else paper_label
            if isinstance(value, tuple):
                ax.vlines(positions[j], *value, colors="black", linewidth=4, alpha=0.6)
                ax.plot([positions[j]] * 2, value, "D", color="black", markerfacecolor="white", markersize=7, label=label)
            else:
                ax.plot(positions[j], value, "D", color="black", markerfacecolor="white", markersize=7, label=label)
            paper_labelled = True
    ax.set_xticks(x, list(groups))
    ax.set_ylabel("fractional success rate (FSR)")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7, title=_spread_label(spread), title_fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))


def plot_head_tail(
    summary: pd.DataFrame,
    out_path: str | os.PathLike,
    groups: Sequence[str] = ("head", "tail"),
    title: str | None = None,
    spread: str = "std",
    paper_values: Mapping[str, Mapping[str, float | tuple[float, float]]] | None = None,
    paper_label: str = "paper",
    note: str | None = None,
) -> str:
    """Head vs tail FSR bars per method (paper Fig. 5's numbers), n and tail mean in the legend, the paper's values as markers.

    :param summary: rows ``method, seed, head, tail`` (one row per seed).
    :param out_path: PNG file to write.
    :param groups: the columns shown as bar groups.
    :param title: figure title.
    :param spread: error bars: ``"std"`` (sample SD) or ``"minmax"`` over seeds.
    :param paper_values: method -> group -> the paper's FSR (a white diamond on that bar) or ``(low, high)``
        (a black range on that bar).
    :param paper_label: legend entry of the paper's markers.
    :param note: text under the axes.
    :return: ``out_path``.
    """
    fig, ax = plt.subplots(figsize=(8.4, 4.4))
    draw_head_tail(ax, summary, groups, spread, paper_values, paper_label)
    _draw_note(ax, note)
    if title:
        ax.set_title(title, fontsize=10)
    return save_figure(fig, out_path)
