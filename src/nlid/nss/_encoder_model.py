"""Neural state space for plain input/output records: the model with an encoder.

All in normalised units (``u_n = (u - mean_u) / std_u``, likewise ``y``; the statistics of the
estimation data are stored in the model):

    state     x(k+1) = x(k) + A x(k) + B u_n(k) + F([x(k); u_n(k)])     (discrete time), or
              τ dx/dt = A x + B u_n + F([x; u_n])   integrated over a sample (Euler or RK4)
    output    y_n(k) = C x(k) + H(x(k))
    encoder   x(s)   = E w(s) + G(w(s)),  w(s) = [u_n(s-nb..s-1); y_n(s-na..s-1)]

F, H and G are :class:`nlid.MLP` networks, A, B, C, E matrices (a linear path beside each network,
as in SUBNET). With ``output_integrator=True`` the model holds ``ny`` further states ``q`` that
integrate the output map, ``q(k+1) = q(k) + s·(C x + H(x))`` and ``y_n = q``, for systems whose
output is the integral of a velocity (the scale ``s`` is the spread of the output's increments
in the estimation data, so the network works on numbers of order one); the encoder then starts
``q`` at the last output sample of its window plus a learnt correction.

The state is never measured: the encoder estimates it from the ``max(na, nb)`` samples that
precede the start of every simulation.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..blocks._mlp import MLP
from ..core._export import (
    ACTIVATION_SOURCE,
    CHECK_SOURCE,
    MLP_SOURCE,
    RK_SOURCE,
    NumpyModuleWriter,
    check_export,
    mlp_arrays,
)
from ..core._model_base import (
    IdentifiedModel,
    is_simulation_horizon,
    model_meta_state,
    restore_model_meta,
)
from ..core._serialize import register
from ..core._statespace import StateSpaceForm
from ..data._data import IOData
from ..data._validation import as_float_array, check_finite, check_positive
from ._model import (
    STATE_FCN_SOURCE,
    _as_key,
    _names,
    array_getter,
    net_from_state,
    net_state,
    restore_training_state,
    state_list,
    training_state,
    with_core,
)

__all__ = ["EncoderCore", "EncoderStateSpace", "INTEGRATORS"]

# Butcher tableaux (lower triangle without the zero first row, weights) of the fixed-step
# integrators of continuous-time models.
INTEGRATORS: dict[str, tuple[tuple[tuple[float, ...], ...], tuple[float, ...]]] = {
    "euler": ((), (1.0,)),
    "rk4": (((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1 / 6, 1 / 3, 1 / 3, 1 / 6)),
}


def _glorot(key: jax.Array, n_out: int, n_in: int) -> jax.Array:
    lim = np.sqrt(6.0 / (n_in + n_out))
    return jax.random.uniform(key, (n_out, n_in), minval=-lim, maxval=lim)


class EncoderCore(eqx.Module):
    """The differentiable part of :class:`EncoderStateSpace`, in normalised units.

    Leaves are the learnable arrays; the structure is static. Methods are unbatched and pure.
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array
    E: jax.Array
    state_net: MLP
    output_net: MLP
    encoder_net: MLP
    nx: int = eqx.field(static=True)
    nu: int = eqx.field(static=True)
    ny: int = eqx.field(static=True)
    na: int = eqx.field(static=True)
    nb: int = eqx.field(static=True)
    integrator: bool = eqx.field(static=True)
    increment_scale: float = eqx.field(static=True)
    continuous: bool = eqx.field(static=True)
    method: str = eqx.field(static=True)
    substeps: int = eqx.field(static=True)
    time_scale: float = eqx.field(static=True)

    @property
    def n_states(self) -> int:
        """States of the model: ``nx`` (plus ``ny`` integrator states)."""
        return self.nx + (self.ny if self.integrator else 0)

    def field(self, z: jax.Array, u: jax.Array) -> jax.Array:
        """The increment of every state over one sample (discrete) or τ·dz/dt (continuous)."""
        x = z[: self.nx]
        dx = self.A @ x + self.B @ u + self.state_net(jnp.concatenate([x, u]))
        if not self.integrator:
            return dx
        return jnp.concatenate([dx, self.increment_scale * self._map(x)])

    def _map(self, x: jax.Array) -> jax.Array:
        return self.C @ x + self.output_net(x)

    def step(self, z: jax.Array, u: jax.Array, dt: float) -> jax.Array:
        """State one sample later (``dt`` is the sample period; used by continuous time)."""
        if not self.continuous:
            return z + self.field(z, u)
        a_lower, b = INTEGRATORS[self.method]
        h = dt / self.time_scale / self.substeps
        for _ in range(self.substeps):
            ks: list[jax.Array] = []
            for i in range(len(b)):
                zi = z
                for j, a in enumerate(a_lower[i - 1] if i else ()):
                    if a:
                        zi = zi + a * ks[j]
                ks.append(h * self.field(zi, u))
            z = z + sum(bi * k for bi, k in zip(b, ks, strict=True))
        return z

    def output(self, z: jax.Array) -> jax.Array:
        """Normalised outputs of the state ``z``."""
        if self.integrator:
            return z[self.nx:]
        return self._map(z)

    def encode(self, u_past: jax.Array, y_past: jax.Array) -> jax.Array:
        """State at the sample after a window of ``nb`` inputs (nb, nu) and ``na`` outputs."""
        w = jnp.concatenate([u_past.reshape(-1), y_past.reshape(-1)])
        z = self.E @ w + self.encoder_net(w)
        if self.integrator:
            # the integrator states are the outputs: start from the last one measured
            z = z.at[self.nx:].add(y_past[-1])
        return z

    def simulate(self, z0: jax.Array, us: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
        """Free run from ``z0`` over ``us`` (L, nu): states (L, n_states), outputs (L, ny)."""

        def body(z, u):
            return self.step(z, u, dt), (z, self.output(z))

        # Unrolling a few steps per loop iteration lets XLA fuse across samples (the steps
        # are small, fixed-step Euler or RK4 included).
        _, (zs, ys) = jax.lax.scan(body, z0, us, unroll=5)
        return zs, ys


def init_core(nx: int, nu: int, ny: int, na: int, nb: int, key: Any, *,
              state_network: MLP, output_network: MLP, encoder_network: MLP,
              integrator: bool, increment_scale: float, continuous: bool, method: str,
              substeps: int, time_scale: float) -> EncoderCore:
    """A fresh :class:`EncoderCore` with weights drawn from ``key``.

    The state network's output layer, ``A`` and ``B`` start at zero: the untrained model holds
    the encoded state, so its first truncated simulations are constant outputs (a loss of
    order one in normalised units) instead of random dynamics that grow over the horizon;
    every other array follows its network's initialiser (Glorot for the matrices).
    """
    ks = jax.random.split(_as_key(key), 5)
    n_states = nx + (ny if integrator else 0)
    nw = nb * nu + na * ny
    f = state_network.build(nx + nu, nx, key=ks[0])
    f = eqx.tree_at(lambda n: (n.weights[-1], n.biases[-1]), f,
                    (jnp.zeros_like(f.weights[-1]), jnp.zeros_like(f.biases[-1])))
    h = output_network.build(nx, ny, key=ks[1])
    g = encoder_network.build(nw, n_states, key=ks[2])
    return EncoderCore(
        A=jnp.zeros((nx, nx)), B=jnp.zeros((nx, nu)),
        C=_glorot(ks[3], ny, nx), E=_glorot(ks[4], n_states, nw), state_net=f, output_net=h,
        encoder_net=g, nx=nx, nu=nu, ny=ny, na=na, nb=nb, integrator=bool(integrator),
        increment_scale=float(increment_scale), continuous=bool(continuous), method=method,
        substeps=int(substeps), time_scale=float(time_scale))


@functools.partial(jax.jit, static_argnums=(4,))
def _run(core: EncoderCore, u_past: jax.Array, y_past: jax.Array, us: jax.Array, dt: float):
    """Encode, then simulate: states and outputs from the window's end on."""
    return core.simulate(core.encode(u_past, y_past), us, dt)


@functools.partial(jax.jit, static_argnums=(3,))
def _run_from(core: EncoderCore, z0: jax.Array, us: jax.Array, dt: float):
    return core.simulate(z0, us, dt)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _predict_k(core: EncoderCore, u: jax.Array, y: jax.Array, k: int, dt: float) -> jax.Array:
    """k-step predictions ŷ(t | y up to t-k) for t = n+k-1 .. N-1 (normalised)."""
    n = max(core.na, core.nb)
    starts = jnp.arange(n, u.shape[0] - k + 1)

    def one(s):
        up = jax.lax.dynamic_slice_in_dim(u, s - core.nb, core.nb)
        yp = jax.lax.dynamic_slice_in_dim(y, s - core.na, core.na)
        uu = jax.lax.dynamic_slice_in_dim(u, s, k)
        return core.simulate(core.encode(up, yp), uu, dt)[1][-1]

    return jax.lax.map(one, starts, batch_size=256)


@register
class EncoderStateSpace(IdentifiedModel):
    """Neural state-space model of an input/output record, with an encoder of the initial state.

    Built and trained by :func:`nlid.nlssest_io`; see :mod:`nlid.nss._encoder_model` for the
    equations. The state is internal (normalised coordinates); the encoder estimates it from the
    ``n_window = max(na, nb)`` samples before a simulation starts.

    Args:
        core: the trained :class:`EncoderCore`.
        Ts: sample time of the estimation data.
        u_mean, u_std, y_mean, y_std: the normalisation of the inputs and outputs.
        input_names, output_names, input_units, output_units, name: metadata.

    Attributes:
        core: the networks and matrices (normalised units).
        process_noise: (nx, nx) covariance of the one-step state mismatch on the estimation
            data, encoder(k+1) - f(encoder(k), u(k)) (the default ``Q`` of :meth:`state_space`).
        training_history: ``"train_loss"`` and ``"validation_loss"`` per epoch (normalised MSE).
    """

    estimates_initial_state = True

    def __init__(self, core: EncoderCore, Ts: float, *, u_mean: Any, u_std: Any, y_mean: Any,
                 y_std: Any, input_names: Sequence[str] | None = None,
                 output_names: Sequence[str] | None = None,
                 input_units: Sequence[str] | None = None,
                 output_units: Sequence[str] | None = None, name: str = "") -> None:
        if not isinstance(core, EncoderCore):
            raise TypeError(f"'core' must be an EncoderCore; got {type(core).__name__}")
        self.core = core
        nu, ny = core.nu, core.ny
        self.u_mean = _stat(u_mean, nu, "u_mean")
        self.u_std = _stat(u_std, nu, "u_std", positive=True)
        self.y_mean = _stat(y_mean, ny, "y_mean")
        self.y_std = _stat(y_std, ny, "y_std", positive=True)
        states = [f"x{i + 1}" for i in range(core.nx)] + (
            [f"q{i + 1}" for i in range(ny)] if core.integrator else [])
        self._init_metadata(Ts=check_positive(Ts, "Ts"), nx=core.n_states, nu=nu, ny=ny,
                            state_names=states,
                            input_names=_names(input_names, nu, "input_names"),
                            output_names=_names(output_names, ny, "output_names"),
                            input_units=_names(input_units, nu, "input_units"),
                            output_units=_names(output_units, ny, "output_units"), name=name)
        self.process_noise: np.ndarray | None = None
        self.training_history: dict[str, list[float]] = {"train_loss": [], "validation_loss": []}

    # ------------------------------------------------------------------ structure
    @property
    def n_window(self) -> int:
        """Samples the encoder reads before the first simulated one, ``max(na, nb)``."""
        return max(self.core.na, self.core.nb)

    @property
    def continuous(self) -> bool:
        """Whether the state equation is a differential equation (integrated per sample)."""
        return self.core.continuous

    @property
    def n_params(self) -> int:
        """Number of learnable values (matrices and network weights)."""
        leaves = jax.tree_util.tree_leaves(eqx.filter(self.core, eqx.is_inexact_array))
        return int(sum(a.size for a in leaves))

    def with_core(self, core: EncoderCore) -> EncoderStateSpace:
        """A copy of this model with other weights (same structure)."""
        return with_core(self, core)

    def _norm_u(self, u: np.ndarray) -> np.ndarray:
        return (u - self.u_mean) / self.u_std

    def _norm_y(self, y: np.ndarray) -> np.ndarray:
        return (y - self.y_mean) / self.y_std

    def _denorm_y(self, y: Any) -> np.ndarray:
        return np.asarray(y) * self.y_std + self.y_mean

    def _dt(self, data_or_u: Any) -> float:
        return float(data_or_u.Ts) if isinstance(data_or_u, IOData) else self.Ts

    def _windows(self, data: IOData) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per experiment, the normalised encoder window (u_past, y_past) before n_window."""
        self._check_data(data)
        n, c = self.n_window, self.core
        out = []
        for i, (y, u) in enumerate(zip(data.ys, data.us, strict=True)):
            if y.shape[0] <= n:
                raise ValueError(f"'data': experiment {i} has {y.shape[0]} samples; the encoder "
                                 f"reads the first {n} and at least one more is simulated")
            yw = y[n - c.na:n]
            if not np.all(np.isfinite(yw)):
                raise ValueError(f"'data': the encoder window (samples 0..{n - 1}) of experiment "
                                 f"{i} holds non-finite outputs")
            out.append((self._norm_u(u[n - c.nb:n]), self._norm_y(yw)))
        return out

    def encode(self, data: IOData) -> list[np.ndarray]:
        """The encoder's state estimate at sample ``n_window`` of every experiment.

        Args:
            data: IOData with the model's inputs and outputs.

        Returns:
            One (nx,) state per experiment, the state at sample ``n_window`` (it starts a filter
            run on ``data[n_window:]``, see :meth:`state_space`).

        Raises:
            ValueError: an experiment is not longer than the window, or its window holds
                non-finite outputs.
        """
        return [np.asarray(self.core.encode(jnp.asarray(up), jnp.asarray(yp)))
                for up, yp in self._windows(data)]

    # ------------------------------------------------------------------ simulation
    def simulate(self, data_or_u: Any, x0: Any = None, *, return_states: bool = False) -> Any:
        """Free-run simulation.

        Args:
            data_or_u: IOData or an (N, nu) input array.
            x0: ``None``, ``"encoder"`` or ``"estimate"`` (all the same, IOData only): the
                encoder estimates the state at sample ``n_window`` from the samples before it
                and the model runs free from there; the first ``n_window`` outputs (the window
                the encoder reads, not simulated) repeat the first simulated output. Or an
                (nx,) state (or a list, one per experiment) at sample 0, or ``"zero"`` (the
                state 0): the whole record is simulated from it (needed for an input array).
            return_states: also return the states, one (N, nx) array per experiment (held at
                the encoded state over the window).

        Returns:
            IOData of the simulated outputs (and the list of states).

        Raises:
            ValueError: channels or sizes differ from the model's, an input array without an
                explicit ``x0``, or an experiment not longer than the encoder window.
        """
        us = self._input_records(data_or_u)
        dt = self._dt(data_or_u)
        encoder = x0 is None or (isinstance(x0, str) and x0 in ("encoder", "estimate"))
        zs, ys = [], []
        if encoder:
            if not isinstance(data_or_u, IOData):
                raise ValueError("'x0': simulating an input array needs an initial state (an "
                                 f"({self.nx},) array or 'zero'); the encoder needs IOData with "
                                 "the measured outputs")
            n = self.n_window
            for (up, yp), u in zip(self._windows(data_or_u), us, strict=True):
                z, y = _run(self.core, jnp.asarray(up), jnp.asarray(yp),
                            jnp.asarray(self._norm_u(u[n:])), dt)
                z, y = np.asarray(z), np.asarray(y)
                zs.append(np.concatenate([np.repeat(z[:1], n, axis=0), z]))
                ys.append(np.concatenate([np.repeat(y[:1], n, axis=0), y]))
        else:
            for z0, u in zip(self._explicit_x0(x0, len(us)), us, strict=True):
                z, y = _run_from(self.core, jnp.asarray(z0), jnp.asarray(self._norm_u(u)), dt)
                zs.append(np.asarray(z))
                ys.append(np.asarray(y))
        ys = [self._denorm_y(y) for y in ys]
        if isinstance(data_or_u, IOData):
            out = self._output_data(ys, like=data_or_u)
        else:
            out = IOData(ys[0], us[0], self.Ts, output_names=self.output_names,
                         output_units=self.output_units, input_names=self.input_names,
                         input_units=self.input_units, name=self.name, missing="keep")
        return (out, zs) if return_states else out

    def _explicit_x0(self, x0: Any, n_exp: int) -> list[np.ndarray]:
        if isinstance(x0, str):
            if x0 == "zero":
                return [np.zeros(self.nx)] * n_exp
            raise ValueError(f"'x0' must be None, 'encoder', 'estimate', 'zero' or an "
                             f"({self.nx},) array; got {x0!r}")
        return state_list(x0, self.nx, n_exp)

    def predict(self, data: IOData, horizon: Any = 1) -> IOData:
        """k-step-ahead prediction: ``ŷ(t)`` from the outputs up to ``t - k`` and the inputs.

        For every ``t``, the encoder reads the window that ends at sample ``t - k`` and the
        model runs ``k`` steps. Samples before ``n_window + k - 1`` have no full k-step past:
        there the free run from sample ``n_window`` is returned (as :meth:`simulate`).

        Args:
            data: IOData with the model's inputs and outputs.
            horizon: ``k`` (a positive integer); ``None`` or ``inf`` simulate.

        Returns:
            IOData of the predicted outputs.
        """
        if is_simulation_horizon(horizon):
            return self.simulate(data)
        k = int(horizon)
        sim = self.simulate(data)
        n = self.n_window
        ys = []
        for y_sim, y, u in zip(sim.ys, data.ys, data.us, strict=True):
            out = np.array(y_sim)
            if y.shape[0] - n >= k:
                yn = np.where(np.isfinite(y), self._norm_y(y), 0.0)
                pred = _predict_k(self.core, jnp.asarray(self._norm_u(u)), jnp.asarray(yn), k,
                                  float(data.Ts))
                out[n + k - 1:] = self._denorm_y(pred)
            ys.append(out)
        return self._output_data(ys, like=data)

    # ------------------------------------------------------------------ hand-off
    def transition(self, Ts: float | None = None):
        """``f(x, u) -> x_next`` in the model's units (raw input); jitted and differentiable."""
        dt = self.Ts if Ts is None else check_positive(Ts, "Ts")
        core, mu, su = self.core, jnp.asarray(self.u_mean), jnp.asarray(self.u_std)

        @jax.jit
        def f(x, u):
            x, u = jnp.asarray(x, jnp.float64), jnp.asarray(u, jnp.float64)
            return core.step(x, (u - mu) / su, dt)

        return f

    def measurement(self):
        """``h(x, u) -> y`` in the data's units; jitted."""
        core, my, sy = self.core, jnp.asarray(self.y_mean), jnp.asarray(self.y_std)

        @jax.jit
        def h(x, u):
            return core.output(jnp.asarray(x, jnp.float64)) * sy + my

        return h

    def state_space(self, *, Q: Any = None, R: Any = None, x0: Any = None, P0: Any = None,
                    Ts: float | None = None) -> StateSpaceForm:
        """The model as ``x+ = f(x, u) + w``, ``y = h(x, u) + v`` for the state estimators.

        Args:
            Q: process-noise covariance (nx, nx); default :attr:`process_noise` (the one-step
                mismatch of the encoded states on the estimation data).
            R: measurement-noise covariance (ny, ny); default :attr:`noise_variance`.
            x0: initial state (nx,) of the estimators; default the mean state along the
                estimation data. For a record ``d``, ``model.encode(d)[0]`` is the state at
                sample ``n_window``: run the filter on ``d[model.n_window:]`` from it.
            P0: initial state covariance (nx, nx); default the spread of the states along the
                estimation data.
            Ts: continuous time: the sample period ``f`` integrates over (default the
                model's ``Ts``).

        Returns:
            :class:`nlid.StateSpaceForm`.

        Raises:
            ValueError: no ``Q`` given and the model has no process noise.
        """
        if Q is None:
            if self.process_noise is None:
                raise ValueError("'Q' is needed: this model has no process-noise estimate; "
                                 "pass Q=...")
            Q = self.process_noise
        R = self.noise_variance if R is None else R
        dt = self.Ts if Ts is None else check_positive(Ts, "Ts")
        if not self.continuous and not np.isclose(dt, self.Ts, rtol=1e-12, atol=0):
            raise ValueError(f"'Ts' = {dt:g} differs from the discrete-time model's "
                             f"Ts = {self.Ts:g}")
        kwargs = {"Q": np.array(Q, dtype=float), "R": np.array(R, dtype=float),
                  "x0": None if x0 is None else np.array(x0, dtype=float),
                  "P0": None if P0 is None else np.array(P0, dtype=float),
                  "Ts": float(dt) if self.continuous else None}
        return self._state_space_form(self.transition(dt), self.measurement(), kwargs=kwargs,
                                      Q=Q, R=R, x0=x0, P0=P0, Ts=dt)

    # ------------------------------------------------------------------ saving
    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Metadata and arrays of the nlid file: structure, matrices, networks, statistics."""
        arrays: dict[str, np.ndarray] = {}
        meta = model_meta_state(self, arrays)
        c = self.core
        meta["structure"] = {
            "nx": c.nx, "nu": c.nu, "ny": c.ny, "na": c.na, "nb": c.nb,
            "integrator": c.integrator, "increment_scale": c.increment_scale,
            "continuous": c.continuous, "method": c.method, "substeps": c.substeps,
            "time_scale": c.time_scale,
        }
        for k in ("A", "B", "C", "E"):
            arrays[k] = np.asarray(getattr(c, k), dtype=np.float64)
        for k in ("u_mean", "u_std", "y_mean", "y_std"):
            arrays[k] = np.asarray(getattr(self, k), dtype=np.float64)
        meta["networks"] = {label: net_state(label, getattr(c, f"{label}_net"), arrays)
                            for label in ("state", "output", "encoder")}
        training_state(self, meta, arrays)
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> EncoderStateSpace:
        arr = array_getter(arrays, cls.__name__)
        st = meta["structure"]
        nets = {label: net_from_state(label, meta["networks"][label], arr)
                for label in ("state", "output", "encoder")}
        method = str(st["method"])
        if method not in INTEGRATORS:
            raise ValueError(f"the file's integration method {method!r} is unknown")
        core = EncoderCore(
            A=jnp.asarray(arr("A")), B=jnp.asarray(arr("B")), C=jnp.asarray(arr("C")),
            E=jnp.asarray(arr("E")), state_net=nets["state"], output_net=nets["output"],
            encoder_net=nets["encoder"], nx=int(st["nx"]), nu=int(st["nu"]), ny=int(st["ny"]),
            na=int(st["na"]), nb=int(st["nb"]), integrator=bool(st["integrator"]),
            increment_scale=float(st["increment_scale"]), continuous=bool(st["continuous"]),
            method=method, substeps=int(st["substeps"]), time_scale=float(st["time_scale"]))
        m = cls(core, float(arr("Ts")), u_mean=arr("u_mean"), u_std=arr("u_std"),
                y_mean=arr("y_mean"), y_std=arr("y_std"))
        restore_model_meta(m, meta, arrays)
        restore_training_state(m, meta, arr)
        return m

    def export_python(self, path: str | Path, *, weights: Literal["embed", "npz"] = "embed",
                      Q: Any = None, check: bool = True) -> Path:
        """Write a standalone NumPy module with the state, measurement and encoder functions.

        The module defines ``state_fcn(x, u)``, ``state_jacobian(x, u) -> (A, B)``,
        ``measurement_fcn(x, u)``, ``measurement_jacobian(x, u) -> (C, D)`` (raw units, as
        :meth:`state_space`), ``encoder_fcn(u_past, y_past)`` (the state after a window of
        ``NB`` inputs and ``NA`` outputs, oldest first), the sizes, names, and the noise
        covariances. It imports only NumPy.

        Args:
            path: the ``.py`` file to write.
            weights: ``"embed"`` (literals in the module) or ``"npz"`` (a sidecar file).
            Q: process noise written to the module (default :attr:`process_noise`).
            check: compare the written module with the model's JAX form once (TypeError and
                the file removed on a difference).

        Returns:
            Path of the module.
        """
        c = self.core
        w = NumpyModuleWriter(
            f"Exported nlid encoder neural state-space model {self.name!r} (nx={self.nx}, "
            f"nu={self.nu}, ny={self.ny}).",
            "x(k+1) = f(x(k), u(k)) and y(k) = h(x(k)) of the identified model, inputs and "
            "outputs in the data's units (normalised inside); encoder_fcn gives the state after "
            "a window of past inputs and outputs.")
        w.add_arrays({"A": c.A, "B": c.B, "C": c.C, "E": c.E, "U_MEAN": self.u_mean,
                      "U_STD": self.u_std, "Y_MEAN": self.y_mean, "Y_STD": self.y_std})
        for label in ("state", "output", "encoder"):
            net = getattr(c, f"{label}_net")
            w.add_arrays(mlp_arrays(label, net.weights, net.biases))
        Qx = self.process_noise if Q is None else np.asarray(Q, float)
        for k, v in (("NX", self.nx), ("NU", self.nu), ("NY", self.ny), ("TS", float(self.Ts)),
                     ("NXD", c.nx), ("NA", c.na), ("NB", c.nb),
                     ("INCREMENT_SCALE", c.increment_scale), ("INTEGRATOR", c.integrator),
                     ("STATE_NAMES", self.state_names), ("INPUT_NAMES", self.input_names),
                     ("OUTPUT_NAMES", self.output_names)):
            w.add_constant(k, v)
        w.add_constant("MEASUREMENT_NOISE", np.asarray(self.noise_variance, float))
        w.add_constant("PROCESS_NOISE", None if Qx is None else np.asarray(Qx, float))
        for src in (ACTIVATION_SOURCE, MLP_SOURCE, CHECK_SOURCE):
            w.add_source(src)
        acts = {label: getattr(c, f"{label}_net").activation
                for label in ("state", "output", "encoder")}
        nl = {label: len(getattr(c, f"{label}_net").weights)
              for label in ("state", "output", "encoder")}
        w.add_source(f'''
def _map(x):
    """Normalised output map C x + H(x) and its Jacobian."""
    out, jac = _mlp(x, "output", {nl["output"]}, {acts["output"]!r})
    return _P["C"] @ x + out, _P["C"] + jac


def _field(z, u):
    """Increment of the state (raw input u) and its Jacobians w.r.t. z and u."""
    x, un = z[:NXD], (u - _P["U_MEAN"]) / _P["U_STD"]
    out, jac = _mlp(np.concatenate([x, un]), "state", {nl["state"]}, {acts["state"]!r})
    dx = _P["A"] @ x + _P["B"] @ un + out
    jx = np.zeros((NX, NX))
    jx[:NXD, :NXD] = _P["A"] + jac[:, :NXD]
    ju = np.zeros((NX, NU))
    ju[:NXD] = (_P["B"] + jac[:, NXD:]) / _P["U_STD"]
    if not INTEGRATOR:
        return dx, jx, ju
    g, gj = _map(x)
    jx[NXD:, :NXD] = INCREMENT_SCALE * gj
    return np.concatenate([dx, INCREMENT_SCALE * g]), jx, ju
''')
        if c.continuous:
            a_lower, b = INTEGRATORS[c.method]
            rows = [[0.0] * len(b)] + [list(r) + [0.0] * (len(b) - len(r)) for r in a_lower]
            w.add_constant("N_SUBSTEPS", c.substeps)
            w.add_constant("TIME_SCALE", c.time_scale)
            w.add_constant("RK_A", [tuple(r) for r in rows])
            w.add_constant("RK_B", [float(v) for v in b])
            w.add_source(RK_SOURCE)
            w.add_source('''
def _state(z, u):
    # tau dz/dt = field(z, u): N_SUBSTEPS fixed steps over one sample period, input held
    def rhs(z_, u_):
        f, fx, fu = _field(z_, u_)
        return f / TIME_SCALE, fx / TIME_SCALE, fu / TIME_SCALE
    return _rk_step(rhs, z, u, TS, N_SUBSTEPS, RK_A, RK_B)
''')
        else:
            w.add_source('''
def _state(z, u):
    f, fx, fu = _field(z, u)
    return z + f, np.eye(NX) + fx, fu
''')
        w.add_source('''
def _output(z):
    if INTEGRATOR:
        c = np.zeros((NY, NX))
        c[:, NXD:] = np.eye(NY)
        return z[NXD:], c
    y, c = _map(z)
    return y, c
''')
        w.add_source(STATE_FCN_SOURCE)
        w.add_source(f'''
def measurement_fcn(x, u):
    """Outputs y = h(x) in the data's units."""
    x, u = _check(x, u)
    return _output(x)[0] * _P["Y_STD"] + _P["Y_MEAN"]


