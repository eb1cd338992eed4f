"""Saving, loading and NumPy export of linear (ARX/OE) and Hammerstein-Wiener models."""

from __future__ import annotations

import dataclasses
import functools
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


def _system_data(N: int = 200, seed: int = 0) -> nlid.IOData:
    """A Wiener-Hammerstein-like system: tanh input, 2nd-order linear block, cubic output."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, (N, 1))
    x = np.zeros(2)
    y = np.zeros((N, 1))
    for k in range(N):
        w = np.tanh(2.0 * u[k, 0])
        y[k, 0] = x[0] + 0.3 * x[0] ** 3 + 0.01 * rng.normal()
        x = np.array([0.5 * x[0] + 0.2 * x[1] + w, 0.3 * w - 0.1 * x[0]])
    return nlid.IOData(y, u, 0.1, output_names=["level"], input_names=["pump"],
                       output_units=["m"], input_units=["V"], name="sim")


def _two_input_data(N: int = 200) -> nlid.IOData:
    rng = np.random.default_rng(1)
    u = rng.normal(size=(N, 2))
    y = np.zeros((N, 1))
    for k in range(2, N):
        y[k] = 0.6 * y[k - 1] - 0.1 * y[k - 2] + 0.5 * u[k - 1, 0] - 0.3 * u[k - 2, 1]
    y += 0.01 * rng.normal(size=y.shape)
    return nlid.IOData(y, u, 0.5, output_names=["y"], input_names=["a", "b"])


@functools.lru_cache(maxsize=1)
def _models() -> dict[str, nlid.IdentifiedModel]:
    d, d2 = _system_data(), _two_input_data()
    hw = nlid.nlhw(d, (2, 2, 1), nlid.PiecewiseLinear(5), nlid.Polynomial1D(3), max_iter=4,
                   progress=False, name="hw")
    return {
        "arx": nlid.arx(d2, (2, [2, 2], [1, 1]), name="arx2"),
        "oe": nlid.oe(d, (2, 2, 1), max_iter=5, initial_state="estimate", name="oe"),
        "hw": hw,
    }


def _assert_reports_equal(r1, r2) -> None:
    assert type(r1) is type(r2)
    for f in dataclasses.fields(r1):
        a, b = getattr(r1, f.name), getattr(r2, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, f.name
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        elif isinstance(a, dict):
            assert list(a) == list(b), f.name
            for k in a:
                np.testing.assert_array_equal(a[k], b[k])
        else:
            assert a == b and type(a) is type(b) or (isinstance(a, float) and a == b), f.name


def _assert_same_model(m, m2, data) -> None:
    assert type(m2) is type(m)
    for k in ("Ts", "nx", "nu", "ny", "state_names", "input_names", "output_names",
              "input_units", "output_units", "name"):
        assert getattr(m2, k) == getattr(m, k), k
    np.testing.assert_array_equal(m2.noise_variance, m.noise_variance)
    _assert_reports_equal(m.report, m2.report)
    assert str(m2) == str(m)
    np.testing.assert_array_equal(m2.simulate(data).y, m.simulate(data).y)
    for k in (1, 3):
        np.testing.assert_array_equal(m2.predict(data, k).y, m.predict(data, k).y)
    ss, ss2 = m.state_space(), m2.state_space()
    np.testing.assert_array_equal(ss2.Q, ss.Q)
    np.testing.assert_array_equal(ss2.R, ss.R)
    assert (ss.S is None) == (ss2.S is None)
    if ss.S is not None:
        np.testing.assert_array_equal(ss2.S, ss.S)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x, u = jnp.asarray(rng.normal(size=m.nx)), jnp.asarray(rng.normal(size=m.nu))
        np.testing.assert_array_equal(np.asarray(ss2.f(x, u)), np.asarray(ss.f(x, u)))
        np.testing.assert_array_equal(np.asarray(ss2.h(x, u)), np.asarray(ss.h(x, u)))


@pytest.mark.parametrize("kind", [pytest.param(k, marks=pytest.mark.slow)
                                  for k in ("arx", "oe")] + ["hw"])
def test_round_trip_is_exact(kind, tmp_path):
    m = _models()[kind]
    data = _two_input_data() if kind == "arx" else _system_data()
    path = m.save(tmp_path / f"{kind}.nlid")
    m2 = nlid.load(path)
    _assert_same_model(m, m2, data)
    if kind == "oe":
        np.testing.assert_array_equal(m2.initial_states, m.initial_states)
        np.testing.assert_array_equal(m2.B, m.B)
        np.testing.assert_array_equal(m2.F, m.F)
    if kind == "hw":
        assert m2.process_noise_variance == m.process_noise_variance
        np.testing.assert_array_equal(m2.gauge_fixed, m.gauge_fixed)
        np.testing.assert_array_equal(m2.output_nonlinearity.coefficients,
                                      m.output_nonlinearity.coefficients)
        np.testing.assert_array_equal(m2.input_nonlinearity.breakpoints,
                                      m.input_nonlinearity.breakpoints)
        # saving the loaded model again gives the same file content
        m2.save(tmp_path / "again.nlid")
        with np.load(path) as a, np.load(tmp_path / "again.nlid") as b:
            assert sorted(a.files) == sorted(b.files)
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k])


def _direct_hw(fin, fout) -> nlid.HammersteinWiener:
    lin = nlid.PolynomialModel([1.0], [0.0, 0.8, -0.2], [1.0, -0.5, 0.06], 0.2,
                               input_names=["u"], output_names=["y"])
    return nlid.HammersteinWiener(fin, lin, fout, noise_variance=0.01,
                                  process_noise_variance=0.003, name="direct")


_NONLINEARITIES = {
    "saturation": nlid.Saturation((-0.4, 0.7)),
    "deadzone": nlid.DeadZone((-0.1, 0.2)),
    "unitgain": nlid.UnitGain(),
    "poly": nlid.Polynomial1D(3).initialized(np.linspace(-2.0, 1.0, 50)).with_theta(
        [0.1, 1.2, -0.3, 0.05]),
    "pwl": nlid.PiecewiseLinear(breakpoints=[[-1.0, -0.2, 0.3, 1.5], [-0.8, 0.0, 0.5, 0.9]]),
}


@pytest.mark.parametrize("name", sorted(_NONLINEARITIES))
def test_every_nonlinearity_round_trips(name, tmp_path):
    nl = _NONLINEARITIES[name]
    x = np.linspace(-3.0, 3.0, 41)
    nl2 = nlid.load(nl.save(tmp_path / "nl.nlid"))
    assert type(nl2) is type(nl) and repr(nl2) == repr(nl)
    np.testing.assert_array_equal(nl2(x), nl(x))
    np.testing.assert_array_equal(nl2.theta, nl.theta)
    # uninitialised ones keep their structure
    if name in ("saturation", "deadzone", "pwl", "poly"):
        empty = {"saturation": nlid.Saturation(), "deadzone": nlid.DeadZone(),
                 "pwl": nlid.PiecewiseLinear(7), "poly": nlid.Polynomial1D(4)}[name]
        e2 = nlid.load(empty.save(tmp_path / "e.nlid"))
        assert not e2.is_initialized and e2.n_params == empty.n_params
    # inside a model, as input and as output nonlinearity
    m = _direct_hw(nl, _NONLINEARITIES["pwl"] if name != "pwl" else nlid.UnitGain())
    m2 = nlid.load(m.save(tmp_path / "m.nlid"))
    u = np.sin(np.linspace(0.0, 12.0, 80))[:, None] * 1.5
    np.testing.assert_array_equal(m2.simulate(u).y, m.simulate(u).y)
    assert str(m2) == str(m) and m2.report is None


@pytest.mark.parametrize("fcn", ["sigmoid", "wavelet", "linear", "mlp"])
def test_network_nonlinearity_saves_when_its_function_can(fcn, tmp_path):
    spec = {"sigmoid": nlid.SigmoidNetwork(3), "wavelet": nlid.WaveletNetwork(2),
            "linear": nlid.LinearFcn(), "mlp": nlid.MLP([4], "tanh")}[fcn]
    nl = nlid.NetworkNonlinearity(spec, key=2).initialized(np.linspace(-1.0, 1.0, 64))
    if type(nl.fcn).__name__ not in ser._REGISTRY:  # output function without a file format
        with pytest.raises(TypeError, match="cannot be saved yet"):
            nl.save(tmp_path / "n.nlid")
        return
    nl2 = nlid.load(nl.save(tmp_path / "n.nlid"))
    x = np.linspace(-2.0, 2.0, 17)
    assert type(nl2.fcn) is type(nl.fcn) and repr(nl2) == repr(nl)
    np.testing.assert_array_equal(nl2(x), nl(x))
    np.testing.assert_array_equal(nl2.theta, nl.theta)
    m = _direct_hw(_NONLINEARITIES["saturation"], nl)
    m2 = nlid.load(m.save(tmp_path / "m.nlid"))
    u = np.sin(np.linspace(0.0, 12.0, 80))[:, None]
    np.testing.assert_array_equal(m2.simulate(u).y, m.simulate(u).y)


def test_tampered_and_truncated_hw_files(tmp_path):
    path = _models()["hw"].save(tmp_path / "hw.nlid")
    raw = path.read_bytes()
    (tmp_path / "cut.nlid").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(ValueError, match="not a readable nlid file"):
        nlid.load(tmp_path / "cut.nlid")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["linear/B/0"] = arrays["linear/B/0"] * 1.001
    with open(tmp_path / "tampered.nlid", "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ValueError, match="integrity"):
        nlid.load(tmp_path / "tampered.nlid")


# --------------------------------------------------------------------------- export_python
_RUNNER = r"""
import importlib.util, json, sys
for name in ("jax", "jaxlib", "equinox", "diffrax", "optax", "nlid"):
    sys.modules[name] = None  # importing any of these now raises ImportError
