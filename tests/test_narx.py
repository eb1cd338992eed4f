"""Nonlinear ARX estimation, prediction, simulation and state form."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlid
from nlid.narx._estimate import _residual_functions


def true_system(u, e):
    """y(t) = 0.5 y(t-1) − 0.2 y(t-2) + 0.8 u(t-1) + 0.3 u(t-1)² − 0.1 y(t-1)³ + e(t)."""
    y = np.zeros_like(u)
    for t in range(2, len(u)):
        y[t] = (0.5 * y[t - 1] - 0.2 * y[t - 2] + 0.8 * u[t - 1] + 0.3 * u[t - 1] ** 2
                - 0.1 * y[t - 1] ** 3 + e[t])
    return y


def make_data(n=600, noise=0.002, seed=0, name="est"):
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.5, 1.5, n)
    y = true_system(u, noise * rng.standard_normal(n))
    return nlid.IOData(y, u, 0.1, output_names="y", input_names="u", name=name)


def structure():
    return [nlid.LinearRegressor(["y", "u"], [1, 2]), nlid.PolynomialRegressor("u", [1], 2),
            nlid.PolynomialRegressor("y", [1], 3)]


@pytest.fixture(scope="module")
def est():
    return make_data()


@pytest.fixture(scope="module")
def val():
    return make_data(seed=1, noise=0.0, name="val")


@pytest.fixture(scope="module")
def wavelet_model(est):
    regs = [nlid.LinearRegressor(["y", "u"], [1, 2])]
    return nlid.nlarx(est, regs, nlid.WaveletNetwork(2), focus="prediction", search="lm",
                      max_iter=5, progress=False)


@pytest.mark.parametrize("focus", ["prediction", "simulation"])
def test_recovery_of_a_polynomial_narx_system(est, val, focus):
    m = nlid.nlarx(est, structure(), nlid.LinearFcn(), focus=focus, search="gna",
                   progress=False)
    sim = m.simulate(val)
    fit = nlid.fit_percent(val.y[2:], sim.y[2:])[0]
    assert fit > 99.0
    assert m.report.focus == focus and m.report.fit_percent[0] > 99.0
    # the innovations variance is the noise variance (0.002²)
    assert 0.5 * 0.002**2 < m.noise_variance[0, 0] < 2 * 0.002**2


@pytest.mark.parametrize("focus", ["prediction", "simulation"])
def test_recovery_with_wavelet_network(est, val, focus):
    m = nlid.nlarx(est, structure(), nlid.WaveletNetwork(2), focus=focus, search="lm",
                   max_iter=10, progress=False)
    assert nlid.fit_percent(val.y[2:], m.simulate(val).y[2:])[0] > 99.0
    assert m.n_params == 1 + 6 + 2 * (1 + 1 + 6)


def test_simulation_gradient_matches_finite_differences(wavelet_model, est):
    d = est[:120]
    resid, theta = _residual_functions(wavelet_model, d.ys, d.us, "simulation")
    r = jax.jit(resid)
    J = np.asarray(jax.jit(jax.jacfwd(resid))(theta))
    h = 1e-6
    for i in range(theta.size):
        fd = (np.asarray(r(theta.at[i].add(h))) - np.asarray(r(theta.at[i].add(-h)))) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, rtol=1e-5, atol=1e-7)
    # the gradient flows through the recursion: the last sample depends on the first parameters
    assert np.max(np.abs(J[-1])) > 0


def test_one_step_prediction_is_the_output_function_on_measured_regressors(wavelet_model, est):
    m = wavelet_model
    R = m.regressor_matrix(est)
    nz = m.normalization
    Rn = (R - nz["regressor_center"]) / nz["regressor_scale"]
    F = np.asarray(m.output_fcn.evaluate_batch(m.parameters[0], m.constants[0], jnp.asarray(Rn)))
    yhat = nz["output_center"][0] + nz["output_scale"][0] * F
    p = m.predict(est, horizon=1)
    np.testing.assert_allclose(p.y[2:, 0], yhat[2:], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(p.y[:2], est.y[:2])  # the past (x0="data") is returned as measured


def test_k_step_prediction_against_a_plain_loop(wavelet_model, est):
    m, d, k = wavelet_model, est[:80], 4
    g, theta = m._output_map()
    rs = m.regressor_set
    y, u = d.y, d.u
    p = m.predict(d, horizon=k).y
    for t in (2, 3, 5, 17, 60, 79):
        s = max(t - k + 1, 2)
        x = rs.state_from_past(y[:s], u[:s])  # measured data up to s-1
        for tt in range(s, t + 1):
            yh = np.asarray(g(theta, x, u[tt]))
            x = np.asarray(rs.shift(x, yh, u[tt]))
        np.testing.assert_allclose(p[t], yh, rtol=1e-10, atol=1e-12)
    # a horizon longer than the record is simulation
    np.testing.assert_allclose(m.predict(d, horizon=1000).y, m.simulate(d).y, rtol=1e-10)
    np.testing.assert_allclose(m.predict(d, horizon=np.inf).y, m.simulate(d).y)


def test_simulation_initial_conditions(wavelet_model, val):
    m = wavelet_model
    D = m.max_lag
    full = m.simulate(val)
    # past data as an IOData gives the same trajectory as x0="data"
    cont = m.simulate(val[D:], x0=val[:D])
    np.testing.assert_allclose(cont.y, full.y[D:], rtol=1e-10, atol=1e-12)
    # an explicit state vector (the state at the first sample)
    x = m.regressor_set.state_from_past(val.y[:D], val.u[:D])
    np.testing.assert_allclose(m.simulate(val[D:], x0=x).y, full.y[D:], rtol=1e-10)
    # zero initial state: every past sample is zero
    zero = m.simulate(val.u, x0="zero")
    np.testing.assert_allclose(m.simulate(val, x0="zero").y, zero.y)
    # estimated initial state: data simulated from a known state are reproduced
    x_true = np.array([0.4, -0.3, 0.9, 0.2])
    y_true = m.simulate(val.u[:150], x0=x_true).y
    d = nlid.IOData(y_true, val.u[:150], val.Ts, output_names="y", input_names="u")
    sim_est = m.simulate(d, x0="estimate")
    assert nlid.fit_percent(y_true, sim_est.y)[0] > 99.9
    # states: x(t+1)[0] is the output at t
    out, states = m.simulate(val, return_states=True)
    X = states[0]
    assert X.shape == (val.N, m.nx)
    np.testing.assert_allclose(X[D + 1:, 0], out.y[D:-1, 0])
    assert np.isnan(X[0]).all()  # refers to samples before the data


def test_state_space_form_reproduces_simulation_and_noise(wavelet_model, val):
    m = wavelet_model
    ss = m.state_space()
    assert isinstance(ss, nlid.StateSpaceForm) and ss.nx == m.nx == 4
    lam = m.noise_variance[0, 0]
    K = np.zeros((4, 1))
    K[0] = 1.0
    np.testing.assert_allclose(ss.Q, K @ K.T * lam)
    np.testing.assert_allclose(ss.S, K * lam)
    np.testing.assert_allclose(ss.R, [[lam]])
    D = m.max_lag
    x = m.regressor_set.state_from_past(val.y[:D], val.u[:D])
    sim = m.simulate(val).y
    f, h = jax.jit(ss.f), jax.jit(ss.h)
    for t in range(D, D + 30):
        u = val.u[t]
        np.testing.assert_allclose(np.asarray(h(x, u)), sim[t], rtol=1e-10)
        x = np.asarray(f(x, u))


@pytest.mark.slow
def test_multi_experiment_estimation(est):
    d = nlid.merge(est[:300], make_data(n=250, seed=5))
    m = nlid.nlarx(d, structure(), nlid.LinearFcn(), focus="simulation", search="lm",
                   progress=False)
    assert m.report.fit_per_experiment.shape == (2, 1)
    resid, theta = _residual_functions(m, d.ys, d.us, "simulation")
    assert np.asarray(resid(theta)).shape == (298 + 248,)
    out = m.simulate(d)
    assert out.n_experiments == 2
    assert np.all(nlid.compare(d, m).fits["model1"] > 99.0)


def test_report_and_display(wavelet_model):
    m = wavelet_model
    rep = m.report
    assert rep.method == "NLARX" and rep.search == "lm" and rep.focus == "prediction"
    assert rep.n_params == m.n_params and rep.iterations >= 1 and rep.elapsed_s > 0
    assert np.isfinite(rep.mse) and np.isfinite(rep.fpe)
    text = str(m)
    assert "Nonlinear ARX model with 1 output and 1 input" in text
    assert "Output function: Wavelet network with 2 units" in text
    assert "Fit to estimation data:" in text and "(prediction focus)" in text


def test_compare_with_prediction_horizon_and_plot(wavelet_model, val):
    import matplotlib.pyplot as plt

    res = nlid.compare(val, wavelet_model, horizon=5, names=["narx"])
    np.testing.assert_allclose(res.fits["narx"][0],
                               nlid.fit_percent(val.y, wavelet_model.predict(val, 5).y))
    fig = res.plot()
    assert "narx" in fig.axes[0].get_legend().get_texts()[1].get_text()
    plt.close(fig)


@pytest.mark.slow
def test_other_output_functions_and_custom_regressor(est, val):
    regs = [nlid.LinearRegressor(["y", "u"], [1, 2]),
            nlid.CustomRegressor(["y"], [1], lambda y: y**3, name="cube")]
    for fcn in (nlid.SigmoidNetwork(2), nlid.MLP([3], activation="tanh")):
        m = nlid.nlarx(est[:300], regs, fcn, focus="prediction", search="lm", max_iter=5,
                       progress=False)
        assert nlid.fit_percent(val.y[2:], m.simulate(val).y[2:])[0] > 90.0
    assert "cube(y(t-1))" in m.regressor_names


def test_regularization_shrinks_parameters(est):
    kw = dict(focus="prediction", search="lm", max_iter=5, progress=False)
    regs = [nlid.LinearRegressor(["y", "u"], [1, 2])]
    free = nlid.nlarx(est[:300], regs, nlid.SigmoidNetwork(2), **kw)
    reg = nlid.nlarx(est[:300], regs, nlid.SigmoidNetwork(2), regularization=(1.0, "zero"), **kw)
    assert np.linalg.norm(reg.get_theta()) < np.linalg.norm(free.get_theta())
    with pytest.raises(ValueError, match="nominal must be 'zero' or 'model'"):
        nlid.nlarx(est[:300], regs, nlid.SigmoidNetwork(2), regularization=(1.0, "mean"), **kw)


def test_refinement_from_an_existing_model(wavelet_model, est):
    m2 = nlid.nlarx(est, wavelet_model, focus="simulation", search="lm", max_iter=2,
                    progress=False)
    assert m2.report.focus == "simulation"
    assert wavelet_model.report.focus == "prediction"  # the original is untouched


@pytest.mark.slow
def test_robot_arm_structure_fast(robot_arm_small):
    """The example's structure on the embedded robot data (few iterations; the full run is in
    benchmarks/narx_robot_arm.py)."""
    e, v = robot_arm_small
    names = ["Angular Velocity", "Torque"]
    L = nlid.LinearRegressor(names, range(1, 8, 2))
    P = nlid.PolynomialRegressor(names, range(1, 8, 2), order=3)
    m = nlid.nlarx(e, [L, P], nlid.WaveletNetwork(3), focus="simulation", search="gna",
                   max_iter=2, progress=False)
    assert m.nx == 14 and len(m.regressor_names) == 16
    assert "Angular Velocity(t-3)^3" in m.regressor_names
    assert m.report.fit_percent[0] > 70.0
    assert m.estimation_start in ("linear model (simulation focus)", "one-step least squares")
    fit10 = nlid.compare(v, m, horizon=10).fits["model1"][0, 0]
    assert fit10 > 60.0


@pytest.fixture(scope="module")
def robot_arm_small():
    e, v = nlid.datasets.robot_arm()
    e, v = e.resample(1, 10), v.resample(1, 10)
    return e, v[:600]


def test_bad_input(est):
    regs = structure()
    with pytest.raises(ValueError, match="'speed', which is not a channel"):
        nlid.nlarx(est, [nlid.LinearRegressor(["y", "speed"], 1)], nlid.LinearFcn(),
                   progress=False)
    with pytest.raises(ValueError, match="output 'y' needs lags >= 1"):
        nlid.nlarx(est, [nlid.LinearRegressor(["y", "u"], [[0, 1], [1]])], nlid.LinearFcn(),
                   progress=False)
    with pytest.raises(ValueError, match="the regressors need more than the largest lag"):
        nlid.nlarx(est[:5], [nlid.LinearRegressor(["y", "u"], 8)], nlid.LinearFcn(),
                   progress=False)
    with pytest.raises(ValueError, match="usable samples"):
        nlid.nlarx(est[:12], [nlid.LinearRegressor(["y", "u"], range(1, 9))], nlid.LinearFcn(),
                   progress=False)
    with pytest.raises(ValueError, match="'focus' must be 'prediction' or 'simulation'"):
        nlid.nlarx(est, regs, nlid.LinearFcn(), focus="sim", progress=False)
    with pytest.raises(ValueError, match="'search' must be one of"):
        nlid.nlarx(est, regs, nlid.LinearFcn(), search="bfgs", progress=False)
    with pytest.raises(TypeError, match="'data' must be IOData"):
        nlid.nlarx(est.y, regs, nlid.LinearFcn(), progress=False)
    m = nlid.nlarx(est, regs, nlid.LinearFcn(), progress=False)
    renamed = nlid.IOData(est.y, est.u, est.Ts, output_names="speed", input_names="u")
    for call in (lambda: m.simulate(renamed), lambda: m.predict(renamed, 5),
                 lambda: m.regressor_matrix(renamed)):
        with pytest.raises(ValueError, match="output names"):
            call()
    other_ts = nlid.IOData(est.y, est.u, 1.0, output_names="y", input_names="u")
    with pytest.raises(ValueError, match="Ts"):
        m.simulate(other_ts)
    with pytest.raises(ValueError, match="'horizon' must be a positive integer"):
        m.predict(est, horizon=0)
    with pytest.raises(ValueError, match="'x0' must be a state vector"):
        m.simulate(est, x0=np.zeros(3))
    with pytest.raises(ValueError, match="needs measured outputs"):
        m.simulate(est.u, x0="estimate")
    with pytest.raises(ValueError, match="'x0' must be None, 'zero', 'data', 'estimate'"):
        m.simulate(est, x0="past")
    unfitted = nlid.NonlinearARX(regs, nlid.LinearFcn(), output_names="y", input_names="u")
    with pytest.raises(ValueError, match="no parameters yet"):
        unfitted.simulate(est)


def test_ekf_on_the_state_form_reproduces_the_one_step_predictor(wavelet_model, val):
    """Correcting at every sample with the cross-covariance S = KΛ, the EKF's prediction
    h(x(k|k-1), u(k)) is the model's one-step prediction."""
    m = wavelet_model
    D = m.max_lag
    x0 = m.regressor_set.state_from_past(val.y[:D], val.u[:D])
    filt = nlid.estimator(m.state_space(), "ekf", x0=x0, P0=1e-9 * np.eye(m.nx))
    res = nlid.run_filter(filt, val[D:300], correct_every=1)
    one_step = m.predict(val[:300], horizon=1).y[D:]
    np.testing.assert_allclose(res.outputs, one_step, rtol=0, atol=1e-8)
    # the first state of x(t|t-1) is the measured y(t-1): the filter is the shift register
    np.testing.assert_allclose(res.predicted_states[1:, 0], val.y[D:300 - 1, 0], atol=1e-8)


