"""Nonlinear ARX models: structure, prediction, simulation, state form (estimation: ``_estimate``).

Model: ``y(t) = F(R(t)) + e(t)`` where ``R(t)`` are the regressors (static
functions of lagged outputs and current/lagged inputs) and ``F`` is the output function applied to
normalised regressors,

    ŷ = c_y + s_y · F((R − c_R) / s_R),

with the centres/scales ``c``/``s`` (mean and standard deviation over the estimation data) kept in
the model (§3.0). The state is the shift register of lagged channels (§2.4, §2.5); the model in
innovations form is ``x+ = f(x, u) + K e``, ``y = h(x, u) + e`` with ``K`` selecting the first
state of each output block.

Estimation:

* ``focus="prediction"``: the output function's non-iterative initialisation (least squares for
  the parts that are linear in the parameters), then a Gauss-Newton/LM search on the one-step
  prediction errors ``y(t) − F(R(t))`` with measured regressors;
* ``focus="simulation"``: the same initialisation, then the search on the simulation errors, with
  the exact Jacobian of the recursion (``jax.jacfwd`` through a ``lax.scan`` over the samples).

Each experiment starts from its first ``max_lag`` measured samples (the past of the state), and the
residuals of all experiments are concatenated.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..blocks._mapping import OutputFunction, as_output_function
from ..core._model_base import (
    IdentifiedModel,
    is_simulation_horizon,
    model_meta_state,
    restore_model_meta,
)
from ..core._serialize import arrays_to_tree, pack, register, tree_to_arrays, unpack
from ..core._statespace import StateSpaceForm
from ..data._data import IOData
from ..data._validation import as_float_array, as_matrix, check_finite, optional_array
from ._regressors import RegressorSet

__all__ = ["NonlinearARX"]

Focus = Literal["prediction", "simulation"]
_SEARCHES = ("auto", "gn", "gna", "lm", "trf")


def _check_focus(focus: Any) -> str:
    if focus not in ("prediction", "simulation"):
        raise ValueError(f"'focus' must be 'prediction' or 'simulation'; got {focus!r}")
    return str(focus)


def _check_limits(limits: Any, ny: int) -> tuple[np.ndarray, np.ndarray] | None:
    if limits is None:
        return None
    if not isinstance(limits, (tuple, list)) or len(limits) != 2:
        raise ValueError(f"'output_limits' must be None or (lower, upper); got {limits!r}")
    lo = np.broadcast_to(as_float_array(-np.inf if limits[0] is None else limits[0],
                                        "output_limits[0]"), (ny,)).astype(float)
    hi = np.broadcast_to(as_float_array(np.inf if limits[1] is None else limits[1],
                                        "output_limits[1]"), (ny,)).astype(float)
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo >= hi):
        raise ValueError(f"'output_limits' must satisfy lower < upper; got {limits!r}")
    return lo, hi


@register
class NonlinearARX(IdentifiedModel):
    """A nonlinear ARX model ``y(t) = F(R(t)) + e(t)``; usually made by :func:`nlarx`.

    Args:
        regressors: regressor objects (:class:`nlid.LinearRegressor`,
            :class:`nlid.PolynomialRegressor`, :class:`nlid.CustomRegressor`) or a list of them.
        output_fcn: the output function (:class:`nlid.WaveletNetwork`,
            :class:`nlid.SigmoidNetwork`, :class:`nlid.LinearFcn`, :class:`nlid.MLP`).
        output_names, input_names: channel names the regressors refer to.
        Ts: sample time in seconds.
        output_units, input_units: unit strings.
        name: model name.
        output_limits: optional saturation ``(lower, upper)`` of the model output (scalars or one
            value per output; ``None`` or ±inf for no bound), e.g. a sensor range. It is part of
            the model: simulation, prediction and the state form all clip ``ŷ``.

    Attributes:
        regressor_names: names of the regressors, e.g. ``"Angular Velocity(t-3)^3"``.
        state_names: names of the states, e.g. ``"Torque(t-2)"``.
        max_lag: the largest lag (samples of past data needed to start a simulation).
        parameters: one dict of free-parameter arrays per output (after estimation).
        constants: one dict of fixed arrays per output (centres, projections).
        normalization: ``regressor_center``, ``regressor_scale``, ``output_center``,
            ``output_scale``.
        noise_variance: (ny, ny) innovations covariance ``Λ``, from the one-step prediction
            errors on the estimation data, ``EᵀE / (N − d/ny)`` (for either focus, since it is the
            variance of ``e`` in the model equation).
    """

    estimates_initial_state = True

    def __init__(
        self,
        regressors: Any,
        output_fcn: Any,
        *,
        output_names: Sequence[str] | str,
        input_names: Sequence[str] | str = (),
        Ts: float = 1.0,
        output_units: Sequence[str] | None = None,
        input_units: Sequence[str] | None = None,
        name: str = "",
        output_limits: Any = None,
    ) -> None:
        onames = [output_names] if isinstance(output_names, str) else list(output_names)
        inames = [input_names] if isinstance(input_names, str) else list(input_names)
        self.regressor_set = RegressorSet(regressors, onames, inames)
        self.regressors = list(self.regressor_set.specs)
        self.output_fcn: OutputFunction = as_output_function(output_fcn)
        rs = self.regressor_set
        self._init_metadata(Ts=Ts, nx=rs.nx, nu=len(inames), ny=len(onames),
                            state_names=rs.state_names, input_names=inames, output_names=onames,
                            input_units=list(input_units) if input_units else None,
                            output_units=list(output_units) if output_units else None, name=name)
        self.state_names = list(rs.state_names)  # may be empty (static model)
        self.regressor_names = list(rs.names)
        self.max_lag = rs.max_lag
        self.parameters: list[dict[str, Any]] | None = None
        self.constants: list[dict[str, Any]] | None = None
        self.normalization: dict[str, np.ndarray] | None = None
        # compiled simulators/predictors; they depend on the constants and the normalisation,
        # never on theta (an argument), so they stay valid until the next initialisation
        self._kernels: dict[Any, Callable] = {}
        self.estimation_start = ""  # where the last search started (set by nlarx)
        self.output_limits = _check_limits(output_limits, len(onames))

    def __deepcopy__(self, memo: dict[int, Any]) -> NonlinearARX:
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        for k, v in self.__dict__.items():
            setattr(new, k, {} if k == "_kernels" else copy.deepcopy(v, memo))
        return new

    def _kernel(self, kind: str) -> Callable:
        """A cached jitted kernel: ``"sim"`` (theta, x0, U) -> (Y, X) or ``"kstep"``."""
        if kind not in self._kernels:
            g, _ = self._output_map()
            rs = self.regressor_set
            if kind == "sim":
                self._kernels[kind] = _jit_simulator(self, g)
            else:
                self._kernels[kind] = _jit_k_step(g, rs)
        return self._kernels[kind]

    # ------------------------------------------------------------------ parameters
    @property
    def is_estimated(self) -> bool:
        """True once the output function has parameters."""
        return self.parameters is not None

    def _require_fitted(self) -> None:
        if self.parameters is None:
            raise ValueError(
                "this NonlinearARX model has no parameters yet; estimate it with nlid.nlarx(...)"
            )

    def get_theta(self) -> np.ndarray:
        """The free parameters as one flat vector (the order of :meth:`set_theta`)."""
        self._require_fitted()
        flat, _ = ravel_pytree(self.parameters)
        return np.asarray(flat)

    def set_theta(self, theta: Any) -> None:
        """Set the free parameters from a flat vector (as returned by :meth:`get_theta`)."""
        self._require_fitted()
        flat, unravel = ravel_pytree(self.parameters)
        th = as_float_array(theta, "theta").reshape(-1)
        if th.shape != flat.shape:
            raise ValueError(f"'theta' must hold {flat.size} parameters; got {th.size}")
        self.parameters = jax.tree_util.tree_map(np.asarray, unravel(jnp.asarray(th)))

    @property
    def n_params(self) -> int:
        """Number of free parameters."""
        return int(self.get_theta().size)

    def _output_map(self) -> tuple[Callable[[jax.Array, jax.Array, jax.Array], jax.Array],
                                   jax.Array]:
        """``(g, theta)`` with ``g(theta, x, u) -> ŷ (ny,)``, pure JAX."""
        self._require_fitted()
        flat, unravel = ravel_pytree(self.parameters)
        rs = self.regressor_set
        fcn = self.output_fcn
        consts = jax.tree_util.tree_map(jnp.asarray, self.constants)
        nz = self.normalization
        rc, rsc = jnp.asarray(nz["regressor_center"]), jnp.asarray(nz["regressor_scale"])
        oc, osc = jnp.asarray(nz["output_center"]), jnp.asarray(nz["output_scale"])

        lim = self.output_limits

        def g(theta: jax.Array, x: jax.Array, u: jax.Array) -> jax.Array:
            params = unravel(theta)
            r = (rs.regressors(x, u) - rc) / rsc
            yn = jnp.stack([fcn.evaluate(p, c, r) for p, c in zip(params, consts, strict=True)])
            y = oc + osc * yn
            if lim is not None:
                y = jnp.clip(y, lim[0], lim[1])
            return y

        return g, jnp.asarray(flat)

    # ------------------------------------------------------------------ data handling
    def _records(self, data: IOData) -> tuple[list[np.ndarray], list[np.ndarray]]:
        self._check_data(data)
        ys, us = data.ys, data.us
        for i, y in enumerate(ys):
            if y.shape[0] <= self.max_lag:
                where = "" if len(ys) == 1 else f" (experiment {i})"
                raise ValueError(
                    f"'data' holds {y.shape[0]} samples{where}; the regressors need more than "
                    f"the largest lag ({self.max_lag})"
                )
        return ys, us

    def regressor_matrix(self, data: IOData, *, skip_initial: bool = False) -> Any:
        """The regressor values for every sample of ``data`` (MATLAB's ``getreg``).

        Samples before the start of the data are taken as zero (as ``getreg``'s default).

        Args:
            data: IOData with the model's channels.
            skip_initial: drop the first ``max_lag`` rows, which use those zero samples.

        Returns:
            (N, n_regressors) array, or a list of them for multi-experiment data; columns in the
            order of :attr:`regressor_names`.
        """
        self._check_data(data)
        rs = self.regressor_set
        out = []
        for y, u in zip(data.ys, data.us, strict=True):
            X = self._states_from_past(np.zeros((rs.max_lag, self.ny)),
                                       np.zeros((rs.max_lag, self.nu)), y, u)[:-1]
            R = rs.batch(X, u)
            out.append(R[rs.max_lag:] if skip_initial else R)
        return out[0] if len(out) == 1 else out

    def _states_from_past(self, y_past: np.ndarray, u_past: np.ndarray, y: np.ndarray,
                          u: np.ndarray) -> np.ndarray:
        """States x(t), t = 0 … N, with the given past samples before t = 0 ((N+1, nx))."""
        yy = np.concatenate([y_past, y], axis=0)
        uu = np.concatenate([u_past, u], axis=0)
        return self.regressor_set.measured_states(yy, uu)

    def _initial_states(self, x0: Any, ys: list[np.ndarray] | None,
                        us: list[np.ndarray]) -> tuple[list[np.ndarray], list[int]]:
        """Resolve ``x0`` to (state at the start sample, start sample) per experiment."""
        rs = self.regressor_set
        ne = len(us)
        D = rs.max_lag
        if x0 is None:
            x0 = "data" if ys is not None else "zero"
        if isinstance(x0, str):
            if x0 == "zero":
                return [np.zeros(rs.nx) for _ in range(ne)], [0] * ne
            if x0 in ("data", "estimate") and ys is None:
                raise ValueError(
                    f"x0={x0!r} needs measured outputs; pass IOData (not an input array)"
                )
            if x0 == "data":
                for i, y in enumerate(ys):
                    if y.shape[0] <= D:
                        raise ValueError(
                            f"x0='data' needs more than {D} samples (the largest lag); experiment "
                            f"{i} holds {y.shape[0]}"
                        )
                    if not np.all(np.isfinite(y[:D])):
                        raise ValueError(
                            f"x0='data': the first {D} outputs of experiment {i} must be finite"
                        )
                return ([rs.state_from_past(y[:D], u[:D]) for y, u in zip(ys, us, strict=True)],
                        [D] * ne)
            if x0 == "estimate":
                return [self._estimate_x0(y, u) for y, u in zip(ys, us, strict=True)], [0] * ne
            raise ValueError(
                f"'x0' must be None, 'zero', 'data', 'estimate', past IOData or a state vector; "
                f"got {x0!r}"
            )
        if isinstance(x0, IOData):
            self._check_data(x0)
            if x0.n_experiments != ne:
                raise ValueError(
                    f"'x0' past data holds {x0.n_experiments} experiment(s); the data {ne}"
                )
            out = []
            for yp, up in zip(x0.ys, x0.us, strict=True):
                if yp.shape[0] < D:
                    raise ValueError(
                        f"'x0' past data must hold at least {D} samples (the largest lag); "
                        f"got {yp.shape[0]}"
                    )
                out.append(rs.state_from_past(yp, up))
            return out, [0] * ne
        arr = as_float_array(x0, "x0")
        if arr.ndim == 1:
            arr = np.broadcast_to(arr, (ne, arr.shape[0]))
        if arr.shape != (ne, rs.nx):
            raise ValueError(
                f"'x0' must be a state vector ({rs.nx},) or one per experiment ({ne}, {rs.nx}); "
                f"got shape {np.shape(x0)}"
            )
        check_finite(arr, "x0")
        return [np.array(a) for a in arr], [0] * ne

    def _estimate_x0(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The state at t = 0 that minimises the simulation error over the record.

        Searched from a rest state at the first measured sample; a model whose free run from
        there is not finite keeps that start (see :func:`nlid.core._initial_state`).
        """
        from ..core._initial_state import fit_initial_state

        rs = self.regressor_set
        g, theta = self._output_map()
        sim = _make_simulator(g, rs)
        U = jnp.asarray(u)
        start = rs.state_from_past(np.repeat(y[:1], rs.max_lag, axis=0),
                                   np.repeat(u[:1], rs.max_lag, axis=0))
        return fit_initial_state(lambda x: sim(theta, x, U), y, start)

    # ------------------------------------------------------------------ simulation
    def simulate(self, data_or_u: Any, x0: Any = None, *,
                 return_states: bool = False) -> Any:
        """Free-run simulation: the model's own outputs are fed back into the regressors.

        Args:
            data_or_u: IOData (its inputs are used) or an input array (N, nu).
            x0: initial condition:

                * ``None`` (default): ``"data"`` for IOData with outputs, ``"zero"`` for arrays;
                * ``"data"``: the first ``max_lag`` measured samples are the past; the
                  simulation starts after them, and the returned outputs of those samples are the
                  measured ones;
                * ``"zero"``: every sample before the record is zero;
                * ``"estimate"``: the state at the first sample that minimises the simulation
                  error (least squares through the recursion);
                * IOData of past samples (its last ``max_lag`` samples give the state);
                * a state vector (nx,), or one per experiment (n_experiments, nx).
            return_states: also return the states x(t) (one (N, nx) array per experiment;
                entries that refer to samples before the data under ``"data"`` are NaN).

        Returns:
            IOData of simulated outputs (and the list of state arrays if ``return_states``).
        """
        self._require_fitted()
        ys = None
        if isinstance(data_or_u, IOData):
            self._check_data(data_or_u)
            ys = data_or_u.ys
        us = self._input_records(data_or_u)
        xs, starts = self._initial_states(x0, ys, us)
        _, theta = self._output_map()
        sim = self._kernel("sim")
        yhats, states = [], []
        for i, u in enumerate(us):
            t0 = starts[i]
            Y, X = sim(theta, jnp.asarray(xs[i]), jnp.asarray(u[t0:]))
            Y = np.asarray(Y)
            if t0 > 0:
                Y = np.concatenate([ys[i][:t0], Y], axis=0)
            yhats.append(Y)
            if return_states:
                X = np.asarray(X)
                if t0 > 0:
                    past = self._states_from_past(np.full((self.max_lag, self.ny), np.nan),
                                                  np.full((self.max_lag, self.nu), np.nan),
                                                  ys[i][:t0], u[:t0])[:t0]
                    X = np.concatenate([past, X], axis=0)
                states.append(X)
        out = self._output_data(yhats, data_or_u if isinstance(data_or_u, IOData) else None,
                                name=self.name)
        return (out, states) if return_states else out

    def predict(self, data: IOData, horizon: Any = 1, x0: Any = None) -> IOData:
        """k-step-ahead prediction ``ŷ(t | t−k)``.

        At every t the shift register is loaded with measured data up to ``t − k`` and the model is
        iterated k times with the measured inputs, feeding back its own outputs. ``horizon=1`` is
        the one-step predictor; ``horizon=inf`` (or None) is simulation.

        Args:
            data: IOData with measured outputs and inputs.
            horizon: k >= 1, or ``inf``.
            x0: initial condition as in :meth:`simulate` (default ``"data"``: the first
                ``max_lag`` samples are the past and are returned as measured). Where fewer than
                k samples lie between the start and t, the prediction starts at the start.

        Returns:
            IOData of predicted outputs.
        """
        self._require_fitted()
        if is_simulation_horizon(horizon):
            return self.simulate(data, x0=x0)
        ys, us = self._records(data)
        k = int(horizon)
        xs, starts = self._initial_states(x0, ys, us)
        _, theta = self._output_map()
        run = self._kernel("kstep")
        rs = self.regressor_set
        yhats = []
        for i, (y, u) in enumerate(zip(ys, us, strict=True)):
            t0 = starts[i]
            yp, up = rs.past_from_state(xs[i])
            # measured states x(t) for t = t0 … N-1 with the initial state's past before t0
            X = self._states_from_past(yp, up, y[t0:], u[t0:])[:-1]
            if not np.all(np.isfinite(X)):
                raise ValueError(
                    "predict() needs finite measured outputs (missing samples enter the "
                    "regressors); use simulate() or fill the gaps"
                )
            Y = _k_step(run, theta, X, u[t0:], k)
            if t0 > 0:
                Y = np.concatenate([y[:t0], Y], axis=0)
            yhats.append(Y)
        return self._output_data(yhats, data, name=self.name)

    # ------------------------------------------------------------------ state form
    def state_space(self, *, Q: Any = None, R: Any = None, S: Any = None, x0: Any = None,
                    P0: Any = None) -> StateSpaceForm:
        """The shift-register state form with the model's correlated noise.

        ``f(x, u) = shift(x, F(R(x, u)), u)`` (the output function enters the first state of each
        output block), ``h(x, u) = F(R(x, u))``. The model's equation error ``e`` enters the
        state update and the output at the same step: in innovations form ``x+ = f + K e``,
        ``y = h + e`` with ``K = e₁`` and ``Var(e) = Λ`` (:attr:`noise_variance`), so
        ``Q = K Λ Kᵀ``, ``S = K Λ``, ``R = Λ``. An estimator that uses ``S`` and corrects at every
        sample reproduces the model's one-step predictor.

        Args:
            Q: process-noise covariance (nx, nx); default ``K R Kᵀ``.
            R: measurement-noise covariance (ny, ny); default Λ, the noise variance.
            S: cross-covariance ``E[w vᵀ]`` (nx, ny) of process and measurement noise at the
                same step; default ``K R``.
            x0: initial state (nx,) (default zeros).
            P0: initial state covariance (nx, nx) or None.

        Returns:
            :class:`nlid.StateSpaceForm`.

        Raises:
            ValueError: the model has no states, or a covariance of the wrong shape.
        """
        self._require_fitted()
        rs = self.regressor_set
        if rs.nx == 0:
            raise ValueError(
                "this nonlinear ARX model has no states (no lagged channels); it is a static map"
            )
        g, theta = self._output_map()

        def h(x: jax.Array, u: jax.Array) -> jax.Array:
            return g(theta, x, u)

        def f(x: jax.Array, u: jax.Array) -> jax.Array:
            return rs.shift(x, g(theta, x, u), u)

        K = rs.output_entry()
        lam = (np.asarray(self.noise_variance, float).reshape(self.ny, self.ny) if R is None
               else as_matrix(R, "R", (self.ny, self.ny)))
        kwargs = {k: optional_array(v) for k, v in
                  (("Q", Q), ("R", R), ("S", S), ("x0", x0), ("P0", P0))}
        return self._state_space_form(
            f, h, kwargs=kwargs, nx=rs.nx, Q=K @ lam @ K.T if Q is None else Q, R=lam,
            S=K @ lam if S is None else S, x0=x0, P0=P0)

    # ------------------------------------------------------------------ saving and export
    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Metadata and arrays of the nlid file (see :mod:`nlid.core._serialize`).

        The file holds the structure (regressor and output-function specifications; a
        CustomRegressor's function by import path), the fitted parameters and constants per
        output, the normalisation, the output limits, the channel metadata, the noise variance
        and the report, so that a loaded model computes bit for bit what this one does.
        """
        arrays: dict[str, np.ndarray] = {}
        meta = model_meta_state(self, arrays)
        meta["regressors"] = [pack(r, f"regressors/{i}", arrays)
                              for i, r in enumerate(self.regressors)]
        meta["output_fcn"] = pack(self.output_fcn, "output_fcn", arrays)
        meta["estimation_start"] = str(self.estimation_start)
        def to_np(tree: Any) -> Any:
            return jax.tree_util.tree_map(np.asarray, tree)

        meta["parameters"] = (None if self.parameters is None else
                              tree_to_arrays(to_np(self.parameters), "parameters", arrays))
        meta["constants"] = (None if self.constants is None else
                             tree_to_arrays(to_np(self.constants), "constants", arrays))
        meta["normalization"] = None if self.normalization is None else sorted(self.normalization)
        for k, v in (self.normalization or {}).items():
            arrays[f"normalization/{k}"] = np.asarray(v, dtype=float)
        meta["output_limits"] = self.output_limits is not None
        if self.output_limits is not None:
            arrays["output_limits/lower"] = np.asarray(self.output_limits[0], dtype=float)
            arrays["output_limits/upper"] = np.asarray(self.output_limits[1], dtype=float)
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> NonlinearARX:
        def arr(key: str) -> np.ndarray:
            if key not in arrays:
                raise ValueError(f"the file is missing the NonlinearARX array {key!r}")
            return np.array(arrays[key])

        regs = [unpack(p, arrays, resolver) for p in meta["regressors"]]
        fcn = unpack(meta["output_fcn"], arrays, resolver)
        limits = ((arr("output_limits/lower"), arr("output_limits/upper"))
                  if meta.get("output_limits") else None)
        m = cls(regs, fcn, output_names=meta["output_names"], input_names=meta["input_names"],
                Ts=float(arr("Ts")), output_units=meta["output_units"],
                input_units=meta["input_units"], name=str(meta["name"]), output_limits=limits)
        restore_model_meta(m, meta, arrays)
        m.estimation_start = str(meta.get("estimation_start", ""))
        def to_np(tree: Any) -> Any:  # own float64 copies, as the estimator stores them
            return jax.tree_util.tree_map(lambda a: np.array(a, dtype=np.float64), tree)

        if meta.get("parameters") is not None:
            m.parameters = to_np(arrays_to_tree(meta["parameters"], arrays))
            m.constants = to_np(arrays_to_tree(meta["constants"], arrays))
            if len(m.parameters) != m.ny or len(m.constants) != m.ny:
                raise ValueError(f"the file holds {len(m.parameters)} output function(s) for a "
                                 f"model with {m.ny} output(s)")
        if meta.get("normalization") is not None:
            m.normalization = {k: arr(f"normalization/{k}") for k in meta["normalization"]}
        return m

    def export_python(self, path: str | Path, *, weights: str = "embed",
                      check: bool = True) -> Path:
        """Write a standalone NumPy module with the state and measurement functions.

        The module (see :mod:`nlid.core._export`) evaluates the :meth:`state_space` form:
        ``state_fcn(x, u)``, ``measurement_fcn(x, u)`` (the one-step predictor ŷ(t)),
        ``state_jacobian(x, u) -> (∂f/∂x, ∂f/∂u)`` and ``measurement_jacobian(x, u) ->
        (∂h/∂x, ∂h/∂u)`` (exact, in closed form; they match ``jax.jacfwd`` of the state form),
        ``regressors(x, u)``, the sizes ``NX, NU, NY, TS``, ``STATE_NAMES``, ``INPUT_NAMES``,
        ``OUTPUT_NAMES``, ``REGRESSOR_NAMES`` and the noise covariances of ``state_space()``:
        ``PROCESS_NOISE`` (Q), ``MEASUREMENT_NOISE`` (R) and ``CROSS_COVARIANCE`` (S). It
        imports only NumPy; its functions are pure.

        Args:
            path: the ``.py`` file to write.
            weights: ``"embed"`` (exact literals in the module) or ``"npz"`` (a sidecar
                ``<stem>.npz`` next to it).
            check: evaluate the written module once and compare it with the model's JAX form
                and ``jax.jacfwd`` of it (raising TypeError, and removing the file, on a
                difference).

        Returns:
            Path of the module.

        Raises:
            TypeError: the model uses a :class:`nlid.CustomRegressor` (JAX code, no NumPy form).
            ValueError: the model is not estimated or has no states.
        """
        from ..core._export import check_export
        from ._export import export_narx

        out = export_narx(self, path, weights=weights)
        if check:
            check_export(out, self.state_space())
        return out

    # ------------------------------------------------------------------ display
    def _repr_structure(self) -> list[str]:
        return [f"regressors={len(self.regressor_names)}", f"output_fcn={self.output_fcn!r}"]

    def _summary_header(self) -> list[str]:
        ny, nu = self.ny, self.nu
        lines = [f"Nonlinear ARX model with {ny} output{'s' if ny != 1 else ''} and {nu} "
                 f"input{'s' if nu != 1 else ''}"]
        if nu:
            lines.append(f"  Inputs: {', '.join(self.input_names)}")
        lines.append(f"  Outputs: {', '.join(self.output_names)}")
        lines.append("")
        lines.append("Regressors:")
        lines.extend(self.regressor_set.describe())
        lines.append("  List of all regressors: model.regressor_names "
                     f"({len(self.regressor_names)})")
        lines.append("")
        if self.parameters is not None:
            desc = self.output_fcn.describe(self.parameters[0])
        else:
            desc = f"{self.output_fcn!r} (not estimated)"
        lines.append(f"Output function: {desc}")
        lines.append(f"Sample time: {self.Ts:g} seconds")
        return lines


# ---------------------------------------------------------------------- JAX kernels
def _make_simulator(g: Callable, rs: RegressorSet, *, limits: tuple[Any, Any] | None = None
                    ) -> Callable:
    """``sim(theta, x0, U) -> Y`` (T, ny): the recursion as a ``lax.scan`` over the samples.

    ``limits`` (lo, hi) clip the fed-back output (used only while estimating, so that an
    unstable intermediate model gives finite residuals).
    """

    def sim(theta: jax.Array, x0: jax.Array, U: jax.Array) -> jax.Array:
        def body(x: jax.Array, u: jax.Array) -> tuple[jax.Array, jax.Array]:
            y = g(theta, x, u)
            if limits is not None:
                y = jnp.clip(y, limits[0], limits[1])
            return rs.shift(x, y, u), y

        _, Y = jax.lax.scan(body, x0, U)
        return Y

    return sim


def _jit_simulator(model: NonlinearARX, g: Callable) -> Callable:
    rs = model.regressor_set

    @jax.jit
    def run(theta: jax.Array, x0: jax.Array, U: jax.Array) -> tuple[jax.Array, jax.Array]:
        def body(x: jax.Array, u: jax.Array) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
            y = g(theta, x, u)
            return rs.shift(x, y, u), (y, x)

        _, (Y, X) = jax.lax.scan(body, x0, U)
        return Y, X

    return run


def _jit_k_step(g: Callable, rs: RegressorSet) -> Callable:
    """``run(theta, X0 (S, nx), Us (S, k, nu)) -> (S, k, ny)``: k free steps from every start."""

    @jax.jit
    def run(theta: jax.Array, X0: jax.Array, Us: jax.Array) -> jax.Array:
        def one(x0: jax.Array, useq: jax.Array) -> jax.Array:
            def body(x: jax.Array, u: jax.Array) -> tuple[jax.Array, jax.Array]:
                y = g(theta, x, u)
                return rs.shift(x, y, u), y

            return jax.lax.scan(body, x0, useq)[1]

        return jax.vmap(one)(X0, Us)

    return run


def _k_step(run: Callable, theta: jax.Array, X: np.ndarray, U: np.ndarray, k: int) -> np.ndarray:
    """``ŷ(t | t−k)`` for t = 0 … T-1 from measured states ``X`` (T, nx) and inputs ``U``."""
    T = X.shape[0]
    k_eff = min(k, T)
    # For every start s, iterate k_eff steps: Yp[s, i] = ŷ(s + i | s − 1).
    Upad = np.concatenate([U, np.repeat(U[-1:], k_eff, axis=0)], axis=0)
    idx = np.arange(T)[:, None] + np.arange(k_eff)[None, :]
    Useg = jnp.asarray(Upad[idx])  # (T, k_eff, nu)
    Yp = np.asarray(run(theta, jnp.asarray(X), Useg))  # (T, k_eff, ny)
    t = np.arange(T)
    s = np.maximum(t - k_eff + 1, 0)
    return Yp[s, t - s]
