"""ARX and OE: exact recovery, consistency with noise, realisation, prediction, responses."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import freqz, lfilter

import nlid
from nlid.hw._linear import lfilter as jlfilter
from nlid.hw._linear import lfilter_states

B_TRUE = np.array([0.0, 0.5, 0.3])
A_TRUE = np.array([1.0, -1.2, 0.5])


def _data(y, u, Ts=0.1):
    return nlid.IOData(y, u, Ts, output_names="y", input_names=["u1", "u2"][: np.ndim(u)]
                       if np.ndim(u) == 2 else "u1")


@pytest.fixture(scope="module")
def siso():
    rng = np.random.default_rng(0)
    u = rng.standard_normal(600)
    y = lfilter(B_TRUE, A_TRUE, u)
    return nlid.IOData(y, u, 0.1)


def test_arx_recovers_noise_free_system_exactly(siso):
    m = nlid.arx(siso, (2, 2, 1))
    np.testing.assert_allclose(m.A, A_TRUE, atol=1e-10)
    np.testing.assert_allclose(m.B, B_TRUE, atol=1e-10)
    assert m.nk == 1 and m.na == 2 and m.nb == 2 and m.structure == "ARX"
    assert m.report.fit_percent[0] > 99.999
    assert "ARX" in str(m)


def test_arx_miso_exact_and_consistent_with_noise():
    rng = np.random.default_rng(1)
    N = 20000
    u = rng.standard_normal((N, 2))
    e = 0.2 * rng.standard_normal(N)
    b2 = np.array([0.0, 0.0, -0.4, 0.2])  # nk = 2, nb = 2
    y0 = lfilter(B_TRUE, A_TRUE, u[:, 0]) + lfilter(b2, A_TRUE, u[:, 1])
    y = y0 + lfilter([1.0], A_TRUE, e)  # the ARX noise model 1/A: least squares is consistent
    m = nlid.arx(nlid.IOData(y, u, 1.0), (2, [2, 2], [1, 2]))
    np.testing.assert_allclose(m.A, A_TRUE, atol=0.01)
    np.testing.assert_allclose(m.B[0], B_TRUE, atol=0.01)
    np.testing.assert_allclose(m.B[1], b2, atol=0.01)
    assert abs(m.noise_variance[0, 0] - 0.04) < 0.003
    ex = nlid.arx(nlid.IOData(y0, u, 1.0), (2, [2, 2], [1, 2]))
    np.testing.assert_allclose(ex.B[1], b2, atol=1e-10)
    assert list(ex.nk) == [1, 2]


def test_oe_recovers_noise_free_system_exactly(siso):
    m = nlid.oe(siso, (2, 2, 1))
    np.testing.assert_allclose(m.F, A_TRUE, atol=1e-7)
    np.testing.assert_allclose(m.B, B_TRUE, atol=1e-7)
    assert m.structure == "OE" and m.report.focus == "simulation"


def test_oe_consistent_with_output_noise_where_arx_is_biased():
    rng = np.random.default_rng(2)
    N = 4000
    u = rng.standard_normal(N)
    y = lfilter(B_TRUE, A_TRUE, u) + 0.5 * rng.standard_normal(N)  # white output noise
    d = nlid.IOData(y, u, 1.0)
    m = nlid.oe(d, (2, 2, 1))
    np.testing.assert_allclose(m.F, A_TRUE, atol=0.03)
    np.testing.assert_allclose(m.B, B_TRUE, atol=0.03)
    assert abs(m.noise_variance[0, 0] - 0.25) < 0.02
    a = nlid.arx(d, (2, 2, 1))
    assert np.max(np.abs(a.A - A_TRUE)) > 3 * np.max(np.abs(m.F - A_TRUE))


def test_oe_miso_direct_feedthrough_and_integrator():
    rng = np.random.default_rng(3)
    N = 800
    u = rng.standard_normal((N, 2))
    y = lfilter([0.7, 0.2], [1.0, -0.6], u[:, 0]) + lfilter([0.0, 1.0], [1.0, 0.3], u[:, 1])
    m = nlid.oe(nlid.IOData(y, u, 1.0), ([2, 1], [1, 1], [0, 1]))
    np.testing.assert_allclose(m.B[0], [0.7, 0.2], atol=1e-7)
    np.testing.assert_allclose(m.F[1], [1.0, 0.3], atol=1e-7)
    # an integrator: position = Σ velocity, velocity = 0.2 q^-1 / (1 - 0.8 q^-1) force
    f = rng.standard_normal(N)
    pos = lfilter([0.0, 0.2], np.convolve([1.0, -0.8], [1.0, -1.0]), f)
    mi = nlid.oe(nlid.IOData(pos, f, 1.0), (1, 1, 1), integrator=True)
    np.testing.assert_allclose(mi.F, np.convolve([1.0, -0.8], [1.0, -1.0]), atol=1e-7)
    np.testing.assert_allclose(mi.B, [0.0, 0.2], atol=1e-7)


def test_oe_recovers_a_record_that_starts_in_motion():
    # A slow, lightly damped system (poles 0.98 e^{±0.1j}) recorded from sample 400 of a run
    # that started earlier: the record opens with a free response lasting ~200 samples. A
    # zero-initial-state fit bends F and B to imitate it; the default estimates the initial
    # state and recovers the true polynomials.
    rng = np.random.default_rng(7)
    f_true = np.real(np.poly(0.98 * np.exp([0.1j, -0.1j])))
    b_true = np.array([0.0, 0.05, 0.04])
    u = rng.standard_normal(1400)
    y = lfilter(b_true, f_true, u)
    d = nlid.IOData(y[400:], u[400:], 1.0)
    m = nlid.oe(d, (2, 2, 1))
    np.testing.assert_allclose(m.F, f_true, atol=1e-6)
    np.testing.assert_allclose(m.B, b_true, atol=1e-6)
    # the estimated initial state reproduces the record from its first sample
    sim = m.simulate(d, m.initial_states[0]).ys[0][:, 0]
    np.testing.assert_allclose(sim, y[400:], atol=1e-5)
    assert m.report.fit_percent[0] > 99.99
    # the former default (zero initial state) is biased on this record
    z = nlid.oe(d, (2, 2, 1), initial_state="zero")
    assert np.max(np.abs(z.B - b_true)) > 2e-3 and z.report.fit_percent[0] < 95.0


def test_oe_on_the_real_robot_arm_record(robot_arm_real):
    est = robot_arm_real
    assert est.n_samples == 1984
    m = nlid.oe(est, (8, 8, 1))
    assert m.report.fit_percent[0] >= 90.0  # the fit from the estimated initial state
    y = est.ys[0][:, 0]
    sim = m.simulate(est, m.initial_states[0]).ys[0][:, 0]
    assert 100 * (1 - np.linalg.norm(y - sim) / np.linalg.norm(y - y.mean())) >= 90.0
    assert np.max(np.abs(np.roots(m.F))) < 1.0


def test_oe_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    u = jnp.asarray(rng.standard_normal(100))

    @jax.jit
    def out(th):
        return jlfilter(jnp.concatenate([jnp.zeros(1), th[:2]]),
                        jnp.concatenate([jnp.ones(1), th[2:]]), u)

    th = np.array([0.5, 0.3, -1.2, 0.5])
    J = np.asarray(jax.jacfwd(out)(jnp.asarray(th)))
    eps = 1e-6
    fd = np.stack([(out(jnp.asarray(th + eps * e)) - out(jnp.asarray(th - eps * e))) / (2 * eps)
                   for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-8)


def test_ssdata_realisation_states_and_simulation(siso):
    m = nlid.PolynomialModel([1.0], B_TRUE, A_TRUE, 0.1)
    A, B, C, D = m.ssdata()
    np.testing.assert_allclose(A, [[1.2, 1.0], [-0.5, 0.0]])
    np.testing.assert_allclose(B[:, 0], [0.5, 0.3])
    np.testing.assert_allclose(C, [[1.0, 0.0]])
    np.testing.assert_allclose(D, [[0.0]])
    out, xs = m.simulate(siso, return_states=True)
    np.testing.assert_allclose(out.y, siso.y, atol=1e-12)
    np.testing.assert_allclose(xs[0] @ C.T, siso.y, atol=1e-12)  # y = C x (nk = 1)
    y2, z = lfilter_states(jnp.asarray(B_TRUE), jnp.asarray(A_TRUE), jnp.asarray(siso.u[:, 0]))
    np.testing.assert_allclose(np.asarray(z), xs[0], atol=1e-12)  # the same coordinates
    # with an initial state: the free response C A^t x0 is added
    x0 = np.array([1.0, -0.5])
    free = np.array([C @ np.linalg.matrix_power(A, t) @ x0 for t in range(siso.N)])
    np.testing.assert_allclose(m.simulate(siso, x0=x0).y, siso.y + free, atol=1e-10)


def test_arx_k_step_prediction_against_direct_recursion():
    rng = np.random.default_rng(5)
    N = 300
    u = rng.standard_normal(N)
    y = lfilter(B_TRUE, A_TRUE, u) + 0.3 * lfilter([1.0], A_TRUE, rng.standard_normal(N))
    d = nlid.IOData(y, u, 1.0)
    m = nlid.arx(d, (2, 2, 1))
    a, b = m.A, m.B
    p1 = m.predict(d, 1).y[:, 0]
    t = 50
    np.testing.assert_allclose(p1[t], -a[1] * y[t - 1] - a[2] * y[t - 2] + b[1] * u[t - 1]
                               + b[2] * u[t - 2], atol=1e-12)
    # 3-step: iterate the model from measured outputs up to t-3
    yy = list(y[t - 5:t - 2])  # y(t-5), y(t-4), y(t-3)
    for s in (t - 2, t - 1, t):
        yy.append(-a[1] * yy[-1] - a[2] * yy[-2] + b[1] * u[s - 1] + b[2] * u[s - 2])
    np.testing.assert_allclose(m.predict(d, 3).y[t, 0], yy[-1], atol=1e-12)
    # a horizon longer than the record is simulation
    np.testing.assert_allclose(m.predict(d, N + 5).y, m.simulate(d).y, atol=1e-9)
    np.testing.assert_allclose(m.predict(d, np.inf).y, m.simulate(d).y)


def test_frequency_and_step_response():
    m = nlid.PolynomialModel([1.0], B_TRUE, A_TRUE, 0.1)
    w, H = m.frequency_response(n=64)
    _, Href = freqz(B_TRUE, A_TRUE, worN=w * 0.1)
    np.testing.assert_allclose(H[:, 0], Href, rtol=1e-10)
    t, s = m.step_response(40)
    np.testing.assert_allclose(s[:, 0], lfilter(B_TRUE, A_TRUE, np.ones(40)), atol=1e-12)
    np.testing.assert_allclose(t[1], 0.1)


def test_state_space_forms():
    m = nlid.PolynomialModel([1.0], B_TRUE, A_TRUE, 0.1, noise_variance=0.04)
    ss = m.state_space(Q=1e-3)
    np.testing.assert_allclose(ss.Q, 1e-3 * np.eye(2))
    np.testing.assert_allclose(ss.R, [[0.04]])
    x = jnp.array([0.3, -0.1])
    np.testing.assert_allclose(ss.f(x, jnp.array([1.0])), m.ssdata()[0] @ x + m.ssdata()[1][:, 0])
    arx = nlid.PolynomialModel(A_TRUE, B_TRUE, None, 0.1, noise_variance=0.04)
    ssa = arx.state_space()
    K = arx.noise_gain()
    np.testing.assert_allclose(K[:, 0], [1.2, -0.5])
    np.testing.assert_allclose(ssa.S, K * 0.04)
    with pytest.raises(ValueError, match="'Q' applies to output-error models"):
        arx.state_space(Q=1.0)


def test_bad_orders_and_data(siso):
    with pytest.raises(ValueError, match="'na' must be >= 0"):
        nlid.arx(siso, (-1, 2, 1))
    with pytest.raises(ValueError, match="'nk' must be >= 0"):
        nlid.oe(siso, (2, 2, -1))
    with pytest.raises(ValueError, match="'nb' must be >= 1"):
        nlid.oe(siso, (0, 2, 1))
    with pytest.raises(TypeError, match="integers"):
        nlid.arx(siso, (2.5, 2, 1))
    with pytest.raises(ValueError, match="sequence"):
        nlid.arx(siso, (2, 2))
    with pytest.raises(ValueError, match="one value per input"):
        nlid.arx(siso, (2, [1, 1], 1))
    short = siso[:10]
    with pytest.raises(ValueError, match="usable samples"):
        nlid.arx(short, (4, 4, 1))
    with pytest.raises(ValueError, match="samples"):
        nlid.oe(short, (6, 6, 1))
    two = nlid.IOData(np.zeros((20, 2)), np.zeros(20), 1.0)
    with pytest.raises(ValueError, match="one output"):
        nlid.arx(two, (1, 1, 1))
    with pytest.raises(TypeError, match="IOData"):
        nlid.oe(np.zeros(10), (1, 1, 1))
    with pytest.raises(ValueError, match="monic"):
        nlid.PolynomialModel([2.0, 1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="either 'A' or 'F'"):
        nlid.PolynomialModel([1.0, 0.5], [0.0, 1.0], [1.0, 0.2])
