"""The filter contract: the EKF, UKF and particle filter satisfy the protocols of
``nlid.filters._protocols``, and the runner and smoother use nothing but those protocols."""

import ast
import inspect
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import nlid
from nlid.filters import _common, _kalman, _particle, _protocols, _runner, _scan
from nlid.filters._protocols import CorrectionInfo, FilterCore, OnlineFilter

FILTERS_DIR = Path(_runner.__file__).parent


def linear_form() -> nlid.StateSpaceForm:
    """A small linear-Gaussian model: 2 states, 1 input, 1 output."""
    A = jnp.array([[0.9, 0.1], [0.0, 0.8]])
    B = jnp.array([0.0, 1.0])
    C = jnp.array([[1.0, 0.0]])

    def f(x, u):
        return A @ x + B * u[0]

    def h(x, u):
        return C @ x

    return nlid.StateSpaceForm(f=f, h=h, nx=2, nu=1, Q=1e-2 * np.eye(2), R=[[1e-1]], Ts=1.0,
                               x0=[0.0, 0.0], P0=np.eye(2))


@pytest.fixture(scope="module", params=["ekf", "ukf", "pf"])
def filt(request):
    opts = {"n_particles": 200, "key": 0} if request.param == "pf" else {}
    return nlid.estimator(linear_form(), kind=request.param, **opts)


def test_classes():
    ss = linear_form()
    assert isinstance(nlid.estimator(ss, "ekf"), nlid.ExtendedKalmanFilter)
    assert isinstance(nlid.estimator(ss, "ukf"), nlid.UnscentedKalmanFilter)
    assert isinstance(nlid.estimator(ss, "pf", n_particles=50), nlid.ParticleFilter)


def test_online_filter_protocol(filt):
    assert isinstance(filt, OnlineFilter)
    for name in ("predict", "correct", "step", "residual", "clone", "measurement_model"):
        assert callable(getattr(filt, name)), name
    assert filt.nx == 2 and filt.nu == 1 and filt.ny == 1
    assert filt.state.shape == (2,) and filt.covariance.shape == (2, 2)
    assert filt.S is None
    assert isinstance(filt.clone(), OnlineFilter)


def test_filter_core_protocol(filt):
    core = filt.core
    assert isinstance(core, FilterCore)
    assert core.kind == filt.core.kind in ("ekf", "ukf", "pf")
    assert isinstance(core.correlated, bool) and isinstance(core.has_output, bool)
    hash(core)  # a compile-cache key
    x, P = core.moments(filt.core_state)
    np.testing.assert_allclose(np.asarray(x), filt.state)
    np.testing.assert_allclose(np.asarray(P), filt.covariance, atol=1e-12)


