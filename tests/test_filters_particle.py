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
