"""Neural state-space models (MATLAB's ``idNeuralStateSpace``).

Discrete time:   ``x(k+1) = x(k) + N(x(k), u(k))`` (residual form, default) or ``N(x, u)``.
Continuous time: ``dx/dt = N(x, u)`` integrated over each sample period with diffrax, the input
held constant (``"zoh"``) or interpolated linearly (``"foh"``) between samples.
Outputs:         ``y = [x; H(x)]`` (or ``H(x, u)`` with feedthrough): every state is measured and
the optional extra outputs come from an output network.

The model is output-error: no process noise enters the training. After estimation a process-noise
covariance can be computed from simulated-minus-measured states (the MathWorks example's
``XCov``) and handed to the state estimators through :meth:`NeuralStateSpace.state_space`.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import diffrax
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
from ..core._model_base import IdentifiedModel, model_meta_state, restore_model_meta
from ..core._serialize import register
from ..core._statespace import StateSpaceForm
from ..data._data import IOData
from ..data._validation import as_float_array, check_finite, check_positive

__all__ = ["NeuralStateSpace"]

# Explicit Runge-Kutta solvers usable for continuous-time models (fixed steps or adaptive).
_SOLVERS: dict[str, type[diffrax.AbstractERK]] = {
    "euler": diffrax.Euler,
    "heun": diffrax.Heun,
    "midpoint": diffrax.Midpoint,
    "ralston": diffrax.Ralston,
    "bosh3": diffrax.Bosh3,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
}


def _as_key(key: Any) -> jax.Array:
    if isinstance(key, (bool, np.bool_)) or key is None:
        raise TypeError(f"'key' must be an int seed or a jax PRNG key; got {key!r}")
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key))
    return jnp.asarray(key)


class NSSCore(eqx.Module):
    """The differentiable part of a neural state-space model: the networks and the structure.

    Everything but the network weights is static, so the core is a pytree whose leaves are the
    learnable arrays (what :func:`nlid.nlssest` trains). Methods are unbatched and pure.
    """

    state_net: MLP
    output_net: MLP | None
    nx: int = eqx.field(static=True)
    nu: int = eqx.field(static=True)
    continuous: bool = eqx.field(static=True)
    residual: bool = eqx.field(static=True)
    feedthrough: bool = eqx.field(static=True)
    intersample: str = eqx.field(static=True)
    solver: str = eqx.field(static=True)
    steps_per_sample: int | None = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)

    def rhs(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """The state network N(x, u): the increment (discrete) or the derivative (continuous)."""
        return self.state_net(jnp.concatenate([x, u]))

    def step(self, x: jax.Array, u: jax.Array, u_next: jax.Array, dt: float, *,
             forward_mode: bool = False) -> jax.Array:
        """State one sample period later; ``u_next`` is only used by continuous time with FOH.

        ``forward_mode`` makes a continuous-time step differentiable by ``jax.jacfwd`` (used by
        the state estimators) instead of reverse mode (training).
        """
        if not self.continuous:
            n = self.rhs(x, u)
            return x + n if self.residual else n
        if self.intersample == "foh":
            def field(t, y, args):  # linear interpolation of the input over [0, dt]
                return self.rhs(y, u + (t / dt) * (u_next - u))
        else:
            def field(t, y, args):
                return self.rhs(y, u)
        solver = _SOLVERS[self.solver]()
        if self.steps_per_sample is None:
            ctrl = diffrax.PIDController(rtol=self.rtol, atol=self.atol)
            dt0, max_steps = dt / 4.0, 4096
        else:
            # StepTo puts the step boundaries exactly on the grid (no rounding of t1).
            n = self.steps_per_sample
            ctrl = diffrax.StepTo(ts=np.linspace(0.0, dt, n + 1))
            dt0, max_steps = None, n
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field), solver, 0.0, dt, dt0, x,
            saveat=diffrax.SaveAt(t1=True), stepsize_controller=ctrl, max_steps=max_steps,
            adjoint=diffrax.ForwardMode() if forward_mode else diffrax.RecursiveCheckpointAdjoint(),
        )
        return sol.ys[-1]

    def output(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """All outputs ``[x; H(x)]`` (``H(x, u)`` with feedthrough)."""
        if self.output_net is None:
            return x
        z = jnp.concatenate([x, u]) if self.feedthrough else x
        return jnp.concatenate([x, self.output_net(z)])

    def simulate(self, x0: jax.Array, us: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
        """Free run from ``x0`` over inputs ``us`` (L, nu): states (L, nx) and outputs (L, ny)."""
        u_next = jnp.concatenate([us[1:], us[-1:]], axis=0)  # held after the last sample

        def body(x, uu):
            u, un = uu
            return self.step(x, u, un, dt), (x, self.output(x, u))

        # Unrolling a few discrete steps per loop iteration lets XLA fuse across samples
        # (about 1.5x faster training on CPU); a diffrax step is already large.
        _, (xs, ys) = jax.lax.scan(body, x0, (us, u_next), unroll=1 if self.continuous else 5)
        return xs, ys


@functools.partial(jax.jit, static_argnums=(3,))
def _simulate_many(core: NSSCore, x0s: jax.Array, us: jax.Array, dt: float):
    return jax.vmap(core.simulate, in_axes=(0, 0, None))(x0s, us, dt)


@register
class NeuralStateSpace(IdentifiedModel):
    """Neural state-space model ``x+ = x + N(x, u)`` (or ``dx/dt = N(x, u)``), ``y = [x; H(x)]``.

    Args:
        nx: number of states (all measured: they are the first ``nx`` outputs).
        nu: number of inputs.
        ny: number of outputs, ``>= nx``; outputs ``nx+1..ny`` come from the output network.
            Default ``nx``.
        Ts: sample time; ``0`` for a continuous-time model.
        state_network: :class:`nlid.MLP` for N, input ``[x; u]`` (nx + nu), output nx. An unbuilt
            specification is built here; a built network must have exactly these sizes.
            Default ``MLP((64, 64), "tanh")`` (the toolbox default).
        output_network: :class:`nlid.MLP` for H, input ``x`` (or ``[x; u]`` with
            ``feedthrough``), output ``ny - nx``. Only when ``ny > nx``; default as the state
            network.
        key: seed (int) or jax PRNG key for the initial weights (required).
        residual: discrete time only: ``x+ = x + N(x, u)`` (True, default) or ``x+ = N(x, u)``.
        state_init: ``"identity"`` (default): an unbuilt state network gets a zero output layer
            (weights and biases; the hidden layers follow its ``weights_init``), so the
            untrained model holds its state, ``x+ = x`` (``dx/dt = 0`` in continuous time), and
            training starts from the trivial model instead of random dynamics. Training from
            this start is far less dependent on ``key`` and reaches better simulation fits.
            Not applied to the non-residual form, where a zero output layer would be a constant
            map. ``"random"``: every layer follows ``weights_init``. A built state network is
            always used as given.
        feedthrough: whether H also sees ``u`` (default False, as the toolbox).
        input_intersample: continuous time: ``"zoh"`` (default) or ``"foh"`` input between
            samples in simulation and training. :meth:`state_space` and :meth:`export_python`
            always hold the input (their ``f(x, u)`` sees only the current input).
        ode_solver: continuous time: diffrax explicit Runge-Kutta solver name (``"tsit5"``
            default, ``"dopri5"``, ``"dopri8"``, ``"bosh3"``, ``"heun"``, ``"midpoint"``,
            ``"ralston"``, ``"euler"``).
        steps_per_sample: continuous time: equal solver steps per sample period (default 2), or
            ``None`` for adaptive steps with ``rtol``/``atol``.
        rtol, atol: tolerances of the adaptive solver.
        state_names, input_names, output_names, input_units, output_units, name: metadata;
            :func:`nlid.nlssest` copies the channel names and units from the estimation data.

    Attributes:
        core: the :class:`NSSCore` pytree (networks and structure) used by training.
        process_noise: (nx, nx) covariance of simulated minus measured states (set by
            :func:`nlid.nlssest` on the estimation data; see :meth:`process_noise_covariance`).
        training_history: dict with ``"train_loss"`` and ``"validation_loss"`` per epoch.
    """

    estimates_initial_state = True

    def __init__(
        self,
        nx: int,
        nu: int = 1,
        ny: int | None = None,
        Ts: float = 1.0,
        *,
        state_network: MLP | None = None,
        output_network: MLP | None = None,
        key: Any,
        residual: bool = True,
        state_init: Literal["identity", "random"] = "identity",
        feedthrough: bool = False,
        input_intersample: Literal["zoh", "foh"] = "zoh",
        ode_solver: str = "tsit5",
        steps_per_sample: int | None = 2,
        rtol: float = 1e-6,
        atol: float = 1e-8,
        state_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        output_names: Sequence[str] | None = None,
        input_units: Sequence[str] | None = None,
        output_units: Sequence[str] | None = None,
        name: str = "",
    ) -> None:
        nx = _count(nx, "nx", minimum=1)
        nu = _count(nu, "nu", minimum=0)
        ny = nx if ny is None else _count(ny, "ny", minimum=1)
        if ny < nx:
            raise ValueError(
                f"'ny' must be >= nx = {nx} (the states are the first nx outputs); got {ny}"
            )
        Ts = check_positive(Ts, "Ts", allow_zero=True)
        continuous = Ts == 0.0
        if input_intersample not in ("zoh", "foh"):
            raise ValueError(
                f"'input_intersample' must be 'zoh' or 'foh'; got {input_intersample!r}"
            )
        if ode_solver not in _SOLVERS:
            raise ValueError(f"'ode_solver' must be one of {sorted(_SOLVERS)}; got {ode_solver!r}")
        if steps_per_sample is not None:
            steps_per_sample = _count(steps_per_sample, "steps_per_sample", minimum=1)
        elif ode_solver == "euler":
            raise ValueError("'ode_solver' 'euler' has no error estimate; adaptive steps "
                             "(steps_per_sample=None) need another solver, e.g. 'tsit5'")
        rtol = check_positive(rtol, "rtol")
        atol = check_positive(atol, "atol")
        if state_init not in ("identity", "random"):
            raise ValueError(f"'state_init' must be 'identity' or 'random'; got {state_init!r}")
        k_state, k_out = jax.random.split(_as_key(key))
        state_net = _build(state_network, nx + nu, nx, k_state, "state_network",
                           f"[x; u] ({nx} + {nu})", "nx")
        if (state_init == "identity" and (state_network is None or not state_network.is_built)
                and (continuous or residual)):
            # Random output weights make the untrained model a random dynamical system whose
            # free-run simulations over long segments diverge or saturate; from that start the
            # simulation-error training lands in key-dependent poor minima. A zero output layer
            # starts from x+ = x and still trains every layer (the output layer's gradient is
            # non-zero at once, the hidden layers' from the second update on).
            state_net = eqx.tree_at(
                lambda n: (n.weights[-1], n.biases[-1]), state_net,
                (jnp.zeros_like(state_net.weights[-1]), jnp.zeros_like(state_net.biases[-1])))
        if ny > nx:
            n_in = nx + nu if feedthrough else nx
            what = f"[x; u] ({nx} + {nu})" if feedthrough else f"x ({nx})"
            output_net = _build(output_network, n_in, ny - nx, k_out, "output_network", what,
                                "ny - nx")
        else:
            if output_network is not None:
                raise ValueError(f"'output_network' given but ny = nx = {nx}: there is no extra "
                                 "output (pass ny > nx)")
            output_net = None
        self.core = NSSCore(
            state_net=state_net, output_net=output_net, nx=nx, nu=nu, continuous=continuous,
            residual=bool(residual), feedthrough=bool(feedthrough),
            intersample=input_intersample, solver=ode_solver, steps_per_sample=steps_per_sample,
            rtol=rtol, atol=atol,
        )
        if state_names is None:
            state_names = [f"x{i + 1}" for i in range(nx)]
        self._init_metadata(Ts=Ts, nx=nx, nu=nu, ny=ny, state_names=list(state_names),
                            input_names=_names(input_names, nu, "input_names"),
                            output_names=_names(output_names, ny, "output_names"),
                            input_units=_names(input_units, nu, "input_units"),
                            output_units=_names(output_units, ny, "output_units"), name=name)
        if len(self.state_names) != nx:
            raise ValueError(f"'state_names' must give {nx} name(s); got {len(self.state_names)}")
        self.process_noise: np.ndarray | None = None
        self.training_history: dict[str, list[float]] = {"train_loss": [], "validation_loss": []}

    # ------------------------------------------------------------------ structure
    @property
    def continuous(self) -> bool:
        """True for a continuous-time model (``Ts == 0``)."""
        return self.core.continuous

    @property
    def residual(self) -> bool:
        """Discrete time: whether the transition is ``x + N(x, u)``."""
        return self.core.residual

    @property
    def state_network(self) -> MLP:
        """The state network N."""
        return self.core.state_net

    @property
    def output_network(self) -> MLP | None:
        """The output network H (None when ``ny == nx``)."""
        return self.core.output_net

    @property
    def n_params(self) -> int:
        """Number of learnable weights and biases."""
        n = self.core.state_net.n_params
        return n + (self.core.output_net.n_params if self.core.output_net is not None else 0)

    def parameters(self) -> dict[str, np.ndarray]:
        """The learnables as named NumPy arrays (``state_W0``, ``state_b0``, ..., ``output_W0``)."""
        out = mlp_arrays("state", self.core.state_net.weights, self.core.state_net.biases)
        if self.core.output_net is not None:
            out.update(mlp_arrays("output", self.core.output_net.weights,
                                  self.core.output_net.biases))
        return out

    def with_core(self, core: NSSCore) -> NeuralStateSpace:
        """A copy of this model with other network weights (same structure)."""
        return with_core(self, core)

    # ------------------------------------------------------------------ simulation
    def _sample_time(self, data_or_u: Any, Ts: float | None) -> float:
        if isinstance(data_or_u, IOData):
            if Ts is not None and not np.isclose(Ts, data_or_u.Ts, rtol=1e-12, atol=0):
                raise ValueError(f"'Ts' = {Ts:g} differs from the data's Ts = {data_or_u.Ts:g}")
            return float(data_or_u.Ts)
        if not self.continuous:
            if Ts is not None and not np.isclose(Ts, self.Ts, rtol=1e-12, atol=0):
                raise ValueError(f"'Ts' = {Ts:g} differs from the model's Ts = {self.Ts:g}")
            return self.Ts
        if Ts is None:
            raise ValueError("a continuous-time model simulated from an input array needs the "
                             "sample time: pass Ts=... (or IOData)")
        return check_positive(Ts, "Ts")

    def _initial_states(self, data_or_u: Any, x0: Any, n_exp: int) -> list[np.ndarray]:
        """One (nx,) initial state per experiment (see :meth:`simulate` for the rules)."""
        measured = (isinstance(data_or_u, IOData) and data_or_u.ny == self.ny
                    and data_or_u.output_names == self.output_names)
        if x0 is None:
            x0 = "measured" if measured else "zero"
        if isinstance(x0, str):
            if x0 == "zero":
                return [np.zeros(self.nx)] * n_exp
            if x0 == "measured":
                if not measured:
                    raise ValueError("x0='measured' needs IOData holding the model's outputs "
                                     f"{self.output_names} (the first nx are the states)")
                out = [y[0, : self.nx] for y in data_or_u.ys]
                for i, x in enumerate(out):
                    if not np.all(np.isfinite(x)):
                        raise ValueError(f"x0='measured': the first state sample of experiment "
                                         f"{i} is not finite; pass x0 explicitly")
                return out
            raise ValueError(f"'x0' must be None, 'zero', 'measured', an (nx,) array or a list "
                             f"of them; got {x0!r}")
        return state_list(x0, self.nx, n_exp)

    def _estimate_x0(self, data: Any, us: list[np.ndarray], dt: float) -> list[np.ndarray]:
        """Per experiment, the initial state that minimises the simulation error."""
        from ..core._initial_state import fit_initial_state

        starts = self._initial_states(data, "measured", len(us))
        core = self.core
        out = []
        for y, u, x in zip(data.ys, us, starts, strict=True):
            uj = jnp.asarray(u)
            out.append(fit_initial_state(lambda x0, uj=uj: core.simulate(x0, uj, dt)[1], y, x))
        return out

    def simulate(
        self,
        data_or_u: Any,
        x0: Any = None,
        *,
        return_states: bool = False,
        Ts: float | None = None,
    ) -> Any:
        """Free-run simulation.

        Args:
            data_or_u: IOData (its inputs are used) or an (N, nu) input array.
            x0: initial state: an (nx,) array, a list with one per experiment, ``"zero"``,
                ``"measured"`` (the first measured state sample of each experiment, from data
                holding the model's outputs) or ``"estimate"`` (per experiment, the state that
                minimises the simulation error of all outputs, searched from the measured one).
                ``None``: ``"measured"`` when ``data_or_u`` is IOData with the model's output
                channels, else ``"zero"``.
            return_states: also return the simulated states.
            Ts: sample time for an input array given to a continuous-time model.

        Returns:
            IOData of the simulated outputs, and with ``return_states`` the states: a list with
            one (N, nx) array per experiment (as every nlid model returns them).
        """
        us = self._input_records(data_or_u)
        dt = self._sample_time(data_or_u, Ts)
        if isinstance(x0, str) and x0 == "estimate":
            x0s = self._estimate_x0(data_or_u, us, dt)
        else:
            x0s = self._initial_states(data_or_u, x0, len(us))
        xs, ys = [], []
        for x0_i, u in zip(x0s, us, strict=True):
            xi, yi = _simulate_many(self.core, jnp.asarray(x0_i)[None], jnp.asarray(u)[None], dt)
            xs.append(np.asarray(xi[0]))
            ys.append(np.asarray(yi[0]))
        if isinstance(data_or_u, IOData):
            out = self._output_data(ys, like=data_or_u)
        else:
            out = IOData(ys[0], us[0], dt, output_names=self.output_names,
                         output_units=self.output_units, input_names=self.input_names,
                         input_units=self.input_units, name=self.name, missing="keep")
        if not return_states:
            return out
        return out, list(xs)

    def process_noise_covariance(self, data: IOData, x0: Any = "measured") -> np.ndarray:
        """Covariance of simulated minus measured states on ``data`` (MATLAB's ``XCov``).

        Args:
            data: IOData with the model's outputs (the first nx are the measured states).
            x0: initial state for the simulation (default: the first measured state of each
                experiment).

        Returns:
            (nx, nx) sample covariance (denominator ``N - 1``) of ``x_sim - x_measured`` pooled
            over every sample of every experiment.
        """
        self._check_data(data)
        _, xs = self.simulate(data, x0, return_states=True)
        dx = np.concatenate([xs_i - y[:, : self.nx] for xs_i, y in zip(xs, data.ys,
                                                                        strict=True)], axis=0)
        dx = dx[np.all(np.isfinite(dx), axis=1)]
        if dx.shape[0] < 2:
            raise ValueError("'data' needs at least two finite state samples for a covariance")
        return np.atleast_2d(np.cov(dx, rowvar=False))

    # ------------------------------------------------------------------ hand-off
    def _discrete_dt(self, Ts: float | None, what: str) -> float:
        if not self.continuous:
            if Ts is not None and not np.isclose(Ts, self.Ts, rtol=1e-12, atol=0):
                raise ValueError(f"'Ts' = {Ts:g} differs from the model's Ts = {self.Ts:g}")
            return self.Ts
        if Ts is None:
            raise ValueError(f"{what} of a continuous-time model needs the sample period to "
                             "integrate over: pass Ts=...")
        return check_positive(Ts, "Ts")

    def transition(self, Ts: float | None = None):
        """``f(x, u) -> x_next`` over one sample period (input held); jitted, JAX-traceable and
        differentiable in forward and reverse mode (``jax.jacfwd`` works for continuous time)."""
        dt = self._discrete_dt(Ts, "transition")
        core = self.core

        @jax.jit
        def f(x, u):
            x, u = jnp.asarray(x, jnp.float64), jnp.asarray(u, jnp.float64)
            return core.step(x, u, u, dt, forward_mode=True)

        return f

    def measurement(self):
        """``h(x, u) -> y`` for all outputs; jitted and JAX-traceable."""
        core = self.core

        @jax.jit
        def h(x, u):
            return core.output(jnp.asarray(x, jnp.float64), jnp.asarray(u, jnp.float64))

        return h

    def state_space(
        self,
        *,
        Q: Any = None,
        R: Any = None,
        data: IOData | None = None,
        x0: Any = None,
        P0: Any = None,
        Ts: float | None = None,
    ) -> StateSpaceForm:
        """The model as ``x+ = f(x, u) + w``, ``y = h(x, u) + v`` for the state estimators.

        Args:
            Q: process-noise covariance (nx, nx). Default: the covariance of simulated minus
                measured states on ``data`` when given, else :attr:`process_noise` (set by
                :func:`nlid.nlssest` on the estimation data).
            R: measurement-noise covariance (ny, ny); default :attr:`noise_variance`.
            data: data for the default ``Q`` (see :meth:`process_noise_covariance`).
            x0: initial state (nx,) of the estimators (default zeros).
            P0: initial state covariance (nx, nx) or None (the estimator's default).
            Ts: continuous-time models: the sample period ``f`` integrates over (required).

        Returns:
            :class:`nlid.StateSpaceForm` with ``f`` (one sample period), ``h`` (all outputs),
            ``Q``, ``R``.
        """
        dt = self._discrete_dt(Ts, "state_space()")
        if Q is None:
            if data is not None:
                Q = self.process_noise_covariance(data)
            elif self.process_noise is not None:
                Q = self.process_noise
            else:
                raise ValueError("'Q' is needed: this output-error model has no process noise "
                                 "yet; pass Q=..., or data=... to use the covariance of "
                                 "simulated minus measured states")
        elif data is not None:
            raise ValueError("pass either 'Q' or 'data' (which computes Q), not both")
        R = self.noise_variance if R is None else R
        f, h = self.transition(dt if self.continuous else None), self.measurement()
        # The resolved arguments rebuild this form when it is saved and loaded.
        kwargs = {"Q": np.array(Q, dtype=float), "R": np.array(R, dtype=float),
                  "x0": None if x0 is None else np.array(x0, dtype=float),
                  "P0": None if P0 is None else np.array(P0, dtype=float),
                  "Ts": float(dt) if self.continuous else None}
        return self._state_space_form(f, h, kwargs=kwargs, Q=Q, R=R, x0=x0, P0=P0, Ts=dt)

    # ------------------------------------------------------------------ saving
    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Metadata and arrays of the nlid file (see :mod:`nlid.core._serialize`).

        The file holds the structure (sizes, time domain, residual/feedthrough, solver
        settings, the networks' specifications), every weight and bias, the process noise,
        the training history and the common model metadata (names, units, Ts, report).
        """
        arrays: dict[str, np.ndarray] = {}
        meta = model_meta_state(self, arrays)
        c = self.core
        meta["structure"] = {
            "nx": self.nx, "nu": self.nu, "ny": self.ny, "residual": bool(c.residual),
            "feedthrough": bool(c.feedthrough), "intersample": c.intersample,
            "solver": c.solver, "steps_per_sample": c.steps_per_sample,
            "rtol": float(c.rtol), "atol": float(c.atol),
        }
        meta["networks"] = {label: net_state(label, net, arrays)
                            for label, net in (("state", c.state_net), ("output", c.output_net))
                            if net is not None}
        training_state(self, meta, arrays)
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> NeuralStateSpace:
        arr = array_getter(arrays, cls.__name__)
        st = meta["structure"]
        nets = {label: net_from_state(label, spec, arr)
                for label, spec in meta["networks"].items()}
        spp = st["steps_per_sample"]
        m = cls(int(st["nx"]), int(st["nu"]), int(st["ny"]), float(arr("Ts")),
                state_network=nets["state"], output_network=nets.get("output"), key=0,
                residual=bool(st["residual"]), feedthrough=bool(st["feedthrough"]),
                input_intersample=str(st["intersample"]), ode_solver=str(st["solver"]),
                steps_per_sample=None if spp is None else int(spp), rtol=float(st["rtol"]),
                atol=float(st["atol"]), state_names=meta["state_names"],
                input_names=meta["input_names"], output_names=meta["output_names"],
                input_units=meta["input_units"], output_units=meta["output_units"],
                name=str(meta["name"]))
        restore_model_meta(m, meta, arrays)
        restore_training_state(m, meta, arr)
        return m

    def export_python(
        self,
        path: str | Path,
        *,
        weights: Literal["embed", "npz"] = "embed",
        Ts: float | None = None,
        check: bool = True,
    ) -> Path:
        """Write a standalone NumPy module with the state and measurement functions.

        The module defines ``state_fcn(x, u)``, ``state_jacobian(x, u) -> (A, B)``,
        ``measurement_fcn(x, u)`` (all ``ny`` outputs), ``measurement_jacobian(x, u) -> (C, D)``,
        ``output_fcn(x, u)`` (the extra outputs only), the sizes ``NX, NU, NY, TS``, the channel
        names, and ``MEASUREMENT_NOISE`` (R) and ``PROCESS_NOISE`` (Q, when known). It imports
        only NumPy and keeps no state between calls.

        Args:
            path: the ``.py`` file to write.
            weights: ``"embed"`` (exact literals in the module) or ``"npz"`` (sidecar file
                ``<stem>.npz`` next to the module, which must travel with it).
            Ts: continuous-time models: the sample period of the exported transition
                (required; fixed-step integration, ``steps_per_sample`` must be an int).
            check: evaluate the written module once and compare it with the model's JAX form
                and ``jax.jacfwd`` of it (raising TypeError, and removing the file, on a
                difference).

        Returns:
            Path of the module.
        """
        dt = self._discrete_dt(Ts, "export_python()")
        core = self.core
        if core.continuous and core.steps_per_sample is None:
            raise ValueError("export_python() reproduces a fixed-step integrator only; this model "
                             "uses adaptive steps (steps_per_sample=None)")
        kind = "continuous-time" if core.continuous else "discrete-time"
        w = NumpyModuleWriter(
            f"Exported nlid neural state-space model {self.name!r} ({kind}, nx={self.nx}, "
            f"nu={self.nu}, ny={self.ny}).",
            _export_description(core),
        )
        w.add_arrays(self.parameters())
        for k, v in (("NX", self.nx), ("NU", self.nu), ("NY", self.ny), ("TS", float(dt)),
                     ("STATE_NAMES", self.state_names), ("INPUT_NAMES", self.input_names),
                     ("OUTPUT_NAMES", self.output_names)):
            w.add_constant(k, v)
        w.add_constant("MEASUREMENT_NOISE", np.asarray(self.noise_variance, float))
        w.add_constant("PROCESS_NOISE", None if self.process_noise is None
                       else np.asarray(self.process_noise, float))
        w.add_source(ACTIVATION_SOURCE)
        w.add_source(MLP_SOURCE)
        n_state = len(core.state_net.weights)
        w.add_source(CHECK_SOURCE)
        src = [f'''
def _state_rhs(x, u):
    """State network N([x; u]) and its Jacobians w.r.t. x and u."""
    out, jac = _mlp(np.concatenate([x, u]), "state", {n_state}, {core.state_net.activation!r})
    return out, jac[:, :NX], jac[:, NX:]
''']
        if core.continuous:
            tab = _SOLVERS[core.solver].tableau
            a_lower = [[0.0] * (len(tab.b_sol))] + [
                [float(v) for v in row] + [0.0] * (len(tab.b_sol) - len(row))
                for row in tab.a_lower
            ]
            w.add_constant("N_SUBSTEPS", int(core.steps_per_sample))
            w.add_constant("RK_A", [tuple(r) for r in a_lower])
            w.add_constant("RK_B", [float(v) for v in tab.b_sol])
            w.add_source(RK_SOURCE)
            src.append(f'''
def _state(x, u):
    # {core.solver} ({kind}): N_SUBSTEPS equal steps per sample, input held over the period
    return _rk_step(_state_rhs, x, u, TS, N_SUBSTEPS, RK_A, RK_B)
''')
        elif core.residual:
            src.append('''
def _state(x, u):
    n, nx_, nu_ = _state_rhs(x, u)
    return x + n, np.eye(NX) + nx_, nu_
''')
        else:
            src.append('''
def _state(x, u):
    return _state_rhs(x, u)
''')
        if core.output_net is not None:
            n_out = len(core.output_net.weights)
            z = "np.concatenate([x, u])" if core.feedthrough else "x"
            ju = "jac[:, NX:]" if core.feedthrough else "np.zeros((NY - NX, NU))"
            src.append(f'''
def _output(x, u):
    """Extra outputs H and their Jacobians w.r.t. x and u."""
    out, jac = _mlp({z}, "output", {n_out}, {core.output_net.activation!r})
    return out, jac[:, :NX], {ju}
''')
        else:
            src.append('''
def _output(x, u):
    return np.zeros(0), np.zeros((0, NX)), np.zeros((0, NU))
''')
        src.append(STATE_FCN_SOURCE)
        src.append('''
def output_fcn(x, u):
    """The extra outputs H (outputs NX+1..NY)."""
    return _output(*_check(x, u))[0]


def measurement_fcn(x, u):
    """All outputs y = [x; H]."""
    x, u = _check(x, u)
    return np.concatenate([x, _output(x, u)[0]])


def measurement_jacobian(x, u):
    """(C, D) = (dh/dx, dh/du) at (x, u) for all outputs."""
    x, u = _check(x, u)
    _, hx, hu = _output(x, u)
    c = np.vstack([np.eye(NX), hx])
    d = np.vstack([np.zeros((NX, NU)), hu])
    return c, d
''')
        w.add_source("\n\n\n".join(s.strip("\n") for s in src))
        out = w.write(path, weights=weights)
        if check:
            check_export(out, self.state_space(Q=np.zeros((self.nx, self.nx)), Ts=Ts))
        return out

    # ------------------------------------------------------------------ display
    def _repr_structure(self) -> list[str]:
        c = self.core
        items = [f"continuous={c.continuous}", f"nx={self.nx}",
                 f"state_network={list(c.state_net.layers)}"]
        if c.output_net is not None:
            items.append(f"output_network={list(c.output_net.layers)}")
        return items

    def _summary_header(self) -> list[str]:
        c = self.core
        kind = "Continuous-time" if c.continuous else "Discrete-time"
        lines = [f"{kind} Neural State-Space Model with {self.ny} outputs, {self.nx} states, "
                 f"and {self.nu} inputs"]
        if c.continuous:
            lines.append("     dx/dt = f(x(t),u(t))")
        elif c.residual:
            lines.append("     x(t+1) = x(t) + f(x(t),u(t))")
        else:
            lines.append("     x(t+1) = f(x(t),u(t))")
        if c.output_net is not None:
            arg = "x(t),u(t)" if c.feedthrough else "x(t)"
            lines += ["     y_1(t) = x(t) + e_1(t)", f"     y_2(t) = g({arg}) + e_2(t)",
                      "       y(t) = [y_1(t); y_2(t)]"]
        else:
            lines.append("       y(t) = x(t) + e(t)")
        lines.append("")
        for label, net in (("f(.)", c.state_net), ("g(.)", c.output_net)):
            if net is None:
                continue
            lines.append(f"{label} network:")
            lines.append(f"  Deep network with {len(net.layers)} fully connected, hidden layers "
                         f"{list(net.layers)}")
            lines.append(f"  Activation function: {net.activation}")
        lines.append("")
        lines.append(f"Inputs: {', '.join(self.input_names)}")
        lines.append(f"Outputs: {', '.join(self.output_names)}")
        lines.append(f"States: {', '.join(self.state_names)}")
        if c.continuous:
            lines.append(f"ODE solver: {c.solver}, "
                         + (f"{c.steps_per_sample} step(s) per sample" if c.steps_per_sample
                            else f"adaptive (rtol={c.rtol:g}, atol={c.atol:g})")
                         + f", input {c.intersample}")
        else:
            lines.append(f"Sample time: {self.Ts:g} seconds")
        lines.append(f"Number of learnables: {self.n_params}")
        return lines


# The exported state function and its Jacobian, from a module-level ``_state(x, u)`` that
# returns ``(x_next, df/dx, df/du)`` (both neural state-space families write one).
STATE_FCN_SOURCE = '''
def state_fcn(x, u):
    """State one sample period later, x(k+1) = f(x(k), u(k))."""
    return _state(*_check(x, u))[0]


def state_jacobian(x, u):
    """(A, B) = (df/dx, df/du) at (x, u)."""
    _, a, b = _state(*_check(x, u))
    return a, b
'''


def state_list(x0: Any, nx: int, n_exp: int) -> list[np.ndarray]:
    """One (nx,) initial state per experiment from an array or a list of them (checked)."""
    if isinstance(x0, (list, tuple)) and len(x0) and np.ndim(x0[0]) == 1:
        arrs = [as_float_array(a, f"x0[{i}]") for i, a in enumerate(x0)]
    else:
        arrs = [as_float_array(x0, "x0")] * n_exp
    if len(arrs) != n_exp:
        raise ValueError(f"'x0' must give one state per experiment ({n_exp}); got {len(arrs)}")
    for i, a in enumerate(arrs):
        if a.shape != (nx,):
            raise ValueError(f"'x0' must have shape ({nx},); got {a.shape} (entry {i})")
        check_finite(a, "x0")
    return arrs


def with_core(model: Any, core: Any) -> Any:
    """A copy of a neural state-space ``model`` with another ``core`` of the same structure."""
    if jax.tree_util.tree_structure(core) != jax.tree_util.tree_structure(model.core):
        raise ValueError("'core' must have the same structure as the model's networks")
    new = copy.copy(model)
    new.core = core
    new.training_history = {k: list(v) for k, v in model.training_history.items()}
    return new


def training_state(model: Any, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """The process noise and training history of a model into its file's meta and arrays."""
    meta["has_process_noise"] = model.process_noise is not None
    if model.process_noise is not None:
        arrays["process_noise"] = np.asarray(model.process_noise, dtype=np.float64)
    meta["training_history"] = sorted(model.training_history)
    for k, v in model.training_history.items():
        arrays[f"training_history/{k}"] = np.asarray(v, dtype=np.float64).reshape(-1)


def restore_training_state(model: Any, meta: dict[str, Any], arr: Any) -> None:
    """Inverse of :func:`training_state` (``arr`` from :func:`array_getter`)."""
    model.process_noise = arr("process_noise") if meta.get("has_process_noise") else None
    model.training_history = {str(k): [float(v) for v in arr(f"training_history/{k}")]
                              for k in meta.get("training_history", [])}


def array_getter(arrays: dict[str, np.ndarray], kind: str) -> Any:
    """``arr(key)``: a float64 copy of a stored array, or a ValueError naming what is missing."""
    def arr(key: str) -> np.ndarray:
        if key not in arrays:
            raise ValueError(f"the file is missing the {kind} array {key!r}")
        return np.array(arrays[key], dtype=np.float64)

    return arr


def net_state(label: str, net: MLP, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """A network's specification for a model file; its weights go into ``arrays``."""
    for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        arrays[f"{label}/W{i}"] = np.asarray(w, dtype=np.float64)
        arrays[f"{label}/b{i}"] = np.asarray(b, dtype=np.float64)
    return {"layers": [int(n) for n in net.layers], "activation": net.activation,
            "weights_init": net.weights_init, "bias_init": net.bias_init,
            "n_layers": len(net.weights)}


def net_from_state(label: str, spec: dict[str, Any], arr: Any) -> MLP:
    """Inverse of :func:`net_state`; ``arr(key)`` returns a stored array (or raises)."""
    n = int(spec["n_layers"])
    ws = tuple(jnp.asarray(arr(f"{label}/W{i}")) for i in range(n))
    bs = tuple(jnp.asarray(arr(f"{label}/b{i}")) for i in range(n))
    layers = [int(v) for v in spec["layers"]]
    if len(ws) != len(layers) + 1 or len(bs) != len(ws):
        raise ValueError(f"the file's {label} network has {len(ws)} weight matrices "
                         f"for {len(layers)} hidden layers")
    # Built with throw-away initial weights (key 0), then given the stored ones.
    net = MLP(layers, str(spec["activation"]), str(spec["weights_init"]),
              str(spec["bias_init"]), n_in=int(ws[0].shape[1]),
              n_out=int(ws[-1].shape[0]), key=0)
    if [w.shape for w in net.weights] != [w.shape for w in ws]:
        raise ValueError(f"the file's {label} network weights have inconsistent shapes")
    return eqx.tree_at(lambda m: (m.weights, m.biases), net, (ws, bs))


def _export_description(core: NSSCore) -> str:
    if core.continuous:
        f = ("x(k+1) = x(k) + integral of N(x, u(k)) over one sample period TS (explicit "
             f"Runge-Kutta '{core.solver}', N_SUBSTEPS equal steps, input held)")
    elif core.residual:
        f = "x(k+1) = x(k) + N([x(k); u(k)])"
    else:
        f = "x(k+1) = N([x(k); u(k)])"
    h = ("y = [x; H([x; u])]" if core.feedthrough else "y = [x; H(x)]") if core.output_net \
        else "y = x"
    return f"State function: {f}.\nMeasurement function (all outputs): {h}."


def _count(v: Any, name: str, *, minimum: int) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name!r} must be an integer; got {v!r}")
    if v < minimum:
        raise ValueError(f"{name!r} must be >= {minimum}; got {v}")
    return int(v)


def _names(names: Sequence[str] | None, n: int, arg: str) -> list[str] | None:
    if names is None:
        return None
    lst = [names] if isinstance(names, str) else [str(s) for s in names]
    if len(lst) != n:
        raise ValueError(f"{arg!r} must give {n} entries; got {len(lst)}: {lst}")
    return lst


def _build(net: MLP | None, n_in: int, n_out: int, key: jax.Array, arg: str, what: str,
           out_what: str) -> MLP:
    """Build an MLP specification, or check a built one has the right sizes."""
    if net is None:
        net = MLP((64, 64), "tanh")
    if not isinstance(net, MLP):
        raise TypeError(f"{arg!r} must be an nlid.MLP; got {type(net).__name__}")
    if not net.is_built:
        return net.build(n_in, n_out, key=key)
    if net.n_in != n_in or net.n_out != n_out:
        raise ValueError(
            f"{arg!r} has {net.n_in} input(s) and {net.n_out} output(s); the model needs "
            f"{n_in} inputs ({what}) and {n_out} outputs ({out_what})"
        )
    return net
