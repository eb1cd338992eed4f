"""``nlid.tune_noise``: noise covariances learned from a record through the compiled filter.

The EKF and UKF cores take their noise as traced arrays (see ``_protocols``), so the whole-record
run of ``_runner`` is a differentiable function of ``Q``, ``R`` and ``S``. This module maps an
unconstrained parameter vector ``θ`` to covariances that are positive (semi-)definite by
construction, differentiates the objective with JAX and minimises it with SciPy's L-BFGS-B.

Parameterisation (``Lq``, ``Lr`` are lower-triangular factors, ``Q = Lq Lqᵀ``, ``R = Lr Lrᵀ``):

* ``"scalar"``: ``Lq = e^a Lq₀``, ``Lr = e^b Lr₀`` (the form's recipe times one factor each);
* ``"diagonal"``: ``Lq = diag(e^θq)``, ``Lr = diag(e^θr)``;
* ``"full"``: ``Lq``, ``Lr`` lower-triangular with ``e^θ`` on the diagonal;
* ``"Q"`` / ``"R"``: one factor on that covariance only, the other kept.

A cross-covariance is kept with the form's correlation structure: ``S = Lq C Lrᵀ`` with
``C = Lq₀⁺ S₀ Lr₀⁻ᵀ`` (singular values clipped to 1), so ``[[Q, S], [Sᵀ, R]] =
diag(Lq, Lr) [[I, C], [Cᵀ, I]] diag(Lq, Lr)ᵀ`` is positive semi-definite for every ``θ``; with
``"scalar"`` this is ``S = e^{a+b} S₀``.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize as sopt

from ..core._statespace import StateSpaceForm
from ..data._validation import check_positive
from ._common import psd_factor
from ._ekf import EKFParams
from ._estimator import estimator
from ._particle import PFParams
from ._runner import prepare_data
from ._scan import _scan_impl
from ._spec import MeasNoise, StateNoise
from ._ukf import UKFParams

__all__ = ["tune_noise", "TuneInfo"]

_STRUCTURES = ("scalar", "diagonal", "full", "Q", "R")
_OBJECTIVES = ("loglik", "prediction")


@dataclass
class TuneInfo:
    """What :func:`tune_noise` did (returned with ``return_info=True``).

    Attributes:
        objective: ``"loglik"`` (negative log-likelihood of the innovations) or
            ``"prediction"`` (mean squared output prediction error).
        initial_value, final_value: the objective at the form's noise and at the tuned one.
        iterations: L-BFGS-B (particle filter: Nelder-Mead) iterations; success, message:
            the optimiser's verdict.
        n_parameters: free parameters tuned.
        n_corrections: corrections the filter made (measurements due and finite).
        n_skipped: samples whose measurement was due but held NaN (skipped as the filters
            skip them; a warning says so when it is non-zero).
        theta: the optimal parameter vector.
        finite_differences: the filter's JAX derivative was not finite somewhere (a singular
            covariance in the square-root UKF) and central differences of the objective stood
            in for it there.
    """

    objective: str
    initial_value: float
    final_value: float
    iterations: int
    success: bool
    message: str
    n_parameters: int
    n_corrections: int
    n_skipped: int
    theta: np.ndarray
    finite_differences: bool = False


def _tril_size(n: int) -> int:
    return n * (n + 1) // 2


class _Param:
    """θ ↦ (Lq, Lr) for one structure, and the starting θ from the form's recipe."""

    def __init__(self, structure: str, Lq0: np.ndarray, Lr0: np.ndarray) -> None:
        self.structure = structure
        self.Lq0, self.Lr0 = Lq0, Lr0
        self.nx, self.ny = Lq0.shape[0], Lr0.shape[0]
        nx, ny = self.nx, self.ny
        q0 = np.diag(Lq0 @ Lq0.T).copy()
        floor = 1e-6 * max(float(np.max(q0)), 1e-300) if np.any(q0 > 0) else 1e-6
        q0 = np.where(q0 > floor, q0, floor)
        r0 = np.diag(Lr0 @ Lr0.T).copy()
        if structure == "scalar":
            self.theta0 = np.zeros(2)
        elif structure in ("Q", "R"):
            self.theta0 = np.zeros(1)
        elif structure == "diagonal":
            self.theta0 = np.concatenate([0.5 * np.log(q0), 0.5 * np.log(r0)])
        else:  # full: start from the (floored) recipe's factors
            # A recipe such as K Λ Kᵀ is often of low rank (one output, many states), so its
            # eigenvalues are floored, not only its diagonal: the start is then positive
            # definite and has a Cholesky factor.
            lam, V = np.linalg.eigh(0.5 * (Lq0 @ Lq0.T + (Lq0 @ Lq0.T).T))
            lam_floor = 1e-6 * max(float(np.max(lam)), 0.0) if np.any(lam > 0) else 1e-6
            Qs = (V * np.maximum(lam, lam_floor)) @ V.T
            Lqs = np.linalg.cholesky(0.5 * (Qs + Qs.T))
            self.theta0 = np.concatenate([self._pack(Lqs), self._pack(Lr0)])
        self.iq = np.tril_indices(nx)
        self.ir = np.tril_indices(ny)

    @staticmethod
    def _pack(L: np.ndarray) -> np.ndarray:
        n = L.shape[0]
        i, j = np.tril_indices(n)
        v = L[i, j].copy()
        d = i == j
        v[d] = np.log(np.abs(L[i, j][d]))
        return v

    def _unpack(self, v: jax.Array, n: int, idx: tuple[np.ndarray, np.ndarray]) -> jax.Array:
        i, j = idx
        vals = jnp.where(jnp.asarray(i == j), jnp.exp(v), v)
        return jnp.zeros((n, n)).at[i, j].set(vals)

    def factors(self, th: jax.Array) -> tuple[jax.Array, jax.Array]:
        s, nx, ny = self.structure, self.nx, self.ny
        Lq0, Lr0 = jnp.asarray(self.Lq0), jnp.asarray(self.Lr0)
        if s == "scalar":
            return jnp.exp(th[0]) * Lq0, jnp.exp(th[1]) * Lr0
        if s == "Q":
            return jnp.exp(th[0]) * Lq0, Lr0
        if s == "R":
            return Lq0, jnp.exp(th[0]) * Lr0
        if s == "diagonal":
            return jnp.diag(jnp.exp(th[:nx])), jnp.diag(jnp.exp(th[nx:]))
        k = _tril_size(nx)
        return self._unpack(th[:k], nx, self.iq), self._unpack(th[k:], ny, self.ir)


