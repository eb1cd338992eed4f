"""nlid.nlgreyest: closed-form references, recovery, bounds, fixed flags, regularisation."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import nlid


def static_gain(t, x, u, p, args):
    """Discrete time, no dynamics: y = θ u (linear in θ, so every answer has a closed form)."""
    return x, p["theta"] * u[0] + 0.0 * x[0]


@pytest.fixture(scope="module")
def gain_data():
    rng = np.random.default_rng(3)
    u = rng.normal(size=200)
    y = 1.7 * u + 0.2 * rng.normal(size=200)
    return nlid.IOData(y, u, Ts=1.0), u, y


def gain_model(theta0=0.5, **kw):
    return nlid.GreyBox(static_gain, 1, 1, 1, [nlid.Parameter("theta", theta0, **kw)], Ts=1.0)


def test_least_squares_and_covariance_closed_form(gain_data):
    d, u, y = gain_data
    m = nlid.nlgreyest(d, gain_model(), progress=False)
    th = u @ y / (u @ u)
    assert abs(float(m.parameter("theta").value) - th) < 1e-8
    e = y - th * u
    lam = e @ e / (len(y) - 1)  # EᵀE/(N − d)
    np.testing.assert_allclose(m.noise_variance, [[lam]], rtol=1e-6)
    np.testing.assert_allclose(m.report.parameter_covariance, [[lam / (u @ u)]], rtol=1e-6)
    np.testing.assert_allclose(m.report.parameter_std["theta"], np.sqrt(lam / (u @ u)),
                               rtol=1e-6)
    assert m.report.method == "NLGREYEST" and m.report.focus == "simulation"
    assert m.report.parameter_names == ["theta"]
    assert "Fit to estimation data" in str(m)


def huge_gain(t, x, u, p, args):
    """y = 1e200 θ u: finite sensitivities whose squares overflow."""
    return x, 1e200 * p["theta"] * u[0] + 0.0 * x[0]


def test_covariance_is_unknown_where_the_sensitivities_overflow(gain_data):
    """Sensitivities whose products overflow (a search that ended in a stiff or diverging
    region) give a NaN covariance and a word in the report, not a linear-algebra error from
    the pseudo-inverse."""
    d, u, y = gain_data
    noise = nlid.IOData(y - 1.7 * u, u, Ts=1.0)  # the measurement noise alone: θ = 0 fits it
    model = nlid.GreyBox(huge_gain, 1, 1, 1, [nlid.Parameter("theta", 0.0)], Ts=1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        m = nlid.nlgreyest(noise, model, max_iter=0, progress=False)
    assert np.all(np.isnan(m.report.parameter_covariance))
    assert np.isnan(m.report.parameter_std["theta"])
    assert "covariance is not available" in m.report.termination


@pytest.mark.parametrize("nominal", [pytest.param("zero", marks=pytest.mark.slow), "model"])
def test_regularization_closed_form(gain_data, nominal):
    # Σ(y − θu)² + λ(θ − θ*)²  ⇒  θ̂ = (Σuy + λθ*) / (Σu² + λ)   (the toolbox's regularised
    # criterion, prior θ ~ N(θ*, σ²/λ))
    d, u, y = gain_data
    lam, th0 = 50.0, 0.5
    m = nlid.nlgreyest(d, gain_model(th0), regularization=(lam, nominal), progress=False,
                       ftol=1e-12, xtol=1e-12)
    star = 0.0 if nominal == "zero" else th0
    ref = (u @ y + lam * star) / (u @ u + lam)
    assert abs(float(m.parameter("theta").value) - ref) < 1e-8
    m2 = nlid.nlgreyest(d, gain_model(th0), regularization=(lam, nominal, [2.0]),
                        progress=False, ftol=1e-12, xtol=1e-12)
    ref2 = (u @ y + 2 * lam * star) / (u @ u + 2 * lam)
    assert abs(float(m2.parameter("theta").value) - ref2) < 1e-8


def test_bounds_and_fixed_flags(gain_data):
    d, u, y = gain_data
    m = nlid.nlgreyest(d, gain_model(0.5, maximum=1.2), progress=False)
    assert float(m.parameter("theta").value) == 1.2  # the optimum 1.7 lies outside
    with pytest.raises(ValueError, match="no free parameters"):
        nlid.nlgreyest(d, gain_model(0.5, fixed=True), progress=False)
    for search in ("gn", "trf"):
        m = nlid.nlgreyest(d, gain_model(0.5, maximum=1.2), search=search, progress=False)
        assert abs(float(m.parameter("theta").value) - 1.2) < 1e-6  # trf: interior point


def pendulum(t, x, u, p, args):
    return jnp.stack([x[1], -p["w2"] * jnp.sin(x[0]) - p["c"] * x[1] + p["b"] * u[0]]), x[0]


def pendulum_model(w2=4.0, c=0.3, b=1.0, x0=None, fixed_c=False):
    params = [nlid.Parameter("w2", w2, minimum=0.0), nlid.Parameter("c", c, fixed=fixed_c),
              nlid.Parameter("b", b)]
    # Fixed-step RK4 keeps compilation short; the adaptive solvers are covered elsewhere.
    return nlid.GreyBox(pendulum, 2, 1, 1, params, initial_states=x0, solver="rk4", substeps=2)


@pytest.fixture(scope="module")
def pendulum_data():
    rng = np.random.default_rng(5)
    records = []
    truth = pendulum_model(x0=[nlid.Parameter("x1", [0.4, -0.2]),
                               nlid.Parameter("x2", [0.0, 0.5])])
    for _ in range(2):
        u = np.repeat(rng.normal(size=15), 10)[:, None] * 2.0
        records.append(nlid.IOData(np.zeros(150), u, Ts=0.05))
    d = nlid.merge(*records)
    return truth.simulate(d)  # noise-free outputs of both experiments


def test_recovers_parameters_and_initial_states_multi_experiment(pendulum_data):
    d = pendulum_data
    start = pendulum_model(w2=3.0, c=0.5, b=0.8,
                           x0=[nlid.Parameter("x1", [0.0, 0.0]), nlid.Parameter("x2", 0.0)])
    m = nlid.nlgreyest(d, start, initial_states="estimate", progress=False, max_iter=40)
    vals = m.parameter_values
    np.testing.assert_allclose([vals["w2"], vals["c"], vals["b"]], [4.0, 0.3, 1.0], rtol=1e-5)
    x0 = m.initial_state_values(2)
    np.testing.assert_allclose(x0, [[0.4, 0.0], [-0.2, 0.5]], atol=1e-5)
    assert m.report.fit_percent[0] > 99.99
    assert len(m.report.parameter_names) == 3 + 4
    # Fixed c stays where it is; the rest compensates (fit drops) and x0 flags are honoured.
    m2 = nlid.nlgreyest(d, pendulum_model(w2=3.0, c=0.5, fixed_c=True,
                                                   x0=np.array([[0.4, -0.2], [0.0, 0.5]])),
                        progress=False)
    assert float(m2.parameter("c").value) == 0.5
    np.testing.assert_allclose(m2.initial_state_values(2), [[0.4, 0.0], [-0.2, 0.5]])
    assert np.isnan(m2.report.parameter_std["c"])


@pytest.mark.slow
def test_initial_model_failure_is_reported_with_time():
    def blowup(t, x, u, p, args):
        return p["k"] * x**2 + u, x

    m = nlid.GreyBox(blowup, 1, 1, 1, [nlid.Parameter("k", 1.0)], initial_states=[1.0],
                     max_steps=200)
    d = nlid.IOData(np.zeros(30), np.zeros(30), Ts=0.1)
    with pytest.raises(nlid.SimulationError, match=r"initial model.*t = 0\.9 s"):
        nlid.nlgreyest(d, m, progress=False)


def test_bad_arguments(gain_data):
    d, _, _ = gain_data
    with pytest.raises(ValueError, match="search"):
        nlid.nlgreyest(d, gain_model(), search="newton")
    with pytest.raises(ValueError, match="nominal"):
        nlid.nlgreyest(d, gain_model(), regularization=(0.1, "prior"))
    with pytest.raises(ValueError, match="lambda"):
        nlid.nlgreyest(d, gain_model(), regularization=(-1.0, "zero"))
    with pytest.raises(ValueError, match="initial_states"):
        nlid.nlgreyest(d, gain_model(), initial_states="guess")
    with pytest.raises(TypeError, match="GreyBox"):
        nlid.nlgreyest(d, object())
    with pytest.raises(ValueError, match="output"):
        nlid.nlgreyest(nlid.IOData(np.zeros((5, 2)), np.zeros(5), Ts=1.0), gain_model())


@pytest.mark.slow
def test_cascaded_tanks_benchmark(shared_data):
    # Power-law-discharge grey box on the real benchmark, four data-derived starts chosen by
    # the training cost (benchmarks/cascaded_tanks_greybox.py; about 45 s).
    from nlid.models._cascaded_tanks import STARTS, estimate_cascaded_tanks

    train, test = nlid.datasets.cascaded_tanks(shared_data / "cascaded_tanks")
    m, table = estimate_cascaded_tanks(train, max_iter=150)
    assert len(table) == len(STARTS) and sum(r["selected"] for r in table) == 1
    best = min(table, key=lambda r: r["cost"])
    assert best["selected"] and np.isclose(best["cost"], m.report.mse)
    ytr = m.simulate(train).y[:, 0]
    assert np.sqrt(np.mean((train.y[50:, 0] - ytr[50:]) ** 2)) < 0.18  # measured 0.167 V
    yt = m.simulate(test, x0=m.initial_state_values(1)[0]).y[:, 0]
    rmse = np.sqrt(np.mean((test.y[50:, 0] - yt[50:]) ** 2))
    assert rmse < 0.25  # measured 0.229 V (linear state space 0.588 V, best published 0.191 V)


def slow_first_order(t, x, u, p, args):
    """dx/dt = −a x + b u, y = x: slow enough that a wrong initial state shows for seconds."""
    return -p["a"] * x + p["b"] * u, x


def test_predictor_on_another_record_does_not_depend_on_the_estimation_record():
    # Record A starts at x = 2, record B at x = −3. The predictor's initial state estimated on A
    # must not be carried over to B: predicting B estimates B's own (the defect: B was predicted
    # from A's state, which a weak gain K forgets only slowly).
    rng = np.random.default_rng(5)
    true = nlid.GreyBox(slow_first_order, 1, 1, 1,
                        [nlid.Parameter("a", 0.4), nlid.Parameter("b", 1.0)])
    u = rng.normal(size=(2, 120, 1))
    A = nlid.IOData(true.simulate(u[0], Ts=0.1, x0=[2.0]).y, u[0], Ts=0.1)
    B = nlid.IOData(true.simulate(u[1], Ts=0.1, x0=[-3.0]).y, u[1], Ts=0.1)
    start = nlid.GreyBox(slow_first_order, 1, 1, 1,
                         [nlid.Parameter("a", 0.3), nlid.Parameter("b", 0.8)],
                         [nlid.Parameter("x", 0.0)], solver="rk4", substeps=4)
    pm = nlid.nlgreyest(A, nlid.predictor_form(start, K=[0.3], fixed=True), progress=False)
    assert abs(float(pm.initial_state_values(1)[0, 0]) - 2.0) < 1e-3
    # On A itself: the estimated state (the predictions the report scored).
    np.testing.assert_allclose(nlid.fit_percent(A.y, pm.predict(A, 1).y), pm.report.fit_percent,
                               atol=1e-9)
    # On B: the same predictions whatever state A left in the model, equal to those from B's
    # true initial state.
    other = pm.with_initial_states([nlid.Parameter("x", 10.0)])
    yb = pm.predict(B, 1).y
    np.testing.assert_allclose(other.predict(B, 1).y, yb, atol=1e-6)
    np.testing.assert_allclose(yb, pm.predict(B, 1, x0=[-3.0]).y, atol=1e-4)
    assert nlid.fit_percent(B.y, yb)[0] > 99.0
