"""Encoder neural state space on input/output records (``nlid.nlssest_io``)."""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import lfilter

import nlid
from nlid.nss._encoder_estimate import _make_epoch, section_loss
from nlid.nss._encoder_model import init_core

SMALL = dict(state_network=nlid.MLP([8]), output_network=nlid.MLP([8]),
             encoder_network=nlid.MLP([8]), progress=False)


# Trainings of a few epochs test the mechanics; their fits are poor and warn.
SHORT = pytest.mark.filterwarnings("ignore::nlid.EstimationWarning")


def _linear_record(N: int = 600, noise: float = 0.01, seed: int = 0) -> nlid.IOData:
    """A second-order linear system with white output noise of known level."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, N)
    y = lfilter([0, 0.5, 0.2], [1, -1.2, 0.5], u) + noise * rng.normal(size=N)
    return nlid.IOData(y, u, 1.0, output_names=["y"], input_names=["u"])


@functools.lru_cache(maxsize=1)
def _fitted() -> nlid.EncoderStateSpace:
    return nlid.nlssest_io(_linear_record(), 2, key=0, encoder_lags=4, horizon=10, epochs=300,
                           learning_rate=1e-2, batch_size=64, **SMALL)


@pytest.mark.slow
def test_linear_system_reaches_the_noise_floor() -> None:
    m = _fitted()
    test = _linear_record(400, noise=0.01, seed=1)  # a new record: the free run generalises
    y = m.simulate(test).y
    err = nlid.rmse(test.y[m.n_window:], y[m.n_window:])[0]
    assert err < 4 * 0.01, err  # noise standard deviation 0.01; output std ~ 0.9
    # the one-step prediction is no worse than the free run
    p = m.predict(test, horizon=1).y
    assert nlid.rmse(test.y[10:], p[10:])[0] < 4 * 0.01


@SHORT
def test_loss_gradient_matches_finite_differences() -> None:
    d = _linear_record(80)
    m = nlid.nlssest_io(d, 2, key=3, encoder_lags=(3, 2), horizon=6, epochs=1,
                        validation_fraction=0.0, **SMALL)
    params, static = eqx.partition(m.core, eqx.is_inexact_array)
    Y = jnp.asarray(m._norm_y(d.y))
    U = jnp.asarray(m._norm_u(d.u))
    idx = jnp.array([3, 10, 40, 70])

    @jax.jit  # one compile for the twelve differences below
    def loss(p):
        return section_loss(p, static, Y, U, idx, 6, 1.0)

    g = jax.grad(loss)(params)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    gflat = jax.flatten_util.ravel_pytree(g)[0]
    rng = np.random.default_rng(0)
    for i in rng.choice(flat.size, 6, replace=False):
        e = jnp.zeros_like(flat).at[i].set(1e-6)
        fd = (loss(unravel(flat + e)) - loss(unravel(flat - e))) / 2e-6
        np.testing.assert_allclose(float(gflat[i]), float(fd), rtol=1e-5, atol=1e-9)


def test_weight_decay_is_decoupled_from_the_adam_step() -> None:
    # AdamW: one update with decay lands lr * wd * w below the plain Adam update from the
    # same weights and moments (the decay does not pass through Adam's scaling).
    m = _fitted()
    d = _linear_record(100)
    params, static = eqx.partition(m.core, eqx.is_inexact_array)
    Y, U = jnp.asarray(m._norm_y(d.y)), jnp.asarray(m._norm_u(d.u))
    idx = jnp.array([[4, 30, 50, 80]])
    lr, wd = 1e-2, 0.3
    out = []
    for decay in (0.0, wd):
        opt, epoch = _make_epoch(static, ("constant", lr, 0, decay), 4, 10, 1.0)
        p, _, _ = epoch(params, opt.init(params), Y, U, idx)
        out.append(jax.flatten_util.ravel_pytree(p)[0])
    w = jax.flatten_util.ravel_pytree(params)[0]
    np.testing.assert_allclose(np.asarray(out[1] - out[0]), np.asarray(-lr * wd * w),
                               rtol=1e-9, atol=1e-14)


def test_section_loss_is_the_mean_squared_error_of_the_sections() -> None:
    m = _fitted()
    d = _linear_record(100)
    params, static = eqx.partition(m.core, eqx.is_inexact_array)
    Y, U = m._norm_y(d.y), m._norm_u(d.u)
    got = float(section_loss(params, static, jnp.asarray(Y), jnp.asarray(U), jnp.array([4, 50]),
                             10, 1.0))
    want = []
    for s in (4, 50):
        z = m.core.encode(jnp.asarray(U[s - 4:s]), jnp.asarray(Y[s - 4:s]))
        _, yh = m.core.simulate(z, jnp.asarray(U[s:s + 10]), 1.0)
        want.append(np.mean((np.asarray(yh) - Y[s:s + 10]) ** 2))
    assert got == pytest.approx(np.mean(want), rel=1e-12)


def test_save_load_round_trip_and_export(tmp_path) -> None:
    m = _fitted()
    d = _linear_record(120, seed=2)
    back = nlid.load(m.save(tmp_path / "m.nlid"))
    assert type(back) is nlid.EncoderStateSpace
    np.testing.assert_array_equal(m.simulate(d).y, back.simulate(d).y)
    np.testing.assert_array_equal(m.process_noise, back.process_noise)
    path = m.export_python(tmp_path / "m_export.py")  # checked against JAX when written
    import importlib.util

    spec = importlib.util.spec_from_file_location("m_export", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    np.testing.assert_allclose(mod.encoder_fcn(d.u[:4], d.y[:4]), m.encode(d)[0], rtol=1e-12,
                               atol=1e-12)


@SHORT
@pytest.mark.slow
def test_determinism_from_key() -> None:
    d = _linear_record(150)
    kw = dict(encoder_lags=3, horizon=8, epochs=3, batch_size=16, **SMALL)
    a = nlid.nlssest_io(d, 2, key=5, **kw)
    b = nlid.nlssest_io(d, 2, key=5, **kw)
    c = nlid.nlssest_io(d, 2, key=6, **kw)
    assert a.training_history == b.training_history
    assert a.training_history != c.training_history


@pytest.mark.slow
@SHORT
def test_multi_start_chooses_the_lowest_validation_error() -> None:
    d = _linear_record(150)
    m = nlid.nlssest_io(d, 2, key=1, encoder_lags=3, horizon=8, epochs=3, batch_size=16,
                        n_starts=3, **SMALL)
    costs = [s.validation_cost for s in m.report.starts]
    assert m.report.best_start == int(np.argmin(costs)) and len(costs) == 3


@SHORT
@pytest.mark.slow
def test_continuous_time_euler_equals_the_discrete_model() -> None:
    d = _linear_record(150)
    kw = dict(encoder_lags=3, horizon=8, epochs=2, batch_size=16, **SMALL)
    a = nlid.nlssest_io(d, 2, key=2, **kw)
    b = nlid.nlssest_io(d, 2, key=2, continuous=True, method="euler", **kw)
    np.testing.assert_allclose(a.simulate(d).y, b.simulate(d).y, rtol=1e-9, atol=1e-12)


def test_rk4_step_of_a_linear_field_is_its_taylor_polynomial() -> None:
    # an untrained core has a zero state-network output and B = 0: the field is A x
    core = init_core(2, 1, 1, 2, 2, 0, state_network=nlid.MLP([4]),
                     output_network=nlid.MLP([4]), encoder_network=nlid.MLP([4]),
                     integrator=False, increment_scale=1.0, continuous=True, method="rk4",
                     substeps=2, time_scale=3.0)
    A = jnp.array([[-0.5, 1.0], [-1.0, -0.2]])
    core = eqx.tree_at(lambda c: c.A, core, A)
    x = jnp.array([0.3, -0.7])
    M = 0.5 * 1.5 / 3.0 * np.asarray(A)  # dt = 1.5, two substeps, tau = 3
    P = sum(np.linalg.matrix_power(M, k) / math.factorial(k) for k in range(5))
    want = np.linalg.matrix_power(P, 2) @ np.asarray(x)
    np.testing.assert_allclose(core.step(x, jnp.zeros(1), 1.5), want, rtol=1e-13)


@pytest.mark.slow
@SHORT
def test_output_integrator_holds_the_output_as_states() -> None:
    d = _linear_record(150)
    m = nlid.nlssest_io(nlid.IOData(np.cumsum(d.y), d.u, 1.0), 2, key=0, encoder_lags=3,
                        horizon=8, epochs=2, batch_size=16, output_integrator=True, **SMALL)
    assert m.nx == 3
    ss = m.state_space()
    x = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(ss.h(x, np.zeros(1)), 0.3 * m.y_std + m.y_mean, rtol=1e-12)


def test_simulate_start_and_state_space() -> None:
    m = _fitted()
    d = _linear_record(60, seed=3)
    sim, xs = m.simulate(d, return_states=True)
    n = m.n_window
    assert np.all(sim.y[:n] == sim.y[n]) and xs[0].shape == (60, 2)
    np.testing.assert_allclose(xs[0][n], m.encode(d)[0], rtol=1e-12)
    # from an explicit state at sample 0 the whole record is simulated
    y0 = m.simulate(d.u[n:], x0=m.encode(d)[0]).y
    np.testing.assert_allclose(y0[: 60 - n], sim.y[n:], rtol=1e-9, atol=1e-12)
    ss = m.state_space()
    assert ss.Q.shape == (2, 2) and np.all(np.linalg.eigvalsh(ss.Q) >= 0)
    f = ss.f(xs[0][n], d.u[n])
    np.testing.assert_allclose(f, xs[0][n + 1], rtol=1e-9, atol=1e-12)


def test_bad_input_names_the_argument() -> None:
    d = _linear_record(60)
    with pytest.raises(ValueError, match="'encoder_lags'.*60"):
        nlid.nlssest_io(d, 2, key=0, encoder_lags=60, **SMALL)
    with pytest.raises(ValueError, match="'horizon' = 58"):
        nlid.nlssest_io(d, 2, key=0, encoder_lags=4, horizon=58, **SMALL)
    with pytest.raises(ValueError, match="'validation_fraction'"):
        nlid.nlssest_io(d, 2, key=0, encoder_lags=4, horizon=50, **SMALL)
    y = d.y.copy()
    y[7] = np.nan
    with pytest.raises(ValueError, match="'data'.*non-finite outputs"):
        nlid.nlssest_io(nlid.IOData(y, d.u, 1.0, missing="keep"), 2, key=0, **SMALL)
    with pytest.raises(TypeError, match="'encoder_lags'"):
        nlid.nlssest_io(d, 2, key=0, encoder_lags=(1, 2, 3), **SMALL)
    with pytest.raises(ValueError, match="'weight_decay'.*-0.1"):
        nlid.nlssest_io(d, 2, key=0, encoder_lags=4, horizon=10, weight_decay=-0.1, **SMALL)
    with pytest.raises(ValueError, match="'x0'"):
        _fitted().simulate(d.u)


def test_k_step_prediction_encodes_the_window_k_samples_back() -> None:
    m = _fitted()
    d = _linear_record(40, seed=4)
    k, t, n = 3, 25, m.n_window
    p = m.predict(d, horizon=k).y
    s = t - k + 1  # the window before sample s holds outputs up to t - k
    short = d[s - n:s + k]
    want = m.simulate(short).y[n + k - 1]
    np.testing.assert_allclose(p[t], want, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(p[: n + k - 1], m.simulate(d).y[: n + k - 1])


@pytest.mark.slow
@SHORT
def test_several_experiments_and_channels() -> None:
    a, b = _linear_record(120, seed=5), _linear_record(90, seed=6)
    two = [nlid.IOData(np.column_stack([d.y, -d.y]), np.column_stack([d.u, d.u ** 2]), 1.0)
           for d in (a, b)]
    data = nlid.merge(*two)
    m = nlid.nlssest_io(data, 2, key=0, encoder_lags=(2, 3), horizon=8, epochs=2,
                        batch_size=16, **SMALL)
    sim = m.simulate(data)
    assert m.nu == 2 and m.ny == 2 and sim.n_experiments == 2
    assert [y.shape for y in sim.ys] == [(120, 2), (90, 2)]
    assert len(m.encode(data)) == 2
