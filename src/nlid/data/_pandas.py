"""pandas interop for :class:`~nlid.IOData`: ``from_dataframe`` and ``to_dataframe``.

pandas is optional: it is imported only when one of these is called, and a clear ImportError
says how to install it. The column names become the channel names; the sample time comes from
the frame's time stamps (a ``DatetimeIndex`` or ``TimedeltaIndex``, an index or a column named
``time``, or the column given as ``time=``) when they are uniformly spaced. A frame written by
``to_dataframe`` keeps the units, name and channel roles in ``DataFrame.attrs``, so it reads back
into an equal record.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ._dataio import TIME_RTOL, _as_list, _record, _ts_from_time

if TYPE_CHECKING:  # pragma: no cover
    from ._data import IOData

__all__ = ["read_dataframe", "write_dataframe"]

# The index level that separates experiments in a frame of several (``to_dataframe`` writes it).
EXPERIMENT_LEVEL = "experiment"


def _pandas(what: str) -> Any:
    try:
        import pandas
    except ImportError:
        raise ImportError(f"{what} needs pandas, an optional dependency of nlid: "
                          "pip install pandas") from None
    return pandas


def _seconds(values: Any, pd: Any, label: str) -> tuple[np.ndarray, bool]:
    """Time stamps in seconds, and whether they are absolute (dates: the start becomes 0)."""
    if pd.api.types.is_datetime64_any_dtype(values):
        stamps = pd.DatetimeIndex(values)
        return np.asarray((stamps - stamps[0]) / pd.Timedelta(seconds=1), float), True
    if pd.api.types.is_timedelta64_dtype(values):
        return np.asarray(pd.TimedeltaIndex(values) / pd.Timedelta(seconds=1), float), False
    if pd.api.types.is_bool_dtype(values) or not pd.api.types.is_numeric_dtype(values):
        raise ValueError(f"{label} must hold numbers of seconds, dates or time differences; got "
                         f"dtype {values.dtype}")
    return np.asarray(values, dtype=float), False


def _time_of(frame: Any, time: Any, selected: set[Any], pd: Any
             ) -> tuple[float, float, str] | None:
    """``(Ts, tstart, where)`` from the frame's time stamps, or None when it has none."""
    if time is not None:
        if time not in frame.columns:
            raise ValueError(f"'time': no column {time!r} in the DataFrame; its columns are "
                             f"{list(frame.columns)}")
        if time in selected:
            raise ValueError(f"'time': the column {time!r} is also selected as a channel")
        values, label, where = frame[time], str(time), f"the time column {time!r}"
    elif isinstance(frame.index, (pd.DatetimeIndex, pd.TimedeltaIndex)):
        values, label = frame.index, "df.index"
        where = f"the DataFrame's {type(frame.index).__name__}"
    elif frame.index.name == "time":
        values, label, where = frame.index, "df.index", "the DataFrame's index 'time'"
    elif "time" in frame.columns and "time" not in selected:
        values, label, where = frame["time"], "time", "the column 'time'"
    else:
        return None
    seconds, absolute = _seconds(values, pd, where)
    Ts, t0 = _ts_from_time(seconds, label)
    return Ts, 0.0 if absolute else t0, where


def _channels(frame: Any, columns: list[Any], pd: Any) -> np.ndarray:
    """The selected columns as a float (N, n) array; non-numeric or complex ones refused."""
    for c in columns:
        col = frame[c]
        if pd.api.types.is_complex_dtype(col):
            raise ValueError(f"column {c!r} holds complex numbers; IOData takes real channels "
                             "(select the real part or the magnitude first)")
        if not (pd.api.types.is_numeric_dtype(col) or pd.api.types.is_bool_dtype(col)):
            raise ValueError(f"column {c!r} must hold numbers; got dtype {col.dtype}")
    if not columns:
        return np.zeros((len(frame), 0))
    return frame[columns].to_numpy(dtype=float, na_value=np.nan)


def _units_from(given: Sequence[str] | str | None, columns: list[Any],
                attrs: dict[str, Any]) -> Sequence[str] | str | None:
    if given is not None:
        return given
    known = attrs.get("units")
    if isinstance(known, dict):
        return [str(known.get(str(c), "")) for c in columns]
    return None


