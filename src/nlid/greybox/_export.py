"""NumPy export of grey-box models (``GreyBox.export_python``).

The written module integrates the model's NumPy twin over one sample period with the fixed steps
of ``state_space()`` and differentiates it by complex steps (exact to rounding for complex-step
safe code), so it reproduces the JAX model and its Jacobians; the writer checks that against
``jax.jacfwd`` before handing the module over.
"""

from __future__ import annotations

import builtins
import dis
import inspect
import math
import string
import textwrap
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ..core._export import CHECK_SOURCE, NumpyModuleWriter, _literal, check_export
from ._simulate import _ADAPTIVE

__all__ = ["export_greybox"]

# ---------------------------------------------------------------------------------------------
# NumPy export helpers
# ---------------------------------------------------------------------------------------------
_CS_STEP = 1e-100  # complex-step size: far below rounding, far above underflow

_STEP_SOURCE = {
    "discrete": """
def _transition(x, u):
    return _call(0.0, x, u)[0]
""",
    "euler": """
def _transition(x, u):
    h = TS / N_SUBSTEPS
    for i in range(N_SUBSTEPS):
        x = x + h * _call(0.0 + i * h, x, u)[0]
    return x
""",
    "rk4": """
def _transition(x, u):
    h = TS / N_SUBSTEPS
    for i in range(N_SUBSTEPS):
        t = 0.0 + i * h
        k1 = _call(t, x, u)[0]
        k2 = _call(t + h / 2, x + h / 2 * k1, u)[0]
        k3 = _call(t + h / 2, x + h / 2 * k2, u)[0]
        k4 = _call(t + h, x + h * k3, u)[0]
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x
""",
}

# With a first-order hold the module's state is the model's state one sample back and the
# input then (see GreyBox.state_space(input_hold="foh")); the input ramps from that input to
# the current one over the interval, at the same sub-step times as the JAX core.
_FOH_SOURCE = {
    "euler": """
def _advance(x, up, u):
    h = TS / N_SUBSTEPS
    for i in range(N_SUBSTEPS):
        t = 0.0 + i * h
        x = x + h * _call(t, x, up + (t / TS) * (u - up))[0]
    return x
""",
    "rk4": """
def _advance(x, up, u):
    h = TS / N_SUBSTEPS

    def ua(t):
        return up + (t / TS) * (u - up)

    for i in range(N_SUBSTEPS):
        t = 0.0 + i * h
        k1 = _call(t, x, ua(t))[0]
        k2 = _call(t + h / 2, x + h / 2 * k1, ua(t + h / 2))[0]
        k3 = _call(t + h / 2, x + h / 2 * k2, ua(t + h / 2))[0]
        k4 = _call(t + h, x + h * k3, ua(t + h))[0]
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x
""",
}

_FOH_TAIL = """
def _transition(z, u):
    return np.concatenate([_advance(z[:NX_MODEL], z[NX_MODEL:], u), u.astype(z.dtype)])


def _measure(z, u):
    return _call(0.0, _advance(z[:NX_MODEL], z[NX_MODEL:], u), u)[1]
"""

_ZOH_MEASURE = """
def _measure(x, u):
    return _call(0.0, x, u)[1]
"""

# The module's source: an f-string for the fixed constants, then a Template whose fields are
# the model function's name (``ode``), the ``args`` literal, the shared input check (``check``)
# and the transition step (``step``).
_GREYBOX_SOURCE = string.Template(f'''
_ode = $ode

PARAMETERS = {{n: _P["p" + str(i)] for i, n in enumerate(PARAMETER_NAMES)}}
ARGS = $args

_CS_STEP = {_CS_STEP!r}

$check

def _call(t, x, u):
    dx, y = _ode(t, x, u, PARAMETERS, ARGS)
    return np.reshape(np.asarray(dx), (NX_MODEL,)), np.reshape(np.asarray(y), (NY,))

$step


def _complex_step(fun, x, u, n_out):
    """(d fun/dx, d fun/du) by complex-step differentiation (exact to rounding)."""
    xc, uc = x.astype(np.complex128), u.astype(np.complex128)
    jx, ju = np.zeros((n_out, NX)), np.zeros((n_out, NU))
    for j in range(NX):
        xj = xc.copy()
        xj[j] += 1j * _CS_STEP
        jx[:, j] = np.imag(fun(xj, uc)) / _CS_STEP
    for j in range(NU):
        uj = uc.copy()
        uj[j] += 1j * _CS_STEP
        ju[:, j] = np.imag(fun(xc, uj)) / _CS_STEP
    return jx, ju


def state_fcn(x, u):
    """State one sample period later, x(k+1) = f(x(k), u(k))."""
    return np.real(_transition(*_check(x, u)))


def state_jacobian(x, u):
    """(A, B) = (df/dx, df/du) at (x, u)."""
    x, u = _check(x, u)
    return _complex_step(_transition, x, u, NX)


def measurement_fcn(x, u):
    """Outputs y = h(x, u)."""
    return np.real(_measure(*_check(x, u)))


def measurement_jacobian(x, u):
    """(C, D) = (dh/dx, dh/du) at (x, u)."""
    x, u = _check(x, u)
    return _complex_step(_measure, x, u, NY)
''')