def _correlation(Lq0: np.ndarray, Lr0: np.ndarray, S0: np.ndarray) -> np.ndarray:
    """``C = Lq₀⁺ S₀ Lr₀⁻ᵀ`` with singular values clipped to 1 (so the joint stays PSD)."""
    C = np.linalg.pinv(Lq0) @ np.linalg.solve(Lr0, S0.T).T
    U, sv, Vt = np.linalg.svd(C, full_matrices=False)
    return (U * np.minimum(sv, 1.0)) @ Vt


def _noise_arrays(Lq: jax.Array, Lr: jax.Array, C: np.ndarray | None, ny: int
                  ) -> tuple[StateNoise, MeasNoise, jax.Array | None]:
    """The core's noise pytrees (traced) from the factors; ``S = Lq C Lrᵀ``."""
    Q = Lq @ Lq.T
    R = Lr @ Lr.T
    if C is None:
        snoise = StateNoise(Q, Lq, Q, Lq, jnp.zeros((Q.shape[0], ny)))
        return snoise, MeasNoise(R, Lr), None
    S = Lq @ jnp.asarray(C) @ Lr.T
    # S R⁻¹ = Lq C Lr⁻¹ and Q − S R⁻¹ Sᵀ = Lq (I − C Cᵀ) Lqᵀ: a factor without a subtraction.
    SRi = jax.scipy.linalg.solve_triangular(Lr, (Lq @ jnp.asarray(C)).T, lower=True,
                                            trans=1).T
    nx = Q.shape[0]
    M = np.eye(nx) - C @ C.T
    Lm = jnp.asarray(psd_factor(0.5 * (M + M.T), "I - C Cᵀ"))
    Lqt = Lq @ Lm
    snoise = StateNoise(Q, Lq, Lqt @ Lqt.T, Lqt, SRi)
    return snoise, MeasNoise(R, Lr), S


