"""Unscented Kalman filter in square-root form: pure predict/correct functions.

Sigma points and weights follow MATLAB's ``unscentedKalmanFilter``: with
``c = α²(n + κ)``, ``X₀ = x̂``, ``X_{±j} = x̂ ± √c L e_j`` (``P = L Lᵀ``), ``Wm₀ = 1 − n/c``,
``Wc₀ = Wm₀ + 1 − α² + β`` and ``W_i = 1/(2c)`` otherwise.

Why a rewritten (but algebraically identical) form: at MATLAB's default ``α = 1e-3`` the centre
weights are ≈ −10⁶, and the textbook sums ``Σ Wc_i (Y_i − ȳ)(Y_i − ȳ)ᵀ`` cancel catastrophically
and can lose positive definiteness. With ``d_i = Y_i − Y₀`` and ``m = Σ_{i≥1} W d_i`` the same
moments are

    ȳ = Y₀ + m,        Σ Wc_i (Y_i − ȳ)(Y_i − ȳ)ᵀ = Σ_{i≥1} W d_i d_iᵀ + (β − α²) m mᵀ,

a sum of positive semi-definite terms (for β ≥ α²) with no large weights. The filter propagates
a square-root factor ``L`` of ``P``: the predicted factor is the triangular factor of
``[√W d, √(β−α²) m, L_Q]`` (by QR, so rank deficiency is fine), and the corrected factor is that
of the Joseph-form terms ``[L − K Gᵀ, K·Reff]``, ``Reff = [√(2W) r, √(β−α²) m_z, L_R]``, where
``Pxy = L G`` and ``r`` are the symmetric second differences of the measurement sigma points
(the part of ``h`` the statistical linearisation ``H̃ = Pxyᵀ P⁻¹`` does not explain). Since
``Pyy = Gᵀ G + Reff Reffᵀ`` exactly, for a scalar measurement the same product is reached
without a QR by Potter's update ``L − K gᵀ/(1 + s)``, ``s = ‖Reff‖/√Pyy`` (a square root of
``P(k|k)`` that is not triangular; the next sigma points only need some square root). No
downdates, no inverses of ``P``; the result is positive semi-definite by construction and exact
for linear models.

Non-additive noise uses the augmented state ``[x; w]`` (predict) or ``[x; v]`` (correct).
Correlated noise ``S`` is handled by decorrelation as in the EKF (see ``_ekf``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from ._batched_linalg import tria_gram
from ._common import (
    STATUS_INNOVATION,
    chol_checked,
    chol_solve,
    finite_status,
    gauss_loglik,
    mm,
    symmetrize,
    tria,
)
from ._ekf import GaussInfo
from ._spec import MeasNoise, MeasSpec, StateNoise, StateSpec

__all__ = ["ut_constants", "ukf_predict", "ukf_correct", "UKFCore", "check_ut_parameters"]


def check_ut_parameters(alpha: float, beta: float, kappa: float, n: int) -> None:
    """Validate the unscented-transform parameters for an ``n``-dimensional sigma-point set."""
    for name, v in (("alpha", alpha), ("beta", beta), ("kappa", kappa)):
        if not np.isfinite(v):
            raise ValueError(f"{name!r} must be finite; got {v!r}")
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"'alpha' must be in (0, 1]; got {alpha!r}")
    if alpha**2 * (n + kappa) <= 0:
        raise ValueError(
            f"'kappa' must satisfy n + kappa > 0 (n = {n} sigma dimensions); got kappa={kappa!r}"
        )
    if beta < alpha**2:
        raise ValueError(
            f"'beta' must be >= alpha**2 = {alpha**2:.3g} (the square-root form needs a "
            f"non-negative centre covariance weight Wc0 - Wm0 + alpha**2 - 1); got beta={beta!r}"
        )


def ut_constants(n: int, alpha: float, beta: float, kappa: float) -> tuple[float, float, float]:
    """``(√c, W, β − α²)`` for ``n`` sigma dimensions."""
    c = alpha**2 * (n + kappa)
    return float(np.sqrt(c)), 1.0 / (2.0 * c), beta - alpha**2


def _sigma(x: jax.Array, L: jax.Array, sc: float) -> jax.Array:
    D = sc * L.T  # rows are the scaled columns of L
    return jnp.concatenate([x[None, :], x[None, :] + D, x[None, :] - D], axis=0)


def ukf_predict(
    state: StateSpec,
    decor: MeasSpec | None,
    noise: StateNoise,
    x: jax.Array,
    L: jax.Array,
    u: jax.Array,
    args: tuple,
    yc: jax.Array,
    g: jax.Array,
    ut: tuple[float, float, float],
    gram: bool = False,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """One square-root UKF time update; ``ut = (alpha, beta, kappa)``.

    ``gram``: the predicted factor as the Cholesky factor of the Gram matrix ``A Aᵀ + Q``
    instead of by QR of ``[A, L_Q]ᵀ`` (faster under ``vmap``; used for additive noise only, and
    only where ``Q`` is nonsingular, which makes the Gram matrix positive definite).

    Returns ``x(k+1|k)``, the factor ``L(k+1|k)``, ``Cov(x_k, x_{k+1})`` and a status code.
    """
    alpha, beta, kappa = ut
    nx = state.nx
    if state.additive:
        sc, W, gam = ut_constants(nx, alpha, beta, kappa)
        X = _sigma(x, L, sc)

        def ft(xx: jax.Array) -> jax.Array:
            out = state(xx, u, None, args)
            if decor is not None:
                out = out + g * (noise.SRi @ (yc - decor(xx, u, None, args)))
            return out

        Y = jax.vmap(ft)(X)
        dx = X[1:] - X[0]
        Lqe = noise.Lq if decor is None else g * noise.Lqt + (1.0 - g) * noise.Lq
        extra = [Lqe]
        Qe = noise.Q if decor is None else g * noise.Qt + (1.0 - g) * noise.Q
    else:
        nw = state.nw
        sc, W, gam = ut_constants(nx + nw, alpha, beta, kappa)
        La = jsl.block_diag(L, noise.Lq)
        Xa = _sigma(jnp.concatenate([x, jnp.zeros(nw)]), La, sc)
        Y = jax.vmap(lambda z: state(z[:nx], u, z[nx:], args))(Xa)
        dx = Xa[1:, :nx] - x
        extra, Qe = [], None
    d = Y[1:] - Y[0]
    m = W * jnp.sum(d, axis=0)
    xn = Y[0] + m
    A = jnp.concatenate([np.sqrt(W) * d.T, np.sqrt(gam) * m[:, None]], axis=1)
    # gram: the Cholesky factor of A Aᵀ + Q, positive definite for a nonsingular Q.
    Ln = tria_gram(A, Qe) if gram and extra else tria(jnp.concatenate([A, *extra], axis=1))
    # Cov(x_k, x_{k+1}): the sigma set of x is symmetric, so its mean offset is zero and the
    # (β − α²) term vanishes.
    cross = W * (dx.T @ d)
    return xn, Ln, cross, finite_status(xn, Ln)


def ukf_correct(
    meas: MeasSpec,
    noise: MeasNoise,
    x: jax.Array,
    L: jax.Array,
    y: jax.Array,
    u: jax.Array,
    args: tuple,
    ut: tuple[float, float, float],
    jitter: jax.Array | float = 0.0,
) -> tuple[jax.Array, jax.Array, GaussInfo]:
    """One square-root UKF measurement update. Returns ``x(k|k)``, ``L(k|k)`` and the info."""
    alpha, beta, kappa = ut
    n = x.shape[0]
    ny = meas.ny
    if meas.additive:
        sc, W, gam = ut_constants(n, alpha, beta, kappa)
        X = _sigma(x, L, sc)
        Z = jax.vmap(lambda xx: meas(xx, u, None, args))(X)
        na = n
    else:
        nv = meas.nv
        na = n + nv
        sc, W, gam = ut_constants(na, alpha, beta, kappa)
        La = jsl.block_diag(L, noise.Lr)
        Xa = _sigma(jnp.concatenate([x, jnp.zeros(nv)]), La, sc)
        Z = jax.vmap(lambda z: meas(z[:n], u, z[n:], args))(Xa)
    dz = Z[1:] - Z[0]
    dp, dm = dz[:na], dz[na:]
    mz = W * jnp.sum(dz, axis=0)
    zhat = Z[0] + mz
    Pyy = W * (dz.T @ dz) + gam * jnp.outer(mz, mz)
    if meas.additive:
        Pyy = Pyy + noise.R
    Pyy = symmetrize(Pyy)
    # Pxy = L G with G's row j = √c W (dz₊ⱼ − dz₋ⱼ) (only the state dimensions move x).
    G = sc * W * (dp[:n] - dm[:n])
    Pxy = L @ G
    Ly, ok = chol_checked(Pyy, jitter)
    K = chol_solve(Ly, Pxy.T).T
    e = y - zhat
    xn = x + K @ e
    # Factor of R_eff = Pyy − Gᵀ G: second differences of h along the state directions, the
    # noise directions (augmented case), the centre term and R.
    cols = [np.sqrt(2.0 * W) * (0.5 * (dp[:n] + dm[:n])).T, np.sqrt(gam) * mz[:, None]]
    if meas.additive:
        cols.append(noise.Lr)
    else:
        cols += [np.sqrt(W) * dp[n:].T, np.sqrt(W) * dm[n:].T]
    cols.append(jnp.sqrt(jitter) * jnp.eye(ny))
    Reff = jnp.concatenate(cols, axis=1)
    if ny == 1:
        # Potter's scalar square-root update: with Pyy = gᵀg + ‖Reff‖² (exact, see above) the
        # factor L − K gᵀ/(1 + s), s = ‖Reff‖/√Pyy, satisfies Ln Lnᵀ = L Lᵀ − K Pyy Kᵀ without
        # a QR factorisation. Ln is a square root of P(k|k) (not triangular), which is all the
        # sigma points need; s is formed from Reff directly, so nothing cancels as R → 0.
        s = jnp.sqrt(jnp.sum(Reff * Reff)) / Ly[0, 0]
        Ln = L - (K / (1.0 + s)) @ G.T
    else:
        Ln = tria(jnp.concatenate([L - K @ G.T, K @ Reff], axis=1))
    ll = gauss_loglik(e, Ly)
    status = jnp.where(ok, finite_status(xn, Ln), STATUS_INNOVATION).astype(jnp.int32)
    return xn, Ln, GaussInfo(e, Pyy, ll, status)


class UKFParams(NamedTuple):
    snoise: StateNoise
    mnoise: MeasNoise
    jitter: jax.Array


@dataclass(frozen=True)
class UKFCore:
    """The UKF as pure functions over a state pytree ``(x, L)`` with ``P = L Lᵀ``."""

    state: StateSpec
    meas: MeasSpec
    correlated: bool
    alpha: float = 1e-3
    beta: float = 2.0
    kappa: float = 0.0
    # Predicted factors by Cholesky of the Gram matrix (fleets whose Q factors are nonsingular).
    gram: bool = False

    kind = "ukf"
    has_output = True

    @property
    def ut(self) -> tuple[float, float, float]:
        return (self.alpha, self.beta, self.kappa)

    def moments(self, st: Any) -> tuple[jax.Array, jax.Array]:
        L = st[1]
        return st[0], mm(L, L.T)

    def from_moments(self, x: jax.Array, P: jax.Array) -> Any:
        return (x, P)  # callers pass a factor; see UnscentedKalmanFilter.covariance

    def predict(self, params: UKFParams, st: Any, u: jax.Array, args: tuple, yc: jax.Array,
                g: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        decor = self.meas if self.correlated else None
        x, L, cross, status = ukf_predict(self.state, decor, params.snoise, st[0], st[1], u, args,
                                          yc, g, self.ut, self.gram)
        return (x, L), cross, status

    def correct(self, params: UKFParams, st: Any, y: jax.Array, u: jax.Array, args: tuple,
                meas: MeasSpec | None = None, mnoise: MeasNoise | None = None
                ) -> tuple[Any, GaussInfo]:
        meas = self.meas if meas is None else meas
        mnoise = params.mnoise if mnoise is None else mnoise
        x, L, info = ukf_correct(meas, mnoise, st[0], st[1], y, u, args, self.ut, params.jitter)
        return (x, L), info

    def output(self, params: UKFParams, st: Any, u: jax.Array, args: tuple) -> jax.Array:
        return self.meas(st[0], u, None, args)