def _greybox_export_description(scheme: str, fname: str, foh: bool) -> str:
    f = {"discrete": "x(k+1) = F(0, x(k), u(k)) (the discrete-time model function)",
         "euler": "N_SUBSTEPS explicit Euler steps of dx/dt = F(t, x, u(t)) over TS",
         "rk4": "N_SUBSTEPS classical Runge-Kutta (RK4) steps of dx/dt = F(t, x, u(t)) over TS"}
    if foh:
        return (f"Model function (NumPy form): {fname}(t, x, u, p, args) -> (dx, y).\n"
                "State z = [x(k-1); u(k-1)] (NX = NX_MODEL + NU, first-order input hold):\n"
                f"state function z(k+1) = [x(k); u(k)], x(k) by {f[scheme]} from x(k-1) with\n"
                "u(t) ramping from u(k-1) to u(k), t from 0.\n"
                "Measurement function: y = H(0, x(k), u(k)) with the same x(k).\n"
                "Jacobians: complex-step differentiation of the same NumPy code.")
    return (f"Model function (NumPy form): {fname}(t, x, u, p, args) -> (dx, y).\n"
            f"State function: {f[scheme]}, input held (u(t) = u(k)), t from 0.\n"
            "Measurement function: y = H(0, x, u).\n"
            "Jacobians: complex-step differentiation of the same NumPy code.")


def _global_loads(code: types.CodeType) -> set[str]:
    """Global names a function (and its nested functions) reads."""
    names = {ins.argval for ins in dis.get_instructions(code)
             if ins.opname in ("LOAD_GLOBAL", "LOAD_NAME")}
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            names |= _global_loads(c)
    return names


def _standalone_source(fn: Any, *, given: bool) -> tuple[str, str]:
    """Source text of a self-contained NumPy model function, and its name."""
    hint = ("Pass numpy_fn=... to export_python: a module-level NumPy version of the model "
            "function, same signature (t, x, u, p, args) -> (dx, y), using only NumPy (np), "
            "math and its arguments, complex-step safe (see GreyBox.export_python)")
    what = "'numpy_fn'" if given else "the model function"
    if not isinstance(fn, types.FunctionType) or fn.__name__ == "<lambda>":
        raise TypeError(f"{what} ({fn!r}) cannot be exported: a plain module-level function "
                        f"(not a lambda, jitted function or callable object) is needed. {hint}")
    if fn.__closure__:
        raise TypeError(f"{what} {fn.__name__!r} is a closure; its captured variables cannot be "
                        f"copied into a standalone module. {hint}")
    try:
        src = textwrap.dedent(inspect.getsource(fn))
    except (OSError, TypeError) as err:
        raise TypeError(f"the source of {what} {fn.__name__!r} is not available ({err}). "
                        f"{hint}") from None
    if src.lstrip().startswith("@"):
        raise TypeError(f"{what} {fn.__name__!r} is decorated; export needs an undecorated "
                        f"function. {hint}")
    imports, bad = [], []
    for n in sorted(_global_loads(fn.__code__)):
        if n == fn.__name__ or (n not in fn.__globals__ and hasattr(builtins, n)):
            continue
        v = fn.__globals__.get(n, None)
        if v is np:
            if n != "np":
                imports.append(f"import numpy as {n}")
        elif v is math:
            imports.append(f"import math as {n}" if n != "math" else "import math")
        else:
            mod = getattr(v, "__name__", type(v).__name__) if isinstance(v, types.ModuleType) \
                else type(v).__name__
            bad.append(f"{n} ({mod})")
    if bad:
        jax_note = (" It uses JAX (jnp), which the standalone module cannot import."
                    if any("jax" in b for b in bad) else "")
        raise TypeError(f"{what} {fn.__name__!r} cannot be exported: it reads the global name(s) "
                        f"{', '.join(bad)}, which a standalone NumPy module does not have."
                        f"{jax_note} {hint}")
    return "\n".join(imports + [src]), fn.__name__


