"""One contract for every model family (in the spirit of scikit-learn's estimator checks).

Each family below is fitted (briefly) on a small record and then run through the same checks:
saving and loading is bit-exact, a tampered file is refused, the NumPy export equals the model to
1e-12 in a process where JAX and nlid cannot be imported, ``state_space()`` has consistent shapes
and the one vocabulary of noise keywords, and ``simulate`` / ``predict`` / ``compare`` return
records of the model's shape.
"""

from __future__ import annotations

import functools
import inspect
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import pytest

import nlid


def damped(t, x, u, p, args):
    """A damped nonlinear oscillator in plain arithmetic (runs on JAX and on NumPy arrays)."""
    dx = [x[1], -p["k"] * x[0] - p["c"] * x[1] - 0.2 * x[0] ** 3 + u[0]]
    return dx, [x[0]]


def _record(N: int = 160, seed: int = 0) -> nlid.IOData:
    """A mildly nonlinear single-input, single-output record."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, N)
    y = np.zeros(N)
    for k in range(2, N):
        y[k] = 1.2 * y[k - 1] - 0.5 * y[k - 2] + 0.4 * u[k - 1] + 0.2 * np.tanh(u[k - 1]) ** 2
    y = y + 0.01 * rng.normal(size=N)
    return nlid.IOData(y, u, 0.1, output_names=["y"], input_names=["u"], name="record")


def _lagged_record() -> nlid.IOData:
    d = _record()
    return nlid.lagged_states(d, 1, 1)


@functools.lru_cache(maxsize=1)
def _fitted() -> dict[str, tuple[object, nlid.IOData]]:
    d = _record()
    names = ["y", "u"]
    narx = nlid.nlarx(d, [nlid.LinearRegressor(names, [1, 2])], nlid.SigmoidNetwork(2),
                      max_iter=2, progress=False, name="narx")
    hw = nlid.nlhw(d, (2, 2, 1), nlid.PiecewiseLinear(3), nlid.PiecewiseLinear(3), max_iter=2,
                   progress=False, name="hw")
    oe = nlid.oe(d, (2, 2, 1), name="oe")
    wh = nlid.nlwh(d, (2, 2, 1), nlid.PiecewiseLinear(3), (1, 1, 0), max_iter=2, progress=False,
                   name="wh")
    xy = _lagged_record()
    nss0 = nlid.NeuralStateSpace(xy.ny - 1, 1, xy.ny, xy.Ts,
                                 state_network=nlid.MLP([4], "tanh"),
                                 output_network=nlid.MLP([2], "sigmoid"), key=1, name="nss",
                                 state_names=xy.output_names[:-1], output_names=xy.output_names,
                                 input_names=xy.input_names)
    nss = nlid.nlssest(xy, nss0, epochs=2, learning_rate=0.01, progress=False)
    P = nlid.Parameter
    grey0 = nlid.GreyBox(damped, 2, 1, 1, [P("k", 1.5, minimum=0.0), P("c", 0.3, minimum=0.0)],
                         solver="rk4", substeps=2, output_names=["y"], input_names=["u"],
                         name="grey")
    grey_data = nlid.IOData(grey0.with_parameters(k=2.0, c=0.5).simulate(d.u, Ts=0.1).y,
                            d.u, 0.1, output_names=["y"], input_names=["u"])
    grey = nlid.predictor_form(nlid.nlgreyest(grey_data, grey0, max_iter=2, progress=False))
    grey.noise_variance = np.array([[0.01]])
    nss_io = nlid.nlssest_io(d, 2, key=0, encoder_lags=3, horizon=10, epochs=3,
                             learning_rate=1e-2, batch_size=32,
                             state_network=nlid.MLP([4]), output_network=nlid.MLP([3]),
                             encoder_network=nlid.MLP([3], "sigmoid"), progress=False,
                             name="nss_io")
    return {"nlarx": (narx, d), "nlhw": (hw, d), "nlwh": (wh, d), "oe": (oe, d),
            "nss": (nss, xy), "greybox": (grey, grey_data), "nss_io": (nss_io, d)}


FAMILIES = ["nlarx", "nlhw", "nlwh", "oe", "nss", "greybox", "nss_io"]


def _ss(model: object, data: nlid.IOData) -> nlid.StateSpaceForm:
    """The model's state-space form with a process noise every family accepts."""
    if isinstance(model, nlid.NonlinearARX):
        return model.state_space()
    return model.state_space(Q=1e-3 * np.eye(model.nx), **(
        {"Ts": 0.1} if isinstance(model, nlid.GreyBox) else {}))


def _export_kw(model: object) -> dict:
    if isinstance(model, nlid.GreyBox):
        return {"method": "rk4", "substeps": 2, "Ts": 0.1}
    if isinstance(model, nlid.HammersteinWiener):
        return {"Q": 1e-3 * np.eye(model.nx)}
    return {}


