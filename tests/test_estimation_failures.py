"""An estimation that fails says so: EstimationError at a diverging start, EstimationWarning after.

Every estimator (nlgreyest, nlarx, nlhw, oe, arx, nlssest) is started where its simulation,
prediction or criterion is non-finite or overflows, or ends with a model that diverges; the error
or warning must name the cause and the first bad sample. The good starts of the same problems
(and the families' own tests, run with warnings as errors) show the normal path unchanged.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import nlid
from nlid._cli import main
from nlid.core._failure import FIT_FLOOR, ResidualLayout, review_estimate
from nlid.core._optim import least_squares
from nlid.core._report import build_report


# --------------------------------------------------------------------------- the shared core
def test_public_names():
    assert issubclass(nlid.EstimationError, ValueError)
    assert issubclass(nlid.EstimationWarning, UserWarning)
    # The grey box's failed start is both a simulation failure and a failed estimation.
    from nlid.greybox._estimate import StartSimulationError

    assert issubclass(StartSimulationError, nlid.SimulationError)
    assert issubclass(StartSimulationError, nlid.EstimationError)


def test_layout_names_samples():
    lay = ResidualLayout((3, 4), ny=2, first=5)
    # residual 0..5: experiment 0 (3 rows of 2); residual 6..13: experiment 1
    assert lay.where(0) == "sample 5 of experiment 0, output 0"
    assert lay.where(5) == "sample 7 of experiment 0, output 1"
    assert lay.where(6) == "sample 5 of experiment 1, output 0"
    assert lay.where(13) == "sample 8 of experiment 1, output 1"
    assert lay.where(14) == "residual 14"  # past the samples: a regularisation row
    assert ResidualLayout((10,)).where(7) == "sample 7"


def test_least_squares_refuses_a_start_whose_cost_overflows():
    t = jnp.arange(100.0)
    y = jnp.exp(-0.1 * t)

    def resid(th):
        return y - jnp.exp(th[0] * t)

    # exp(8 * 99) overflows to inf: a non-finite residual, named at its first sample
    lay = ResidualLayout((50, 50), subject="the simulation", hint="try again")
    with pytest.raises(nlid.EstimationError,
                       match=r"the simulation from the start values diverges \(non-finite at "
                             r"sample 39 of experiment 1; 11 of 100 residuals\): try again"):
        least_squares(resid, [8.0], progress=False, layout=lay)
    # exp(5 * 99) = 1e215 is finite, its square is not: refused before any iteration (the
    # search used to stop at once on a "zero" gradient relative to an infinite cost)
    with pytest.raises(nlid.EstimationError,
                       match=r"its error reaches \d\.\d+e\+214 at sample 99 and the criterion "
                             r"overflows"):
        least_squares(resid, [5.0], progress=False)
    # a good start of the same problem
    res = least_squares(resid, [-0.5], progress=False)
    assert res.theta[0] == pytest.approx(-0.1, abs=1e-8)


def test_least_squares_refuses_non_finite_derivatives():
    # sqrt is finite at 0, its derivative is not
    with pytest.raises(nlid.EstimationError, match=r"derivatives .* non-finite at the start values "
                                                   r"\(first at sample 0\)"):
        least_squares(lambda th: jnp.sqrt(th[0]) * jnp.ones(3) - 1.0, [0.0], progress=False)


def _report(y, yh, focus="simulation"):
    return build_report([y], [yh], n_params=1, method="OE", search="lm", focus=focus,
                        iterations=3, n_fev=4, termination="Done.", elapsed_s=0.0)


def test_review_estimate_cases():
    y = np.sin(np.arange(50.0))[:, None]
    good = y + 0.1
    rep = _report(y, good)
    assert review_estimate(rep, [y], [good]) is False  # no warning (warnings are errors here)
    assert rep.termination == "Done."

    grows = y + 1.2 ** np.arange(50.0)[:, None]
    rep = _report(y, grows)
    assert rep.fit_percent[0] < FIT_FLOOR
    with pytest.warns(nlid.EstimationWarning,
                      match=r"oe: the estimated model fits the estimation data at -2\.74e\+05 %, "
                            r"far worse than a constant output \(0 %\); its simulation reaches "
                            r"7\.58e\+03.*: fix it"):
        assert review_estimate(rep, [y], [grows], hint="fix it")
    assert rep.termination.startswith("Done. Warning: The estimated model fits")

    nonfinite = good.copy()
    nonfinite[17:] = np.inf
    rep = _report(y, nonfinite, focus="prediction")
    with pytest.warns(nlid.EstimationWarning, match=r"the one-step prediction of the estimated "
                      r"model diverges on the estimation data \(non-finite at sample 17\)"):
        review_estimate(rep, [y], [nonfinite])
    # a missing measurement (NaN in y) is not a diverging model output
    y_nan = y.copy()
    y_nan[20] = np.nan
    hole = good.copy()
    hole[20] = np.nan
    assert review_estimate(_report(y_nan, hole), [y_nan], [hole]) is False

    rep = _report(y, good)
    with pytest.warns(nlid.EstimationWarning, match=r"the final training loss \(0\.5\) is above "
                      r"the start's \(0\.4\)"):
        review_estimate(rep, [y], [good], start_cost=0.4, final_cost=0.5, cost_name="training loss")
    assert review_estimate(_report(y, good), [y], [good], start_cost=0.4, final_cost=0.43) is False


# --------------------------------------------------------------------------- nlgreyest
def _first_order(a: float) -> nlid.GreyBox:
    def ode(t, x, u, p, args):
        return p["a"] * x + p["b"] * u, x

    return nlid.GreyBox(ode, 1, 1, 1, [nlid.Parameter("a", a), nlid.Parameter("b", 1.0)],
                        initial_states=[0.0], solver="rk4")


@pytest.fixture(scope="module")
def first_order_data():
    """200 samples of dx/dt = -x + u (Ts = 0.05 s, RK4), the data of the grey-box starts."""
    rng = np.random.default_rng(0)
    u = rng.standard_normal(200)
    y = _first_order(-1.0).simulate(nlid.IOData(np.zeros(200), u, Ts=0.05)).ys[0]
    return nlid.IOData(y, u, Ts=0.05)


def test_nlgreyest_unstable_starts(first_order_data):
    d = first_order_data
    # a = 80: the simulation reaches 6e302 and its square overflows (was: 0 iterations, "Gradient
    # is (numerically) zero: a stationary point was reached", fit -inf %)
    with pytest.raises(nlid.EstimationError,
                       match=r"the simulation from the start values diverges \(its error reaches "
                             r"6\.\d+e\+302 at sample 199 and the criterion overflows\): choose "
                             r"other initial parameter values or bounds"):
        nlid.nlgreyest(d, _first_order(80.0), progress=False)
    # a = 200: the states become inf; the solver's failure time is named
    with pytest.raises(nlid.EstimationError,
                       match=r"initial model cannot be simulated.*between t = 5\.5 s and "
                             r"t = 5\.55 s.*: choose other initial parameter values"):
        nlid.nlgreyest(d, _first_order(200.0), progress=False)
    # a = 5: the search kills b and returns an unstable model (was: fit -372 % in silence)
    with pytest.warns(nlid.EstimationWarning,
                      match=r"nlgreyest: the estimated model fits the estimation data at "
                            r"-372\.2 %.*its simulation reaches .*unstable model"):
        m = nlid.nlgreyest(d, _first_order(5.0), progress=False)
    assert "Warning: The estimated model fits" in m.report.termination
    # a good start: the true model, no warning
    m = nlid.nlgreyest(d, _first_order(-0.5), progress=False)
    assert m.report.fit_percent[0] > 99.99
    assert "Warning" not in m.report.termination


# --------------------------------------------------------------------------- nlarx
@pytest.fixture(scope="module")
def siso_data():
    """300 samples of y(t) = 0.7 y(t-1) + tanh(u(t-1)), u uniform in [-2, 2]."""
    rng = np.random.default_rng(0)
    u = rng.uniform(-2, 2, 300)
    y = np.zeros(300)
    for t in range(1, 300):
        y[t] = 0.7 * y[t - 1] + np.tanh(u[t - 1])
    return nlid.IOData(y, u, Ts=1.0, input_names=["u"], output_names=["y"])


def test_nlarx_non_finite_regressor(siso_data):
    reg = nlid.LinearRegressor(["y", "u"], [1])
    log_y = nlid.CustomRegressor(["y"], [1], lambda a: jnp.log(a), name="log")
    # log of the data's negative outputs (was: LinAlgError "SVD did not converge")
    with pytest.raises(nlid.EstimationError,
                       match=r"the regressor 'log\(y\(t-1\)\)' is non-finite at sample 1 of the "
                             r"estimation data"):
        nlid.nlarx(siso_data, [reg, log_y], nlid.SigmoidNetwork(3), progress=False, max_iter=2)


def test_nlarx_diverging_simulation(siso_data):
    reg = nlid.LinearRegressor(["y", "u"], [1])
    m0 = nlid.nlarx(siso_data, [reg], nlid.LinearFcn(), progress=False)
    assert m0.report.fit_percent[0] > 80  # the good one-step fit: no warning
    th = m0.get_theta().copy()
    th[0] = 1.3  # y(t) = 1.3 y(t-1) + ...: unstable
    m0.set_theta(th)
    with pytest.warns(nlid.EstimationWarning,
                      match=r"nlarx: the estimated model fits the estimation data at -7\.6\d*e\+26 "
                            r"%.*its simulation reaches.*limited to the data range"):
        m = nlid.nlarx(siso_data, m0, focus="simulation", progress=False, max_iter=2)
    assert "Warning:" in m.report.termination


# --------------------------------------------------------------------------- nlhw
def test_nlhw_nonlinearities_that_overflow(siso_data):
    huge = nlid.Polynomial1D(5, [0, 1, 0, 0, 0, 1e307])
    # was: "'u' holds 300 non-finite value(s) ... pass missing='interpolate'" about fine data
    with pytest.raises(nlid.EstimationError,
                       match=r"the input nonlinearity from its start values is non-finite at "
                             r"sample 2 \(input -1\.83611\)"):
        nlid.nlhw(siso_data, (2, 1, 1), huge, nlid.PiecewiseLinear(4), progress=False,
                  max_iter=2, estimate_process_noise=False)
    # was: "the residuals at the initial parameters hold 26 non-finite value(s)"
    with pytest.raises(nlid.EstimationError,
                       match=r"the output nonlinearity's output from the start values diverges "
                             r"\(non-finite at sample 4; 26 of 300 residuals\)"):
        nlid.nlhw(siso_data, (2, 1, 1), nlid.PiecewiseLinear(4),
                  nlid.Polynomial1D(5, [0, 1, 0, 0, 0, 1e307]), progress=False, max_iter=2,
                  estimate_process_noise=False, breakpoint_starts=("range",))


# --------------------------------------------------------------------------- oe and arx
@pytest.fixture(scope="module")
def first_order_record():
    """3000 samples of y(t) = 0.8 y(t-1) + u(t-1), white-noise input."""
    rng = np.random.default_rng(1)
    u = rng.standard_normal(3000)
    y = np.zeros(3000)
    for t in range(1, 3000):
        y[t] = 0.8 * y[t - 1] + u[t - 1]
    return y, u


def test_oe_unstable_starts(first_order_record):
    y, u = first_order_record
    unstable = nlid.PolynomialModel([1.0], [0.0, 1.0], [1.0, -1.5], 1.0)
    # 1.5^1750 overflows (was: "the residuals at the initial parameters hold 1247 non-finite")
    with pytest.raises(nlid.EstimationError,
                       match=r"the simulation from the start values diverges \(non-finite at "
                             r"sample 17\d\d; 12\d\d of 3000 residuals\): start from a stable "
                             r"'init'"):
        nlid.oe(nlid.IOData(y, u, Ts=1.0), (1, 1, 1), init=unstable)
    # a milder start on 300 samples: the search keeps the unstable pole (was: fit -12.6 %, no word)
    mild = nlid.PolynomialModel([1.0], [0.0, 1.0], [1.0, -1.05], 1.0)
    with pytest.warns(nlid.EstimationWarning,
                      match=r"oe: the estimated F is unstable \(pole at \|z\| = 1\.04\d*\): its "
                            r"simulation grows without bound"):
        m = nlid.oe(nlid.IOData(y[:300], u[:300], Ts=1.0), (1, 1, 1), init=mild)
    assert "Warning: The estimated F is unstable" in m.report.termination
    # the default (ARX) start: the true system, no warning
    m = nlid.oe(nlid.IOData(y[:300], u[:300], Ts=1.0), (1, 1, 1))
    np.testing.assert_allclose(m.F, [1.0, -0.8], atol=1e-8)


def test_arx_overflowing_criterion(first_order_record):
    y, u = first_order_record
    # was: "'noise_variance' must be finite", an argument the user never passed
    with pytest.raises(nlid.EstimationError,
                       match=r"criterion of the ARX fit is not finite: the data reach "
                             r"\d\.\d+e\+200 and their squares overflow; scale the data"):
        nlid.arx(nlid.IOData(y * 1e200, u * 1e200, Ts=1.0), (1, 1, 1))
    m = nlid.arx(nlid.IOData(y, u, Ts=1.0), (1, 1, 1))
    np.testing.assert_allclose(m.A, [1.0, -0.8], atol=1e-10)


def test_cli_fit_reports_a_failed_estimation(first_order_record, tmp_path):
    y, u = first_order_record
    csv = tmp_path / "huge.csv"
    csv.write_text("u,y\n" + "".join(f"{float(a) * 1e200!r},{float(b) * 1e200!r}\n"
                                     for a, b in zip(u[:200], y[:200], strict=True)))
    with pytest.raises(SystemExit) as exc:
        main(["fit", str(csv), "--inputs", "u", "--outputs", "y", "--ts", "1", "--model", "arx",
              "-o", str(tmp_path / "m.nlid")])
    msg = exc.value.code
    assert isinstance(msg, str) and "\n" not in msg
    assert msg.startswith("nlid: estimation failed: the least-squares criterion of the ARX fit")


def test_cli_fit_prints_an_estimation_warning_as_one_line(first_order_record, tmp_path,
                                                          monkeypatch, capsys):
    y, u = first_order_record
    csv = tmp_path / "d.csv"
    csv.write_text("u,y\n" + "".join(f"{float(a)!r},{float(b)!r}\n"
                                     for a, b in zip(u[:200], y[:200], strict=True)))
    real_arx = nlid.arx

    def warning_arx(*args, **kwargs):
        m = real_arx(*args, **kwargs)
        warnings.warn("arx: the model is probably unusable", nlid.EstimationWarning,
                      stacklevel=2)
        return m

    monkeypatch.setattr(nlid, "arx", warning_arx)
    with warnings.catch_warnings():
        warnings.simplefilter("default", nlid.EstimationWarning)  # not an error, as for users
        assert main(["fit", str(csv), "--inputs", "u", "--outputs", "y", "--ts", "1",
                     "--model", "arx", "-o", str(tmp_path / "m.nlid")]) == 0
    err = capsys.readouterr().err
    assert "nlid: warning: arx: the model is probably unusable\n" in err
    assert "EstimationWarning" not in err and "warnings.warn" not in err  # no source line


# --------------------------------------------------------------------------- nlssest
def _linear_nss(M) -> nlid.NeuralStateSpace:
    """x+ = x + M [x; u] through a linear-activation network (one state, one input)."""
    m = nlid.NeuralStateSpace(1, 1, 1, 1.0, state_network=nlid.MLP([2], "linear"), key=0)
    W0 = np.asarray(m.state_network.weights[0])
    W1 = np.asarray(M, float) @ np.linalg.pinv(W0)
    net = eqx.tree_at(lambda n: n.weights, m.state_network, (jnp.asarray(W0), jnp.asarray(W1)))
    return m.with_core(eqx.tree_at(lambda c: c.state_net, m.core, net))


@pytest.fixture(scope="module")
def state_data():
    """800 samples of x+ = 0.8 x + 0.5 u (the state measured), x(0) = 0.5."""
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, (800, 1))
    x = np.zeros(800)
    x[0] = 0.5
    for t in range(1, 800):
        x[t] = 0.8 * x[t - 1] + 0.5 * u[t - 1, 0]
    return nlid.IOData(x[:, None], u, 1.0)


def test_nlssest_start_that_diverges(state_data):
    # x+ = 4 x + ...: 4^512 overflows (was: fit NaN, "Training loss became non-finite at epoch 3"
    # after three epochs, for a loss that was non-finite before the first update)
    with pytest.raises(nlid.EstimationError,
                       match=r"the simulation of the initial model diverges on the training "
                             r"segments \(non-finite at sample 51\d of experiment 0\): the loss "
                             r"is non-finite before the first update"):
        nlid.nlssest(state_data, _linear_nss([[3.0, 0.5]]), epochs=3, progress=False)


def test_nlssest_training_that_diverges(state_data):
    # Adam steps of 1e3 throw the weights into the region where the simulation overflows
    with pytest.raises(nlid.EstimationError,
                       match=r"the training diverged: the loss became non-finite at epoch \d+ "
                             r"\(after .* at epoch \d+\), and the weights with it: lower the "
                             r"learning rate"):
        nlid.nlssest(state_data, _linear_nss([[-0.2, 0.5]]), epochs=30, learning_rate=1e3,
                     loss="mse", progress=False)


def test_nlssest_model_unstable_on_the_whole_record(state_data):
    # trained on 10-sample windows, a slightly unstable start (x+ = 1.05 x) barely moves: over
    # the whole record its simulation grows 1.05^800 times
    with pytest.warns(nlid.EstimationWarning,
                      match=r"nlssest: the estimated model fits the estimation data at "
                            r"-1\.6\d*e\+18 %.*train longer or on longer windows"):
        m = nlid.nlssest(state_data, _linear_nss([[0.05, 0.5]]), epochs=2, window=10,
                         learning_rate=1e-6, progress=False)
    assert "Warning: The estimated model fits" in m.report.termination


def test_nlssest_divergence_after_early_stopping_kept_weights(state_data):
    # with early stopping the lowest-validation weights survive the divergence: a warning
    val = nlid.IOData(state_data.y[400:], state_data.u[400:], 1.0)
    d = nlid.merge(nlid.IOData(state_data.y[:400], state_data.u[:400], 1.0), val)
    with pytest.warns(nlid.EstimationWarning,
                      match=r"nlssest: the training diverged at epoch \d+ \(non-finite loss\); "
                            r"the weights of epoch 0 are returned: lower the learning rate"):
        m = nlid.nlssest(d, _linear_nss([[-0.2, 0.5]]), epochs=30, learning_rate=1e3, loss="mse",
                         validate_last_experiment=True, patience=5, progress=False)
    assert "the weights of epoch 0 (lowest validation loss) are kept" in m.report.termination
    assert m.report.fit_percent[0] > 99.9  # the start is the true system