def _numpy_literal(obj: Any, where: str) -> str:
    """Python source that rebuilds ``args`` with NumPy arrays (for the exported module)."""
    if obj is None or isinstance(obj, (bool, str)) or type(obj) is int:
        return repr(obj)
    if type(obj) is float:
        return f"float({repr(obj)!r})" if not math.isfinite(obj) else repr(obj)
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise TypeError(f"'args' ({where}): only dicts with string keys can be exported")
        items = ", ".join(f"{k!r}: {_numpy_literal(v, f'{where}/{k}')}" for k, v in obj.items())
        return "{" + items + "}"
    if type(obj) in (list, tuple):
        items = [_numpy_literal(v, f"{where}/{i}") for i, v in enumerate(obj)]
        if type(obj) is tuple:
            return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"
        return "[" + ", ".join(items) + "]"
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)) and \
            np.asarray(obj).dtype.kind in "biuf":
        a = np.asarray(obj)
        if a.dtype.kind == "f":
            if not np.all(np.isfinite(a)):
                raise TypeError(f"'args' ({where}): non-finite arrays cannot be exported")
            return "(" + _literal(a.astype(np.float64)) + ")"
        return f"np.array({a.tolist()!r}, dtype=np.{a.dtype.name})"
    raise TypeError(f"the grey-box model's 'args' holds a {type(obj).__name__} at {where!r}, "
                    "which the NumPy export cannot reproduce (numbers, arrays, strings, None, "
                    "dicts, lists and tuples only; an Interpolant or MeasuredOutput needs "
                    "measured data)")



def export_greybox(model: Any, path: str | Path, *, numpy_fn: Callable[..., Any] | None,
                   method: str, substeps: int, Ts: float | None, weights: str,
                   check: bool, input_hold: str | None = None, u0: Any = None) -> Path:
    """Write the NumPy module of ``model`` (see :meth:`GreyBox.export_python`)."""
    core = model._core
    if method not in ("model", "euler", "rk4"):
        raise ValueError(f"'method' must be 'model', 'euler' or 'rk4'; got {method!r}")
    if model.Ts > 0:
        scheme, n_sub = "discrete", 1
    elif method == "model":
        if core.solver in _ADAPTIVE:
            raise ValueError(
                f"export_python() reproduces fixed-step integration only; the model's solver "
                f"{core.solver!r} is adaptive. Pass method='rk4' (or 'euler') with "
                "substeps=... to export the state_space(method='rk4') transition")
        scheme, n_sub = core.solver, int(core.substeps)
    else:
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"'substeps' must be a positive integer; got {substeps!r}")
        scheme, n_sub = method, int(substeps)
    ss = model.state_space(
        Ts=Ts, method=method, substeps=substeps if method != "model" else 100,
        Q=None if model.is_predictor else np.zeros((model.nx, model.nx)),
        R=np.eye(model.ny) if model.noise_variance is None else None,
        input_hold=input_hold, u0=u0)
    foh = ss.nx != model.nx
    candidate = numpy_fn if numpy_fn is not None else getattr(core.fn, "numpy_fn", core.fn)
    if numpy_fn is not None and not callable(numpy_fn):
        raise TypeError(f"'numpy_fn' must be a function; got {type(numpy_fn).__name__}")
    args_src = _numpy_literal(model.args, "args")
    src, fname = _standalone_source(candidate, given=numpy_fn is not None)
    kind = "continuous-time" if model.Ts == 0 else "discrete-time"
    w = NumpyModuleWriter(
        f"Exported nlid grey-box model {model.name!r} ({kind}, nx={model.nx}, nu={model.nu}, "
        f"ny={model.ny}).",
        _greybox_export_description(scheme, fname, foh),
    )
    w.add_arrays({f"p{i}": p.value for i, p in enumerate(model.parameters)})
    for k, v in (("NX", ss.nx), ("NX_MODEL", model.nx), ("NU", model.nu), ("NY", model.ny),
                 ("TS", float(ss.Ts)), ("METHOD", scheme), ("N_SUBSTEPS", n_sub),
                 ("INPUT_HOLD", "foh" if foh else "zoh"),
                 ("STATE_NAMES", list(ss.state_names)), ("INPUT_NAMES", model.input_names),
                 ("OUTPUT_NAMES", model.output_names),
                 ("PARAMETER_NAMES", [p.name for p in model.parameters])):
        w.add_constant(k, v)
    w.add_constant("MEASUREMENT_NOISE", None if model.noise_variance is None
                   else np.asarray(model.noise_variance, float))
    # Q = K Λ Kᵀ is known only for a predictor-form model with a noise variance Λ.
    known_q = model.is_predictor and model.noise_variance is not None
    w.add_constant("PROCESS_NOISE", np.asarray(ss.Q, float) if known_q else None)
    w.add_source(src)
    w.add_source(_GREYBOX_SOURCE.substitute(ode=fname, args=args_src, check=CHECK_SOURCE,
                                            step=(_FOH_SOURCE[scheme] + _FOH_TAIL) if foh
                                            else (_STEP_SOURCE[scheme] + _ZOH_MEASURE)))
    out = w.write(path, weights=weights)
    if check:
        check_export(out, ss, hint=(
            "Check that the NumPy model function computes the same as the model function "
            "and is complex-step safe (no abs, comparisons on np.real(...) only; see "
            "GreyBox.export_python)"))
    return out

