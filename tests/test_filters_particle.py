"""Particle filter: agreement with the exact Kalman filter, resampling statistics, ESS policy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlid
from nlid.filters._particle import RESAMPLING_METHODS, resample_indices
from test_filters_kalman import kf_reference, random_system, simulate


def linear_fns(A, B, C):
    def f(x, u):
        return A @ x + B @ u

    def h(x, u):
        return C @ x

    return f, h


@pytest.mark.parametrize("correlated", [False, True])
def test_pf_mean_matches_kalman(correlated):
    A, B, C, Q, R, S = random_system(3, 2, 1, seed=21, correlated=correlated)
    y, u = simulate(A, B, C, Q, R, S, 60, seed=21)
    f, h = linear_fns(A, B, C)
    x0, P0 = np.zeros(3), np.eye(3)
    xs, Ps, _, _, ll = kf_reference(A, B, C, Q, R, S, x0, P0, y, u, 2)
    pf = nlid.ParticleFilter.gaussian(f, h, x0, P0, Q, R, S, n_particles=20_000, key=3)
    res = nlid.run_filter(pf, (y, u), correct_every=2)
    sd = np.sqrt(np.diagonal(Ps, axis1=1, axis2=2))
    z = (res.states - xs) / sd
    # Monte-Carlo error of a 20,000-particle estimate: ~1/sqrt(N_eff) of a standard deviation.
    assert np.mean(np.abs(z)) < 0.03
    assert np.max(np.abs(z)) < 0.25
    # Particle variances fluctuate more (resampling duplicates particles): typical error a few %.
    dP = np.abs(np.diagonal(res.covariances, axis1=1, axis2=2) - sd**2) / sd**2
    assert np.median(dP) < 0.05 and np.max(dP) < 0.4
    assert abs(res.log_likelihood - ll) < 0.02 * abs(ll)
    # Reproducible from the key; a different key gives different particles.
    again = nlid.run_filter(pf, (y, u), correct_every=2)
    np.testing.assert_array_equal(again.states, res.states)
    other = nlid.ParticleFilter.gaussian(f, h, x0, P0, Q, R, S, n_particles=20_000, key=4)
    assert not np.array_equal(nlid.run_filter(other, (y, u), correct_every=2).states,
                              res.states)


@pytest.mark.parametrize("method", RESAMPLING_METHODS)
def test_resampling_keeps_expected_counts(method):
    n, reps = 20, 4000
    rng = np.random.default_rng(0)
    w = rng.random(n) ** 3
    w /= w.sum()
    keys = jax.random.split(jax.random.PRNGKey(1), reps)
    idx = jax.vmap(lambda k: resample_indices(k, jnp.asarray(w), method))(keys)
    counts = np.stack([np.bincount(np.asarray(i), minlength=n) for i in idx])
    assert np.all(counts.sum(axis=1) == n)
    mean = counts.mean(axis=0)
    # Bound: the multinomial standard deviation (the other schemes have less variance).
    se = np.sqrt(n * w * (1 - w) / reps)
    assert np.all(np.abs(mean - n * w) < 5 * se + 1e-12), (mean, n * w)
    if method in ("systematic", "stratified", "residual"):
        # Low-variance schemes: copies of particle i stay within floor/ceil(N wᵢ) for systematic
        # and residual keeps at least floor(N wᵢ).
        assert np.all(counts >= np.floor(n * w) - (method != "residual") * 1)
    if method == "systematic":
        assert np.all(counts <= np.ceil(n * w) + 1e-9)


def _user_pf(n, **kw):
    """A PF on a scalar random walk with user functions (log-likelihood of y ~ N(x, 1))."""

    def transition(p, u, key):
        return p + 0.1 * jax.random.normal(key, p.shape)

    def loglik(p, y, u):
        return -0.5 * (y[0] - p[:, 0]) ** 2

    return nlid.ParticleFilter(transition, loglik, [0.0], 1.0, n_particles=n, key=0, **kw)


@pytest.mark.slow
def test_ess_ratio_trigger():
    pf = _user_pf(1000)
    X = pf.particles[:, 0]
    # A likelihood whose ESS is computable in advance: resample iff ESS < 0.5 N.
    for y in (0.0, 0.5, 3.0, 6.0):
        probe = pf.clone()
        w = np.exp(-0.5 * (y - X) ** 2)
        w /= w.sum()
        ess = 1 / np.sum(w**2)
        probe.correct([y])
        resampled = np.allclose(probe.weights, 1 / 1000)
        assert resampled == (ess < 500), (y, ess)
        if not resampled:
            np.testing.assert_allclose(probe.weights, w, rtol=1e-9)
        # The estimate is the weighted mean before resampling.
        np.testing.assert_allclose(probe.state, [w @ X], rtol=1e-9)
    pf2 = _user_pf(1000, min_ess_ratio=0.99)
    pf2.correct([0.0])
    np.testing.assert_allclose(pf2.weights, 1 / 1000)


@pytest.mark.slow
def test_interval_policy_and_multirate_weights():
    pf = _user_pf(500, resampling_policy="interval", resampling_interval=3)
    for k in range(1, 7):
        pf.correct([0.1])
        assert np.allclose(pf.weights, 1 / 500) == (k % 3 == 0)
        w = pf.weights.copy()
        pf.predict()
        np.testing.assert_array_equal(pf.weights, w)  # predict never reweights
    y = np.full((30, 1), np.nan)
    y[::10] = 0.2
    res = nlid.run_filter(_user_pf(500), (y, None), correct_every=5)
    assert res.corrected[:, 0].sum() == 3  # NaN samples are skipped
    assert res.outputs is None and res.fit_percent is None


def test_maxweight_and_circular_estimates():
    X0 = np.array([[3.1], [-3.1], [3.0], [-3.0]])

    def transition(p, u, key):
        return p

    def loglik(p, y, u):
        return jnp.log(jnp.array([0.4, 0.3, 0.2, 0.1]))

    pf = nlid.ParticleFilter(transition, loglik, [0.0], 1.0, n_particles=4, key=0,
                             estimate="maxweight", initial_particles=X0, min_ess_ratio=0.01)
    pf.correct([0.0])
    np.testing.assert_allclose(pf.state, [3.1])
    pf = nlid.ParticleFilter(transition, loglik, [0.0], 1.0, n_particles=4, key=0,
                             circular=[0], initial_particles=X0, min_ess_ratio=0.01)
    pf.correct([0.0])
    w = np.array([0.4, 0.3, 0.2, 0.1])
    expect = np.arctan2(w @ np.sin(X0[:, 0]), w @ np.cos(X0[:, 0]))
    np.testing.assert_allclose(pf.state, [expect])
    assert abs(abs(expect) - np.pi) < 0.2  # near ±π, not near the linear mean 0.03
    d = (X0[:, 0] - expect + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(pf.covariance, [[w @ d**2]])


@pytest.mark.slow
def test_pf_online_residual_and_measurement():
    A, B, C, Q, R, _ = random_system(2, 1, 1, seed=8, correlated=False)
    f, h = linear_fns(A, B, C)
    pf = nlid.ParticleFilter.gaussian(f, h, np.zeros(2), np.eye(2), Q, R, n_particles=2000,
                                      key=2)
    e, Pyy = pf.residual([1.0], [0.0])
    np.testing.assert_allclose(Pyy, C @ pf.covariance @ C.T + R, rtol=1e-9)
    np.testing.assert_allclose(e, 1.0 - C @ pf.state, atol=1e-12)
    m = nlid.Measurement(h, R, outputs=[0])
    a, b = pf.clone(), pf.clone()
    a.correct([1.0], [0.0])
    b.correct([1.0], [0.0], measurement=m)
    np.testing.assert_allclose(a.state, b.state, atol=1e-12)
    assert np.isfinite(a.last_log_likelihood)
    x, _ = a.predict([0.5])
    assert x.shape == (2,)


def test_all_zero_likelihood_is_an_error():
    def loglik(p, y, u):
        return jnp.full(p.shape[0], -jnp.inf)

    pf = nlid.ParticleFilter(lambda p, u, k: p, loglik, [0.0], 1.0, n_particles=10)
    with pytest.raises(FloatingPointError, match="zero likelihood"):
        pf.correct([0.0])
    with pytest.raises(FloatingPointError, match="at sample 0"):
        nlid.run_filter(pf, (np.zeros((3, 1)), None))


def test_gaussian_noise_moments():
    from nlid.filters._particle import gaussian_noise

    z = np.asarray(gaussian_noise(jax.random.PRNGKey(0), (200_001,)))
    assert z.shape == (200_001,)
    assert abs(z.mean()) < 5 / np.sqrt(z.size)
    assert abs(z.var() - 1) < 5 * np.sqrt(2 / z.size)
    assert abs(np.mean(z**4) - 3) < 0.05
    # Kolmogorov-Smirnov distance to the normal CDF.
    from scipy.stats import kstest

    assert kstest(z, "norm").pvalue > 1e-3
    a, b = gaussian_noise(jax.random.PRNGKey(1), (3, 4)), gaussian_noise(jax.random.PRNGKey(1),
                                                                        (3, 4))
    np.testing.assert_array_equal(a, b)
    # No correlation between neighbours, between the two halves of the 64-bit words (draws i
    # and i + n/2), or between the draws of two keys (5 standard errors).
    n = 200_000
    z = np.asarray(gaussian_noise(jax.random.PRNGKey(2), (n,)))
    w = np.asarray(gaussian_noise(jax.random.PRNGKey(3), (n,)))
    se = 5 / np.sqrt(n / 2)
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < se
    assert abs(np.corrcoef(z[: n // 2], z[n // 2:])[0, 1]) < se
    assert abs(np.corrcoef(z, w)[0, 1]) < se
    assert abs(np.corrcoef(z**2, w**2)[0, 1]) < se


@pytest.mark.slow
def test_roughening_spreads_resampled_copies():
    # Two states, no process noise, a sharp measurement of the first: resampling keeps copies
    # of a few particles. Roughening K adds N(0, (K E_j N^(-1/2))²) per coordinate j, E_j the
    # spread before resampling.
    def f(x, u):
        return x

    def h(x, u):
        return x[:1]

    n, K = 4000, 0.2
    base = dict(n_particles=n, key=1)
    plain = nlid.ParticleFilter.gaussian(f, h, np.zeros(2), np.eye(2), np.zeros((2, 2)),
                                         np.array([[1e-4]]), **base)
    rough = nlid.ParticleFilter.gaussian(f, h, np.zeros(2), np.eye(2), np.zeros((2, 2)),
                                         np.array([[1e-4]]), roughening=K, **base)
    E = np.ptp(np.asarray(plain.particles), axis=0)
    plain.correct([0.3])
    rough.correct([0.3])
    Xp, Xr = np.asarray(plain.particles), np.asarray(rough.particles)
    assert len(np.unique(Xp[:, 0])) < 0.05 * n  # copies of a few particles
    assert len(np.unique(Xr[:, 0])) == n  # every copy moved
    # the same resampled particles plus independent jitter of the stated size
    jitter = Xr - Xp
    np.testing.assert_allclose(np.std(jitter, axis=0), K * E * n ** -0.5, rtol=0.05)
    assert abs(np.mean(jitter[:, 0])) < 4 * K * E[0] * n ** -0.5 / np.sqrt(n)
    # no resampling, no jitter: the weights carry the correction
    calm = nlid.ParticleFilter.gaussian(f, h, np.zeros(2), np.eye(2), np.zeros((2, 2)),
                                        np.array([[100.0]]), roughening=K, **base)
    X0 = np.asarray(calm.particles)
    calm.correct([0.3])
    np.testing.assert_array_equal(np.asarray(calm.particles), X0)
    with pytest.raises(ValueError, match="'roughening' must be a finite non-negative"):
        nlid.ParticleFilter.gaussian(f, h, np.zeros(2), np.eye(2), np.zeros((2, 2)),
                                     np.array([[1e-4]]), roughening=-0.1, **base)


def _precise_system(correlated):
    """Four states, six outputs measured 1000x more precisely than the model's recipe noise."""
    A, B, C, Q, R, S = random_system(4, 6, 2, seed=21, correlated=correlated)
    R = 1e-3 * R
    S = None if S is None else np.sqrt(1e-3) * S  # keeps [[Q, S], [Sᵀ, R]] positive definite
    y, u = simulate(A, B, C, Q, R, S, 60, seed=21)
    y[[15, 16, 35]] = np.nan  # missing measurements: skipped by the filters and the reference
    return A, B, C, Q, R, S, y, u


