"""nlid.tune_noise: noise covariances learned from data through the compiled filter."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import nlid
from nlid.filters._tune import _correlation, _noise_arrays, _Param

A, Q_TRUE, R_TRUE = 0.8, 0.5, 0.2


def _f(x, u):
    return A * x + u


def _h(x, u):
    return x


def _form(Q=1.0, R=1.0):
    return nlid.StateSpaceForm(f=_f, h=_h, nx=1, Q=np.eye(1) * Q, R=np.eye(1) * R, nu=1,
                               P0=np.eye(1))


def _simulate(n, seed):
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, 1))
    x, y = 0.0, np.empty((n, 1))
    for k in range(n):
        y[k, 0] = x + np.sqrt(R_TRUE) * rng.standard_normal()
        x = A * x + u[k, 0] + np.sqrt(Q_TRUE) * rng.standard_normal()
    return y, u


def test_linear_gaussian_estimates_converge():
    """Q, R of a scalar linear-Gaussian system: relative error shrinks with N; within 15 % at
    N = 8000 (the Monte-Carlo standard deviation of the ML estimates there is about 5 %)."""
    errs = []
    for n in (500, 8000):
        y, u = _simulate(n, 3)
        ss, info = nlid.tune_noise(_form(), (y, u), "ekf", "diagonal", return_info=True)
        assert info.success
        errs.append(max(abs(ss.Q[0, 0] / Q_TRUE - 1), abs(ss.R[0, 0] / R_TRUE - 1)))
    assert errs[1] < 0.15
    assert errs[1] < errs[0] or errs[0] < 0.15
    # likelihood: in-sample the ML value exceeds the true one by about chi2(2)/2 (mean 1)
    ll_true = nlid.run_filter(nlid.estimator(_form(Q_TRUE, R_TRUE), "ekf"), (y, u)).log_likelihood
    ll_tuned = nlid.run_filter(nlid.estimator(ss, "ekf"), (y, u)).log_likelihood
    assert 0.0 <= ll_tuned - ll_true < 6.0
    # on a fresh record the two differ by far less than the likelihood's own spread (~sqrt(N))
    y2, u2 = _simulate(8000, 4)
    l1 = nlid.run_filter(nlid.estimator(_form(Q_TRUE, R_TRUE), "ekf"), (y2, u2)).log_likelihood
    l2 = nlid.run_filter(nlid.estimator(ss, "ekf"), (y2, u2)).log_likelihood
    assert abs(l2 - l1) < 6.0


@pytest.mark.parametrize("kind, structure", [
    *[("ekf", s) for s in ("scalar", "full", "Q", "R")], ("ukf", "scalar"),
    *[pytest.param("ukf", s, marks=pytest.mark.slow) for s in ("full", "Q", "R")]])
def test_structures_and_kinds(kind, structure):
    y, u = _simulate(2000, 5)
    ss = nlid.tune_noise(_form(), (y, u), kind, structure)
    if structure == "Q":
        assert ss.R[0, 0] == 1.0
    if structure == "R":
        assert ss.Q[0, 0] == 1.0
    if structure in ("scalar", "full"):
        assert abs(ss.Q[0, 0] / Q_TRUE - 1) < 0.3 and abs(ss.R[0, 0] / R_TRUE - 1) < 0.3


def test_prediction_objective_multirate():
    y, u = _simulate(2000, 6)
    ss0 = _form(10.0, 0.01)
    ss = nlid.tune_noise(ss0, (y, u), "ekf", "scalar", objective="prediction", correct_every=5)
    before = nlid.run_filter(nlid.estimator(ss0, "ekf"), (y, u), correct_every=5).fit_percent
    after = nlid.run_filter(nlid.estimator(ss, "ekf"), (y, u), correct_every=5).fit_percent
    assert after[0] > before[0]


def test_bad_input():
    y, u = _simulate(50, 7)
    with pytest.raises(ValueError, match="structure"):
        nlid.tune_noise(_form(), (y, u), "ekf", "bogus")
    with pytest.raises(ValueError, match="'kind' must be 'ekf', 'ukf' or 'pf'"):
        nlid.tune_noise(_form(), (y, u), "kf")
    with pytest.raises(ValueError, match="objective"):
        nlid.tune_noise(_form(), (y, u), objective="mse")
    with pytest.raises(ValueError, match="too short"):
        nlid.tune_noise(_form(), (y[:15], u[:15]), correct_every=10)
    with pytest.raises(ValueError, match="output"):
        nlid.tune_noise(_form(), (np.hstack([y, y]), u))


def test_nan_skipped_and_reported():
    y, u = _simulate(1000, 8)
    y[::7] = np.nan
    with pytest.warns(UserWarning, match="NaN"):
        ss, info = nlid.tune_noise(_form(), (y, u), "ekf", "diagonal", return_info=True)
    assert info.n_skipped == int(np.sum(np.isnan(y)))
    assert np.isfinite(ss.Q).all() and ss.R[0, 0] > 0


def test_positive_definite_by_construction():
    """Random parameter vectors (large entries included) give PSD joint covariances."""
    rng = np.random.default_rng(0)
    nx, ny = 4, 2
    Lq0 = np.zeros((nx, nx))
    Lq0[0, 0] = 1.0  # a singular recipe Q (NARX-like) with a cross-covariance on that state
    Lr0 = np.linalg.cholesky(np.array([[1.0, 0.3], [0.3, 0.5]]))
    S0 = np.zeros((nx, ny))
    S0[0] = Lr0[:, 0] @ Lr0.T  # S = K Λ with K the first unit vector
    C = _correlation(Lq0, Lr0, S0)
    for structure in ("scalar", "diagonal", "full"):
        par = _Param(structure, Lq0, Lr0)
        for _ in range(20):
            th = par.theta0 + 5.0 * rng.standard_normal(par.theta0.shape)
            Lq, Lr = par.factors(jnp.asarray(th))
            sn, mn, S = _noise_arrays(Lq, Lr, C, ny)
            joint = np.block([[np.asarray(sn.Q), np.asarray(S)], [np.asarray(S).T,
                                                                    np.asarray(mn.R)]])
            lam = np.linalg.eigvalsh(joint)
            assert lam[0] >= -1e-9 * max(1.0, lam[-1])
            assert np.linalg.eigvalsh(np.asarray(mn.R))[0] > 0
            assert np.linalg.eigvalsh(np.asarray(sn.Qt))[0] >= -1e-9 * max(1.0, lam[-1])


def _two_state_form(Q):
    """A 2-state linear system whose process noise enters one state only (rank-1 Q)."""
    def f(x, u):
        return jnp.array([0.6 * x[0] + 0.2 * x[1] + u[0], x[0]])

    def h(x, u):
        return x[:1]

    return nlid.StateSpaceForm(f=f, h=h, nx=2, Q=Q, R=np.eye(1) * 0.5, nu=1, P0=np.eye(2))


def _two_state_data(n, seed):
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, 1))
    x, y = np.zeros(2), np.empty((n, 1))
    for k in range(n):
        y[k, 0] = x[0] + np.sqrt(0.1) * rng.standard_normal()
        x = np.array([0.6 * x[0] + 0.2 * x[1] + u[k, 0] + np.sqrt(0.3) * rng.standard_normal(),
                      x[0]])
    return y, u


@pytest.mark.slow
def test_singular_recipe_tuned_for_the_ukf():
    """A rank-1 recipe Q (as K Λ Kᵀ) tuned through the square-root UKF reaches the EKF's optimum.

    (On this small system the UKF's JAX derivative stays finite; the central-difference fallback
    for where it is not is met on the nonlinear ARX form of the real robot-arm record.)"""
    y, u = _two_state_data(3000, 5)
    form = _two_state_form(np.diag([1.0, 0.0]))
    ekf, ie = nlid.tune_noise(form, (y, u), "ekf", "scalar", return_info=True)
    ukf, iu = nlid.tune_noise(form, (y, u), "ukf", "scalar", return_info=True)
    assert iu.iterations > 0 and iu.final_value < iu.initial_value
    # a linear model: the EKF and the UKF are the same filter, so are their optima
    np.testing.assert_allclose(ukf.Q[0, 0], ekf.Q[0, 0], rtol=0.02)
    np.testing.assert_allclose(ukf.R[0, 0], ekf.R[0, 0], rtol=0.02)
    # and both near the truth (Q = 0.3, R = 0.1) at N = 3000
    assert abs(ekf.Q[0, 0] / 0.3 - 1) < 0.25 and abs(ekf.R[0, 0] / 0.1 - 1) < 0.25
    assert not ie.finite_differences


@pytest.mark.slow
@pytest.mark.parametrize("proposal", ["bootstrap", "linearized"])
def test_particle_filter_tuning_runs_and_reproduces(proposal):
    y, u = _simulate(200, 5)
    ss, info = nlid.tune_noise(_form(), (y, u), "pf", "diagonal", return_info=True,
                               n_particles=100, key=0, max_iter=20, proposal=proposal)
    assert info.final_value < info.initial_value
    again = nlid.tune_noise(_form(), (y, u), "pf", "diagonal", n_particles=100, key=0,
                            max_iter=20, proposal=proposal)
    np.testing.assert_array_equal(again.Q, ss.Q)  # reproducible from the key
    assert np.all(np.linalg.eigvalsh(ss.Q) > 0) and ss.R[0, 0] > 0


@pytest.mark.slow
def test_particle_filter_tuned_without_gradient():
    """kind="pf": Nelder-Mead on the particle filter's own likelihood estimate (key fixed) on a
    linear-Gaussian record. The likelihood is flat near its maximum (the ML estimates' own
    spread at N = 1500 is about 10 %), so the check is by the exact Kalman likelihood: the
    PF-tuned Q, R lose less than 8 units against the exact ML values (EKF-tuned, exact here;
    the 400-particle estimate of the likelihood moves its maximiser by a few units),
    where the start loses hundreds."""
    y, u = _simulate(1500, 3)
    exact = nlid.tune_noise(_form(), (y, u), "ekf", "diagonal")
    ss, info = nlid.tune_noise(_form(), (y, u), "pf", "diagonal", return_info=True,
                               n_particles=400, key=0)
    assert info.success and info.final_value < info.initial_value

    def ll(form):
        return nlid.run_filter(nlid.estimator(form, "ekf"), (y, u)).log_likelihood

    best = ll(exact)
    assert best - ll(_form()) > 100
    assert best - ll(ss) < 8.0
    assert abs(ss.Q[0, 0] / Q_TRUE - 1) < 0.3  # R is the flat direction here (0.29 vs 0.2)
    again = nlid.tune_noise(_form(), (y, u), "pf", "diagonal", n_particles=400, key=0)
    np.testing.assert_array_equal(again.Q, ss.Q)  # reproducible from the key
    # the prediction objective for a PF: the common scale from the PF's likelihood
    sp = nlid.tune_noise(_form(), (y, u), "pf", "scalar", objective="prediction",
                         correct_every=2, n_particles=400, key=0)
    assert np.all(np.linalg.eigvalsh(sp.Q) > 0) and sp.R[0, 0] > 0


def test_full_structure_starts_from_a_low_rank_recipe():
    """A rank-one recipe (K Λ Kᵀ, two states, one output) has no Cholesky factor; the full
    structure floors its eigenvalues and starts, and its result is positive definite."""
    k = np.array([[1.0], [0.5]])
    ss0 = nlid.StateSpaceForm(f=lambda x, u: jnp.array([[0.9, 0.1], [0.0, 0.7]]) @ x + u,
                              h=lambda x, u: x[:1], nx=2, nu=1, Q=k @ k.T, R=np.eye(1),
                              P0=np.eye(2))
    par = _Param("full", np.array([[1.0, 0.0], [0.5, 0.0]]), np.eye(1))  # a factor of k kᵀ
    Lq, _ = par.factors(jnp.asarray(par.theta0))
    np.testing.assert_allclose(np.asarray(Lq @ Lq.T), k @ k.T, atol=1e-5)
    rng = np.random.default_rng(4)
    u = rng.standard_normal((200, 2))
    y = rng.standard_normal((200, 1))
    ss = nlid.tune_noise(ss0, (y, u), "ekf", "full", max_iter=5)
    assert np.all(np.linalg.eigvalsh(ss.Q) > 0)
