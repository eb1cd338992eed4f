"""Extended Kalman filter: pure predict/correct functions.

Equations (those of MATLAB's ``extendedKalmanFilter``, plus correlated noise):

* predict (additive noise): ``F = ∂f/∂x``, ``x ← f(x)``, ``P ← F P Fᵀ + Q``;
  non-additive ``f(x, u, w)``: ``P ← F P Fᵀ + G Q Gᵀ`` with ``G = ∂f/∂w`` at ``w = 0``.
* correct: ``H = ∂h/∂x``, ``Pyy = H P Hᵀ + R`` (non-additive: ``M R Mᵀ``, ``M = ∂h/∂v``),
  ``K = P Hᵀ Pyy⁻¹`` by Cholesky solves, ``x ← x + K (y − h(x))`` and the Joseph form
  ``P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ``, which stays symmetric positive semi-definite.
* correlated noise ``S = E[w_k v_kᵀ]`` (same step): the prediction that follows a correction
  with ``y_k`` uses the decorrelated model ``f̃(x) = f(x) + S R⁻¹ (y_k − h(x))`` and
  ``Q̃ = Q − S R⁻¹ Sᵀ``; for a linear model this is exactly the Kalman filter with correlated
  noise (predictor gain ``(F P Hᵀ + S)(H P Hᵀ + R)⁻¹``). Predictions without a correction at that
  step use plain ``f`` and the full ``Q``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ._batched_linalg import bmm
from ._common import (
    STATUS_INNOVATION,
    chol_checked,
    chol_solve,
    finite_status,
    gauss_loglik,
    mm,
    symmetrize,
)
from ._spec import MeasNoise, MeasSpec, StateNoise, StateSpec, jacobian, value_and_jacobian

__all__ = ["GaussInfo", "ekf_predict", "ekf_correct", "EKFCore"]


class GaussInfo(NamedTuple):
    """What a correction reports: innovation, its covariance, log-likelihood, status."""

    innovation: jax.Array
    innovation_cov: jax.Array
    loglik: jax.Array
    status: jax.Array


def _meas_linearize(
    meas: MeasSpec, x: jax.Array, u: jax.Array, args: tuple
) -> tuple[jax.Array, jax.Array, jax.Array | None]:
    """``h(x)``, ``H = ∂h/∂x`` and (non-additive noise) ``M = ∂h/∂v`` at ``v = 0``."""
    if meas.additive:
        if meas.jacobian is not None:
            z = meas(x, u, None, args)
            H = jnp.asarray(meas.jacobian(x, u, *args)).reshape(meas.ny, x.shape[0])
        else:
            z, H = value_and_jacobian(lambda xx: meas(xx, u, None, args), x, meas.method)
        return z, H, None
    z = meas(x, u, None, args)
    v0 = jnp.zeros(meas.nv)
    if meas.jacobian is not None:
        H, M = meas.jacobian(x, u, v0, *args)
        H = jnp.asarray(H).reshape(meas.ny, x.shape[0])
        M = jnp.asarray(M).reshape(meas.ny, meas.nv)
    else:
        H = jacobian(lambda xx: meas(xx, u, v0, args), x, meas.method)
        M = jacobian(lambda vv: meas(x, u, vv, args), v0, meas.method)
    return z, H, M


def ekf_predict(
    state: StateSpec,
    decor: MeasSpec | None,
    noise: StateNoise,
    x: jax.Array,
    P: jax.Array,
    u: jax.Array,
    args: tuple,
    yc: jax.Array,
    g: jax.Array,
    batched: bool = False,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """One EKF time update.

    Args:
        state: the state-transition spec.
        decor: the measurement the cross-covariance ``S`` refers to, or ``None`` (no ``S``).
        noise: process-noise arrays.
        x, P: the current estimate and covariance (after the correction at this step, if any).
        u: input at this step; args: extra arguments of ``f``/``h``.
        yc: the measurement used at this step (anything finite when ``g = 0``).
        g: 1.0 if a correction with ``yc`` happened at this step (use ``f̃``, ``Q̃``), else 0.0.
        batched: the step runs under ``vmap`` over many filters: matrix products as ``dot``
            (see ``_batched_linalg``) instead of the single filter's multiply-and-sum.

    Returns:
        ``x(k+1|k)``, ``P(k+1|k)``, the cross-covariance ``Cov(x_k, x_{k+1}) = P Fᵀ`` (for the
        RTS smoother) and a status code.
    """
    mul = bmm if batched else mm
    if state.additive:
        def ft(xx: jax.Array) -> jax.Array:
            out = state(xx, u, None, args)
            if decor is not None:
                out = out + g * (noise.SRi @ (yc - decor(xx, u, None, args)))
            return out

        if state.jacobian is not None:
            xn = ft(x)
            F = jnp.asarray(state.jacobian(x, u, *args)).reshape(state.nx, state.nx)
            if decor is not None:
                _, H, _ = _meas_linearize(decor, x, u, args)
                F = F - g * (noise.SRi @ H)
        else:
            xn, F = value_and_jacobian(ft, x, state.method)
        Qe = noise.Q if decor is None else g * noise.Qt + (1.0 - g) * noise.Q
    else:
        w0 = jnp.zeros(state.nw)
        xn = state(x, u, w0, args)
        if state.jacobian is not None:
            F, G = state.jacobian(x, u, w0, *args)
            F = jnp.asarray(F).reshape(state.nx, state.nx)
            G = jnp.asarray(G).reshape(state.nx, state.nw)
        else:
            F = jacobian(lambda xx: state(xx, u, w0, args), x, state.method)
            G = jacobian(lambda ww: state(x, u, ww, args), w0, state.method)
        Qe = mul(mul(G, noise.Q), G.T)
    cross = mul(P, F.T)
    Pn = symmetrize(mul(F, cross) + Qe)
    return xn, Pn, cross, finite_status(xn, Pn)


def ekf_correct(
    meas: MeasSpec,
    noise: MeasNoise,
    x: jax.Array,
    P: jax.Array,
    y: jax.Array,
    u: jax.Array,
    args: tuple,
    jitter: jax.Array | float = 0.0,
    batched: bool = False,
) -> tuple[jax.Array, jax.Array, GaussInfo]:
    """One EKF measurement update (Joseph form). Returns ``x(k|k)``, ``P(k|k)`` and the info.

    ``batched``: as for :func:`ekf_predict`.
    """
    mul = bmm if batched else mm
    z, H, M = _meas_linearize(meas, x, u, args)
    Re = noise.R if M is None else mul(mul(M, noise.R), M.T)
    Pxy = mul(P, H.T)
    Pyy = symmetrize(mul(H, Pxy) + Re)
    Ly, ok = chol_checked(Pyy, jitter)
    K = chol_solve(Ly, Pxy.T).T
    e = y - z
    xn = x + K @ e
    A = jnp.eye(x.shape[0]) - mul(K, H)
    # Joseph form (I − K H) P (I − K H)ᵀ + K R Kᵀ: a sum of PSD terms, unlike P − K Pxyᵀ.
    Pn = symmetrize(mul(mul(A, P), A.T) + mul(mul(K, Re + jitter * jnp.eye(Re.shape[0])), K.T))
    ll = gauss_loglik(e, Ly)
    status = jnp.where(ok, finite_status(xn, Pn), STATUS_INNOVATION).astype(jnp.int32)
    return xn, Pn, GaussInfo(e, Pyy, ll, status)


class EKFParams(NamedTuple):
    snoise: StateNoise
    mnoise: MeasNoise
    jitter: jax.Array


@dataclass(frozen=True)
class EKFCore:
    """The EKF as pure functions over a state pytree ``(x, P)`` (hashable: a jit cache key)."""

    state: StateSpec
    meas: MeasSpec
    correlated: bool
    # Run under vmap over a fleet (products as dot; see _batched_linalg).
    batched: bool = False

    kind = "ekf"
    has_output = True

    def moments(self, st: Any) -> tuple[jax.Array, jax.Array]:
        return st[0], st[1]

    def from_moments(self, x: jax.Array, P: jax.Array) -> Any:
        return (x, P)

    def predict(self, params: EKFParams, st: Any, u: jax.Array, args: tuple, yc: jax.Array,
                g: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        decor = self.meas if self.correlated else None
        x, P, cross, status = ekf_predict(self.state, decor, params.snoise, st[0], st[1], u, args,
                                          yc, g, self.batched)
        return (x, P), cross, status

    def correct(self, params: EKFParams, st: Any, y: jax.Array, u: jax.Array, args: tuple,
                meas: MeasSpec | None = None, mnoise: MeasNoise | None = None
                ) -> tuple[Any, GaussInfo]:
        meas = self.meas if meas is None else meas
        mnoise = params.mnoise if mnoise is None else mnoise
        x, P, info = ekf_correct(meas, mnoise, st[0], st[1], y, u, args, params.jitter,
                                 self.batched)
        return (x, P), info

    def output(self, params: EKFParams, st: Any, u: jax.Array, args: tuple) -> jax.Array:
        return self.meas(st[0], u, None, args)
