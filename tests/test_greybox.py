"""nlid.GreyBox: simulation against closed forms, solvers, interpolants, errors, state space."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm

import nlid
from nlid.greybox._simulate import _OK

A_, B_ = 3.0, 2.0  # dx/dt = -a x + b u


def first_order(t, x, u, p, args):
    return -p["a"] * x + p["b"] * u, x


def make_first_order(**kw):
    return nlid.GreyBox(first_order, 1, 1, 1,
                        [nlid.Parameter("a", A_), nlid.Parameter("b", B_)], **kw)


def exact_first_order(u, Ts, x0=0.0, hold="zoh"):
    """Exact sampled response: ZOH via the usual discretisation, FOH via an augmented expm."""
    u = np.asarray(u).reshape(-1)
    if hold == "zoh":
        ad = np.exp(-A_ * Ts)
        bd = (1 - ad) * B_ / A_
        x, out = x0, []
        for uk in u:
            out.append(x)
            x = ad * x + bd * uk
        return np.array(out)
    # FOH: augmented state [x, u, du/dt] with du/dt constant over the interval.
    M = np.array([[-A_, B_, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    E = expm(M * Ts)
    x, out = x0, []
    un = np.append(u[1:], u[-1])
    for uk, uk1 in zip(u, un, strict=True):
        out.append(x)
        x = (E @ np.array([x, uk, (uk1 - uk) / Ts]))[0]
    return np.array(out)


@pytest.fixture(scope="module")
def steps():
    rng = np.random.default_rng(0)
    return np.repeat(rng.normal(size=20), 5)[:, None]  # 100 samples of a random staircase


@pytest.mark.parametrize(
    "solver, kw, tol",
    [("dopri5", dict(rtol=1e-9, atol=1e-12), 1e-8), ("tsit5", dict(rtol=1e-9, atol=1e-12), 1e-8),
     ("rk4", dict(substeps=10), 1e-7), ("euler", dict(substeps=2000), 2e-4)],
)
@pytest.mark.parametrize("hold", ["zoh", "foh"])
def test_linear_response_matches_closed_form(steps, solver, kw, tol, hold):
    m = make_first_order(solver=solver, input_hold=hold, **kw)
    d = nlid.IOData(np.zeros(len(steps)), steps, Ts=0.05, output_names="y1", input_names="u1")
    y = m.simulate(d).y[:, 0]
    np.testing.assert_allclose(y, exact_first_order(steps, 0.05, hold=hold), atol=tol, rtol=0)


def test_band_limited_hold_reproduces_a_smooth_input():
    # ẋ = −a x + b u with u(t) = sin(ωt) known between the samples: the exact response is
    # closed form. "bl" interpolates the samples like the continuous input (ω at 0.2 cycles per
    # sample, 0.4 of Nyquist), "zoh" and "foh" do not.
    a, b, Ts, w = 2.0, 3.0, 0.1, 2 * np.pi * 2.0
    t = np.arange(200) * Ts
    u = np.sin(w * t)
    # Particular solution plus the homogeneous part that makes x(0) = 0.
    A = b / (a**2 + w**2)
    x_exact = A * (a * np.sin(w * t) - w * np.cos(w * t)) + A * w * np.exp(-a * t)
    errs = {}
    for hold in ("zoh", "foh", "bl"):
        m = nlid.GreyBox(first_order, 1, 1, 1, [nlid.Parameter("a", a), nlid.Parameter("b", b)],
                         input_hold=hold, rtol=1e-10, atol=1e-12)
        y = m.simulate(nlid.IOData(np.zeros_like(u), u, Ts=Ts)).y[:, 0]
        # The edges are padded with the end values; their transient has decayed (e^-12) by 6 s.
        errs[hold] = np.max(np.abs(y - x_exact)[60:180])
    assert errs["bl"] < 5e-5 * np.max(np.abs(x_exact)), errs  # measured 1.0e-5
    assert errs["foh"] > 100 * errs["bl"] and errs["zoh"] > 100 * errs["bl"], errs


@pytest.mark.slow
def test_band_limited_hold_in_k_step_prediction():
    # With K = 0 the predictor form's k-step prediction is the simulation: the k-step runs must
    # see the same band-limited input windows as the simulation.
    rng = np.random.default_rng(3)
    u = np.convolve(rng.normal(size=140), np.ones(5) / 5, mode="same")
    d = nlid.IOData(np.zeros_like(u), u, Ts=0.1, output_names="y1", input_names="u1")
    m = nlid.predictor_form(make_first_order(input_hold="bl", rtol=1e-10, atol=1e-12), K=[0.0])
    np.testing.assert_allclose(m.predict(d, 5).y, m.simulate(d).y, rtol=0, atol=1e-10)


def test_default_tolerance_is_ode45_like(steps):
    m = make_first_order()
    assert m.solver == "dopri5" and m._core.rtol == 1e-3 and m._core.atol == 1e-6
    y = m.simulate(steps, Ts=0.05).y[:, 0]
    np.testing.assert_allclose(y, exact_first_order(steps, 0.05), atol=2e-3)


def test_euler_converges_first_order(steps):
    errs = []
    for n in (10, 20, 40):
        y = make_first_order(solver="euler", substeps=n).simulate(steps, Ts=0.05).y[:, 0]
        errs.append(np.max(np.abs(y - exact_first_order(steps, 0.05))))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 1.8) & (ratios < 2.2))


def test_discrete_time_model_and_initial_states():
    def fn(t, x, u, p, args):
        return jnp.stack([p["a"] * x[0] + u[0], x[0]]), x[1] + 0.5 * x[0]

    m = nlid.GreyBox(fn, 2, 1, 1, [nlid.Parameter("a", 0.5)], initial_states=[1.0, 2.0],
                     Ts=0.1)
    u = np.arange(5.0)[:, None]
    y = m.simulate(u).y[:, 0]
    x = np.array([1.0, 2.0])
    ref = []
    for uk in u[:, 0]:
        ref.append(x[1] + 0.5 * x[0])
        x = np.array([0.5 * x[0] + uk, x[0]])
    np.testing.assert_allclose(y, ref)
    d = nlid.IOData(np.zeros(5), u, Ts=0.2)
    with pytest.raises(ValueError, match="Ts"):
        m.simulate(d)


def test_multi_experiment_per_experiment_initial_states(steps):
    x0 = [nlid.Parameter("x1", [0.0, 1.5])]
    m = make_first_order(initial_states=x0)
    d = nlid.merge(*(nlid.IOData(np.zeros(len(steps)), steps, Ts=0.05) for _ in range(2)))
    out, xs = m.simulate(d, return_states=True)
    np.testing.assert_allclose(out.y[0][:, 0], exact_first_order(steps, 0.05, 0.0), atol=2e-3)
    np.testing.assert_allclose(out.y[1][:, 0], exact_first_order(steps, 0.05, 1.5), atol=2e-3)
    assert xs[1][0, 0] == 1.5
    with pytest.raises(ValueError, match="one per experiment"):
        m.simulate(steps, Ts=0.05)  # one experiment but two initial values
    np.testing.assert_allclose(m.simulate(steps, Ts=0.05, x0=[1.5]).y[:, 0],
                               exact_first_order(steps, 0.05, 1.5), atol=2e-3)


def test_interpolant_and_measured_output_argument():
    vals = np.array([0.0, 1.0, 4.0, 9.0])
    lin = nlid.Interpolant(vals, Ts=0.5, tstart=1.0)
    np.testing.assert_allclose([lin(1.0), lin(1.25), lin(2.5), lin(-3.0), lin(9.0)],
                               [0.0, 0.5, 9.0, 0.0, 9.0])
    prev = nlid.Interpolant(vals, Ts=0.5, tstart=1.0, method="previous")
    np.testing.assert_allclose([prev(1.49), prev(1.5), prev(2.4)], [0.0, 1.0, 4.0])
    with pytest.raises(ValueError, match="method"):
        nlid.Interpolant(vals, 0.5, method="cubic")

    # dx/dt = ym(t) with ym linear between samples: x is the trapezoidal integral of ym.
    def fn(t, x, u, p, args):
        return args["ym"](t) * p["c"], x

    m = nlid.GreyBox(fn, 1, 1, 1, [nlid.Parameter("c", 1.0)], solver="rk4", substeps=4,
                     args={"ym": nlid.MeasuredOutput()})
    y = np.sin(np.arange(50) * 0.3)
    d = nlid.IOData(y, np.zeros(50), Ts=0.1)
    out = m.simulate(d).y[:, 0]
    trap = np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * 0.1)])
    np.testing.assert_allclose(out, trap, atol=1e-12)
    with pytest.raises(ValueError, match="measured outputs"):
        m.simulate(np.zeros((50, 1)), Ts=0.1)


def test_jacobian_through_solver_matches_finite_differences():
    # A nonlinear pendulum-like model; derivatives of the whole trajectory w.r.t. parameters.
    def fn(t, x, u, p, args):
        return jnp.stack([x[1], -p["w2"] * jnp.sin(x[0]) - p["c"] * x[1] + u[0]]), x[0]

    m = nlid.GreyBox(fn, 2, 1, 1, [nlid.Parameter("w2", 4.0), nlid.Parameter("c", 0.3)],
                     initial_states=[0.3, 0.0])
    core = m._core
    u = jnp.asarray(np.sin(np.arange(200) * 0.07)[:, None])

    @jax.jit
    def traj(pvec):
        return core.simulate(pvec, jnp.array([0.3, 0.0]), u, None, None, 0.0, 0.05, False)[0][:, 0]

    p0 = jnp.array([4.0, 0.3])
    J = np.asarray(jax.jit(jax.jacfwd(traj))(p0))
    h = 1e-6
    Jfd = np.stack([(np.asarray(traj(p0.at[i].add(h))) - np.asarray(traj(p0.at[i].add(-h))))
                    / (2 * h) for i in range(2)], axis=1)
    # The adaptive solver's step sequence is piecewise constant in p: the derivative of the
    # computed trajectory equals the finite difference up to the FD error.
    np.testing.assert_allclose(J, Jfd, rtol=0, atol=1e-6 * np.max(np.abs(Jfd)))


def test_unknown_parameter_and_wrong_shapes_are_reported():
    def uses_missing(t, x, u, p, args):
        return -p["zeta"] * x, x

    with pytest.raises(ValueError, match="'zeta'.*does not define"):
        make_first_order().__class__(uses_missing, 1, 1, 1, [nlid.Parameter("a", 1.0)])

    def wrong_dx(t, x, u, p, args):
        return jnp.zeros(3), x

    with pytest.raises(ValueError, match=r"dx of shape \(1,\)"):
        nlid.GreyBox(wrong_dx, 1, 1, 1, [nlid.Parameter("a", 1.0)])

    def wrong_y(t, x, u, p, args):
        return -x, jnp.zeros(2)

    with pytest.raises(ValueError, match=r"y of shape \(1,\)"):
        nlid.GreyBox(wrong_y, 1, 1, 1, [nlid.Parameter("a", 1.0)])

    def not_a_pair(t, x, u, p, args):
        return -x

    with pytest.raises(ValueError, match="pair"):
        nlid.GreyBox(not_a_pair, 1, 1, 1, [])
    with pytest.raises(ValueError, match="solver"):
        make_first_order(solver="ode15s")
    with pytest.raises(ValueError, match="input_hold"):
        make_first_order(input_hold="cubic")
    with pytest.raises(ValueError, match="'initial_states'"):
        make_first_order(initial_states=[1.0, 2.0])


def test_solver_failures_are_reported_with_time():
    # dx/dt = x², x(0) = 1 blows up at t = 1: never a wrong result, an error with the time.
    def blowup(t, x, u, p, args):
        return p["k"] * x**2, x

    m = nlid.GreyBox(blowup, 1, 1, 1, [nlid.Parameter("k", 1.0)], initial_states=[1.0],
                     max_steps=200)
    with pytest.raises(nlid.SimulationError, match=r"between t = 0\.9 s and t = 1 s"):
        m.simulate(np.zeros((30, 1)), Ts=0.1)

    # A NaN produced by the model (sqrt of a negative state) is located as well.
    def nan_model(t, x, u, p, args):
        return -p["k"] * jnp.ones(1), jnp.sqrt(x)

    m = nlid.GreyBox(nan_model, 1, 1, 1, [nlid.Parameter("k", 1.0)], initial_states=[0.25],
                     solver="rk4")
    with pytest.raises(nlid.SimulationError, match="non-finite.*t = 0.2 s and t = 0.3 s"):
        m.simulate(np.zeros((10, 1)), Ts=0.1)
    # The failure codes stop at the first failing interval (the rest is skipped).
    core = m._core
    _, _, codes = core.simulate(jnp.array([1.0]), jnp.array([0.25]), jnp.zeros((10, 1)), None,
                                None, 0.0, 0.1, False)
    assert np.all(np.asarray(codes)[:3] == _OK) and np.all(np.asarray(codes)[3:] != _OK)


def test_state_space_transition_matches_simulation(steps):
    m = make_first_order(noise_variance=0.01)
    ss = m.state_space(Ts=0.05, Q=np.eye(1) * 1e-4)
    assert isinstance(ss, nlid.StateSpaceForm) and ss.Ts == 0.05
    ad = np.exp(-A_ * 0.05)
    x1 = float(ss.f(jnp.array([0.5]), jnp.array([1.0]))[0])
    assert abs(x1 - (ad * 0.5 + (1 - ad) * B_ / A_)) < 1e-4
    np.testing.assert_allclose(ss.R, [[0.01]])
    sse = m.state_space(Ts=0.05, Q=1e-4, method="euler", substeps=100)
    xe = float(sse.f(jnp.array([0.5]), jnp.array([1.0]))[0])
    xe_ref = 0.5
    for _ in range(100):
        xe_ref += 0.0005 * (-A_ * xe_ref + B_ * 1.0)
    assert abs(xe - xe_ref) < 1e-12
    # EKF-style Jacobian of f by forward mode through the solver.
    F = jax.jacfwd(lambda x: ss.f(x, jnp.array([1.0])))(jnp.array([0.5]))
    assert abs(float(F[0, 0]) - ad) < 1e-4
    with pytest.raises(ValueError, match="pass 'Q'"):
        m.state_space(Ts=0.05)
    with pytest.raises(ValueError, match="pass 'Ts'"):
        m.state_space(Q=1.0)
    with pytest.raises(ValueError, match="noise variance"):
        make_first_order().state_space(Ts=0.05, Q=1.0)


def test_first_order_hold_form_matches_closed_form_and_filters_as_simulation(steps):
    # A model that holds its input "foh" gets the delayed-state form by default:
    # z(k) = [x(k-1); u(k-1)], f(z, u) = [x(k); u], h(z, u) = x(k).
    m = make_first_order(input_hold="foh", solver="rk4", substeps=10, noise_variance=0.01)
    ss = m.state_space(Ts=0.05, Q=np.eye(1) * 1e-4, u0=[0.2])
    assert ss.nx == 2 and ss.state_names == ["x1", "u1 (previous sample)"]
    np.testing.assert_array_equal(ss.x0, [0.0, 0.2])  # the model's x0, then u0
    np.testing.assert_array_equal(ss.Q, [[1e-4, 0.0], [0.0, 0.0]])
    # closed form of dx/dt = -a x + b u(t), u ramping from u0 to u1 over T
    T, x0, u0, u1 = 0.05, 0.5, -1.0, 2.0
    E = np.exp(-A_ * T)
    exact = E * x0 + B_ * (u0 * (1 - E) / A_ + (u1 - u0) / T * (E - 1 + A_ * T) / A_ ** 2)
    z1 = np.asarray(ss.f(jnp.array([x0, u0]), jnp.array([u1])))
    np.testing.assert_allclose(z1, [exact, u1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(ss.h(jnp.array([x0, u0]), jnp.array([u1]))), [exact],
                               rtol=0, atol=1e-9)
    # A filter with (almost) no process noise predicts the exact foh response. Its x0 is the
    # state one sample before the record, the input then u0: here at rest, u0 = u(0).
    ext = np.concatenate([steps[:1], steps])
    y = exact_first_order(ext, T, hold="foh")[1:, None]
    d = nlid.IOData(y, steps, T)
    ssf = m.state_space(Ts=T, Q=np.eye(1) * 1e-14, u0=steps[0], P0=np.eye(1) * 1e-14)
    res = nlid.run_filter(nlid.estimator(ssf, "ekf"), d, correct_every=10)
    np.testing.assert_allclose(np.asarray(res.outputs)[:, 0], y[:, 0], rtol=0, atol=1e-6)
    zoh = exact_first_order(steps, T)  # the zero-order hold's response differs visibly
    assert np.max(np.abs(zoh - y[:, 0])) > 0.05
    # the fixed-step method's own substeps are used, also when the model's solver is that method
    coarse = m.state_space(Ts=T, Q=1e-4, method="rk4", substeps=1)
    fine = m.state_space(Ts=T, Q=1e-4, method="rk4", substeps=50)
    z = (jnp.array([x0, u0]), jnp.array([u1]))
    assert abs(float(fine.f(*z)[0]) - exact) < 1e-9 < abs(float(coarse.f(*z)[0]) - exact)
    # zero-order hold on request: the model's states, the input held
    assert m.state_space(Ts=T, Q=1e-4, input_hold="zoh").nx == 1
    with pytest.raises(ValueError, match="'input_hold' must be"):
        m.state_space(Ts=T, Q=1e-4, input_hold="cubic")
    with pytest.raises(ValueError, match="only used with input_hold='foh'"):
        m.state_space(Ts=T, Q=1e-4, input_hold="zoh", u0=[1.0])
    with pytest.raises(ValueError, match="'u0' must hold 1"):
        m.state_space(Ts=T, Q=1e-4, u0=[1.0, 2.0])
    with pytest.raises(ValueError, match="'x0' must have 1 .* or 2 entries"):
        m.state_space(Ts=T, Q=1e-4, x0=[1.0, 2.0, 3.0])
    # a zero-order-hold model keeps its own states
    assert make_first_order(noise_variance=0.01).state_space(Ts=T, Q=1e-4).nx == 1


def test_predictor_form_one_and_k_step():
    base = make_first_order(solver="rk4", substeps=5)
    pm = nlid.predictor_form(base, K=[2.0], measured_interpolation="previous")
    assert pm.is_predictor and pm.parameter("K").shape == (1,)
    assert pm.n_free == 3
    rng = np.random.default_rng(1)
    u = rng.normal(size=(60, 1))
    y = base.simulate(u, Ts=0.05).y + 0.3  # an offset the OE model cannot explain
    d = nlid.IOData(y, u, Ts=0.05)
    sim = pm.simulate(d).y
    np.testing.assert_allclose(sim, base.simulate(d).y)  # simulate ignores the correction
    np.testing.assert_allclose(pm.simulate(u, Ts=0.05).y, sim)  # and needs no outputs
    one = pm.predict(d, horizon=1).y
    assert np.mean((one - y) ** 2) < np.mean((sim - y) ** 2)
    # k-step: k open-loop intervals from the corrected state k samples earlier.
    _, xp = pm.predict(d, horizon=1, return_states=True)
    k = 3
    yk = pm.predict(d, horizon=k).y[:, 0]
    j = 20
    ref = base.simulate(u[j:j + k + 1], Ts=0.05, x0=xp[0][j]).y[k, 0]
    assert abs(yk[j + k] - ref) < 1e-12
    np.testing.assert_allclose(pm.predict(d, horizon=np.inf).y, sim)
    with pytest.raises(ValueError, match="already"):
        nlid.predictor_form(pm)
    ss = pm.with_parameters(K=[2.0]).state_space(Ts=0.05, R=0.04)
    np.testing.assert_allclose(ss.Q, [[4.0 * 0.04]])


def test_with_parameters_and_display():
    m = make_first_order(name="first order")
    m2 = m.with_parameters(a=5.0, b={"fixed": True})
    assert float(m2.parameter("a").value) == 5.0 and bool(m2.parameter("b").fixed)
    assert float(m.parameter("a").value) == A_
    assert m2.n_free == 1
    text = str(m2)
    assert "Continuous-time nonlinear grey-box model" in text and "1 free parameter" in text
    assert "first order" in text and "Not estimated" in text
    assert "a" in m2.parameter_table()
    with pytest.raises(KeyError, match="no parameter"):
        m.with_parameters(c=1.0)
    with pytest.raises(ValueError, match="outside its bounds"):
        nlid.GreyBox(first_order, 1, 1, 1,
                     [nlid.Parameter("a", 1.0), nlid.Parameter("b", 1.0, minimum=0.0)]
                     ).with_parameters(b=-1.0)
