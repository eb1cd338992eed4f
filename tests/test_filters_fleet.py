"""Filter fleets and batched experiments: equal to the one-at-a-time runs, clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import lfilter

import nlid

B, N = 3, 120


def _pendulum_form(a: float, b: float, q: float) -> nlid.StateSpaceForm:
    """A small nonlinear model whose parameters are captured arrays (as identified models do)."""
    A = jnp.array([[1.0, 0.1], [-0.1 * a, 0.98]])
    g = jnp.array([0.0, b])

    def f(x, u):
        return A @ x + g * jnp.tanh(u[0]) - jnp.array([0.0, 0.01]) * jnp.sin(x[0])

    def h(x, u):
        return jnp.array([x[0] + 0.1 * x[1] ** 2])

    return nlid.StateSpaceForm(f=f, h=h, nx=2, nu=1, Q=q * np.eye(2), R=np.array([[0.01]]),
                               x0=np.array([0.1 * a, 0.0]))


@pytest.fixture(scope="module")
def fleet_case():
    rng = np.random.default_rng(3)
    forms = [_pendulum_form(1.0 + 0.3 * i, 0.5 + 0.1 * i, 1e-3 * (i + 1)) for i in range(B)]
    data = []
    for ss in forms:
        u = rng.normal(size=(N, 1))
        x = np.zeros(2)
        ys = []
        for k in range(N):
            ys.append(np.asarray(ss.h(x, u[k])) + 0.1 * rng.normal(size=1))
            x = np.asarray(ss.f(x, u[k])) + 0.03 * rng.normal(size=2)
        data.append(nlid.IOData(np.array(ys), u, 1.0))
    return forms, data


def _kind_options(kind, n):
    """(kind, options): "pf_lin" is the particle filter with the linearised proposal."""
    if kind == "pf_lin":
        return "pf", {"n_particles": n, "proposal": "linearized"}
    return kind, ({"n_particles": n} if kind == "pf" else {})


# tile None: the fleet fits one tile; 2: it runs tile by tile, the last tile padded.
@pytest.mark.parametrize("kind, tile", [
    ("ekf", None), ("ukf", None), ("ekf", 2),
    *[pytest.param(k, t, marks=pytest.mark.slow)
      for k, t in (("ukf", 2), ("pf", None), ("pf", 2), ("pf_lin", None))]])
def test_fleet_run_equals_one_at_a_time(fleet_case, monkeypatch, kind, tile):
    if tile is not None:
        monkeypatch.setattr(nlid.filters._scan, "TILE", tile)
    forms, data = fleet_case
    kind, opts = _kind_options(kind, 64)
    fleet = nlid.estimator(forms, kind, **opts)
    assert isinstance(fleet, nlid.FilterFleet) and fleet.n_units == B
    res = nlid.run_filter(fleet, data, correct_every=3)
    summ = nlid.run_filter(fleet, data, correct_every=3, store="none", chunk_size=30)
    tol = 1e-12 if kind != "ukf" else 1e-7  # UKF: the α = 1e-3 weights amplify rounding
    for i in range(B):
        if kind == "pf":
            opts["key"] = jax.random.fold_in(jax.random.PRNGKey(0), i)
        one = nlid.run_filter(nlid.estimator(forms[i], kind, **opts), data[i], correct_every=3)
        np.testing.assert_allclose(res[i].states, one.states, atol=tol)
        np.testing.assert_allclose(res[i].covariances, one.covariances, atol=tol)
        assert res[i].log_likelihood == pytest.approx(one.log_likelihood, abs=1e-6)
        np.testing.assert_allclose(summ[i].final_state, one.states[-1], atol=tol)
        assert summ[i].log_likelihood == pytest.approx(one.log_likelihood, abs=1e-6)
    # The units really differ (different parameters and noise give different estimates).
    assert np.abs(res[0].states - res[1].states).max() > 1e-3


@pytest.mark.parametrize("kind", ["ekf"] + [pytest.param(k, marks=pytest.mark.slow)
                                     for k in ("ukf", "pf", "pf_lin")])
def test_fleet_step_equals_unit_steps(fleet_case, kind):
    forms, data = fleet_case
    kind, opts = _kind_options(kind, 32)
    fleet = nlid.estimator(forms, kind, **opts)
    units = []
    for i in range(B):
        if kind == "pf":
            opts["key"] = jax.random.fold_in(jax.random.PRNGKey(0), i)
        units.append(nlid.estimator(forms[i], kind, **opts))
    Y = np.stack([d.y for d in data])
    U = np.stack([d.u for d in data])
    Y[1, 2] = np.nan  # unit 1 misses its measurement at sample 2
    for k in range(5):
        xs = fleet.step(Y[:, k], U[:, k])
        for i in range(B):
            np.testing.assert_allclose(xs[i], units[i].step(Y[i, k], U[i, k]), atol=1e-9)
            np.testing.assert_allclose(fleet.states[i], units[i].state, atol=1e-9)
            np.testing.assert_allclose(fleet.covariances[i], units[i].covariance, atol=1e-9)


def test_fleet_of_identified_models_and_stacked_arrays():
    """Forms from model.state_space() of one class: parameters batched; (Y, U) arrays accepted."""
    rng = np.random.default_rng(0)
    forms, ys, us = [], [], []
    for i in range(B):
        u = rng.normal(size=200)
        y = lfilter([0, 0.5 + 0.2 * i], [1, -0.5 - 0.1 * i], u) + 0.01 * rng.normal(size=200)
        forms.append(nlid.arx(nlid.IOData(y, u, 0.1), (1, 1, 1)).state_space())
        ys.append(y[:, None])
        us.append(u[:, None])
    fleet = nlid.estimator(forms, "ekf", P0=[np.eye(1) * (i + 1) for i in range(B)])
    res = nlid.run_filter(fleet, (np.stack(ys), np.stack(us)), store="states")
    for i in range(B):
        one = nlid.run_filter(nlid.estimator(forms[i], "ekf", P0=np.eye(1) * (i + 1)),
                              (ys[i], us[i]), store="states")
        np.testing.assert_allclose(res[i].states, one.states, atol=1e-12)
        assert res[i].covariances is None
        assert res[i].fit_percent[0] > 95


@pytest.mark.slow
def test_experiments_of_unequal_lengths_batched_and_trimmed():
    rng = np.random.default_rng(1)
    lens = [150, 90, 40]
    us = [rng.normal(size=n) for n in lens]
    ys = [lfilter([0, 0.5], [1, -0.7], u) + 0.01 * rng.normal(size=len(u)) for u in us]
    ys[1][10:20] = np.nan
    d = nlid.IOData(ys, us, 0.1, missing="keep")
    filt = nlid.estimator(nlid.arx(nlid.IOData(ys[0], us[0], 0.1), (1, 1, 1)).state_space())
    many = nlid.run_filter(filt, d, correct_every=2)
    for i, n in enumerate(lens):
        one = nlid.run_filter(filt, nlid.IOData(ys[i], us[i], 0.1, missing="keep"),
                              correct_every=2)
        assert many[i].states.shape == (n, 1)
        np.testing.assert_allclose(many[i].states, one.states, atol=1e-12)
        np.testing.assert_allclose(many[i].time, one.time)
    with pytest.raises(ValueError, match="unequal lengths"):
        nlid.run_filter(filt, d, pad=False)


def test_fleet_structure_errors_name_the_first_mismatch(fleet_case):
    forms, _ = fleet_case
    other = nlid.StateSpaceForm(f=lambda x, u: 0.9 * x, h=lambda x, u: x[:1], nx=3, nu=1,
                                Q=np.eye(3), R=np.eye(1))
    with pytest.raises(ValueError, match=r"forms\[2\] differs from forms\[0\] in nx: 3 vs 2"):
        nlid.estimator([forms[0], forms[1], other], "ekf")
    # Same sizes, another program (a Python-number parameter is part of the program).
    a = nlid.StateSpaceForm(f=lambda x, u: 0.9 * x + u, h=lambda x, u: x, nx=1, nu=1, Q=0.1,
                            R=0.1)
    b = nlid.StateSpaceForm(f=lambda x, u: 0.8 * x + u, h=lambda x, u: x, nx=1, nu=1, Q=0.1,
                            R=0.1)
    with pytest.raises(ValueError, match=r"forms\[1\] differs from forms\[0\] in the program of f"):
        nlid.estimator([a, b], "ukf")
    with pytest.raises(ValueError, match="empty list"):
        nlid.estimator([], "ekf")
    with pytest.raises(ValueError, match="list of 2 values; the fleet has 3 units"):
        nlid.estimator(forms, "ekf", x0=[np.zeros(2)] * 2)


def test_fleet_data_errors(fleet_case):
    forms, data = fleet_case
    fleet = nlid.estimator(forms, "ekf")
    with pytest.raises(ValueError, match="2 record.*3 units"):
        nlid.run_filter(fleet, data[:2])
    with pytest.raises(ValueError, match=r"'Y' must have shape \(3, 1\)"):
        fleet.step(np.zeros((2, 1)), np.zeros((2, 1)))
    short = [data[0], data[1], nlid.IOData(data[2].y[:50], data[2].u[:50], 1.0)]
    with pytest.raises(ValueError, match="unequal lengths"):
        nlid.run_filter(fleet, short, pad=False)
    res = nlid.run_filter(fleet, short)
    assert res[2].states.shape == (50, 2)


@pytest.mark.slow
def test_fleet_summaries_of_unequal_records(fleet_case):
    forms, data = fleet_case
    fleet = nlid.estimator(forms, "ekf")
    short = [data[0], nlid.IOData(data[1].y[:50], data[1].u[:50], 1.0), data[2]]
    full = nlid.run_filter(fleet, short, correct_every=2)
    summ = nlid.run_filter(fleet, short, correct_every=2, store="none", chunk_size=16)
    for r, s in zip(full, summ, strict=True):
        assert s.n_samples == r.states.shape[0]
        np.testing.assert_allclose(s.final_state, r.states[-1], atol=1e-12)
        np.testing.assert_allclose(s.final_covariance, r.covariances[-1], atol=1e-12)
        assert s.log_likelihood == pytest.approx(r.log_likelihood, abs=1e-9)


def test_fleet_cores_use_the_batched_algebra(fleet_case):
    forms, _ = fleet_case
    assert nlid.estimator(forms, "ekf").core.batched
    assert not nlid.estimator(forms[0], "ekf").core.batched
    assert nlid.estimator(forms, "ukf").core.gram
    # A singular Q keeps the QR-based factor (its Gram matrix may be singular).
    sing = [nlid.StateSpaceForm(f=ss.f, h=ss.h, nx=2, nu=1, Q=np.diag([1e-3, 0.0]), R=ss.R,
                                x0=ss.x0) for ss in forms]
    assert not nlid.estimator(sing, "ukf").core.gram
