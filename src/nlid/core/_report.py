"""Estimation reports and the toolbox-like model display."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from ..data._metrics import aic, aicc, bic, fit_percent, fpe

__all__ = ["EstimationReport", "StartRecord", "build_report", "format_summary", "report_to_state",
           "report_from_state"]


@dataclass(frozen=True)
class StartRecord:
    """What one start of a multi-start fit reached.

    Attributes:
        index: the start's number (0 is the estimator's usual start).
        training_cost: the criterion the search minimised, at its end (``inf`` when the start
            failed).
        validation_cost: mean squared error on the validation record (None without one).
        fit_percent: fit % per output on the estimation data (empty when not computed).
        note: why the start failed, if it did.
    """

    index: int
    training_cost: float
    validation_cost: float | None = None
    fit_percent: tuple[float, ...] = field(default_factory=tuple)
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (used by the model file)."""
        return {"index": int(self.index), "training_cost": float(self.training_cost),
                "validation_cost": (None if self.validation_cost is None
                                    else float(self.validation_cost)),
                "fit_percent": [float(v) for v in self.fit_percent], "note": str(self.note)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StartRecord:
        """Inverse of :meth:`to_dict`."""
        v = d.get("validation_cost")
        return cls(index=int(d["index"]), training_cost=float(d["training_cost"]),
                   validation_cost=None if v is None else float(v),
                   fit_percent=tuple(float(x) for x in d.get("fit_percent", ())),
                   note=str(d.get("note", "")))


@dataclass
class EstimationReport:
    """What an estimation command found, as MATLAB's ``sys.Report``.

    Attributes:
        method: estimation command (``"NLARX"``, ``"NLHW"``, ``"NLSSEST"``, ``"NLGREYEST"``, ...).
        search: search method (``"gna"``, ``"lm"``, ``"adam"``, ...).
        focus: ``"prediction"`` or ``"simulation"``.
        fit_percent: (ny,) fit of the focus-dependent model output on the estimation data,
            the mean of the per-experiment fits.
        fit_per_experiment: (n_experiments, ny).
        mse: ``(1/N) Σ eᵀe`` over all experiments.
        fpe, aic, aicc, bic: criteria of the pooled residuals.
        n_params: number of estimated parameters.
        iterations, n_fev: iterations and function evaluations.
        termination: why the search stopped.
        elapsed_s: wall-clock estimation time.
        loss_history: loss per iteration (or epoch).
        data_name: name of the estimation data.
        noise_variance: (ny, ny) innovations covariance ``EᵀE/(N − d/ny)``.
        parameter_names, parameter_covariance, parameter_std: the estimated quantities, their
            covariance ``(JᵀΛ⁻¹J)⁻¹`` and standard deviations (empty/None when not computed).
        starts: one :class:`StartRecord` per start of a multi-start fit
            (``n_starts > 1``; empty for a single start).
        best_start: index of the start the model comes from (None for a single start).
    """

    method: str
    search: str
    focus: str
    fit_percent: np.ndarray
    fit_per_experiment: np.ndarray
    mse: float
    fpe: float
    aic: float
    aicc: float
    bic: float
    n_params: int
    iterations: int
    n_fev: int
    termination: str
    elapsed_s: float
    loss_history: list[float] = field(default_factory=list)
    data_name: str = ""
    noise_variance: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    # Filled by estimators that compute it (nlgreyest): covariance of the free parameters in
    # the order of ``parameter_names``, and the standard deviation of each named parameter.
    parameter_names: list[str] = field(default_factory=list)
    parameter_covariance: np.ndarray | None = None
    parameter_std: dict[str, np.ndarray] = field(default_factory=dict)
    starts: list[StartRecord] = field(default_factory=list)
    best_start: int | None = None

    def __repr__(self) -> str:
        fit = ", ".join(f"{f:.2f}" for f in np.atleast_1d(self.fit_percent))
        return (f"EstimationReport(method={self.method!r}, search={self.search!r}, "
                f"focus={self.focus!r}, fit_percent=[{fit}], mse={self.mse:.4g}, "
                f"fpe={self.fpe:.4g}, n_params={self.n_params}, iterations={self.iterations}, "
                f"termination={self.termination!r}, elapsed_s={self.elapsed_s:.3g})")


def build_report(
    ys: Sequence[np.ndarray],
    yhats: Sequence[np.ndarray],
    *,
    n_params: int,
    method: str,
    search: str,
    focus: str,
    iterations: int,
    n_fev: int,
    termination: str,
    elapsed_s: float,
    loss_history: Sequence[float] = (),
    data_name: str = "",
    skip: int = 0,
    noise_dof_correction: bool = True,
) -> EstimationReport:
    """Compute the report metrics from measured and model outputs.

    Args:
        ys, yhats: one (N_i, ny) array per experiment (measured, model).
        n_params: number of estimated parameters d.
        method, search, focus, iterations, n_fev, termination, elapsed_s, loss_history,
            data_name: copied into the report.
        skip: initial samples of each experiment left out (e.g. the largest lag).
        noise_dof_correction: divide EᵀE by ``N − d/ny`` (legacy toolbox) instead of N.

    Returns:
        :class:`EstimationReport`.
    """
    if len(ys) != len(yhats) or not ys:
        raise ValueError("'ys' and 'yhats' must be non-empty lists of equal length")
    fits, errs = [], []
    for y, yh in zip(ys, yhats, strict=True):
        y = np.asarray(y, float).reshape(len(y), -1)[skip:]
        yh = np.asarray(yh, float).reshape(len(yh), -1)[skip:]
        ok = np.all(np.isfinite(y), axis=1)  # measured NaN = missing sample, not scored
        fits.append(fit_percent(y[ok], yh[ok]))
        errs.append(y[ok] - yh[ok])
    E = np.concatenate(errs, axis=0)
    n, ny = E.shape
    d = int(n_params)
    fit_exp = np.vstack(fits)
    denom = n - d / ny if noise_dof_correction and n - d / ny > 0 else n
    try:
        crit = (fpe(E, d), aic(E, d), aicc(E, d), bic(E, d))
    except ValueError:  # singular residual covariance (a perfect fit)
        crit = (0.0, -np.inf, -np.inf, -np.inf)
    return EstimationReport(
        method=method, search=search, focus=focus,
        fit_percent=fit_exp.mean(axis=0), fit_per_experiment=fit_exp,
        mse=float(np.sum(E**2) / n), fpe=crit[0], aic=crit[1], aicc=crit[2], bic=crit[3],
        n_params=d, iterations=int(iterations), n_fev=int(n_fev), termination=termination,
        elapsed_s=float(elapsed_s), loss_history=[float(v) for v in loss_history],
        data_name=data_name, noise_variance=E.T @ E / denom,
    )


def _fmt_vec(v: np.ndarray, fmt: str) -> str:
    v = np.atleast_1d(v)
    return format(float(v[0]), fmt) if v.size == 1 else "[" + " ".join(format(float(x), fmt)
                                                                           for x in v) + "]"


def format_summary(header_lines: Sequence[str], report: EstimationReport | None) -> str:
    """The toolbox-like display of a model: structure lines, then the estimation status."""
    lines = list(header_lines)
    lines.append("")
    lines.append("Status:")
    if report is None:
        lines.append("Created by direct construction or transformation. Not estimated.")
        return "\n".join(lines)
    lines.append(f"Termination condition: {report.termination}")
    lines.append(f"Number of iterations: {report.iterations}, "
                 f"Number of function evaluations: {report.n_fev}")
    lines.append("")
    on = f' on time domain data "{report.data_name}"' if report.data_name else ""
    lines.append(f"Estimated using {report.method} (search: {report.search}){on}.")
    focus = f" ({report.focus} focus)" if report.focus else ""
    lines.append(f"Fit to estimation data: {_fmt_vec(report.fit_percent, '.2f')}%{focus}")
    ny = np.atleast_1d(report.fit_percent).size
    if ny == 1:
        lines.append(f"FPE: {report.fpe:.4g}, MSE: {report.mse:.4g}")
    else:
        # Several outputs: the FPE is the determinant form and the MSE sums the outputs, so
        # neither compares with a single output's number; say so, and show each output's MSE.
        per = np.diag(report.noise_variance) if np.ndim(report.noise_variance) == 2 else []
        lines.append(f"FPE: {report.fpe:.4g} (determinant of the {ny}x{ny} error covariance, "
                     "det(EᵀE/N)·(1+d/N)/(1−d/N))")
        lines.append(f"MSE: {report.mse:.4g} (summed over the {ny} outputs)"
                     + (f"; noise variance per output: {_fmt_vec(per, '.4g')}"
                        if len(per) == ny else ""))
    if report.starts:
        lines.append(_starts_line(report))
    lines.append(f"Elapsed time: {report.elapsed_s:.2f} s")
    return "\n".join(lines)


def _starts_line(report: EstimationReport) -> str:
    """``Starts: 5, best: #3 (training cost ..., validation cost ...)``."""
    best = next((r for r in report.starts if r.index == report.best_start), None)
    if best is None:
        return f"Starts: {len(report.starts)}"
    what = f"training cost {best.training_cost:.4g}"
    if best.validation_cost is not None:
        what += f", validation cost {best.validation_cost:.4g}"
    failed = sum(not np.isfinite(r.training_cost) for r in report.starts)
    tail = f"; {failed} failed" if failed else ""
    return f"Starts: {len(report.starts)}, best: #{best.index} ({what}){tail}"



# --------------------------------------------------------------------------- saving (nlid format)
_REPORT_ARRAYS = ("fit_percent", "fit_per_experiment", "noise_variance")
_REPORT_FLOATS = ("mse", "fpe", "aic", "aicc", "bic", "elapsed_s")
_REPORT_INTS = ("n_params", "iterations", "n_fev")
_REPORT_STRS = ("method", "search", "focus", "termination", "data_name")


def report_to_state(report: EstimationReport | None, prefix: str,
                    arrays: dict[str, np.ndarray]) -> dict[str, Any] | None:
    """Metadata of ``report`` for a model file; its arrays go into ``arrays`` under ``prefix/``.

    Used by the models' ``_get_state`` (see :mod:`nlid.core._serialize`); :func:`report_from_state`
    reverses it exactly (float64 arrays, floats via their exact JSON repr).

    Args:
        report: the report, or None (a model that was not estimated).
        prefix: array-name prefix, e.g. ``"report"``.
        arrays: the file's array dict, filled in place.

    Returns:
        JSON-serialisable metadata (None for no report).
    """
    if report is None:
        return None
    if not isinstance(report, EstimationReport):
        raise TypeError(f"'report' must be an EstimationReport or None; got "
                        f"{type(report).__name__}")
    known = set(_REPORT_ARRAYS + _REPORT_FLOATS + _REPORT_INTS + _REPORT_STRS
                + ("loss_history", "parameter_names", "parameter_covariance", "parameter_std",
                   "starts", "best_start"))
    extra = [f.name for f in fields(report) if f.name not in known]
    if extra:  # a field added to the dataclass later must be added here too, not dropped
        raise TypeError(f"EstimationReport fields {extra} have no saving rule")
    meta: dict[str, Any] = {}
    for k in _REPORT_ARRAYS:
        arrays[f"{prefix}/{k}"] = np.asarray(getattr(report, k), dtype=float)
    arrays[f"{prefix}/loss_history"] = np.asarray(report.loss_history, dtype=float).reshape(-1)
    for k in _REPORT_FLOATS:
        meta[k] = float(getattr(report, k))
    for k in _REPORT_INTS:
        meta[k] = int(getattr(report, k))
    for k in _REPORT_STRS:
        meta[k] = str(getattr(report, k))
    meta["parameter_names"] = [str(n) for n in report.parameter_names]
    meta["has_covariance"] = report.parameter_covariance is not None
    if report.parameter_covariance is not None:
        arrays[f"{prefix}/parameter_covariance"] = np.asarray(report.parameter_covariance, float)
    meta["parameter_std"] = list(report.parameter_std)
    for i, v in enumerate(report.parameter_std.values()):
        arrays[f"{prefix}/parameter_std/{i}"] = np.asarray(v, dtype=float)
    if report.starts:  # absent for a single start: files of single fits are unchanged
        meta["starts"] = [r.to_dict() for r in report.starts]
        meta["best_start"] = None if report.best_start is None else int(report.best_start)
    return meta


def report_from_state(meta: dict[str, Any] | None, arrays: dict[str, np.ndarray],
                      prefix: str) -> EstimationReport | None:
    """Inverse of :func:`report_to_state` (``arrays`` is the file's array dict)."""
    if meta is None:
        return None

    def arr(k: str) -> np.ndarray:
        key = f"{prefix}/{k}"
        if key not in arrays:
            raise ValueError(f"the file is missing the report array {key!r}")
        return np.array(arrays[key], dtype=float)

    kw: dict[str, Any] = {k: arr(k) for k in _REPORT_ARRAYS}
    kw.update({k: float(meta[k]) for k in _REPORT_FLOATS})
    kw.update({k: int(meta[k]) for k in _REPORT_INTS})
    kw.update({k: str(meta[k]) for k in _REPORT_STRS})
    kw["loss_history"] = [float(v) for v in arr("loss_history")]
    kw["parameter_names"] = [str(n) for n in meta.get("parameter_names", [])]
    kw["parameter_covariance"] = (arr("parameter_covariance") if meta.get("has_covariance")
                                  else None)
    kw["parameter_std"] = {str(n): arr(f"parameter_std/{i}")
                           for i, n in enumerate(meta.get("parameter_std", []))}
    kw["starts"] = [StartRecord.from_dict(d) for d in meta.get("starts", [])]
    best = meta.get("best_start")
    kw["best_start"] = None if best is None else int(best)
    return EstimationReport(**kw)
