"""Filter fleets: many filters of one structure stepped and run as one batched computation.

A plant with hundreds of identical drives, each with its own identified parameters and its own
stream, needs hundreds of filters that differ only in numbers. A :class:`FilterFleet` holds them
as one filter core whose parameters, states and function constants carry a leading unit axis:
:func:`nlid.run_filter` runs all units as one compiled ``vmap``-ed ``lax.scan`` (over tiles of
units, see ``_scan.tiled``), and :meth:`step` advances every unit with one compiled call, so the
fixed cost of a step is shared by the fleet. The shared core is switched to the algebra that is
fast under ``vmap`` (``_batched_linalg``).

What may differ between units: the initial state and covariance, ``Q``, ``R``, ``S``, and every
floating-point array that ``f`` and ``h`` capture (the identified parameters of a model). The
functions themselves must compute the same program: each unit's ``f`` and ``h`` are traced
(``jax.make_jaxpr``) and the programs compared; the floating-point arrays they capture become
arguments of the traced program, stacked over the units. So the forms of several models of
one class and size (``model.state_space()`` of each) form a fleet, while parameters held as
Python floats (which the trace writes into the program) or models of other sizes do not; the
error names the first difference.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.extend.core as jex
import jax.numpy as jnp
import numpy as np

from ..core._statespace import StateSpaceForm
from ..data._validation import as_float_array
from ._common import STATUS_OK, cached_jit, raise_status, zero_info
from ._kalman import ExtendedKalmanFilter, UnscentedKalmanFilter
from ._particle import ParticleFilter, _as_key

__all__ = ["FilterFleet", "make_fleet"]


def _program(fn: Callable[..., Any], nx: int, nu: int) -> tuple[str, list, Callable[..., Any],
                                                                  list]:
    """The traced program of ``fn(x, u)``, its constants, and the program as a function
    ``g(x, u, *floats)`` of its floating-point constants (the other constants stay fixed)."""
    closed = jax.make_jaxpr(fn)(jnp.zeros(nx), jnp.zeros(nu))
    consts = list(closed.consts)
    floats = [i for i, c in enumerate(consts) if np.issubdtype(np.asarray(c).dtype, np.inexact)]
    jaxpr = closed.jaxpr

    def lifted(x: jax.Array, u: jax.Array, *fl: jax.Array) -> jax.Array:
        full = list(consts)
        for i, c in zip(floats, fl, strict=True):
            full[i] = c
        return jex.jaxpr_as_fun(jex.ClosedJaxpr(jaxpr, full))(x, u)[0]

    return str(jaxpr), consts, lifted, [jnp.asarray(consts[i]) for i in floats]


def _structure_error(i: int, what: str, got: Any, want: Any) -> ValueError:
    return ValueError(f"forms[{i}] differs from forms[0] in {what}: {got} vs {want}; a fleet "
                      "needs units of one structure (the same f/h program and sizes)")


def _check_same(i: int, name: str, prog: tuple, ref: tuple) -> None:
    text, consts, _, _ = prog
    if text != ref[0]:
        raise ValueError(
            f"forms[{i}] differs from forms[0] in the program of {name} (not only in the arrays "
            f"it captures): different model code or sizes, or parameters held as Python numbers "
            "(the trace writes them into the program); a fleet needs units of one structure")
    for j, (a, b) in enumerate(zip(consts, ref[1], strict=True)):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype != b.dtype:
            raise _structure_error(i, f"captured array {j} of {name}", f"{a.dtype}{a.shape}",
                                   f"{b.dtype}{b.shape}")
        if not np.issubdtype(a.dtype, np.inexact) and not np.array_equal(a, b):
            raise _structure_error(i, f"captured non-float array {j} of {name}", a, b)


def _as_form(model: Any, i: int) -> StateSpaceForm:
    if isinstance(model, StateSpaceForm):
        return model
    ss = model.state_space() if callable(getattr(model, "state_space", None)) else None
    if not isinstance(ss, StateSpaceForm):
        raise TypeError(f"forms[{i}] must be an nlid.StateSpaceForm or have a state_space() "
                        f"method returning one; got {type(model).__name__}")
    return ss


def _per_unit(value: Any, n: int, name: str) -> list[Any]:
    """An option given once for all units, or as a list with one value per unit."""
    if isinstance(value, list):
        if len(value) != n:
            raise ValueError(f"{name!r} is a list of {len(value)} values; the fleet has {n} units "
                             "(give one value for all, or one per unit)")
        return value
    return [value] * n


def _stack(trees: list[Any]) -> Any:
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


def make_fleet(models: Sequence[Any], kind: str, **options: Any) -> FilterFleet:
    """The :class:`FilterFleet` of ``nlid.estimator(list_of_forms, kind, **options)``.

    ``x0``, ``P0``, ``Q``, ``R``, ``S`` may be one value for all units or a list (one per unit);
    they default to each form's own. For ``kind="pf"``, ``key`` is an int seed (unit ``i`` uses
    ``jax.random.fold_in(jax.random.PRNGKey(key), i)``) or a list of per-unit keys or seeds.
    """
    if len(models) == 0:
        raise ValueError("'model' is an empty list; a fleet needs at least one state-space form")
    forms = [_as_form(m, i) for i, m in enumerate(models)]
    n = len(forms)
    ref = forms[0]
    for i, ss in enumerate(forms[1:], start=1):
        for attr in ("nx", "nu", "ny"):
            if getattr(ss, attr) != getattr(ref, attr):
                raise _structure_error(i, attr, getattr(ss, attr), getattr(ref, attr))
        if (ss.S is None) != (ref.S is None) and "S" not in options:
            raise _structure_error(i, "S (a cross-covariance or none)",
                                   "none" if ss.S is None else "given",
                                   "none" if ref.S is None else "given")
    nx, nu = ref.nx, ref.nu
    fprog = [_program(ss.f, nx, nu) for ss in forms]
    hprog = [_program(ss.h, nx, nu) for ss in forms]
    for i in range(1, n):
        _check_same(i, "f", fprog[i], fprog[0])
        _check_same(i, "h", hprog[i], hprog[0])
    fconv, hconv = fprog[0][2], hprog[0][2]
    nf = len(fprog[0][3])

    # One pair of functions for every unit (so all share one core); the lifted arrays of the
    # unit arrive as the extra arguments of f and h.
    def f(x: jax.Array, u: jax.Array, *c: jax.Array) -> jax.Array:
        return fconv(x, u, *c[:nf])

    def h(x: jax.Array, u: jax.Array, *c: jax.Array) -> jax.Array:
        return hconv(x, u, *c[nf:])

    per = {k: _per_unit(options.pop(k), n, k) for k in ("x0", "P0", "Q", "R", "S")
           if k in options}
    keys = None
    if kind == "pf":
        key = options.pop("key", 0)
        keys = (key if isinstance(key, list)
                else [jax.random.fold_in(_as_key(key), i) for i in range(n)])
        keys = _per_unit(keys, n, "key")
    options.pop("nu", None)
    units = []
    for i, ss in enumerate(forms):
        x0 = per["x0"][i] if "x0" in per else ss.x0
        P0 = per["P0"][i] if "P0" in per else None
        P0 = (ss.P0 if ss.P0 is not None else np.eye(nx)) if P0 is None else P0
        Q = per["Q"][i] if "Q" in per else ss.Q
        R = per["R"][i] if "R" in per else ss.R
        S = per["S"][i] if "S" in per else ss.S
        try:
            if kind == "ekf":
                units.append(ExtendedKalmanFilter(f, h, x0, P0, Q, R, S, **options))
            elif kind == "ukf":
                units.append(UnscentedKalmanFilter(f, h, x0, P0, Q, R, S, **options))
            else:
                units.append(ParticleFilter.gaussian(f, h, x0, P0, Q, R, S, key=keys[i],
                                                     **options))
        except (ValueError, TypeError) as err:
            raise type(err)(f"unit {i} of the fleet: {err}") from None
    if len({u.core for u in units}) != 1:
        raise ValueError("the units' filter options differ (S given for some units only?); a "
                         "fleet needs one filter structure")
    lifted = tuple(jnp.stack([jnp.asarray(c) for c in cs])
                   for cs in zip(*[fp[3] + hp[3] for fp, hp in zip(fprog, hprog, strict=True)],
                                 strict=True))
    return FilterFleet(units, lifted, forms, nu)


def _nonsingular(M: np.ndarray) -> bool:
    lam = np.linalg.eigvalsh(0.5 * (M + M.T))
    return bool(lam.size) and lam[0] > 1e-10 * max(lam[-1], np.finfo(float).tiny)


def _batched_core(units: list[Any]) -> Any:
    """The units' (shared) filter core, switched to the code that is fast under ``vmap``.

    EKF: matrix products as batched ``dot``. UKF: predicted square-root factors by Cholesky of
    the Gram matrix instead of one QR per unit, where every unit's process-noise factor is
    nonsingular (which makes that Gram matrix positive definite); otherwise the QR stays.
    """
    core = units[0].core
    if core.kind == "ekf":
        return dataclasses.replace(core, batched=True)
    if core.kind == "ukf" and core.state.additive:
        noises = [u.core_params.snoise for u in units]
        if all(_nonsingular(np.asarray(n.Q)) and _nonsingular(np.asarray(n.Qt)) for n in noises):
            return dataclasses.replace(core, gram=True)
    return core


def _fleet_step(core: Any, params: Any, st: Any, y: jax.Array, u: jax.Array, args: tuple
                ) -> tuple[Any, jax.Array, jax.Array]:
    """One unit's step: correct with ``y`` (skipped on NaN), then predict (vmapped)."""
    due = jnp.all(jnp.isfinite(y))
    ysafe = jnp.where(due, y, 0.0)

    def do(s: Any) -> Any:
        return core.correct(params, s, ysafe, u, args)

    st_c, info = jax.lax.cond(due, do, lambda s: (s, zero_info(lambda t: do(t)[1], s)), st)
    g = due.astype(jnp.float64) if core.correlated else jnp.zeros(())
    st_p, _, status = core.predict(params, st_c, u, args, ysafe, g)
    return st_p, core.moments(st_c)[0], info.status | status


