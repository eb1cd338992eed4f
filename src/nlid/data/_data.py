"""Input/output data: :class:`IOData` and :func:`merge`.

Behaviour follows MATLAB's ``iddata``: outputs and inputs sampled at a common, uniform sample time,
channel names and units, several experiments (records that are not contiguous in time) in one
object. Every operation works per experiment.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from . import _dataio, _pandas, _plotting, _resample
from ._validation import as_float_array, check_names, check_positive, nonfinite_positions

__all__ = ["IOData", "merge", "Normalizer"]

Missing = Literal["raise", "keep", "interpolate", "drop"]
NORMALISED_UNIT = "normalised"  # the unit of every channel of normalize()'s output


def _as_records(x: Any, name: str, *, single_row_ok: bool = False) -> list[np.ndarray]:
    """One (N, n) float64 array per experiment.

    A list (or tuple) of arrays is several experiments; a plain nested list of numbers such as
    ``[[1, 2], [3, 4]]`` is one (N, n) record. A tuple of equally long 1-D arrays is one record
    whose columns are the channels (``(y1, y2)``).
    """
    plain_nested = isinstance(x, (list, tuple)) and all(
        isinstance(xi, (list, tuple)) and all(np.isscalar(v) for v in xi) for xi in x
    )
    if (
        isinstance(x, (list, tuple))
        and len(x) > 0
        and not plain_nested
        and not np.isscalar(x[0])
        and np.ndim(x[0]) >= 1
    ):
        # A list of arrays is several experiments.
        arrs = [as_float_array(xi, f"{name}[{i}]") for i, xi in enumerate(x)]
        if all(a.ndim == 1 for a in arrs) and len({a.shape for a in arrs}) == 1 and not isinstance(
            x, list
        ):
            arrs = [np.stack(arrs, axis=1)]
    else:
        arrs = [as_float_array(x, name)]
    out = []
    for i, a in enumerate(arrs):
        label = name if len(arrs) == 1 else f"{name}[{i}]"
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2:
            raise ValueError(f"{label!r} must be (N,) or (N, channels); got shape {a.shape}")
        if a.shape[0] == 1 and a.shape[1] > 1 and not single_row_ok:
            raise ValueError(
                f"{label!r} has shape {a.shape}: one sample of {a.shape[1]} channels. The array "
                f"looks transposed (samples must be rows): pass {name}.T, or a 1-D array for "
                "one channel")
        out.append(np.array(a, dtype=np.float64, copy=True))
    return out


def _fill_missing(a: np.ndarray, label: str) -> np.ndarray:
    """Linear interpolation in time over NaN/inf samples, channel by channel."""
    a = a.copy()
    t = np.arange(a.shape[0])
    for j in range(a.shape[1]):
        bad = ~np.isfinite(a[:, j])
        if bad.all():
            raise ValueError(f"{label!r}: channel {j} has no finite sample to interpolate from")
        if bad.any():
            a[bad, j] = np.interp(t[bad], t[~bad], a[~bad, j])
    return a


class IOData:
    """Uniformly sampled input/output data with one or several experiments.

    Args:
        y: outputs, (N, ny) or (N,); a list of arrays for several experiments.
        u: inputs, (N, nu) or (N,), matching ``y``; ``None`` for a time series.
        Ts: sample time in seconds (positive).
        output_names, input_names: channel names (default ``y1..``, ``u1..``).
        output_units, input_units: unit strings (default empty).
        tstart: time of the first sample (a number, or one per experiment).
        name: the data set's name (used in legends and reports).
        experiment_names: one name per experiment (default ``Exp1..``).
        score_from: number of initial samples of every experiment that benchmark scoring skips
            (the transient of an unknown initial state; default 0). Kept through slicing (shifted
            by the slice start), merging (the largest value), resampling (rescaled) and saving.
        missing: what to do with NaN/inf samples: ``"raise"`` (default: an error listing the
            positions), ``"keep"`` (keep them; estimators treat a NaN output as a missing
            measurement), ``"interpolate"`` (linear in time, per channel; a gap at either end
            takes the nearest finite value) or ``"drop"`` (remove the affected samples; this breaks
            the uniform time grid, so use it only where that is acceptable).

    Attributes:
        y, u: arrays, or lists of arrays for multi-experiment data.
        Ts, N, ny, nu, time, output_names, input_names, output_units, input_units, name,
        experiment_names, n_experiments, score_from.

    Example:
        >>> import numpy as np, nlid
        >>> d = nlid.IOData(np.arange(5.0), np.ones(5), Ts=0.5, output_names="speed",
        ...                 input_names="torque", output_units="rad/s")
        >>> d
        IOData(N=5, Ts=0.5, outputs=['speed'], inputs=['torque'])
        >>> d.time.tolist()
        [0.0, 0.5, 1.0, 1.5, 2.0]
        >>> print(d)
        Time domain data set with 5 samples.
        Sample time: 0.5 seconds
        <BLANKLINE>
        Outputs             Unit (if specified)
           speed            rad/s
        <BLANKLINE>
        Inputs              Unit (if specified)
           torque
    """

    __slots__ = ("_y", "_u", "_Ts", "_tstart", "output_names", "input_names", "output_units",
                 "input_units", "name", "experiment_names", "score_from")

    def __init__(
        self,
        y: Any,
        u: Any = None,
        Ts: float = 1.0,
        *,
        output_names: Sequence[str] | str | None = None,
        input_names: Sequence[str] | str | None = None,
        output_units: Sequence[str] | str | None = None,
        input_units: Sequence[str] | str | None = None,
        tstart: float | Sequence[float] = 0.0,
        name: str = "",
        experiment_names: Sequence[str] | None = None,
        score_from: int = 0,
        missing: Missing = "raise",
        _single_row_ok: bool = False,
    ) -> None:
        # _single_row_ok (private): records made by nlid itself (a one-sample slice) may be a
        # single row of several channels; from a user that shape means transposed arrays.
        ys = _as_records(y, "y", single_row_ok=_single_row_ok)
        ne = len(ys)
        if u is None:
            us = [np.zeros((yi.shape[0], 0)) for yi in ys]
        else:
            us = _as_records(u, "u", single_row_ok=_single_row_ok)
            if len(us) != ne:
                raise ValueError(
                    f"'u' must have one record per experiment of 'y' ({ne}); got {len(us)}"
                )
        for i, (yi, ui) in enumerate(zip(ys, us, strict=True)):
            if yi.shape[0] != ui.shape[0]:
                where = "" if ne == 1 else f" in experiment {i}"
                raise ValueError(
                    f"'y' and 'u' must have the same number of samples{where}; "
                    f"got {yi.shape[0]} and {ui.shape[0]}"
                )
            if yi.shape[0] == 0:
                raise ValueError(f"experiment {i} holds no samples")
        ny = {yi.shape[1] for yi in ys}
        nu = {ui.shape[1] for ui in us}
        if len(ny) != 1 or len(nu) != 1:
            raise ValueError(
                "every experiment must have the same channels; got output counts "
                f"{[yi.shape[1] for yi in ys]} and input counts {[ui.shape[1] for ui in us]}"
            )
        if missing not in ("raise", "keep", "interpolate", "drop"):
            raise ValueError(
                "'missing' must be 'raise', 'keep', 'interpolate' or 'drop'; " f"got {missing!r}"
            )
        for i in range(ne):
            for arr_name, arr in (("y", ys[i]), ("u", us[i])):
                if np.all(np.isfinite(arr)):
                    continue
                label = arr_name if ne == 1 else f"{arr_name}[{i}]"
                if missing == "raise":
                    raise ValueError(
                        f"{label!r} holds {nonfinite_positions(arr)} (sample, channel); "
                        "pass missing='interpolate', 'drop' or 'keep' to handle them explicitly"
                    )
                if missing == "interpolate":
                    arr = _fill_missing(arr, label)
                    if arr_name == "y":
                        ys[i] = arr
                    else:
                        us[i] = arr
                elif missing == "keep" and arr_name == "u":
                    raise ValueError(
                        f"{label!r} holds {nonfinite_positions(arr)}; missing inputs cannot be "
                        "kept (a model needs every input); use 'interpolate' or 'drop'"
                    )
            if missing == "drop":
                ok = np.all(np.isfinite(ys[i]), axis=1) & np.all(np.isfinite(us[i]), axis=1)
                ys[i], us[i] = ys[i][ok], us[i][ok]
                if ys[i].shape[0] == 0:
                    raise ValueError(f"experiment {i} has no finite sample left after dropping")
        self._y = ys
        self._u = us
        self._Ts = check_positive(Ts, "Ts")
        ts = as_float_array(tstart, "tstart")
        if ts.ndim > 1 or (ts.ndim == 1 and ts.size != ne):
            raise ValueError(
                f"'tstart' must be a number or one number per experiment ({ne}); got {tstart!r}"
            )
        ts = np.broadcast_to(ts, (ne,)).astype(float)
        if not np.all(np.isfinite(ts)):
            raise ValueError(f"'tstart' must be finite; got {tstart!r}")
        self._tstart = [float(t) for t in ts]
        self.output_names = check_names(output_names, ys[0].shape[1], "y", "output_names")
        self.input_names = check_names(input_names, us[0].shape[1], "u", "input_names")
        clash = set(self.output_names) & set(self.input_names)
        if clash:
            raise ValueError(f"output and input names must differ; both hold {sorted(clash)}")
        self.output_units = _units(output_units, self.ny, "output_units")
        self.input_units = _units(input_units, self.nu, "input_units")
        self.name = str(name)
        self.experiment_names = check_names(experiment_names, ne, "Exp", "experiment_names")
        if (
            isinstance(score_from, bool)
            or not isinstance(score_from, (int, np.integer))
            or score_from < 0
        ):
            raise ValueError(f"'score_from' must be a non-negative integer; got {score_from!r}")
        self.score_from = int(score_from)

    # ------------------------------------------------------------------ basic properties
    @property
    def n_experiments(self) -> int:
        """Number of experiments."""
        return len(self._y)

    @property
    def y(self) -> np.ndarray | list[np.ndarray]:
        """Outputs (N, ny), or a list of them for multi-experiment data."""
        return self._y[0] if self.n_experiments == 1 else list(self._y)

    @property
    def u(self) -> np.ndarray | list[np.ndarray]:
        """Inputs (N, nu), or a list of them for multi-experiment data."""
        return self._u[0] if self.n_experiments == 1 else list(self._u)

    @property
    def ys(self) -> list[np.ndarray]:
        """Outputs as a list with one array per experiment (always a list)."""
        return list(self._y)

    @property
    def us(self) -> list[np.ndarray]:
        """Inputs as a list with one array per experiment (always a list)."""
        return list(self._u)

    @property
    def Ts(self) -> float:
        """Sample time in seconds."""
        return self._Ts

    @property
    def tstart(self) -> float | list[float]:
        """Time of the first sample (a list for multi-experiment data)."""
        return self._tstart[0] if self.n_experiments == 1 else list(self._tstart)

    @property
    def N(self) -> int | list[int]:
        """Number of samples (a list for multi-experiment data)."""
        n = [yi.shape[0] for yi in self._y]
        return n[0] if len(n) == 1 else n

    @property
    def n_samples(self) -> int:
        """Total number of samples over all experiments."""
        return int(sum(yi.shape[0] for yi in self._y))

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self._y[0].shape[1]

    @property
    def nu(self) -> int:
        """Number of inputs (0 for a time series)."""
        return self._u[0].shape[1]

    @property
    def time(self) -> np.ndarray | list[np.ndarray]:
        """Sampling instants ``tstart + k Ts`` (a list for multi-experiment data)."""
        t = [t0 + self._Ts * np.arange(yi.shape[0]) for t0, yi in zip(self._tstart, self._y,
                                                                      strict=True)]
        return t[0] if len(t) == 1 else t

    # ------------------------------------------------------------------ construction helpers
    def _replace(self, ys: list[np.ndarray], us: list[np.ndarray], **kw: Any) -> IOData:
        """A new IOData with the same metadata and new records (validated again)."""
        meta = dict(
            Ts=self._Ts,
            output_names=self.output_names,
            input_names=self.input_names,
            output_units=self.output_units,
            input_units=self.input_units,
            tstart=self._tstart,
            name=self.name,
            experiment_names=self.experiment_names,
            score_from=self.score_from,
            missing="keep" if any(not np.all(np.isfinite(y)) for y in ys) else "raise",
            _single_row_ok=True,
        )
        meta.update(kw)
        return IOData(ys if len(ys) > 1 else ys[0], us if len(us) > 1 else us[0], **meta)

    def copy(self) -> IOData:
        """A deep copy."""
        return self._replace([y.copy() for y in self._y], [u.copy() for u in self._u])

    def experiment(self, i: int | str | Sequence[int | str]) -> IOData:
        """Select one or several experiments by index or name."""
        idx = i if isinstance(i, (list, tuple)) else [i]
        pos = []
        for k in idx:
            if isinstance(k, str):
                if k not in self.experiment_names:
                    raise ValueError(
                        f"'i': unknown experiment {k!r}; available: {self.experiment_names}"
                    )
                pos.append(self.experiment_names.index(k))
            else:
                kk = int(k)
                if not -self.n_experiments <= kk < self.n_experiments:
                    raise IndexError(
                        f"'i': experiment index {k} out of range for {self.n_experiments} "
                        "experiment(s)"
                    )
                pos.append(kk % self.n_experiments)
        return self._replace(
            [self._y[p] for p in pos],
            [self._u[p] for p in pos],
            tstart=[self._tstart[p] for p in pos],
            experiment_names=[self.experiment_names[p] for p in pos],
        )

    def experiments(self) -> list[IOData]:
        """The experiments as a list of single-experiment IOData."""
        return [self.experiment(i) for i in range(self.n_experiments)]

    def _channel_index(self, sel: Any, names: list[str], kind: str) -> list[int]:
        if sel is None or (isinstance(sel, slice) and sel == slice(None)):
            return list(range(len(names)))
        if isinstance(sel, slice):
            return list(range(len(names)))[sel]
        items = [sel] if isinstance(sel, (str, int, np.integer)) else list(sel)
        out = []
        for s in items:
            if isinstance(s, str):
                if s not in names:
                    raise ValueError(f"unknown {kind} channel {s!r}; available: {names}")
                out.append(names.index(s))
            else:
                k = int(s)
                if not -len(names) <= k < len(names):
                    raise IndexError(f"{kind} channel index {k} out of range ({len(names)})")
                out.append(k % len(names))
        return out

    def select(self, outputs: Any = None, inputs: Any = None) -> IOData:
        """Channel selection by name or index; ``None`` keeps all, ``[]`` keeps none.

        Args:
            outputs: output channel(s) to keep.
            inputs: input channel(s) to keep.

        Returns:
            IOData with the selected channels, in the given order.
        """
        oi = self._channel_index(outputs, self.output_names, "output")
        ii = self._channel_index(inputs, self.input_names, "input")
        if not oi:
            raise ValueError("'outputs': at least one output channel must be selected")
        return self._replace(
            [y[:, oi] for y in self._y],
            [u[:, ii] for u in self._u],
            output_names=[self.output_names[k] for k in oi],
            input_names=[self.input_names[k] for k in ii],
            output_units=[self.output_units[k] for k in oi],
            input_units=[self.input_units[k] for k in ii],
        )

    def __getitem__(self, key: Any) -> IOData:
        """``d[samples]`` or ``d[samples, outputs, inputs]`` (as iddata); per experiment."""
        if not isinstance(key, tuple):
            key = (key,)
        if len(key) > 3:
            raise IndexError("IOData takes at most three indices: samples, outputs, inputs")
        samples = key[0]
        d = self
        if len(key) > 1:
            d = d.select(key[1], key[2] if len(key) > 2 else None)
        if isinstance(samples, (int, np.integer)):
            samples = slice(int(samples), int(samples) + 1 if int(samples) != -1 else None)
        if isinstance(samples, slice):
            if samples.step is not None and samples.step <= 0:
                raise ValueError(f"sample slice step must be positive; got {samples.step}")
            ys, us, t0, sf = [], [], [], [0]
            for y, u, ts in zip(d._y, d._u, d._tstart, strict=True):
                start, _, step = samples.indices(y.shape[0])
                ys.append(y[samples])
                us.append(u[samples])
                t0.append(ts + start * d._Ts)
                # Samples still inside the scoring transient after the cut (in new samples).
                sf.append(max(0, math.ceil((d.score_from - start) / step)))
                if ys[-1].shape[0] == 0:
                    raise IndexError(f"sample slice {samples} selects no samples of {y.shape[0]}")
            Ts = d._Ts * (samples.step or 1)
            return d._replace(ys, us, tstart=t0, Ts=Ts, score_from=max(sf))
        idx = np.asarray(samples)
        if idx.dtype == bool or idx.ndim != 1:
            raise IndexError("samples must be a slice or an int; use select() for channels")
        step = np.diff(idx)
        if idx.size == 0 or (idx.size > 1 and not np.all(step == step[0])) or np.any(step <= 0):
            raise IndexError("sample indices must be increasing and uniformly spaced")
        if idx[0] < 0 <= idx[-1]:
            raise IndexError("sample indices must be all non-negative or all negative")
        stop = int(idx[-1]) + 1
        s = slice(int(idx[0]), None if stop == 0 else stop, int(step[0]) if idx.size > 1 else 1)
        return d[s]

    # ------------------------------------------------------------------ transforms
    def detrend(self, order: int = 0) -> IOData:
        """Remove the mean (``order=0``) or a straight line (``order=1``) per experiment/channel."""
        if order not in (0, 1):
            raise ValueError(f"'order' must be 0 (mean) or 1 (linear trend); got {order!r}")

        def dt(a: np.ndarray) -> np.ndarray:
            if a.shape[1] == 0:
                return a
            if order == 0:
                return a - np.nanmean(a, axis=0)
            t = np.arange(a.shape[0], dtype=float)
            A = np.stack([np.ones_like(t), t], axis=1)
            out = np.empty_like(a)
            for j in range(a.shape[1]):
                ok = np.isfinite(a[:, j])
                coef, *_ = np.linalg.lstsq(A[ok], a[ok, j], rcond=None)
                out[:, j] = a[:, j] - A @ coef
            return out

        return self._replace([dt(y) for y in self._y], [dt(u) for u in self._u])

    def normalize(self, method: Literal["std", "range"] = "std") -> tuple[IOData, Normalizer]:
        """Centre and scale every channel with statistics pooled over all experiments.

        Args:
            method: ``"std"`` (mean and standard deviation) or ``"range"`` (mid-range and half
                range).

        Returns:
            ``(normalised_data, normalizer)``; ``normalizer.inverse(...)`` undoes it. The
            normalised channels' units are ``"normalised"`` (``inverse`` restores the physical
            ones).
        """
        nz = Normalizer.fit(self, method=method)
        return nz.apply(self), nz

    def with_records(self, y: Any, u: Any = None, **meta: Any) -> IOData:
        """A new IOData with this one's metadata and the given records."""
        ys = _as_records(y, "y")
        us = _as_records(u, "u") if u is not None else [np.zeros((a.shape[0], 0)) for a in ys]
        return self._replace(ys, us, **meta)

    # Resampling, files and plots live in their own modules; the methods are those functions
    # (``d.resample(1, 10)`` is ``nlid.resample(d, 1, 10)``), so signatures and docs are shared.
    # The readers return IOData's keyword arguments (they sit below this class in the package).
    resample = _resample.resample

    @classmethod
    @functools.wraps(_dataio.read_csv)
    def from_csv(cls, *args: Any, **kwargs: Any) -> IOData:
        return cls(**_dataio.read_csv(*args, **kwargs))

    @classmethod
    @functools.wraps(_dataio.read_mat)
    def from_mat(cls, *args: Any, **kwargs: Any) -> IOData:
        return cls(**_dataio.read_mat(*args, **kwargs))

    @classmethod
    @functools.wraps(_dataio.read_npz)
    def from_npz(cls, *args: Any, **kwargs: Any) -> IOData:
        return cls(**_dataio.read_npz(*args, **kwargs))

    @classmethod
    @functools.wraps(_pandas.read_dataframe)
    def from_dataframe(cls, *args: Any, **kwargs: Any) -> IOData:
        return cls(**_pandas.read_dataframe(*args, **kwargs))

    to_dataframe = _pandas.write_dataframe
    to_csv = _dataio.write_csv
    to_mat = _dataio.write_mat
    to_npz = _dataio.write_npz
    plot = _plotting.plot_data

    def __repr__(self) -> str:
        """One line: samples, sample time, channel names and name (``str`` gives the table)."""
        n = self.N if self.n_experiments == 1 else list(self.N)
        items = [f"N={n}", f"Ts={self.Ts:g}", f"outputs={short_names(self.output_names)}",
                 f"inputs={short_names(self.input_names)}"]
        if self.name:
            items.append(f"name={self.name!r}")
        return f"IOData({', '.join(items)})"

    def __str__(self) -> str:
        """The display of ``print(data)``: experiments, sample time, channels with units."""
        ne = self.n_experiments
        lines = []
        if ne == 1:
            lines.append(f"Time domain data set with {self.N} samples.")
        else:
            lines.append(f"Time domain data set containing {ne} experiments.")
            for en, n in zip(self.experiment_names, self.N, strict=True):
                lines.append(f"   {en:<16s}{n} samples")
        lines.append(f"Sample time: {self.Ts:g} seconds")
        if self.name:
            lines.append(f"Name: {self.name}")
        if self.score_from:
            lines.append(f"Scoring skips the first {self.score_from} samples")
        width = max([len(s) for s in self.output_names + self.input_names] + [16]) + 4

        def block(title: str, names: list[str], units: list[str]) -> None:
            lines.append("")
            lines.append(f"{title:<{width}s}Unit (if specified)")
            for n, un in zip(names, units, strict=True):
                lines.append(f"   {n:<{width - 3}s}{un}")

        block("Outputs", self.output_names, self.output_units)
        if self.nu:
            block("Inputs", self.input_names, self.input_units)
        return "\n".join(lines)

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        """Refuse ``np.asarray(data)``: an IOData holds outputs and inputs, not one array.

        Raises:
            TypeError: always; use ``data.y`` / ``data.u`` (lists for several experiments).
        """
        raise TypeError("an nlid.IOData is not one array: use data.y (outputs) or data.u "
                        "(inputs), or data.ys / data.us for one array per experiment")

    def __len__(self) -> int:
        return self.n_samples

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, IOData):
            return NotImplemented
        same = (
            self.n_experiments == other.n_experiments
            and self.Ts == other.Ts
            and self._tstart == other._tstart
            and self.output_names == other.output_names
            and self.input_names == other.input_names
            and self.output_units == other.output_units
            and self.input_units == other.input_units
            and self.name == other.name
            and self.experiment_names == other.experiment_names
            and self.score_from == other.score_from
        )
        return same and all(
            np.array_equal(a, b, equal_nan=True) for a, b in zip(self._y + self._u,
                                                                  other._y + other._u, strict=True)
        )

    __hash__ = None  # type: ignore[assignment]