def test_core_functions_follow_the_contract(filt):
    """Pure predict/correct/output with the documented shapes; the state keeps its structure."""
    import jax

    core, params, st = filt.core, filt.core_params, filt.core_state
    u, y = jnp.array([0.5]), jnp.array([0.2])
    meas, mnoise = filt.measurement_model(None)
    assert meas.ny == 1
    st_c, info = core.correct(params, st, y, u, (), meas, mnoise)
    assert isinstance(info, CorrectionInfo)
    assert info.loglik.shape == () and int(info.status) == _common.STATUS_OK
    st_p, cross, status = core.predict(params, st_c, u, (), y, jnp.zeros(()))
    assert cross.shape == (2, 2) and int(status) == _common.STATUS_OK
    assert jax.tree_util.tree_structure(st_p) == jax.tree_util.tree_structure(st)
    for a, b in zip(jax.tree_util.tree_leaves(st_p), jax.tree_util.tree_leaves(st), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert core.output(params, st_p, u, ()).shape == (1,)
    # The core is pure: the object's estimate is unchanged by calling it.
    x, _ = core.moments(filt.core_state)
    np.testing.assert_array_equal(np.asarray(x), filt.state)


def test_core_state_matches_online_object(filt):
    """The runner starts from core_state: its first predicted state is the object's estimate."""
    f2 = filt.clone()
    f2.predict([0.3])
    res = nlid.run_filter(f2, (np.array([[0.1], [0.2]]), np.array([[0.3], [0.1]])))
    np.testing.assert_allclose(res.predicted_states[0], f2.state)


def test_noise_change_keeps_the_core(filt):
    """Q is part of core_params (traced), not of the core: a new Q does not make a new core."""
    if isinstance(filt, nlid.ParticleFilter):
        pytest.skip("the particle filter's noise is fixed at construction")
    f2 = filt.clone()
    core, cache = f2.core, dict(_common._JIT_CACHE)
    f2.Q = 2e-2 * np.eye(2)
    assert f2.core is core
    np.testing.assert_allclose(np.asarray(f2.core_params.snoise.Q), 2e-2 * np.eye(2))
    nlid.run_filter(filt, (np.zeros((3, 1)), np.zeros((3, 1))))
    nlid.run_filter(f2, (np.zeros((3, 1)), np.zeros((3, 1))))
    assert len(_common._JIT_CACHE) - len(cache) <= 1  # at most the first run compiled


def test_shared_helpers_live_in_common():
    assert _kalman.cached_jit is _common.cached_jit
    assert _particle.cached_jit is _common.cached_jit
    assert _scan.cached_jit is _common.cached_jit and _scan.zero_info is _common.zero_info
    assert not hasattr(_kalman, "_JIT_CACHE")


def test_protocols_module_imports():
    """_protocols depends on nothing of nlid except (at most) _common."""
    tree = ast.parse(Path(_protocols.__file__).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0 or node.module == "_common", node.module
            if node.level == 0:
                assert node.module.split(".")[0] in ("__future__", "typing", "jax", "numpy")
        elif isinstance(node, ast.Import):
            assert all(a.name.split(".")[0] in ("jax", "numpy") for a in node.names)


def _private_accesses(path: Path) -> list[tuple[int, str]]:
    """``obj._name`` reads (also via getattr) with ``obj`` not ``self``/``cls`` (dunders aside)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                and not node.attr.startswith("__")
                and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"))):
            out.append((node.lineno, ast.unparse(node)))
        # getattr(obj, "_name", ...) is the same read spelled differently.
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id in ("getattr", "hasattr") and len(node.args) >= 2
                and isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str)
                and node.args[1].value.startswith("_")
                and not node.args[1].value.startswith("__")
                and not (isinstance(node.args[0], ast.Name) and node.args[0].id == "self")):
            out.append((node.lineno, f"{ast.unparse(node.args[0])}.{node.args[1].value}"))
    return out


@pytest.mark.parametrize("module", ["_runner.py", "_smoother.py", "_estimator.py",
                                    "_protocols.py"])
def test_runner_reads_no_private_attributes(module):
    assert _private_accesses(FILTERS_DIR / module) == []


def _filter_private_members() -> dict[str, set[str]]:
    """Private attributes and methods of the filter objects, per defining module."""
    members: dict[str, set[str]] = {}
    for mod, classes in ((_kalman, (_kalman._KalmanFilter, nlid.ExtendedKalmanFilter,
                                    nlid.UnscentedKalmanFilter)),
                         (_particle, (nlid.ParticleFilter,))):
        names = members.setdefault(Path(mod.__file__).name, set())
        for cls in classes:
            names |= {n for n in vars(cls) if n.startswith("_") and not n.startswith("__")}
            for node in ast.walk(ast.parse(inspect.getsource(cls))):
                if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                        and node.value.id == "self" and node.attr.startswith("_")
                        and not node.attr.startswith("__")):
                    names.add(node.attr)
    return members


def test_no_module_reads_a_filter_objects_private_attributes():
    """Outside the module that defines a filter class, none of its private members is read."""
    members = _filter_private_members()
    assert {"_core", "_st", "_params_", "_S"} <= members["_kalman.py"] | members["_particle.py"]
    for path in sorted(FILTERS_DIR.glob("*.py")):
        foreign = set().union(*(v for k, v in members.items() if k != path.name))
        hits = [(line, expr) for line, expr in _private_accesses(path)
                if expr.rsplit(".", 1)[1] in foreign]
        assert hits == [], f"{path.name}: {hits}"
