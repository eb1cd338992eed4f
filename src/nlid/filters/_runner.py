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

from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..data._data import IOData
from ..data._metrics import fit_percent
from ..data._validation import as_float_array
from ._common import STATUS_OK, cached_jit, raise_status, zero_info
from ._measurement import Measurement
from ._protocols import FilterCore, OnlineFilter

__all__ = ["FilterResult", "run_filter", "prepare_data", "check_data_against_form"]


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


def _scan_impl(core: FilterCore, meas_static: tuple, keep_cross: bool, keep_cov: bool, params: Any,
               mnoises: tuple,
               rates: tuple, st0: Any, Y: jax.Array, U: jax.Array, args: tuple
               ) -> tuple[Any, ...]:
    """The whole-record run (jitted): see the module docstring for the order of operations."""
    ny_primary = meas_static[0][0].ny or Y.shape[1]

    def body(st: Any, inp: tuple) -> tuple[Any, tuple]:
        u, y, k = inp
        xp, Pp = core.moments(st)
        yhat = core.output(params, st, u, args) if core.has_output else jnp.zeros(0)
        ll = jnp.zeros(())
        status = jnp.zeros((), jnp.int32)
        g = jnp.zeros(())
        yc = jnp.zeros(ny_primary)
        flags = []
        for (spec, cols, primary), mnoise, (every, offset) in zip(meas_static, mnoises, rates,
                                                                   strict=True):
            yj = y[jnp.asarray(cols)]
            due = (k % every == offset) & jnp.all(jnp.isfinite(yj))
            ysafe = jnp.where(due, yj, 0.0)

            def do(s: Any, spec: Any = spec, mnoise: Any = mnoise, ysafe: Any = ysafe) -> Any:
                return core.correct(params, s, ysafe, u, args, spec, mnoise)

            st, info = jax.lax.cond(due, do, lambda s, do=do: (s, zero_info(lambda t: do(t)[1], s)),
                                    st)
            ll = ll + info.loglik
            status = status | info.status
            flags.append(due)
            if primary and core.correlated:
                g = due.astype(jnp.float64)
                yc = ysafe
        # Moments after the corrections (without one st is unchanged and these equal xp, Pp);
        # the covariances are left to dead-code elimination when they are not stored.
        xc, Pc = core.moments(st)
        if not keep_cov:
            Pp = Pc = jnp.zeros((0, 0))
        st, cross, status_p = core.predict(params, st, u, args, yc, g)
        out = (xp, Pp, xc, Pc, yhat, ll, status | status_p, jnp.stack(flags))
        if keep_cross:
            out = out + (cross,)
        return st, out

    ks = jnp.arange(Y.shape[0])
    _, outs = jax.lax.scan(body, st0, (U, Y, ks))
    return outs


# Largest correction period run by the blocked scan (its body holds ``every`` predicts, so its
# compile time grows with it); longer periods use the per-step scan.
_MAX_UNROLL = 16


