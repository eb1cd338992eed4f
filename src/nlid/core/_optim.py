"""Nonlinear least squares with JAX Jacobians: Gauss-Newton, adaptive GN and Levenberg-Marquardt.

The criterion is the toolbox's

    V(θ) = (1/m) Σ r_i(θ)² + λ (θ − θ*)ᵀ R (θ − θ*),

minimised over the free parameters, optionally inside box bounds. All searches work on the
augmented residual ``ρ(θ) = [r(θ)/√m ; √λ L(θ − θ*)]`` (``LᵀL = R``), for which ``V = ‖ρ‖²``,
so the Gauss-Newton model, damping and termination tests are the same with or without
regularisation.

Search methods (the toolbox's names; the bookkeeping constants are MATLAB's documented defaults
where it documents them; the others, such as the bisection counts, are choices of this module):

* ``"gn"``: subspace Gauss-Newton. Singular values of J below ``1e4·eps·max(m, p)·‖J‖`` are
  dropped; the step is halved up to 25 times until V decreases.
* ``"gna"``: adaptive subspace Gauss-Newton. Eigenvalues of JᵀJ below ``γ·λ_max`` are ignored;
  γ starts at 1e-4, is doubled when 5 bisections fail and divided by 4 after a full step.
* ``"lm"``: Levenberg-Marquardt with Marquardt's scaling, ``(JᵀJ + δ·diag(JᵀJ)) s = −Jᵀρ``; δ
  starts at 1e-3, grows ×10 until V decreases and shrinks ÷10 after a success.
* ``"auto"``: each iteration tries the GN direction, then LM.
* ``"trf"``: SciPy's trust-region-reflective solver, fed the same JAX Jacobian (handles bounds
  natively).

Bounds are handled by projection onto the box for the GN/LM family (a step that leaves the box is
clipped, then line-searched as usual).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from ._failure import EstimationError, ResidualLayout
from ._progress import progress_bar

__all__ = ["least_squares", "LSQResult"]

Method = Literal["lm", "gn", "gna", "auto", "trf"]
_METHODS = ("lm", "gn", "gna", "auto", "trf")


@dataclass
class LSQResult:
    """Outcome of :func:`least_squares`.

    Attributes:
        theta: the estimate (p,).
        cost: final criterion V (mean squared residual plus regularisation).
        residuals: residual vector r (m,) at ``theta``, without regularisation rows.
        jacobian: ∂r/∂θ (m, p) at ``theta``.
        n_iter: number of iterations taken.
        n_fev: number of residual evaluations (Jacobian evaluations counted separately).
        n_jev: number of Jacobian evaluations.
        termination: why the search stopped, in words.
        history: V before the first and after every iteration.
        success: False only if the search stopped without any decrease being possible *and* the
            gradient was not small; reaching ``max_iter`` is not a failure.
        method: the search method used.
        elapsed_s: wall-clock time of the search.
    """

    theta: np.ndarray
    cost: float
    residuals: np.ndarray
    jacobian: np.ndarray
    n_iter: int
    n_fev: int
    n_jev: int
    termination: str
    history: list[float] = field(default_factory=list)
    success: bool = True
    method: str = "lm"
    elapsed_s: float = 0.0


def _reg_factor(R: Any, p: int) -> np.ndarray:
    if R is None:
        return np.eye(p)
    R = np.asarray(R, dtype=float)
    if R.ndim == 0:
        R = np.full(p, float(R))
    if R.ndim == 1:
        if R.shape != (p,) or np.any(R < 0):
            raise ValueError(f"regularization weights R must be {p} non-negative numbers; got {R}")
        return np.diag(np.sqrt(R))
    if R.shape != (p, p):
        raise ValueError(f"regularization matrix R must be ({p}, {p}); got {R.shape}")
    try:
        return np.linalg.cholesky(R).T
    except np.linalg.LinAlgError:
        raise ValueError("regularization matrix R must be positive definite") from None


def least_squares(
    residual_fn: Callable[[jax.Array], jax.Array],
    theta0: Any,
    *,
    method: Method = "lm",
    max_iter: int = 20,
    lower: Any = None,
    upper: Any = None,
    regularization: tuple[float, Any, Any] | None = None,
    jac_fn: Callable[[jax.Array], jax.Array] | None = None,
    ftol: float = 1e-5,
    xtol: float = 1e-6,
    progress: bool = True,
    desc: str = "estimation",
    layout: ResidualLayout | None = None,
) -> LSQResult:
    """Minimise ``mean(residual_fn(θ)²)`` (plus regularisation) by a Gauss-Newton-type search.

    Args:
        residual_fn: pure JAX function ``θ (p,) -> r (m,)``; it is jit-compiled here.
        theta0: initial parameters (p,).
        method: ``"lm"``, ``"gn"``, ``"gna"``, ``"auto"`` or ``"trf"`` (see the module docs).
        max_iter: maximum number of iterations (MATLAB's MaxIterations, default 20).
        lower, upper: optional bounds (p,) (``-inf``/``inf`` allowed).
        regularization: ``(lam, theta_star, R)``: adds ``lam (θ-θ*)ᵀ R (θ-θ*)``; ``R`` may be
            ``None`` (identity), a vector of weights or a (p, p) matrix.
        jac_fn: optional ``θ -> ∂r/∂θ`` (m, p); the default is ``jax.jacfwd(residual_fn)``.
        ftol: stop when the relative improvement predicted by the Gauss-Newton model (or
            achieved) falls below ``ftol`` (MATLAB's FunctionTolerance).
        xtol: stop when ``‖Δθ‖ <= xtol (xtol + ‖θ‖)`` (StepTolerance).
        progress: show a tqdm bar with the loss per iteration.
        desc: label of the progress bar.
        layout: what the residuals are (subject, samples per experiment, advice), for the
            messages of a failed start; by default the residuals are named by index.

    Returns:
        :class:`LSQResult`.

    Raises:
        ValueError: bad arguments (method, bounds, a non-finite ``theta0``, residual shapes).
        EstimationError: the residuals are non-finite at ``theta0``, their squares overflow
            there, or the Jacobian is non-finite at a point the search reached; the message
            names the first bad sample (see ``layout``).
    """
    if method not in _METHODS:
        raise ValueError(f"'method' must be one of {_METHODS}; got {method!r}")
    if int(max_iter) != max_iter or max_iter < 0:
        raise ValueError(f"'max_iter' must be a non-negative integer; got {max_iter!r}")
    theta = np.array(theta0, dtype=float).reshape(-1)
    p = theta.size
    if not np.all(np.isfinite(theta)):
        raise ValueError("'theta0' must be finite")
    lo = np.full(p, -np.inf) if lower is None else np.broadcast_to(np.asarray(lower, float), (p,))
    hi = np.full(p, np.inf) if upper is None else np.broadcast_to(np.asarray(upper, float), (p,))
    if np.any(lo > hi):
        raise ValueError("'lower' must not exceed 'upper'")
    if np.any(theta < lo) or np.any(theta > hi):
        bad = np.flatnonzero((theta < lo) | (theta > hi))
        raise ValueError(f"'theta0' lies outside the bounds at positions {bad.tolist()}")

    r_jit = jax.jit(residual_fn)
    J_jit = jax.jit(jac_fn if jac_fn is not None else jax.jacfwd(residual_fn))
    t_start = time.perf_counter()

    if regularization is not None:
        lam, theta_star, R = regularization
        lam = float(lam)
        if lam < 0 or not np.isfinite(lam):
            raise ValueError(f"regularization lambda must be >= 0; got {lam}")
        theta_star = np.broadcast_to(np.asarray(theta_star, float), (p,)).copy()
        L = np.sqrt(lam) * _reg_factor(R, p)
    else:
        theta_star, L = np.zeros(p), np.zeros((0, p))

    counts = {"fev": 0, "jev": 0}

    def resid(th: np.ndarray) -> np.ndarray:
        counts["fev"] += 1
        return np.asarray(r_jit(jnp.asarray(th)))

    r0 = resid(theta)
    if r0.ndim != 1:
        raise ValueError(f"'residual_fn' must return a vector; it returned shape {r0.shape}")
    m = r0.size
    if m == 0:
        raise ValueError("'residual_fn' returned no residuals")
    sm = np.sqrt(m)
    lay = layout if layout is not None else ResidualLayout((m,))
    if not np.all(np.isfinite(r0)):
        n_bad = int(np.sum(~np.isfinite(r0)))
        raise EstimationError(
            f"{lay.subject} from the start values diverges (non-finite at "
            f"{lay.where(int(np.argmax(~np.isfinite(r0))))}; {n_bad} of {m} residuals): "
            f"{lay.hint}"
        )

    def aug(r: np.ndarray, th: np.ndarray) -> np.ndarray:
        return np.concatenate([r / sm, L @ (th - theta_star)])

    with np.errstate(over="ignore", invalid="ignore"):
        rho0 = aug(r0, theta)
        V0 = float(rho0 @ rho0)
    if not np.isfinite(V0):
        # Finite residuals whose squares overflow: the search could not compare costs.
        k = int(np.argmax(np.abs(r0)))
        raise EstimationError(
            f"{lay.subject} from the start values diverges (its error reaches "
            f"{abs(r0[k]):.3g} at {lay.where(k)} and the criterion overflows): {lay.hint}"
        )

    def cost_of(th: np.ndarray) -> tuple[float, np.ndarray]:
        r = resid(th)
        if not np.all(np.isfinite(r)):
            return np.inf, r
        # A diverging trial step can overflow the sum of squares: treat it as an infinite cost.
        with np.errstate(over="ignore", invalid="ignore"):
            rho = aug(r, th)
            V = float(rho @ rho)
        return (V if np.isfinite(V) else np.inf), r

    def jac(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        counts["jev"] += 1
        Jr = np.asarray(J_jit(jnp.asarray(th)))
        if Jr.shape != (m, p):
            raise ValueError(f"the Jacobian has shape {Jr.shape}; expected ({m}, {p})")
        if not np.all(np.isfinite(Jr)):
            row = int(np.argmax(~np.all(np.isfinite(Jr), axis=1)))
            when = ("at the start values" if counts["jev"] == 1
                    else f"after {counts['jev'] - 1} iteration(s)")
            raise EstimationError(
                f"the derivatives of {lay.subject} with respect to the parameters are "
                f"non-finite {when} (first at {lay.where(row)}): the model overflows or is not "
                f"differentiable at these values; {lay.hint}"
            )
        return Jr, np.vstack([Jr / sm, L])

    if method == "trf":
        return _trf(resid, jac, theta, lo, hi, aug, max_iter, ftol, xtol, counts, t_start,
                    progress, desc)

    r, rho, V = r0, rho0, V0
    history = [V]
    delta = 1e-3  # LM damping (LMStartValue)
    gamma = 1e-4  # gna eigenvalue tolerance (InitialGnaTolerance)
    termination = "Maximum number of iterations reached."
    success = True
    it = 0
    bar = progress_bar(progress, total=max_iter, desc=desc)
    try:
        for it in range(1, max_iter + 1):
            Jr, Ja = jac(theta)
            g = Ja.T @ rho
            H = Ja.T @ Ja
            if np.max(np.abs(g)) <= 1e-14 * max(1.0, V):
                termination = "Gradient is (numerically) zero: a stationary point was reached."
                it -= 1
                break
            accepted = False
            new = None
            tried: list[str] = (["gn", "lm"] if method == "auto" else [method])
            for meth in tried:
                if meth == "lm":
                    new, delta = _lm_step(theta, rho, Ja, H, g, V, delta, lo, hi, cost_of)
                elif meth == "gn":
                    new = _gn_step(theta, Ja, rho, V, lo, hi, cost_of)
                else:
                    new, gamma = _gna_step(theta, H, g, V, gamma, lo, hi, cost_of)
                if new is not None:
                    accepted = True
                    break
            if not accepted:
                termination = "No improvement along the search direction with line search."
                success = bool(np.linalg.norm(g) < 1e-6 * max(1.0, V))
                it -= 1
                break
            theta_new, V_new, r_new, predicted, direction_norm = new
            improvement = (V - V_new) / max(V, 1e-300)
            theta, V, r = theta_new, V_new, r_new
            rho = aug(r, theta)
            history.append(V)
            bar.set_postfix(loss=f"{V:.5g}")
            bar.update(1)
            # The step test uses the search direction before any bisection: a step shortened by
            # the line search says nothing about convergence.
            if direction_norm <= xtol * (xtol + np.linalg.norm(theta)):
                termination = "Change in parameters was less than the specified tolerance."
                break
            if predicted < ftol and improvement < ftol:
                termination = "Near (local) minimum, (norm(g) < tol)."
                break
    finally:
        bar.close()
    Jr, _ = jac(theta)
    return LSQResult(theta=theta, cost=V, residuals=r, jacobian=Jr, n_iter=it,
                     n_fev=counts["fev"], n_jev=counts["jev"], termination=termination,
                     history=history, success=success, method=method,
                     elapsed_s=time.perf_counter() - t_start)


def _line_search(theta, direction, V, lo, hi, cost_of, max_bisect):
    """Halve the step until V decreases; returns (theta, V, r, n_bisections) or None."""
    alpha = 1.0
    for k in range(max_bisect + 1):
        cand = np.clip(theta + alpha * direction, lo, hi)
        Vc, rc = cost_of(cand)
        if Vc < V:
            return cand, Vc, rc, k
        alpha *= 0.5
    return None


def _predicted_rel(Ja, rho, step, V):
    """Relative decrease predicted by the Gauss-Newton model for ``step``."""
    lin = rho + Ja @ step
    return max(0.0, (V - float(lin @ lin)) / max(V, 1e-300))


def _gn_step(theta, Ja, rho, V, lo, hi, cost_of):
    U, s, Vt = np.linalg.svd(Ja, full_matrices=False)
    tol = 1e4 * np.finfo(float).eps * max(Ja.shape) * (s[0] if s.size else 0.0)
    keep = s > tol
    step = -(Vt[keep].T @ ((U[:, keep].T @ rho) / s[keep]))
    found = _line_search(theta, step, V, lo, hi, cost_of, 25)
    if found is None:
        return None
    cand, Vc, rc, _ = found
    return cand, Vc, rc, _predicted_rel(Ja, rho, step, V), float(np.linalg.norm(step))


def _gna_step(theta, H, g, V, gamma, lo, hi, cost_of):
    w, Q = np.linalg.eigh(H)
    lmax = max(float(w[-1]), 1e-300)
    while gamma <= 1.0:
        keep = w > gamma * lmax
        step = -(Q[:, keep] @ ((Q[:, keep].T @ g) / w[keep]))
        found = _line_search(theta, step, V, lo, hi, cost_of, 5)
        if found is not None:
            cand, Vc, rc, nb = found
            if nb == 0:
                gamma = max(gamma / 4.0, 1e-12)
            predicted = max(0.0, -(2 * g @ step + step @ H @ step)) / max(V, 1e-300)
            return (cand, Vc, rc, predicted, float(np.linalg.norm(step))), gamma
        gamma *= 2.0
    return None, 1e-4


def _lm_step(theta, rho, Ja, H, g, V, delta, lo, hi, cost_of):
    d = np.diag(H).copy()
    d = np.maximum(d, 1e-12 * max(1.0, float(d.max(initial=0.0))))
    for _ in range(30):
        try:
            step = -np.linalg.solve(H + delta * np.diag(d), g)
        except np.linalg.LinAlgError:
            delta *= 10.0
            continue
        cand = np.clip(theta + step, lo, hi)
        Vc, rc = cost_of(cand)
        if Vc < V:
            predicted = _predicted_rel(Ja, rho, cand - theta, V)
            return ((cand, Vc, rc, predicted, float(np.linalg.norm(step))),
                    max(delta / 10.0, 1e-12))
        delta *= 10.0
    return None, 1e-3


def _trf(resid, jac, theta, lo, hi, aug, max_iter, ftol, xtol, counts, t_start, progress, desc):
    from scipy.optimize import least_squares as sp_lsq

    history: list[float] = []
    bar = progress_bar(progress, desc=desc)

    def fun(th):
        r = resid(th)
        rho = aug(r, th)
        history.append(float(rho @ rho))
        bar.set_postfix(loss=f"{history[-1]:.5g}")
        bar.update(1)
        return rho

    try:
        out = sp_lsq(fun, theta, jac=lambda th: jac(th)[1], bounds=(lo, hi), method="trf",
                     ftol=ftol, xtol=xtol, max_nfev=max(1, max_iter) * 5 + 1, x_scale="jac")
    finally:
        bar.close()
    th = out.x
    r = resid(th)
    rho = aug(r, th)
    Jr, _ = jac(th)
    return LSQResult(theta=th, cost=float(rho @ rho), residuals=r, jacobian=Jr,
                     n_iter=int(out.njev if out.njev is not None else out.nfev),
                     n_fev=counts["fev"], n_jev=counts["jev"], termination=str(out.message),
                     history=history, success=bool(out.status > 0), method="trf",
                     elapsed_s=time.perf_counter() - t_start)
