"""The state prior every estimator records: the default x0 / P0 of ``state_space()``."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import nlid


def _record(n=1500, seed=0, x_start=0.0):
    """A second-order linear system y = G u + e that starts far from rest."""
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(n)
    y = np.zeros(n)
    y1 = y2 = x_start
    for k in range(n):
        yk = 1.5 * y1 - 0.7 * y2 + 0.5 * (u[k - 1] if k else 0.0)
        y[k] = yk
        y1, y2 = yk, y1
    return nlid.IOData(y + 0.05 * rng.standard_normal(n), u, 1.0)


@pytest.fixture(scope="module")
def model():
    return nlid.oe(_record(), (2, 2, 1))


def test_prior_is_mean_and_covariance_of_the_states(model):
    """Closed form: the pooled mean and covariance of the simulated states on the record."""
    est = _record()
    _, xs = model.simulate(est, x0=model.initial_states[0], return_states=True)
    X = np.asarray(xs[0])
    mean, cov = model.state_prior
    np.testing.assert_allclose(mean, X.mean(axis=0), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(cov, np.cov(X, rowvar=False), rtol=1e-8, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_state_space_defaults_and_overrides(model):
    ss = model.state_space()
    np.testing.assert_array_equal(ss.x0, model.state_prior[0])
    np.testing.assert_array_equal(ss.P0, model.state_prior[1])
    ss2 = model.state_space(x0=np.ones(model.nx), P0=2 * np.eye(model.nx))
    np.testing.assert_array_equal(ss2.x0, np.ones(model.nx))
    np.testing.assert_array_equal(ss2.P0, 2 * np.eye(model.nx))


def test_saved_and_loaded(model, tmp_path):
    model.save(tmp_path / "m.nlid")
    m2 = nlid.load(tmp_path / "m.nlid")
    for a, b in zip(model.state_prior, m2.state_prior, strict=True):
        np.testing.assert_array_equal(a, b)


def test_singular_spread_is_floored():
    """States that never move (a constant input) still give a positive-definite P0."""
    d = _record()
    m = nlid.oe(d, (2, 2, 1))
    const = nlid.IOData(d.y, np.ones(d.N), 1.0)
    m.record_state_prior(const)
    w = np.linalg.eigvalsh(m.state_prior[1])
    assert np.all(w > 0)


def test_filter_from_the_prior_recovers_a_start_far_from_rest(model):
    """A record starting at y = 40: the filter with the prior's P0 fits far better over the
    record than one with the identity, which trusts the zero start."""
    val = _record(400, seed=1, x_start=40.0)
    ss = model.state_space()
    with_prior = nlid.run_filter(nlid.estimator(ss, "ekf"), val, correct_every=10)
    with_eye = nlid.run_filter(nlid.estimator(ss, "ekf", x0=np.zeros(2), P0=np.eye(2)), val,
                               correct_every=10)
    assert with_prior.fit_percent[0] > with_eye.fit_percent[0] + 5


def _arx_with_pole(pole: float):
    """A first-order linear ARX model of ``_record()`` whose y(t-1) coefficient is ``pole``."""
    d = _record()
    m = nlid.nlarx(d, [nlid.LinearRegressor(["y1", "u1"], [1])], nlid.LinearFcn(),
                   progress=False)
    nz = m.normalization
    L = np.array(m.parameters[0]["L"], dtype=float)
    L[0] = pole * nz["regressor_scale"][0] / nz["output_scale"][0]
    m.parameters = [dict(m.parameters[0], L=L)]
    m._kernels = {}
    return m, d


def test_a_free_run_beyond_the_float_range_records_no_prior():
    """States that stay finite but whose squares overflow have no spread to record: no prior
    (and no linear-algebra error from the covariance)."""
    m, d = _arx_with_pole(1.3)  # 1.3**1500 ~ 1e170: finite, its square is not
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow in the covariance either
        m.record_state_prior(d)
    assert m.state_prior is None
