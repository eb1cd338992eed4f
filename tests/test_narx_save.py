"""Saving, loading and NumPy export of nonlinear ARX models (exact round trips, exact Jacobians)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlid
from nlid.core import _serialize as ser


def sin_times(y, u):
    """A custom regressor function at module level (saved by its import path)."""
    return jnp.sin(y) * u


def _data(n: int, seed: int, noise: float = 0.002, name: str = "est") -> nlid.IOData:
    """y(t) = 0.5 y(t-1) − 0.2 y(t-2) + 0.8 u(t-1) + 0.3 u(t-1)² − 0.1 y(t-1)³ + e(t)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.5, 1.5, n)
    e = noise * rng.standard_normal(n)
    y = np.zeros(n)
    for t in range(2, n):
        y[t] = (0.5 * y[t - 1] - 0.2 * y[t - 2] + 0.8 * u[t - 1] + 0.3 * u[t - 1] ** 2
                - 0.1 * y[t - 1] ** 3 + e[t])
    return nlid.IOData(y, u, 0.1, output_names="y", input_names="u", output_units="m",
                       input_units="V", name=name)


def _two_output_data(n: int = 200, seed: int = 3) -> nlid.IOData:
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, (n, 2))
    y = np.zeros((n, 2))
    for t in range(1, n):
        y[t, 0] = 0.6 * y[t - 1, 0] + np.tanh(u[t - 1, 0]) + 0.1 * y[t - 1, 1]
        y[t, 1] = 0.4 * y[t - 1, 1] + 0.5 * u[t - 1, 1] * u[t - 1, 0]
    y += 0.01 * rng.standard_normal(y.shape)
    return nlid.IOData(y, u, 0.5, output_names=["a", "b"], input_names=["p", "q"])


@pytest.fixture(scope="module")
def est():
    return _data(300, 0)


@pytest.fixture(scope="module")
def val():
    return _data(150, 1, noise=0.0, name="val")


@pytest.fixture(scope="module")
def models(est):
    kw = dict(focus="prediction", search="lm", max_iter=2, progress=False)
    wave = nlid.nlarx(est, [nlid.LinearRegressor(["y", "u"], [1, 2]),
                            nlid.PolynomialRegressor("u", [1], 2),
                            nlid.PolynomialRegressor(["y", "u"], [1], 2, absolute=True,
                                                     allow_variable_mix=True)],
                      nlid.WaveletNetwork(4), output_limits=(None, 2.0), name="wave", **kw)
    sig = nlid.nlarx(est, [nlid.LinearRegressor(["y", "u"], [1, 2], absolute=False),
                           nlid.LinearRegressor("u", [0], absolute=True)],
                     nlid.SigmoidNetwork(4), key=3, name="sig", **kw)
    custom = nlid.nlarx(est, [nlid.LinearRegressor(["y", "u"], [1, 2]),
                              nlid.CustomRegressor(["y", "u"], [1], sin_times)],
                        nlid.LinearFcn(), name="custom", **kw)
    d2 = _two_output_data()
    mlp = nlid.nlarx(d2, [nlid.LinearRegressor(["a", "b", "p", "q"], [1])],
                     nlid.MLP([5], activation="tanh"), key=1, name="mlp", **kw)
    return {"wave": wave, "sig": sig, "custom": custom, "mlp": mlp}


def _data_for(name, val):
    return _two_output_data(80, seed=7) if name == "mlp" else val


