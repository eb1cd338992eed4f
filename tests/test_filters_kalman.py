"""EKF and UKF against an independent closed-form Kalman filter on linear-Gaussian models.

The reference below is written from the textbook predictor-gain form with correlated noise
``Kp = (A P Cᵀ + S)(C P Cᵀ + R)⁻¹``, ``P+ = A P Aᵀ + Q − Kp Syy Kpᵀ``. The
library uses the (different, equivalent) decorrelation form and a square-root UKF, so agreement to
1e-9 checks the algebra of both.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import nlid


def kf_reference(A, B, C, Q, R, S, x0, P0, y, u, M):
    """Plain NumPy Kalman filter: correct every M-th sample (skip NaN), then predict."""
    n = A.shape[0]
    Sx = np.zeros((n, C.shape[0])) if S is None else S
    x, P = x0.copy(), P0.copy()
    xs, Ps, xps, Pps, ll = [], [], [], [], 0.0
    for k in range(y.shape[0]):
        xps.append(x.copy())
        Pps.append(P.copy())
        if k % M == 0 and np.all(np.isfinite(y[k])):
            e = y[k] - C @ x
            Syy = C @ P @ C.T + R
            ll += -0.5 * (e @ np.linalg.solve(Syy, e) + np.log(np.linalg.det(Syy))
                          + len(e) * np.log(2 * np.pi))
            Kf = P @ C.T @ np.linalg.inv(Syy)
            xs.append(x + Kf @ e)
            Ps.append(P - Kf @ Syy @ Kf.T)
            Kp = (A @ P @ C.T + Sx) @ np.linalg.inv(Syy)
            x = A @ x + B @ u[k] + Kp @ e
            P = A @ P @ A.T + Q - Kp @ Syy @ Kp.T
        else:
            xs.append(x.copy())
            Ps.append(P.copy())
            x = A @ x + B @ u[k]
            P = A @ P @ A.T + Q
    return np.array(xs), np.array(Ps), np.array(xps), np.array(Pps), ll


def random_system(n, ny, nu, seed, correlated):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A = 0.95 * A / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, nu))
    C = rng.normal(size=(ny, n))
    G = rng.normal(size=(n + ny, n + ny)) * 0.5
    J = G @ G.T + 0.1 * np.eye(n + ny)  # joint covariance of (w, v)
    Q, S, R = J[:n, :n], J[:n, n:], J[n:, n:]
    if not correlated:
        S = None
    return A, B, C, Q, R, S


def simulate(A, B, C, Q, R, S, N, seed):
    rng = np.random.default_rng(seed + 100)
    n, ny = A.shape[0], C.shape[0]
    Sx = np.zeros((n, ny)) if S is None else S
    J = np.block([[Q, Sx], [Sx.T, R]])
    L = np.linalg.cholesky(J)
    u = rng.normal(size=(N, B.shape[1]))
    x = rng.normal(size=n)
    ys = []
    for k in range(N):
        wv = L @ rng.normal(size=n + ny)
        ys.append(C @ x + wv[n:])
        x = A @ x + B @ u[k] + wv[:n]
    return np.array(ys), u


def f_lin(x, u, A, B, C):
    return A @ x + B @ u


def h_lin(x, u, A, B, C):
    return C @ x


def make(kind, A, B, C, Q, R, S, x0, P0, **kw):
    cls = nlid.ExtendedKalmanFilter if kind == "ekf" else nlid.UnscentedKalmanFilter
    return cls(f_lin, h_lin, x0, P0, Q, R, S, **kw)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
@pytest.mark.parametrize("correlated", [False, True])
@pytest.mark.parametrize("sizes", [(1, 1, 1), (3, 2, 1),
                                   pytest.param((6, 3, 2), marks=pytest.mark.slow)])
def test_exact_kalman_filter(kind, correlated, sizes):
    n, ny, nu = sizes
    A, B, C, Q, R, S = random_system(n, ny, nu, seed=n, correlated=correlated)
    y, u = simulate(A, B, C, Q, R, S, 150, seed=n)
    y[17] = np.nan  # a missing measurement: no correction there
    x0 = np.linspace(-0.5, 0.5, n)
    P0 = np.eye(n) * 2.0
    filt = make(kind, A, B, C, Q, R, S, x0, P0)
    args = tuple(jnp.asarray(a) for a in (A, B, C))
    for M in (1, 10):
        xs, Ps, xps, Pps, ll = kf_reference(A, B, C, Q, R, S, x0, P0, y, u, M)
        res = nlid.run_filter(filt, (y, u), correct_every=M, args=args)
        # The EKF is exact to 1e-9 absolute. The UKF at MATLAB's alpha = 1e-3 forms its mean
        # from second differences with step ~1e-3·σ, whose rounding is ~eps·|x|/alpha² ≈
        # 1e-10·|x|: the tolerance is 1e-9 relative to the size of the states.
        scale = 1.0 if kind == "ekf" else max(1.0, np.max(np.abs(xs)))
        np.testing.assert_allclose(res.states, xs, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(res.covariances, Ps, rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.predicted_states, xps, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(res.predicted_covariances, Pps, rtol=0, atol=1e-9)
        assert abs(res.log_likelihood - ll) < 1e-9 * max(1.0, abs(ll)) * scale
        np.testing.assert_allclose(res.outputs, xps @ C.T, rtol=0, atol=1e-9 * scale * 10)
        assert res.corrected[:, 0].sum() == len([k for k in range(150) if k % M == 0 and k != 17])
        fit = nlid.fit_percent(np.delete(y, 17, 0), np.delete(res.outputs, 17, 0))
        np.testing.assert_allclose(res.fit_percent, fit)
    # The run is pure: the object's estimate is unchanged.
    np.testing.assert_array_equal(filt.state, x0)
    np.testing.assert_allclose(filt.covariance, P0, atol=1e-12)


def test_ukf_alpha_one_exact():
    A, B, C, Q, R, S = random_system(4, 2, 1, seed=4, correlated=True)
    y, u = simulate(A, B, C, Q, R, S, 100, seed=4)
    args = tuple(jnp.asarray(a) for a in (A, B, C))
    filt = make("ukf", A, B, C, Q, R, S, np.zeros(4), np.eye(4), alpha=1.0, kappa=1.0)
    xs, Ps, _, _, ll = kf_reference(A, B, C, Q, R, S, np.zeros(4), np.eye(4), y, u, 1)
    res = nlid.run_filter(filt, (y, u), args=args)
    np.testing.assert_allclose(res.states, xs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.covariances, Ps, rtol=0, atol=1e-9)
    assert abs(res.log_likelihood - ll) < 1e-9 * abs(ll)


@pytest.mark.parametrize("kind", ["ekf", pytest.param("ukf", marks=pytest.mark.slow)])
def test_online_api_matches_run(kind):
    A, B, C, Q, R, S = random_system(3, 2, 1, seed=5, correlated=True)
    y, u = simulate(A, B, C, Q, R, S, 40, seed=5)
    x0, P0 = np.zeros(3), np.eye(3)
    args = tuple(jnp.asarray(a) for a in (A, B, C))
    filt = make(kind, A, B, C, Q, R, S, x0, P0)
    res = nlid.run_filter(filt, (y, u), correct_every=3, args=args)
    stepper = filt.clone()
    for k in range(40):
        np.testing.assert_allclose(filt.state, res.predicted_states[k], atol=1e-10)
        e, Pyy = filt.residual(y[k], u[k], *args)
        np.testing.assert_allclose(e, y[k] - C @ res.predicted_states[k], atol=1e-10)
        np.testing.assert_allclose(
            Pyy, C @ res.predicted_covariances[k] @ C.T + R, atol=1e-10)
        if k % 3 == 0:
            xc, Pc = filt.correct(y[k], u[k], *args)
            np.testing.assert_allclose(xc, res.states[k], atol=1e-10)
            np.testing.assert_allclose(Pc, res.covariances[k], atol=1e-10)
        xp, Pp = filt.predict(u[k], *args)
        # the fused step (correct if y is finite, then predict)
        xk = stepper.step(y[k] if k % 3 == 0 else np.full(2, np.nan), u[k], *args)
        np.testing.assert_allclose(xk, res.states[k], atol=1e-10)
        np.testing.assert_allclose(stepper.state, xp, atol=1e-10)
        np.testing.assert_allclose(stepper.covariance, Pp, atol=1e-10)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_online_results_are_copies_and_setters_keep_the_stored_measurement(kind):
    A, B, C, Q, R, S = random_system(3, 2, 1, seed=6, correlated=True)
    y, u = simulate(A, B, C, Q, R, S, 5, seed=6)
    args = tuple(jnp.asarray(a) for a in (A, B, C))
    filt = make(kind, A, B, C, Q, R, S, np.zeros(3), np.eye(3))
    ref = filt.clone()
    xc, Pc = filt.correct(y[0], u[0], *args)
    xc[:] = 1e6  # the caller's arrays are theirs
    Pc[:] = 0.0
    np.testing.assert_array_less(np.abs(filt.state), 1e3)
    assert np.all(np.linalg.eigvalsh(filt.covariance) > 0)
    # Setting the covariance to its own value after a correction keeps the measurement that the
    # decorrelated prediction (S ≠ 0) needs: the prediction is unchanged.
    ref.correct(y[0], u[0], *args)
    filt.covariance = filt.covariance
    filt.state = filt.state
    np.testing.assert_allclose(filt.predict(u[0], *args)[0], ref.predict(u[0], *args)[0],
                               atol=1e-12)


@pytest.mark.parametrize("kind", ["ekf", pytest.param("ukf", marks=pytest.mark.slow)])
def test_blocked_run_matches_the_general_scan(kind):
    # correct_every=M uses the blocked runner; a Measurement list the general scan.
    A, B, C, Q, R, S = random_system(5, 1, 1, seed=7, correlated=False)
    y, u = simulate(A, B, C, Q, R, S, 203, seed=7)
    y[37] = np.nan
    args = tuple(jnp.asarray(a) for a in (A, B, C))
    filt = make(kind, A, B, C, Q, R, S, np.zeros(5), np.eye(5))
    a = nlid.run_filter(filt, (y, u), correct_every=10, args=args)
    b = nlid.run_filter(filt, (y, u), args=args,
                        measurements=[nlid.Measurement(filt.h, R, every=10)])
    # UKF: rounding amplified by the α = 1e-3 weights, relative to the size of the states (as
    # in test_exact_kalman_filter).
    tol = 0.0 if kind == "ekf" else 1e-9 * max(1.0, float(np.max(np.abs(b.states))))
    for name in ("states", "covariances", "predicted_states", "predicted_covariances",
                 "outputs", "log_likelihoods"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=tol,
                                   err_msg=name)
    np.testing.assert_array_equal(a.corrected, b.corrected)


def test_ar1_innovations_form():
    """Innovations form x+ = a x + k e, y = x + e (a=0.9, k=0.5, λ=1)."""
    a, kk, lam = 0.9, 0.5, 1.0
    Q, S, R = np.array([[kk * lam * kk]]), np.array([[kk * lam]]), np.array([[lam]])
    rng = np.random.default_rng(0)
    N = 400
    e = rng.normal(size=N)
    x = np.zeros(N + 1)
    y = np.zeros(N)
    for k in range(N):
        y[k] = x[k] + e[k]
        x[k + 1] = a * x[k] + kk * e[k]

    def f(x, u):
        return a * x

    def h(x, u):
        return x

    for cls in (nlid.ExtendedKalmanFilter, nlid.UnscentedKalmanFilter):
        with_s = nlid.run_filter(cls(f, h, [0.0], 1.0, Q, R, S), (y, None))
        # With S the filter is the model's one-step predictor: P -> 0 and the state is exact.
        assert with_s.predicted_covariances[-1, 0, 0] < 1e-12
        err = with_s.predicted_states[50:, 0] - x[50:N]
        assert np.max(np.abs(err)) < 1e-8
        # Without S the reported P is ≈ 0.53 while the true error variance is ≈ 0.054.
        no_s = nlid.run_filter(cls(f, h, [0.0], 1.0, Q, R), (y, None))
        P = no_s.predicted_covariances[-1, 0, 0]
        Pstar = (0.06 + np.sqrt(0.06**2 + 1.0)) / 2  # root of P² − 0.06 P − 0.25 = 0
        assert abs(P - Pstar) < 1e-9 and abs(P - 0.53) < 0.01
        Kf = Pstar / (Pstar + 1)
        true_var = (kk - a * Kf) ** 2 / (1 - (a * (1 - Kf)) ** 2)
        assert abs(true_var - 0.054) < 0.001
        emp = np.var(no_s.predicted_states[50:, 0] - x[50:N])
        assert abs(emp - true_var) < 0.25 * true_var


def test_correlated_noise_timing_convention():
    """S is the same-step E[w_k v_kᵀ]: it only affects the prediction right after a correction."""
    A, B, C, Q, R, S = random_system(2, 1, 1, seed=3, correlated=True)
    y, u = simulate(A, B, C, Q, R, S, 30, seed=3)
    args = tuple(jnp.asarray(a) for a in (A, B, C))
    with_s = nlid.run_filter(make("ekf", A, B, C, Q, R, S, np.zeros(2), np.eye(2)), (y, u),
                             correct_every=5, args=args)
    no_s = nlid.run_filter(make("ekf", A, B, C, Q, R, None, np.zeros(2), np.eye(2)), (y, u),
                           correct_every=5, args=args)
    # Identical up to the first correction's prediction (sample 0 -> 1), then they differ.
    np.testing.assert_allclose(with_s.states[0], no_s.states[0])
    assert np.max(np.abs(with_s.predicted_states[1] - no_s.predicted_states[1])) > 1e-6


@pytest.mark.slow
def test_nonadditive_noise_matches_additive_on_linear_model():
    A, B, C, Q, R, _ = random_system(3, 2, 1, seed=7, correlated=False)
    y, u = simulate(A, B, C, Q, R, None, 60, seed=7)
    Gw = np.array([[1.0], [0.5], [-0.2]])
    Qw = np.array([[0.3]])

    def f_add(x, u):
        return A @ x + B @ u

    def f_na(x, u, w):
        return A @ x + B @ u + Gw @ w

    def h_add(x, u):
        return C @ x

    def h_na(x, u, v):
        return C @ x + 2.0 * v

    for cls in (nlid.ExtendedKalmanFilter, nlid.UnscentedKalmanFilter):
        r1 = nlid.run_filter(cls(f_add, h_add, np.zeros(3), np.eye(3), Gw @ Qw @ Gw.T, 4.0 * R),
                             (y, u))
        na = cls(f_na, h_na, np.zeros(3), np.eye(3), Qw, R, nu=1, additive_process_noise=False,
                 additive_measurement_noise=False)
        r2 = nlid.run_filter(na, (y, u))
        np.testing.assert_allclose(r2.states, r1.states, atol=1e-9)
        np.testing.assert_allclose(r2.covariances, r1.covariances, atol=1e-9)
        assert abs(r1.log_likelihood - r2.log_likelihood) < 1e-8


def nl_f(x, u):
    return jnp.array([x[0] + 0.1 * x[1], 0.9 * x[1] - 0.2 * jnp.sin(x[0]) + 0.1 * u[0]])


def nl_h(x, u):
    return jnp.array([x[0] ** 2 / 5.0 + x[1]])


@pytest.mark.slow
def test_ekf_jacobian_options_agree():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(80, 1))
    y = rng.normal(size=(80, 1))

    def F(x, u):
        return jnp.array([[1.0, 0.1], [-0.2 * jnp.cos(x[0]), 0.9]])

    def H(x, u):
        return jnp.array([[2 * x[0] / 5.0, 1.0]])

    ref = nlid.run_filter(nlid.ExtendedKalmanFilter(nl_f, nl_h, [0.3, 0.0], np.eye(2),
                                                    0.01 * np.eye(2), 0.1), (y, u))
    user = nlid.run_filter(nlid.ExtendedKalmanFilter(nl_f, nl_h, [0.3, 0.0], np.eye(2),
                                                     0.01 * np.eye(2), 0.1, state_jacobian=F,
                                                     measurement_jacobian=H), (y, u))
    np.testing.assert_allclose(user.states, ref.states, atol=1e-12)
    for method, tol in (("forward", 1e-5), ("central", 1e-7)):
        fd = nlid.run_filter(nlid.ExtendedKalmanFilter(nl_f, nl_h, [0.3, 0.0], np.eye(2),
                                                       0.01 * np.eye(2), 0.1, jacobian=method),
                             (y, u))
        np.testing.assert_allclose(fd.states, ref.states, atol=tol)


@pytest.mark.slow
def test_multiple_measurements_with_own_rates():
    A, B, C, Q, R, _ = random_system(3, 2, 1, seed=11, correlated=False)
    R = np.diag(np.diag(R))
    y, u = simulate(A, B, C, Q, R, None, 60, seed=11)
    c0, c1 = C[0], C[1]
    m1 = nlid.Measurement(lambda x, u: jnp.atleast_1d(c0 @ x), R[0, 0], every=1, outputs=[0])
    m2 = nlid.Measurement(lambda x, u: jnp.atleast_1d(c1 @ x), R[1, 1], every=4, outputs=[1],
                          offset=2)

    def f(x, u):
        return A @ x + B @ u

    def h(x, u):
        return C @ x

    for cls in (nlid.ExtendedKalmanFilter, nlid.UnscentedKalmanFilter):
        filt = cls(f, h, np.zeros(3), np.eye(3), Q, R)
        res = nlid.run_filter(filt, (y, u), measurements=[m1, m2])
        assert res.corrected[:, 0].all()
        np.testing.assert_array_equal(res.corrected[:, 1], np.arange(60) % 4 == 2)
        # Reference: sequential scalar updates are the joint update (diagonal R) where both are
        # due; otherwise only channel 0.
        x, P = np.zeros(3), np.eye(3)
        for k in range(60):
            rows = [0] + ([1] if k % 4 == 2 else [])
            Cs, Rs = C[rows], R[np.ix_(rows, rows)]
            Syy = Cs @ P @ Cs.T + Rs
            K = P @ Cs.T @ np.linalg.inv(Syy)
            x = x + K @ (y[k, rows] - Cs @ x)
            P = P - K @ Syy @ K.T
            np.testing.assert_allclose(res.states[k], x, atol=1e-9)
            x, P = A @ x + B @ u[k], A @ P @ A.T + Q
        # The online API with Measurements (their own sizes) gives the same run.
        for k in range(8):
            filt.correct(y[k, [0]], u[k], measurement=m1)
            if k % 4 == 2:
                filt.correct(y[k, [1]], u[k], measurement=m2)
            np.testing.assert_allclose(filt.state, res.states[k], atol=1e-10)
            filt.predict(u[k])
            np.testing.assert_allclose(filt.state, res.predicted_states[k + 1], atol=1e-10)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_rts_smoother_matches_reference(kind):
    A, B, C, Q, R, S = random_system(3, 2, 1, seed=13, correlated=False)
    y, u = simulate(A, B, C, Q, R, None, 50, seed=13)
    args = tuple(jnp.asarray(a) for a in (A, B, C))
    filt = make(kind, A, B, C, Q, R, None, np.zeros(3), np.eye(3))
    sm = nlid.rts_smooth(filt, (y, u), correct_every=2, args=args)
    xs, Ps, xps, Pps, _ = kf_reference(A, B, C, Q, R, None, np.zeros(3), np.eye(3), y, u, 2)
    xsm, Psm = xs.copy(), Ps.copy()
    for k in range(48, -1, -1):
        G = Ps[k] @ A.T @ np.linalg.inv(Pps[k + 1])
        xsm[k] = xs[k] + G @ (xsm[k + 1] - xps[k + 1])
        Psm[k] = Ps[k] + G @ (Psm[k + 1] - Pps[k + 1]) @ G.T
    np.testing.assert_allclose(sm.states, xsm, atol=1e-9)
    np.testing.assert_allclose(sm.covariances, Psm, atol=1e-9)
    # Smoothing never increases the variance.
    assert np.all(np.diagonal(sm.covariances, axis1=1, axis2=2)
                  <= np.diagonal(sm.filtered.covariances, axis1=1, axis2=2) + 1e-12)


def test_estimator_from_state_space_and_model():
    A, B, C, Q, R, S = random_system(2, 1, 1, seed=2, correlated=True)

    def f(x, u):
        return A @ x + B @ u

    def h(x, u):
        return C @ x

    ss = nlid.StateSpaceForm(f=f, h=h, nx=2, Q=Q, R=R, S=S, x0=[0.1, 0.2], Ts=0.01, nu=1)

    class Model:
        def state_space(self):
            return ss

    y, u = simulate(A, B, C, Q, R, S, 30, seed=2)
    ref = kf_reference(A, B, C, Q, R, S, np.array([0.1, 0.2]), np.eye(2), y, u, 1)
    for kind in ("ekf", "ukf"):
        for src in (ss, Model()):
            filt = nlid.estimator(src, kind)
            np.testing.assert_allclose(nlid.run_filter(filt, (y, u)).states, ref[0], atol=1e-9)
    assert isinstance(nlid.estimator(ss, "pf", n_particles=10), nlid.ParticleFilter)
    # S=None overrides the form's cross-covariance.
    assert nlid.estimator(ss, "ekf", S=None).S is None
    data = nlid.IOData(y, u, Ts=0.01)
    res = nlid.run_filter(nlid.estimator(ss, "ekf"), data)
    np.testing.assert_allclose(res.time, data.time)
    two = nlid.run_filter(nlid.estimator(ss, "ekf"), nlid.merge(data, data[:10]))
    assert isinstance(two, list) and len(two) == 2 and two[1].states.shape == (10, 2)
    with pytest.raises(ValueError, match="kind"):
        nlid.estimator(ss, "kalman")
    with pytest.raises(TypeError, match="state_space"):
        nlid.estimator(object(), "ekf")


def _textbook_ut_update(h, x, P, R, alpha, beta, kappa):
    """Independent reference: MATLAB's sigma points and weights, the textbook sums."""
    n = x.shape[0]
    c = alpha**2 * (n + kappa)
    L = np.linalg.cholesky(P)
    X = np.vstack([x, x + np.sqrt(c) * L.T, x - np.sqrt(c) * L.T])
    wm = np.full(2 * n + 1, 1.0 / (2 * c))
    wm[0] = 1.0 - n / c
    wc = wm.copy()
    wc[0] += 1.0 - alpha**2 + beta
    Z = np.array([h(xi) for xi in X])
    zhat = wm @ Z
    dZ, dX = Z - zhat, X - x
    Pyy = (wc[:, None] * dZ).T @ dZ + R
    Pxy = (wc[:, None] * dX).T @ dZ
    K = Pxy @ np.linalg.inv(Pyy)
    return K, P - K @ Pyy @ K.T


