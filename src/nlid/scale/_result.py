"""The table a sweep returns: one row per grid point, models kept as nlid file bytes."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..core._serialize import load_bytes
from ._grid import RESULT_COLUMNS

__all__ = ["SweepRow", "SweepResult", "METRICS"]

# metric -> whether larger is better (fits) or smaller (errors and information criteria)
METRICS: dict[str, bool] = {"fit_percent": True, "validation_fit_percent": True, "mse": False,
                            "fpe": False, "aic": False, "bic": False}


@dataclass(frozen=True)
class SweepRow:
    """One grid point of a sweep and what its fit gave.

    Attributes:
        index: position of the point in the grid.
        point: the keyword arguments ``fit`` was called with.
        fit_percent: fit to the estimation data from the model's report (mean over the outputs).
        validation_fit_percent: simulation fit on the validation data (``nlid.compare``, initial
            state estimated; mean over experiments and outputs); NaN without validation data.
        mse, fpe, aic, bic: the report's mean squared error, final prediction error and Akaike /
            Bayesian information criteria of the estimation residuals.
        n_params: number of estimated parameters (None when the model has no report).
        time_s: wall time of the ``fit`` call on its worker.
        error: ``"ExceptionType: message"`` when the point failed, else ``""``.
        traceback: the full traceback of the failure (not shown in tables).
        model_bytes: the model in the nlid file format (None when the point failed).
    """

    index: int
    point: dict[str, Any]
    fit_percent: float = math.nan
    validation_fit_percent: float = math.nan
    mse: float = math.nan
    fpe: float = math.nan
    aic: float = math.nan
    bic: float = math.nan
    n_params: int | None = None
    time_s: float = math.nan
    error: str = ""
    traceback: str = field(default="", repr=False)
    model_bytes: bytes | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        """Whether the point produced a model without error."""
        return not self.error and self.model_bytes is not None

    def load_model(self, *, allow_functions: bool | Sequence[str] = False) -> Any:
        """The point's model, read from its nlid bytes.

        Args:
            allow_functions: as for :func:`nlid.load` (models naming user functions).

        Returns:
            The identified model.

        Raises:
            ValueError: the point produced no model (its ``error`` says why).
        """
        if self.model_bytes is None:
            raise ValueError(f"grid point {self.index} {self.point!r} produced no model: "
                             f"{self.error or 'no result'}")
        return load_bytes(self.model_bytes, allow_functions=allow_functions)


class _LazyModels(Sequence):
    """The models of a sweep, each read from its bytes on first access (None for failures)."""

    def __init__(self, rows: Sequence[SweepRow], allow_functions: bool | Sequence[str]):
        self._rows = rows
        self._allow = allow_functions
        self._cache: dict[int, Any] = {}

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        row = self._rows[i]
        if row.model_bytes is None:
            return None
        if row.index not in self._cache:
            self._cache[row.index] = row.load_model(allow_functions=self._allow)
        return self._cache[row.index]


def _fmt(v: Any, spec: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and math.isnan(v):
        return "-"
    return format(v, spec)


def _short(v: Any, width: int) -> str:
    s = str(v)
    return s if len(s) <= width else s[: width - 1] + "…"


class SweepResult:
    """The outcome of :func:`nlid.sweep`: one :class:`SweepRow` per grid point, in grid order.

    Attributes:
        rows: the rows, in grid order.
        models: the models, read lazily from their nlid bytes (None where a point failed).
        n_workers: how many Dask workers ran the sweep (1 for ``client="serial"``).
        wall_s: wall time of the whole sweep (cluster start and stop included).
    """

    def __init__(self, rows: Sequence[SweepRow], *, n_workers: int, wall_s: float,
                 allow_functions: bool | Sequence[str] = False):
        self.rows = list(rows)
        self.n_workers = int(n_workers)
        self.wall_s = float(wall_s)
        self.models = _LazyModels(self.rows, allow_functions)

    def __len__(self) -> int:
        return len(self.rows)

    def __iter__(self) -> Iterator[SweepRow]:
        return iter(self.rows)

    def __getitem__(self, i: int) -> SweepRow:
        return self.rows[i]

    @property
    def failed(self) -> list[SweepRow]:
        """The rows whose point raised (or produced no model)."""
        return [r for r in self.rows if not r.ok]

    @property
    def grid_keys(self) -> list[str]:
        """The grid keys, in first-seen order."""
        out: dict[str, None] = {}
        for r in self.rows:
            out.update(dict.fromkeys(r.point))
        return list(out)

    def _default_metric(self) -> str:
        if any(r.ok and math.isfinite(r.validation_fit_percent) for r in self.rows):
            return "validation_fit_percent"
        return "aic"

    def best(self, metric: str | None = None) -> SweepRow:
        """The best successful row by ``metric``.

        Args:
            metric: ``"fit_percent"`` or ``"validation_fit_percent"`` (largest wins), ``"mse"``,
                ``"fpe"``, ``"aic"`` or ``"bic"`` (smallest wins). Default: the validation fit
                when the sweep had validation data, else ``"aic"`` (the estimation fit alone
                always favours the largest model).

        Returns:
            The row; ``row.load_model()`` or ``result.models[row.index]`` is its model.

        Raises:
            ValueError: an unknown metric, or no point has a value of it.
        """
        metric = self._default_metric() if metric is None else metric
        if metric not in METRICS:
            raise ValueError(f"'metric' must be one of {', '.join(METRICS)}; got {metric!r}")
        cand = [r for r in self.rows if r.ok and not math.isnan(getattr(r, metric))]
        if not cand:
            why = (f"; {len(self.failed)} of {len(self.rows)} points failed, the first with "
                   f"{self.failed[0].error}" if self.failed else "")
            raise ValueError(f"no grid point has a value of {metric!r}{why}")
        sign = 1.0 if METRICS[metric] else -1.0
        # Ties go to the earlier grid point, so the choice does not depend on completion order.
        return max(cand, key=lambda r: (sign * getattr(r, metric), -r.index))

    def best_model(self, metric: str | None = None) -> Any:
        """The model of :meth:`best` (``metric`` as there)."""
        return self.models[self.best(metric).index]

    def to_pandas(self) -> Any:
        """The table as a ``pandas.DataFrame``: the grid keys, then the result columns.

        Returns:
            One row per grid point, indexed by the point's position in the grid.

        Raises:
            ImportError: pandas is not installed.
        """
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("SweepResult.to_pandas needs pandas, which is not installed "
                              "(pip install pandas); the rows are in result.rows") from None
        keys = self.grid_keys
        records = []
        for r in self.rows:
            rec = {k: r.point.get(k) for k in keys}
            rec.update({c: getattr(r, c) for c in RESULT_COLUMNS})
            records.append(rec)
        return pd.DataFrame.from_records(records, index=[r.index for r in self.rows],
                                         columns=keys + list(RESULT_COLUMNS))

    def __str__(self) -> str:
        keys = self.grid_keys
        n_ok = sum(r.ok for r in self.rows)
        head = (f"sweep of {len(self.rows)} point(s) on {self.n_workers} worker(s): {n_ok} "
                f"succeeded, {len(self.rows) - n_ok} failed, {self.wall_s:.1f} s")
        cols = ["#", *keys, "fit %", "val fit %", "MSE", "FPE", "AIC", "BIC", "time s", "error"]
        body = []
        for r in self.rows:
            body.append([str(r.index), *(_short(r.point.get(k, ""), 16) for k in keys),
                         _fmt(r.fit_percent, ".2f"), _fmt(r.validation_fit_percent, ".2f"),
                         _fmt(r.mse, ".4g"), _fmt(r.fpe, ".4g"), _fmt(r.aic, ".1f"),
                         _fmt(r.bic, ".1f"), _fmt(r.time_s, ".1f"), _short(r.error, 48)])
        widths = [max(len(c), *(len(b[j]) for b in body)) for j, c in enumerate(cols)]
        def line(cells: list[str]) -> str:
            # numbers right-aligned; the error text (last column) left-aligned
            out = [c.rjust(w) for c, w in zip(cells[:-1], widths, strict=False)]
            return "  ".join(out + [cells[-1]]).rstrip()

        lines = [head, line(cols)] + [line(b) for b in body]
        if n_ok:
            metric = self._default_metric()
            lines.append(f"best by {metric}: point {self.best(metric).index}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (f"SweepResult({len(self.rows)} points, {len(self.failed)} failed, "
                f"n_workers={self.n_workers}, wall_s={self.wall_s:.3g})")