@pytest.mark.slow
def test_linear_start_and_output_limits(est, val):
    regs = [nlid.LinearRegressor(["y", "u"], [1, 2])]
    kw = dict(focus="simulation", search="lm", max_iter=2, progress=False)
    m = nlid.nlarx(est[:150], regs, nlid.SigmoidNetwork(2), init="linear", **kw)
    assert m.estimation_start == "linear model (simulation focus)"
    # from_linear: zero output coefficients reproduce the linear model exactly
    lin = nlid.nlarx(est[:150], regs, nlid.LinearFcn(), progress=False)
    fcn = nlid.SigmoidNetwork(2)
    R = (lin.regressor_matrix(val) - lin.normalization["regressor_center"]) \
        / lin.normalization["regressor_scale"]
    p, c = fcn.initialize(R, R[:, 0], key=0)
    pl = fcn.from_linear(p, c, lin.parameters[0]["L"], lin.parameters[0]["d"])
    F_lin = lin.output_fcn.evaluate_batch(lin.parameters[0], lin.constants[0], jnp.asarray(R))
    F = fcn.evaluate_batch(pl, {**c, "r": lin.constants[0]["r"]}, jnp.asarray(R))
    np.testing.assert_allclose(np.asarray(F), np.asarray(F_lin), atol=1e-10)
    # output limits saturate the simulated output and are part of the state form
    lim = nlid.nlarx(est[:150], regs, nlid.SigmoidNetwork(2), output_limits=(-0.5, 0.5),
                     max_iter=1, progress=False)
    s = lim.simulate(val).y[2:]
    assert s.max() <= 0.5 and s.min() >= -0.5
    ss = lim.state_space()
    assert float(ss.h(np.full(lim.nx, 100.0), np.array([100.0]))[0]) <= 0.5
    with pytest.raises(ValueError, match="'output_limits' must satisfy lower < upper"):
        nlid.nlarx(est, regs, nlid.LinearFcn(), output_limits=(1.0, 0.0), progress=False)
    with pytest.raises(ValueError, match="'init' must be"):
        nlid.nlarx(est, regs, nlid.LinearFcn(), init="zero", progress=False)