def short_names(names: Sequence[str], keep: int = 4) -> str:
    """Channel names for a one-line repr: the first and the last ones when there are many.

    Example:
        >>> short_names(["a", "b"]), short_names([f"x{i}" for i in range(1, 16)])
        ("['a', 'b']", "['x1', 'x2', 'x3', ..., 'x15'] (15)")
    """
    if len(names) <= keep:
        return repr(list(names))
    shown = [repr(n) for n in names[: keep - 1]] + ["...", repr(names[-1])]
    return f"[{', '.join(shown)}] ({len(names)})"


def _units(units: Sequence[str] | str | None, n: int, arg: str) -> list[str]:
    """Unit strings, one per channel (default empty); units may repeat."""
    if units is None:
        return [""] * n
    lst = [units] if isinstance(units, str) else [str(s) for s in units]
    if len(lst) != n:
        raise ValueError(f"{arg!r} must give {n} unit(s); got {len(lst)}: {lst}")
    return lst


def merge(*data: IOData, name: str | None = None) -> IOData:
    """Combine data sets into one multi-experiment IOData (as iddata's ``merge``).

    Args:
        *data: IOData with the same sample time and channels (names, units); each may itself
            hold several experiments.
        name: name of the result (default: the first set's name).

    Returns:
        IOData whose experiments are all experiments of the arguments, in order; its
        ``score_from`` is the largest of the arguments'.
    """
    if not data:
        raise ValueError("merge() needs at least one IOData")
    for i, d in enumerate(data):
        if not isinstance(d, IOData):
            raise TypeError(f"merge() argument {i} must be IOData; got {type(d).__name__}")
    first = data[0]
    for i, d in enumerate(data[1:], start=1):
        if d.Ts != first.Ts:
            raise ValueError(f"merge(): data set {i} has Ts = {d.Ts:g}, the first {first.Ts:g}")
        if d.output_names != first.output_names or d.input_names != first.input_names:
            raise ValueError(
                f"merge(): data set {i} has channels {d.output_names} / {d.input_names}, the "
                f"first {first.output_names} / {first.input_names}"
            )
        if d.output_units != first.output_units or d.input_units != first.input_units:
            raise ValueError(
                f"merge(): data set {i} has units {d.output_units} / {d.input_units}, the "
                f"first {first.output_units} / {first.input_units}"
            )
    ys = [y for d in data for y in d._y]
    us = [u for d in data for u in d._u]
    t0 = [t for d in data for t in d._tstart]
    names = [f"Exp{i + 1}" for i in range(len(ys))]
    given = [en for d in data for en in d.experiment_names]
    if len(set(given)) == len(given):
        names = given
    return first._replace(ys, us, tstart=t0, experiment_names=names,
                          name=first.name if name is None else name,
                          score_from=max(d.score_from for d in data))