@pytest.mark.parametrize("alpha", [pytest.param(1.0, marks=pytest.mark.slow), 1e-3])
def test_ukf_scalar_update_square_root(alpha):
    # The scalar-measurement factor update (Potter's form, no QR) against the textbook
    # covariance update, for a nonlinear h whose second differences matter.
    from nlid.filters._spec import MeasSpec, make_meas_noise
    from nlid.filters._ukf import ukf_correct

    rng = np.random.default_rng(11)
    n = 5
    G = rng.normal(size=(n, n))
    P = 0.2 * (G @ G.T + 0.5 * np.eye(n))
    x = rng.normal(size=n)
    R = np.array([[0.03]])
    a = rng.normal(size=n)

    def h(xx):
        return jnp.atleast_1d(jnp.sin(a @ xx) + 0.3 * (xx[0] * xx[1]))

    meas = MeasSpec(h=lambda xx, u: h(xx), ny=1, nv=1)
    xn, Ln, info = ukf_correct(meas, make_meas_noise(R), jnp.asarray(x),
                               jnp.asarray(np.linalg.cholesky(P)), jnp.array([0.4]),
                               jnp.zeros(0), (), (alpha, 2.0, 0.0))
    assert int(info.status) == 0
    K, P_ref = _textbook_ut_update(lambda xx: np.asarray(h(jnp.asarray(xx))), x, P, R,
                                   alpha, 2.0, 0.0)
    Ln = np.asarray(Ln)
    scale = np.max(np.abs(P))
    np.testing.assert_allclose(Ln @ Ln.T, P_ref, rtol=0, atol=1e-9 * scale)
    assert np.all(np.linalg.eigvalsh(P_ref) > 0)
