"""NeuralStateSpace: structure, simulation (discrete and continuous), hand-off, bad input."""

from __future__ import annotations

import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm

import nlid


def _sig(z):
    return 1.0 / (1.0 + np.exp(-z))


@pytest.fixture(scope="module")
def seed_model():
    return nlid.NeuralStateSpace(
        14, 1, 15, 0.01, state_network=nlid.MLP([14], "sigmoid"),
        output_network=nlid.MLP([1], "sigmoid", weights_init="ones"), key=5,
        state_init="random")  # random dynamics, so that the comparisons are not trivial


def _np_seed(model, x0, us, residual=True):
    """Reference NumPy recursion of x+ = x + W1 σ(W0 [x; u] + b0) + b1, y = [x; H(x)]."""
    p = model.parameters()
    x, xs, ys = np.array(x0, float), [], []
    for u in us:
        h = p["output_W1"] @ _sig(p["output_W0"] @ x + p["output_b0"]) + p["output_b1"]
        xs.append(x)
        ys.append(np.concatenate([x, h]))
        n = p["state_W1"] @ _sig(p["state_W0"] @ np.concatenate([x, u]) + p["state_b0"]) \
            + p["state_b1"]
        x = x + n if residual else n
    return np.array(xs), np.array(ys)


def test_seed_structure_counts(seed_model):
    m = seed_model
    assert m.state_network.n_params == 434  # the MathWorks example's summary(nss.StateNetwork)
    assert m.output_network.n_params == 17  # the output network sees x only (no feedthrough)
    assert m.n_params == 451
    assert (m.nx, m.nu, m.ny, m.Ts) == (14, 1, 15, 0.01)
    np.testing.assert_array_equal(m.parameters()["output_W0"], np.ones((1, 14)))  # "ones"
    np.testing.assert_array_equal(m.parameters()["state_b0"], np.zeros(14))
    text = str(m)
    assert "Discrete-time Neural State-Space Model with 15 outputs, 14 states, and 1 inputs" in text
    assert "x(t+1) = x(t) + f(x(t),u(t))" in text and "Not estimated" in text


def test_discrete_simulation_matches_numpy(seed_model):
    rng = np.random.default_rng(1)
    us = rng.normal(size=(40, 1))
    x0 = rng.normal(size=14)
    out, (xs,) = seed_model.simulate(us, x0, return_states=True)
    ref_x, ref_y = _np_seed(seed_model, x0, us)
    np.testing.assert_allclose(xs, ref_x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.y, ref_y, rtol=1e-12, atol=1e-12)
    assert out.output_names == seed_model.output_names and out.Ts == 0.01


def test_non_residual_form():
    m = nlid.NeuralStateSpace(2, 1, 2, 0.5, state_network=nlid.MLP([3], "tanh"), key=0,
                              residual=False)
    p = m.parameters()
    x, u = np.array([0.2, -0.1]), np.array([0.7])
    ref = p["state_W1"] @ np.tanh(p["state_W0"] @ np.r_[x, u]) + p["state_b1"]
    np.testing.assert_allclose(m.transition()(x, u), ref, rtol=1e-13)
    assert "x(t+1) = f(x(t),u(t))" in str(m)


@pytest.fixture(scope="module")
def linear_ct():
    """A linear network (W1 W0 [x; u] with W0 = [[A B]; 0], W1 = [I 0]): dx/dt = A x + B u."""
    m = nlid.NeuralStateSpace(2, 1, 2, 0.0, state_network=nlid.MLP([4], "linear"), key=3,
                              steps_per_sample=None, rtol=1e-11, atol=1e-13)
    A = np.array([[-1.0, 0.5], [-0.3, -2.0]])
    B = np.array([[0.2], [1.0]])
    W0 = np.zeros((4, 3))
    W0[:2] = np.c_[A, B]
    W1 = np.zeros((2, 4))
    W1[:, :2] = np.eye(2)
    net = eqx.tree_at(lambda n: n.weights, m.state_network, (jnp.asarray(W0), jnp.asarray(W1)))
    return m.with_core(eqx.tree_at(lambda c: c.state_net, m.core, net)), A, B


def test_continuous_zoh_matches_matrix_exponential(linear_ct):
    m, A, B = linear_ct
    T = 0.1
    us = np.sin(np.arange(30) * 0.7)[:, None]
    x0 = np.array([1.0, -0.5])
    _, (xs,) = m.simulate(us, x0, return_states=True, Ts=T)
    E = expm(np.block([[A, B], [np.zeros((1, 3))]]) * T)
    Ad, Bd = E[:2, :2], E[:2, 2:]
    x, ref = x0, []
    for u in us:
        ref.append(x)
        x = Ad @ x + Bd @ u
    np.testing.assert_allclose(xs, np.array(ref), atol=1e-9)
    # Fixed steps of Tsit5: close to the exact solution, and f of state_space() is one step.
    fixed = nlid.NeuralStateSpace(2, 1, 2, 0.0, state_network=m.state_network, key=0,
                                  steps_per_sample=4)
    _, (xf,) = fixed.simulate(us, x0, return_states=True, Ts=T)
    np.testing.assert_allclose(xf, np.array(ref), atol=1e-7)
    ss = fixed.state_space(Q=1e-4 * np.eye(2), R=np.eye(2), Ts=T)
    np.testing.assert_allclose(ss.f(xf[3], us[3]), xf[4], atol=1e-13)
    assert ss.Ts == T