def measurement_jacobian(x, u):
    """(C, D) = (dh/dx, dh/du) at (x, u)."""
    x, u = _check(x, u)
    return _P["Y_STD"][:, None] * _output(x)[1], np.zeros((NY, NU))


def encoder_fcn(u_past, y_past):
    """State after a window of NB inputs (NB, NU) and NA outputs (NA, NY), oldest first."""
    up = (np.asarray(u_past, dtype=np.float64).reshape(NB, NU) - _P["U_MEAN"]) / _P["U_STD"]
    yp = (np.asarray(y_past, dtype=np.float64).reshape(NA, NY) - _P["Y_MEAN"]) / _P["Y_STD"]
    w = np.concatenate([up.reshape(-1), yp.reshape(-1)])
    z = _P["E"] @ w + _mlp(w, "encoder", {nl["encoder"]}, {acts["encoder"]!r})[0]
    if INTEGRATOR:
        z[NXD:] += yp[-1]
    return z
''')
        out = w.write(path, weights=weights)
        if check:
            check_export(out, self.state_space(Q=np.zeros((self.nx, self.nx))))
        return out

    # ------------------------------------------------------------------ display
    def _repr_structure(self) -> list[str]:
        c = self.core
        return [f"continuous={c.continuous}", f"nx={self.nx}", f"na={c.na}", f"nb={c.nb}"]

    def _summary_header(self) -> list[str]:
        c = self.core
        kind = "Continuous-time" if c.continuous else "Discrete-time"
        lines = [f"{kind} encoder neural state-space model with {self.ny} outputs, "
                 f"{self.nx} states and {self.nu} inputs (normalised inside)"]
        if c.continuous:
            lines.append(f"     tau dx/dt = A x + B u + F(x,u)   ({c.method}, {c.substeps} "
                         f"step(s) per sample, tau = {c.time_scale:g} s)")
        else:
            lines.append("     x(t+1) = x(t) + A x(t) + B u(t) + F(x(t),u(t))")
        if c.integrator:
            lines += ["     q(t+1) = q(t) + s (C x(t) + H(x(t)))", "       y(t) = q(t) + e(t)"]
        else:
            lines.append("       y(t) = C x(t) + H(x(t)) + e(t)")
        lines.append(f"     x(t0) = E w + G(w), w = past {c.nb} inputs and {c.na} outputs")
        lines.append("")
        for label, net in (("F", c.state_net), ("H", c.output_net), ("G", c.encoder_net)):
            lines.append(f"{label}: hidden layers {list(net.layers)}, {net.activation}")
        lines.append(f"Inputs: {', '.join(self.input_names)}")
        lines.append(f"Outputs: {', '.join(self.output_names)}")
        lines.append(f"Sample time: {self.Ts:g} seconds")
        lines.append(f"Number of learnables: {self.n_params}")
        return lines


def _stat(v: Any, n: int, arg: str, *, positive: bool = False) -> np.ndarray:
    a = as_float_array(v, arg).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"{arg!r} must have {n} entries; got shape {np.shape(v)}")
    check_finite(a, arg)
    if positive and np.any(a <= 0):
        raise ValueError(f"{arg!r} must be positive; got {a.tolist()}")
    return a