def read_dataframe(
    df: Any,
    outputs: Any = None,
    inputs: Any = None,
    Ts: float | None = None,
    *,
    time: Any = None,
    output_units: Sequence[str] | str | None = None,
    input_units: Sequence[str] | str | None = None,
    name: str | None = None,
    score_from: int | None = None,
    missing: str = "raise",
) -> dict[str, Any]:
    """Outputs and inputs from columns of a pandas DataFrame, with their names and sample time.

    Args:
        df: the frame: one row per sample. A two-level index whose first level is named
            ``"experiment"`` (as :meth:`IOData.to_dataframe` writes for several experiments)
            holds one experiment per value of that level.
        outputs: output column name(s) (default: the roles a frame written by
            ``to_dataframe`` records in ``df.attrs``).
        inputs: input column name(s), or ``None`` for a time series.
        Ts: the sample time in seconds. Without it, the time stamps give it: the column named by
            ``time``, else a ``DatetimeIndex`` / ``TimedeltaIndex``, else an index or a column
            named ``"time"`` (numbers of seconds, dates or time differences). With both, they
            must agree.
        time: the column of time stamps, if it is not found as above.
        output_units, input_units: unit strings (default: those in ``df.attrs``, else empty).
        name: the data set's name (default: ``df.attrs["name"]``, else empty).
        score_from: samples skipped by scoring (default: ``df.attrs``, else 0).
        missing: NaN handling, see :class:`~nlid.IOData` (missing cells are NaN).

    Returns:
        The record (``IOData.from_dataframe``; this reader returns IOData's keyword arguments).

    Raises:
        ImportError: pandas is not installed.
        TypeError: ``df`` is not a DataFrame.
        ValueError: unknown, duplicate or non-numeric columns; time stamps that are not
            uniformly spaced or disagree with ``Ts``; no sample time at all.

    Example:
        >>> import pandas as pd
        >>> df = pd.DataFrame({"time": [0.0, 0.5, 1.0], "u": [0.0, 1.0, 1.0],
        ...                    "y": [0.0, 0.2, 0.5]})
        >>> import nlid
        >>> d = nlid.IOData.from_dataframe(df, outputs="y", inputs="u")
        >>> d.Ts, d.output_names, d.input_names
        (0.5, ['y'], ['u'])
    """
    pd = _pandas("IOData.from_dataframe")
    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"'df' must be a pandas DataFrame; got {type(df).__name__}")
    attrs = dict(df.attrs)
    cols = list(df.columns)
    dup = sorted({str(c) for c in cols if cols.count(c) > 1})
    if dup:
        raise ValueError(f"'df' has several columns named {dup}: rename them first")
    if outputs is None and inputs is None and "outputs" in attrs:
        outputs, inputs = attrs["outputs"], attrs.get("inputs")
    out_sel, in_sel = _as_list(outputs), _as_list(inputs)
    if not out_sel:
        raise ValueError("'outputs': name at least one output column")
    for arg, sel in (("outputs", out_sel), ("inputs", in_sel)):
        unknown = [c for c in sel if c not in cols]
        if unknown:
            raise ValueError(f"{arg!r}: no column(s) {unknown} in the DataFrame; its columns "
                             f"are {cols}")
    both = [c for c in out_sel if c in in_sel]
    if both:
        raise ValueError(f"column(s) {both} are selected both as outputs and as inputs")

    if isinstance(df.index, pd.MultiIndex):
        if df.index.nlevels != 2 or df.index.names[0] != EXPERIMENT_LEVEL:
            raise ValueError(f"'df': a multi-level index must have two levels, the first named "
                             f"{EXPERIMENT_LEVEL!r}; got levels {list(df.index.names)}")
        parts = [(str(k), g.droplevel(0)) for k, g in df.groupby(level=0, sort=False)]
    else:
        parts = [(None, df)]
    selected = set(out_sel) | set(in_sel)
    found = [_time_of(g, time, selected, pd) for _, g in parts]
    ts_found = [f for f in found if f is not None]
    if ts_found and len(ts_found) != len(found):
        raise ValueError("'df': some experiments have time stamps and others do not")
    Ts_data = None
    if ts_found:
        Ts_data, _, where = ts_found[0]
        for other in ts_found[1:]:
            if abs(other[0] - Ts_data) > TIME_RTOL * Ts_data:
                raise ValueError(f"the experiments have different sample times ({Ts_data:g} s "
                                 f"and {other[0]:g} s)")
        # A frame written by to_dataframe records the exact Ts its stamps were made from.
        known = attrs.get("Ts")
        if isinstance(known, (int, float)) and abs(known - Ts_data) <= TIME_RTOL * Ts_data:
            Ts_data = float(known)
    if Ts is None:
        if Ts_data is None:
            raise ValueError("'Ts': the DataFrame has no time stamps (a DatetimeIndex or "
                             "TimedeltaIndex, or an index or column named 'time'); give the "
                             "sample time as Ts=SECONDS, or the time column as time=NAME")
        Ts = Ts_data
    elif Ts_data is not None and abs(float(Ts) - Ts_data) > TIME_RTOL * Ts_data:
        raise ValueError(f"'Ts' is {float(Ts):g} s but {where} is spaced {Ts_data:g} s: leave "
                         "Ts out, or correct it")
    tstart = [f[1] for f in found] if ts_found else 0.0
    ys = [_channels(g, out_sel, pd) for _, g in parts]
    us = [_channels(g, in_sel, pd) for _, g in parts]
    several = len(parts) > 1
    meta: dict[str, Any] = {
        "output_names": [str(c) for c in out_sel], "input_names": [str(c) for c in in_sel],
        "output_units": _units_from(output_units, out_sel, attrs),
        "input_units": _units_from(input_units, in_sel, attrs),
        "tstart": tstart if several or not ts_found else tstart[0],
        "name": str(attrs.get("name", "")) if name is None else name,
        "score_from": int(attrs.get("score_from", 0)) if score_from is None else score_from,
        "missing": missing,
    }
    if several:
        meta["experiment_names"] = [k for k, _ in parts]
    return _record(ys if several else ys[0], (us if several else us[0]) if in_sel else None,
                   Ts, **meta)