class FilterFleet:
    """A fleet of EKFs, UKFs or particle filters of one structure, batched over the units.

    Made by :func:`nlid.estimator` from a list of state-space forms. :func:`nlid.run_filter`
    runs all units over their records as one compiled computation (one record per unit), and
    :meth:`step` advances all units by one sample with one compiled call.

    Attributes:
        n_units: number of units.
        nx, nu, ny: sizes shared by the units.
        forms: the units' state-space forms.
        kind: ``"ekf"``, ``"ukf"`` or ``"pf"``.

    Example:
        >>> import numpy as np, nlid
        >>> forms = [nlid.StateSpaceForm(f=lambda x, u, a=a: np.float64(a) * x + u,
        ...                              h=lambda x, u: x, nx=1, nu=1, Q=0.01, R=0.1)
        ...          for a in (0.5, 0.6, 0.7)]  # doctest: +SKIP
        >>> fleet = nlid.estimator(forms, "ekf")  # doctest: +SKIP
        >>> fleet.step(np.zeros((3, 1)), np.ones((3, 1))).shape  # doctest: +SKIP
        (3, 1)
    """

    def __init__(self, units: list[Any], unit_args: tuple, forms: list[StateSpaceForm],
                 nu: int, state: Any = None) -> None:
        self._units = units
        self.unit_args = unit_args
        self.forms = forms
        self.n_units = len(units)
        self.nx, self.ny, self.nu = units[0].nx, units[0].ny, int(nu)
        self.kind = units[0].core.kind
        self._core = _batched_core(units)
        self._params = _stack([u.core_params for u in units])
        self._mnoise = _stack([u.measurement_model(None)[1] for u in units])
        # The units' current states (stacked), unless a subset passes its own.
        self._st = _stack([u.core_state for u in units]) if state is None else state

    # -- the OnlineFilter accessors the runner uses ----------------------------------------------

    @property
    def core(self) -> Any:
        """The filter core shared by all units."""
        return self._core

    @property
    def core_params(self) -> Any:
        """The units' parameter pytrees, stacked (leading unit axis)."""
        return self._params

    @property
    def core_state(self) -> Any:
        """The units' current states, stacked (leading unit axis)."""
        return self._st

    @property
    def S(self) -> np.ndarray | None:
        """Unit 0's cross-covariance (``None`` when the units have none)."""
        return self._units[0].S

    def measurement_model(self, measurement: Any = None) -> tuple[Any, Any]:
        """The measurement model; the own one's noise arrays are stacked over the units."""
        if measurement is None:
            return self._units[0].measurement_model(None)[0], self._mnoise
        return self._units[0].measurement_model(measurement)

    def subset(self, index: Sequence[int]) -> FilterFleet:
        """The fleet of the units ``index`` (same compiled code)."""
        idx = [int(i) for i in index]
        take = jnp.asarray(idx)
        return FilterFleet([self._units[i] for i in idx],
                           tuple(a[take] for a in self.unit_args), [self.forms[i] for i in idx],
                           self.nu, jax.tree_util.tree_map(lambda a: a[take], self._st))

    # -- online ------------------------------------------------------------------------------

    @property
    def states(self) -> np.ndarray:
        """The units' current estimates (n_units, nx)."""
        return np.array(self._st.x if self.kind == "pf" else self._st[0])

    @property
    def covariances(self) -> np.ndarray:
        """The units' current covariances (n_units, nx, nx)."""
        if self.kind == "ukf":
            L = np.asarray(self._st[1])
            return L @ np.swapaxes(L, 1, 2)
        return np.array(self._st[1] if self.kind == "ekf" else self._st.P)

    def step(self, Y: Any, U: Any = None) -> np.ndarray:
        """Advance every unit by one sample: correct with its ``y`` (skipped where NaN), predict.

        Args:
            Y: (n_units, ny) measurements, a NaN row entry meaning no measurement for that unit.
            U: (n_units, nu) inputs (``None`` for a time series).

        Returns:
            ``x(k|k)`` of every unit (n_units, nx); afterwards :attr:`states` holds the
            predictions for the next sample.

        Raises:
            ValueError: wrong shapes; NotPositiveDefiniteError, FilterDivergedError: a unit's
                step failed (the message names the first such unit).
        """
        Y = as_float_array(Y, "Y")
        if Y.shape != (self.n_units, self.ny):
            raise ValueError(f"'Y' must have shape ({self.n_units}, {self.ny}) (units, outputs); "
                             f"got {Y.shape}")
        U = np.zeros((self.n_units, 0)) if U is None else as_float_array(U, "U")
        if U.ndim == 1 and self.nu == 1:
            U = U[:, None]
        if U.shape != (self.n_units, self.nu):
            raise ValueError(f"'U' must have shape ({self.n_units}, {self.nu}) (units, inputs); "
                             f"got {U.shape}")
        core = self._core
        fn = cached_jit((core, "fleet-step"),
                        lambda: jax.vmap(lambda p, s, y, u, a: _fleet_step(core, p, s, y, u, a)))
        st, xc, status = fn(self._params, self._st, jnp.asarray(Y), jnp.asarray(U),
                            self.unit_args)
        status = np.asarray(status)
        bad = np.flatnonzero(status != STATUS_OK)
        if bad.size:
            raise_status(int(status[bad[0]]), f" in step, unit {int(bad[0])}")
        self._st = st
        return np.asarray(xc)

    def __repr__(self) -> str:
        return (f"FilterFleet(kind={self.kind!r}, n_units={self.n_units}, nx={self.nx}, "
                f"ny={self.ny})")