@pytest.mark.parametrize("correlated, regularization",
                         [(True, None), pytest.param(False, "auto", marks=pytest.mark.slow)])
def test_linearized_proposal_is_exact_for_a_linear_model(correlated, regularization):
    """Linear f and h: the linearised proposal is the optimal one, so the particle filter
    converges to the exact Kalman filter (here correcting every 5th sample, NaN skipped) with
    six precise outputs, where the bootstrap filter of the same size is far off. The kernel
    of the regularisation keeps a Gaussian cloud Gaussian, so it converges too."""
    A, B, C, Q, R, S, y, u = _precise_system(correlated)
    f, h = linear_fns(A, B, C)
    x0, P0 = np.zeros(4), np.eye(4)
    xs, Ps, _, _, ll = kf_reference(A, B, C, Q, R, S, x0, P0, y, u, 5)
    sd = np.sqrt(np.diagonal(Ps, axis1=1, axis2=2))

    def run(proposal):
        pf = nlid.ParticleFilter.gaussian(f, h, x0, P0, Q, R, S, n_particles=2000, key=3,
                                          proposal=proposal, regularization=regularization)
        return nlid.run_filter(pf, (y, u), correct_every=5)

    res = run("linearized")
    z = (res.states - xs) / sd
    assert np.mean(np.abs(z)) < 0.05 and np.max(np.abs(z)) < 0.3
    dP = np.abs(np.diagonal(res.covariances, axis1=1, axis2=2) - sd**2) / sd**2
    assert np.median(dP) < 0.06 and np.max(dP) < 0.4
    assert abs(res.log_likelihood - ll) < 0.02 * abs(ll)
    if regularization is None:
        boot = run("bootstrap")
        assert np.mean(np.abs((boot.states - xs) / sd)) > 1.0
        assert abs(boot.log_likelihood - ll) > 10 * abs(ll)


