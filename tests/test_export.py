"""Standalone NumPy export: same outputs and Jacobians as the JAX model, importable without JAX."""

from __future__ import annotations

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
from nlid.core._export import NumpyModuleWriter

# Runs the generated module with jax, jaxlib, equinox and nlid made unimportable, evaluates it at
# the given points and writes the results as JSON.
_RUNNER = r"""
import importlib.util, json, sys
for name in ("jax", "jaxlib", "equinox", "diffrax", "optax", "nlid"):
    sys.modules[name] = None  # any import of these now raises ImportError
path, points, out = sys.argv[1], sys.argv[2], sys.argv[3]
spec = importlib.util.spec_from_file_location("exported_model", path)
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
import numpy as np
res = []
for x, u in json.load(open(points)):
    a, b = mod.state_jacobian(x, u)
    c, d = mod.measurement_jacobian(x, u)
    res.append({"f": mod.state_fcn(x, u).tolist(), "h": mod.measurement_fcn(x, u).tolist(),
                "A": a.tolist(), "B": b.tolist(), "C": c.tolist(), "D": d.tolist(),
                "H": mod.output_fcn(x, u).tolist()})
loaded = [m for m in ("jax", "jaxlib", "nlid") if sys.modules.get(m) is not None]
json.dump({"res": res, "loaded": loaded, "NX": mod.NX, "NY": mod.NY, "TS": mod.TS}, open(out, "w"))
"""