def test_continuous_foh_matches_matrix_exponential(linear_ct):
    m, A, B = linear_ct
    foh = nlid.NeuralStateSpace(2, 1, 2, 0.0, state_network=m.state_network, key=0,
                                input_intersample="foh", steps_per_sample=None, rtol=1e-11,
                                atol=1e-13)
    T = 0.2
    us = np.cos(np.arange(25) * 0.9)[:, None]
    x0 = np.array([0.3, 0.4])
    d = nlid.IOData(np.zeros((25, 2)), us, T)
    _, (xs,) = foh.simulate(d, x0, return_states=True)
    # Ramp input u(t) = u_k + t/T (u_{k+1} - u_k): augmented state [x; u; du/dt].
    Z = np.zeros
    M = np.block([[A, B, Z((2, 1))], [Z((1, 3)), np.ones((1, 1))], [Z((1, 4))]])
    E = expm(M * T)
    x, ref = x0, []
    for k in range(25):
        ref.append(x)
        un = us[min(k + 1, 24)]  # input held after the last sample
        x = (E @ np.r_[x, us[k], (un - us[k]) / T])[:2]
    np.testing.assert_allclose(xs, np.array(ref), atol=1e-9)


@pytest.mark.slow
def test_initial_states_and_multi_experiment(seed_model):
    rng = np.random.default_rng(2)
    ys = [rng.normal(size=(12, 15)), rng.normal(size=(9, 15))]
    us = [rng.normal(size=(12, 1)), rng.normal(size=(9, 1))]
    d = nlid.IOData(ys, us, 0.01, output_names=seed_model.output_names)
    out, xs = seed_model.simulate(d, return_states=True)  # default: measured first states
    assert isinstance(xs, list) and len(xs) == 2
    for xe, ye in zip(xs, ys, strict=True):
        np.testing.assert_array_equal(xe[0], ye[0, :14])
    _, xz = seed_model.simulate(d, "zero", return_states=True)
    np.testing.assert_array_equal(xz[1][0], np.zeros(14))
    x0s = [np.full(14, 0.1), np.full(14, -0.2)]
    _, xl = seed_model.simulate(d, x0s, return_states=True)
    np.testing.assert_array_equal(xl[1][0], x0s[1])
    pred = seed_model.predict(d, horizon=10)  # output-error model: prediction = simulation
    np.testing.assert_array_equal(pred.ys[0], out.ys[0])
    # Data without the model's outputs: zero initial state
    d2 = nlid.IOData(np.zeros((12, 1)), us[0], 0.01)
    _, (x2,) = seed_model.simulate(d2, return_states=True)
    np.testing.assert_array_equal(x2[0], np.zeros(14))
    with pytest.raises(ValueError, match="measured"):
        seed_model.simulate(d2, "measured")
    with pytest.raises(ValueError, match=r"shape \(14,\)"):
        seed_model.simulate(us[0], np.zeros(3))
    with pytest.raises(ValueError, match="one state per experiment"):
        seed_model.simulate(d, [np.zeros(14)] * 3)
    with pytest.raises(ValueError, match="'x0'"):
        seed_model.simulate(d, "guess")
    # "estimate": per experiment, the state that fits best, never worse than the measured one
    est_out = seed_model.simulate(d, "estimate")
    for y, a, b in zip(d.ys, est_out.ys, out.ys, strict=True):
        assert np.sum((y - a) ** 2) <= np.sum((y - b) ** 2) + 1e-9


def test_process_noise_and_state_space(seed_model):
    rng = np.random.default_rng(3)
    ys, us = rng.normal(size=(50, 15)), rng.normal(size=(50, 1))
    d = nlid.IOData(ys, us, 0.01, output_names=seed_model.output_names)
    Q = seed_model.process_noise_covariance(d)
    ref_x, _ = _np_seed(seed_model, ys[0, :14], us)
    np.testing.assert_allclose(Q, np.cov(ref_x - ys[:, :14], rowvar=False), rtol=1e-10)
    ss = seed_model.state_space(data=d)
    np.testing.assert_allclose(ss.Q, Q)
    np.testing.assert_allclose(ss.R, seed_model.noise_variance)
    assert (ss.nx, ss.ny, ss.nu, ss.Ts) == (14, 15, 1, 0.01)
    x, u = ys[4, :14], us[4]
    np.testing.assert_allclose(ss.f(x, u), _np_seed(seed_model, x, [u, u])[0][1], rtol=1e-12)
    np.testing.assert_allclose(ss.h(x, u), _np_seed(seed_model, x, [u])[1][0], rtol=1e-12)
    with pytest.raises(ValueError, match="'Q' is needed"):
        seed_model.state_space()
    with pytest.raises(ValueError, match="not both"):
        seed_model.state_space(Q=np.eye(14), data=d)
    ss2 = seed_model.state_space(Q=np.eye(14), R=2 * np.eye(15), x0=np.ones(14))
    np.testing.assert_array_equal(ss2.x0, np.ones(14))
    with pytest.raises(ValueError, match="Ts"):
        seed_model.state_space(Q=np.eye(14), Ts=0.02)