def _blocked_scan_impl(core: FilterCore, spec: Any, keep_cross: bool, keep_cov: bool, every: int,
                       params: Any, mnoise: Any, st0: Any, Y: jax.Array, U: jax.Array,
                       args: tuple) -> tuple[Any, ...]:
    """The whole-record run for the filter's own measurement every ``every``-th sample (jitted).

    Same order of operations and results as :func:`_scan_impl`, arranged as a scan over blocks
    of ``every`` samples: one (conditional) correction and predict, then ``every − 1`` plain
    predicts unrolled in the same loop body. On CPU the per-step cost of a 10-state Kalman
    filter is mostly fixed overhead (loop iteration, ``cond``, rate test); this removes it from
    the steps without a measurement (measured: 10–25 % faster EKF/UKF runs at ``every = 10``;
    an inner ``lax.scan`` instead of the unrolled predicts was slower than the flat scan). The
    record is padded to whole blocks (NaN outputs: no corrections) and the padded steps are
    dropped. The results are bitwise those of :func:`_scan_impl` for the EKF; the UKF's differ
    by rounding (XLA fuses the two programs differently, and the α = 1e-3 weights amplify it:
    ~1e-8 on the 14-state benchmark model, tested).
    """
    n, ny = Y.shape
    nb = -(-n // every)
    pad = nb * every - n
    if pad:
        Y = jnp.concatenate([Y, jnp.full((pad, ny), jnp.nan, Y.dtype)])
        U = jnp.concatenate([U, jnp.zeros((pad, U.shape[1]), U.dtype)])
    Yb = Y[::every]
    Ub = U.reshape(nb, every, U.shape[1])
    ny_primary = spec.ny or ny
    yc0 = jnp.zeros(ny_primary)
    g0 = jnp.zeros(())
    no_cov = jnp.zeros((0, 0))
    # The loop stores the predicted moments once per sample and the corrected ones once per
    # block (they coincide at the samples without a measurement); the full corrected arrays are
    # assembled after the loop (measured: EKF 226k -> 249k steps/s on the 14-state benchmark).

    def moments(st: Any) -> tuple[jax.Array, jax.Array]:
        x, P = core.moments(st)
        return x, (P if keep_cov else no_cov)

    def output(st: Any, u: jax.Array) -> jax.Array:
        return core.output(params, st, u, args) if core.has_output else jnp.zeros(0)

    def inner(st: Any, u: jax.Array) -> tuple[Any, tuple]:
        xp, Pp = moments(st)
        yhat = output(st, u)
        st, cross, status = core.predict(params, st, u, args, yc0, g0)
        out = (xp, Pp, yhat, jnp.zeros(()), status, jnp.zeros((1,), bool))
        return st, (out + (cross,) if keep_cross else out)

    def do(s: Any, ysafe: jax.Array, u: jax.Array) -> Any:
        return core.correct(params, s, ysafe, u, args, spec, mnoise)

    def outer(st: Any, inp: tuple) -> tuple[Any, tuple]:
        ub, y = inp
        u = ub[0]
        xp, Pp = moments(st)
        yhat = output(st, u)
        due = jnp.all(jnp.isfinite(y))
        ysafe = jnp.where(due, y, 0.0)
        st, info = jax.lax.cond(
            due, lambda s: do(s, ysafe, u),
            lambda s: (s, zero_info(lambda t: do(t, ysafe, u)[1], s)), st)
        # Without a correction st is unchanged, so these equal (xp, Pp).
        xc, Pc = moments(st)
        if core.correlated:
            g, yc = due.astype(jnp.float64), ysafe
        else:
            g, yc = g0, yc0
        st, cross, status_p = core.predict(params, st, u, args, yc, g)
        out0 = (xp, Pp, yhat, info.loglik, info.status | status_p, due[None])
        if keep_cross:
            out0 = out0 + (cross,)
        outs = [out0]
        for j in range(1, every):
            st, o = inner(st, ub[j])
            outs.append(o)
        return st, (tuple(jnp.stack(z) for z in zip(*outs, strict=True)), (xc, Pc))

    _, (outs, (xc0, pc0)) = jax.lax.scan(outer, st0, (Ub, Yb))
    xp_b, pp_b = outs[0], outs[1]
    xc_b = xp_b.at[:, 0].set(xc0)
    pc_b = pp_b.at[:, 0].set(pc0) if keep_cov else pp_b
    full = (xp_b, pp_b, xc_b, pc_b) + tuple(outs[2:])
    return tuple(o.reshape((nb * every,) + o.shape[2:])[:n] for o in full)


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
    nu = getattr(filt, "nu", None)
    if nu is not None and u.shape[1] != nu:
        raise ValueError(f"The data have {u.shape[1]} input(s) but the filter expects {nu}")
    meas_static, mnoises, rates = _measurement_list(filt, correct_every, measurements,
                                                    y.shape[1])
    core = filt.core
    every = int(correct_every)
    if measurements is None and core.kind in ("ekf", "ukf") and every <= _MAX_UNROLL:
        # The filter's own measurement at a fixed rate: the blocked scan (compiled per rate).
        # Not for the particle filter, whose large carried state made it slower.
        spec = meas_static[0][0]
        fn = cached_jit((core, "blocked", spec, keep_cross, keep_cov, every),
                        lambda: partial(_blocked_scan_impl, core, spec, keep_cross, keep_cov,
                                        every))
        outs = fn(filt.core_params, mnoises[0], filt.core_state, jnp.asarray(y), jnp.asarray(u),
                  tuple(args))
    else:
        rates = tuple((jnp.asarray(e, jnp.int32), jnp.asarray(o, jnp.int32)) for e, o in rates)
        fn = cached_jit((core, "scan", meas_static, keep_cross, keep_cov),
                        lambda: partial(_scan_impl, core, meas_static, keep_cross, keep_cov))
        outs = fn(filt.core_params, mnoises, rates, filt.core_state, jnp.asarray(y), jnp.asarray(u),
                  tuple(args))
    outs = [np.asarray(o) for o in outs]
    xp, Pp, xc, Pc, yhat, ll, status, flags = outs[:8]
    bad = np.flatnonzero(status != STATUS_OK)
    if bad.size:
        k = int(bad[0])
        raise_status(int(status[k]), f" at sample {k} (time {t[k]:g})")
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


def run_filter(
    filt: OnlineFilter,
    data: Any,
    correct_every: int = 1,
    *,
    measurements: Any = None,
    args: tuple = (),
    store_covariances: bool = True,
    check_ts: bool = True,
    check_names: bool = True,
) -> FilterResult | list[FilterResult]:
    """Run a filter over a whole record (compiled ``lax.scan``), multi-rate.

    At sample ``k``: correct with ``y(k)`` if ``k`` is a multiple of ``correct_every`` (skipped
    where the measurement has NaN), then predict to ``k+1`` with ``u(k)``. The run starts from the
    filter's current estimate (as the prediction for sample 0) and does not change the filter.

    Args:
        filt: an :class:`ExtendedKalmanFilter`, :class:`UnscentedKalmanFilter` or
            :class:`ParticleFilter`.
        data: an :class:`nlid.IOData` (several experiments give a list of results, each run
            from the filter's current estimate) or a ``(y, u)`` tuple of arrays (``u`` may be
            ``None`` for a time series).
        correct_every: correction period ``M`` in samples (``M = 10``: the outputs are the 1- to
            10-step-ahead predictions).
        measurements: instead of the filter's own measurement function, a list of
            :class:`nlid.Measurement` objects, each with its own function, noise, columns and
            rate (``correct_every`` must then stay 1).
        args: extra arguments passed to every call of ``f`` and ``h`` (constant over the run).
        store_covariances: keep the (N, nx, nx) covariance histories (default). ``False``
            saves memory on long records; the covariance fields are then ``None``.
        check_ts: for a filter made by :func:`nlid.estimator` and IOData, refuse data whose
            sample time differs from the model's (``False``: run anyway, "I know").
        check_names: likewise for data whose input or output names differ from the model's.

    Returns:
        A :class:`FilterResult` (or a list of them, one per experiment).

    Raises:
        ValueError: the data's sample time or channel names differ from the model's (see
            ``check_ts``, ``check_names``), or the data do not fit the filter.
        NotPositiveDefiniteError: an innovation covariance was not positive definite (the
            message names the first such sample).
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
    check_data_against_form(filt, data, check_ts=check_ts, check_names=check_names)
    recs = prepare_data(data, getattr(filt, "nu", None))
    res = [_run_one(filt, y, u, t, correct_every, measurements, tuple(args), False,
                    bool(store_covariances))
           for y, u, t in recs]
    return res[0] if len(res) == 1 and not (isinstance(data, IOData)
                                            and data.n_experiments > 1) else res