@pytest.mark.slow
def test_two_outputs_and_time_series():
    rng = np.random.default_rng(0)
    N = 400
    u = rng.standard_normal(N)
    y = np.zeros((N, 2))
    for t in range(1, N):
        y[t, 0] = 0.5 * y[t - 1, 0] + 0.2 * y[t - 1, 1] + u[t - 1]
        y[t, 1] = -0.3 * y[t - 1, 0] + 0.4 * y[t - 1, 1] + 0.5 * u[t]
    y += 0.01 * rng.standard_normal((N, 2))
    d = nlid.IOData(y, u, 1.0, output_names=["a", "b"], input_names="u")
    m = nlid.nlarx(d, [nlid.LinearRegressor(["a", "b", "u"], [[1], [1], [0, 1]])],
                   nlid.LinearFcn(), progress=False)
    assert m.nx == 3 and m.state_names == ["a(t-1)", "b(t-1)", "u(t-1)"]
    assert np.all(nlid.compare(d, m, horizon=3).fits["model1"] > 97.0)
    ss = m.state_space()
    K = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(ss.S, K @ m.noise_variance)
    np.testing.assert_allclose(ss.Q, K @ m.noise_variance @ K.T)
    # a time series (no input)
    ts = nlid.IOData(y[:, 0], None, 1.0, output_names="a")
    m3 = nlid.nlarx(ts, [nlid.LinearRegressor("a", [1, 2])], nlid.LinearFcn(), progress=False)
    assert m3.nu == 0 and m3.state_space().nu == 0
    assert m3.predict(ts, 2).y.shape == (N, 1)