def test_continuous_needs_sample_time():
    m = nlid.NeuralStateSpace(2, 1, 3, 0.0, state_network=nlid.MLP([3]),
                              output_network=nlid.MLP([2]), key=0)
    assert m.continuous and "Continuous-time" in str(m) and "dx/dt" in str(m)
    with pytest.raises(ValueError, match="Ts="):
        m.simulate(np.zeros((5, 1)))
    with pytest.raises(ValueError, match="Ts="):
        m.state_space(Q=np.eye(2), R=np.eye(3))


def test_bad_construction():
    with pytest.raises(ValueError, match="'ny' must be >= nx"):
        nlid.NeuralStateSpace(3, 1, 2, 1.0, key=0)
    built = nlid.MLP([4]).build(5, 3, key=0)
    with pytest.raises(ValueError, match=r"'state_network' has 5 input\(s\).*needs 4 inputs"):
        nlid.NeuralStateSpace(3, 1, 3, 1.0, state_network=built, key=0)
    out_built = nlid.MLP([2]).build(4, 1, key=0)
    with pytest.raises(ValueError, match="'output_network' has 4 input"):
        nlid.NeuralStateSpace(3, 1, 4, 1.0, state_network=nlid.MLP([2]),
                              output_network=out_built, key=0)
    with pytest.raises(ValueError, match="no extra output"):
        nlid.NeuralStateSpace(3, 1, 3, 1.0, state_network=nlid.MLP([2]),
                              output_network=nlid.MLP([2]), key=0)
    with pytest.raises(TypeError, match="'state_network'"):
        nlid.NeuralStateSpace(3, 1, 3, 1.0, state_network=[4], key=0)
    with pytest.raises(ValueError, match="'Ts'"):
        nlid.NeuralStateSpace(3, 1, 3, -1.0, key=0)
    with pytest.raises(TypeError, match="'nx'"):
        nlid.NeuralStateSpace(2.5, 1, 3, 1.0, key=0)
    with pytest.raises(ValueError, match="'input_intersample'"):
        nlid.NeuralStateSpace(2, 1, 2, 0.0, key=0, input_intersample="spline")
    with pytest.raises(ValueError, match="'ode_solver'"):
        nlid.NeuralStateSpace(2, 1, 2, 0.0, key=0, ode_solver="rk45")
    with pytest.raises(ValueError, match="euler"):
        nlid.NeuralStateSpace(2, 1, 2, 0.0, key=0, ode_solver="euler", steps_per_sample=None)
    with pytest.raises(TypeError, match="'key'"):
        nlid.NeuralStateSpace(2, 1, 2, 1.0, key=None)
    # A built network of the right size is used as given (same weights).
    ok = nlid.NeuralStateSpace(3, 1, 3, 1.0, state_network=nlid.MLP([4]).build(4, 3, key=7),
                               key=0)
    np.testing.assert_array_equal(ok.parameters()["state_W0"],
                                  nlid.MLP([4]).build(4, 3, key=7).weights[0])


@functools.lru_cache(maxsize=2)
def _filter_case(Ts):
    m = nlid.NeuralStateSpace(2, 1, 3, Ts, state_network=nlid.MLP([4], "tanh"),
                              output_network=nlid.MLP([2], "tanh"), key=2, steps_per_sample=1,
                              state_init="random")
    rng = np.random.default_rng(4)
    u = rng.uniform(-1, 1, size=(40, 1))
    x0 = np.array([0.3, -0.2])
    sim = m.simulate(u, x0, Ts=0.1)
    return m, nlid.IOData(sim.y, u, 0.1), x0


@pytest.mark.parametrize("case", [
    "discrete-ekf", pytest.param("discrete-ukf", marks=pytest.mark.slow),
    pytest.param("continuous-ekf", marks=pytest.mark.slow),
    pytest.param("discrete-pf", marks=pytest.mark.slow),
])
def test_state_space_drives_the_estimators(case):
    """EKF, UKF and PF from state_space(): on noise-free data of the model itself with a tiny Q,
    the 1- to 5-step-ahead predictions reproduce the simulation (for continuous time the EKF's
    forward-mode Jacobian goes through the diffrax step)."""
    time_kind, kind = case.split("-")
    Ts = 0.0 if time_kind == "continuous" else 0.1
    m, d, x0 = _filter_case(Ts)
    ss = m.state_space(Q=1e-10 * np.eye(2), R=1e-4 * np.eye(3), Ts=0.1 if Ts == 0 else None,
                       x0=x0)
    opts = {"n_particles": 200, "key": 0} if kind == "pf" else {}
    filt = nlid.estimator(ss, kind, P0=1e-10 * np.eye(2), **opts)
    res = nlid.run_filter(filt, d, correct_every=5)
    assert np.all(res.fit_percent > 99.0), (kind, res.fit_percent)
