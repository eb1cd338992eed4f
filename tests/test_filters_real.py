"""Filters on a real record: the forms' filters run a real half-record to the end and predict it
better than the free-run simulation."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest

import nlid


@pytest.fixture(scope="module")
def halves(robot_arm_real):
    e = robot_arm_real
    n = e.n_samples // 2
    return e[:n], e[n:]


@pytest.fixture(scope="module")
def narx_model(halves):
    names = ["Angular Velocity", "Torque"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return nlid.nlarx(halves[0], [nlid.LinearRegressor(names, range(1, 8, 2)),
                                      nlid.PolynomialRegressor(names, range(1, 8, 2), order=3)],
                          nlid.WaveletNetwork(3), focus="simulation", search="gna",
                          progress=False)


@pytest.fixture(scope="module")
def narx_form(narx_model):
    return narx_model.state_space()


@pytest.mark.parametrize("kind", ["ekf", "ukf", "pf"])
def test_narx_default_runs_to_the_end(narx_form, halves, kind):
    opts = {"n_particles": 1000, "key": jax.random.PRNGKey(0)} if kind == "pf" else {}
    res = nlid.run_filter(nlid.estimator(narx_form, kind, **opts), halves[1], correct_every=10)
    assert np.all(np.isfinite(res.outputs))


@pytest.mark.slow
def test_narx_tuned_noise_beats_simulation(narx_form, narx_model, halves):
    """Tuned on the estimation half, checked on the other: the EKF's 10-step fit stays at the
    form's own (which starts from the state prior) and far above the free-run simulation."""
    est, val = halves
    tuned = nlid.tune_noise(narx_form, est, "ekf", "scalar", objective="prediction",
                            correct_every=10, max_iter=30)
    before = nlid.run_filter(nlid.estimator(narx_form, "ekf"), val, correct_every=10)
    after = nlid.run_filter(nlid.estimator(tuned, "ekf"), val, correct_every=10)
    sim = float(next(iter(nlid.compare(val, narx_model).fits.values()))[0, 0])
    assert after.fit_percent[0] > sim + 10.0  # measured 80.0 % against 53.3 %
    assert after.fit_percent[0] > before.fit_percent[0] - 1.0


@pytest.mark.slow
def test_hw_filter_from_the_prior_at_least_simulation(halves):
    """The Hammerstein-Wiener form's EKF, started from the model's state prior, predicts the
    held-out half 10 steps ahead at least as well as the free run from the best initial state
    (measured 82.3 % against 81.2 %; with P0 = I it was 74.5 %)."""
    est, val = halves
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = nlid.nlhw(est, (7, 7, 1), nlid.PiecewiseLinear(10), nlid.PiecewiseLinear(10),
                      progress=False)
    sim = float(next(iter(nlid.compare(val, m).fits.values()))[0, 0])
    res = nlid.run_filter(nlid.estimator(m.state_space(), "ekf"), val, correct_every=10)
    assert res.fit_percent[0] >= sim