@dataclass(frozen=True, eq=False)
class Normalizer:
    """Per-channel centre and scale, remembered so models can undo them.

    ``apply`` maps raw to normalised data, ``inverse`` maps back; ``apply_outputs`` /
    ``inverse_outputs`` / ``apply_inputs`` / ``inverse_inputs`` work on plain arrays.
    """

    y_center: np.ndarray
    y_scale: np.ndarray
    u_center: np.ndarray
    u_scale: np.ndarray
    output_units: tuple[str, ...] | None = None
    input_units: tuple[str, ...] | None = None

    @classmethod
    def fit(cls, data: IOData, method: Literal["std", "range"] = "std") -> Normalizer:
        """Statistics pooled over every experiment of ``data``."""
        if method not in ("std", "range"):
            raise ValueError(f"'method' must be 'std' or 'range'; got {method!r}")
        y = np.concatenate(data.ys, axis=0)
        u = np.concatenate(data.us, axis=0)

        def stats(a: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
            if method == "std":
                c, s = np.nanmean(a, axis=0), np.nanstd(a, axis=0)
            else:
                lo, hi = np.nanmin(a, axis=0), np.nanmax(a, axis=0)
                c, s = (lo + hi) / 2, (hi - lo) / 2
            if np.any(s == 0):
                bad = [n for n, z in zip(getattr(data, f"{kind}_names"), s == 0, strict=True) if z]
                raise ValueError(f"cannot normalise constant {kind} channel(s) {bad}")
            return c, s

        yc, ysc = stats(y, "output")
        uc, usc = stats(u, "input") if u.shape[1] else (np.zeros(0), np.ones(0))
        return cls(yc, ysc, uc, usc, tuple(data.output_units), tuple(data.input_units))

    def apply_outputs(self, y: Any) -> np.ndarray:
        return (np.asarray(y, float) - self.y_center) / self.y_scale

    def inverse_outputs(self, y: Any) -> np.ndarray:
        return np.asarray(y, float) * self.y_scale + self.y_center

    def apply_inputs(self, u: Any) -> np.ndarray:
        return (np.asarray(u, float) - self.u_center) / self.u_scale

    def inverse_inputs(self, u: Any) -> np.ndarray:
        return np.asarray(u, float) * self.u_scale + self.u_center

    def apply(self, data: IOData) -> IOData:
        """Normalise ``data`` (every experiment).

        Args:
            data: raw data with the channels the normaliser was fitted on.

        Returns:
            The normalised data; every channel's unit becomes ``"normalised"`` (the physical
            units no longer apply).
        """
        return data._replace([self.apply_outputs(y) for y in data._y],
                             [self.apply_inputs(u) for u in data._u],
                             output_units=[NORMALISED_UNIT] * data.ny,
                             input_units=[NORMALISED_UNIT] * data.nu)

    def inverse(self, data: IOData) -> IOData:
        """Undo :meth:`apply`.

        Args:
            data: normalised data.

        Returns:
            The data in physical units, with the units of the data the normaliser was fitted on
            (where the data were labelled ``"normalised"``, or unlabelled).
        """
        def units(now: list[str], saved: tuple[str, ...] | None) -> list[str]:
            if saved is None or len(saved) != len(now):
                return ["" if v == NORMALISED_UNIT else v for v in now]
            return [s if v in (NORMALISED_UNIT, "") else v for v, s in zip(now, saved,
                                                                             strict=True)]

        return data._replace([self.inverse_outputs(y) for y in data._y],
                             [self.inverse_inputs(u) for u in data._u],
                             output_units=units(data.output_units, self.output_units),
                             input_units=units(data.input_units, self.input_units))