def write_dataframe(data: IOData) -> Any:
    """The record as a pandas DataFrame: one column per output, then per input.

    The index is the sampling instants in seconds (named ``"time"``); several experiments get a
    two-level index ``("experiment", "time")``. ``df.attrs`` keeps the sample time, the units,
    the name, ``score_from`` and which columns are outputs and inputs, so that
    :meth:`IOData.from_dataframe` reads the frame back into an equal record.

    Args:
        data: the record.

    Returns:
        A ``pandas.DataFrame``.

    Raises:
        ImportError: pandas is not installed.

    Example:
        >>> import nlid
        >>> d = nlid.IOData([0.0, 0.2, 0.5], [0.0, 1.0, 1.0], Ts=0.5, output_names="y",
        ...                 input_names="u")
        >>> df = d.to_dataframe()
        >>> list(df.columns), df.index.name, df.index.tolist()
        (['y', 'u'], 'time', [0.0, 0.5, 1.0])
        >>> nlid.IOData.from_dataframe(df) == d
        True
    """
    pd = _pandas("IOData.to_dataframe")
    names = data.output_names + data.input_names
    frames = []
    times = [data.time] if data.n_experiments == 1 else data.time
    for t, y, u in zip(times, data.ys, data.us, strict=True):
        values = np.hstack([y, u])
        frames.append(pd.DataFrame(values, columns=names, index=pd.Index(t, name="time")))
    if data.n_experiments == 1:
        df = frames[0]
    else:
        df = pd.concat(frames, keys=data.experiment_names, names=[EXPERIMENT_LEVEL, "time"])
    units = dict(zip(data.output_names, data.output_units, strict=True))
    units.update(zip(data.input_names, data.input_units, strict=True))
    df.attrs = {"Ts": data.Ts, "name": data.name, "units": units, "score_from": data.score_from,
                "outputs": list(data.output_names), "inputs": list(data.input_names)}
    return df
