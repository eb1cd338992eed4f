"""Saving and loading neural state-space models and their StateSpaceForm (exact round trips)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlid


def _data(N: int = 80, Ts: float = 0.1) -> nlid.IOData:
    """Two measured states of a damped oscillator and one extra output (their product)."""
    rng = np.random.default_rng(0)
    u = rng.uniform(-1.0, 1.0, (N, 1))
    x = np.zeros((N, 2))
    for k in range(N - 1):
        x[k + 1] = [x[k, 0] + 0.1 * x[k, 1], 0.95 * x[k, 1] - 0.1 * np.sin(x[k, 0]) + 0.1 * u[k, 0]]
    y = np.column_stack([x, x[:, 0] * x[:, 1]]) + 0.001 * rng.normal(size=(N, 3))
    return nlid.IOData(y, u, Ts, output_names=["pos", "vel", "pv"], input_names=["F"],
                       output_units=["m", "m/s", ""], input_units=["N"], name="osc")


@functools.lru_cache(maxsize=1)
def _models() -> dict[str, nlid.NeuralStateSpace]:
    d = _data()
    disc = nlid.NeuralStateSpace(2, 1, 3, 0.1, state_network=nlid.MLP([6], "tanh"),
                                 output_network=nlid.MLP([4], "sigmoid"), key=1,
                                 state_init="random",
                                 state_names=["p", "v"], name="disc")
    # Three epochs from random weights: a model worth saving for the test, not for use (its
    # report says so, and the warning text in report.termination must survive the round trip).
    with pytest.warns(nlid.EstimationWarning, match="far worse than a constant output"):
        trained = nlid.nlssest(d, disc, epochs=3, learning_rate=0.01, window=20, progress=False)
    plain = nlid.NeuralStateSpace(2, 1, Ts=0.1, state_network=nlid.MLP([5, 3], "relu", "he",
                                                                        "ones"),
                                  key=2, residual=False, name="plain")
    feed = nlid.NeuralStateSpace(2, 1, 3, 0.1, state_network=nlid.MLP([4], "swish"),
                                 output_network=nlid.MLP([3], "elu"), feedthrough=True, key=3,
                                 state_init="random")
    cont = nlid.NeuralStateSpace(2, 1, Ts=0, state_network=nlid.MLP([5], "tanh"), key=4,
                                 state_init="random", ode_solver="bosh3", steps_per_sample=3,
                                 input_intersample="foh", name="ct")
    adapt = nlid.NeuralStateSpace(2, 1, Ts=0, state_network=nlid.MLP([4], "softplus"), key=5,
                                  state_init="random", ode_solver="dopri5", steps_per_sample=None,
                                  rtol=1e-5,
                                  atol=1e-7)
    for m in (plain, feed, cont, adapt):
        m.process_noise = np.array([[0.02, 0.001], [0.001, 0.03]])
    return {"trained": trained, "plain": plain, "feed": feed, "cont": cont, "adapt": adapt}


def _assert_reports_equal(r1, r2) -> None:
    if r1 is None:
        assert r2 is None
        return
    for f in dataclasses.fields(r1):
        a, b = getattr(r1, f.name), getattr(r2, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, f.name
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert a == b and type(a) is type(b), f.name


def _assert_same(m, m2, data) -> None:
    assert type(m2) is type(m)
    for k in ("Ts", "nx", "nu", "ny", "state_names", "input_names", "output_names",
              "input_units", "output_units", "name", "training_history", "n_params",
              "continuous", "residual"):
        assert getattr(m2, k) == getattr(m, k), k
    np.testing.assert_array_equal(m2.noise_variance, m.noise_variance)
    np.testing.assert_array_equal(m2.process_noise, m.process_noise)
    _assert_reports_equal(m.report, m2.report)
    assert str(m2) == str(m)
    for k, v in m.parameters().items():
        np.testing.assert_array_equal(m2.parameters()[k], v, err_msg=k)
    Ts = 0.1 if m.continuous else None
    s1, x1 = m.simulate(data.us[0], x0=np.array([0.1, -0.2]), return_states=True, Ts=Ts)
    s2, x2 = m2.simulate(data.us[0], x0=np.array([0.1, -0.2]), return_states=True, Ts=Ts)
    np.testing.assert_array_equal(s2.y, s1.y)
    np.testing.assert_array_equal(x2, x1)
    if m.output_names == data.output_names and m.input_names == data.input_names:
        np.testing.assert_array_equal(m2.predict(data, 5).y, m.predict(data, 5).y)
    ss, ss2 = m.state_space(Ts=Ts), m2.state_space(Ts=Ts)
    np.testing.assert_array_equal(ss2.Q, ss.Q)
    np.testing.assert_array_equal(ss2.R, ss.R)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x, u = jnp.asarray(rng.normal(size=m.nx)), jnp.asarray(rng.normal(size=m.nu))
        np.testing.assert_array_equal(np.asarray(ss2.f(x, u)), np.asarray(ss.f(x, u)))
        np.testing.assert_array_equal(np.asarray(ss2.h(x, u)), np.asarray(ss.h(x, u)))


@pytest.mark.parametrize("kind", ["feed"] + [pytest.param(k, marks=pytest.mark.slow)
                                     for k in ("plain", "trained", "cont", "adapt")])
def test_round_trip_is_exact(kind, tmp_path):
    m = _models()[kind]
    path = m.save(tmp_path / f"{kind}.nlid")
    m2 = nlid.load(path)
    _assert_same(m, m2, _data())
    if kind == "trained":
        assert m2.report is not None and m2.training_history["train_loss"]
    # saving the loaded model again writes the same content
    m2.save(tmp_path / "again.nlid")
    with np.load(path) as a, np.load(tmp_path / "again.nlid") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])


@pytest.mark.slow
def test_export_of_loaded_model_is_identical(tmp_path):
    for kind in ("trained", "cont"):
        m = _models()[kind]
        m2 = nlid.load(m.save(tmp_path / "m.nlid"))
        Ts = 0.1 if m.continuous else None
        a = m.export_python(tmp_path / "a.py", Ts=Ts).read_text()
        b = m2.export_python(tmp_path / "b.py", Ts=Ts).read_text()
        assert a == b


def test_model_without_process_noise_and_truncated_file(tmp_path):
    m = nlid.NeuralStateSpace(1, 0, Ts=0.5, state_network=nlid.MLP([3], "tanh"), key=0)
    m2 = nlid.load(m.save(tmp_path / "ts.nlid"))
    assert m2.process_noise is None and m2.nu == 0 and m2.report is None
    np.testing.assert_array_equal(m2.simulate(np.zeros((5, 0)), x0=np.ones(1)).y,
                                  m.simulate(np.zeros((5, 0)), x0=np.ones(1)).y)
    raw = (tmp_path / "ts.nlid").read_bytes()
    (tmp_path / "cut.nlid").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="not a readable nlid file"):
        nlid.load(tmp_path / "cut.nlid")


# --------------------------------------------------------------------------- StateSpaceForm
def _hand_f(x, u):
    return jnp.array([0.9 * x[0] + 0.1 * jnp.tanh(x[1]), 0.8 * x[1] + u[0]])


def _hand_h(x, u):
    return x[:1] ** 2


@pytest.mark.slow
def test_state_space_form_from_model_round_trips(tmp_path):
    m = _models()["trained"]
    ss = m.state_space(R=np.diag([0.01, 0.02, 0.03]), x0=np.array([0.1, 0.2]), P0=np.eye(2))
    ss2 = nlid.load(ss.save(tmp_path / "ss.nlid"))
    assert isinstance(ss2, nlid.StateSpaceForm) and repr(ss2) == repr(ss)
    for k in ("Q", "R", "x0", "P0"):
        np.testing.assert_array_equal(getattr(ss2, k), getattr(ss, k))
    assert ss2.S is None and ss2.Ts == ss.Ts and ss2.nu == ss.nu
    assert list(ss2.state_names) == list(ss.state_names)
    x, u = jnp.array([0.3, -0.1]), jnp.array([0.5])
    np.testing.assert_array_equal(np.asarray(ss2.f(x, u)), np.asarray(ss.f(x, u)))
    np.testing.assert_array_equal(np.asarray(ss2.h(x, u)), np.asarray(ss.h(x, u)))
    A = jax.jacfwd(ss.f)(x, u)
    np.testing.assert_array_equal(np.asarray(jax.jacfwd(ss2.f)(x, u)), np.asarray(A))
    # a form of a continuous-time model, with the integration period
    c = _models()["cont"]
    cs = c.state_space(Ts=0.05)
    cs2 = nlid.load(cs.save(tmp_path / "cs.nlid"))
    assert cs2.Ts == 0.05
    np.testing.assert_array_equal(np.asarray(cs2.f(x, u)), np.asarray(cs.f(x, u)))


def test_hand_written_state_space_form(tmp_path):
    ss = nlid.StateSpaceForm(_hand_f, _hand_h, 2, Q=np.eye(2) * 0.1, R=[[0.5]],
                             S=np.array([[0.01], [0.02]]), Ts=0.2, name="hand")
    path = ss.save(tmp_path / "hand.nlid")
    with pytest.raises(PermissionError, match="allow_functions"):
        nlid.load(path)
    ss2 = nlid.load(path, allow_functions=[__name__])
    assert ss2.f is _hand_f and ss2.h is _hand_h
    np.testing.assert_array_equal(ss2.S, ss.S)
    np.testing.assert_array_equal(ss2.Q, ss.Q)
    assert ss2.Ts == 0.2 and ss2.name == "hand"
    # closures cannot be saved
    k = 0.5
    bad = nlid.StateSpaceForm(lambda x, u: k * x, _hand_h, 2, Q=np.eye(2), R=[[1.0]])
    with pytest.raises(ValueError, match="cannot be saved"):
        bad.save(tmp_path / "bad.nlid")
    # a model-made form whose functions were replaced falls back to saving by reference
    m_ss = _models()["plain"].state_space()
    swapped = dataclasses.replace(m_ss, h=_hand_h, R=np.eye(1))
    with pytest.raises(ValueError, match="cannot be saved"):
        swapped.save(tmp_path / "swapped.nlid")
    requ = dataclasses.replace(m_ss, Q=np.eye(2) * 7.0)  # same f, h: model + new Q
    r2 = nlid.load(requ.save(tmp_path / "requ.nlid"))
    np.testing.assert_array_equal(r2.Q, np.eye(2) * 7.0)