def tune_noise(
    ss: StateSpaceForm,
    data: Any,
    kind: str = "ekf",
    structure: str = "scalar",
    *,
    objective: str = "loglik",
    correct_every: int = 1,
    max_iter: int = 100,
    shrinkage: float = 1e-3,
    return_info: bool = False,
    **options: Any,
) -> StateSpaceForm | tuple[StateSpaceForm, TuneInfo]:
    """A copy of ``ss`` with ``Q``, ``R`` (and ``S``) learned from a record.

    The noise covariances are chosen to maximise the filter's log-likelihood of the
    innovations (``objective="loglik"``, the usual choice with ``correct_every=1``) or to
    minimise the mean squared output prediction error of a filter that corrects every
    ``correct_every`` samples (``objective="prediction"``: with ``correct_every=10`` the 1- to
    10-step-ahead predictions of :func:`nlid.run_filter`). Gradients come from JAX through the
    compiled whole-record filter; the optimiser is SciPy's L-BFGS-B. The tuned covariances are
    positive (semi-)definite by construction (see the module notes for the parameterisation).

    ``kind="pf"`` tunes the noise of the particle filter itself (``n_particles`` and ``key``
    among ``options``): resampling leaves it without a useful derivative, so a Nelder-Mead
    search runs on the objective with the key fixed (every trial sees the same random
    numbers), at most ``max_iter`` times the number of parameters evaluations; with
    ``"prediction"`` the common scale then maximises the particle filter's likelihood
    estimate. A particle filter needs more process noise than a Gaussian filter of the same
    model (its particles must cover the model's errors between corrections), so the noise
    tuned for the UKF can starve it.

    Args:
        ss: the :class:`nlid.StateSpaceForm` (its ``Q``, ``R``, ``S`` are the starting point and,
            for ``"scalar"``, ``"Q"`` and ``"R"``, the shape kept).
        data: an :class:`nlid.IOData` (every experiment counts) or a ``(y, u)`` tuple. NaN
            outputs are skipped as the filters skip them; the count is in the info and a
            warning names it.
        kind: ``"ekf"``, ``"ukf"`` or ``"pf"`` (see above).
        structure: ``"scalar"`` (one factor times the recipe ``Q`` and one times ``R``),
            ``"diagonal"``, ``"full"`` (Cholesky factors), ``"Q"`` or ``"R"`` (a factor on
            that one only).
        objective: ``"loglik"`` or ``"prediction"``. The prediction error depends on ``Q``
            and ``R`` only through their ratio for a linear model, so its optimum fixes the
            ratio; prefer ``"loglik"`` when the scales matter.
        correct_every: correction period in samples (as for :func:`nlid.run_filter`).
        max_iter: L-BFGS-B iterations.
        shrinkage: with ``objective="prediction"``, the weight ``w`` of a pull towards the
            form's own noise: the search minimises ``V(θ)/V(θ₀) + w·mean((θ − θ₀)²)`` in the
            log-factors ``θ`` (default 1e-3: moving every factor by e costs 0.1 % of the
            starting error). The prediction error is often flat over decades of ``Q``; without
            the pull a 0.1 % gain on the training record can shrink ``Q`` 10⁴-fold and predict
            worse on other records (the Hammerstein-Wiener form of the measured robot arm: a
            10-step fit of 81.6 % on the other half with its own noise, 77.5 % tuned without
            it). 0 disables it. The likelihood objective has no pull.
        return_info: also return a :class:`TuneInfo`.
        **options: passed to :func:`nlid.estimator` (``x0``, ``P0``, ``alpha``, ...).

    Returns:
        The new form (same ``f``, ``h``, ``x0``, ``P0``, names and source) with tuned ``Q``,
        ``R``, ``S``; with ``return_info=True`` the pair ``(form, info)``.

    Raises:
        ValueError: an unknown ``kind``, ``structure`` or ``objective``; a record too short for
            the correction interval (fewer than two finite corrections); data that do not fit
            the form.

    Example:
        >>> ss2 = nlid.tune_noise(model.state_space(), data, "ekf", "diagonal")  # doctest: +SKIP
        >>> res = nlid.run_filter(nlid.estimator(ss2, "ekf"), data)  # doctest: +SKIP
    """
    if not isinstance(ss, StateSpaceForm):
        raise TypeError(f"'ss' must be an nlid.StateSpaceForm; got {type(ss).__name__}")
    if not isinstance(kind, str) or kind.lower() not in ("ekf", "ukf", "pf"):
        raise ValueError(f"'kind' must be 'ekf', 'ukf' or 'pf'; got {kind!r}")
    if structure not in _STRUCTURES:
        raise ValueError(f"'structure' must be one of {_STRUCTURES}; got {structure!r}")
    if objective not in _OBJECTIVES:
        raise ValueError(f"'objective' must be one of {_OBJECTIVES}; got {objective!r}")
    if int(correct_every) != correct_every or correct_every < 1:
        raise ValueError(f"'correct_every' must be a positive integer; got {correct_every!r}")
    shrinkage = check_positive(shrinkage, "shrinkage", allow_zero=True)
    every = int(correct_every)
    filt = estimator(ss, kind.lower(), **options)
    recs = prepare_data(data, ss.nu)
    ny = ss.ny
    n_corr = n_skip = 0
    for y, _, _ in recs:
        if y.shape[1] != ny:
            raise ValueError(f"The data have {y.shape[1]} output(s) but the form has {ny}")
        due = (np.arange(y.shape[0]) % every) == 0
        fin = np.all(np.isfinite(y), axis=1)
        n_corr += int(np.sum(due & fin))
        n_skip += int(np.sum(due & ~fin))
    n_samples = sum(y.shape[0] for y, _, _ in recs)
    if n_corr < 2 or n_samples < 2 * every:
        raise ValueError(
            f"The record is too short for correct_every={every}: {n_samples} samples give "
            f"{n_corr} finite correction(s); at least two whole correction intervals are needed")
    if n_skip:
        warnings.warn(f"tune_noise: {n_skip} due measurement(s) hold NaN and are skipped (as "
                      "the filters skip them)", UserWarning, stacklevel=2)

    Lq0 = psd_factor(ss.Q, "Q")
    Lr0 = np.linalg.cholesky(ss.R)
    C = None if ss.S is None else _correlation(Lq0, Lr0, np.asarray(ss.S))
    par = _Param(structure, Lq0, Lr0)
    core = filt.core
    st0 = filt.core_state
    spec, _ = filt.measurement_model(None)
    meas_static = ((spec, tuple(range(ny)), True),)
    rates = ((jnp.asarray(every, jnp.int32), jnp.asarray(0, jnp.int32)),)
    run = partial(_scan_impl, core, meas_static, False, False)
    jitter = jnp.asarray(getattr(filt, "jitter", 0.0))
    pf = core.kind == "pf"
    Params = {"ekf": EKFParams, "ukf": UKFParams, "pf": PFParams}[core.kind]
    arrays = [(jnp.asarray(y), jnp.asarray(u)) for y, u, _ in recs]
    n_fin = sum(int(np.sum(np.all(np.isfinite(y), axis=1))) for y, _, _ in recs)

    def both(th: jax.Array, scale: jax.Array) -> jax.Array:
        """[mean negative log-likelihood per correction, mean squared prediction error]."""
        Lq, Lr = par.factors(th)
        Lq, Lr = jnp.exp(scale) * Lq, jnp.exp(scale) * Lr
        snoise, mnoise, _ = _noise_arrays(Lq, Lr, C, ny)
        params = Params(snoise, mnoise) if pf else Params(snoise, mnoise, jitter)
        nll = jnp.zeros(())
        sse = jnp.zeros(())
        bad = jnp.zeros((), bool)
        for Y, U in arrays:
            outs = run(params, (mnoise,), rates, st0, Y, U, ())
            yhat, ll, status = outs[4], outs[5], outs[6]
            bad = bad | jnp.any(status != 0)
            nll = nll - jnp.sum(ll)
            err = jnp.where(jnp.isfinite(Y), Y - yhat, 0.0)
            sse = sse + jnp.sum(err * err)
        total = jnp.stack([nll / n_corr, sse / n_fin])
        return jnp.where(bad | ~jnp.isfinite(total), jnp.inf, total)

    # One compiled gradient per objective, by reverse mode through the whole-record scan.
    which = {"loglik": 0, "prediction": 1}
    rev = {k: jax.jit(jax.value_and_grad(lambda t, sc, k=k: both(t, sc)[k], argnums=(0, 1)))
           for k in (0, 1)}

    def vg(th: jax.Array, scale: jax.Array, obj: str) -> tuple[Any, tuple[Any, Any]]:
        return rev[which[obj]](th, scale)

    both_jit = jax.jit(both)

    def v_only(th: jax.Array, scale: jax.Array, obj: str) -> Any:
        return both_jit(th, scale)[which[obj]]

    zero = jnp.zeros(())
    fd_used = [False]

    def guarded(call: Any, value_at: Any) -> Any:
        big = [np.inf]

        def fun(th: np.ndarray) -> tuple[float, np.ndarray]:
            if fd_used[0]:
                v, g = value_at(th), np.full(th.shape, np.nan)
            else:
                v, g = call(th)
            v, g = float(v), np.asarray(g, float)
            if np.isfinite(v) and not np.all(np.isfinite(g)):
                # The filter ran but its derivative did not (the square-root UKF differentiates
                # QR and Cholesky factors, whose derivatives do not exist where a covariance is
                # singular, as K Λ Kᵀ is): central differences of the value instead.
                fd_used[0] = True
                g = np.zeros_like(th)
                for i in range(th.size):
                    step = 1e-4 * max(1.0, abs(float(th[i])))
                    e = np.zeros_like(th)
                    e[i] = step
                    g[i] = (float(value_at(th + e)) - float(value_at(th - e))) / (2 * step)
            if not np.isfinite(v) or not np.all(np.isfinite(g)):
                # A trial point where the filter failed: a large value sends the line search
                # back (the filter's checks are not loosened).
                return (1e10 if not np.isfinite(big[0]) else abs(big[0]) * 10 + 1e3), 0 * g
            big[0] = v if not np.isfinite(big[0]) else max(big[0], v)
            return v, g

        return fun

    def fun_theta(th: np.ndarray) -> tuple[Any, Any]:
        v, (g, _) = vg(jnp.asarray(th), zero, objective)
        return v, g

    v0 = float(v_only(jnp.asarray(par.theta0), zero, objective) if pf
               else vg(jnp.asarray(par.theta0), zero, objective)[0])
    if not np.isfinite(v0):
        raise ValueError(
            "The filter fails with the form's own noise on this record (divergence or a "
            "non-positive-definite innovation covariance); give a better starting Q, R or P0")
    # The prediction error is often flat over decades of Q (between corrections a small Q and
    # a tiny one predict alike on the training record, not on another): the searched value is
    # V/V0 + shrinkage·mean((θ − θ0)²), a weak pull towards the form's own noise (in the
    # log-factors: a factor e costs shrinkage/n of the starting error).
    th0 = np.asarray(par.theta0, float)
    w_pen = float(shrinkage) if objective == "prediction" else 0.0
    v_scale = abs(v0) if objective == "prediction" and v0 != 0 else 1.0

    def penalised(v: float, th: np.ndarray) -> float:
        return v / v_scale + w_pen * float(np.mean((th - th0) ** 2))

    def fun_pen(th: np.ndarray) -> tuple[float, np.ndarray]:
        v, g = fun_theta(th)
        return (penalised(float(v), th),
                np.asarray(g, float) / v_scale + 2.0 * w_pen * (th - th0) / th.size)

    fun = guarded(fun_pen, lambda th: penalised(float(v_only(jnp.asarray(th), zero,
                                                             objective)), th))
    if pf:
        opt = _minimize_without_gradient(
            lambda th: penalised(float(v_only(jnp.asarray(th), zero, objective)), th),
            par.theta0, max_iter)
    else:
        opt = sopt.minimize(fun, par.theta0, jac=True, method="L-BFGS-B",
                            options={"maxiter": int(max_iter)})
    th = opt.x if float(opt.fun) <= penalised(v0, th0) else par.theta0
    v_end = float(v_only(jnp.asarray(th), zero, objective))
    scale = 0.0
    if pf and objective == "prediction" and structure in ("scalar", "diagonal", "full"):
        sc = sopt.minimize_scalar(
            lambda sv: _finite(float(v_only(jnp.asarray(th), jnp.asarray(sv), "loglik"))),
            bounds=(-3.0, 3.0), method="bounded", options={"maxiter": int(max_iter)})
        scale = float(sc.x) if sc.fun < _finite(float(v_only(jnp.asarray(th), zero,
                                                                "loglik"))) else 0.0
        scale = _keep_prediction(scale, v_end, v_only, th)
    elif objective == "prediction" and structure in ("scalar", "diagonal", "full"):
        # The prediction error fixes only the ratio of Q to R (exactly so for a linear model);
        # the common scale is then the one that maximises the innovations' likelihood.
        def fun_scale(sv: np.ndarray) -> tuple[Any, Any]:
            v, (_, g) = vg(jnp.asarray(th), jnp.asarray(sv[0]), "loglik")
            return v, np.reshape(g, (1,))

        def scale_value(sv: np.ndarray) -> Any:
            return v_only(jnp.asarray(th), jnp.asarray(sv[0]), "loglik")

        so = sopt.minimize(guarded(fun_scale, scale_value), np.zeros(1), jac=True,
                           method="L-BFGS-B",
                           options={"maxiter": int(max_iter)})
        scale = _keep_prediction(float(so.x[0]), v_end, v_only, th)
    Lq, Lr = (np.exp(scale) * np.asarray(a) for a in par.factors(jnp.asarray(th)))
    Q = Lq @ Lq.T
    R = Lr @ Lr.T
    S = None if C is None else Lq @ C @ Lr.T
    new = dataclasses.replace(ss, Q=0.5 * (Q + Q.T), R=0.5 * (R + R.T), S=S)
    if not return_info:
        return new
    final = float(v_only(jnp.asarray(th), jnp.asarray(scale), objective))
    info = TuneInfo(objective, v0, min(final, v0), int(opt.nit), bool(opt.success),
                    str(opt.message), int(th.size), n_corr, n_skip, np.asarray(th),
                    fd_used[0])
    return new, info


