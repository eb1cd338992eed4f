"""Bad input gives clear errors; the UKF stays positive definite over a long nonlinear run."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlid
from nlid.filters._ukf import ukf_correct, ukf_predict


def f2(x, u):
    return jnp.array([x[0] + 0.1 * x[1], 0.9 * x[1] + u[0]])


def h2(x, u):
    return x[:1]


CLASSES = [nlid.ExtendedKalmanFilter, nlid.UnscentedKalmanFilter]


@pytest.mark.parametrize("cls", CLASSES)
def test_shape_errors(cls):
    with pytest.raises(ValueError, match="'x0' must be a vector"):
        cls(f2, h2, np.zeros((2, 2)), np.eye(2), np.eye(2), 1.0)
    with pytest.raises(ValueError, match="'P0' must have shape \\(2, 2\\)"):
        cls(f2, h2, np.zeros(2), np.eye(3), np.eye(2), 1.0)
    with pytest.raises(ValueError, match="'Q' must have shape \\(2, 2\\)"):
        cls(f2, h2, np.zeros(2), np.eye(2), np.eye(3), 1.0)
    with pytest.raises(ValueError, match="'S' must have shape \\(2, 1\\)"):
        cls(f2, h2, np.zeros(2), np.eye(2), np.eye(2), 1.0, S=np.zeros(3))
    with pytest.raises(TypeError, match="'f' must be callable"):
        cls("f", h2, np.zeros(2), np.eye(2), np.eye(2), 1.0)
    filt = cls(f2, h2, np.zeros(2), np.eye(2), 0.1 * np.eye(2), 1.0, nu=1)
    with pytest.raises(ValueError, match="'y' must have shape \\(1,\\)"):
        filt.correct([1.0, 2.0], [0.0])
    with pytest.raises(ValueError, match="'u' must have 1 element"):
        filt.predict([0.0, 1.0])
    with pytest.raises(ValueError, match="'u' is required"):
        filt.predict()
    with pytest.raises(ValueError, match="data have 2 input"):
        nlid.run_filter(filt, (np.zeros((5, 1)), np.zeros((5, 2))))
    with pytest.raises(ValueError, match="'u' must be \\(N,\\) or \\(N, nu\\)"):
        nlid.run_filter(filt, (np.zeros((5, 1)), np.zeros((4, 1))))
    with pytest.raises(TypeError, match="'data' must be an nlid.IOData"):
        nlid.run_filter(filt, np.zeros((5, 1)))
    with pytest.raises(ValueError, match="'u' must be finite"):
        nlid.run_filter(filt, (np.zeros((5, 1)), np.full((5, 1), np.nan)))
    with pytest.raises(ValueError, match="correct_every"):
        nlid.run_filter(filt, (np.zeros((5, 1)), np.zeros((5, 1))), correct_every=0)


@pytest.mark.parametrize("cls", CLASSES)
def test_nan_and_non_pd_inputs(cls):
    with pytest.raises(ValueError, match="'x0' must be finite"):
        cls(f2, h2, [np.nan, 0.0], np.eye(2), np.eye(2), 1.0)
    with pytest.raises(ValueError, match="'P0' must be finite"):
        cls(f2, h2, np.zeros(2), [[np.nan, 0], [0, 1]], np.eye(2), 1.0)
    with pytest.raises(ValueError, match="'P0' must be positive definite"):
        cls(f2, h2, np.zeros(2), np.diag([1.0, 0.0]), np.eye(2), 1.0)
    with pytest.raises(ValueError, match="'P0' must be symmetric"):
        cls(f2, h2, np.zeros(2), [[1.0, 0.5], [0.0, 1.0]], np.eye(2), 1.0)
    with pytest.raises(ValueError, match="'Q' must be positive semi-definite"):
        cls(f2, h2, np.zeros(2), np.eye(2), np.diag([1.0, -1.0]), 1.0)
    with pytest.raises(ValueError, match="'R' must be positive definite"):
        cls(f2, h2, np.zeros(2), np.eye(2), np.eye(2), 0.0)
    with pytest.raises(ValueError, match="Q, S"):
        cls(f2, h2, np.zeros(2), np.eye(2), 0.01 * np.eye(2), 1.0, S=[[5.0], [0.0]])
    with pytest.raises(ValueError, match="'jitter' must be a finite non-negative"):
        cls(f2, h2, np.zeros(2), np.eye(2), np.eye(2), 1.0, jitter=-1.0)
    filt = cls(f2, h2, np.zeros(2), np.eye(2), np.eye(2), 1.0)
    with pytest.raises(ValueError, match="'covariance' must be positive definite"):
        filt.covariance = -np.eye(2)


@pytest.mark.parametrize("cls", CLASSES)
def test_wrong_function_sizes(cls):
    def f_bad(x, u):
        return x[:1]

    with pytest.raises(ValueError, match="state transition function f must return .*\\(2,\\)"):
        cls(f_bad, h2, np.zeros(2), np.eye(2), np.eye(2), 1.0, nu=1)  # checked at construction
    filt = cls(f_bad, h2, np.zeros(2), np.eye(2), np.eye(2), 1.0)  # checked on first use
    with pytest.raises(ValueError, match="state transition function f must return"):
        filt.predict([0.0])
    with pytest.raises(ValueError, match="state transition function f must return"):
        nlid.run_filter(filt, (np.zeros((3, 1)), np.zeros((3, 1))))

    def h_bad(x, u):
        return x

    with pytest.raises(ValueError, match="measurement function h must return .*\\(1,\\)"):
        cls(f2, h_bad, np.zeros(2), np.eye(2), np.eye(2), 1.0, nu=1)


@pytest.mark.parametrize("cls", CLASSES)
def test_numerical_failures_name_the_matrix_and_sample(cls):
    # h(x, u) = u·x₁: a huge input makes the innovation covariance overflow at sample 4.
    def h_scaled(x, u):
        return u[0] * x[:1]

    filt = cls(f2, h_scaled, np.zeros(2), np.eye(2), 0.1 * np.eye(2), 1.0)
    u = np.ones((8, 1))
    u[4] = 1e200
    with pytest.raises(nlid.NotPositiveDefiniteError,
                       match="innovation covariance is not positive definite at sample 4"):
        nlid.run_filter(filt, (np.zeros((8, 1)), u))
    with pytest.raises(nlid.NotPositiveDefiniteError, match="innovation covariance"):
        filt.correct([0.0], [1e200])

    def f_nan(x, u):
        return jnp.where(u[0] > 1, jnp.nan, 1.0) * x

    filt = cls(f_nan, h2, np.zeros(2), np.eye(2), 0.1 * np.eye(2), 1.0)
    u = np.zeros((6, 1))
    u[2] = 5.0
    with pytest.raises(nlid.FilterDivergedError, match="at sample 2"):
        nlid.run_filter(filt, (np.zeros((6, 1)), u))


def test_particle_filter_errors():
    def tr(p, u, key):
        return p

    def lik(p, y, u):
        return jnp.zeros(p.shape[0])

    with pytest.raises(ValueError, match="'resampling' must be one of"):
        nlid.ParticleFilter(tr, lik, [0.0], 1.0, resampling="bogus")
    with pytest.raises(ValueError, match="'estimate' must be one of"):
        nlid.ParticleFilter(tr, lik, [0.0], 1.0, estimate="median")
    with pytest.raises(ValueError, match="'n_particles'"):
        nlid.ParticleFilter(tr, lik, [0.0], 1.0, n_particles=1)
    with pytest.raises(ValueError, match="'P0' must be positive definite"):
        nlid.ParticleFilter(tr, lik, [0.0, 0.0], np.zeros((2, 2)))
    with pytest.raises(ValueError, match="'circular'"):
        nlid.ParticleFilter(tr, lik, [0.0], 1.0, circular=[3])
    with pytest.raises(TypeError, match="'key'"):
        nlid.ParticleFilter(tr, lik, [0.0], 1.0, key="seed")
    pf = nlid.ParticleFilter(lambda p, u, key: p[:, :1], lik, [0.0, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="particle transition function must return"):
        pf.predict()
    pf = nlid.ParticleFilter(tr, lambda p, y, u: jnp.zeros(3), [0.0], 1.0, n_particles=10)
    with pytest.raises(ValueError, match="likelihood"):
        pf.correct([0.0])


def test_measurement_errors():
    with pytest.raises(ValueError, match="'every'"):
        nlid.Measurement(h2, 1.0, every=0)
    with pytest.raises(ValueError, match="'offset'"):
        nlid.Measurement(h2, 1.0, every=2, offset=2)
    with pytest.raises(ValueError, match="needs its noise covariance"):
        nlid.Measurement(h2)
    filt = nlid.ExtendedKalmanFilter(f2, h2, np.zeros(2), np.eye(2), np.eye(2), 1.0)
    m = nlid.Measurement(h2, 1.0, outputs=[3])
    with pytest.raises(ValueError, match="beyond the data"):
        nlid.run_filter(filt, (np.zeros((4, 1)), np.zeros((4, 1))), measurements=[m])


# ---------------------------------------------------------------------------------------------
# Long run: the square-root UKF at alpha = 1e-3 on a 14-state nonlinear model
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_ukf_stays_positive_definite_100k_steps():
    nx, hidden, n_steps = 14, 14, 100_000
    rng = np.random.default_rng(0)
    W1 = jnp.asarray(rng.normal(size=(hidden, nx + 1)) / np.sqrt(nx + 1))
    b = jnp.asarray(0.1 * rng.normal(size=hidden))
    W2 = -0.3 * W1[:, :nx].T

    def f(x, u):
        return x + W2 @ jax.nn.sigmoid(W1 @ jnp.concatenate([x, u]) + b)

    def h(x, u):
        return jnp.tanh(x[:1]) + 0.1 * x[1:2]

    G = rng.normal(size=(nx, nx)) / np.sqrt(nx)
    Q = 1e-4 * (G @ G.T + 0.1 * np.eye(nx))
    R = np.array([[1e-2]])
    filt = nlid.UnscentedKalmanFilter(f, h, np.zeros(nx), 1e-2 * np.eye(nx), Q, R, alpha=1e-3)
    core, params = filt.core, filt.core_params
    us = jnp.asarray(np.sin(0.01 * np.arange(n_steps))[:, None])
    ys = jnp.asarray(0.5 * np.sin(0.013 * np.arange(n_steps))[:, None])

    @jax.jit
    def run(st, us, ys):
        def body(st, inp):
            u, y, k = inp
            x, L = st
            x, L, info = ukf_correct(core.meas, params.mnoise, x, L, y, u, (), core.ut)
            x, L, _, status = ukf_predict(core.state, None, params.snoise, x, L, u, (),
                                          jnp.zeros(1), 0.0, core.ut)
            # P = L Lᵀ with L triangular: positive definite iff min |diag L| > 0.
            d = jnp.abs(jnp.diag(L))
            return (x, L), (jnp.min(d) / jnp.max(d), status | info.status, jnp.min(d))

        return jax.lax.scan(body, st, (us, ys, jnp.arange(us.shape[0])))

    (x, L), (ratio, status, min_diag) = run(filt.core_state, us, ys)
    ratio, status, min_diag = map(np.asarray, (ratio, status, min_diag))
    assert np.all(status == 0)
    assert np.all(np.isfinite(np.asarray(x)))
    assert ratio.min() > 1e-6
    # P(k+1|k) ⪰ Q, so its smallest eigenvalue stays above Q's; check at the end.
    P = np.asarray(L @ L.T)
    assert np.linalg.eigvalsh(P)[0] > 0.5 * np.linalg.eigvalsh(Q)[0]
    assert min_diag.min() > 0


# ------------------------------------------------- data checked against the model (issue 18)
@pytest.fixture(scope="module")
def arx_model():
    rng = np.random.default_rng(3)
    u = rng.normal(size=300)
    y = np.zeros(300)
    for k in range(1, 300):
        y[k] = 0.8 * y[k - 1] + 0.5 * u[k - 1] + 0.01 * rng.normal()
    d = nlid.IOData(y, u, 0.1, output_names="speed", input_names="torque")
    return nlid.arx(d, (1, 1, 1)), d


def test_run_filter_checks_ts_and_names(arx_model):
    m, d = arx_model
    filt = nlid.estimator(m)
    assert filt.form.Ts == 0.1
    slow = nlid.IOData(d.y, d.u, 0.5, output_names="speed", input_names="torque")
    with pytest.raises(ValueError, match="Ts = 0.5 s but the filter's model has Ts = 0.1 s.*"
                                         "check_ts=False"):
        nlid.run_filter(filt, slow)
    assert np.isfinite(nlid.run_filter(filt, slow, check_ts=False).log_likelihood)
    renamed = nlid.IOData(d.y, d.u, 0.1, output_names="y", input_names="torque")
    with pytest.raises(ValueError, match="'data' output names \\['y'\\] differ.*check_names"):
        nlid.run_filter(filt, renamed)
    renamed_u = nlid.IOData(d.y, d.u, 0.1, output_names="speed", input_names="u")
    with pytest.raises(ValueError, match="'data' input names \\['u'\\] differ"):
        nlid.rts_smooth(filt, renamed_u)
    assert nlid.run_filter(filt, renamed, check_names=False).states.shape == (300, m.nx)
    r1 = nlid.run_filter(filt, d)
    r2 = nlid.run_filter(filt, (d.y, d.u))  # arrays carry no Ts or names: not checked
    np.testing.assert_array_equal(r1.states, r2.states)


def test_hand_written_form_without_ts_is_not_checked():
    ss = nlid.StateSpaceForm(f=f2, h=h2, nx=2, Q=np.eye(2), R=1.0, nu=1)
    d = nlid.IOData(np.zeros(20), np.zeros(20), 0.25)
    assert nlid.run_filter(nlid.estimator(ss), d).states.shape == (20, 2)
    ss3 = nlid.StateSpaceForm(f=f2, h=h2, nx=2, Q=np.eye(2), R=1.0, nu=1, Ts=3.0)
    with pytest.raises(ValueError, match="Ts = 3 s"):
        nlid.run_filter(nlid.estimator(ss3), d)


@pytest.mark.parametrize("cls", CLASSES)
def test_wrong_x0_length_names_x0(cls, arx_model):
    with pytest.raises(ValueError, match="'x0' has the wrong length \\(give it 2 elements"):
        cls(f2, h2, np.zeros(3), np.eye(2), np.eye(2), 1.0)
    m, _ = arx_model
    with pytest.raises(ValueError, match=f"'x0' must have {m.nx} element"):
        nlid.estimator(m, x0=np.zeros(m.nx + 2))
    with pytest.raises(ValueError, match="'x0' has the wrong length"):
        nlid.ParticleFilter.gaussian(f2, h2, np.zeros(4), np.eye(2), np.eye(2), 1.0)
