"""Hammerstein-Wiener models: ``nlhw`` and :class:`HammersteinWiener`.

Structure (single input, single output)::

    w(t) = f(u(t))                  static input nonlinearity
    z(t) = B(q)/F(q) w(t)           linear output-error block (F monic, nk input delays)
    y(t) = h(z(t)) + e(t)           static output nonlinearity

Estimation (``nlhw``):

1. the input nonlinearity is initialised as the identity over the range of u (break points spread
   uniformly, or at the quantiles of u: see ``breakpoint_starts``), and the
   linear block by an output-error fit from w to y (both mean-removed, except with
   ``integrator=True``; see :func:`nlid.oe`), i.e. with unit-gain nonlinearities;
2. the output nonlinearity is initialised from the range of z = B/F w and its parameters alone
   are fitted to y (a small least-squares problem);
3. all parameters are refined jointly by Gauss-Newton/LM on the simulation error
   ``V = mean((y - h(B/F f(u)))²)`` with exact JAX Jacobians through the recursion.

Steps 2 and 3 are run once per break-point placement in ``breakpoint_starts`` (the OE fit of
step 1 is shared: every placement starts f as the identity) and the lowest training cost wins.
The joint search ends in the basin its start lies in, and where the break points sit decides
the basin: a signal that dwells on a few levels leaves uniformly placed segments almost empty.

Gain ambiguity (gauge fixing). The chain is unchanged by ``f -> c f, B -> B/c`` whenever the input
nonlinearity can absorb a scale (and an offset, with the output nonlinearity shifting), and by
``B -> c B, h(z) -> h(z/c)`` whenever the output nonlinearity can absorb an input scale. These
directions make the Gauss-Newton problem singular, so ``nlhw`` removes them:

* input nonlinearity that can absorb ``c f + d`` (PiecewiseLinear, Polynomial1D): the
  parameters of its ``gauge_mask()`` are held at their initial values (PiecewiseLinear: the values
  at the first and last break point, i.e. ``f`` maps the two extreme break points to themselves;
  Polynomial1D: the constant and linear coefficients);
* output nonlinearity that can absorb ``h(z/c)`` (PiecewiseLinear, Polynomial1D): the B
  coefficient that is largest in magnitude after the initial OE fit is held at that value.

F stays monic throughout; the other nonlinearities (Saturation, DeadZone, UnitGain) have no such
freedom and need no fixing.

State-space hand-off (``state_space``): the states are those of ``linear_model.ssdata()`` (observer
canonical form, see :mod:`nlid.hw._linear`)::

    x(k+1) = A x(k) + B f(u(k)) + w(k),     y(k) = h(C x(k) + D f(u(k))) + v(k)

with ``R = noise_variance`` and ``Q`` either given (``Q=``) or ``q B Bᵀ`` with q
estimated by :meth:`HammersteinWiener.estimate_process_noise` (see there).

Saving (``m.save(path)``, :mod:`nlid.core._serialize`): the file's metadata holds the names, units,
name, the integrator flag, the report's scalars and the packed metadata of the three blocks; its
arrays are ``Ts``, ``noise_variance``, ``process_noise_variance``, ``initial_states``,
``gauge_fixed``, ``report/...``, ``linear/...`` (the :class:`nlid.PolynomialModel`: ``A``,
``B/0``, ``F/0``, ``nk``, ...), ``input_nl/...`` and ``output_nl/...`` (e.g. a piecewise-linear
map's break points ``x`` and ``y``). Every block is rebuilt from these exact values, so the
loaded model's outputs equal the saved one's bit for bit.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize_scalar

from ..core._export import CHECK_SOURCE, check_export, export_constants
from ..core._failure import EstimationError, ResidualLayout, review_estimate
from ..core._model_base import (
    IdentifiedModel,
    model_meta_state,
    renamed_keywords,
    restore_model_meta,
)
from ..core._multistart import check_n_starts, run_in_turn, start_keys, validation_cost
from ..core._optim import least_squares
from ..core._report import StartRecord, build_report
from ..core._serialize import pack, register, unpack
from ..core._statespace import StateSpaceForm
from ..data._data import IOData
from ..data._validation import as_matrix, check_positive, check_psd, optional_array
from ._linear import (
    PolynomialModel,
    _check_io,
    _int_vec,
    _optional_array,
    _split_orders,
    fit_oe,
    lfilter_states,
    unstable_poles,
)
from ._nonlinearities import (
    NetworkNonlinearity,
    PiecewiseLinear,
    StaticNonlinearity,
    check_nonlinearity,
)

__all__ = ["HammersteinWiener", "nlhw"]

_HW_HINT = "choose other start values of the nonlinearities, other orders or breakpoint_starts"


@register
class HammersteinWiener(IdentifiedModel):
    """Input nonlinearity, linear OE block, output nonlinearity in series (``idnlhw``).

    Args:
        input_nonlinearity: initialised static nonlinearity f (or UnitGain).
        linear_model: single-input :class:`nlid.PolynomialModel` of OE structure (A = 1).
        output_nonlinearity: initialised static nonlinearity h.
        noise_variance: variance of the output error e.
        process_noise_variance: q of the input-disturbance model used by :meth:`state_space`
            (``Q = q B Bᵀ``); None until estimated.
        name: model name.

    Attributes:
        input_nonlinearity, linear_model, output_nonlinearity: the blocks.
        nx: order of the linear block (its ssdata realisation).
    """

    estimates_initial_state = True

    def __init__(self, input_nonlinearity: StaticNonlinearity, linear_model: PolynomialModel,
                 output_nonlinearity: StaticNonlinearity, *, noise_variance: Any = 1.0,
                 process_noise_variance: float | None = None, name: str = "") -> None:
        fin = check_nonlinearity(input_nonlinearity, "input_nonlinearity")
        fout = check_nonlinearity(output_nonlinearity, "output_nonlinearity")
        for nl, arg in ((fin, "input_nonlinearity"), (fout, "output_nonlinearity")):
            if not nl.is_initialized:
                raise ValueError(f"{arg!r} has no parameters; initialise it (or use nlid.nlhw)")
        if not isinstance(linear_model, PolynomialModel):
            raise TypeError(f"'linear_model' must be a PolynomialModel; got "
                            f"{type(linear_model).__name__}")
        if linear_model.nu != 1 or linear_model.structure == "ARX":
            raise ValueError("'linear_model' must be a single-input OE (or FIR) model")
        self.input_nonlinearity = fin
        self.output_nonlinearity = fout
        self.linear_model = linear_model
        lm = linear_model
        self._init_metadata(Ts=lm.Ts, nx=lm.nx, nu=1, ny=1, input_names=lm.input_names,
                            output_names=lm.output_names, input_units=lm.input_units,
                            output_units=lm.output_units, name=name)
        lam = as_matrix(noise_variance, "noise_variance", (1, 1))
        self.noise_variance = check_psd(lam, "noise_variance", strict=False)
        self.process_noise_variance = (None if process_noise_variance is None else
                                       check_positive(process_noise_variance,
                                                      "process_noise_variance", allow_zero=True))
        #: linear-block initial states of the estimation experiments, (n_experiments, nx)
        self.initial_states: np.ndarray | None = None
        #: which entries of [f params, b, f, h params] nlhw held fixed (gauge), or None
        self.gauge_fixed: np.ndarray | None = None
        self._integrator = False

    # ------------------------------------------------------------------ simulation
    def simulate(self, data_or_u: Any, x0: Any = None, *, return_states: bool = False) -> Any:
        """Free-run simulation ``y = h(B/F f(u))`` from the linear state ``x0`` (zeros).

        Args:
            data_or_u: IOData or (N, 1) input array.
            x0: initial state of the linear block (nx,) in ssdata coordinates (default zeros),
                or ``"estimate"``: per experiment, the state that minimises the simulation error
                (needs IOData with the measured output).
            return_states: also return the linear block's state trajectories driven by
                ``w = f(u)`` (list of (N, nx) arrays per experiment, as MATLAB's ``sim`` returns
                them).

        Returns:
            IOData of the simulated outputs (and the states).
        """
        us = self._input_records(data_or_u)
        # The noise-free form for "estimate": this model has no process noise of its own.
        ss = (self.state_space(Q=np.zeros((self.nx, self.nx)))
              if isinstance(x0, str) and x0 == "estimate" else None)
        x0s = self._state_vector_x0s(data_or_u, len(us), x0, ss)
        ys, xs = [], []
        for u, x0i in zip(us, x0s, strict=True):
            w = self.input_nonlinearity(u)
            z, x = self.linear_model._sim_record(w, x0i)
            ys.append(self.output_nonlinearity(z))
            xs.append(x)
        out = self._output_data(ys, data_or_u, self.name)
        return (out, xs) if return_states else out

    # ------------------------------------------------------------------ state space
    def state_space(self, *, Q: Any = None, R: Any = None, x0: Any = None, P0: Any = None,
                    **renamed: Any) -> StateSpaceForm:
        """The model as ``x+ = A x + B f(u) + w``, ``y = h(C x + D f(u)) + v``.

        Args:
            Q: process-noise covariance (nx, nx) or a scalar (times identity); formerly
                ``process_noise``. If None, the estimated input-disturbance model
                ``Q = q B Bᵀ`` is used (q from :meth:`estimate_process_noise`, done by ``nlhw``
                on the estimation data).
            R: measurement-noise covariance (1, 1); default ``noise_variance``; formerly
                ``measurement_noise``.
            x0: initial state (nx,) (default zeros, the model's initial state).
            P0: initial state covariance (nx, nx) or None (the estimator's default).

        Returns:
            :class:`StateSpaceForm`.

        Raises:
            ValueError: no ``Q`` and no estimated process noise, or a covariance of the wrong
                shape.
        """
        kw = renamed_keywords("state_space()", renamed,
                              {"process_noise": "Q", "measurement_noise": "R"}, {"Q": Q, "R": R})
        Q, R = kw["Q"], kw["R"]
        A, B, C, D = self.linear_model.ssdata()
        if Q is None:
            if self.process_noise_variance is None:
                raise ValueError(
                    "this model has no estimated process noise: pass Q=... or call "
                    "m.process_noise_variance = m.estimate_process_noise(data) first")
            Qm = self.process_noise_variance * (B @ B.T)
        else:
            Qm = as_matrix(Q, "Q", (self.nx, self.nx))
        Rm = self.noise_variance if R is None else as_matrix(R, "R", (1, 1))
        fin, fout = self.input_nonlinearity.function(), self.output_nonlinearity.function()
        Aj, Bj, Cj, Dj = (jnp.asarray(m) for m in (A, B, C, D))

        def f(x, u):
            return Aj @ x + Bj @ fin(u)

        def h(x, u):
            return fout(Cj @ x + Dj @ fin(u))

        kwargs = {k: optional_array(v) for k, v in (("Q", Q), ("R", R), ("x0", x0), ("P0", P0))}
        return self._state_space_form(f, h, kwargs=kwargs, Q=Qm, R=Rm, x0=x0, P0=P0)

    def log_likelihood(self, data: IOData, q: float, R: Any = None) -> float:
        """EKF innovations log-likelihood of ``data`` under ``Q = q B Bᵀ`` (see below)."""
        self._check_data(data)
        R = float(self.noise_variance[0, 0] if R is None else np.asarray(R).reshape(()))
        A, B, C, D = (jnp.asarray(m) for m in self.linear_model.ssdata())
        tot = 0.0
        for y, u in zip(data.ys, data.us, strict=True):
            w = jnp.asarray(self.input_nonlinearity(u))
            tot += float(_ekf_loglik(A, B, C, D, w, jnp.asarray(y), jnp.asarray(q),
                                     jnp.asarray(R), self.output_nonlinearity.function()))
        return tot

    def estimate_process_noise(self, data: IOData, *, bounds: tuple[float, float] | None = None
                               ) -> float:
        """Maximum-likelihood variance q of an input disturbance, ``Q = q B Bᵀ``.

        Method: the output-error model is extended by a white disturbance η ~ N(0, q) added to the
        intermediate signal, ``w(t) = f(u(t)) + η(t)``, so the process noise of the linear block
        is ``B η`` with covariance ``q B Bᵀ`` (a disturbance of the same "shape" as the input,
        the classic input-noise extension of an OE model). With R = ``noise_variance`` fixed, q is
        the maximiser of the extended-Kalman-filter innovations log-likelihood
        ``Σ_t log N(y(t); ŷ(t|t-1), S(t))`` over the data, starting from the model's zero
        initial state with zero covariance; the maximisation is a bounded 1-D Brent search over
        log10 q in ``bounds`` (default: 1e-10 to 1e2 times the variance of w). For a linear
        output nonlinearity the EKF is the exact Kalman filter and this is exact ML.

        Args:
            data: IOData (usually the estimation data).
            bounds: optional (q_min, q_max) search interval, both > 0.

        Returns:
            q (float).
        """
        self._check_data(data)
        wvar = float(np.var(np.concatenate([self.input_nonlinearity(u)[:, 0] for u in data.us])))
        wvar = wvar if wvar > 0 else 1.0
        lo, hi = (1e-10 * wvar, 1e2 * wvar) if bounds is None else bounds
        lo, hi = check_positive(lo, "bounds[0]"), check_positive(hi, "bounds[1]")
        if hi <= lo:
            raise ValueError(f"'bounds' must be increasing; got {bounds!r}")
        A, B, C, D = (jnp.asarray(m) for m in self.linear_model.ssdata())
        R = jnp.asarray(self.noise_variance[0, 0])
        fout = self.output_nonlinearity.function()
        recs = [(jnp.asarray(self.input_nonlinearity(u)), jnp.asarray(y))
                for y, u in zip(data.ys, data.us, strict=True)]

        def negll(log10q: float) -> float:
            q = jnp.asarray(10.0 ** log10q)
            v = sum(float(_ekf_loglik(A, B, C, D, w, y, q, R, fout)) for w, y in recs)
            return -v if np.isfinite(v) else np.inf

        grid = np.linspace(np.log10(lo), np.log10(hi), 13)
        vals = [negll(g) for g in grid]
        k = int(np.argmin(vals))
        a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
        res = minimize_scalar(negll, bounds=(a, b), method="bounded",
                              options={"xatol": 1e-3})
        best = res.x if res.fun <= vals[k] else grid[k]
        return float(10.0 ** best)

    def estimate_noise(self, data: IOData) -> tuple[float, float]:
        """Joint maximum-likelihood ``(q, r)``: input-disturbance and measurement-noise variances.

        The same input-disturbance model as :meth:`estimate_process_noise` (``Q = q B Bᵀ``), but
        the measurement-noise variance r is estimated too instead of being fixed at
        ``noise_variance`` (which, for an output-error model, is the variance of the
        *simulation* error and so also holds the effect of the disturbance). The EKF
        log-likelihood is maximised over ``(log10 q, log10 r)`` by Nelder-Mead, started from the
        best of ``(estimate_process_noise(data), noise_variance)`` and a coarse 7 x 6 grid.
        Use the result as ``state_space(Q=q * B @ B.T, R=r)``.

        Args:
            data: IOData (usually the estimation data).

        Returns:
            ``(q, r)``.
        """
        from scipy.optimize import minimize

        q1 = self.estimate_process_noise(data)
        A, B, C, D = (jnp.asarray(m) for m in self.linear_model.ssdata())
        fout = self.output_nonlinearity.function()
        recs = [(jnp.asarray(self.input_nonlinearity(u)), jnp.asarray(y))
                for y, u in zip(data.ys, data.us, strict=True)]

        def negll(p: np.ndarray) -> float:
            q, r = jnp.asarray(10.0 ** p[0]), jnp.asarray(10.0 ** p[1])
            v = sum(float(_ekf_loglik(A, B, C, D, w, y, q, r, fout)) for w, y in recs)
            return -v if np.isfinite(v) else 1e300

        # Coarse grid (q over the 1-D search range, r from 1e-4 to 10 times noise_variance),
        # then Nelder-Mead from the best grid point or the 1-D estimate, whichever is better.
        r0 = max(float(self.noise_variance[0, 0]), 1e-300)
        wvar = float(np.var(np.concatenate([np.asarray(w)[:, 0] for w, _ in recs]))) or 1.0
        starts = [np.log10([max(q1, 1e-300), r0])]
        starts += [np.array([a, b]) for a in np.linspace(np.log10(wvar) - 10, np.log10(wvar) + 2, 7)
                   for b in np.log10(r0) + np.linspace(-4, 1, 6)]
        vals = [negll(p) for p in starts]
        res = minimize(negll, starts[int(np.argmin(vals))], method="Nelder-Mead",
                       options={"xatol": 1e-3, "fatol": 1e-4, "maxiter": 400})
        return float(10.0 ** res.x[0]), float(10.0 ** res.x[1])

    # ------------------------------------------------------------------ saving and export
    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        arrays: dict[str, np.ndarray] = {}
        meta = model_meta_state(self, arrays)
        meta["input_nonlinearity"] = pack(self.input_nonlinearity, "input_nl", arrays)
        meta["output_nonlinearity"] = pack(self.output_nonlinearity, "output_nl", arrays)
        meta["linear_model"] = pack(self.linear_model, "linear", arrays)
        meta["integrator"] = bool(self._integrator)
        if self.process_noise_variance is not None:
            arrays["process_noise_variance"] = np.array(self.process_noise_variance, float)
        if self.initial_states is not None:
            arrays["initial_states"] = np.asarray(self.initial_states, dtype=float)
        if self.gauge_fixed is not None:
            arrays["gauge_fixed"] = np.asarray(self.gauge_fixed, dtype=bool)
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> HammersteinWiener:
        parts = {k: unpack(meta[k], arrays, resolver)
                 for k in ("input_nonlinearity", "linear_model", "output_nonlinearity")}
        q = _optional_array(arrays, "process_noise_variance")
        m = cls(parts["input_nonlinearity"], parts["linear_model"], parts["output_nonlinearity"],
                noise_variance=arrays["noise_variance"],
                process_noise_variance=None if q is None else float(q))
        restore_model_meta(m, meta, arrays)
        m._integrator = bool(meta.get("integrator", False))
        m.initial_states = _optional_array(arrays, "initial_states")
        m.gauge_fixed = _optional_array(arrays, "gauge_fixed")
        return m

    def export_python(self, path: str | Path, *, weights: str = "embed", Q: Any = None,
                      check: bool = True, **renamed: Any) -> Path:
        """Write a standalone NumPy module with the state and measurement functions.

        The module (see :mod:`nlid.core._export`) evaluates the :meth:`state_space` form
        ``state_fcn(x, u) = A x + B f(u)``, ``measurement_fcn(x, u) = h(C x + D f(u))`` and
        their exact Jacobians ``state_jacobian(x, u) -> (A, B f'(u))``,
        ``measurement_jacobian(x, u) -> (h'(z) C, h'(z) D f'(u))`` (at a break point of a
        piecewise-linear map: the slope of the segment to the right, as JAX). It also holds
        ``NX, NU, NY, TS``, the channel names, ``MEASUREMENT_NOISE`` (R) and ``PROCESS_NOISE``
        (Q of ``state_space(Q=...)``; None when the model has no process noise
        estimate and none is given). It imports only NumPy.

        Args:
            path: the ``.py`` file to write.
            weights: ``"embed"`` (exact literals in the module) or ``"npz"`` (sidecar file).
            Q: the process-noise covariance to store (as in :meth:`state_space`); formerly
                ``process_noise``.
            check: evaluate the written module once and compare it with the model's JAX form
                and ``jax.jacfwd`` of it (raising TypeError, and removing the file, on a
                difference).

        Returns:
            Path of the module.

        Raises:
            TypeError: a nonlinearity without a NumPy form.
        """
        from ..core._export import NumpyModuleWriter

        Q = renamed_keywords("export_python()", renamed, {"process_noise": "Q"}, {"Q": Q})["Q"]
        A, B, C, D = self.linear_model.ssdata()
        has_q = Q is not None or self.process_noise_variance is not None
        ss = self.state_space(Q=Q) if has_q else None
        w = NumpyModuleWriter(
            f"Exported nlid Hammerstein-Wiener model {self.name!r} (nx={self.nx}, nu=1, ny=1).",
            "x(k+1) = A x(k) + B f(u(k)),  y(k) = h(C x(k) + D f(u(k))), with f the input and "
            f"h the output nonlinearity (f: {self.input_nonlinearity!r}; h: "
            f"{self.output_nonlinearity!r}); the states are those of the linear block's "
            "ssdata().")
        w.add_arrays({"A": A, "B": B, "C": C, "D": D})
        fin_arrays, fin_src = self.input_nonlinearity._numpy_source("_fin")
        fout_arrays, fout_src = self.output_nonlinearity._numpy_source("_fout")
        w.add_arrays(fin_arrays)
        w.add_arrays(fout_arrays)
        export_constants(w, self, ss)
        w.add_source(CHECK_SOURCE)
        helpers = self.input_nonlinearity._numpy_helpers()
        helpers += self.output_nonlinearity._numpy_helpers()
        for src in dict.fromkeys(helpers):  # each shared block once
            w.add_source(src)
        w.add_source(fin_src)
        w.add_source(fout_src)
        w.add_source('''
def state_fcn(x, u):
    """x(k+1) = A x + B f(u)."""
    x, u = _check(x, u)
    return _P["A"] @ x + _P["B"] @ _fin(u)[0]


def state_jacobian(x, u):
    """(df/dx, df/du) = (A, B diag(f'(u)))."""
    x, u = _check(x, u)
    return _P["A"].copy(), _P["B"] * _fin(u)[1][None, :]


def measurement_fcn(x, u):
    """y = h(C x + D f(u))."""
    x, u = _check(x, u)
    return _fout(_P["C"] @ x + _P["D"] @ _fin(u)[0])[0]


def measurement_jacobian(x, u):
    """(dh/dx, dh/du) = (h'(z) C, h'(z) D diag(f'(u))) with z = C x + D f(u)."""
    x, u = _check(x, u)
    fu, dfu = _fin(u)
    _, dh = _fout(_P["C"] @ x + _P["D"] @ fu)
    return dh[:, None] * _P["C"], dh[:, None] * _P["D"] * dfu[None, :]
''')
        out = w.write(path, weights=weights)  # type: ignore[arg-type]
        if check:
            check_export(out, ss if ss is not None
                     else self.state_space(Q=np.zeros((self.nx, self.nx))))
        return out

    def _repr_structure(self) -> list[str]:
        lm = self.linear_model
        nf = lm.nf - (1 if getattr(self, "_integrator", False) else 0)
        return [f"orders=({lm.nb}, {nf}, {lm.nk})",
                f"input_nonlinearity={type(self.input_nonlinearity).__name__}",
                f"output_nonlinearity={type(self.output_nonlinearity).__name__}"]

    def _summary_header(self) -> list[str]:
        lm = self.linear_model
        return [
            f"Hammerstein-Wiener model with {self.ny} output and {self.nu} input",
            f"Linear transfer function corresponding to the orders nb = {lm.nb}, "
            f"nf = {lm.nf - (1 if getattr(self, '_integrator', False) else 0)}, nk = {lm.nk}"
            + (" (with an integrator)" if getattr(self, "_integrator", False) else ""),
            "",
            f"Input nonlinearity: {self.input_nonlinearity!r}",
            f"Output nonlinearity: {self.output_nonlinearity!r}",
            f"Sample time: {self.Ts:g} seconds",
        ]


def _ekf_loglik(A, B, C, D, w, y, q, R, fout) -> jax.Array:
    """EKF log-likelihood of y for ``x+ = A x + B (w + η)``, ``y = h(C x + D w) + v``.

    Q = q B Bᵀ, Var(v) = R, x(0) = 0 known (P(0) = 0). Joseph-form covariance update.
    """
    return _ekf_ll_jit(A, B, C, D, w, y, q, R, fout)


def _ekf_ll_impl(A, B, C, D, w, y, q, R, fout):
    nx = A.shape[0]
    Q = q * (B @ B.T)
    dh = jax.grad(lambda z: fout(z).reshape(()))

    def step(carry, inp):
        x, P, ll = carry
        wt, yt = inp
        z = (C @ x + D @ wt)[0]
        yhat = fout(z)
        Hx = dh(z) * C  # (1, nx): ∂h/∂x = h'(z) C
        S = (Hx @ P @ Hx.T)[0, 0] + R
        e = yt[0] - yhat
        ll = ll - 0.5 * (jnp.log(2 * jnp.pi * S) + e * e / S)
        K = (P @ Hx.T) / S  # (nx, 1)
        x = x + K[:, 0] * e
        IKH = jnp.eye(nx) - K @ Hx
        P = IKH @ P @ IKH.T + R * (K @ K.T)  # Joseph form: stays PSD
        # predict
        x = A @ x + B @ wt
        P = A @ P @ A.T + Q
        return (x, P, ll), None

    init = (jnp.zeros(nx), jnp.zeros((nx, nx)), jnp.zeros(()))
    (_, _, ll), _ = jax.lax.scan(step, init, (w, y))
    return ll


_ekf_ll_jit = jax.jit(_ekf_ll_impl, static_argnums=(8,))


# --------------------------------------------------------------------------- estimation
def nlhw(data: IOData, orders: Sequence[Any],
         input_nl: StaticNonlinearity | None = None,
         output_nl: StaticNonlinearity | None = None, *, max_iter: int = 20,
         search: str = "lm", integrator: bool = False, initial_state: str = "zero",
         estimate_process_noise: bool = True,
         breakpoint_starts: Sequence[str] = ("range", "quantile"), n_starts: int = 1,
         key: Any = None, validation: IOData | None = None, progress: bool = True,
         name: str = "") -> HammersteinWiener:
    """Estimate a Hammerstein-Wiener model (MATLAB's ``nlhw(data, [nb nf nk], InNL, OutNL)``).

    See the module docstring for the algorithm and the gauge fixing.

    Args:
        data: IOData with one input and one output (several experiments allowed; each starts
            from the zero state unless ``initial_state="estimate"``).
        orders: ``(nb, nf, nk)`` of the linear block; nb >= 1, nf >= 0, nk >= 0.
        input_nl: input nonlinearity (default ``PiecewiseLinear(10)``; ``UnitGain()`` for none;
            a nonlinear-ARX output function such as ``SigmoidNetwork(5)`` is wrapped in
            :class:`nlid.NetworkNonlinearity`). Uninitialised ones are initialised from the
            data; given parameters are the start.
        output_nl: output nonlinearity (default ``PiecewiseLinear(10)``).
        max_iter: iterations of the joint search (MATLAB's MaxIterations, 20).
        search: ``"lm"`` (default), ``"gn"``, ``"gna"``, ``"auto"`` or ``"trf"``. The toolbox
            defaults to ``"auto"``; here LM is the default because it was the more reliable
            on the recovery tests (GN steps can move break points far in one iteration).
        integrator: give the linear block a fixed pole at z = 1 (``F`` gets 1 - q^-1), e.g. for a
            position output driven by a force.
        initial_state: ``"zero"`` (default, as the toolbox) or ``"estimate"``: the linear
            block's initial state of every experiment is estimated jointly (stored in
            ``model.initial_states``; pass one as ``x0`` to ``simulate``).
        estimate_process_noise: also estimate q for :meth:`HammersteinWiener.state_space`.
        breakpoint_starts: the break-point placements the search starts from, in turn, when a
            nonlinearity is an uninitialised :class:`nlid.PiecewiseLinear` (each a
            ``placement`` of :meth:`nlid.PiecewiseLinear.initialized`: ``"range"``,
            ``"quantile"``); both maps of a start use the same placement. The start with the
            lowest training cost wins; ``model.report.termination`` names it and lists the
            cost of every start. One start (e.g. ``("range",)``) takes the time of one
            search; with given or other nonlinearities only the first entry is used.
        n_starts: number of starts of the joint search, run in turn (default 1). Start 0 is
            the usual one (every ``breakpoint_starts`` placement, the best kept); starts 1, 2,
            ... draw, from ``key``, the inner break points of every uninitialised
            :class:`nlid.PiecewiseLinear` at random quantiles of its signal (u, or the linear
            block's output z) and the weights of every uninitialised network nonlinearity;
            given maps keep their values. The OE start of the linear block is shared. The
            start with the lowest training cost wins (the lowest validation cost with
            ``validation``); ``report.starts`` lists each start's cost and fit and
            ``report.best_start`` the winner.
        key: int seed or jax PRNG key of the random starts (required when ``n_starts > 1``).
        validation: IOData on which every start's model is simulated (from its own initial
            state) to choose among the starts; only used when ``n_starts > 1``.
        progress: show progress bars.
        name: model name.

    Returns:
        :class:`HammersteinWiener` with ``report``.

    Raises:
        ValueError: more than one input, invalid orders or options, an unknown break-point
            placement, fewer samples than parameters, or ``n_starts > 1`` without ``key`` or
            without a nonlinearity that random starts can vary.
        TypeError: a non-bool ``integrator`` or a nonlinearity of the wrong type.
        EstimationError: a given nonlinearity is non-finite on the data from its start values,
            or the simulation from the start overflows (the message names the first sample).

    Warns:
        EstimationWarning: the estimated linear block is unstable, or the model's simulation
            diverges or fits the data far below 0 %; ``report.termination`` says the same.

    Example:
        >>> import numpy as np, nlid
        >>> from scipy.signal import lfilter
        >>> u = np.random.default_rng(0).uniform(-2, 2, 150)
        >>> y = lfilter([0, 1], [1, -0.5], np.tanh(u))  # tanh, then a first-order filter
        >>> m = nlid.nlhw(nlid.IOData(y, u, 0.1), (1, 1, 1), nlid.PiecewiseLinear(3),
        ...               nlid.UnitGain(), max_iter=3, progress=False)
        >>> bool(m.report.fit_percent[0] > 75)
        True
    """
    t0 = time.perf_counter()
    data = _check_io(data)
    if data.nu != 1:
        raise ValueError(f"'data' must have one input (SISO Hammerstein-Wiener); got {data.nu}")
    nb, nf, nk = _split_orders(orders, 3, "(nb, nf, nk)")
    nb = _int_vec(nb, "nb", 1, 1)
    nf = _int_vec(nf, "nf", 1, 0)
    nk = _int_vec(nk, "nk", 1, 0)
    fin = PiecewiseLinear(10) if input_nl is None else check_nonlinearity(input_nl, "input_nl")
    fout = (PiecewiseLinear(10) if output_nl is None
            else check_nonlinearity(output_nl, "output_nl"))
    output_given = fout.is_initialized
    if int(max_iter) != max_iter or max_iter < 0:
        raise ValueError(f"'max_iter' must be a non-negative integer; got {max_iter!r}")
    if not isinstance(integrator, bool):
        raise TypeError(f"'integrator' must be True or False; got {integrator!r}")
    if initial_state not in ("zero", "estimate"):
        raise ValueError(f"'initial_state' must be 'zero' or 'estimate'; got {initial_state!r}")

    n_starts = check_n_starts(n_starts, key)
    if validation is not None:
        validation = _check_io(validation, "validation")
    if n_starts > 1 and not (_random_capable(fin) or _random_capable(fout)):
        raise ValueError(f"n_starts={n_starts} draws random break points or network weights, but "
                         "neither nonlinearity is an uninitialised PiecewiseLinear or network: "
                         "every start would be the same")

    # Break-point placements to start from: only uninitialised piecewise-linear maps have a
    # placement to choose; anything else is one start.
    placements = _check_placements(breakpoint_starts)
    pwl_in = isinstance(fin, PiecewiseLinear) and not fin.is_initialized
    pwl_out = isinstance(fout, PiecewiseLinear) and not fout.is_initialized
    if not (pwl_in or pwl_out):
        placements = placements[:1]

    # 1. input nonlinearity from the input range, linear block by OE from w to y. Every
    #    placement starts f as the identity, so w = u and one OE fit serves all starts.
    u_all = np.concatenate([u[:, 0] for u in data.us])
    fin_first = _initialized(fin, u_all, placements[0])
    ws0 = [fin_first(u) for u in data.us]
    for e, w in enumerate(ws0):
        bad = ~np.all(np.isfinite(np.asarray(w)), axis=1)
        if bad.any():  # a given input nonlinearity that overflows on the data's input range
            of = f" of experiment {e}" if len(ws0) > 1 else ""
            raise EstimationError(
                f"the input nonlinearity from its start values is non-finite at sample "
                f"{int(np.argmax(bad))}{of} (input {float(data.us[e][np.argmax(bad), 0]):.6g}): "
                f"{_HW_HINT}")
    if integrator:
        d_w = data.with_records(data.ys, ws0)
    else:
        wm = np.mean(np.concatenate(ws0))
        ym = np.mean(np.concatenate(data.ys))
        d_w = data.with_records([y - ym for y in data.ys], [w - wm for w in ws0])
    n_lin = int(nb[0] + nf[0])
    n_par = fin_first.n_params + n_lin + fout.n_params
    if data.n_samples <= n_par:
        raise ValueError(f"the model has {n_par} parameters but the data hold only "
                         f"{data.n_samples} samples")
    lin0, _ = fit_oe(d_w, (nb, nf, nk), integrator=integrator, max_iter=max_iter,
                     search=search, initial_state=initial_state, progress=progress)
    x00 = lin0.initial_states  # (n_experiments, nx)
    b0 = lin0._B[0][nk[0]:]
    f0 = lin0._F[0]
    if integrator:
        f0 = np.polydiv(f0, [1.0, -1.0])[0]
    f0 = f0[1:]
    zs0 = [np.asarray(lfilter_states(jnp.asarray(lin0._B[0]), jnp.asarray(lin0._F[0]),
                                     jnp.asarray(w[:, 0]), jnp.asarray(x0))[0])
           for w, x0 in zip(ws0, x00, strict=True)]
    y_all = jnp.asarray(np.concatenate([y[:, 0] for y in data.ys]))
    z_all = jnp.asarray(np.concatenate(zs0))

    # 2.-3. per start: output nonlinearity fitted alone, then the joint search. Start 0 runs
    #    every placement and keeps the lowest training cost (the joint search ends in the basin
    #    its start lies in; on a record whose output dwells on plateaus the placements end in
    #    different basins); starts 1, 2, ... draw their break points or network weights.
    rkeys = start_keys(key, n_starts)

    def search_from(fin_s: StaticNonlinearity, fout_s: StaticNonlinearity) -> tuple[Any, ...]:
        if isinstance(fout_s, NetworkNonlinearity) and not output_given:
            fout_s = fout_s.initialized(np.asarray(z_all), target=np.asarray(y_all))  # own LS
        fout_s = _fit_output_alone(fout_s, z_all, y_all)
        return _joint_search(data, fin_s, fout_s, b0, f0, x00, nb, nk, integrator,
                             initial_state, search, max_iter, progress)

    def one(i: int) -> tuple[HammersteinWiener, StartRecord]:
        tried: list[tuple[str, float]] = []
        if i == 0:
            best: tuple[Any, ...] | None = None
            for placement in placements:
                out = search_from(_initialized(fin, u_all, placement),
                                  _initialized(fout, np.asarray(z_all), placement))
                tried.append((placement, float(out[-1].cost)))
                if best is None or out[-1].cost < best[-1].cost:
                    best = out
            assert best is not None
            won = min(tried, key=lambda t: t[1])[0]
        else:
            k_in, k_out = jax.random.split(rkeys[i - 1])
            best = search_from(
                _random_start(fin, u_all, k_in, placements[0]),
                _random_start(fout, np.asarray(z_all), k_out, placements[0],
                              target=None if output_given else np.asarray(y_all)))
            won = "random"
        m = _assemble(data, best, won, tried, lin0.nx, n_lin, nb, nk, integrator,
                      initial_state, search, name)
        v = None if validation is None else validation_cost(m, validation)[0]
        return m, StartRecord(i, float(best[-1].cost), v,
                              tuple(float(f) for f in m.report.fit_percent))

    if n_starts == 1:
        m = one(0)[0]
    else:
        m, records, pos = run_in_turn(one, n_starts)
        m.report.starts, m.report.best_start = records, records[pos].index
    if estimate_process_noise:
        m.process_noise_variance = m.estimate_process_noise(data)
    m.report.elapsed_s = time.perf_counter() - t0
    # from the estimated initial state (one record; several share no single x0)
    m.record_state_prior(data, x0=m.initial_states[0] if data.n_experiments == 1 else None)
    return m


def _assemble(data: IOData, best: tuple[Any, ...], won: str, tried: list[tuple[str, float]],
              nxl: int, n_lin: int, nb: np.ndarray, nk: np.ndarray, integrator: bool,
              initial_state: str, search: str, name: str) -> HammersteinWiener:
    """The model and its report from one start's joint search (see ``_joint_search``)."""
    fin, fout, full0, fixed, free, chain, res = best
    n_in = fin.n_params
    nkv, nbv = int(nk[0]), int(nb[0])
    n_head = n_in + n_lin + fout.n_params
    ne = data.n_experiments
    us = [jnp.asarray(u[:, 0]) for u in data.us]
    full = full0.copy()
    full[free] = res.theta
    fin = fin.with_theta(full[:n_in])
    fout = fout.with_theta(full[n_in + n_lin:n_head])
    bfin = np.concatenate([np.zeros(nkv), full[n_in:n_in + nbv]])
    ffin = np.concatenate([[1.0], full[n_in + nbv:n_in + n_lin]])
    if integrator:
        ffin = np.convolve(ffin, [1.0, -1.0])
    lin = PolynomialModel([1.0], bfin, ffin, data.Ts, input_names=data.input_names,
                          output_names=data.output_names, input_units=data.input_units,
                          output_units=data.output_units, nk=nkv)
    yhats = [np.asarray(chain(jnp.asarray(full), u, e))[:, None] for e, u in enumerate(us)]
    report = build_report(data.ys, yhats, n_params=int(free.size), method="NLHW", search=search,
                          focus="simulation", iterations=res.n_iter, n_fev=res.n_fev,
                          termination=_termination(res.termination, won, tried),
                          elapsed_s=0.0, loss_history=res.history, data_name=data.name)
    review_estimate(report, data.ys, yhats, hint=_HW_HINT,
                    findings=unstable_poles([ffin], integrator, "linear block's F"))
    m = HammersteinWiener(fin, lin, fout, noise_variance=report.noise_variance, name=name)
    m._integrator = integrator
    m.initial_states = (full[n_head:].reshape(ne, nxl) if initial_state == "estimate"
                        else np.zeros((ne, nxl)))
    m.gauge_fixed = fixed  # which entries of [f params, b, f, h params] were held
    m.report = report
    return m


def _random_start(nl: StaticNonlinearity, signal: np.ndarray, key: jax.Array,
                  placement: str, target: np.ndarray | None = None) -> StaticNonlinearity:
    """A random start of one map (see ``nlhw(n_starts=)``); given maps are kept.

    An uninitialised :class:`nlid.PiecewiseLinear` gets its inner break points at random
    quantiles of ``signal`` (the extreme ones stay at its minimum and maximum), through the
    identity; an uninitialised network is initialised with weights drawn from ``key`` (fitted
    to ``target`` when given, else to the identity); any other map starts as in start 0.
    """
    if isinstance(nl, PiecewiseLinear) and not nl.is_initialized:
        n = nl.n_breakpoints
        p = np.sort(np.asarray(jax.random.uniform(key, (n - 2,))))
        grid = np.concatenate([[0.0], p, [1.0]])
        xb = np.quantile(signal, grid)
        lo, hi = float(signal.min()), float(signal.max())
        if not np.all(np.diff(xb) > 1e-6 * max(hi - lo, 1e-12)):
            # A signal that dwells on a level gives equal quantiles: the same fractions of its
            # range instead, strictly increasing (a constant signal: a unit interval around it).
            lo, hi = (lo, hi) if hi > lo else (lo - 0.5, hi + 0.5)
            xb = lo + grid * (hi - lo)
        return PiecewiseLinear(breakpoints=np.stack([xb, xb]))
    if isinstance(nl, NetworkNonlinearity) and not nl.is_initialized:
        net = NetworkNonlinearity(nl.fcn, key=key)
        return net.initialized(signal) if target is None else net.initialized(signal,
                                                                              target=target)
    return _initialized(nl, signal, placement)


def _random_capable(nl: StaticNonlinearity) -> bool:
    """Whether ``nlhw`` draws random starts of ``nl`` (uninitialised PWL or network)."""
    return (isinstance(nl, (PiecewiseLinear, NetworkNonlinearity))
            and not nl.is_initialized)


def _joint_search(data: IOData, fin: StaticNonlinearity, fout: StaticNonlinearity,
                  b0: np.ndarray, f0: np.ndarray, x00: np.ndarray, nb: np.ndarray,
                  nk: np.ndarray, integrator: bool, initial_state: str, search: str,
                  max_iter: int, progress: bool) -> tuple[Any, ...]:
    """Step 3 of ``nlhw``: all parameters on the simulation error, gauge directions held.

    Returns:
        ``(fin, fout, full0, fixed, free, chain, res)``: the blocks at the start, the start
        vector ``[f params, b, f, h params (, x0)]``, the gauge mask, the free indices, the
        chain ``(full, u, experiment) -> y`` and the :class:`LSQResult`.
    """
    n_in = fin.n_params
    n_lin = int(b0.size + f0.size)
    nxl = int(x00.shape[1])
    n_head = n_in + n_lin + fout.n_params
    full0 = np.concatenate([fin.theta, b0, f0, fout.theta]
                           + ([x00.reshape(-1)] if initial_state == "estimate" else []))
    fixed = np.zeros(full0.size, dtype=bool)
    if fin.output_scalable:
        fixed[:n_in] = fin.gauge_mask()
    if fout.input_scalable:
        fixed[n_in + int(np.argmax(np.abs(b0)))] = True
    free = np.flatnonzero(~fixed)
    fi_fn, fo_fn = fin.pure_fn(), fout.pure_fn()
    nbv, nkv = int(nb[0]), int(nk[0])
    ys = [jnp.asarray(y[:, 0]) for y in data.ys]
    us = [jnp.asarray(u[:, 0]) for u in data.us]
    base = jnp.asarray(full0)
    free_j = jnp.asarray(free)

    def chain(full: jax.Array, u: jax.Array, e: int) -> jax.Array:
        th_in = full[:n_in]
        b = jnp.concatenate([jnp.zeros(nkv), full[n_in:n_in + nbv]])
        f = jnp.concatenate([jnp.ones(1), full[n_in + nbv:n_in + n_lin]])
        if integrator:
            f = jnp.convolve(f, jnp.array([1.0, -1.0]))
        th_out = full[n_in + n_lin:n_head]
        z0 = None if full.shape[0] == n_head else full[n_head + e * nxl:n_head + (e + 1) * nxl]
        z = lfilter_states(b, f, fi_fn(th_in, u), z0)[0]
        return fo_fn(th_out, z)

    def residual(theta_free: jax.Array) -> jax.Array:
        full = base.at[free_j].set(theta_free)
        return jnp.concatenate([y - chain(full, u, e)
                                for e, (y, u) in enumerate(zip(ys, us, strict=True))])

    lo_all = np.full(full0.size, -np.inf)
    hi_all = np.full(full0.size, np.inf)
    lo_all[:n_in], hi_all[:n_in] = fin.theta_bounds()
    lo_all[n_in + n_lin:n_head], hi_all[n_in + n_lin:n_head] = fout.theta_bounds()
    layout = ResidualLayout(tuple(y.shape[0] for y in data.ys), subject="the simulation",
                            hint=_HW_HINT)
    res = least_squares(residual, full0[free], method=search, max_iter=max_iter,
                        lower=lo_all[free], upper=hi_all[free], progress=progress, desc="nlhw",
                        layout=layout)
    return fin, fout, full0, fixed, free, chain, res


def _check_placements(starts: Any) -> list[str]:
    """The break-point placements of ``nlhw(breakpoint_starts=...)`` as a checked list."""
    if isinstance(starts, str):
        starts = (starts,)
    out = list(starts)
    if not out:
        raise ValueError("'breakpoint_starts' must name at least one placement")
    for p in out:
        if p not in ("range", "quantile"):
            raise ValueError(f"'breakpoint_starts' entries must be 'range' or 'quantile'; "
                             f"got {p!r}")
    return list(dict.fromkeys(out))  # each placement once


def _initialized(nl: StaticNonlinearity, signal: Any, placement: str) -> StaticNonlinearity:
    """``nl.initialized(signal)``, with the break-point ``placement`` for a PiecewiseLinear."""
    if isinstance(nl, PiecewiseLinear):
        return nl.initialized(signal, placement=placement)
    return nl.initialized(signal)


def _fit_output_alone(fout: StaticNonlinearity, z_all: jax.Array, y_all: jax.Array
                      ) -> StaticNonlinearity:
    """Fit the output nonlinearity alone to ``y`` from the linear block's output ``z``."""
    if not fout.n_params:
        return fout
    fo_fn = fout.pure_fn()
    # PiecewiseLinear: only the values (a linear problem); the x-positions stay where placed.
    sel = (np.arange(fout.n_params) >= fout.n_breakpoints
           if isinstance(fout, PiecewiseLinear) else np.ones(fout.n_params, dtype=bool))
    th0 = jnp.asarray(fout.theta)
    idx = jnp.asarray(np.flatnonzero(sel))
    lo_o, hi_o = fout.theta_bounds()
    layout = ResidualLayout((int(y_all.shape[0]),), subject="the output nonlinearity's output",
                            hint=_HW_HINT)
    r_out = least_squares(lambda th: y_all - fo_fn(th0.at[idx].set(th), z_all),
                          fout.theta[sel], method="lm", max_iter=20, lower=lo_o[sel],
                          upper=hi_o[sel], progress=False, layout=layout)
    th_init = fout.theta
    th_init[sel] = r_out.theta
    return fout.with_theta(th_init)


def _termination(text: str, won: str, tried: list[tuple[str, float]]) -> str:
    """The search's termination text, with the winning start when there were several."""
    if len(tried) < 2:
        return text
    costs = ", ".join(f"{p} {c:.6g}" for p, c in tried)
    return f"{text} Start: {won} break points (training cost per start: {costs})."