def test_linearized_proposal_first_correction_and_online_steps():
    """Before any predict the proposal samples N(x0, P0) given y (exact Kalman update); the
    online object, its clone and a Gaussian Measurement with the same h, R agree."""
    A, B, C, Q, R, _, y, u = _precise_system(False)
    f, h = linear_fns(A, B, C)
    x0, P0 = np.ones(4), 2.0 * np.eye(4)
    pf = nlid.ParticleFilter.gaussian(f, h, x0, P0, Q, R, n_particles=4000, key=1,
                                      proposal="linearized")
    Syy = C @ P0 @ C.T + R
    K = P0 @ C.T @ np.linalg.inv(Syy)
    x_exact = x0 + K @ (y[0] - C @ x0)
    P_exact = P0 - K @ Syy @ K.T
    a, b = pf.clone(), pf.clone()
    x, P = a.correct(y[0], u[0])
    sd = np.sqrt(np.diag(P_exact))
    assert np.max(np.abs((x - x_exact) / sd)) < 0.15
    np.testing.assert_allclose(np.diag(P), np.diag(P_exact), rtol=0.15)
    xb, _ = b.correct(y[0], u[0], measurement=nlid.Measurement(h, R))
    np.testing.assert_allclose(xb, x, atol=1e-12)  # same key, same proposal
    a.predict(u[0])
    b.predict(u[0])
    np.testing.assert_allclose(a.particles, b.particles, atol=1e-12)
    assert np.isfinite(pf.state).all() and np.allclose(pf.state, pf.clone().state)


