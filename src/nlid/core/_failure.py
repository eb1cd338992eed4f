"""How an estimation that fails says so: :class:`EstimationError` and :class:`EstimationWarning`.

Every estimator checks its start and its result in the same way.

* **Before iterating** the criterion at the start values must be finite. A simulation that
  overflows or turns NaN from the start values ends with an :class:`EstimationError` naming the
  first bad sample: a search started there has nothing to follow (the Gauss-Newton model of an
  infinite cost has a "zero" gradient relative to it, and the search would stop at once, claiming a
  stationary point).
* **After the search** :func:`review_estimate` looks at the estimated model's output on the
  estimation data. Non-finite there (the simulation diverges), a fit far below 0 % (the model is
  worse than a constant output), a finding of the family (an unstable linear block) or a final
  criterion clearly above the start's (searches that are not monotone, such as Adam) give an
  :class:`EstimationWarning`, and the same sentence ends ``report.termination``. The model is
  still returned, so that it can be inspected; a criterion that is non-finite at the end leaves no
  usable model and raises :class:`EstimationError` instead (in the estimator that can reach it).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._report import EstimationReport

__all__ = ["EstimationError", "EstimationWarning", "ResidualLayout", "START_HINT",
           "FIT_FLOOR", "COST_MARGIN", "review_estimate"]

START_HINT = "choose other initial parameter values or bounds"

# A fit below this (percent) means ‖y − ŷ‖ > 2 ‖y − mean(y)‖: the model's error is more than
# twice that of a constant output equal to the data's mean. No search ends there on purpose.
FIT_FLOOR = -100.0
# A final criterion above COST_MARGIN times the start's: the search made the model worse.
COST_MARGIN = 1.1
# An output whose largest deviation from the data's mean exceeds this many times the data's own
# largest deviation has left the data's range: said explicitly, because it names the cause.
_GROWTH = 10.0


class EstimationError(ValueError):
    """The estimation cannot start, or ended without a usable model.

    Raised when the criterion is non-finite at the start values (the simulation or prediction
    from them overflows or becomes NaN; the message names the first sample) or becomes non-finite
    during the search. A ``ValueError``: the start values are an input of the estimation.
    """


class EstimationWarning(UserWarning):
    """The estimation returned a model that is probably unusable.

    Its simulation (or prediction) diverges on the estimation data, its fit is far below 0 %, the
    search ended with a criterion above the start's, or the family found another defect (an
    unstable linear block). The same text ends ``model.report.termination``.
    """


@dataclass(frozen=True)
class ResidualLayout:
    """What a residual vector is, for the messages of a failed estimation.

    The residuals of the experiments follow one another; experiment ``e`` contributes
    ``rows[e]`` samples of ``ny`` outputs (sample-major), its first residual row being sample
    ``first`` of the record (e.g. the largest lag of a nonlinear ARX model). Residuals past them
    (regularisation rows) are named by index.

    Attributes:
        rows: residual rows per experiment.
        ny: outputs per row.
        first: sample number of each experiment's first residual row.
        subject: what the residuals are the error of, e.g. ``"the simulation"``.
        hint: what the user can do, ending the message.
    """

    rows: tuple[int, ...]
    ny: int = 1
    first: int = 0
    subject: str = "the model output"
    hint: str = START_HINT

    def where(self, index: int) -> str:
        """The sample (and experiment, output) of residual ``index``, in words."""
        i = int(index)
        for e, n in enumerate(self.rows):
            if i < n * self.ny:
                text = f"sample {i // self.ny + self.first}"
                if len(self.rows) > 1:
                    text += f" of experiment {e}"
                if self.ny > 1:
                    text += f", output {i % self.ny}"
                return text
            i -= n * self.ny
        return f"residual {int(index)}"


def _first_nonfinite(ys: Sequence[np.ndarray], yhats: Sequence[np.ndarray], skip: int
                     ) -> tuple[int, int] | None:
    """(experiment, sample) of the first non-finite model output at a measured sample."""
    for e, (y, yh) in enumerate(zip(ys, yhats, strict=True)):
        y = np.asarray(y, float).reshape(len(y), -1)
        yh = np.asarray(yh, float).reshape(len(yh), -1)
        bad = np.all(np.isfinite(y), axis=1) & ~np.all(np.isfinite(yh), axis=1)
        bad[:skip] = False
        if bad.any():
            return e, int(np.argmax(bad))
    return None


def _growth(ys: Sequence[np.ndarray], yhats: Sequence[np.ndarray], skip: int
            ) -> tuple[float, float]:
    """Largest |ŷ − mean(y)| and its ratio to the largest |y − mean(y)| (measured samples)."""
    y_all = np.concatenate([np.asarray(y, float).reshape(len(y), -1)[skip:] for y in ys])
    yh_all = np.concatenate([np.asarray(yh, float).reshape(len(yh), -1)[skip:] for yh in yhats])
    ok = np.all(np.isfinite(y_all), axis=1)
    y_all, yh_all = y_all[ok], yh_all[ok]
    if y_all.size == 0:
        return 0.0, 0.0
    c = y_all.mean(axis=0)
    spread = float(np.max(np.abs(y_all - c)))
    peak = float(np.max(np.abs(yh_all - c)))
    return peak, (peak / spread if spread > 0 else np.inf)


def review_estimate(
    report: EstimationReport,
    ys: Sequence[np.ndarray],
    yhats: Sequence[np.ndarray],
    *,
    skip: int = 0,
    hint: str = START_HINT,
    findings: Sequence[str] = (),
    start_cost: float | None = None,
    final_cost: float | None = None,
    cost_name: str = "criterion",
    stacklevel: int = 3,
) -> bool:
    """Warn, and say so in ``report.termination``, when the estimated model is probably unusable.

    Args:
        report: the estimation report (its ``termination`` is extended in place).
        ys, yhats: per experiment, the measured outputs and the model outputs the report scores
            (simulation or one-step prediction, as ``report.focus`` says).
        skip: initial samples of each experiment that are not scored.
        hint: what the user can do, ending the warning.
        findings: defects the family found itself (e.g. an unstable linear block), each a
            clause such as ``"the linear block is unstable (pole at |z| = 1.05)"``.
        start_cost, final_cost: the search criterion at the start and at the end; a final value
            above ``COST_MARGIN`` times the start's is a finding.
        cost_name: what the criterion is called in the warning.
        stacklevel: passed to :func:`warnings.warn` (the caller of the estimator).

    Returns:
        True if an :class:`EstimationWarning` was issued.
    """
    output = "one-step prediction" if report.focus == "prediction" else "simulation"
    problems: list[str] = []
    bad = _first_nonfinite(ys, yhats, skip)
    if bad is not None:
        e, k = bad
        of = f" of experiment {e}" if len(ys) > 1 else ""
        problems.append(f"the {output} of the estimated model diverges on the estimation data "
                        f"(non-finite at sample {k}{of})")
    else:
        fit = float(np.min(report.fit_percent))
        if not fit >= FIT_FLOOR:
            text = (f"the estimated model fits the estimation data at {fit:.4g} %, far worse "
                    "than a constant output (0 %)")
            peak, ratio = _growth(ys, yhats, skip)
            if ratio > _GROWTH:
                text += (f"; its {output} reaches {peak:.3g}, {ratio:.3g} times the largest "
                         "deviation of the data from their mean (an unstable model, or a search "
                         "that diverged)")
            problems.append(text)
    problems.extend(findings)
    if start_cost is not None and final_cost is not None \
            and final_cost > COST_MARGIN * start_cost:
        problems.append(f"the final {cost_name} ({final_cost:.4g}) is above the start's "
                        f"({start_cost:.4g})")
    if not problems:
        return False
    text = "; ".join(problems) + f": {hint}"
    report.termination = f"{report.termination} Warning: {text[0].upper()}{text[1:]}."
    warnings.warn(f"{report.method.lower()}: {text}", EstimationWarning, stacklevel=stacklevel)
    return True
