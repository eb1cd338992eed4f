"""Plotting helpers shared by the data, comparison and estimator plots.

matplotlib is imported only when a plot is made. Figures are created through ``pyplot`` so that
``plt.show()`` and notebooks display them; close them with ``plt.close(fig)`` when done.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from ._data import IOData

__all__ = ["plot_data", "channel_axes", "lowest_axes", "label_style", "channel_label",
           "TIME_LABEL", "dataset_labels"]

TIME_LABEL = "Time (seconds)"


def channel_label(name: str, unit: str = "") -> str:
    """Axis label ``"name (unit)"``, or just ``name`` without a unit."""
    return f"{name} ({unit})" if unit else name


def dataset_labels(names: Sequence[str]) -> list[str]:
    """Legend labels: the given names, with ``data 1``, ``data 2``, ... for empty ones."""
    return [n if n else f"data {k + 1}" for k, n in enumerate(names)]


def _grid_shape(n: int) -> tuple[int, int]:
    """(rows, columns) of the axes of ``n`` channels: one column up to 4, then 2 up to 8, then 3."""
    ncols = 1 if n <= 4 else 2 if n <= 8 else 3
    return -(-n // ncols), ncols


def channel_axes(
    n: int, *, fig: Figure | None = None, sharex: bool = True, height: float = 2.0,
    width: float = 8.0,
) -> tuple[Figure, list[Axes]]:
    """A figure with one axis per channel: one column for up to four, else a grid.

    Many channels stacked in one column make a figure taller than any screen (a neural
    state-space model on lagged states has 15 outputs), so from five on the axes fill two columns
    (up to eight) or three, row by row, and the figure's height is capped at 10 inches. Every
    column keeps the time tick labels on its lowest axis.

    Args:
        n: number of axes (at least 1).
        fig: draw into this figure (cleared first); default a new pyplot figure.
        sharex: share the x axis between the axes.
        height: height per row in inches (for a new figure).
        width: width of a one-column figure in inches (a grid is 5 inches per column).

    Returns:
        ``(figure, axes)`` with ``axes`` a list of length ``n``, in reading order.

    Raises:
        ValueError: ``n`` is below 1.
    """
    import matplotlib.pyplot as plt

    if n < 1:
        raise ValueError(f"'n' must be at least 1; got {n}")
    nrows, ncols = _grid_shape(n)
    if fig is None:
        fig = plt.figure(figsize=(width if ncols == 1 else 5.0 * ncols,
                                  min(10.0, max(2.5, height * nrows))))
    else:
        fig.clear()
    grid = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    axes = list(grid.ravel()[:n])
    for ax in grid.ravel()[n:]:  # the empty end of the last row
        fig.delaxes(ax)
    for ax in lowest_axes(axes):  # above a removed axis, the ticks were hidden by sharex
        ax.xaxis.set_tick_params(labelbottom=True)
    return fig, axes


def label_style(n: int) -> dict[str, Any]:
    """Axis-label keywords for a layout of ``n`` channels: smaller type in a grid."""
    return {} if _grid_shape(n)[1] == 1 else {"fontsize": "small"}


def lowest_axes(axes: Sequence[Axes]) -> list[Axes]:
    """The lowest axis of each column of a :func:`channel_axes` layout (for the time label)."""
    n = len(axes)
    ncols = _grid_shape(n)[1]
    return [axes[max(i for i in range(n) if i % ncols == c)] for c in range(ncols)]


def plot_data(
    data: IOData,
    *others: IOData,
    fig: Figure | None = None,
    experiments: Sequence[int] | None = None,
) -> Figure:
    """Plot one or several data sets: one axis per channel, outputs first, then inputs.

    Channels are matched by name; a channel missing from a data set is left out for it. The time
    axis is in seconds (each experiment at its own ``tstart``), axis labels carry the channel name
    and unit, and the legend names the data sets (``data 1``, ... when a set has no name; the
    experiment name is added for multi-experiment sets).

    Args:
        data: the first data set.
        *others: further data sets to overlay.
        fig: draw into this figure (cleared first); default a new pyplot figure.
        experiments: indices of the experiments to show (default all).

    Returns:
        The matplotlib Figure.
    """
    sets = (data, *others)
    for k, d in enumerate(sets):
        # Checked by the record interface rather than the class: this module sits below IOData.
        if not all(hasattr(d, a) for a in ("ys", "us", "output_names", "input_names", "Ts")):
            raise TypeError(f"plot(): argument {k} must be IOData; got {type(d).__name__}")
    # Union of channels in order of first appearance: every output, then every input.
    channels: list[tuple[str, str, str]] = []  # (kind, name, unit)
    seen: set[str] = set()
    for kind in ("output", "input"):
        for d in sets:
            names = d.output_names if kind == "output" else d.input_names
            units = d.output_units if kind == "output" else d.input_units
            for nm, un in zip(names, units, strict=True):
                if nm not in seen:
                    seen.add(nm)
                    channels.append((kind, nm, un))
    fig, axes = channel_axes(len(channels), fig=fig)
    labels = dataset_labels([d.name for d in sets])
    for d, label in zip(sets, labels, strict=True):
        exps = range(d.n_experiments) if experiments is None else experiments
        for e in exps:
            if not -d.n_experiments <= e < d.n_experiments:
                raise IndexError(
                    f"'experiments': index {e} out of range for {d.n_experiments} experiment(s)"
                )
            t = d.Ts * np.arange(d.ys[e].shape[0]) + d._tstart[e]
            lab = label if d.n_experiments == 1 else f"{label}: {d.experiment_names[e]}"
            color = None
            for ax, (kind, nm, _) in zip(axes, channels, strict=True):
                names = d.output_names if kind == "output" else d.input_names
                if nm not in names:
                    continue
                rec = d.ys[e] if kind == "output" else d.us[e]
                (line,) = ax.plot(t, rec[:, names.index(nm)], label=lab, color=color, lw=1.0)
                color = line.get_color()  # one colour per data set and experiment
    for ax, (_, nm, un) in zip(axes, channels, strict=True):
        ax.set_ylabel(channel_label(nm, un), **label_style(len(channels)))
        ax.grid(True, alpha=0.3)
    for ax in lowest_axes(axes):
        ax.set_xlabel(TIME_LABEL)
    # One legend entry per data set (and experiment), even if it lacks the first channel.
    handles: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    axes[0].legend(list(handles.values()), list(handles), loc="best", fontsize="small")
    return fig