@pytest.mark.parametrize("family", FAMILIES)
def test_save_load_is_bit_exact(family: str, tmp_path: Path) -> None:
    model, data = _fitted()[family]
    path = model.save(tmp_path / f"{family}.nlid")
    back = nlid.load(path, allow_functions=[__name__])
    assert type(back) is type(model)
    a, b = model.simulate(data), back.simulate(data)
    np.testing.assert_array_equal(np.asarray(a.y), np.asarray(b.y))
    assert back.output_names == model.output_names and back.input_names == model.input_names
    s1, s2 = _ss(model, data), _ss(back, data)
    x = np.linspace(0.1, 0.5, s1.nx)
    u = np.full(s1.nu, 0.3)
    np.testing.assert_array_equal(np.asarray(s1.f(x, u)), np.asarray(s2.f(x, u)))
    np.testing.assert_array_equal(np.asarray(s1.h(x, u)), np.asarray(s2.h(x, u)))


@pytest.mark.parametrize("family", FAMILIES)
def test_tampered_file_is_refused(family: str, tmp_path: Path) -> None:
    model, _ = _fitted()[family]
    path = model.save(tmp_path / f"{family}.nlid")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    # Change the last bit of one stored number (the largest floating-point array: nextafter
    # leaves a bool or an integer as it was), keep the stored digest.
    key = max((k for k in arrays if not k.startswith("__")
               and np.issubdtype(arrays[k].dtype, np.floating)), key=lambda k: arrays[k].size)
    a = arrays[key].copy()
    a.reshape(-1)[0] = np.nextafter(a.reshape(-1)[0], np.inf)
    arrays[key] = a
    bad = tmp_path / "tampered.nlid"
    with open(bad, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ValueError, match="integrity"):
        nlid.load(bad, allow_functions=[__name__])


_RUNNER = r"""
import importlib.util, json, sys
for name in ("jax", "jaxlib", "equinox", "diffrax", "optax", "nlid"):
    sys.modules[name] = None  # importing any of these now raises ImportError
path, points, out = sys.argv[1], sys.argv[2], sys.argv[3]
spec = importlib.util.spec_from_file_location("exported_model", path)
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
res = []
for x, u in json.load(open(points)):
    a, b = mod.state_jacobian(x, u)
    c, d = mod.measurement_jacobian(x, u)
    res.append({"f": mod.state_fcn(x, u).tolist(), "h": mod.measurement_fcn(x, u).tolist(),
                "A": a.tolist(), "B": b.tolist(), "C": c.tolist(), "D": d.tolist()})
json.dump(res, open(out, "w"))
"""


@pytest.mark.parametrize("family", FAMILIES)
def test_export_equals_model_without_jax(family: str, tmp_path: Path) -> None:
    model, data = _fitted()[family]
    path = model.export_python(tmp_path / f"{family}_export.py", **_export_kw(model))
    ss = _ss(model, data)
    rng = np.random.default_rng(3)
    points = [(rng.normal(scale=0.5, size=ss.nx).tolist(), rng.normal(size=ss.nu).tolist())
              for _ in range(3)]
    (tmp_path / "points.json").write_text(json.dumps(points))
    (tmp_path / "runner.py").write_text(_RUNNER)
    out = tmp_path / "out.json"
    subprocess.run([sys.executable, str(tmp_path / "runner.py"), str(path),
                    str(tmp_path / "points.json"), str(out)], check=True, timeout=120)
    got = json.loads(out.read_text())
    jac_f = jax.jacfwd(ss.f, argnums=(0, 1))
    jac_h = jax.jacfwd(ss.h, argnums=(0, 1))
    for (x, u), g in zip(points, got, strict=True):
        x, u = np.asarray(x), np.asarray(u)
        A, B = jac_f(x, u)
        C, D = jac_h(x, u)
        want = {"f": ss.f(x, u), "h": ss.h(x, u), "A": A, "B": B, "C": C, "D": D}
        for k, w in want.items():
            w = np.asarray(w)
            np.testing.assert_allclose(np.asarray(g[k]).reshape(w.shape), w, rtol=1e-12,
                                       atol=1e-12 * max(1.0, float(np.max(np.abs(w)))),
                                       err_msg=f"{family}: {k}")


@pytest.mark.parametrize("family", FAMILIES)
def test_state_space_shapes(family: str) -> None:
    model, data = _fitted()[family]
    ss = _ss(model, data)
    assert ss.Q.shape == (ss.nx, ss.nx) and ss.R.shape == (ss.ny, ss.ny)
    assert ss.x0.shape == (ss.nx,) and ss.ny == model.ny and ss.nu == model.nu
    assert ss.S is None or ss.S.shape == (ss.nx, ss.ny)
    x = np.zeros(ss.nx)
    u = np.zeros(ss.nu)
    assert np.asarray(ss.f(x, u)).shape == (ss.nx,)
    assert np.asarray(ss.h(x, u)).shape == (ss.ny,)
    # x0 and P0 are taken by every family and reach the form unchanged.
    x0 = np.linspace(0.0, 0.1, ss.nx)
    P0 = 0.5 * np.eye(ss.nx)
    kw = {} if isinstance(model, nlid.NonlinearARX) else {"Q": 1e-3 * np.eye(model.nx)}
    if isinstance(model, nlid.GreyBox):
        kw["Ts"] = 0.1
    ss2 = model.state_space(x0=x0, P0=P0, **kw)
    np.testing.assert_array_equal(ss2.x0, x0)
    np.testing.assert_array_equal(ss2.P0, P0)