def test_linearized_proposal_bad_input():
    A, B, C, Q, R, _ = random_system(2, 1, 1, seed=8, correlated=False)
    f, h = linear_fns(A, B, C)
    with pytest.raises(ValueError, match=r"'proposal' must be one of .*'optimal'"):
        nlid.ParticleFilter.gaussian(f, h, np.zeros(2), np.eye(2), Q, R, proposal="optimal")
    with pytest.raises(ValueError, match="'transition' supports proposal='bootstrap' only"):
        nlid.ParticleFilter(lambda p, u, k: p, lambda p, y, u: jnp.zeros(p.shape[0]),
                            np.zeros(2), np.eye(2), proposal="linearized")
    pf = nlid.ParticleFilter.gaussian(f, h, np.zeros(2), np.eye(2), Q, R, n_particles=20,
                                      proposal="linearized")
    lik = nlid.Measurement(likelihood=lambda p, y, u: jnp.zeros(p.shape[0]), outputs=[0])
    with pytest.raises(ValueError, match="needs a Gaussian measurement"):
        pf.correct([0.0], [0.0], measurement=lik)
    # the estimator passes the option (and checks it) like the constructor
    ss = nlid.StateSpaceForm(f=f, h=h, nx=2, Q=Q, R=R)
    assert nlid.estimator(ss, "pf", proposal="linearized").core.proposal == "linearized"
    with pytest.raises(ValueError, match="'proposal' must be one of"):
        nlid.estimator(ss, "pf", proposal="Linearized")