import numpy as np
spec = json.load(open(sys.argv[1]))
out = {}
for key, item in spec.items():
    s = importlib.util.spec_from_file_location("exported_" + key, item["path"])
    mod = importlib.util.module_from_spec(s)
    s.loader.exec_module(mod)
    res = []
    for x, u in item["points"]:
        A, B = mod.state_jacobian(x, u)
        C, D = mod.measurement_jacobian(x, u)
        res.append({"f": mod.state_fcn(x, u).tolist(), "h": mod.measurement_fcn(x, u).tolist(),
                    "A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "D": D.tolist()})
    out[key] = {"res": res, "NX": mod.NX, "TS": mod.TS, "Q": None if mod.PROCESS_NOISE is None
                else mod.PROCESS_NOISE.tolist(), "R": mod.MEASUREMENT_NOISE.tolist()}
out["loaded"] = [m for m in ("jax", "jaxlib", "nlid") if sys.modules.get(m) is not None]
json.dump(out, open(sys.argv[2], "w"))
"""


def _reference(ss: nlid.StateSpaceForm, points) -> list[dict[str, np.ndarray]]:
    """JAX values and forward-mode Jacobians at all points (one compiled, vmapped call)."""
    def one(x, u):
        (A, B), (C, D) = (jax.jacfwd(ss.f, argnums=(0, 1))(x, u),
                          jax.jacfwd(ss.h, argnums=(0, 1))(x, u))
        return {"f": ss.f(x, u), "h": ss.h(x, u), "A": A, "B": B, "C": C, "D": D}

    xs = jnp.asarray([p[0] for p in points])
    us = jnp.asarray([p[1] for p in points])
    res = {k: np.asarray(v) for k, v in jax.jit(jax.vmap(one))(xs, us).items()}
    return [{k: v[i] for k, v in res.items()} for i in range(len(points))]


@pytest.mark.slow
def test_export_python_matches_jax_without_jax(tmp_path):
    models = dict(_models())
    for name in ("saturation", "deadzone", "poly"):
        models[f"hw_{name}"] = _direct_hw(_NONLINEARITIES[name], _NONLINEARITIES["pwl"])
    models["hw_unit"] = _direct_hw(nlid.UnitGain(), _NONLINEARITIES["poly"])
    # networks (the nonlinear-ARX output functions' NumPy forms), two in one module
    grid = np.linspace(-2.0, 2.0, 64)
    nets = {k: nlid.NetworkNonlinearity(f, key=3).initialized(grid, target=np.tanh(grid))
            for k, f in (("sig", nlid.SigmoidNetwork(3)), ("wav", nlid.WaveletNetwork(2)),
                         ("lin", nlid.LinearFcn()), ("mlp", nlid.MLP([4, 3], "tanh")))}
    models["hw_sig_wav"] = _direct_hw(nets["sig"], nets["wav"])
    models["hw_mlp_lin"] = _direct_hw(nets["mlp"], nets["lin"])
    models["hw_mlp_mlp"] = _direct_hw(nets["mlp"], nets["mlp"])
    rng = np.random.default_rng(7)
    spec, refs = {}, {}
    for i, (key, m) in enumerate(models.items()):
        weights = "npz" if i % 2 else "embed"
        path = m.export_python(tmp_path / f"exp_{key}.py", weights=weights)
        # points spread over the nonlinearities' ranges (inside and outside the break points)
        points = [(rng.normal(size=m.nx).tolist(), (1.5 * rng.normal(size=m.nu)).tolist())
                  for _ in range(6)]
        spec[key] = {"path": str(path), "points": points}
        refs[key] = (m, _reference(m.state_space(), points))
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    (tmp_path / "runner.py").write_text(_RUNNER)
    proc = subprocess.run([sys.executable, str(tmp_path / "runner.py"),
                           str(tmp_path / "spec.json"), str(tmp_path / "out.json")],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    got = json.loads((tmp_path / "out.json").read_text())
    assert got.pop("loaded") == []
    for key, (m, ref) in refs.items():
        assert got[key]["NX"] == m.nx and got[key]["TS"] == m.Ts
        np.testing.assert_array_equal(got[key]["R"], m.noise_variance)
        np.testing.assert_allclose(got[key]["Q"], m.state_space().Q, rtol=0, atol=1e-15)
        for r, g in zip(ref, got[key]["res"], strict=True):
            for k in ("f", "h", "A", "B", "C", "D"):
                np.testing.assert_allclose(np.asarray(g[k]), np.asarray(r[k]), rtol=0,
                                           atol=1e-12, err_msg=f"{key} {k}")


class _Custom(nlid.StaticNonlinearity):
    """A user-written nonlinearity: no NumPy form, no file format."""

    n_params = 0
    is_initialized = True
    theta = np.zeros(0)

    def with_theta(self, theta):
        return self

    def initialized(self, signal):
        return self

    def pure_fn(self):
        return lambda theta, x: jnp.sin(x)


def test_export_python_and_save_errors(tmp_path):
    m = _direct_hw(_Custom(), nlid.UnitGain())
    with pytest.raises(TypeError, match="cannot be exported"):
        m.export_python(tmp_path / "custom.py")
    assert not Path(tmp_path / "custom.py").exists()
    with pytest.raises(TypeError, match="cannot be saved"):
        m.save(tmp_path / "custom.nlid")
    with pytest.raises(ValueError, match=r"\.py"):
        _models()["arx"].export_python(tmp_path / "model.txt")


@pytest.mark.slow
def test_state_space_forms_of_linear_and_hw_models_save_exactly(tmp_path):
    rng = np.random.default_rng(3)
    u = rng.normal(size=300)
    y = np.zeros(300)
    for k in range(2, 300):
        y[k] = 0.7 * y[k - 1] + 0.5 * u[k - 1] + 0.1 * np.tanh(y[k - 1])
    d = nlid.IOData(y + 0.01 * rng.normal(size=300), u, 0.1, output_names="y",
                    input_names="u")
    for m in (nlid.arx(d, (2, 2, 1)), nlid.nlhw(d, (2, 2, 1), max_iter=3, progress=False)):
        ss = m.state_space()
        ss.save(tmp_path / "ss.nlid")
        ss2 = nlid.load(tmp_path / "ss.nlid")
        x, uu = jnp.asarray(rng.normal(size=ss.nx)), jnp.ones(1)
        np.testing.assert_array_equal(ss.f(x, uu), ss2.f(x, uu))
        np.testing.assert_array_equal(ss.h(x, uu), ss2.h(x, uu))
        np.testing.assert_array_equal(ss.Q, ss2.Q)
        np.testing.assert_array_equal(ss.R, ss2.R)
