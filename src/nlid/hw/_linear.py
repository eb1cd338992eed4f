"""Linear polynomial models: ARX by least squares and output-error by Gauss-Newton/LM.

Model (single output, ``nu`` inputs, MATLAB's ``idpoly`` with C = D = 1)::

    A(q) y(t) = Σ_i B_i(q)/F_i(q) u_i(t) + e(t)

    A(q)   = 1 + a_1 q^-1 + ... + a_na q^-na
    B_i(q) = b_i1 q^-nk_i + ... + b_i,nb_i q^-(nk_i+nb_i-1)
    F_i(q) = 1 + f_i1 q^-1 + ... + f_i,nf_i q^-nf_i

ARX has F_i = 1, output error (OE) has A = 1. As in the toolbox, ``B`` is stored with ``nk`` leading
zeros (coefficients of q^0, q^-1, ...).

State-space realisation (``ssdata``): the *observer canonical form* of ``G_i = B_i/(A F_i)``.
With ``G = (β_0 + β_1 q^-1 + ... + β_n q^-n) / (1 + α_1 q^-1 + ... + α_n q^-n)`` (both padded to
the same length ``n``)::

    A = [[-α_1, 1, 0, ..., 0],           B = [β_1 - α_1 β_0, ..., β_n - α_n β_0]ᵀ
         [-α_2, 0, 1, ..., 0],           C = [1, 0, ..., 0]
         ...                             D = β_0
         [-α_n, 0, 0, ..., 0]]

so the first state is the (noise-free) output minus the direct feedthrough. ARX models (common
denominator A) use one such block for all inputs; OE models with several inputs stack one block per
input (block-diagonal A). For ``nb = nf = 7, nk = 1`` the order is 7, as in the toolbox.
Simulation and the OE search use exactly this recursion (direct form II transposed), so states
returned by ``simulate(..., return_states=True)`` are those of ``ssdata``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..core._failure import EstimationError, ResidualLayout, review_estimate
from ..core._model_base import (
    IdentifiedModel,
    is_simulation_horizon,
    model_meta_state,
    renamed_keywords,
    restore_model_meta,
)
from ..core._optim import least_squares
from ..core._report import build_report
from ..core._serialize import register
from ..core._statespace import StateSpaceForm
from ..data._data import IOData
from ..data._validation import as_float_array, as_matrix, check_finite, check_psd, optional_array

__all__ = ["PolynomialModel", "arx", "oe", "fit_oe", "unstable_poles"]


# --------------------------------------------------------------------------- JAX filter core
def lfilter_states(b: jax.Array, a: jax.Array, x: jax.Array, z0: jax.Array | None = None
                   ) -> tuple[jax.Array, jax.Array]:
    """``y = B(q)/A(q) x`` in the observer canonical form (pure JAX, differentiable).

    Args:
        b: numerator coefficients of q^0, q^-1, ... (length ≥ 1).
        a: monic denominator (a[0] = 1).
        x: (N,) input.
        z0: initial state (n,), zeros if None; n = max(len(b), len(a)) - 1.

    Returns:
        ``(y (N,), states (N, n))`` with states[t] the state *before* sample t is processed.
    """
    n = max(b.shape[0], a.shape[0]) - 1
    bb = jnp.zeros(n + 1, dtype=x.dtype).at[: b.shape[0]].set(b)
    aa = jnp.zeros(n + 1, dtype=x.dtype).at[: a.shape[0]].set(a)
    if n == 0:
        return bb[0] * x, jnp.zeros((x.shape[0], 0), dtype=x.dtype)
    z = jnp.zeros(n, dtype=x.dtype) if z0 is None else z0

    def step(z, xt):
        y = bb[0] * xt + z[0]
        # z_i(t+1) = z_{i+1}(t) + β_i x - α_i y   (observer canonical form)
        zn = jnp.concatenate([z[1:], jnp.zeros(1, dtype=z.dtype)]) + bb[1:] * xt - aa[1:] * y
        return zn, (y, z)

    _, (y, zs) = jax.lax.scan(step, z, x)
    return y, zs


def lfilter(b: jax.Array, a: jax.Array, x: jax.Array) -> jax.Array:
    """``B(q)/A(q) x`` from zero initial state (pure JAX)."""
    return lfilter_states(b, a, x)[0]


def observer_form(b: np.ndarray, a: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of ``B(q)/A(q)`` in the observer canonical form (see the module docs)."""
    b = np.asarray(b, float)
    a = np.asarray(a, float)
    n = max(b.size, a.size) - 1
    bb = np.zeros(n + 1)
    bb[: b.size] = b
    aa = np.zeros(n + 1)
    aa[: a.size] = a
    A = np.zeros((n, n))
    if n:
        A[:, 0] = -aa[1:]
        A[: n - 1, 1:] = np.eye(n - 1)
    B = (bb[1:] - aa[1:] * bb[0]).reshape(n, 1)
    C = np.zeros((1, n))
    if n:
        C[0, 0] = 1.0
    D = np.array([[bb[0]]])
    return A, B, C, D


# --------------------------------------------------------------------------- order checking
def _int_vec(x: Any, name: str, nu: int, minimum: int) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim == 0:
        arr = np.full(nu, arr)
    arr = arr.reshape(-1)
    if arr.size != nu:
        raise ValueError(f"{name!r} must be a scalar or give one value per input ({nu}); "
                         f"got {arr.size} values")
    if arr.dtype == bool or not np.all(np.mod(arr.astype(float), 1) == 0):
        raise TypeError(f"{name!r} must hold integers; got {arr.tolist()}")
    arr = arr.astype(int)
    if np.any(arr < minimum):
        raise ValueError(f"{name!r} must be >= {minimum}; got {arr.tolist()}")
    return arr


