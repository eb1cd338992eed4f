"""``nlid.compare``: measured outputs against model simulations or k-step predictions."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..data._data import IOData
from ..data._metrics import fit_percent
from ..data._plotting import TIME_LABEL, channel_axes, label_style, lowest_axes
from ._model_base import is_simulation_horizon

__all__ = ["compare", "CompareResult"]


@dataclass
class CompareResult:
    """Fits and outputs of :func:`compare`.

    Attributes:
        data: the measured data.
        fits: model name -> (n_experiments, ny) fit %.
        outputs: model name -> IOData of the model outputs.
        horizon: the prediction horizon (``inf`` for simulation).
    """

    data: IOData
    fits: dict[str, np.ndarray]
    outputs: dict[str, IOData]
    horizon: float

    def __repr__(self) -> str:
        kind = "simulation" if np.isinf(self.horizon) else f"{int(self.horizon)}-step prediction"
        lines = [f"compare ({kind}) on {self.data.name or 'data'}:"]
        for name, f in self.fits.items():
            fits = "; ".join(", ".join(f"{v:.2f}" for v in row) for row in f)
            lines.append(f"  {name:<30s} fit % = {fits}")
        return "\n".join(lines)

    def plot(self, experiment: int = 0, ax: Any = None) -> Any:
        """Measured vs model outputs, one axis per output; fits in the legend.

        Args:
            experiment: which experiment to draw.
            ax: optional sequence of matplotlib axes (one per output).

        Returns:
            The matplotlib Figure.
        """
        d = self.data.experiment(experiment)
        ny = d.ny
        if ax is None:  # one column for a few outputs, a grid for many
            fig, axes = channel_axes(ny, height=2.8, width=9.0)
        else:
            axes = np.atleast_1d(ax)
            fig = axes[0].figure
        t = d.time
        for j in range(ny):
            a = axes[j]
            a.plot(t, d.y[:, j], color="0.3", lw=1.0, label=d.name or "measured")
            for name, out in self.outputs.items():
                o = out.experiment(experiment)
                a.plot(t, o.y[:, j], lw=1.0,
                       label=f"{name}: {self.fits[name][experiment, j]:.2f}%")
            unit = f" ({d.output_units[j]})" if d.output_units[j] else ""
            a.set_ylabel(d.output_names[j] + unit, **label_style(ny))
            a.legend(loc="best", fontsize=8)
            a.grid(alpha=0.3)
        for a in lowest_axes(list(axes)) if ax is None else axes[-1:]:
            a.set_xlabel(TIME_LABEL)
        kind = ("Simulated response" if np.isinf(self.horizon)
                else f"{int(self.horizon)}-step-ahead predicted response")
        axes[0].set_title(f"{kind} comparison")
        fig.tight_layout()
        return fig


def compare(data: IOData, *models: Any, horizon: Any = np.inf,
            names: list[str] | None = None,
            initial_state: Literal["estimate", "model", "zero"] = "estimate") -> CompareResult:
    """Compare models with measured data, as the toolbox's ``compare``.

    A simulation (``horizon=inf``) starts, by default, from the initial state that fits each
    experiment best (``initial_state="estimate"``, the toolbox's default ``'e'``): a measured
    record rarely starts at rest, and a model simulated from rest pays for the record's opening
    transient for as long as its slowest mode lasts, which says nothing about the model. Only the
    nx numbers of the initial state are fitted, per experiment; the outputs of the models are
    unchanged.

    Args:
        data: measured IOData (one or several experiments).
        *models: identified models (anything with ``simulate`` and ``predict``).
        horizon: ``inf`` (default) for simulation, or k for k-step-ahead prediction.
        names: labels of the models (default: their ``name`` or ``model1``...).
        initial_state: for simulation: ``"estimate"`` (default), ``"model"`` (each model's own
            default start: measured past samples for nonlinear ARX and measured states for a
            neural state space, the model's initial states for a grey box, rest otherwise) or
            ``"zero"``. k-step predictions start from the measured data and ignore it. A model
            whose ``simulate`` cannot estimate its initial state (``estimates_initial_state``
            false) starts from its own default.

    Returns:
        :class:`CompareResult` (``.fits``, ``.outputs``, ``.plot()``).

    Raises:
        ValueError: no model, labels that do not match, or an unknown ``initial_state``.

    Example:
        >>> import nlid, numpy as np
        >>> u = np.random.default_rng(0).normal(size=200)
        >>> y = np.convolve(u, [0.0, 0.5, 0.25])[:200]
        >>> d = nlid.IOData(y, u, 1.0)
        >>> m = nlid.oe(d, (2, 1, 1))
        >>> bool(nlid.compare(d, m).fits[m.name or "model1"][0, 0] > 99)
        True
    """
    if initial_state not in ("estimate", "model", "zero"):
        raise ValueError("'initial_state' must be 'estimate', 'model' or 'zero'; got "
                         f"{initial_state!r}")
    if not isinstance(data, IOData):
        raise TypeError(f"'data' must be IOData; got {type(data).__name__}")
    if not models:
        raise ValueError("compare() needs at least one model")
    sim = is_simulation_horizon(horizon)
    if names is None:
        names = [getattr(m, "name", "") or f"model{i + 1}" for i, m in enumerate(models)]
        seen: dict[str, int] = {}
        for i, n in enumerate(names):  # keep labels unique
            seen[n] = seen.get(n, 0) + 1
            if seen[n] > 1:
                names[i] = f"{n} ({seen[n]})"
    if len(names) != len(models):
        raise ValueError(f"'names' must give {len(models)} labels; got {len(names)}")
    fits: dict[str, np.ndarray] = {}
    outputs: dict[str, IOData] = {}
    for name, m in zip(names, models, strict=True):
        if sim:
            x0 = {"estimate": "estimate", "model": None, "zero": "zero"}[initial_state]
            if x0 == "estimate" and not getattr(m, "estimates_initial_state", False):
                x0 = None  # a model that cannot estimate its initial state keeps its own
            out = m.simulate(data) if x0 is None else m.simulate(data, x0=x0)
        else:
            out = m.predict(data, horizon=horizon)
        if isinstance(out, tuple):
            out = out[0]
        outputs[name] = out
        rows = []
        for y, yh in zip(data.ys, out.ys, strict=True):
            ok = np.all(np.isfinite(y), axis=1)
            rows.append(fit_percent(y[ok], yh[ok]))
        fits[name] = np.vstack(rows)
    return CompareResult(data=data, fits=fits, outputs=outputs,
                         horizon=float("inf") if sim else float(horizon))