def test_regularization_keeps_the_weighted_moments():
    """The kernel draw N(a xᵢ + (1 − a) x̄, h² P) of resampled particles has the weighted mean
    and covariance of the particles before resampling (Liu & West's shrinkage)."""
    from nlid.filters._particle import _bandwidth

    pf = nlid.ParticleFilter.gaussian(lambda x, u: x, lambda x, u: x[:1], np.zeros(3),
                                      np.eye(3), np.eye(3), 1.0, n_particles=40_000,
                                      regularization=0.6)
    rng = np.random.default_rng(4)
    X = rng.normal(size=(40_000, 3)) @ np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.3],
                                                 [0.0, 0.0, 0.2]]) + [1.0, -2.0, 0.5]
    logw = -0.5 * np.sum((X - [1.5, -2.0, 0.4]) ** 2, axis=1)
    w = np.exp(logw - logw.max())
    w /= w.sum()
    mean = w @ X
    cov = ((X - mean) * w[:, None]).T @ (X - mean)
    idx = resample_indices(jax.random.PRNGKey(0), jnp.asarray(w), "systematic")
    Xk, M, S = pf.core.regularize(jnp.asarray(X), jnp.log(jnp.asarray(w)), jnp.asarray(X)[idx],
                                  jax.random.PRNGKey(1))
    Xk = np.asarray(Xk)
    sd = np.sqrt(np.diag(cov))
    assert np.max(np.abs(Xk.mean(axis=0) - mean) / sd) < 0.03
    np.testing.assert_allclose(np.cov(Xk.T), cov, atol=0.05 * sd.max() ** 2)
    np.testing.assert_allclose(np.asarray(S), 0.36 * cov, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(M), 0.8 * X[np.asarray(idx)] + 0.2 * mean, atol=1e-12)
    # Silverman's bandwidth: 0.63 for 14 states and 1,000 particles
    assert _bandwidth("auto", 1000, 14) == pytest.approx((4 / 16000) ** (1 / 18))
    assert _bandwidth(None, 1000, 14) == 0.0


@pytest.mark.parametrize("bad, match", [("silverman", "'regularization' must be None, 'auto'"),
                                        (1.0, "a bandwidth in \\(0, 1\\)"),
                                        (-0.1, "'regularization' must be a finite positive")])
def test_regularization_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        nlid.ParticleFilter.gaussian(lambda x, u: x, lambda x, u: x, [0.0], 1.0, 1.0, 1.0,
                                     regularization=bad)
    with pytest.raises(ValueError, match="give one of them"):
        nlid.ParticleFilter.gaussian(lambda x, u: x, lambda x, u: x, [0.0], 1.0, 1.0, 1.0,
                                     regularization="auto", roughening=0.2)


def test_particles_carried_to_non_finite_states_lose_their_weight():
    # f is infinite beyond x = 1.5 (a model evaluated outside its domain): those particles have
    # zero probability under the model, the others keep their relative weights.
    ss = nlid.StateSpaceForm(f=lambda x, u: jnp.where(x > 1.5, jnp.inf, 0.5 * x),
                             h=lambda x, u: x, nx=1, nu=0, Q=np.zeros((1, 1)),
                             R=np.eye(1) * 0.1, x0=np.zeros(1), P0=np.eye(1))
    pf = nlid.estimator(ss, "pf", n_particles=4000, key=0)
    p0, w0 = pf.particles[:, 0].copy(), pf.weights.copy()
    gone = p0 > 1.5
    assert 100 < gone.sum() < 1000  # ~6.7 % of a unit normal
    pf.predict()
    w = pf.weights
    np.testing.assert_array_equal(w[gone], 0.0)
    np.testing.assert_allclose(w[~gone], w0[~gone] / w0[~gone].sum(), rtol=1e-12)
    assert np.all(np.isfinite(pf.particles))
    want = np.sum(w0[~gone] * 0.5 * p0[~gone]) / w0[~gone].sum()
    np.testing.assert_allclose(pf.state, [want], rtol=1e-12)
    # A record runs to the end; the lost particles are gone after the next resampling.
    y = 0.3 * np.random.default_rng(1).standard_normal((40, 1))
    res = nlid.run_filter(nlid.estimator(ss, "pf", n_particles=4000, key=0), (y, None),
                          correct_every=5)
    assert np.all(np.isfinite(res.states))
    # With every particle lost the filter still stops with the divergence error.
    dead = nlid.StateSpaceForm(f=lambda x, u: x + jnp.inf, h=lambda x, u: x, nx=1, nu=0,
                               Q=np.zeros((1, 1)), R=np.eye(1), x0=np.zeros(1), P0=np.eye(1))
    with pytest.raises(nlid.FilterDivergedError, match="sample 0"):
        nlid.run_filter(nlid.estimator(dead, "pf", n_particles=50, key=0), (y, None))
