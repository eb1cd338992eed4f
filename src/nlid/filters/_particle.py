"""Particle filter: pure predict/correct/resample functions and the online object.

Behaviour follows MATLAB's ``particleFilter``: log-weights normalised with log-sum-exp; the
state estimate ('mean' or 'maxweight') and its covariance are computed *before* resampling;
resampling ('multinomial' by default, 'systematic', 'stratified', 'residual') is triggered when
the effective sample size ``1/Σwᵢ²`` drops below ``r·N`` (``r = 0.5``) or every ``k``-th
correction ('interval'); weights are reset to ``1/N`` afterwards. Between corrections the weights
are untouched (multi-rate: no reweighting or resampling at samples without a measurement).

Two proposals for the Gaussian model ``x+ = f(x,u) + w``, ``y = h(x,u) + v``: the bootstrap
proposal (the transition, weights times the likelihood, as MATLAB) and the linearised optimal
proposal (Doucet, Godsill & Andrieu 2000, sec. II.D): at a correction the process noise every
particle gathered since the last correction is drawn again given ``y``, from the Gaussian that
linearising ``h`` on the particle's noise-free path gives, and its weight is multiplied by the
predictive density of ``y`` from that path. With many precise outputs the bootstrap weights
concentrate on one particle; the linearised proposal moves the particles to the measurement
instead. An optional regularisation kernel after resampling (Musso, Oudjane & Le Gland 2001;
Liu & West 2001) spreads the copies of heavy particles along the posterior's covariance.

The random key is explicit: an ``int`` seed or a JAX PRNG key. It is split once per predict and
once per correction, so a run is reproducible from the key alone.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..data._validation import check_positive
from ._common import (
    STATUS_LIKELIHOOD,
    STATUS_NONFINITE,
    STATUS_OK,
    as_input,
    as_output,
    cached_jit,
    check_cov,
    check_noise,
    check_returns,
    check_state,
    check_x0_matches_P0,
    chol_checked,
    chol_solve,
    gauss_loglik,
    mm,
    raise_status,
)
from ._measurement import LikSpec, Measurement, _GaussLik
from ._spec import MeasNoise, StateNoise, make_meas_noise, make_state_noise

__all__ = ["ParticleFilter", "resample_indices", "gaussian_noise", "RESAMPLING_METHODS", "PFCore",
           "PFState", "PROPOSALS"]

PROPOSALS = ("bootstrap", "linearized")
RESAMPLING_METHODS = ("multinomial", "systematic", "stratified", "residual")
ESTIMATE_METHODS = ("mean", "maxweight")
POLICIES = ("ratio", "interval")


class PFState(NamedTuple):
    particles: jax.Array  # (N, nx)
    logw: jax.Array  # (N,) normalised log-weights
    key: jax.Array
    x: jax.Array  # current estimate (computed before any resampling)
    P: jax.Array  # its covariance
    since: jax.Array  # corrections since the last resampling (for the 'interval' policy)
    # The linearised proposal re-draws, at a correction, the noise added since the last one: it
    # keeps every particle's noise-free path from the last correction (``means``, (N, nx)) and
    # the covariance of the noise accumulated along it (``Sigma``, (nx, nx), zero right after
    # a correction). The bootstrap proposal carries empty arrays here.
    means: jax.Array
    Sigma: jax.Array


class PFInfo(NamedTuple):
    loglik: jax.Array  # log of the mean incremental weight: log p(y_k | y_<k) estimate
    status: jax.Array
    ess: jax.Array  # effective sample size before resampling
    resampled: jax.Array


class PFParams(NamedTuple):
    snoise: StateNoise | None
    mnoise: MeasNoise | None


def _searchsorted(cdf: jax.Array, u: jax.Array) -> jax.Array:
    idx = jnp.searchsorted(cdf, u * cdf[-1], side="right")
    return jnp.clip(idx, 0, cdf.shape[0] - 1)


def resample_indices(key: jax.Array, w: jax.Array, method: str) -> jax.Array:
    """Indices of the resampled particles for normalised weights ``w`` (N,).

    Every method keeps the expected number of copies of particle ``i`` at ``N·wᵢ``:
    multinomial (independent draws), systematic (one uniform offset), stratified (one uniform
    per stratum ``[j/N, (j+1)/N)``) and residual (``⌊N wᵢ⌋`` copies plus a multinomial draw of
    the remainder).
    """
    n = w.shape[0]
    cdf = jnp.cumsum(w)
    if method == "multinomial":
        return _searchsorted(cdf, jax.random.uniform(key, (n,)))
    if method == "systematic":
        return _searchsorted(cdf, (jax.random.uniform(key, ()) + jnp.arange(n)) / n)
    if method == "stratified":
        return _searchsorted(cdf, (jax.random.uniform(key, (n,)) + jnp.arange(n)) / n)
    if method == "residual":
        nw = n * w
        counts = jnp.floor(nw)
        n_det = jnp.sum(counts).astype(jnp.int32)
        pos = jnp.arange(n)
        det = jnp.clip(jnp.searchsorted(jnp.cumsum(counts), pos, side="right"), 0, n - 1)
        rest = nw - counts
        total = jnp.sum(rest)
        rcdf = jnp.cumsum(rest / jnp.where(total > 0, total, 1.0))
        rnd = _searchsorted(rcdf, jax.random.uniform(key, (n,)))
        return jnp.where(pos < n_det, det, rnd)
    raise ValueError(f"'resampling' must be one of {RESAMPLING_METHODS}; got {method!r}")


def _splitmix64(seed: jax.Array, n: int) -> jax.Array:
    """``n`` 64-bit words of the SplitMix64 sequence started at ``seed`` (counter-based)."""
    z = seed + jnp.arange(1, n + 1, dtype=jnp.uint64) * jnp.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> jnp.uint64(30))) * jnp.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> jnp.uint64(27))) * jnp.uint64(0x94D049BB133111EB)
    return z ^ (z >> jnp.uint64(31))


def gaussian_noise(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Standard normal draws (float64 array) for the particle process noise.

    The particle filter spends most of its time drawing process noise (``N·nw`` normals per
    step), and on CPU the generator dominates a step: JAX's own ``threefry`` bits, float64
    ``erfinv`` and above all float64 ``sin``/``cos`` (Box–Muller) run at only 12–40 M draws/s.
    Here a 64-bit seed drawn from ``key`` starts a SplitMix64 sequence (Steele, Lea & Flood
    2014: a counter passed through a 64-bit mixing function; it passes BigCrush), evaluated for
    all draws at once as one vectorised kernel (~1 G words/s), and each 32-bit half-word becomes
    one normal by the float32 inverse error function of a 23-bit uniform in (−1, 1).
    Reproducible from ``key``. The draws have float32 resolution (relative 6e-8, far below any
    filter's Monte-Carlo error) and tails cut beyond ±5.3σ (probability 1.2e-7 per draw).
    """
    n = int(np.prod(shape))
    seed = jax.random.bits(key, (), jnp.uint64)
    words = _splitmix64(seed, (n + 1) // 2)
    bits = jnp.concatenate([(words & jnp.uint64(0xFFFFFFFF)).astype(jnp.uint32),
                            (words >> jnp.uint64(32)).astype(jnp.uint32)])[:n]
    # Midpoints of the 2**23 cells of (-1, 1), exact in float32: symmetric, never ±1 (where
    # erfinv is infinite).
    v = ((bits >> 9).astype(jnp.float32) + 0.5) * np.float32(2.0 / 8388608.0) - np.float32(1.0)
    z = np.float32(np.sqrt(2.0)) * jax.lax.erf_inv(v)
    return z.astype(jnp.float64).reshape(shape)


def _wrap(a: jax.Array) -> jax.Array:
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


@dataclass(frozen=True)
class PFCore:
    """The particle filter as pure functions over :class:`PFState` (hashable jit-cache key)."""

    nx: int
    n_particles: int
    transition: Callable[..., Any] | None  # user: (particles, u, key, *args) -> particles
    f: Callable[..., Any] | None  # Gaussian model: unbatched f(x, u, *args)
    h: Callable[..., Any] | None  # unbatched h(x, u, *args) for outputs (and Gaussian model)
    lik: LikSpec
    correlated: bool
    resampling: str = "multinomial"
    policy: str = "ratio"
    min_ess_ratio: float = 0.5
    interval: int = 1
    estimate: str = "mean"
    circular: tuple[int, ...] = ()
    covariance: bool = True
    roughening: float = 0.0
    proposal: str = "bootstrap"
    bandwidth: float = 0.0  # the regularisation kernel's h (0: none)

    kind = "pf"

    @property
    def has_output(self) -> bool:
        return self.h is not None

    def moments(self, st: PFState) -> tuple[jax.Array, jax.Array]:
        return st.x, st.P

    def _wrap_differences(self, D: jax.Array) -> jax.Array:
        """Differences of states (rows of ``D``) with the circular coordinates in [-π, π)."""
        if not self.circular:
            return D
        c = jnp.asarray(self.circular)
        return D.at[:, c].set(_wrap(D[:, c]))

    def estimate_moments(self, X: jax.Array, logw: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Weighted estimate ('mean' or 'maxweight') and covariance, circular-aware."""
        w = jnp.exp(logw)
        if self.estimate == "maxweight":
            x = X[jnp.argmax(logw)]
        else:
            x = w @ X
            if self.circular:
                c = jnp.asarray(self.circular)
                ang = jnp.arctan2(w @ jnp.sin(X[:, c]), w @ jnp.cos(X[:, c]))
                x = x.at[c].set(ang)
        if not self.covariance:
            return x, jnp.zeros((self.nx, self.nx))
        D = self._wrap_differences(X - x)
        P = (D * w[:, None]).T @ D
        return x, 0.5 * (P + P.T)

    def predict(self, params: PFParams, st: PFState, u: jax.Array, args: tuple, yc: jax.Array,
                g: jax.Array) -> tuple[PFState, jax.Array, jax.Array]:
        key, sub = jax.random.split(st.key)
        X = st.particles
        if self.transition is not None:
            Xn = self.transition(X, u, sub, *args)
            check_returns("particle transition function", Xn, X.shape)
        else:
            sn = params.snoise
            Xn = jax.vmap(lambda x: self.f(x, u, *args))(X)
            check_returns("state transition function f (batched)", Xn, X.shape)
            Lq = sn.Lq
            if self.correlated:
                # Decorrelated transition after a correction with y_k: f + S R⁻¹ (y_k − h)
                # with the reduced noise Q − S R⁻¹ Sᵀ (the same-step S then drops out).
                Zh = jax.vmap(lambda x: self.h(x, u, *args))(X)
                Xn = Xn + g * ((yc - Zh) @ sn.SRi.T)
                Lq = g * sn.Lqt + (1.0 - g) * sn.Lq
            E = gaussian_noise(sub, (X.shape[0], Lq.shape[1]))
            Xn = Xn + E @ Lq.T
            if self.proposal == "linearized":
                means, Sigma = self._propagate(sn, st, u, args, yc, g, Lq)
        if self.proposal != "linearized":
            means, Sigma = st.means, st.Sigma
        # A particle that f carried to a non-finite state (the square root of a negative level,
        # a model evaluated far outside the data it was fitted on) has zero probability under
        # the model:
        # its weight becomes zero and its state a finite placeholder, which the next
        # resampling discards. The filter fails only when no particle with weight is left.
        fin = jnp.all(jnp.isfinite(Xn), axis=1)
        if self.proposal == "linearized":
            fin = fin & jnp.all(jnp.isfinite(means), axis=1)
        alive = fin & jnp.isfinite(st.logw)
        ok = jnp.any(alive)
        every = jnp.all(fin)
        a = jnp.where(fin, st.logw, -jnp.inf)
        logw = jnp.where(every, st.logw,
                         a - jax.scipy.special.logsumexp(jnp.where(ok, a, 0.0)))
        Xn = jnp.where(fin[:, None], Xn, 0.0)
        if self.proposal == "linearized":
            means = jnp.where(fin[:, None], means, 0.0)
        x, P = self.estimate_moments(Xn, logw)
        status = jnp.where(ok, STATUS_OK, STATUS_NONFINITE).astype(jnp.int32)
        st = PFState(Xn, logw, key, x, P, st.since, means, Sigma)
        return st, jnp.zeros((self.nx, self.nx)), status

    def _propagate(self, sn: StateNoise, st: PFState, u: jax.Array, args: tuple,
                   yc: jax.Array, g: jax.Array, Lq: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The noise-free paths one step on, and the covariance of the noise along them.

        ``Σ ← F Σ Fᵀ + Q`` with ``F = ∂f/∂x`` at the weighted mean of the paths: one Jacobian
        per step for all particles (exact for a linear ``f``). Right after a correction
        ``Σ = 0`` and the paths are the particles, so the decorrelated transition of a model
        with ``S`` enters through its mean and its reduced noise only.
        """
        M = st.means
        fx = lambda x: self.f(x, u, *args)  # noqa: E731
        Mn = jax.vmap(fx)(M)
        if self.correlated:
            Zh = jax.vmap(lambda x: self.h(x, u, *args))(M)
            Mn = Mn + g * ((yc - Zh) @ sn.SRi.T)
        F = jax.jacfwd(fx)(jnp.exp(st.logw) @ M)
        Sigma = mm(mm(F, st.Sigma), F.T) + mm(Lq, Lq.T)
        return Mn, 0.5 * (Sigma + Sigma.T)

    def propose(self, lik: LikSpec, mnoise: MeasNoise, st: PFState, y: jax.Array, u: jax.Array,
                args: tuple, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The linearised optimal proposal: new particles and their log-likelihood increments.

        Particle ``i`` is its noise-free path ``mᵢ`` plus the noise ``dᵢ = xᵢ − mᵢ`` accumulated
        since the last correction, ``dᵢ ~ N(0, Σ)`` to first order. With ``H = ∂h/∂x(mᵢ)``,
        ``S = H Σ Hᵀ + R`` and ``K = Σ Hᵀ S⁻¹``, the increment is ``log N(y; h(mᵢ), S)`` and the
        new particle ``mᵢ + dᵢ + K (y − h(mᵢ) − H dᵢ − v)`` with a fresh ``v ~ N(0, R)``: given
        ``mᵢ`` it has mean ``mᵢ + K (y − h(mᵢ))`` and covariance
        ``(I − KH) Σ (I − KH)ᵀ + K R Kᵀ = (I − KH) Σ``, the optimal proposal's when ``f`` and
        ``h`` are linear. Only ``S`` (ny × ny) is factorised, so a singular ``Σ`` needs no care.
        """
        if not isinstance(lik.loglik, _GaussLik):
            raise ValueError(
                f"proposal='linearized' needs a Gaussian measurement (an h with its R); the "
                f"{lik.label} is a user log-likelihood: use proposal='bootstrap' for it")
        h = lik.loglik.h
        Lr = mnoise.Lr
        D = self._wrap_differences(st.particles - st.means)
        V = gaussian_noise(key, (D.shape[0], Lr.shape[0])) @ Lr.T

        def one(m: jax.Array, d: jax.Array, v: jax.Array) -> tuple[jax.Array, jax.Array]:
            z, lin = jax.linearize(lambda x: h(x, u, *args), m)
            B = jax.vmap(lin, out_axes=1)(st.Sigma)  # H Σ (Σ symmetric), (ny, nx)
            Ls, _ = chol_checked(jax.vmap(lin, out_axes=1)(B) + mnoise.R, 0.0)  # H Σ Hᵀ + R
            e = y - z
            x = m + d + B.T @ chol_solve(Ls, e - lin(d) - v)
            return gauss_loglik(e, Ls), x

        ll, X = jax.vmap(one)(st.means, D, V)
        check_returns(lik.label, ll, (X.shape[0],))
        return ll, X

    def loglik(self, lik: LikSpec, mnoise: MeasNoise | None, X: jax.Array, y: jax.Array,
               u: jax.Array, args: tuple) -> jax.Array:
        if isinstance(lik.loglik, _GaussLik):
            ll = lik.loglik(X, y, u, args, mnoise.Lr)
        else:
            ll = lik.loglik(X, y, u, *args)
        check_returns(lik.label, ll, (X.shape[0],))
        return ll

    def correct(self, params: PFParams, st: PFState, y: jax.Array, u: jax.Array, args: tuple,
                meas: LikSpec | None = None, mnoise: MeasNoise | None = None
                ) -> tuple[PFState, PFInfo]:
        lik = self.lik if meas is None else meas
        mnoise = params.mnoise if mnoise is None else mnoise
        key, sub = jax.random.split(st.key)
        if self.proposal == "linearized":
            ll, X = self.propose(lik, mnoise, st, y, u, args, jax.random.fold_in(sub, 2))
        else:
            X = st.particles
            ll = self.loglik(lik, mnoise, X, y, u, args)
        a = st.logw + ll
        logz = jax.scipy.special.logsumexp(a)
        good = jnp.isfinite(logz)
        logw = jnp.where(good, a - logz, st.logw)
        x, P = self.estimate_moments(X, logw)
        w = jnp.exp(logw)
        ess = 1.0 / jnp.sum(w * w)
        since = st.since + 1
        if self.policy == "ratio":
            do = ess < self.min_ess_ratio * self.n_particles
        else:
            do = since >= self.interval
        n = self.n_particles

        def resample(args_: tuple) -> tuple:
            Xr, _, _ = args_
            idx = resample_indices(sub, w, self.resampling)
            Xn = Xr[idx]
            if self.roughening:
                # Roughening (Gordon, Salmond & Smith 1993): resampling leaves copies of few
                # particles; a jitter of K·E·N^(-1/d) per coordinate (E the coordinate's
                # spread over the particles before resampling, d = nx) spreads them again, so
                # a filter with little process noise does not collapse onto one particle.
                E = jnp.max(Xr, axis=0) - jnp.min(Xr, axis=0)
                sd = self.roughening * E * n ** (-1.0 / self.nx)
                Xn = Xn + gaussian_noise(jax.random.fold_in(sub, 1), Xn.shape) * sd
            return Xn, jnp.full((n,), -np.log(n)), jnp.zeros((), jnp.int32)

        X0, logw0 = X, logw
        X, logw, since = jax.lax.cond(do, resample, lambda a_: a_, (X, logw, since))
        status = jnp.where(good, STATUS_OK, STATUS_LIKELIHOOD).astype(jnp.int32)
        if self.proposal == "linearized":
            # The particles are new draws given y: their paths restart there, without noise
            # (a further correction before the next predict only reweights them).
            means, Sigma = X, jnp.zeros_like(st.Sigma)
        else:
            means, Sigma = st.means, st.Sigma
        if self.bandwidth:
            kX, kM, kS = self.regularize(X0, logw0, X, jax.random.fold_in(sub, 3))
            X = jnp.where(do, kX, X)
            if self.proposal == "linearized":
                means, Sigma = jnp.where(do, kM, means), jnp.where(do, kS, Sigma)
        st = PFState(X, logw, key, x, P, since, means, Sigma)
        return st, PFInfo(jnp.where(good, logz, -jnp.inf), status, ess, do)

    def regularize(self, X: jax.Array, logw: jax.Array, Xr: jax.Array, key: jax.Array
                   ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The kernel-smoothed resampled particles, their kernel centres and covariance.

        Regularisation (Musso, Oudjane & Le Gland 2001) with the shrinkage of Liu & West
        (2001): every resampled particle ``xᵢ`` is replaced by a draw from
        ``N(a xᵢ + (1 − a) x̄, h² P)``, ``a = √(1 − h²)``, with ``x̄``, ``P`` the weighted mean
        and covariance before resampling, so the cloud keeps its mean and covariance while
        the copies of few heavy particles spread again along the posterior's own shape. For
        the linearised proposal the kernel's draw is noise like the process noise: the
        centres become the paths' starts and ``h² P`` their covariance, so the next
        correction re-draws it given its ``y``.
        """
        mean_core = replace(self, estimate="mean", covariance=True)
        xbar, P = mean_core.estimate_moments(X, logw)
        lam, V = jnp.linalg.eigh(P)
        L = V * jnp.sqrt(jnp.clip(lam, 0.0, None))
        h = self.bandwidth
        a = float(np.sqrt(1.0 - h * h))
        D = self._wrap_differences(xbar - Xr)
        M = Xr + (1.0 - a) * D
        return M + h * gaussian_noise(key, Xr.shape) @ L.T, M, h * h * P

    def output(self, params: PFParams, st: PFState, u: jax.Array, args: tuple) -> jax.Array:
        return self.h(st.x, u, *args)


def _as_key(key: Any) -> jax.Array:
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key))
    try:
        arr = jnp.asarray(key)
    except TypeError:
        raise TypeError(f"'key' must be an int seed or a JAX PRNG key; got {type(key).__name__}"
                        ) from None
    if jnp.issubdtype(arr.dtype, jax.dtypes.prng_key) or (arr.dtype == jnp.uint32
                                                          and arr.shape == (2,)):
        return arr
    raise TypeError(f"'key' must be an int seed or a JAX PRNG key; got {arr.dtype}{arr.shape}")


def _bandwidth(regularization: Any, n: int, nx: int) -> float:
    """The kernel bandwidth ``h`` of ``regularization`` (0 for none)."""
    if regularization is None:
        return 0.0
    if isinstance(regularization, str):
        if regularization != "auto":
            raise ValueError(f"'regularization' must be None, 'auto' or a bandwidth in (0, 1); "
                             f"got {regularization!r}")
        # The bandwidth that minimises the mean integrated squared error of a Gaussian kernel
        # estimate of a Gaussian density (Silverman 1986, eq. 4.14), as Musso et al. use.
        return float((4.0 / (n * (nx + 2))) ** (1.0 / (nx + 4)))
    h = check_positive(regularization, "regularization")
    if h >= 1:
        raise ValueError(f"'regularization' must be None, 'auto' or a bandwidth in (0, 1); got "
                         f"{regularization!r}")
    return float(h)


def _pf_predict_impl(core: PFCore, params: PFParams, st: PFState, u: jax.Array, args: tuple,
                     yc: jax.Array, g: jax.Array) -> tuple[PFState, jax.Array]:
    st, _, status = core.predict(params, st, u, args, yc, g)
    return st, status


def _pf_correct_impl(core: PFCore, lik: LikSpec, params: PFParams, mnoise: Any, st: PFState,
                     y: jax.Array, u: jax.Array, args: tuple) -> tuple[PFState, PFInfo]:
    return core.correct(params, st, y, u, args, lik, mnoise)


def _pf_init_impl(nx: int, n: int, key: jax.Array, x0: jax.Array, L0: jax.Array
                  ) -> tuple[jax.Array, jax.Array]:
    key, sub = jax.random.split(key)
    return x0 + jax.random.normal(sub, (n, nx)) @ L0.T, key


class ParticleFilter:
    """Particle filter (MATLAB's ``particleFilter``), online and jit-compiled.

    Args:
        transition: ``transition(particles, u, key, *args) -> particles`` on the (N, nx) array
            of all particles; it must add its own process noise (draw it with ``key``).
        likelihood: ``likelihood(particles, y, u, *args) -> (N,)`` *log*-likelihoods of ``y``.
        x0: initial state (nx,); particles are drawn from ``N(x0, P0)``.
        P0: initial covariance (positive definite).
        n_particles: number of particles ``N``.
        key: an ``int`` seed or a JAX PRNG key (all randomness comes from it).
        resampling: 'multinomial' (default, as MATLAB), 'systematic', 'stratified' or 'residual'.
        estimate: 'mean' (weighted mean, default) or 'maxweight' (the heaviest particle).
        resampling_policy: 'ratio' (resample when ESS < ``min_ess_ratio``·N) or 'interval'
            (every ``resampling_interval``-th correction).
        min_ess_ratio: the ESS threshold ratio (default 0.5).
        resampling_interval: corrections between resamplings for the 'interval' policy.
        circular: indices of angle states (radians): their mean is the circular mean and their
            deviations are wrapped to ``[-π, π)``.
        measurement_fn: optional unbatched ``h(x, u, *args)`` used for output predictions and
            :meth:`residual`.
        measurement_noise: optional ``R`` added to the residual covariance.
        initial_particles: optional (N, nx) array used instead of sampling ``N(x0, P0)``.
        covariance: compute the weighted particle covariance at every step (default True;
            ``False`` saves ``N·nx²`` work per step and reports zeros).
        roughening: the constant ``K`` of roughening after each resampling (default 0, none,
            as MATLAB): every resampled particle gets Gaussian jitter of standard deviation
            ``K·E_j·N^(-1/nx)`` in coordinate ``j``, ``E_j`` the spread (max − min) of the
            particles before resampling (Gordon, Salmond & Smith 1993 suggest ``K ≈ 0.2``).
            Resampling copies the few heavy particles; with a small process noise (a ``Q``
            tuned for a Gaussian filter) the copies stay together and the filter follows one
            trajectory. The jitter is independent of the estimate and uses the correction's
            key.
        proposal: how particles are moved at a correction, for the Gaussian model of
            :meth:`gaussian` (a filter with its own ``transition`` has only ``"bootstrap"``).
            ``"bootstrap"`` (default, as MATLAB): the particles stay where the transition put
            them and are reweighted by the likelihood of ``y``. ``"linearized"``: the
            linearised optimal proposal (Doucet, Godsill & Andrieu 2000): every particle keeps
            its noise-free path since the last correction ``mᵢ`` and the covariance ``Σ`` of
            the process noise accumulated along it (propagated with the Jacobian of ``f`` at
            the particles' mean); at a correction ``h`` is linearised at ``mᵢ``, the weight
            is multiplied by ``N(y; h(mᵢ), H Σ Hᵀ + R)`` and the particle is moved to a draw
            from the Kalman posterior of its accumulated noise given ``y``. Exact for linear
            ``f`` and ``h`` with any correction period; with many precise outputs (a small
            ``R`` in several dimensions) the bootstrap weights collapse onto one particle
            while these stay spread. A correction costs one Jacobian of ``h`` per particle
            and a predict one more ``f`` per particle. The weight sees the path, not the
            particle: a particle that its own noise carried far from its path through a
            strongly nonlinear ``f`` keeps that deviation, so with a large ``Q`` the cloud
            can diverge where the bootstrap filter does not (the nonlinear ARX form's recipe
            noise on the measured robot arm). Measurements with a user log-likelihood
            (``Measurement(likelihood=...)``) need ``"bootstrap"``.
        regularization: ``None`` (default), ``"auto"`` or a kernel bandwidth ``h`` in (0, 1):
            after each resampling every particle is replaced by a draw from
            ``N(a xᵢ + (1 − a) x̄, h² P)`` (``a = √(1 − h²)``; ``x̄``, ``P`` the weighted mean
            and covariance before resampling), the regularised particle filter (Musso,
            Oudjane & Le Gland 2001) with the shrinkage of Liu & West (2001) that keeps the
            cloud's mean and covariance. ``"auto"`` takes ``h = (4 / (N (nx + 2)))^(1/(nx+4))``
            (Silverman's rule; 0.63 for 14 states and 1,000 particles). Unlike
            ``roughening`` the jitter follows the correlations of the posterior. With
            ``proposal="linearized"`` the kernel draw is noise that the next correction
            re-draws given its ``y``, which matters when a measurement is informative about
            the state at the previous correction (lagged outputs measured with every
            correction: the neural state-space form of the measured robot arm went from 40 %
            and 37 % to 49 % and 60 % 10-step fit with it).
        nu: number of inputs (checked when given).

    Raises:
        ValueError: an unknown ``resampling``, ``estimate``, ``resampling_policy`` or
            ``proposal``; ``proposal="linearized"`` with a user ``transition``; a
            ``regularization`` that is not ``"auto"`` or in (0, 1), or given with
            ``roughening``; shapes of ``x0``, ``P0``, ``initial_particles`` that disagree.
        TypeError: ``transition``, ``likelihood`` or ``measurement_fn`` not callable.

    Example:
        >>> import numpy as np, nlid
        >>> pf = nlid.ParticleFilter.gaussian(lambda x, u: 0.9 * x, lambda x, u: x, [0.0],
        ...                                   [[1.0]], Q=0.1, R=1e-4, n_particles=200, key=0,
        ...                                   proposal="linearized")
        >>> x, P = pf.correct([0.5])
        >>> bool(abs(x[0] - 0.5) < 0.01)
        True
    """

    def __init__(
        self,
        transition: Callable[..., Any],
        likelihood: Callable[..., Any],
        x0: Any,
        P0: Any,
        n_particles: int = 1000,
        key: Any = 0,
        resampling: str = "multinomial",
        estimate: str = "mean",
        *,
        resampling_policy: str = "ratio",
        min_ess_ratio: float = 0.5,
        resampling_interval: int = 1,
        circular: Sequence[int] | None = None,
        measurement_fn: Callable[..., Any] | None = None,
        measurement_noise: Any = None,
        initial_particles: Any = None,
        covariance: bool = True,
        roughening: float = 0.0,
        proposal: str = "bootstrap",
        regularization: float | str | None = None,
        nu: int | None = None,
        _gauss: tuple | None = None,
    ) -> None:
        if _gauss is None:
            if not callable(transition):
                raise TypeError(f"'transition' must be callable; got {type(transition).__name__}")
            if not callable(likelihood):
                raise TypeError(f"'likelihood' must be callable; got {type(likelihood).__name__}")
        if measurement_fn is not None and not callable(measurement_fn):
            raise TypeError(f"'measurement_fn' must be callable; got "
                            f"{type(measurement_fn).__name__}")
        if int(n_particles) != n_particles or n_particles < 2:
            raise ValueError(f"'n_particles' must be an integer >= 2; got {n_particles!r}")
        n = int(n_particles)
        if resampling not in RESAMPLING_METHODS:
            raise ValueError(f"'resampling' must be one of {RESAMPLING_METHODS}; got "
                             f"{resampling!r}")
        if estimate not in ESTIMATE_METHODS:
            raise ValueError(f"'estimate' must be one of {ESTIMATE_METHODS}; got {estimate!r}")
        if resampling_policy not in POLICIES:
            raise ValueError(f"'resampling_policy' must be one of {POLICIES}; got "
                             f"{resampling_policy!r}")
        if proposal not in PROPOSALS:
            raise ValueError(f"'proposal' must be one of {PROPOSALS}; got {proposal!r}")
        if proposal == "linearized" and _gauss is None:
            raise ValueError("proposal='linearized' needs the Gaussian model f, h, Q, R "
                             "(ParticleFilter.gaussian or nlid.estimator(..., 'pf')); a filter "
                             "with its own 'transition' supports proposal='bootstrap' only")
        rough = check_positive(roughening, "roughening", allow_zero=True)
        r = check_positive(min_ess_ratio, "min_ess_ratio")
        if r > 1:
            raise ValueError(f"'min_ess_ratio' must be in (0, 1]; got {min_ess_ratio!r}")
        if int(resampling_interval) != resampling_interval or resampling_interval < 1:
            raise ValueError(f"'resampling_interval' must be a positive integer; got "
                             f"{resampling_interval!r}")
        x0 = check_state(x0, None, "x0")
        nx = x0.shape[0]
        bandwidth = _bandwidth(regularization, n, nx)
        if bandwidth and rough:
            raise ValueError("'roughening' and 'regularization' both spread the resampled "
                             "particles; give one of them")
        check_x0_matches_P0(nx, P0)
        P0 = check_cov(P0, nx, "P0", strict=True)
        circ = tuple(sorted({int(i) for i in (circular or ())}))
        if circ and (circ[0] < 0 or circ[-1] >= nx):
            raise ValueError(f"'circular' must hold state indices in [0, {nx}); got {circular!r}")
        self.nx, self.n_particles = nx, n
        self.nu = None if nu is None else int(nu)
        self._R_resid = None
        if _gauss is not None:
            f, h, Q, R, S = _gauss
            ny = np.asarray(R).shape[0] if np.ndim(R) else 1
            Qm, Rm, Sm = check_noise(Q, R, S, nx, ny)
            self._S = Sm
            self._params_ = PFParams(make_state_noise(Qm, Rm, Sm, nx, ny), make_meas_noise(Rm))
            lik = LikSpec(_GaussLik(h), ny, "Gaussian measurement likelihood")
            self._R_resid = Rm
            self._core = PFCore(nx, n, None, f, h, lik, Sm is not None, resampling,
                                resampling_policy, r, int(resampling_interval), estimate, circ,
                                bool(covariance), rough, proposal, bandwidth)
            self.ny = ny
        else:
            self._S = None
            self._params_ = PFParams(None, None)
            lik = LikSpec(likelihood, None, f"particle likelihood function "
                                            f"{getattr(likelihood, '__name__', '')}".strip())
            if measurement_noise is not None:
                Ra = np.asarray(measurement_noise, float)
                k = 1 if Ra.ndim == 0 else Ra.shape[0]
                self._R_resid = check_cov(measurement_noise, k, "measurement_noise", strict=True)
            self._core = PFCore(nx, n, transition, None, measurement_fn, lik, False, resampling,
                                resampling_policy, r, int(resampling_interval), estimate, circ,
                                bool(covariance), rough, proposal, bandwidth)
            self.ny = None
        key = _as_key(key)
        if initial_particles is not None:
            X0 = np.asarray(initial_particles, dtype=float)
            if X0.shape != (n, nx):
                raise ValueError(f"'initial_particles' must have shape ({n}, {nx}); got "
                                 f"{X0.shape}")
            if not np.all(np.isfinite(X0)):
                raise ValueError("'initial_particles' must be finite")
            X0 = jnp.asarray(X0)
            means, Sigma = X0, jnp.zeros((nx, nx))
        else:
            L0 = jnp.asarray(np.linalg.cholesky(P0))
            X0, key = jax.jit(partial(_pf_init_impl, nx, n))(key, jnp.asarray(x0), L0)
            # The initial draw x0 + L0 ε is the first noise the linearised proposal re-draws:
            # the paths start at x0 with Σ = P0, so a correction before any predict samples
            # N(x0, P0) given y (particles given by the caller start their paths with Σ = 0).
            means, Sigma = jnp.broadcast_to(jnp.asarray(x0), (n, nx)), jnp.asarray(P0)
        logw = jnp.full((n,), -np.log(n))
        x, P = self._core.estimate_moments(X0, logw)
        if proposal != "linearized":
            means, Sigma = jnp.zeros((0, nx)), jnp.zeros((0, 0))
        self._st = PFState(X0, logw, key, x, P, jnp.zeros((), jnp.int32), means, Sigma)
        self._yc = jnp.zeros(self.ny or 0)
        self._g = jnp.zeros(())

    @classmethod
    def gaussian(
        cls,
        f: Callable[..., Any],
        h: Callable[..., Any],
        x0: Any,
        P0: Any,
        Q: Any,
        R: Any,
        S: Any = None,
        n_particles: int = 1000,
        key: Any = 0,
        **options: Any,
    ) -> ParticleFilter:
        """A particle filter for ``x+ = f(x,u) + w``, ``y = h(x,u) + v`` with Gaussian noise
        ``Var(w) = Q``, ``Var(v) = R`` and cross-covariance ``S`` (same step); bootstrap unless
        ``proposal="linearized"`` is among the options.

        With ``S`` the prediction after a correction draws from the decorrelated model
        ``f(x) + S R⁻¹ (y − h(x))`` with ``Q − S R⁻¹ Sᵀ``; a prediction without a correction
        at that sample uses ``f`` and ``Q``.
        ``options`` are those of the constructor.
        """
        if not callable(f) or not callable(h):
            raise TypeError("'f' and 'h' must be callable")
        return cls(None, None, x0, P0, n_particles, key, _gauss=(f, h, Q, R, S), **options)

    # -- properties ----------------------------------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        """The current estimate ('mean' or 'maxweight'; before resampling after a correction)."""
        return np.asarray(self._st.x)

    @property
    def covariance(self) -> np.ndarray:
        """The weighted particle covariance around the estimate."""
        return np.asarray(self._st.P)

    @property
    def particles(self) -> np.ndarray:
        """The (N, nx) particle array."""
        return np.asarray(self._st.particles)

    @property
    def weights(self) -> np.ndarray:
        """The normalised particle weights (N,)."""
        return np.exp(np.asarray(self._st.logw))

    @property
    def effective_sample_size(self) -> float:
        """``1/Σwᵢ²``."""
        w = self.weights
        return float(1.0 / np.sum(w * w))

    @property
    def key(self) -> jax.Array:
        """The PRNG key the next step will split."""
        return self._st.key

    @property
    def S(self) -> np.ndarray | None:
        """Same-step process/measurement cross-covariance ``E[w_k v_kᵀ]`` or ``None``."""
        return None if self._S is None else self._S.copy()

    # -- the OnlineFilter protocol's core accessors (used by run_filter) -----------------------

    @property
    def core(self) -> PFCore:
        """The pure core (:class:`~nlid.filters._protocols.FilterCore`) this object steps.

        A frozen, hashable value holding the user functions and static options; it keys the
        compile cache, so the online object and whole-record runs share compiled code.
        """
        return self._core

    @property
    def core_params(self) -> PFParams:
        """The parameter pytree ``(snoise, mnoise)`` (``None`` entries without a Gaussian model).

        JAX arrays passed to the compiled functions as traced arguments.
        """
        return self._params_

    @property
    def core_state(self) -> PFState:
        """The current :class:`PFState` (particles, log-weights, key, estimate, covariance).

        An immutable pytree: later steps of this object replace it rather than change it.
        """
        return self._st

    # -- online API ----------------------------------------------------------------------------

    def _u(self, u: Any) -> jax.Array:
        return jnp.asarray(as_input(u, self.nu))

    def predict(self, u: Any = None, *args: Any) -> tuple[np.ndarray, np.ndarray]:
        """Propagate every particle with ``u`` (weights unchanged). Returns ``(x, P)``."""
        core = self._core
        fn = cached_jit((core, "predict"), lambda: partial(_pf_predict_impl, core))
        st, status = fn(self._params_, self._st, self._u(u), tuple(args), self._yc, self._g)
        if int(status) != STATUS_OK:
            raise_status(int(status), " in predict")
        self._st = st
        self._g = jnp.zeros(())
        return self.state, self.covariance

    def correct(self, y: Any, u: Any = None, *args: Any, measurement: Measurement | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Reweight with the log-likelihood of ``y``, estimate, then resample if triggered.

        A NaN in ``y`` means no measurement (nothing changes). Returns ``(x, P)``.
        """
        lik, mnoise = self.measurement_model(measurement)
        y = np.atleast_1d(np.asarray(y, dtype=float))
        if lik.ny is not None:
            y = as_output(y, lik.ny)
        if not np.all(np.isfinite(y)):
            return self.state, self.covariance
        core = self._core
        fn = cached_jit((core, "correct", lik), lambda: partial(_pf_correct_impl, core, lik))
        yj = jnp.asarray(y)
        st, info = fn(self._params_, mnoise, self._st, yj, self._u(u), tuple(args))
        if int(info.status) != STATUS_OK:
            raise_status(int(info.status), " in correct")
        self._st = st
        self.last_log_likelihood = float(info.loglik)
        if core.correlated and measurement is None:
            self._yc, self._g = yj, jnp.ones(())
        return self.state, self.covariance

    def residual(self, y: Any, u: Any = None, *args: Any) -> tuple[np.ndarray, np.ndarray]:
        """Innovation ``y − E[h(x)]`` and its covariance ``Cov[h(x)] (+ R)`` over the particles."""
        h = self._core.h
        if h is None:
            raise ValueError("residual() needs the measurement function: pass measurement_fn= "
                             "(or build the filter with ParticleFilter.gaussian / nlid.estimator)")
        uj = self._u(u)
        Z = np.asarray(jax.vmap(lambda x: h(x, uj, *args))(self._st.particles))
        y = as_output(y, Z.shape[1])
        w = self.weights
        zhat = w @ Z
        D = Z - zhat
        C = (D * w[:, None]).T @ D
        if self._R_resid is not None:
            C = C + self._R_resid
        return y - zhat, 0.5 * (C + C.T)

    def step(self, y: Any, u: Any = None, *args: Any) -> np.ndarray:
        """Correct with ``y`` (skipped if it holds NaN), then predict with ``u``.

        Returns:
            ``x(k|k)``, the estimate after the correction; afterwards :attr:`state` holds the
            prediction for the next sample.
        """
        x, _ = self.correct(y, u, *args)
        self.predict(u, *args)
        return x

    def clone(self) -> ParticleFilter:
        """An independent copy (same particles, weights and key)."""
        return copy.copy(self)

    def measurement_model(self, measurement: Any = None) -> tuple[LikSpec, Any]:
        """The static likelihood spec and its noise arrays for the core's ``correct``.

        Args:
            measurement: an :class:`nlid.Measurement` (its likelihood, or the Gaussian
                likelihood of its ``h`` and ``R``), or ``None`` for the filter's own.

        Returns:
            ``(lik, noise)``: a hashable :class:`LikSpec` (``ny`` is ``None`` when unknown) and
            its :class:`MeasNoise` arrays (``None`` for a user likelihood).

        Raises:
            TypeError: ``measurement`` is not an :class:`nlid.Measurement`.
            ValueError: a likelihood-only ``measurement`` without ``outputs`` (its size unknown).
        """
        if measurement is None:
            return self._core.lik, self._params_.mnoise
        if not isinstance(measurement, Measurement):
            raise TypeError(
                f"'measurement' must be an nlid.Measurement; got {type(measurement).__name__}"
            )
        ny = measurement.ny
        if ny is None:
            raise ValueError("A Measurement with a particle likelihood needs 'outputs' (to know "
                             "its size)")
        return measurement._lik_spec(ny), measurement._noise()

    def __repr__(self) -> str:
        c = self._core
        return (f"ParticleFilter(nx={self.nx}, n_particles={self.n_particles}, "
                f"resampling={c.resampling!r}, estimate={c.estimate!r})")