def _assert_reports_equal(r1, r2) -> None:
    assert type(r1) is type(r2)
    for f in dataclasses.fields(r1):
        a, b = getattr(r1, f.name), getattr(r2, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, f.name
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert a == b and type(a) is type(b), f.name


def _points(m, n=4, seed=0):
    rng = np.random.default_rng(seed)
    return [(rng.normal(size=m.nx), rng.uniform(-1.5, 1.5, m.nu)) for _ in range(n)]


def _assert_same_model(m, m2, data) -> None:
    assert type(m2) is type(m)
    for k in ("Ts", "nx", "nu", "ny", "state_names", "input_names", "output_names",
              "input_units", "output_units", "name", "regressor_names", "max_lag",
              "estimation_start"):
        assert getattr(m2, k) == getattr(m, k), k
    assert [repr(r) for r in m2.regressors] == [repr(r) for r in m.regressors]
    assert repr(m2.output_fcn) == repr(m.output_fcn) and str(m2) == str(m)
    np.testing.assert_array_equal(m2.noise_variance, m.noise_variance)
    _assert_reports_equal(m.report, m2.report)
    for k in m.normalization:
        np.testing.assert_array_equal(m2.normalization[k], m.normalization[k])
    assert (m2.output_limits is None) == (m.output_limits is None)
    if m.output_limits is not None:
        for a, b in zip(m.output_limits, m2.output_limits, strict=True):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(m2.get_theta(), m.get_theta())
    # outputs, bit for bit
    y1, x1 = m.simulate(data, return_states=True)
    y2, x2 = m2.simulate(data, return_states=True)
    np.testing.assert_array_equal(y2.y, y1.y)
    np.testing.assert_array_equal(x2[0], x1[0])
    for k in (1, 10):
        np.testing.assert_array_equal(m2.predict(data, horizon=k).y, m.predict(data, horizon=k).y)
    np.testing.assert_array_equal(m2.regressor_matrix(data), m.regressor_matrix(data))
    s1, s2 = m.state_space(), m2.state_space()
    for k in ("Q", "R", "S"):
        np.testing.assert_array_equal(np.asarray(getattr(s2, k)), np.asarray(getattr(s1, k)))
    assert s2.nx == s1.nx and s2.Ts == s1.Ts and s2.state_names == s1.state_names
    X = np.array([x for x, _ in _points(m)])
    U = np.array([u for _, u in _points(m)])
    for fn in ("f", "h"):  # batched and compiled: eager op-by-op evaluation is slow
        v1 = jax.jit(jax.vmap(getattr(s1, fn)))(X, U)
        v2 = jax.jit(jax.vmap(getattr(s2, fn)))(X, U)
        np.testing.assert_array_equal(np.asarray(v2), np.asarray(v1))


@pytest.mark.parametrize("name", ["wave"] + [pytest.param(n, marks=pytest.mark.slow)
                                             for n in ("sig", "mlp")])
def test_round_trip_is_exact(models, val, tmp_path, name):
    m = models[name]
    path = m.save(tmp_path / f"{name}.nlid")
    m2 = nlid.load(path)
    data = _data_for(name, val)
    _assert_same_model(m, m2, data)
    # the loaded model saves to the same content, and its re-estimation path still works
    meta1, arr1 = m._get_state()
    meta2, arr2 = m2._get_state()
    assert json.dumps(meta1, sort_keys=True) == json.dumps(meta2, sort_keys=True)
    assert sorted(arr1) == sorted(arr2)
    for k in arr1:
        np.testing.assert_array_equal(arr1[k], arr2[k])


def test_wavelet_model_has_scaling_functions_and_wavelets(models):
    p = models["wave"].parameters[0]
    assert np.size(p["a_s"]) + np.size(p["a_w"]) == 4 and np.size(p["a_w"]) > 0


def test_refinement_from_a_loaded_model(models, est, tmp_path):
    m2 = nlid.load(models["sig"].save(tmp_path / "s.nlid"))
    r = nlid.nlarx(est, m2, max_iter=1, search="lm", progress=False)
    assert r.report.iterations <= 1 and np.isfinite(r.report.mse)


def test_unestimated_model_round_trip(tmp_path):
    m = nlid.NonlinearARX([nlid.LinearRegressor(["y", "u"], [1, 3])], nlid.WaveletNetwork(
        "auto", dilation_step=3.0, max_levels=4), output_names="y", input_names="u", Ts=0.25)
    m2 = nlid.load(m.save(tmp_path / "u.nlid"))
    assert m2.parameters is None and m2.report is None and m2.Ts == 0.25
    assert m2.output_fcn.dilation_step == 3.0 and m2.output_fcn.max_levels == 4
    assert m2.state_names == m.state_names and str(m2) == str(m)


def test_custom_regressor_function_needs_permission(models, val, tmp_path):
    m = models["custom"]
    path = m.save(tmp_path / "c.nlid")
    with pytest.raises(PermissionError, match="allow_functions"):
        nlid.load(path)
    with pytest.raises(PermissionError, match="sin_times"):
        nlid.load(path, allow_functions=["some_other_module"])
    m2 = nlid.load(path, allow_functions=[sin_times.__module__])
    assert m2.regressors[1].fn is sin_times
    _assert_same_model(m, m2, val)
    m3 = nlid.load(path, allow_functions=True)
    np.testing.assert_array_equal(m3.predict(val, 1).y, m.predict(val, 1).y)


def test_lambda_custom_regressor_cannot_be_saved(est, tmp_path):
    m = nlid.nlarx(est, [nlid.LinearRegressor("y", [1]),
                         nlid.CustomRegressor("u", [1], lambda u: u**3, name="cube")],
                   nlid.LinearFcn(), progress=False)
    with pytest.raises(ValueError, match="cube.*cannot be saved by reference"):
        m.save(tmp_path / "l.nlid")
    assert not (tmp_path / "l.nlid").exists()


def test_tampered_model_file_is_refused(models, tmp_path):
    path = models["wave"].save(tmp_path / "w.nlid")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["parameters/0/L"] = arrays["parameters/0/L"] * 1.5
    bad = tmp_path / "bad.nlid"
    with open(bad, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ValueError, match="integrity"):
        nlid.load(bad)


# ---------------------------------------------------------------------- export_python
def _import(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _close(a, b, tol=1e-12):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol * max(1.0, float(np.max(np.abs(b)))))


def _export_points(m, data):
    """States along a simulation (where the model works) and random states (incl. clipping)."""
    _, X = m.simulate(data, x0="zero", return_states=True)
    U = data.us[0]
    idx = np.linspace(m.max_lag, U.shape[0] - 1, 5).astype(int)
    return [(X[0][i], U[i]) for i in idx] + _points(m, 3, seed=1)


@pytest.mark.parametrize("name,weights", [("wave", "embed"), ("sig", "npz"), ("mlp", "embed")])
def test_export_reproduces_outputs_and_jacobians(models, val, tmp_path, name, weights):
    m = models[name]
    path = m.export_python(tmp_path / f"narx_{name}.py", weights=weights)
    assert (tmp_path / f"narx_{name}.npz").exists() == (weights == "npz")
    mod = _import(path, f"narx_{name}_export")
    ss = m.state_space()
    assert (mod.NX, mod.NU, mod.NY, mod.TS) == (m.nx, m.nu, m.ny, m.Ts)
    assert list(mod.STATE_NAMES) == m.state_names
    assert list(mod.REGRESSOR_NAMES) == m.regressor_names
    for k, attr in (("Q", "PROCESS_NOISE"), ("R", "MEASUREMENT_NOISE"), ("S", "CROSS_COVARIANCE")):
        np.testing.assert_array_equal(getattr(mod, attr), np.asarray(getattr(ss, k)))
    jf = jax.jit(jax.jacfwd(ss.f, argnums=(0, 1)))
    jh = jax.jit(jax.jacfwd(ss.h, argnums=(0, 1)))
    f, h, reg = jax.jit(ss.f), jax.jit(ss.h), jax.jit(m.regressor_set.regressors)
    data = _data_for(name, val)
    for x, u in _export_points(m, data):
        _close(mod.state_fcn(x, u), f(x, u))
        _close(mod.measurement_fcn(x, u), h(x, u))
        _close(mod.regressors(x, u), reg(x, u))
        A, B = mod.state_jacobian(x, u)
        Aj, Bj = jf(jnp.asarray(x), jnp.asarray(u))
        _close(A, Aj)
        _close(B, Bj)
        C, D = mod.measurement_jacobian(x, u)
        Cj, Dj = jh(jnp.asarray(x), jnp.asarray(u))
        _close(C, Cj)
        _close(D, Dj)
        # pure functions: same answer on a second call, weights read-only
        np.testing.assert_array_equal(mod.state_fcn(x, u), mod.state_fcn(x, u))
    assert all(not a.flags.writeable for a in mod._P.values())
    # a free-run simulation with the module reproduces the model's
    rs = m.regressor_set
    y, u = data.ys[0], data.us[0]
    D = m.max_lag
    x = rs.state_from_past(y[:D], u[:D])
    Y = []
    for t in range(D, y.shape[0]):
        Y.append(mod.measurement_fcn(x, u[t]))
        x = mod.state_fcn(x, u[t])
    _close(np.array(Y), m.simulate(data).y[D:])


def test_export_clip_derivative_matches_jax(models, tmp_path):
    m = models["wave"]  # output_limits (None, 2): the clip is active for large outputs
    mod = _import(m.export_python(tmp_path / "narx_clip.py"), "narx_clip_export")
    ss = m.state_space()
    rng = np.random.default_rng(5)
    X, U = 2.0 * rng.normal(size=(30, m.nx)), rng.uniform(-1.5, 1.5, (30, m.nu))
    H = np.asarray(jax.jit(jax.vmap(ss.h))(X, U))[:, 0]
    Cj = np.asarray(jax.jit(jax.vmap(jax.jacfwd(ss.h)))(X, U))
    hits = 0
    for x, u, h, c in zip(X, U, H, Cj, strict=True):
        C, _ = mod.measurement_jacobian(x, u)
        if h == 2.0:
            hits += 1
            np.testing.assert_array_equal(C, 0.0)
        _close(mod.measurement_fcn(x, u), [h])
        _close(C, c)
    assert 0 < hits < 30


def test_export_imports_without_jax(models, tmp_path):
    m = models["wave"]
    m.export_python(tmp_path / "narx_nojax.py", weights="npz")
    x, u = _points(m, 1, seed=2)[0]
    script = (
        "import sys, json; sys.modules['jax'] = None; sys.modules['nlid'] = None\n"
        f"sys.path.insert(0, {str(tmp_path)!r})\n"
        "import narx_nojax as mod\n"
        f"x, u = {x.tolist()!r}, {u.tolist()!r}\n"
        "A, B = mod.state_jacobian(x, u)\n"
        "print(json.dumps({'f': mod.state_fcn(x, u).tolist(), 'h': mod.measurement_fcn(x, u)"
        ".tolist(), 'A': A.tolist(), 'jax': 'jax' in sys.modules and sys.modules['jax'] is not "
        "None}))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["jax"] is False
    ss = m.state_space()
    _close(res["f"], jax.jit(ss.f)(x, u))
    _close(res["h"], jax.jit(ss.h)(x, u))
    _close(res["A"], jax.jit(jax.jacfwd(ss.f))(jnp.asarray(x), jnp.asarray(u)))


def test_export_refusals(models, tmp_path):
    with pytest.raises(TypeError, match="CustomRegressor 'sin_times'"):
        models["custom"].export_python(tmp_path / "c.py")
    with pytest.raises(ValueError, match="'weights'"):
        models["wave"].export_python(tmp_path / "w.py", weights="pickle")
    static = nlid.NonlinearARX([nlid.LinearRegressor("u", [0])], nlid.LinearFcn(),
                               output_names="y", input_names="u")
    with pytest.raises(ValueError, match="no parameters"):
        static.export_python(tmp_path / "s.py")


def test_all_narx_parts_are_registered():
    for cls in (nlid.NonlinearARX, nlid.LinearRegressor, nlid.PolynomialRegressor,
                nlid.CustomRegressor, nlid.WaveletNetwork, nlid.SigmoidNetwork, nlid.LinearFcn):
        assert ser._REGISTRY[cls.__name__] is cls
    from nlid.blocks._mapping import NetworkFcn

    assert ser._REGISTRY["NetworkFcn"] is NetworkFcn


def test_time_series_model_with_cubic_lag_mix(est, tmp_path):
    ts = nlid.IOData(est.y, None, est.Ts, output_names="y")
    m = nlid.nlarx(ts, [nlid.LinearRegressor("y", [1, 2]),
                        nlid.PolynomialRegressor("y", [1, 2], 3, allow_lag_mix=True)],
                   nlid.LinearFcn(), progress=False)
    assert m.nu == 0 and "y(t-1)^2*y(t-2)" in m.regressor_names
    m2 = nlid.load(m.save(tmp_path / "ts.nlid"))
    np.testing.assert_array_equal(m2.predict(ts, 10).y, m.predict(ts, 10).y)
    mod = _import(m.export_python(tmp_path / "narx_ts.py"), "narx_ts_export")
    ss = m.state_space()
    jf = jax.jit(jax.jacfwd(ss.f))
    for x, _ in _points(m, 3, seed=4):
        _close(mod.state_fcn(x, []), jax.jit(ss.f)(x, np.zeros(0)))
        _close(mod.state_jacobian(x, [])[0], jf(jnp.asarray(x), jnp.zeros(0)))
        assert mod.state_jacobian(x, [])[1].shape == (2, 0)


def test_state_space_form_saves_exactly(tmp_path):
    rng = np.random.default_rng(4)
    u = rng.normal(size=300)
    y = np.zeros(300)
    for k in range(2, 300):
        y[k] = 0.7 * y[k - 1] + 0.5 * u[k - 1] + 0.1 * np.tanh(y[k - 1])
    d = nlid.IOData(y + 0.01 * rng.normal(size=300), u, 0.1, output_names="y",
                    input_names="u")
    m = nlid.nlarx(d, [nlid.LinearRegressor(["y", "u"], [1, 2])], nlid.SigmoidNetwork(2),
                   max_iter=3, progress=False)
    ss = m.state_space(P0=np.eye(m.nx))
    ss.save(tmp_path / "ss.nlid")
    ss2 = nlid.load(tmp_path / "ss.nlid")
    x, uu = jnp.asarray(rng.normal(size=ss.nx)), jnp.ones(1)
    np.testing.assert_array_equal(ss.f(x, uu), ss2.f(x, uu))
    np.testing.assert_array_equal(ss.h(x, uu), ss2.h(x, uu))
    for k in ("Q", "R", "S", "P0"):
        np.testing.assert_array_equal(getattr(ss, k), getattr(ss2, k))