def _finite(v: float) -> float:
    """``v``, or a large value where the filter failed (the searches then step back)."""
    return v if np.isfinite(v) else 1e300


def _minimize_without_gradient(fun: Any, theta0: np.ndarray, max_iter: int) -> Any:
    """Nelder-Mead for the particle filter's objective (see :func:`tune_noise`).

    Resampling makes the particle filter's output piecewise constant in the noise, so it has no
    useful derivative; with the key fixed (the same random numbers at every trial) the
    objective is a deterministic function that a simplex search handles. The simplex starts
    with steps of 1 in the log-factors (a factor e on each).
    """
    n = theta0.size
    simplex = np.vstack([theta0] + [theta0 + np.eye(n)[i] for i in range(n)])
    return sopt.minimize(lambda th: _finite(fun(th)), theta0, method="Nelder-Mead",
                         options={"maxiter": int(max_iter) * max(n, 1), "initial_simplex": simplex,
                                  "xatol": 1e-2, "fatol": 1e-6})


def _keep_prediction(scale: float, v_end: float, v_only: Any, th: np.ndarray) -> float:
    """The common scale, unless it worsens the prediction error it was meant to leave alone.

    For a linear model the prediction error depends on Q/R only, so the scale changes nothing;
    through a nonlinear model it does, and a likelihood-optimal scale that predicts worse
    (by more than 0.1 %) is dropped.
    """
    if scale == 0.0:
        return scale
    v = float(v_only(jnp.asarray(th), jnp.asarray(scale), "prediction"))
    return scale if np.isfinite(v) and v <= v_end * (1 + 1e-3) else 0.0
