"""Whole-record filtering with ``lax.scan``: multi-rate, missing data, several measurements.

At sample ``k`` (the order of MATLAB's Simulink multi-rate estimator blocks): every measurement due
at ``k`` corrects the estimate (in list order; a measurement with a NaN channel is skipped), then
the filter predicts to ``k+1`` with ``u(k)``. The run is pure: it starts from the filter object's
current estimate (taken as the prediction for sample 0) and leaves the object unchanged.

The runner sees a filter only through the protocols of ``_protocols``: the object's
:class:`OnlineFilter` accessors (``core``, ``core_params``, ``core_state``,
``measurement_model``, ``nu``, ``S``) and the pure :class:`FilterCore` functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from ..data._data import IOData
from ..data._metrics import fit_percent
from ..data._validation import as_float_array
from ._common import STATUS_OK, raise_status
from ._longrun import FilterSummary, is_chunk_iterator, run_summary
from ._measurement import Measurement
from ._protocols import FilterCore, OnlineFilter
from ._scan import MAX_UNROLL, compiled_run

__all__ = ["FilterResult", "FilterSummary", "run_filter", "prepare_data",
           "check_data_against_form"]


@dataclass
class FilterResult:
    """The outcome of :func:`nlid.run_filter` (NumPy arrays, one row per sample).

    Attributes:
        states: ``x(k|k)`` (N, nx); equal to ``x(k|k-1)`` at samples without a correction.
        covariances: ``P(k|k)`` (N, nx, nx).
        predicted_states: ``x(k|k-1)`` (N, nx): uses only measurements before sample ``k``.
        predicted_covariances: ``P(k|k-1)`` (N, nx, nx).
        outputs: ``h(x(k|k-1), u(k))`` (N, ny): with ``correct_every=M`` these are the 1- to
            M-step-ahead output predictions. ``None`` for a particle filter without ``h``.
        log_likelihood: ``Σ log N(y; ŷ, Pyy)`` over the corrections (for a particle filter, the
            sum of the log mean incremental weights).
        fit_percent: fit of ``outputs`` against the measured outputs (finite samples), per output.
        log_likelihoods: (N,) per-sample contributions (0 where nothing was corrected).
        corrected: (N, n_measurements) booleans: which measurements were used at each sample.
        time: (N,) sample times (``k·Ts`` from the data, or sample indices for arrays).
    """

    states: np.ndarray
    covariances: np.ndarray | None
    predicted_states: np.ndarray
    predicted_covariances: np.ndarray | None
    outputs: np.ndarray | None
    log_likelihood: float
    fit_percent: np.ndarray | None
    log_likelihoods: np.ndarray
    corrected: np.ndarray
    time: np.ndarray
    cross_covariances: np.ndarray | None = None

    def __repr__(self) -> str:
        fit = None if self.fit_percent is None else np.round(self.fit_percent, 2).tolist()
        return (f"FilterResult(N={self.states.shape[0]}, nx={self.states.shape[1]}, "
                f"log_likelihood={self.log_likelihood:.6g}, fit_percent={fit})")


def prepare_data(data: Any, nu: int | None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``[(y, u, time), ...]`` per experiment from an IOData or a ``(y, u)`` tuple."""
    if isinstance(data, IOData):
        out = []
        times = data.time if data.n_experiments > 1 else [data.time]
        for y, u, t in zip(data.ys, data.us, times, strict=True):
            y = np.asarray(y, float)
            u = np.asarray(u, float)
            u = np.zeros((len(y), 0)) if u.size == 0 else u.reshape(len(y), -1)
            out.append((y, u, np.asarray(t, float)))
        return out
    if isinstance(data, tuple) and len(data) == 2:
        y = as_float_array(data[0], "data[0] (y)")
        if y.ndim == 1:
            y = y[:, None]
        if y.ndim != 2:
            raise ValueError(f"'y' must be (N,) or (N, ny); got shape {y.shape}")
        if data[1] is None:
            u = np.zeros((y.shape[0], 0))
        else:
            u = as_float_array(data[1], "data[1] (u)")
            if u.ndim == 1:
                u = u[:, None]
            if u.ndim != 2 or u.shape[0] != y.shape[0]:
                raise ValueError(f"'u' must be (N,) or (N, nu) with N = {y.shape[0]} rows like "
                                 f"y; got shape {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("'u' must be finite (only outputs may be NaN = missing)")
        return [(y, u, np.arange(y.shape[0], dtype=float))]
    raise TypeError(
        f"'data' must be an nlid.IOData or a (y, u) tuple of arrays; got {type(data).__name__}"
    )


def check_data_against_form(filt: Any, data: Any, *, check_ts: bool = True,
                            check_names: bool = True) -> None:
    """Refuse IOData whose sample time or channel names differ from the filter's model.

    Only for filters that carry the state-space form they were built from (``filt.form``, set
    by :func:`nlid.estimator`) and only for :class:`IOData` (plain arrays carry neither). A
    hand-written form left at the default ``Ts = 1`` (no ``source`` model) is taken as having no
    sample time; a form without names is not checked for names.

    Args:
        filt: the filter.
        data: the data given to :func:`run_filter`.
        check_ts: compare the sample times.
        check_names: compare the input and output names.

    Raises:
        ValueError: a difference, naming the argument to pass to accept it.
    """
    form = getattr(filt, "form", None)
    if form is None or not isinstance(data, IOData):
        return
    ts = float(getattr(form, "Ts", 0.0) or 0.0)
    has_ts = ts > 0 and not (ts == 1.0 and getattr(form, "source", None) is None)
    if check_ts and has_ts and not np.isclose(data.Ts, ts, rtol=1e-9, atol=0):
        raise ValueError(
            f"'data' has Ts = {data.Ts:g} s but the filter's model has Ts = {ts:g} s: resample "
            "the data (nlid.resample) to the model's sample time, or pass check_ts=False to "
            "run_filter if the difference is intended")
    if not check_names:
        return
    for kind, ours in (("input", "input_names"), ("output", "output_names")):
        want = getattr(form, ours, None)
        got = list(getattr(data, ours))
        if want is None or len(want) != len(got):
            continue  # the channel counts are checked (with their own message) later
        if [str(n) for n in want] != got:
            raise ValueError(
                f"'data' {kind} names {got} differ from the filter's model's {list(want)}: "
                f"rename the channels (IOData(..., {ours}=...)) or pass check_names=False to "
                "run_filter if the data are right")


def _measurement_list(filt: OnlineFilter, correct_every: int, measurements: Any, ny_data: int
                      ) -> tuple[tuple, tuple, tuple]:
    """Static part (spec, columns, primary), noise arrays and (every, offset) per measurement.

    The rates are passed as traced integers, so changing ``correct_every`` does not recompile.
    """
    if int(correct_every) != correct_every or correct_every < 1:
        raise ValueError(f"'correct_every' must be a positive integer; got {correct_every!r}")
    if measurements is None:
        spec, noise = filt.measurement_model(None)
        if spec.ny is not None and spec.ny != ny_data:
            raise ValueError(f"The data have {ny_data} output(s) but the filter's measurement "
                             f"function gives {spec.ny}; pass measurements=[...] to use a subset")
        return ((spec, tuple(range(ny_data)), True),), (noise,), ((int(correct_every), 0),)
    if isinstance(measurements, Measurement):
        measurements = [measurements]
    measurements = list(measurements)
    if not measurements:
        raise ValueError("'measurements' must hold at least one nlid.Measurement")
    if correct_every != 1:
        raise ValueError("Give the rates in the Measurement objects ('every') when passing "
                         "'measurements'; 'correct_every' must then be left at 1")
    if filt.S is not None:
        raise ValueError("A filter with a cross-covariance S uses its own measurement function; "
                         "'measurements' is not supported together with S")
    static, noises, rates = [], [], []
    for i, m in enumerate(measurements):
        if not isinstance(m, Measurement):
            raise TypeError(f"measurements[{i}] must be an nlid.Measurement; got "
                            f"{type(m).__name__}")
        cols = tuple(range(ny_data)) if m.outputs is None else m.outputs
        if max(cols) >= ny_data:
            raise ValueError(f"measurements[{i}].outputs {cols} refer to columns beyond the data's "
                             f"{ny_data} output(s)")
        spec, noise = filt.measurement_model(m)
        if spec.ny != len(cols):
            raise ValueError(f"measurements[{i}] reads {len(cols)} column(s) but its noise/"
                             f"function has {spec.ny} output(s)")
        static.append((spec, cols, False))
        noises.append(noise)
        rates.append((m.every, m.offset))
    return tuple(static), tuple(noises), tuple(rates)


class _Plan(NamedTuple):
    """What a run compiles for: the static measurement list, the noise and rate arrays."""

    core: FilterCore
    meas_static: tuple
    mnoises: tuple
    rates: tuple
    blocked: int | None
    period: int  # every measurement's period divides it (chunk lengths are multiples of it)


def _plan(filt: OnlineFilter, correct_every: int, measurements: Any, ny: int, nu_data: int
          ) -> _Plan:
    nu = getattr(filt, "nu", None)
    if nu is not None and nu_data != nu:
        raise ValueError(f"The data have {nu_data} input(s) but the filter expects {nu}")
    meas_static, mnoises, rates = _measurement_list(filt, correct_every, measurements, ny)
    core = filt.core
    every = int(correct_every)
    # The filter's own measurement at a fixed rate: the blocked scan (compiled per rate). Not
    # for a single particle filter, whose large carried state made it slower; but for a fleet
    # of them: under vmap the per-step scan's skipped corrections (a cond on each unit's data)
    # become selects that compute the correction and resampling at every sample.
    fleet = getattr(filt, "n_units", None) is not None
    blocked = (every if measurements is None and (core.kind in ("ekf", "ukf") or fleet)
               and every <= MAX_UNROLL else None)
    period = math.lcm(*(int(e) for e, _ in rates))
    rates = tuple((jnp.asarray(e, jnp.int32), jnp.asarray(o, jnp.int32)) for e, o in rates)
    return _Plan(core, meas_static, mnoises, rates, blocked, period)


def _axes(filt: OnlineFilter, measurements: Any, args: tuple) -> tuple:
    """``vmap`` axes of ``(params, mnoises, rates, st0, Y, U, args)`` for a batch of records.

    A fleet (an object with ``n_units``) batches its parameters, states, own measurement noise
    and per-unit function arguments (``unit_args``); the experiments of one filter share them.
    """
    fleet = getattr(filt, "n_units", None) is not None
    pa = 0 if fleet else None
    n_meas = 1 if measurements is None else len(measurements)
    ma = (pa,) if measurements is None else (None,) * n_meas
    n_unit_args = len(filt.unit_args) if fleet else 0
    aa = (0,) * n_unit_args + (None,) * len(args)
    return (pa, ma, None, pa, 0, 0, aa)


def _all_args(filt: OnlineFilter, args: tuple) -> tuple:
    return tuple(getattr(filt, "unit_args", ())) + tuple(args)


def _result(core: FilterCore, outs: list, y: np.ndarray, t: np.ndarray, keep_cov: bool,
            keep_cross: bool, where: str = "") -> FilterResult:
    """The :class:`FilterResult` of one record from the scan's outputs (checks the status)."""
    xp, Pp, xc, Pc, yhat, ll, status, flags = outs[:8]
    bad = np.flatnonzero(status != STATUS_OK)
    if bad.size:
        k = int(bad[0])
        raise_status(int(status[k]), f"{where} at sample {k} (time {t[k]:g})")
    fit = None
    if core.has_output and yhat.shape == y.shape:
        ok = np.all(np.isfinite(y), axis=1)
        if ok.sum() > 1:
            with np.errstate(divide="ignore", invalid="ignore"):
                fit = fit_percent(y[ok], yhat[ok])
    return FilterResult(
        states=xc, covariances=Pc if keep_cov else None, predicted_states=xp,
        predicted_covariances=Pp if keep_cov else None,
        outputs=yhat if core.has_output else None, log_likelihood=float(ll.sum()),
        fit_percent=fit, log_likelihoods=ll, corrected=flags.astype(bool), time=t,
        cross_covariances=outs[8] if keep_cross else None,
    )


def _run_one(filt: OnlineFilter, y: np.ndarray, u: np.ndarray, t: np.ndarray, correct_every: int,
             measurements: Any, args: tuple, keep_cross: bool, keep_cov: bool = True
             ) -> FilterResult:
    """One experiment's run (the work of :func:`run_filter` and the smoother's forward pass).

    Args:
        filt: the filter; only its :class:`OnlineFilter` accessors are used.
        y, u, t: the experiment's outputs (N, ny), inputs (N, nu) and sample times (N,).
        correct_every, measurements, args: as for :func:`run_filter`.
        keep_cross: also return the prediction cross-covariances (for the RTS smoother).
        keep_cov: keep the covariance histories.

    Returns:
        The :class:`FilterResult`.

    Raises:
        ValueError: the data do not fit the filter or its measurements.
        NotPositiveDefiniteError, FilterDivergedError: a step failed (names the first sample).
    """
    pl = _plan(filt, correct_every, measurements, y.shape[1], u.shape[1])
    fn = compiled_run(pl.core, pl.meas_static, keep_cross, keep_cov, pl.blocked, None)
    outs = fn(filt.core_params, pl.mnoises, pl.rates, filt.core_state, jnp.asarray(y),
              jnp.asarray(u), tuple(args))
    return _result(pl.core, [np.asarray(o) for o in outs], y, t, keep_cov, keep_cross)


def _stack(recs: list, pad: bool) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The records as (B, N, ny) and (B, N, nu) arrays, shorter ones padded (NaN outputs)."""
    lengths = [r[0].shape[0] for r in recs]
    n = max(lengths)
    if not pad and len(set(lengths)) > 1:
        raise ValueError(f"The records have unequal lengths {lengths[:8]}"
                         f"{' ...' if len(lengths) > 8 else ''}; pass pad=True to pad the shorter "
                         "ones with missing outputs (the padded samples are not returned)")
    shapes = {(r[0].shape[1], r[1].shape[1]) for r in recs}
    if len(shapes) > 1:
        raise ValueError(f"The records differ in their numbers of outputs/inputs: {sorted(shapes)}")
    Y = np.full((len(recs), n, recs[0][0].shape[1]), np.nan)
    U = np.empty((len(recs), n, recs[0][1].shape[1]))
    for b, (y, u, _) in enumerate(recs):
        k = y.shape[0]
        Y[b, :k] = y
        U[b, :k] = u
        U[b, k:] = u[-1] if k and u.shape[1] else 0.0  # finite inputs through the padding
    return Y, U, lengths


def _run_batch(filt: OnlineFilter, recs: list, correct_every: int, measurements: Any,
               args: tuple, keep_cov: bool, pad: bool, stacked: tuple | None = None
               ) -> list[FilterResult]:
    """Several records in one ``vmap``-ed compiled run (experiments of one IOData or a fleet)."""
    if stacked is None:
        Y, U, lengths = _stack(recs, pad)
        times = [r[2] for r in recs]
    else:
        Y, U = stacked
        lengths = [Y.shape[1]] * Y.shape[0]
        times = [np.arange(Y.shape[1], dtype=float)] * Y.shape[0]
    pl = _plan(filt, correct_every, measurements, Y.shape[2], U.shape[2])
    fn = compiled_run(pl.core, pl.meas_static, False, keep_cov, pl.blocked,
                      _axes(filt, measurements, args))
    outs = fn(filt.core_params, pl.mnoises, pl.rates, filt.core_state, jnp.asarray(Y),
              jnp.asarray(U), _all_args(filt, args))
    outs = [np.asarray(o) for o in outs]
    fleet = getattr(filt, "n_units", None) is not None
    return [_result(pl.core, [o[b, :n] for o in outs], Y[b, :n], times[b], keep_cov, False,
                    f" in {'unit' if fleet else 'experiment'} {b}")
            for b, n in enumerate(lengths)]


_STORES = ("all", "states", "none")


def _store_option(store: str | None, store_covariances: bool) -> str:
    if store is None:
        return "all" if store_covariances else "states"
    if store not in _STORES:
        raise ValueError(f"'store' must be one of {_STORES}; got {store!r}")
    if not store_covariances and store == "all":
        raise ValueError("store='all' keeps the covariances but store_covariances=False was "
                         "passed: give only one of them (store='states' drops the covariances)")
    return store


def run_filter(
    filt: OnlineFilter,
    data: Any,
    correct_every: int = 1,
    *,
    measurements: Any = None,
    args: tuple = (),
    store: str | None = None,
    store_covariances: bool = True,
    pad: bool = True,
    chunk_size: int = 8192,
    check_ts: bool = True,
    check_names: bool = True,
) -> FilterResult | FilterSummary | list[FilterResult] | list[FilterSummary]:
    """Run a filter over a whole record (compiled ``lax.scan``), multi-rate.

    At sample ``k``: correct with ``y(k)`` if ``k`` is a multiple of ``correct_every`` (skipped
    where the measurement has NaN), then predict to ``k+1`` with ``u(k)``. The run starts from the
    filter's current estimate (as the prediction for sample 0) and does not change the filter.

    Several records (the experiments of one IOData, or the units of a filter fleet made by
    :func:`nlid.estimator` from a list of forms) run as one ``vmap``-ed compiled computation.

    Args:
        filt: an :class:`ExtendedKalmanFilter`, :class:`UnscentedKalmanFilter`,
            :class:`ParticleFilter` or :class:`FilterFleet`.
        data: an :class:`nlid.IOData` (several experiments give a list of results, each run
            from the filter's current estimate) or a ``(y, u)`` tuple of arrays (``u`` may be
            ``None`` for a time series). For a fleet: one record per unit, as a list of IOData
            or ``(y, u)`` tuples, an IOData with one experiment per unit, or a ``(Y, U)`` tuple
            of (units, N, ny) and (units, N, nu) arrays. With ``store="none"`` also an iterator
            of ``(y, u)`` chunks (any lengths; ``(units, n, ny)`` chunks for a fleet), so that a
            record that does not fit in memory can be filtered.
        correct_every: correction period ``M`` in samples (``M = 10``: the outputs are the 1- to
            10-step-ahead predictions).
        measurements: instead of the filter's own measurement function, a list of
            :class:`nlid.Measurement` objects, each with its own function, noise, columns and
            rate (``correct_every`` must then stay 1).
        args: extra arguments passed to every call of ``f`` and ``h`` (constant over the run).
        store: ``"all"`` (default: state and covariance histories), ``"states"`` (no
            covariance histories: the covariance fields are ``None``) or ``"none"``: only a
            :class:`FilterSummary` (fit, MSE, log-likelihood, last state and covariance),
            computed over chunks of ``chunk_size`` samples so that the memory used does not
            grow with the record length.
        store_covariances: ``False`` is the older spelling of ``store="states"``.
        pad: records of unequal lengths are padded with missing outputs to the longest (the
            padded samples are dropped from the results); ``False`` refuses them.
        chunk_size: samples per compiled chunk with ``store="none"`` (rounded up to a multiple
            of every correction period).
        check_ts: for a filter made by :func:`nlid.estimator` and IOData, refuse data whose
            sample time differs from the model's (``False``: run anyway, "I know").
        check_names: likewise for data whose input or output names differ from the model's.

    Returns:
        A :class:`FilterResult` (or a list of them, one per experiment or unit); with
        ``store="none"`` a :class:`FilterSummary` (or a list of them).

    Raises:
        ValueError: the data's sample time or channel names differ from the model's (see
            ``check_ts``, ``check_names``), the data do not fit the filter, records of unequal
            lengths with ``pad=False``, or a fleet given a different number of records.
        NotPositiveDefiniteError: an innovation covariance was not positive definite (the
            message names the first such sample, and the experiment or unit).
        FilterDivergedError: the estimate became NaN/inf (names the first sample).

    Example:
        >>> import numpy as np, nlid
        >>> from scipy.signal import lfilter
        >>> rng = np.random.default_rng(0)
        >>> u = rng.normal(size=200)
        >>> d = nlid.IOData(lfilter([0, 0.5], [1, -0.7], u) + 0.01 * rng.normal(size=200), u, 0.1)
        >>> res = nlid.run_filter(nlid.estimator(nlid.arx(d, (1, 1, 1)).state_space()), d,
        ...                       correct_every=5)  # EKF: 1- to 5-step-ahead predictions
        >>> res.states.shape, bool(res.fit_percent[0] > 95)
        ((200, 1), True)
    """
    store = _store_option(store, store_covariances)
    keep_cov = store == "all"
    fleet = getattr(filt, "n_units", None) is not None
    args = tuple(args)
    if store == "none" and is_chunk_iterator(data):
        pl = _plan_for_stream(filt, correct_every, measurements)
        return run_summary(pl, filt, iter(data), _axes(filt, measurements, args) if fleet
                           else None, _all_args(filt, args), chunk_size, fleet)
    if fleet:
        recs, stacked = _fleet_records(filt, data)
    else:
        check_data_against_form(filt, data, check_ts=check_ts, check_names=check_names)
        recs, stacked = prepare_data(data, getattr(filt, "nu", None)), None
    single = (not fleet and len(recs) == 1
              and not (isinstance(data, IOData) and data.n_experiments > 1))
    if store == "none":
        return _summaries(filt, recs, stacked, correct_every, measurements, args, chunk_size,
                          single, pad)
    if single:
        return _run_one(filt, *recs[0], correct_every, measurements, args, False, keep_cov)
    return _run_batch(filt, recs, correct_every, measurements, args, keep_cov, pad, stacked)


def _plan_for_stream(filt: OnlineFilter, correct_every: int, measurements: Any) -> Any:
    """The plan of a chunk stream, made once its first chunk shows the channel counts."""
    def make(ny: int, nu: int) -> _Plan:
        return _plan(filt, correct_every, measurements, ny, nu)

    return make


def _summaries(filt: OnlineFilter, recs: list, stacked: tuple | None, correct_every: int,
               measurements: Any, args: tuple, chunk_size: int, single: bool, pad: bool
               ) -> FilterSummary | list[FilterSummary]:
    """``store="none"`` over in-memory records: chunked, records of equal length batched."""
    fleet = getattr(filt, "n_units", None) is not None
    make = _plan_for_stream(filt, correct_every, measurements)
    if single:
        y, u, _ = recs[0]
        return run_summary(make, filt, iter([(y, u)]), None, args, chunk_size, False)
    if stacked is not None:
        Y, U = stacked
        return run_summary(make, filt, iter([(Y, U)]), _axes(filt, measurements, args),
                           _all_args(filt, args), chunk_size, fleet)
    lengths = [r[0].shape[0] for r in recs]
    if not pad and len(set(lengths)) > 1:
        _stack(recs, pad)  # raises the unequal-lengths error
    out: list[Any] = [None] * len(recs)
    # Each group of equal lengths is one batched run, so that every record's final state is
    # taken at its own last sample.
    for n in sorted(set(lengths)):
        idx = [i for i, k in enumerate(lengths) if k == n]
        Y, U, _ = _stack([recs[i] for i in idx], True)
        sub = filt.subset(idx) if fleet else filt
        res = run_summary(_plan_for_stream(sub, correct_every, measurements), sub,
                          iter([(Y, U)]), _axes(sub, measurements, args),
                          _all_args(sub, args), chunk_size, True, index=idx,
                          label="unit" if fleet else "experiment")
        for i, r in zip(idx, res, strict=True):
            out[i] = r
    return out


def _fleet_records(fleet: Any, data: Any) -> tuple[list, tuple | None]:
    """A fleet's data as per-unit records, or as stacked (units, N, ·) arrays when given so."""
    n = fleet.n_units
    if isinstance(data, tuple) and len(data) == 2 and np.ndim(data[0]) == 3:
        Y = as_float_array(data[0], "data[0] (Y)")
        U = (np.zeros(Y.shape[:2] + (0,)) if data[1] is None
             else as_float_array(data[1], "data[1] (U)"))
        if U.ndim == 2:
            U = U[..., None]
        if U.ndim != 3 or U.shape[:2] != Y.shape[:2]:
            raise ValueError(f"'U' must have shape {Y.shape[:2]} + (nu,) like Y (units, N, ny); "
                             f"got {U.shape}")
        if not np.all(np.isfinite(U)):
            raise ValueError("'U' must be finite (only outputs may be NaN = missing)")
        if Y.shape[0] != n:
            raise ValueError(f"'data' has records for {Y.shape[0]} units; the fleet has {n}")
        return [], (Y, U)
    if isinstance(data, IOData):
        recs = prepare_data(data, fleet.nu)
    elif isinstance(data, (list, tuple)):
        recs = []
        for i, d in enumerate(data):
            r = prepare_data(d, fleet.nu)
            if len(r) != 1:
                raise ValueError(f"data[{i}] has {len(r)} experiments; give one record per unit")
            recs += r
    else:
        raise TypeError("'data' for a fleet must be a list of per-unit records (IOData or "
                        "(y, u) tuples), an IOData with one experiment per unit, or a (Y, U) "
                        f"tuple of (units, N, ·) arrays; got {type(data).__name__}")
    if len(recs) != n:
        raise ValueError(f"'data' has {len(recs)} record(s); the fleet has {n} units (one "
                         "record per unit)")
    return recs, None