def _run_without_jax(module: Path, points: list, tmp_path: Path) -> dict:
    pts = tmp_path / "points.json"
    pts.write_text(json.dumps(points))
    out = tmp_path / "out.json"
    runner = tmp_path / "runner.py"
    runner.write_text(_RUNNER)
    proc = subprocess.run([sys.executable, str(runner), str(module), str(pts), str(out)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(out.read_text())


def _reference(model: nlid.NeuralStateSpace, xs, us, Ts=None) -> dict:
    """JAX values and Jacobians at every point (one compiled, vmapped evaluation)."""
    f = model.transition(Ts)
    h = model.measurement()

    def one(x, u):
        A, B = jax.jacfwd(f, argnums=(0, 1))(x, u)
        C, D = jax.jacfwd(h, argnums=(0, 1))(x, u)
        y = h(x, u)
        return {"f": f(x, u), "h": y, "A": A, "B": B, "C": C, "D": D, "H": y[model.nx:]}

    out = jax.jit(jax.vmap(one))(jnp.asarray(xs), jnp.asarray(us))
    return {k: np.asarray(v) for k, v in out.items()}


@functools.lru_cache(maxsize=1)
def _models() -> dict[str, tuple[nlid.NeuralStateSpace, float | None]]:
    seed = nlid.NeuralStateSpace(
        14, 1, 15, 0.01, state_network=nlid.MLP([14], "sigmoid"),
        output_network=nlid.MLP([1], "sigmoid", weights_init="ones"), key=5)
    plain = nlid.NeuralStateSpace(3, 2, 3, 0.1, state_network=nlid.MLP([6, 5], "tanh"), key=1,
                                  residual=False)
    feed = nlid.NeuralStateSpace(3, 2, 5, 0.1, state_network=nlid.MLP([4], "elu"),
                                 output_network=nlid.MLP([3], "softplus"), feedthrough=True,
                                 key=2)
    ct = nlid.NeuralStateSpace(3, 1, 4, 0.0, state_network=nlid.MLP([5], "swish"),
                               output_network=nlid.MLP([2], "relu"), key=3, steps_per_sample=3)
    ct8 = nlid.NeuralStateSpace(2, 1, 2, 0.0, state_network=nlid.MLP([4], "tanh"), key=4,
                                ode_solver="dopri8", steps_per_sample=1)
    return {"seed": (seed, None), "plain": (plain, None), "feedthrough": (feed, None),
            "ct_tsit5": (ct, 0.2), "ct_dopri8": (ct8, 0.5)}


@pytest.mark.parametrize(("which", "weights"), [
    pytest.param("seed", "embed", marks=pytest.mark.slow), ("feedthrough", "npz"),
    pytest.param("ct_tsit5", "embed", marks=pytest.mark.slow),
    pytest.param("seed", "npz", marks=pytest.mark.slow),
    pytest.param("plain", "embed", marks=pytest.mark.slow),
    pytest.param("ct_dopri8", "npz", marks=pytest.mark.slow),
])
def test_export_matches_jax_without_jax(which, weights, tmp_path):
    model, Ts = _models()[which]
    # Some process noise so the constant is exported too.
    model.process_noise = 0.01 * np.eye(model.nx)
    path = model.export_python(tmp_path / f"nss_{which}.py", weights=weights, Ts=Ts)
    assert path.exists()
    assert (tmp_path / f"nss_{which}.npz").exists() == (weights == "npz")
    text = path.read_text()
    assert "import jax" not in text and "nlid" not in text.split('"""', 2)[2]
    rng = np.random.default_rng(0)
    points = [(rng.normal(size=model.nx).tolist(), rng.normal(size=model.nu).tolist())
              for _ in range(4)]
    got = _run_without_jax(path, points, tmp_path)
    assert got["loaded"] == []
    assert got["NX"] == model.nx and got["NY"] == model.ny
    ref = _reference(model, [p[0] for p in points], [p[1] for p in points], Ts)
    for i, r in enumerate(got["res"]):
        for k in ("f", "h", "A", "B", "C", "D", "H"):
            np.testing.assert_allclose(np.asarray(r[k]).reshape(ref[k][i].shape), ref[k][i],
                                       rtol=0, atol=1e-12, err_msg=k)


def test_exported_module_is_pure_and_checks_shapes(tmp_path):
    model, _ = _models()["seed"]
    path = model.export_python(tmp_path / "seedfun.py")
    import importlib.util

    spec = importlib.util.spec_from_file_location("seedfun", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    x, u = np.linspace(-1, 1, 14), np.array([0.3])
    y1 = mod.state_fcn(x, u)
    mod.measurement_fcn(x + 1, u)
    np.testing.assert_array_equal(mod.state_fcn(x, u), y1)  # no state kept between calls
    with pytest.raises(ValueError, match="x must have 14"):
        mod.state_fcn(np.zeros(3), u)
    with pytest.raises(ValueError):  # weights are read-only
        mod._P["state_W0"][0, 0] = 1.0
    np.testing.assert_allclose(mod.MEASUREMENT_NOISE, model.noise_variance)
    assert mod.OUTPUT_NAMES == tuple(model.output_names)


def test_export_bad_input(tmp_path):
    model, _ = _models()["seed"]
    with pytest.raises(ValueError, match=r"\.py"):
        model.export_python(tmp_path / "x.txt")
    with pytest.raises(ValueError, match="module name"):
        model.export_python(tmp_path / "1bad.py")
    with pytest.raises(ValueError, match="weights"):
        model.export_python(tmp_path / "ok.py", weights="pickle")
    ct, _ = _models()["ct_tsit5"]
    with pytest.raises(ValueError, match="Ts"):
        ct.export_python(tmp_path / "ct.py")
    adaptive = nlid.NeuralStateSpace(2, 1, 2, 0.0, state_network=nlid.MLP([3]), key=0,
                                     steps_per_sample=None)
    with pytest.raises(ValueError, match="adaptive"):
        adaptive.export_python(tmp_path / "ad.py", Ts=0.1)


def test_writer_validates_names_and_values():
    w = NumpyModuleWriter("t")
    with pytest.raises(ValueError, match="identifier"):
        w.add_arrays({"a-b": np.zeros(2)})
    with pytest.raises(ValueError, match="non-finite"):
        w.add_arrays({"a": np.array([np.nan])})
    w.add_arrays({"a": np.ones(2)})
    with pytest.raises(ValueError, match="twice"):
        w.add_arrays({"a": np.ones(2)})
    with pytest.raises(TypeError, match="unsupported"):
        w.add_constant("C", object())
        w.source()