def _split_orders(orders: Any, n_expected: int, what: str) -> list[Any]:
    if isinstance(orders, np.ndarray):
        orders = orders.tolist()
    if not isinstance(orders, (list, tuple)) or len(orders) != n_expected:
        raise ValueError(f"'orders' must be a sequence {what}; got {orders!r}")
    return list(orders)


def _check_io(data: Any, name: str = "data") -> IOData:
    if not isinstance(data, IOData):
        raise TypeError(f"{name!r} must be IOData; got {type(data).__name__}")
    if data.ny != 1:
        raise ValueError(f"{name!r} must have one output (polynomial models are single-output); "
                         f"got {data.ny}")
    if data.nu < 1:
        raise ValueError(f"{name!r} must have at least one input; got a time series")
    for i, (y, u) in enumerate(zip(data.ys, data.us, strict=True)):
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(u))):
            raise ValueError(f"{name!r} experiment {i} holds NaN/inf samples; polynomial "
                             "estimators need complete records")
    return data


def _optional_array(arrays: dict[str, np.ndarray], key: str) -> np.ndarray | None:
    return np.array(arrays[key]) if key in arrays else None


# --------------------------------------------------------------------------- the model
@register
class PolynomialModel(IdentifiedModel):
    """Single-output linear model ``A y = Σ B_i/F_i u_i + e`` (ARX: F = 1; OE: A = 1).

    Args:
        A: monic denominator of the ARX part (``[1]`` for output error).
        B: one numerator per input, coefficients of q^0, q^-1, ... (``nk`` leading zeros); a 1-D
            array for a single input.
        F: one monic denominator per input (``[1]`` for ARX); ``None`` means all ones.
        Ts: sample time.
        noise_variance: variance of e (scalar or (1, 1)).
        input_names, output_names, input_units, output_units, name: metadata.
        nk: input delays (default: the number of leading zeros of each B).

    Attributes:
        A, B, F, nk, na, nb, nf: the polynomials and orders (``B``, ``F`` are lists for several
            inputs, single arrays for one input).
        structure: ``"ARX"``, ``"OE"`` or ``"FIR"``.
    """

    estimates_initial_state = True

    def __init__(self, A: Any = (1.0,), B: Any = (0.0, 1.0), F: Any = None, Ts: float = 1.0, *,
                 noise_variance: Any = 1.0, input_names: Sequence[str] | None = None,
                 output_names: Sequence[str] | None = None,
                 input_units: Sequence[str] | None = None,
                 output_units: Sequence[str] | None = None, name: str = "",
                 nk: Any = None) -> None:
        Aa = _monic(A, "A")
        if isinstance(B, (list, tuple)) and len(B) and np.ndim(B[0]) >= 1:
            Bs = [as_float_array(b, f"B[{i}]", ndim=1) for i, b in enumerate(B)]
        else:
            Bs = [as_float_array(B, "B", ndim=1)]
        for i, b in enumerate(Bs):
            check_finite(b, f"B[{i}]")
            if b.size == 0:
                raise ValueError(f"'B[{i}]' must hold at least one coefficient")
        nu = len(Bs)
        if F is None:
            Fs = [np.ones(1) for _ in range(nu)]
        elif isinstance(F, (list, tuple)) and len(F) and np.ndim(F[0]) >= 1:
            Fs = [_monic(f, f"F[{i}]") for i, f in enumerate(F)]
        else:
            Fs = [_monic(F, "F")]
        if len(Fs) != nu:
            raise ValueError(f"'F' must give one polynomial per input ({nu}); got {len(Fs)}")
        if Aa.size > 1 and any(f.size > 1 for f in Fs):
            raise ValueError("either 'A' or 'F' must be trivial ([1]): ARX and OE structures "
                             "are supported, not the general A/F mixture")
        self._A, self._B, self._F = Aa, Bs, Fs
        if nk is None:  # the leading zeros of B
            self._nk = np.array([int(np.argmax(b != 0)) if np.any(b != 0) else b.size - 1
                                 for b in Bs])
        else:
            self._nk = _int_vec(nk, "nk", nu, 0)
            for i, (b, k) in enumerate(zip(Bs, self._nk, strict=True)):
                if b.size <= k or np.any(b[:k] != 0):
                    raise ValueError(f"'B[{i}]' must start with nk = {k} zeros; got {b.tolist()}")
        lam = as_matrix(noise_variance, "noise_variance", (1, 1))
        check_psd(lam, "noise_variance", strict=False)
        self._ss = self._realise()
        nx = self._ss[0].shape[0]
        self._init_metadata(Ts=Ts, nx=nx, nu=nu, ny=1, input_names=input_names,
                            output_names=output_names, input_units=input_units,
                            output_units=output_units, name=name)
        self.noise_variance = lam
        #: initial states of the estimation experiments (n_experiments, nx), if estimated
        self.initial_states: np.ndarray | None = None

    # ------------------------------------------------------------------ polynomials
    @property
    def A(self) -> np.ndarray:
        """Monic A(q) coefficients."""
        return self._A.copy()

    @property
    def B(self) -> np.ndarray | list[np.ndarray]:
        """B(q) (with nk leading zeros); a list for several inputs."""
        return self._B[0].copy() if self.nu == 1 else [b.copy() for b in self._B]

    @property
    def F(self) -> np.ndarray | list[np.ndarray]:
        """Monic F(q); a list for several inputs."""
        return self._F[0].copy() if self.nu == 1 else [f.copy() for f in self._F]

    @property
    def nk(self) -> int | np.ndarray:
        """Input delays (leading zeros of B)."""
        return int(self._nk[0]) if self.nu == 1 else self._nk.copy()

    @property
    def na(self) -> int:
        """Order of A."""
        return self._A.size - 1

    @property
    def nb(self) -> int | np.ndarray:
        """Number of B coefficients after the delay (per input)."""
        nb = np.array([b.size - k for b, k in zip(self._B, self._nk, strict=True)])
        return int(nb[0]) if self.nu == 1 else nb

    @property
    def nf(self) -> int | np.ndarray:
        """Order of F (per input; includes a fixed integrator factor if any)."""
        nf = np.array([f.size - 1 for f in self._F])
        return int(nf[0]) if self.nu == 1 else nf

    @property
    def structure(self) -> str:
        """``"ARX"`` (A non-trivial), ``"OE"`` (some F non-trivial) or ``"FIR"``."""
        if self._A.size > 1:
            return "ARX"
        return "OE" if any(f.size > 1 for f in self._F) else "FIR"

    def transfer_functions(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(numerator, denominator)`` in q^-1 of ``G_i = B_i/(A F_i)`` per input."""
        return [(b, np.convolve(self._A, f)) for b, f in zip(self._B, self._F, strict=True)]

    # ------------------------------------------------------------------ state space
    def _realise(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[slice]]:
        if self._A.size > 1:
            # ARX, common denominator A: one observer-form block, one B column per input.
            n = max([self._A.size] + [b.size for b in self._B]) - 1
            cols, Ds = [], []
            for b in self._B:
                Ai, Bi, Ci, Di = observer_form(np.pad(b, (0, n + 1 - b.size)), self._A)
                cols.append(Bi)
                Ds.append(Di)
            A, C = observer_form(np.zeros(n + 1), self._A)[0], np.eye(1, n) if n else np.zeros(
                (1, 0))
            return A, np.hstack(cols), C, np.hstack(Ds), [slice(0, n)] * len(self._B)
        blocks = [observer_form(b, a) for b, a in self.transfer_functions()]
        sizes = [blk[0].shape[0] for blk in blocks]
        n = sum(sizes)
        A = np.zeros((n, n))
        B = np.zeros((n, len(blocks)))
        C = np.zeros((1, n))
        D = np.zeros((1, len(blocks)))
        slices, s = [], 0
        for i, (Ai, Bi, Ci, Di) in enumerate(blocks):
            sl = slice(s, s + sizes[i])
            A[sl, sl], B[sl, i:i + 1], C[:, sl], D[0, i] = Ai, Bi, Ci, Di[0, 0]
            slices.append(sl)
            s += sizes[i]
        return A, B, C, D, slices

    def ssdata(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C, D)`` of the deterministic part in the observer canonical form.

        See the module docstring for the realisation. ``x(t+1) = A x + B u``, ``y = C x + D u``.
        """
        A, B, C, D, _ = self._ss
        return A.copy(), B.copy(), C.copy(), D.copy()

    def noise_gain(self) -> np.ndarray:
        """K of the innovations form ``x+ = A x + B u + K e``, ``y = C x + D u + e`` (nx, 1).

        For ARX the noise model 1/A shares the states: K = -[a_1, ..., a_n]ᵀ (padded); for OE
        K = 0 (no noise model).
        """
        K = np.zeros((self.nx, 1))
        if self.structure == "ARX":
            aa = np.zeros(self.nx + 1)
            aa[: self._A.size] = self._A
            K[:, 0] = -aa[1:]
        return K

    def state_space(self, *, Q: Any = None, R: Any = None, x0: Any = None, P0: Any = None,
                    **renamed: Any) -> StateSpaceForm:
        """The model as a :class:`StateSpaceForm` (linear f and h).

        ARX: innovations form, ``Q = K λ Kᵀ``, ``S = K λ``, ``R = λ`` (``Q`` must then be None:
        the model has its own noise model). OE/FIR: ``Q`` as given (zero if None: an
        output-error model has no process noise of its own), ``R = λ``.

        Args:
            Q: process-noise covariance (nx, nx) (or a scalar times the identity) for OE
                models; formerly ``process_noise``.
            R: measurement-noise covariance (1, 1); default λ, the noise variance.
            x0: initial state (nx,) (default zeros).
            P0: initial state covariance (nx, nx) or None (the estimator's default).

        Returns:
            :class:`StateSpaceForm`.

        Raises:
            ValueError: ``Q`` for an ARX model, or a covariance of the wrong shape.
        """
        kw = renamed_keywords("state_space()", renamed, {"process_noise": "Q"}, {"Q": Q})
        Q = kw["Q"]
        A, B, C, D = (jnp.asarray(m) for m in self.ssdata())
        lam = self.noise_variance if R is None else as_matrix(R, "R", (self.ny, self.ny))
        S = None
        if self.structure == "ARX":
            if Q is not None:
                raise ValueError("'Q' applies to output-error models; an ARX model has its own "
                                 "noise model (Q = K λ Kᵀ)")
            K = self.noise_gain()
            Qm, S = K @ lam @ K.T, K @ lam
        elif Q is None:
            Qm = np.zeros((self.nx, self.nx))
        else:
            Qm = as_matrix(Q, "Q", (self.nx, self.nx))

        def f(x: Any, u: Any) -> Any:
            return A @ x + B @ u

        def h(x: Any, u: Any) -> Any:
            return C @ x + D @ u

        kwargs = {k: optional_array(v) for k, v in (("Q", Q), ("R", R), ("x0", x0), ("P0", P0))}
        return self._state_space_form(f, h, kwargs=kwargs, Q=Qm, R=lam, S=S, x0=x0, P0=P0)

    # ------------------------------------------------------------------ simulation
    def _sim_record(self, u: np.ndarray, x0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        A, B, C, D, _ = self._ss
        x0 = np.zeros(self.nx) if x0 is None else x0
        y, xs = _ss_sim(jnp.asarray(A), jnp.asarray(B), jnp.asarray(C), jnp.asarray(D),
                        jnp.asarray(u), jnp.asarray(x0))
        return np.asarray(y), np.asarray(xs)

    def simulate(self, data_or_u: Any, x0: Any = None, *, return_states: bool = False) -> Any:
        """Free-run simulation from ``x0`` (zeros by default) in ssdata coordinates.

        Args:
            data_or_u: IOData (its inputs are used) or an (N, nu) input array.
            x0: initial state (nx,) (one for every experiment), None (zeros) or
                ``"estimate"``: per experiment, the state that minimises the simulation error
                (needs IOData with the measured output).
            return_states: also return the state trajectories (list of (N, nx) per experiment).

        Returns:
            IOData of the simulated output (and the states if ``return_states``).
        """
        us = self._input_records(data_or_u)
        x0s = self._state_vector_x0s(data_or_u, len(us), x0)
        outs = [self._sim_record(u, x) for u, x in zip(us, x0s, strict=True)]
        out = self._output_data([o[0] for o in outs], data_or_u, self.name)
        return (out, [o[1] for o in outs]) if return_states else out

    def predict(self, data: IOData, horizon: Any = 1) -> IOData:
        """k-step-ahead prediction ``ŷ(t|t-k)`` (zero initial conditions).

        OE/FIR models have no noise model: the prediction equals the simulation. For ARX,
        ``A y = v + e`` with ``v = Σ B_i u_i``; ŷ_k(t) = v(t) - Σ_j a_j ỹ(t-j) with ỹ(t-j) the
        measured output if j ≥ k, else the (k-j)-step prediction ŷ_{k-j}(t-j).
        """
        sim = is_simulation_horizon(horizon)
        self._check_data(data)
        if sim or self.structure != "ARX":
            return self.simulate(data)
        k = int(horizon)
        na = self.na
        outs = []
        for y, u in zip(data.ys, data.us, strict=True):
            n = y.shape[0]
            v = np.zeros(n)
            for i, b in enumerate(self._B):
                v += np.convolve(u[:, i], b)[:n]
            yp = np.pad(y[:, 0], (na, 0))  # zero past outputs
            preds = [None]
            for h in range(1, k + 1):
                pk = v.copy()
                for j in range(1, na + 1):
                    if j >= h:
                        src = yp[na - j: na - j + n]
                    else:
                        src = np.pad(preds[h - j], (j, 0))[:n]
                    pk -= self._A[j] * src
                preds.append(pk)
            outs.append(preds[k][:, None])
        return self._output_data(outs, data, self.name)

    # ------------------------------------------------------------------ responses
    def frequency_response(self, w: Any = None, n: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """Frequency response ``G_i(e^{jωTs})``.

        Args:
            w: angular frequencies in rad/s; default ``n`` log-spaced values up to the Nyquist
                frequency π/Ts.
            n: number of default frequencies.

        Returns:
            ``(w (n,), H (n, nu) complex)``.
        """
        if w is None:
            wn = np.pi / self.Ts
            w = np.logspace(np.log10(wn) - 3, np.log10(wn), n)
        w = as_float_array(w, "w").reshape(-1)
        z1 = np.exp(-1j * w * self.Ts)  # q^-1 on the unit circle
        H = np.zeros((w.size, self.nu), dtype=complex)
        for i, (num, den) in enumerate(self.transfer_functions()):
            H[:, i] = np.polyval(num[::-1], z1) / np.polyval(den[::-1], z1)
        return w, H

    def step_response(self, n_samples: int = 100) -> tuple[np.ndarray, np.ndarray]:
        """Response to a unit step in each input (zero initial state).

        Returns:
            ``(t (n,), y (n, nu))``: column i is the response to a step in input i.
        """
        if int(n_samples) != n_samples or n_samples < 1:
            raise ValueError(f"'n_samples' must be a positive integer; got {n_samples!r}")
        t = self.Ts * np.arange(int(n_samples))
        Y = np.zeros((int(n_samples), self.nu))
        for i, (num, den) in enumerate(self.transfer_functions()):
            Y[:, i] = np.asarray(lfilter(jnp.asarray(num), jnp.asarray(den),
                                         jnp.ones(int(n_samples))))
        return t, Y

    # ------------------------------------------------------------------ saving and export
    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        arrays: dict[str, np.ndarray] = {"A": self._A.copy(), "nk": self._nk.astype(np.int64)}
        for i, (b, f) in enumerate(zip(self._B, self._F, strict=True)):
            arrays[f"B/{i}"], arrays[f"F/{i}"] = b.copy(), f.copy()
        if self.initial_states is not None:
            arrays["initial_states"] = np.asarray(self.initial_states, dtype=float)
        meta = model_meta_state(self, arrays)
        meta["n_inputs"] = self.nu
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> PolynomialModel:
        nu = int(meta["n_inputs"])
        try:
            Bs = [np.array(arrays[f"B/{i}"], dtype=float) for i in range(nu)]
            Fs = [np.array(arrays[f"F/{i}"], dtype=float) for i in range(nu)]
            A, nk = np.array(arrays["A"], dtype=float), np.array(arrays["nk"])
        except KeyError as err:
            raise ValueError(f"the file is missing the PolynomialModel array {err}") from None
        m = cls(A, Bs, Fs, float(arrays["Ts"]), noise_variance=arrays["noise_variance"],
                nk=nk)
        restore_model_meta(m, meta, arrays)
        m.initial_states = _optional_array(arrays, "initial_states")
        return m

    def export_python(self, path: str | Path, *, weights: str = "embed",
                      check: bool = True) -> Path:
        """Write a standalone NumPy module with the model's state and measurement functions.

        The module (see :mod:`nlid.core._export`) defines ``state_fcn(x, u) = A x + B u``,
        ``state_jacobian(x, u) -> (A, B)``, ``measurement_fcn(x, u) = C x + D u``,
        ``measurement_jacobian(x, u) -> (C, D)`` in the ``ssdata`` coordinates of
        :meth:`state_space`, the sizes ``NX, NU, NY, TS``, the channel names and
        ``PROCESS_NOISE``, ``MEASUREMENT_NOISE`` (and ``CROSS_COVARIANCE`` S, None for OE) of
        ``state_space()``. It imports only NumPy.

        Args:
            path: the ``.py`` file to write.
            weights: ``"embed"`` (exact literals in the module) or ``"npz"`` (sidecar file).
            check: evaluate the written module once and compare it with the model's JAX form
                and ``jax.jacfwd`` of it (raising TypeError, and removing the file, on a
                difference).

        Returns:
            Path of the module.
        """
        from ..core._export import CHECK_SOURCE, NumpyModuleWriter, check_export, export_constants

        A, B, C, D = self.ssdata()
        ss = self.state_space()
        w = NumpyModuleWriter(
            f"Exported nlid {self.structure} model {self.name!r} (linear, nx={self.nx}, "
            f"nu={self.nu}, ny=1).",
            "x(k+1) = A x(k) + B u(k),  y(k) = C x(k) + D u(k)  (observer canonical form of "
            "the model's transfer functions; the states are those of nlid's ssdata()).")
        w.add_arrays({"A": A, "B": B, "C": C, "D": D})
        export_constants(w, self, ss)
        w.add_source(CHECK_SOURCE)
        w.add_source('''
def state_fcn(x, u):
    """x(k+1) = A x + B u."""
    x, u = _check(x, u)
    return _P["A"] @ x + _P["B"] @ u


def state_jacobian(x, u):
    """(df/dx, df/du) = (A, B)."""
    _check(x, u)
    return _P["A"].copy(), _P["B"].copy()


def measurement_fcn(x, u):
    """y = C x + D u."""
    x, u = _check(x, u)
    return _P["C"] @ x + _P["D"] @ u


def measurement_jacobian(x, u):
    """(dh/dx, dh/du) = (C, D)."""
    _check(x, u)
    return _P["C"].copy(), _P["D"].copy()
''')
        out = w.write(path, weights=weights)  # type: ignore[arg-type]
        if check:
            check_export(out, ss)
        return out

    def _repr_structure(self) -> list[str]:
        def orders(v: Any) -> str:
            return str(np.asarray(v).tolist())

        lead = [f"na={self.na}"] if self.structure == "ARX" else []
        tail = [f"nf={orders(self.nf)}"] if self.structure == "OE" else []
        return [f"structure={self.structure!r}", *lead, f"nb={orders(self.nb)}", *tail,
                f"nk={orders(self.nk)}"]

    def _summary_header(self) -> list[str]:
        kind = {"ARX": "Discrete-time ARX model: A(z)y(t) = B(z)u(t) + e(t)",
                "OE": "Discrete-time OE model: y(t) = [B(z)/F(z)]u(t) + e(t)",
                "FIR": "Discrete-time FIR model: y(t) = B(z)u(t) + e(t)"}[self.structure]
        lines = [kind]
        if self.na:
            lines.append("  A(z) = " + _poly_str(self._A))
        for i, (b, f) in enumerate(zip(self._B, self._F, strict=True)):
            tag = f"{i + 1}" if self.nu > 1 else ""
            lines.append(f"  B{tag}(z) = " + _poly_str(b))
            if f.size > 1:
                lines.append(f"  F{tag}(z) = " + _poly_str(f))
        lines.append(f"Sample time: {self.Ts:g} seconds")
        return lines


def _poly_str(c: np.ndarray) -> str:
    terms = []
    for k, v in enumerate(c):
        if v == 0 and c.size > 1:
            continue
        terms.append(f"{v:.4g}" + ("" if k == 0 else f" z^-{k}"))
    return " + ".join(terms).replace("+ -", "- ") or "0"


def _monic(p: Any, name: str) -> np.ndarray:
    arr = as_float_array(p, name, ndim=1) if np.ndim(p) else as_float_array([p], name)
    check_finite(arr, name)
    if arr.size == 0 or arr[0] != 1.0:
        raise ValueError(f"{name!r} must be monic (leading coefficient 1); got {arr.tolist()}")
    return arr.copy()


@jax.jit
def _ss_sim(A, B, C, D, u, x0):
    def step(x, ut):
        return A @ x + B @ ut, (C @ x + D @ ut, x)

    _, (y, xs) = jax.lax.scan(step, x0, u)
    return y, xs


# --------------------------------------------------------------------------- ARX
def _arx_regression(y: np.ndarray, u: np.ndarray, na: int, nb: np.ndarray, nk: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, int]:
    """Regressor matrix (rows t = n0..N-1) and target for ARX least squares."""
    N = y.shape[0]
    n0 = int(max([na] + [int(k + b - 1) for k, b in zip(nk, nb, strict=True) if b > 0] + [0]))
    rows = np.arange(n0, N)
    cols = [-y[rows - j, 0] for j in range(1, na + 1)]
    for i in range(u.shape[1]):
        cols += [u[rows - nk[i] - j, i] for j in range(nb[i])]
    Phi = np.stack(cols, axis=1) if cols else np.zeros((rows.size, 0))
    return Phi, y[rows, 0], n0


def arx(data: IOData, orders: Sequence[Any], *, name: str = "") -> PolynomialModel:
    """Estimate ``A(q) y = Σ B_i(q) u_i + e`` by linear least squares (MATLAB's ``arx``).

    The equations start at ``t = max(na, nk_i + nb_i - 1)`` in every experiment (no assumption
    about earlier samples). The noise variance is ``EᵀE/(N - d)``.

    Args:
        data: IOData with one output and ``nu`` inputs (several experiments allowed).
        orders: ``(na, nb, nk)``; nb and nk scalars or one per input. na, nb >= 0, nk >= 0.
        name: model name.

    Returns:
        :class:`PolynomialModel` with ``report`` (prediction focus).

    Raises:
        ValueError: invalid orders or too few usable samples.
        EstimationError: the least-squares criterion overflows (data of magnitude ~1e154 and
            above).

    Example:
        >>> import numpy as np, nlid
        >>> u = np.random.default_rng(0).normal(size=200)
        >>> y = np.zeros(200)
        >>> for k in range(1, 200):
        ...     y[k] = 0.7 * y[k - 1] + 0.5 * u[k - 1]
        >>> m = nlid.arx(nlid.IOData(y, u, Ts=0.1), (1, 1, 1))
        >>> np.round(m.A, 3).tolist(), np.round(m.B, 3).tolist()
        ([1.0, -0.7], [0.0, 0.5])
    """
    t0 = time.perf_counter()
    data = _check_io(data)
    na, nb, nk = _split_orders(orders, 3, "(na, nb, nk)")
    na = int(_int_vec(na, "na", 1, 0)[0])
    nb = _int_vec(nb, "nb", data.nu, 0)
    nk = _int_vec(nk, "nk", data.nu, 0)
    d = na + int(nb.sum())
    if d == 0:
        raise ValueError("'orders' give no parameter to estimate (na = 0 and nb = 0)")
    Phis, Ys, n0 = [], [], 0
    for y, u in zip(data.ys, data.us, strict=True):
        Phi, target, n0 = _arx_regression(y, u, na, nb, nk)
        Phis.append(Phi)
        Ys.append(target)
    Phi, Y = np.concatenate(Phis), np.concatenate(Ys)
    if Phi.shape[0] <= d:
        raise ValueError(f"the orders {tuple(orders)} need more than {d} usable samples (after "
                         f"the first {n0} of each experiment); the data leave {Phi.shape[0]}")
    theta, *_ = np.linalg.lstsq(Phi, Y, rcond=None)
    A = np.concatenate([[1.0], theta[:na]])
    Bs, pos = [], na
    for i in range(data.nu):
        b = np.zeros(nk[i] + nb[i]) if nb[i] else np.zeros(1)
        b[nk[i]:nk[i] + nb[i]] = theta[pos:pos + nb[i]]
        Bs.append(b)
        pos += nb[i]
    with np.errstate(over="ignore", invalid="ignore"):
        E = Y - Phi @ theta
        lam = float(E @ E) / (E.size - d)
    if not (np.all(np.isfinite(theta)) and np.isfinite(lam)):
        # Squares above ~1.8e308 overflow in float64; nothing about the model is wrong.
        peak = max(float(np.max(np.abs(y))) for y in data.ys + data.us)
        raise EstimationError(
            f"the least-squares criterion of the ARX fit is not finite: the data reach "
            f"{peak:.3g} and their squares overflow; scale the data (e.g. IOData.normalize())"
        )
    m = PolynomialModel(A, Bs, None, data.Ts, noise_variance=lam, input_names=data.input_names,
                        output_names=data.output_names, input_units=data.input_units,
                        output_units=data.output_units, name=name,
                        nk=[k if b else 0 for k, b in zip(nk, nb, strict=True)])
    yhats = [m.predict(data.experiment(i), 1).ys[0] for i in range(data.n_experiments)]
    m.report = build_report(data.ys, yhats, n_params=d, method="ARX", search="lstsq",
                            focus="prediction", iterations=0, n_fev=1,
                            termination="Linear least squares (closed form).",
                            elapsed_s=time.perf_counter() - t0, data_name=data.name, skip=n0)
    m.report.noise_variance = np.array([[lam]])
    review_estimate(m.report, data.ys, yhats, skip=n0, hint="choose other orders")
    m.record_state_prior(data)
    return m


# --------------------------------------------------------------------------- OE
_OE_HINT = "start from a stable 'init' or choose other orders"

def _stabilise(a: np.ndarray) -> np.ndarray:
    """Reflect roots of a monic polynomial in q^-1 outside the unit circle into it."""
    if a.size <= 1:
        return a
    r = np.roots(a)  # roots in z of z^n + a1 z^(n-1) + ...
    bad = np.abs(r) >= 1.0
    if not np.any(bad):
        return a
    r[bad] = 0.99 / np.conj(r[bad])
    return np.real(np.poly(r))


def block_orders(nb: np.ndarray, nk: np.ndarray, nf: np.ndarray, integrator: bool) -> list[int]:
    """State dimension of each input's observer-form block ``B_i/F_i``."""
    return [int(max(k + b, f + 1 + int(integrator)) - 1)
            for b, k, f in zip(nb, nk, nf, strict=True)]


def oe_residual_fn(ys: list[np.ndarray], ws: list[Any], nb: np.ndarray, nk: np.ndarray,
                   nf: np.ndarray, integrator: bool):
    """Simulator ``(θ, [w_e], [x0_e] | None) -> [Σ_i B_i/F_i w_e,i]`` as a JAX function.

    θ = [b_1 (nb_1), ..., b_nu, f_1 (nf_1), ..., f_nu]; ``x0_e`` is the stacked initial state of
    the input blocks (ssdata order) for experiment e. ``ws`` may be JAX arrays computed from
    other parameters by the caller (the Hammerstein-Wiener chain).
    """
    sizes = block_orders(nb, nk, nf, integrator)

    def sim(theta: jax.Array, w_list: list[jax.Array], x0_list: list[jax.Array] | None = None
            ) -> list[jax.Array]:
        outs = []
        bpos, fpos = 0, int(nb.sum())
        bs, fs = [], []
        for i in range(len(nb)):
            bs.append(jnp.concatenate([jnp.zeros(int(nk[i])), theta[bpos:bpos + nb[i]]]))
            fi = jnp.concatenate([jnp.ones(1), theta[fpos:fpos + nf[i]]])
            if integrator:
                fi = jnp.convolve(fi, jnp.array([1.0, -1.0]))
            fs.append(fi)
            bpos += int(nb[i])
            fpos += int(nf[i])
        for e, w in enumerate(w_list):
            x = 0.0
            s0 = 0
            for i in range(len(nb)):
                z0 = None if x0_list is None else x0_list[e][s0:s0 + sizes[i]]
                x = x + lfilter_states(bs[i], fs[i], w[:, i], z0)[0]
                s0 += sizes[i]
            outs.append(x)
        return outs

    return sim


def oe(data: IOData, orders: Sequence[Any], *, integrator: bool = False, search: str = "lm",
       max_iter: int = 20, init: PolynomialModel | None = None,
       initial_state: str = "estimate", progress: bool = False, name: str = ""
       ) -> PolynomialModel:
    """Estimate an output-error model ``y = Σ B_i(q)/F_i(q) u_i + e`` (MATLAB's ``oe``).

    The simulation error is minimised by the shared Gauss-Newton/LM search with exact JAX
    Jacobians through the filter recursion. The start is an ARX fit with ``na = max(nf)``
    (``B/A``; roots outside the unit circle reflected), unless ``init`` gives one.

    By default the initial state of every experiment is estimated with the polynomials (the
    toolbox's ``InitialCondition`` ``"auto"``/``"estimate"``). A record that starts while the
    system is moving holds a free response that no zero-state model can produce; with slow
    poles it lasts hundreds of samples, and a zero-state fit bends B and F to imitate it (on a
    robot-arm record the zero-state optimum simulates at 78.7 % fit, the same polynomial order
    with an estimated initial state at 90.4 %). The estimated states cost ``nx`` parameters per
    experiment and are about zero for a record that starts at rest.

    Args:
        data: IOData, one output.
        orders: ``(nb, nf, nk)``, each a scalar or one per input; nb >= 1, nf >= 0, nk >= 0.
        integrator: include a fixed pole at z = 1 (``F_i`` gets the factor 1 - q^-1), for
            systems such as position outputs driven by force. The ARX start is then fitted to the
            differenced output.
        search: ``"lm"``, ``"gn"``, ``"gna"``, ``"auto"`` or ``"trf"``.
        max_iter: maximum iterations.
        init: initial PolynomialModel (OE structure with these orders).
        initial_state: ``"estimate"`` (default): the initial state of every experiment
            (ssdata coordinates) is estimated jointly with the polynomials and stored in
            ``model.initial_states`` (n_experiments, nx); the report's fit uses it (pass it as
            ``x0`` to ``simulate`` to reproduce that fit). ``"zero"``: every experiment starts
            from rest (the former default; right for records that start at rest).
        progress: show a progress bar.
        name: model name.

    Returns:
        :class:`PolynomialModel` with ``report`` (simulation focus).

    Raises:
        TypeError: non-IOData ``data``, non-integer orders, a non-bool ``integrator`` or an
            ``init`` that is not a PolynomialModel with the data's inputs.
        ValueError: invalid orders, too few samples or an unknown ``initial_state``.
        EstimationError: the simulation from the start (``init``, or the ARX start) overflows
            or becomes non-finite on the data; the message names the first sample.

    Warns:
        EstimationWarning: the estimated ``F`` is unstable, or the model's simulation diverges
            or fits the data far below 0 %; ``report.termination`` says the same.

    Example:
        >>> import numpy as np, nlid
        >>> from scipy.signal import lfilter
        >>> u = np.sign(np.random.default_rng(1).normal(size=150))  # a random binary input
        >>> y = lfilter([0, 0.4], [1, -0.6], u)  # y = 0.4 q^-1 / (1 - 0.6 q^-1) u, no noise
        >>> m = nlid.oe(nlid.IOData(y, u, Ts=0.1), (1, 1, 1))
        >>> np.round(m.B, 3).tolist(), np.round(m.F, 3).tolist()
        ([0.0, 0.4], [1.0, -0.6])
    """
    m, yhats = fit_oe(data, orders, integrator=integrator, search=search, max_iter=max_iter,
                      init=init, initial_state=initial_state, progress=progress, name=name)
    review_estimate(m.report, data.ys, yhats, hint=_OE_HINT,
                    findings=unstable_poles(m._F, integrator, "F"))
    # from the estimated initial state (one record; several share no single x0)
    m.record_state_prior(data, x0=m.initial_states[0] if data.n_experiments == 1 else None)
    return m


def fit_oe(data: IOData, orders: Sequence[Any], *, integrator: bool = False, search: str = "lm",
           max_iter: int = 20, init: PolynomialModel | None = None,
           initial_state: str = "estimate", progress: bool = False, name: str = ""
           ) -> tuple[PolynomialModel, list[np.ndarray]]:
    """:func:`oe` without the review of its result: the model and its simulated outputs.

    For estimators that start from an output-error fit and judge only their own result.
    """
    t0 = time.perf_counter()
    data = _check_io(data)
    nb, nf, nk = _split_orders(orders, 3, "(nb, nf, nk)")
    nb = _int_vec(nb, "nb", data.nu, 1)
    nf = _int_vec(nf, "nf", data.nu, 0)
    nk = _int_vec(nk, "nk", data.nu, 0)
    if not isinstance(integrator, bool):
        raise TypeError(f"'integrator' must be True or False; got {integrator!r}")
    d = int(nb.sum() + nf.sum())
    if data.n_samples <= d:
        raise ValueError(f"the orders need more than {d} samples; the data hold "
                         f"{data.n_samples}")
    if initial_state not in ("zero", "estimate"):
        raise ValueError(f"'initial_state' must be 'zero' or 'estimate'; got {initial_state!r}")
    theta0 = _oe_start(data, nb, nf, nk, integrator, init)
    ys = [jnp.asarray(y[:, 0]) for y in data.ys]
    ws = [jnp.asarray(u) for u in data.us]
    sim = oe_residual_fn(data.ys, ws, nb, nk, nf, integrator)
    nx = sum(block_orders(nb, nk, nf, integrator))
    ne = data.n_experiments
    est_x0 = initial_state == "estimate"
    if est_x0:
        theta0 = np.concatenate([theta0, np.zeros(ne * nx)])
        d += ne * nx

    def split(theta):
        if not est_x0:
            return theta, None
        x0 = theta[d - ne * nx:]
        return theta[: d - ne * nx], [x0[e * nx:(e + 1) * nx] for e in range(ne)]

    def residual(theta):
        th, x0s = split(theta)
        return jnp.concatenate([y - x for y, x in zip(ys, sim(th, ws, x0s), strict=True)])

    layout = ResidualLayout(tuple(y.shape[0] for y in data.ys), subject="the simulation",
                            hint=_OE_HINT)
    res = least_squares(residual, theta0, method=search, max_iter=max_iter, progress=progress,
                        desc="oe", layout=layout)
    th_lin, x0s = split(jnp.asarray(res.theta))
    m = _oe_model(np.asarray(th_lin), nb, nf, nk, integrator, data, name)
    m.initial_states = (np.zeros((ne, nx)) if x0s is None
                        else np.stack([np.asarray(x) for x in x0s]))
    yhats = [np.asarray(x)[:, None] for x in sim(th_lin, ws, x0s)]
    m.report = build_report(data.ys, yhats, n_params=d, method="OE", search=search,
                            focus="simulation", iterations=res.n_iter, n_fev=res.n_fev,
                            termination=res.termination, elapsed_s=time.perf_counter() - t0,
                            loss_history=res.history, data_name=data.name)
    m.noise_variance = m.report.noise_variance
    return m, yhats


def unstable_poles(Fs: Sequence[np.ndarray], integrator: bool, what: str) -> list[str]:
    """A clause per unstable denominator (poles outside the unit circle), for a warning.

    Args:
        Fs: monic denominators in q^-1, one per input (with the integrator's factor if any).
        integrator: the factor ``1 - q^-1`` is part of the structure (its pole at z = 1 is not
            counted).
        what: the polynomial's name in the message (``"F"``).

    Returns:
        Clauses such as ``"the estimated F is unstable (pole at |z| = 1.05): its simulation grows
        without bound"``; empty for stable denominators.
    """
    out = []
    for i, f in enumerate(Fs):
        f = np.asarray(f, float)
        if integrator:
            f = np.polydiv(f, [1.0, -1.0])[0]
        r = np.abs(np.roots(f)) if f.size > 1 else np.zeros(0)
        # 1e-6: a pole on the unit circle up to rounding is marginal, not unstable.
        if r.size and r.max() > 1.0 + 1e-6:
            of = f" of input {i}" if len(Fs) > 1 else ""
            out.append(f"the estimated {what}{of} is unstable (pole at |z| = {r.max():.6g}): "
                       "its simulation grows without bound")
    return out


def _oe_model(theta: np.ndarray, nb, nf, nk, integrator: bool, data: IOData, name: str
              ) -> PolynomialModel:
    theta = np.asarray(theta, float)
    Bs, Fs = [], []
    bpos, fpos = 0, int(nb.sum())
    for i in range(len(nb)):
        Bs.append(np.concatenate([np.zeros(nk[i]), theta[bpos:bpos + nb[i]]]))
        f = np.concatenate([[1.0], theta[fpos:fpos + nf[i]]])
        Fs.append(np.convolve(f, [1.0, -1.0]) if integrator else f)
        bpos += nb[i]
        fpos += nf[i]
    return PolynomialModel([1.0], Bs, Fs, data.Ts, input_names=data.input_names,
                           output_names=data.output_names, input_units=data.input_units,
                           output_units=data.output_units, name=name, nk=nk)


def _oe_start(data: IOData, nb, nf, nk, integrator: bool, init: PolynomialModel | None
              ) -> np.ndarray:
    if init is not None:
        if not isinstance(init, PolynomialModel) or init.nu != data.nu:
            raise TypeError("'init' must be a PolynomialModel with the data's inputs")
        Bs = init._B
        Fs = init._F
        th_b = [b[k:k + n] for b, k, n in zip(Bs, nk, nb, strict=True)]
        th_f = []
        for f, n in zip(Fs, nf, strict=True):
            if integrator:
                f = np.polydiv(f, [1.0, -1.0])[0]
            th_f.append(f[1:n + 1])
        theta = np.concatenate(th_b + th_f)
        if theta.size != int(nb.sum() + nf.sum()):
            raise ValueError("'init' has orders different from 'orders'")
        return theta
    d = data
    if integrator:
        # Differenced output: Δy = B/F u for y = B/(F (1 - q^-1)) u.
        d = data.with_records([np.diff(y, axis=0, prepend=y[:1]) for y in data.ys], data.us)
    na = int(nf.max())
    a0 = arx(d, (na, nb, nk))
    A = _stabilise(a0._A)
    th_b = [b[k:k + n] for b, k, n in zip(a0._B, nk, nb, strict=True)]
    th_f = []
    for n in nf:
        f = np.zeros(n)
        m = min(n, A.size - 1)
        f[:m] = A[1:m + 1]
        th_f.append(f)
    return np.concatenate(th_b + th_f)