@pytest.mark.parametrize("family", FAMILIES)
def test_simulate_predict_compare_shapes(family: str) -> None:
    model, data = _fitted()[family]
    sim = model.simulate(data)
    assert np.asarray(sim.y).shape == (data.N, model.ny)
    pred = model.predict(data, horizon=3)
    assert np.asarray(pred.y).shape == (data.N, model.ny)
    cmp = nlid.compare(data, model)
    fits = np.asarray(next(iter(cmp.fits.values())))
    assert fits.shape[-1] == model.ny and np.all(np.isfinite(fits))


# --------------------------------------------------------------------------- one vocabulary
_MEANING: dict[str, str] = {
    "Q": "process-noise covariance",
    "R": "measurement-noise covariance",
    "S": "cross-covariance",
    "x0": "initial state",
    "P0": "initial state covariance",
}
_STATE_SPACE: dict[str, Callable[..., object]] = {
    "NonlinearARX": nlid.NonlinearARX.state_space,
    "HammersteinWiener": nlid.HammersteinWiener.state_space,
    "WienerHammerstein": nlid.WienerHammerstein.state_space,
    "PolynomialModel": nlid.PolynomialModel.state_space,
    "NeuralStateSpace": nlid.NeuralStateSpace.state_space,
    "EncoderStateSpace": nlid.EncoderStateSpace.state_space,
    "GreyBox": nlid.GreyBox.state_space,
}


def _documented(fn: Callable[..., object]) -> dict[str, str]:
    """``{argument: its description}`` from the Args section of a docstring."""
    doc = inspect.getdoc(fn) or ""
    args = doc.split("Args:", 1)[1].split("\n\n", 1)[0] if "Args:" in doc else ""
    out: dict[str, str] = {}
    current = None
    for line in args.splitlines():
        stripped = line.strip()
        head, sep, rest = stripped.partition(":")
        if sep and line.startswith("    ") and not line.startswith("     ") and " " not in head:
            current = head
            out[current] = rest.strip()
        elif current:
            out[current] += " " + stripped
    return out


@pytest.mark.parametrize("cls", sorted(_STATE_SPACE))
def test_state_space_keywords_have_one_name_and_meaning(cls: str) -> None:
    fn = _STATE_SPACE[cls]
    params = inspect.signature(fn).parameters
    doc = _documented(fn)
    for name in ("Q", "R", "x0", "P0"):
        assert name in params, f"{cls}.state_space() lacks {name!r}"
        assert params[name].kind is inspect.Parameter.KEYWORD_ONLY, (cls, name)
        assert params[name].default is None, (cls, name)
        assert name in doc, f"{cls}.state_space() does not document {name!r}"
        assert doc[name].startswith(_MEANING[name]), (cls, name, doc[name])
    if "S" in params:
        assert doc["S"].startswith(_MEANING["S"]), (cls, doc["S"])
    # "process_noise" is not a keyword of any state_space(): Q is the process noise.
    assert "process_noise" not in params, cls


def test_vocabulary_check_can_fail() -> None:
    def bad(*, Q=None, R=None, x0=None, P0=None):
        """Form.

        Args:
            Q: the state noise.
            R: measurement-noise covariance.
            x0: initial state.
            P0: initial state covariance.
        """

    assert not _documented(bad)["Q"].startswith(_MEANING["Q"])


def test_old_keyword_names_still_work_with_a_warning() -> None:
    model, data = _fitted()["nlhw"]
    with pytest.warns(DeprecationWarning, match="'process_noise' is now called 'Q'"):
        ss = model.state_space(process_noise=1e-3 * np.eye(model.nx))
    np.testing.assert_array_equal(ss.Q, 1e-3 * np.eye(model.nx))
    with pytest.raises(TypeError, match="unexpected keyword"):
        model.state_space(noise=1.0)


@pytest.mark.parametrize("family", FAMILIES)
def test_repr_is_one_line_and_str_the_display(family: str) -> None:
    m, _ = _fitted()[family]
    r = repr(m)
    assert "\n" not in r and r.startswith(f"{type(m).__name__}(") and r.endswith(")")
    assert f"Ts={m.Ts:g}" in r and repr(m.output_names[0]) in r and f"name={m.name!r}" in r
    s = str(m)
    assert s.count("\n") > 3 and "Status:" in s and s == format(m) and s != r
    if m.report is None:  # the grey box here is a predictor form made after the estimation
        assert "fit=" not in r and "Not estimated" in s
    else:
        assert f"fit=[{np.atleast_1d(m.report.fit_percent)[0]:.1f}" in r
        assert "Estimated using" in s
