"""Multi-start fits: the shared rules (core) and each family's n_starts=."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import nlid
from nlid.core._failure import EstimationError
from nlid.core._multistart import check_n_starts, run_in_turn, select_start, start_keys
from nlid.core._report import StartRecord, report_from_state, report_to_state


# --------------------------------------------------------------------------- shared rules
def test_check_n_starts_bad_input():
    with pytest.raises(TypeError, match="'n_starts' must be an integer"):
        check_n_starts(2.0, 0)
    with pytest.raises(TypeError, match="'n_starts' must be an integer"):
        check_n_starts(True, 0)
    with pytest.raises(ValueError, match="'n_starts' must be an integer >= 1; got 0"):
        check_n_starts(0, 0)
    with pytest.raises(ValueError, match="pass key="):
        check_n_starts(3, None)
    with pytest.raises(TypeError, match="'key' must be an int seed"):
        check_n_starts(3, "seed")
    assert check_n_starts(1, None) == 1


def test_start_keys_reproducible_and_distinct():
    a, b = start_keys(3, 4), start_keys(3, 4)
    assert len(a) == 3
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], a[1])
    assert not np.array_equal(start_keys(4, 4)[0], a[0])


def test_select_start_rules():
    recs = [StartRecord(0, 2.0), StartRecord(1, 1.0), StartRecord(2, 1.0), StartRecord(3, math.nan)]
    assert select_start(recs) == 1  # lowest training cost, ties to the lower index
    val = [StartRecord(0, 2.0, 0.5), StartRecord(1, 1.0, 0.9)]
    assert select_start(val) == 0  # validation cost decides when every start has one
    with pytest.raises(EstimationError, match="every one of the 2 starts failed"):
        select_start([StartRecord(0, math.inf, note="x"), StartRecord(1, math.nan)])


def test_run_in_turn_keeps_failed_starts_and_chosen_warnings():
    def fit(i):
        if i == 0:
            raise EstimationError("diverged")
        warnings.warn(f"start {i}", UserWarning, stacklevel=1)
        return f"model{i}", StartRecord(i, 1.0 / i)

    with pytest.warns(UserWarning, match="start 2") as w:
        res, recs, pos = run_in_turn(fit, 3)
    assert [str(x.message) for x in w] == ["start 2"]
    assert res == "model2" and pos == 2
    assert recs[0].training_cost == math.inf and recs[0].note == "diverged"


def test_report_starts_saved_and_shown():
    d = nlid.IOData(np.sin(np.arange(50.0)), np.cos(np.arange(50.0)), 1.0)
    m = nlid.oe(d, (1, 1, 1))
    rep = m.report
    rep.starts = [StartRecord(0, 0.5, None, (90.0,)), StartRecord(1, 0.25, None, (95.0,))]
    rep.best_start = 1
    arrays: dict = {}
    back = report_from_state(report_to_state(rep, "r", arrays), arrays, "r")
    assert back.starts == rep.starts and back.best_start == 1
    assert "Starts: 2, best: #1 (training cost 0.25)" in str(m)


# --------------------------------------------------------------------------- grey box
def _oscillator():
    def osc(t, x, u, p, args):  # y = cos(w t): the cost in w has many local minima
        return [x[1], -p["w"] ** 2 * x[0] + u[0]], [x[0]]

    start = nlid.GreyBox(osc, 2, 1, 1, [nlid.Parameter("w", 1.0, minimum=0.5, maximum=6.0)],
                         initial_states=[1.0, 0.0], solver="rk4")
    u = np.zeros(80)
    y = start.with_parameters(w=4.0).simulate(u, Ts=0.05).y
    y = y + 0.01 * np.random.default_rng(0).standard_normal(y.shape)
    return start, nlid.IOData(y, u, 0.05)


def test_greybox_multistart_finds_the_global_minimum():
    start, d = _oscillator()
    one = nlid.nlgreyest(d, start, max_iter=20, progress=False)
    assert abs(float(one.parameter_values["w"]) - 4.0) > 1.0  # the given start is trapped
    assert one.report.starts == []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = nlid.nlgreyest(d, start, max_iter=20, progress=False, n_starts=8, key=0)
    # the trapped starts fit below 0 % and warn; the chosen one does not, so nothing is shown
    assert not [w for w in caught if issubclass(w.category, nlid.EstimationWarning)]
    assert float(m.parameter_values["w"]) == pytest.approx(4.0, abs=1e-3)
    costs = [r.training_cost for r in m.report.starts]
    assert len(costs) == 8 and m.report.best_start == int(np.argmin(costs))
    assert costs[0] == pytest.approx(one.report.mse, rel=1e-9)  # start 0 is the single fit
    assert m.report.fit_percent[0] > 95
    again = nlid.nlgreyest(d, start, max_iter=20, progress=False, n_starts=8, key=0)
    assert [r.training_cost for r in again.report.starts] == costs
    other = nlid.nlgreyest(d, start, max_iter=20, progress=False, n_starts=8, key=1)
    assert [r.training_cost for r in other.report.starts][1:] != costs[1:]


def test_greybox_multistart_by_validation_and_bad_input():
    start, d = _oscillator()
    m = nlid.nlgreyest(d, start, max_iter=20, progress=False, n_starts=3, key=0,
                       validation=d, estimate_covariance=False)
    vals = [r.validation_cost for r in m.report.starts]
    assert all(v is not None for v in vals) and m.report.best_start == int(np.argmin(vals))
    with pytest.raises(ValueError, match="pass key="):
        nlid.nlgreyest(d, start, n_starts=2, progress=False)
    with pytest.raises(TypeError, match="'validation' must be IOData"):
        nlid.nlgreyest(d, start, n_starts=2, key=0, validation=3, progress=False)


# --------------------------------------------------------------------------- nonlinear ARX
def _narx_data():
    rng = np.random.default_rng(0)
    u = rng.uniform(-2, 2, 300)
    y = np.zeros(300)
    for k in range(1, 300):
        y[k] = 0.5 * y[k - 1] + np.tanh(2 * u[k - 1]) + 0.01 * rng.standard_normal()
    return nlid.IOData(y, u, 0.1, output_names="y", input_names="u")


@pytest.mark.slow
@pytest.mark.parametrize("fcn", [nlid.SigmoidNetwork(3),
                                 pytest.param(nlid.WaveletNetwork(4), marks=pytest.mark.slow)])
def test_nlarx_multistart_chooses_lowest_cost_and_reproduces(fcn):
    d = _narx_data()
    reg = [nlid.LinearRegressor(["y", "u"], [1])]
    one = nlid.nlarx(d, reg, fcn, max_iter=5, progress=False)
    m = nlid.nlarx(d, reg, fcn, max_iter=5, progress=False, n_starts=2, key=0)
    costs = [r.training_cost for r in m.report.starts]
    assert m.report.best_start == int(np.argmin(costs))
    # start 0 is the single fit: the same model when it wins, never a worse criterion
    assert min(costs) <= costs[0]
    np.testing.assert_allclose(m.report.starts[0].fit_percent, one.report.fit_percent,
                               rtol=1e-12)
    assert len(set(costs)) == 2  # the random start differs
    again = nlid.nlarx(d, reg, fcn, max_iter=5, progress=False, n_starts=2, key=0)
    assert [r.training_cost for r in again.report.starts] == costs
    np.testing.assert_array_equal(again.get_theta(), m.get_theta())


def test_nlarx_multistart_bad_input():
    d = _narx_data()
    reg = [nlid.LinearRegressor(["y", "u"], [1])]
    with pytest.raises(ValueError, match="pass key="):
        nlid.nlarx(d, reg, nlid.SigmoidNetwork(2), n_starts=2, progress=False)
    with pytest.raises(ValueError, match="linear in its parameters"):
        nlid.nlarx(d, reg, nlid.LinearFcn(), n_starts=2, key=0, progress=False)
    m = nlid.nlarx(d, reg, nlid.SigmoidNetwork(2), max_iter=1, progress=False)
    with pytest.raises(ValueError, match="not an estimated model"):
        nlid.nlarx(d, m, n_starts=2, key=0, progress=False)


# --------------------------------------------------------------------------- neural state space
def _nss_problem():
    from scipy.signal import lfilter

    u = np.random.default_rng(0).uniform(-2, 2, 120)
    x = lfilter([0, 1], [1, -0.5], np.tanh(u))
    d = nlid.IOData([x[:60], x[60:]], [u[:60], u[60:]], 0.1)
    m0 = nlid.NeuralStateSpace(1, 1, 1, 0.1, state_network=nlid.MLP([4]), key=0)
    return d, m0


def test_nlssest_multistart_vmapped_equals_single_trainings():
    d, m0 = _nss_problem()
    kw = dict(epochs=30, learning_rate=0.05, progress=False)
    single = nlid.nlssest(d, m0, **kw)
    m = nlid.nlssest(d, m0, n_starts=3, key=1, **kw)
    costs = [r.training_cost for r in m.report.starts]
    assert m.report.best_start == int(np.argmin(costs))
    # start 0 of the batch is the single training (same weights, same loss history)
    assert costs[0] == pytest.approx(single.report.loss_history[-1], rel=1e-9)
    assert len(set(costs)) == 3
    np.testing.assert_allclose(m.report.loss_history[-1], min(costs), rtol=1e-12)
    again = nlid.nlssest(d, m0, n_starts=3, key=1, **kw)
    assert [r.training_cost for r in again.report.starts] == costs
    assert "Starts: 3, best: #" in str(m)


def test_nlssest_multistart_by_held_out_experiment_and_bad_input():
    d, m0 = _nss_problem()
    m = nlid.nlssest(d, m0, epochs=10, learning_rate=0.05, progress=False, n_starts=2, key=0,
                     validate_last_experiment=True)
    vals = [r.validation_cost for r in m.report.starts]
    assert m.report.best_start == int(np.argmin(vals))
    with pytest.raises(ValueError, match="pass key="):
        nlid.nlssest(d, m0, n_starts=2, progress=False)
    with pytest.raises(ValueError, match="not combined with n_starts"):
        nlid.nlssest(d, m0, n_starts=2, key=0, patience=3, validate_last_experiment=True,
                     progress=False)


# --------------------------------------------------------------------------- Hammerstein-Wiener
def _hw_data():
    from scipy.signal import lfilter

    u = np.random.default_rng(1).uniform(-2, 2, 250)
    y = np.tanh(lfilter([0, 0.6], [1, -0.4], np.clip(u, -1, 1))) \
        + 0.01 * np.random.default_rng(2).standard_normal(250)
    return nlid.IOData(y, u, 0.1)


@pytest.mark.slow
def test_nlhw_multistart_chooses_lowest_cost_and_reproduces():
    d = _hw_data()
    kw = dict(max_iter=4, progress=False, estimate_process_noise=False,
              breakpoint_starts=("range",))
    args = (d, (1, 1, 1), nlid.PiecewiseLinear(4), nlid.PiecewiseLinear(4))
    one = nlid.nlhw(*args, **kw)
    m = nlid.nlhw(*args, n_starts=2, key=0, **kw)
    costs = [r.training_cost for r in m.report.starts]
    assert m.report.best_start == int(np.argmin(costs))
    np.testing.assert_allclose(m.report.starts[0].fit_percent, one.report.fit_percent,
                               rtol=1e-12)  # start 0 is the single fit
    assert len(set(costs)) == 2  # the random break points differ
    # the same key with a validation record: the same searches, chosen by validation cost
    mv = nlid.nlhw(*args, n_starts=2, key=0, validation=d[150:], **kw)
    assert [r.training_cost for r in mv.report.starts] == costs
    vals = [r.validation_cost for r in mv.report.starts]
    assert all(v is not None and v > 0 for v in vals)
    assert mv.report.best_start == int(np.argmin(vals))


def test_nlhw_random_start_break_points():
    import jax

    from nlid.hw._model import _random_start

    s = np.random.default_rng(0).standard_normal(500)
    pw = _random_start(nlid.PiecewiseLinear(6), s, jax.random.PRNGKey(0), "range")
    xb, yb = pw.breakpoints
    assert xb[0] == s.min() and xb[-1] == s.max() and np.all(np.diff(xb) > 0)
    np.testing.assert_array_equal(xb, yb)  # through the identity
    # a signal on two levels: equal quantiles fall back to fractions of the range
    two = np.repeat([0.0, 1.0], 50)
    xb2 = _random_start(nlid.PiecewiseLinear(6), two, jax.random.PRNGKey(1), "range").breakpoints[0]
    assert xb2[0] == 0.0 and xb2[-1] == 1.0 and np.all(np.diff(xb2) > 0)
    # a given map is kept
    given = nlid.PiecewiseLinear(breakpoints=[[0.0, 1.0], [0.0, 2.0]])
    assert _random_start(given, s, jax.random.PRNGKey(0), "range") is given


def test_nlhw_multistart_bad_input():
    d = _hw_data()
    with pytest.raises(ValueError, match="pass key="):
        nlid.nlhw(d, (1, 1, 1), n_starts=2, progress=False)
    with pytest.raises(ValueError, match="neither nonlinearity is an uninitialised"):
        nlid.nlhw(d, (1, 1, 1), nlid.Saturation((-1, 1)), nlid.UnitGain(), n_starts=2, key=0,
                  progress=False)
    with pytest.raises(TypeError, match="'validation' must be IOData"):
        nlid.nlhw(d, (1, 1, 1), n_starts=2, key=0, validation=np.zeros(3), progress=False)
