"""Wiener-Hammerstein (linear - static - linear) models: ``nlwh`` and :class:`WienerHammerstein`.

Structure (``nu`` inputs, one output)::

    v(t) = Σ_i B1_i(q)/F1_i(q) u_i(t)     first linear block G1 (one OE block per input, summed)
    w(t) = f(v(t))                         static nonlinearity
    y(t) = B2(q)/F2(q) w(t) + e(t)         second linear block G2

With one input this is the classic Wiener-Hammerstein (L-N-L) system. With several inputs every
input has its own first block and their sum drives the one nonlinearity (the inputs meet before
the nonlinearity, as in a circuit whose inputs are filtered and then added at one nonlinear
stage).

Estimation (``nlwh``), the textbook route from the best linear approximation (BLA):

1. an output-error model of the total orders, ``G1 G2`` = ``B/F`` with ``nb1 + nb2 - 1``
   numerator coefficients, ``nf1 + nf2`` poles and ``nk1 + nk2`` delays, is fitted to the
   mean-removed data: for a Gaussian-like input the BLA of a Wiener-Hammerstein system is a
   constant times ``G1 G2``, so its poles and zeros are those of the two blocks;
2. every split of the BLA's poles and zeros between the blocks is a candidate (``nf1`` poles and
   ``nb1 - 1`` zeros to G1, the rest to G2; complex-conjugate pairs stay together; when the
   orders force a pair apart it is replaced by two real roots at its modulus). For each split
   G1 is given unit DC gain (unit peak gain when its DC gain is about zero), the BLA's gain goes
   to G2, and a piecewise-linear map of v with the nonlinearity's number of break points (10
   for other nonlinearities) is fitted *through* G2 by linear least squares, ``y ≈ Σ_k c_k
   G2[φ_k(v)]`` (φ_k the hat functions of the break points); this scores hundreds of splits
   in seconds;
3. for each of the ``split_starts`` splits of lowest proxy cost the given nonlinearity is
   initialised from the range of v and its parameters alone are fitted to y through the fixed
   G2, then a short joint search (step 4, 10 iterations) is run;
4. the split whose short search ends lowest goes on: all parameters are refined jointly by
   Gauss-Newton/LM on the simulation error ``V = mean((y - G2 f(G1 u))²)`` with exact JAX
   Jacobians through both recursions (``report.iterations`` counts this split's iterations).

With several inputs the split is chosen on the first input (the other inputs' BLA contributions
are subtracted from y while scoring); then each other input's first block is fitted by an
output-error fit that reproduces its BLA once filtered by the chosen G2 (``G2 G1_i = BLA_i``;
LTI blocks commute, so G1_i is fitted from ``G2 u_i`` to ``BLA_i u_i``).

Gain ambiguity (gauge fixing). ``G1 -> c G1`` is absorbed by the nonlinearity for every family
here (``f(v/c)``; for UnitGain by G2), and ``f -> c f`` by ``G2 -> G2/c`` whenever the
nonlinearity can absorb an output scale (``output_scalable``: PiecewiseLinear, Polynomial1D,
the networks). ``nlwh`` removes both directions: the coefficient of B1 that is largest in
magnitude at the start (where G1 has unit DC gain) is held, and so is the largest coefficient of
B2 when the nonlinearity is output-scalable. F1 and F2 stay monic.

Initial state: ``initial_state="estimate"`` estimates both blocks' initial states per experiment
with the other parameters (``model.initial_states``, (n_experiments, nx1 + nx2)).

State-space hand-off (``state_space``): the states are G1's ssdata states followed by G2's::

    x1(k+1) = A1 x1 + B1 u,                 v = C1 x1 + D1 u
    x2(k+1) = A2 x2 + B2 f(v),              y = C2 x2 + D2 f(v)

Saving: the file's metadata holds the names, the report and the packed blocks ``first/...``,
``nonlinearity/...`` and ``second/...`` (two :class:`nlid.PolynomialModel` files and the
nonlinearity's parameters); every block is rebuilt from these exact values and no code runs.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.signal import lfilter as sp_lfilter

from ..core._export import CHECK_SOURCE, NumpyModuleWriter, check_export, export_constants
from ..core._failure import ResidualLayout, review_estimate
from ..core._model_base import IdentifiedModel, model_meta_state, restore_model_meta
from ..core._optim import least_squares
from ..core._report import build_report
from ..core._serialize import pack, register, unpack
from ..core._statespace import StateSpaceForm
from ..data._data import IOData
from ..data._validation import as_matrix, check_psd, optional_array
from ._linear import (
    PolynomialModel,
    _check_io,
    _int_vec,
    _oe_model,
    _optional_array,
    _split_orders,
    _stabilise,
    block_orders,
    fit_oe,
    lfilter_states,
    oe_residual_fn,
    unstable_poles,
)
from ._model import _initialized
from ._nonlinearities import PiecewiseLinear, StaticNonlinearity, check_nonlinearity

__all__ = ["WienerHammerstein", "nlwh"]

_WH_HINT = "choose other orders, another nonlinearity or other start values"
# Iterations of the short joint search from each of the best splits (nlwh's split_starts).
_SHORT_ITER = 10


@register
class WienerHammerstein(IdentifiedModel):
    """Linear block, static nonlinearity, linear block in series (L-N-L).

    Args:
        first: :class:`nlid.PolynomialModel` of OE (or FIR) structure, G1, with the model's
            inputs; its output is the nonlinearity's input v.
        nonlinearity: initialised static nonlinearity f.
        second: single-input :class:`nlid.PolynomialModel` of OE (or FIR) structure, G2, from
            w = f(v) to the output.
        noise_variance: variance of the output error e.
        name: model name.

    Attributes:
        first, nonlinearity, second: the blocks.
        nx: ``first.nx + second.nx``.
        initial_states: the blocks' initial states of the estimation experiments.

    Raises:
        TypeError: blocks of the wrong type.
        ValueError: a block that is not an OE/FIR model, an uninitialised nonlinearity or a
            second block with more than one input.

    Example:
        >>> import nlid
        >>> g1 = nlid.PolynomialModel([1], [0, 0.5], [1, -0.5], 1.0)
        >>> g2 = nlid.PolynomialModel([1], [0.3], [1, -0.7], 1.0)
        >>> m = nlid.WienerHammerstein(g1, nlid.Polynomial1D(3, [0, 1, 0, -0.2]), g2)
        >>> m.nx
        2
    """

    estimates_initial_state = True

    def __init__(self, first: PolynomialModel, nonlinearity: StaticNonlinearity,
                 second: PolynomialModel, *, noise_variance: Any = 1.0, name: str = "") -> None:
        nl = check_nonlinearity(nonlinearity, "nonlinearity")
        if not nl.is_initialized:
            raise ValueError("'nonlinearity' has no parameters; initialise it (or use nlid.nlwh)")
        for blk, arg in ((first, "first"), (second, "second")):
            if not isinstance(blk, PolynomialModel):
                raise TypeError(f"{arg!r} must be a PolynomialModel; got {type(blk).__name__}")
            if blk.structure == "ARX":
                raise ValueError(f"{arg!r} must be an OE (or FIR) model; got an ARX model")
        if second.nu != 1:
            raise ValueError(f"'second' must have one input (w = f(v)); got {second.nu}")
        self.first, self.nonlinearity, self.second = first, nl, second
        self._init_metadata(Ts=first.Ts, nx=first.nx + second.nx, nu=first.nu, ny=1,
                            input_names=first.input_names, output_names=second.output_names,
                            input_units=first.input_units, output_units=second.output_units,
                            name=name)
        lam = as_matrix(noise_variance, "noise_variance", (1, 1))
        self.noise_variance = check_psd(lam, "noise_variance", strict=False)
        #: initial states [G1 states, G2 states] of the estimation experiments, (n_exp, nx)
        self.initial_states: np.ndarray | None = None
        #: which entries of [b1, f1, f params, b2, f2] nlwh held fixed (gauge), or None
        self.gauge_fixed: np.ndarray | None = None

    # ------------------------------------------------------------------ simulation
    def simulate(self, data_or_u: Any, x0: Any = None, *, return_states: bool = False) -> Any:
        """Free-run simulation ``y = G2 f(G1 u)`` from the state ``x0`` (zeros).

        Args:
            data_or_u: IOData or (N, nu) input array.
            x0: initial state (nx,) = [G1's states, G2's states] in ssdata coordinates (default
                zeros), or ``"estimate"``: per experiment, the state that minimises the
                simulation error (needs IOData with the measured output).
            return_states: also return the state trajectories (list of (N, nx) per experiment).

        Returns:
            IOData of the simulated output (and the states if ``return_states``).
        """
        us = self._input_records(data_or_u)
        ss = (self.state_space(Q=np.zeros((self.nx, self.nx)))
              if isinstance(x0, str) and x0 == "estimate" else None)
        x0s = self._state_vector_x0s(data_or_u, len(us), x0, ss)
        n1 = self.first.nx
        ys, xs = [], []
        for u, x0i in zip(us, x0s, strict=True):
            v, x1 = self.first._sim_record(u, None if x0i is None else x0i[:n1])
            y, x2 = self.second._sim_record(self.nonlinearity(v),
                                            None if x0i is None else x0i[n1:])
            ys.append(y)
            xs.append(np.hstack([x1, x2]))
        out = self._output_data(ys, data_or_u, self.name)
        return (out, xs) if return_states else out

    # ------------------------------------------------------------------ state space
    def state_space(self, *, Q: Any = None, R: Any = None, x0: Any = None, P0: Any = None
                    ) -> StateSpaceForm:
        """The model as ``x1+ = A1 x1 + B1 u``, ``x2+ = A2 x2 + B2 f(v)``, ``y = C2 x2 + D2 f(v)``.

        ``v = C1 x1 + D1 u``; the state is ``[x1, x2]`` (G1's then G2's ssdata states).

        Args:
            Q: process-noise covariance (nx, nx) or a scalar (times identity); zero if None (an
                output-error model has no process noise of its own: give one for filtering).
            R: measurement-noise covariance (1, 1); default ``noise_variance``.
            x0: initial state (nx,) (default: the state prior of the estimation data, else
                zeros).
            P0: initial state covariance (nx, nx) or None (the state prior, else the
                estimator's default).

        Returns:
            :class:`StateSpaceForm`.

        Raises:
            ValueError: a covariance of the wrong shape.
        """
        Qm = np.zeros((self.nx, self.nx)) if Q is None else as_matrix(Q, "Q", (self.nx, self.nx))
        Rm = self.noise_variance if R is None else as_matrix(R, "R", (1, 1))
        A1, B1, C1, D1 = (jnp.asarray(m) for m in self.first.ssdata())
        A2, B2, C2, D2 = (jnp.asarray(m) for m in self.second.ssdata())
        fnl = self.nonlinearity.function()
        n1 = self.first.nx

        def f(x, u):
            x1, x2 = x[:n1], x[n1:]
            w = fnl(C1 @ x1 + D1 @ u)
            return jnp.concatenate([A1 @ x1 + B1 @ u, A2 @ x2 + B2 @ w])

        def h(x, u):
            return C2 @ x[n1:] + D2 @ fnl(C1 @ x[:n1] + D1 @ u)

        kwargs = {k: optional_array(v) for k, v in (("Q", Q), ("R", R), ("x0", x0), ("P0", P0))}
        return self._state_space_form(f, h, kwargs=kwargs, Q=Qm, R=Rm, x0=x0, P0=P0)

    # ------------------------------------------------------------------ saving and export
    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        arrays: dict[str, np.ndarray] = {}
        meta = model_meta_state(self, arrays)
        meta["first"] = pack(self.first, "first", arrays)
        meta["nonlinearity"] = pack(self.nonlinearity, "nonlinearity", arrays)
        meta["second"] = pack(self.second, "second", arrays)
        for key, value, kind in (("initial_states", self.initial_states, float),
                                 ("gauge_fixed", self.gauge_fixed, bool)):
            if value is not None:  # both are None on a model built by hand
                arrays[key] = np.asarray(value, dtype=kind)
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> WienerHammerstein:
        parts = {k: unpack(meta[k], arrays, resolver) for k in ("first", "nonlinearity", "second")}
        m = cls(parts["first"], parts["nonlinearity"], parts["second"],
                noise_variance=arrays["noise_variance"])
        restore_model_meta(m, meta, arrays)
        m.initial_states, m.gauge_fixed = (_optional_array(arrays, k)
                                           for k in ("initial_states", "gauge_fixed"))
        return m

    def export_python(self, path: str | Path, *, weights: str = "embed", Q: Any = None,
                      check: bool = True) -> Path:
        """Write a standalone NumPy module with the state and measurement functions.

        The module (see :mod:`nlid.core._export`) evaluates the :meth:`state_space` form and
        its exact Jacobians (at a break point of a piecewise-linear map: the slope of the
        segment to the right, as JAX); with ``v = C1 x1 + D1 u`` and ``f' = f'(v)``::

            state_jacobian  -> ([[A1, 0], [B2 f' C1, A2]], [[B1], [B2 f' D1]])
            measurement_jacobian -> ([D2 f' C1, C2], D2 f' D1)

        It also holds ``NX, NU, NY, TS``, the channel names, ``MEASUREMENT_NOISE`` (R) and
        ``PROCESS_NOISE`` (Q of ``state_space(Q=...)``, zero if None). It imports only NumPy.

        Args:
            path: where to write the module (``.py``).
            weights: ``"embed"`` writes the parameters as exact literals, ``"npz"`` into a
                sidecar file next to the module.
            Q: the process-noise covariance to store (as in :meth:`state_space`).
            check: run the written module once against the JAX form and its ``jax.jacfwd``
                Jacobians; a difference raises TypeError and removes the file.

        Returns:
            The module's path.

        Raises:
            TypeError: a nonlinearity without a NumPy form.
        """
        ss = self.state_space(Q=Q)
        A1, B1, C1, D1 = self.first.ssdata()
        A2, B2, C2, D2 = self.second.ssdata()
        w = NumpyModuleWriter(
            f"Exported nlid Wiener-Hammerstein model {self.name!r} (nx={self.nx}, nu={self.nu}, "
            "ny=1).",
            "x = [x1, x2]; x1(k+1) = A1 x1 + B1 u, v = C1 x1 + D1 u; x2(k+1) = A2 x2 + B2 f(v), "
            f"y = C2 x2 + D2 f(v) (f: {self.nonlinearity!r}); the states are those of the two "
            "linear blocks' ssdata().")
        w.add_arrays({"A1": A1, "B1": B1, "C1": C1, "D1": D1,
                      "A2": A2, "B2": B2, "C2": C2, "D2": D2})
        nl_arrays, nl_src = self.nonlinearity._numpy_source("_fnl")
        w.add_arrays(nl_arrays)
        export_constants(w, self, ss)
        w.add_constant("N1", int(self.first.nx))
        w.add_source(CHECK_SOURCE)
        for src in dict.fromkeys(self.nonlinearity._numpy_helpers()):
            w.add_source(src)
        w.add_source(nl_src)
        w.add_source('''
def state_fcn(x, u):
    """[A1 x1 + B1 u, A2 x2 + B2 f(C1 x1 + D1 u)]."""
    x, u = _check(x, u)
    x1, x2 = x[:N1], x[N1:]
    fv = _fnl(_P["C1"] @ x1 + _P["D1"] @ u)[0]
    return np.concatenate([_P["A1"] @ x1 + _P["B1"] @ u, _P["A2"] @ x2 + _P["B2"] @ fv])


def state_jacobian(x, u):
    """(df/dx, df/du) = ([[A1, 0], [B2 f' C1, A2]], [[B1], [B2 f' D1]])."""
    x, u = _check(x, u)
    _, df = _fnl(_P["C1"] @ x[:N1] + _P["D1"] @ u)
    g = _P["B2"] * df[None, :]
    dx = np.block([[_P["A1"], np.zeros((N1, NX - N1))], [g @ _P["C1"], _P["A2"]]])
    return dx, np.vstack([_P["B1"], g @ _P["D1"]])


def measurement_fcn(x, u):
    """y = C2 x2 + D2 f(C1 x1 + D1 u)."""
    x, u = _check(x, u)
    fv = _fnl(_P["C1"] @ x[:N1] + _P["D1"] @ u)[0]
    return _P["C2"] @ x[N1:] + _P["D2"] @ fv


def measurement_jacobian(x, u):
    """(dh/dx, dh/du) = ([D2 f' C1, C2], D2 f' D1)."""
    x, u = _check(x, u)
    _, df = _fnl(_P["C1"] @ x[:N1] + _P["D1"] @ u)
    g = _P["D2"] * df[None, :]
    return np.hstack([g @ _P["C1"], _P["C2"]]), g @ _P["D1"]
''')
        out = w.write(path, weights=weights)  # type: ignore[arg-type]
        if check:
            check_export(out, ss)
        return out

    def _repr_structure(self) -> list[str]:
        g1, g2 = self.first, self.second

        def o(v: Any) -> str:
            return str(np.asarray(v).tolist())

        return [f"first=({o(g1.nb)}, {o(g1.nf)}, {o(g1.nk)})",
                f"nonlinearity={type(self.nonlinearity).__name__}",
                f"second=({g2.nb}, {g2.nf}, {g2.nk})"]

    def _summary_header(self) -> list[str]:
        g1, g2 = self.first, self.second
        return [
            f"Wiener-Hammerstein model with {self.ny} output and {self.nu} input(s)",
            f"First linear block: nb = {np.asarray(g1.nb).tolist()}, "
            f"nf = {np.asarray(g1.nf).tolist()}, nk = {np.asarray(g1.nk).tolist()}",
            f"Static nonlinearity: {self.nonlinearity!r}",
            f"Second linear block: nb = {g2.nb}, nf = {g2.nf}, nk = {g2.nk}",
            f"Sample time: {self.Ts:g} seconds",
        ]


# --------------------------------------------------------------------------- estimation
def nlwh(data: IOData, first_orders: Sequence[Any], nonlinearity: Any,
         second_orders: Sequence[Any], *, max_iter: int = 300, search: str = "lm",
         initial_state: str = "zero", max_splits: int = 2000, split_starts: int = 3,
         progress: bool = True,
         name: str = "") -> WienerHammerstein:
    """Estimate a Wiener-Hammerstein (L-N-L) model ``y = G2 f(G1 u) + e``.

    See the module docstring for the initialisation from the best linear approximation, the
    split search and the gauge fixing.

    Args:
        data: IOData with one output and one or more inputs (several experiments allowed).
        first_orders: ``(nb1, nf1, nk1)`` of G1, each a scalar or one per input; nb >= 1,
            nf >= 0, nk >= 0.
        nonlinearity: the static nonlinearity f (``PiecewiseLinear(10)``, ``Polynomial1D(3)``,
            ``Saturation()``, ``UnitGain()``, or a network such as ``SigmoidNetwork(5)``, wrapped
            in :class:`nlid.NetworkNonlinearity`); None means ``PiecewiseLinear(10)``.
            Uninitialised ones are initialised from the range of v; given parameters are the
            start (then the nonlinearity-alone fit of step 3 is skipped).
        second_orders: ``(nb2, nf2, nk2)`` of G2 (scalars).
        max_iter: iterations of the BLA fit, and of the winning split's joint search in all
            (the short searches from the other ``split_starts`` add 10 each). The joint
            search of an L-N-L chain creeps along a curved valley (the two blocks trade poles
            through the nonlinearity); hence the default of 300 rather than the toolbox's 20 (a
            converged search stops earlier).
        search: ``"lm"`` (default), ``"gn"``, ``"gna"``, ``"auto"`` or ``"trf"``.
        initial_state: ``"zero"`` (default) or ``"estimate"``: both blocks' initial states of
            every experiment are estimated jointly (``model.initial_states``).
        max_splits: most pole/zero splits to score; more candidates raise a ValueError (lower
            the orders).
        split_starts: the best this many splits (by the proxy cost of step 2) each start a
            short joint search (10 iterations); the one with the lowest simulation cost goes
            on to ``max_iter`` iterations in all. 1 takes the proxy's best split alone.
        progress: show progress bars.
        name: model name.

    Returns:
        :class:`WienerHammerstein` with ``report``; ``report.termination`` names the winning
        split (the poles and zeros given to G1) and how many splits were scored.

    Raises:
        TypeError: non-IOData ``data``, non-integer orders or a nonlinearity of the wrong type.
        ValueError: invalid orders or options, NaN in the data, fewer samples than parameters,
            or more splits than ``max_splits``.
        EstimationError: the simulation from the start overflows (the message names the first
            sample).

    Warns:
        EstimationWarning: an estimated block is unstable, or the model's simulation diverges
            or fits the data far below 0 %; ``report.termination`` says the same.

    Example:
        >>> import numpy as np, nlid
        >>> from scipy.signal import lfilter
        >>> u = np.random.default_rng(0).normal(size=400)
        >>> v = lfilter([0, 0.5], [1, -0.5], u)
        >>> y = lfilter([0, 0.4], [1, -0.6], np.tanh(v))
        >>> m = nlid.nlwh(nlid.IOData(y, u, 1.0), (1, 1, 1), nlid.Polynomial1D(3),
        ...               (1, 1, 1), max_iter=20, progress=False)
        >>> bool(m.report.fit_percent[0] > 95)
        True
    """
    t0 = time.perf_counter()
    data = _check_io(data)
    nu = data.nu
    nb1, nf1, nk1 = _split_orders(first_orders, 3, "(nb1, nf1, nk1)")
    nb1, nf1, nk1 = (_int_vec(nb1, "nb1", nu, 1), _int_vec(nf1, "nf1", nu, 0),
                     _int_vec(nk1, "nk1", nu, 0))
    nb2, nf2, nk2 = _split_orders(second_orders, 3, "(nb2, nf2, nk2)")
    nb2, nf2, nk2 = (int(_int_vec(nb2, "nb2", 1, 1)[0]), int(_int_vec(nf2, "nf2", 1, 0)[0]),
                     int(_int_vec(nk2, "nk2", 1, 0)[0]))
    nl_arg = (PiecewiseLinear(10) if nonlinearity is None
              else check_nonlinearity(nonlinearity, "nonlinearity"))
    if int(max_iter) != max_iter or max_iter < 0:
        raise ValueError(f"'max_iter' must be a non-negative integer; got {max_iter!r}")
    if int(max_splits) != max_splits or max_splits < 1:
        raise ValueError(f"'max_splits' must be a positive integer; got {max_splits!r}")
    if int(split_starts) != split_starts or split_starts < 1:
        raise ValueError(f"'split_starts' must be a positive integer; got {split_starts!r}")
    if initial_state not in ("zero", "estimate"):
        raise ValueError(f"'initial_state' must be 'zero' or 'estimate'; got {initial_state!r}")
    n_lin = int(nb1.sum() + nf1.sum()) + nb2 + nf2
    if data.n_samples <= n_lin + nl_arg.n_params:
        raise ValueError(f"the model has {n_lin + nl_arg.n_params} parameters but the data hold "
                         f"only {data.n_samples} samples")

    # 1. best linear approximation of the total orders, on mean-removed data.
    ym = np.mean(np.concatenate(data.ys))
    um = np.mean(np.concatenate(data.us), axis=0)
    d0 = data.with_records([y - ym for y in data.ys], [u - um for u in data.us])
    bla, _ = fit_oe(d0, (nb1 + nb2 - 1, nf1 + nf2, nk1 + nk2), max_iter=max_iter,
                    search=search, initial_state="zero", progress=progress)

    # 2. score every pole/zero split of input 1's BLA through a piecewise-linear proxy.
    n_knots = nl_arg.n_breakpoints if isinstance(nl_arg, PiecewiseLinear) else 10
    y_all = np.concatenate([y[:, 0] for y in data.ys])
    others = [sum((sp_lfilter(bla._B[i], bla._F[i], u[:, i]) for i in range(1, nu)),
                  np.zeros(len(u))) for u in d0.us]
    target = y_all - np.concatenate(others)
    cands = _splits(bla._B[0][int(nk1[0] + nk2):], bla._F[0], int(nb1[0]), int(nf1[0]),
                    max_splits)
    scored = []
    for c in cands:
        g1, g2 = _split_blocks(c, int(nk1[0]), nk2, bla._B[0][int(nk1[0] + nk2):])
        v = np.concatenate([sp_lfilter(*g1, u[:, 0]) for u in data.us])
        scored.append(_proxy_cost(v, target, g2, [len(y) for y in data.ys], n_knots))
    us = [jnp.asarray(u) for u in data.us]
    sim1 = oe_residual_fn([], [], nb1, nk1, nf1, False)

    def start(cand: tuple[np.ndarray, ...]) -> tuple[np.ndarray, StaticNonlinearity,
                                                     np.ndarray, np.ndarray]:
        """Steps 2-3 for one split: ``(θ1, f, b2, f2)`` at the start of the joint search."""
        g1, g2 = _split_blocks(cand, int(nk1[0]), nk2, bla._B[0][int(nk1[0] + nk2):])
        b1s, f1s = [g1[0]], [g1[1]]
        for i in range(1, nu):  # G1_i from G2 u_i to BLA_i u_i (see the module docstring)
            di = IOData([sp_lfilter(bla._B[i], bla._F[i], u[:, i]) for u in d0.us],
                        [sp_lfilter(*g2, u[:, i]) for u in d0.us], data.Ts)
            gi, _ = fit_oe(di, (nb1[i], nf1[i], nk1[i]), max_iter=max_iter, search=search,
                           initial_state="zero", progress=False)
            b1s.append(gi._B[0])
            f1s.append(gi._F[0])
        th1 = np.concatenate([b[k:] for b, k in zip(b1s, nk1, strict=True)]
                             + [f[1:] for f in f1s])
        b2, f2 = g2[0][nk2:], g2[1][1:]
        # 3. the nonlinearity from the range of v, fitted alone through the fixed G2.
        vs = [np.asarray(x) for x in sim1(jnp.asarray(th1), us)]
        nl = _initialized(nl_arg, np.concatenate(vs), "range")
        if not nl_arg.is_initialized:
            nl = _fit_alone(nl, vs, data.ys, b2, f2, nk2)
        return th1, nl, b2, f2

    # 4. joint refinement on the simulation error: a short search from each of the best
    #    `split_starts` splits, then the lowest cost goes on (the proxy ranks splits well when
    #    the BLA is accurate; on a short or strongly nonlinear record it is not).
    ranked = [int(k) for k in np.argsort(scored, kind="stable")[:split_starts]]
    short = max_iter if len(ranked) == 1 else min(max_iter, _SHORT_ITER)
    tried: list[tuple[int, float]] = []
    best: tuple[Any, ...] | None = None
    for k in ranked:
        th1, nl, b2, f2 = start(cands[k])
        out = _joint_search(data, th1, nl, b2, f2, nb1, nf1, nk1, nk2, initial_state, search,
                            short, progress and len(ranked) == 1)
        tried.append((k, float(out[0].cost)))
        if best is None or out[0].cost < best[1][0].cost:
            best = (k, out, nl)
    assert best is not None
    k_best, (res, full0, fixed, free, chain, resume), nl = best
    n_iter, n_fev, history = res.n_iter, res.n_fev, list(res.history)
    if short < max_iter and res.n_iter >= short:  # the winner goes on from where it stopped
        res = resume(res.theta, max_iter - short, progress)
        n_iter, n_fev, history = n_iter + res.n_iter, n_fev + res.n_fev, history + list(
            res.history)
    th1 = full0[:int(nb1.sum() + nf1.sum())]
    full = full0.copy()
    full[free] = res.theta
    n1p, nnl = th1.size, nl.n_params
    nl = nl.with_theta(full[n1p:n1p + nnl])
    b2f = np.concatenate([np.zeros(nk2), full[n1p + nnl:n1p + nnl + nb2]])
    f2f = np.concatenate([[1.0], full[n1p + nnl + nb2:n1p + nnl + nb2 + nf2]])
    g1m = _oe_model(full[:n1p], nb1, nf1, nk1, False, data, "")
    g1m.output_names, g1m.output_units = ["v"], [""]
    g2m = PolynomialModel([1.0], b2f, f2f, data.Ts, input_names=["w"],
                          output_names=data.output_names, output_units=data.output_units, nk=nk2)
    yhats = [np.asarray(chain(jnp.asarray(full), u, e))[:, None] for e, u in enumerate(us)]
    split_text = _split_text(cands[k_best], len(cands), scored, tried)
    report = build_report(data.ys, yhats, n_params=int(free.size), method="NLWH", search=search,
                          focus="simulation", iterations=n_iter, n_fev=n_fev,
                          termination=f"{res.termination} {split_text}", elapsed_s=0.0,
                          loss_history=history, data_name=data.name)
    review_estimate(report, data.ys, yhats, hint=_WH_HINT,
                    findings=unstable_poles(g1m._F, False, "first block's F")
                    + unstable_poles([f2f], False, "second block's F"))
    m = WienerHammerstein(g1m, nl, g2m, noise_variance=report.noise_variance, name=name)
    nx, ne = m.nx, data.n_experiments
    m.initial_states = (full[full0.size - ne * nx:].reshape(ne, nx)
                        if initial_state == "estimate" else np.zeros((ne, nx)))
    m.gauge_fixed = fixed[:full0.size - (ne * nx if initial_state == "estimate" else 0)]
    report.elapsed_s = time.perf_counter() - t0
    m.report = report
    m.record_state_prior(data, x0=m.initial_states[0] if ne == 1 else None)
    return m


# --------------------------------------------------------------------------- the split search
def _root_groups(roots: np.ndarray) -> list[np.ndarray]:
    """Real roots one by one, complex-conjugate pairs together."""
    tol = 1e-8 * max(1.0, float(np.max(np.abs(roots)))) if roots.size else 0.0
    groups = [np.array([r.real]) for r in roots if abs(r.imag) <= tol]
    groups += [np.array([r, np.conj(r)]) for r in roots if r.imag > tol]
    return groups


def _allocations(roots: np.ndarray, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every way to give ``n`` of ``roots`` to G1 (pairs kept together), as (G1's, G2's).

    When no subset of the groups holds exactly ``n`` roots (e.g. an odd count from complex
    pairs only), the pairs are replaced, slowest first, by two real roots at their modulus
    until one does.
    """
    groups = _root_groups(np.asarray(roots, complex))
    while True:
        sizes = [g.size for g in groups]
        out: dict[tuple[complex, ...], tuple[np.ndarray, np.ndarray]] = {}
        for r in range(len(groups) + 1):
            for sub in itertools.combinations(range(len(groups)), r):
                if sum(sizes[i] for i in sub) == n:
                    rest = [i for i in range(len(groups)) if i not in sub]
                    pick = np.concatenate([groups[i] for i in sub] + [np.zeros(0, complex)])
                    left = np.concatenate([groups[i] for i in rest] + [np.zeros(0, complex)])
                    # repeated roots give the same split several times: keep one
                    out.setdefault(tuple(np.round(np.sort_complex(pick), 12)), (pick, left))
        if out:
            return list(out.values())
        pairs = [i for i, g in enumerate(groups) if g.size == 2]
        i = max(pairs, key=lambda j: abs(groups[j][0]))
        r = np.abs(groups[i][0]) * np.sign(groups[i][0].real or 1.0)
        groups[i:i + 1] = [np.array([r]), np.array([r])]


def _splits(b: np.ndarray, f: np.ndarray, nb1: int, nf1: int, max_splits: int
            ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Candidate splits ``(zeros1, zeros2, poles1, poles2)`` of the BLA ``b/f`` (b after nk)."""
    zeros = np.roots(b) if np.count_nonzero(b) > 1 else np.zeros(0)
    # A vanishing leading coefficient drops roots; put them at the origin so that both
    # blocks keep their numbers of coefficients (an extra delay, for a start only).
    zeros = np.concatenate([zeros, np.zeros(b.size - 1 - zeros.size)])
    poles = np.roots(_stabilise(np.asarray(f, float))) if f.size > 1 else np.zeros(0)
    za, pa = _allocations(zeros, nb1 - 1), _allocations(poles, nf1)
    if len(za) * len(pa) > max_splits:
        raise ValueError(f"the orders give {len(za) * len(pa)} pole/zero splits of the best "
                         f"linear approximation, more than max_splits = {max_splits}; lower "
                         "the orders or raise 'max_splits'")
    return [(z1, z2, p1, p2) for z1, z2 in za for p1, p2 in pa]


def _poly(roots: np.ndarray) -> np.ndarray:
    return np.real(np.poly(roots)) if roots.size else np.ones(1)


def _split_blocks(cand: tuple[np.ndarray, ...], nk1: int, nk2: int, b_bla: np.ndarray
                  ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """``((b1, f1), (b2, f2))`` (with the delays' zeros) of a split; G1 has unit gain."""
    z1, z2, p1, p2 = cand
    b1, f1, b2, f2 = _poly(z1), _poly(p1), _poly(z2), _poly(p2)
    lead = b_bla[np.flatnonzero(b_bla)[0]] if np.any(b_bla) else 1.0
    w = np.exp(-1j * np.linspace(0.0, np.pi, 256))
    mag = np.abs(np.polyval(b1[::-1], w) / np.polyval(f1[::-1], w))
    dc = float(mag[0])
    gain = dc if dc > 1e-3 * mag.max() else float(mag.max())
    sign = np.sign(np.sum(b1) / np.sum(f1)) if dc > 1e-3 * mag.max() else 1.0
    c1 = sign / gain
    return ((np.concatenate([np.zeros(nk1), c1 * b1]), f1),
            (np.concatenate([np.zeros(nk2), lead / c1 * b2]), f2))


def _hat_basis(v: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """(N, K) values of the hat functions of ``knots`` (a piecewise-linear basis) at ``v``."""
    out = np.zeros((v.size, knots.size))
    i = np.clip(np.searchsorted(knots, v, side="right"), 1, knots.size - 1)
    t = (v - knots[i - 1]) / (knots[i] - knots[i - 1])
    rows = np.arange(v.size)
    out[rows, i - 1] = 1.0 - t
    out[rows, i] = t
    return out


def _proxy_cost(v: np.ndarray, target: np.ndarray, g2: tuple[np.ndarray, np.ndarray],
                lengths: list[int], n_knots: int) -> float:
    """Mean squared error of ``target ≈ Σ c_k G2[φ_k(v)]`` (linear least squares in c)."""
    lo, hi = float(v.min()), float(v.max())
    if not hi > lo:
        return float(np.var(target))
    Phi = _hat_basis(v, np.linspace(lo, hi, n_knots))
    parts, s = [], 0
    for n in lengths:  # filter each experiment from rest
        parts.append(sp_lfilter(g2[0], g2[1], Phi[s:s + n], axis=0))
        s += n
    X = np.concatenate(parts)
    if not np.all(np.isfinite(X)):
        return np.inf
    c, *_ = np.linalg.lstsq(X, target, rcond=None)
    return float(np.mean((target - X @ c) ** 2))


def _split_text(cand: tuple[np.ndarray, ...], n: int, scored: list[float],
                tried: list[tuple[int, float]]) -> str:
    def fmt(r: np.ndarray) -> str:
        return "[" + ", ".join(f"{x.real:.4g}" + (f"{x.imag:+.4g}j" if abs(x.imag) > 0 else "")
                               for x in np.atleast_1d(r)) + "]"

    z1, _, p1, _ = cand
    text = (f"Split: G1 took the BLA poles {fmt(p1)} and zeros {fmt(z1)} ({n} splits scored; "
            f"proxy cost best {min(scored):.6g}, worst {max(scored):.6g}")
    if len(tried) > 1:
        ranks = sorted(range(len(scored)), key=lambda j: scored[j])
        text += "; cost after the short joint search from the splits ranked " + ", ".join(
            f"{ranks.index(k) + 1}: {c:.6g}" for k, c in tried)
    return text + ")."


# --------------------------------------------------------------------------- the searches
def _fit_alone(nl: StaticNonlinearity, vs: list[np.ndarray], ys: list[np.ndarray],
               b2: np.ndarray, f2: np.ndarray, nk2: int) -> StaticNonlinearity:
    """Step 3 of ``nlwh``: the nonlinearity's parameters alone, through the fixed G2."""
    if not nl.n_params:
        return nl
    fn = nl.pure_fn()
    # PiecewiseLinear: only the values; the break points stay where the range put them.
    sel = (np.arange(nl.n_params) >= nl.n_breakpoints if isinstance(nl, PiecewiseLinear)
           else np.ones(nl.n_params, dtype=bool))
    th0, idx = jnp.asarray(nl.theta), jnp.asarray(np.flatnonzero(sel))
    b = jnp.asarray(np.concatenate([np.zeros(nk2), b2]))
    f = jnp.asarray(np.concatenate([[1.0], f2]))
    vj = [jnp.asarray(v) for v in vs]
    yj = [jnp.asarray(y[:, 0]) for y in ys]

    def residual(th: jax.Array) -> jax.Array:
        full = th0.at[idx].set(th)
        return jnp.concatenate([y - lfilter_states(b, f, fn(full, v))[0]
                                for v, y in zip(vj, yj, strict=True)])

    lo, hi = nl.theta_bounds()
    layout = ResidualLayout(tuple(len(y) for y in ys), subject="the simulation", hint=_WH_HINT)
    r = least_squares(residual, nl.theta[sel], method="lm", max_iter=20, lower=lo[sel],
                      upper=hi[sel], progress=False, layout=layout)
    th = nl.theta
    th[sel] = r.theta
    return nl.with_theta(th)


def wh_chain(nb1: np.ndarray, nf1: np.ndarray, nk1: np.ndarray, fn: Any, n_nl: int, nb2: int,
             nf2: int, nk2: int, nx: int) -> Any:
    """The model's simulator ``(full, u (N, nu), experiment) -> y (N,)`` as a JAX function.

    ``full = [b1 (all inputs), f1 (all inputs), f params, b2, f2 (, x0 per experiment)]`` with
    the initial states ``[G1's, G2's]`` in ssdata order, present when ``full`` is longer than
    the block parameters.
    """
    sim1 = oe_residual_fn([], [], nb1, nk1, nf1, False)
    n1p = int(nb1.sum() + nf1.sum())
    nx1 = sum(block_orders(nb1, nk1, nf1, False))
    n_head = n1p + n_nl + nb2 + nf2

    def chain(full: jax.Array, u: jax.Array, e: int) -> jax.Array:
        x0 = None if full.shape[0] == n_head else full[n_head + e * nx:n_head + (e + 1) * nx]
        v = sim1(full[:n1p], [u], None if x0 is None else [x0[:nx1]])[0]
        p = n1p + n_nl
        b = jnp.concatenate([jnp.zeros(nk2), full[p:p + nb2]])
        f = jnp.concatenate([jnp.ones(1), full[p + nb2:n_head]])
        return lfilter_states(b, f, fn(full[n1p:p], v), None if x0 is None else x0[nx1:])[0]

    return chain


def _joint_search(data: IOData, th1: np.ndarray, nl: StaticNonlinearity, b2: np.ndarray,
                  f2: np.ndarray, nb1: np.ndarray, nf1: np.ndarray, nk1: np.ndarray, nk2: int,
                  initial_state: str, search: str, max_iter: int, progress: bool
                  ) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, Any, Any]:
    """Step 4 of ``nlwh``: all parameters on the simulation error, the gauge held.

    Returns:
        ``(result, full0, fixed, free, chain, resume)``: the search's :class:`LSQResult`, the
        start vector, the gauge mask, the free indices, the simulator and
        ``resume(theta_free, iterations, progress)``, which goes on from another point.
    """
    nx = sum(block_orders(np.r_[nb1, b2.size], np.r_[nk1, nk2], np.r_[nf1, f2.size], False))
    ne = data.n_experiments
    est = initial_state == "estimate"
    full0 = np.concatenate([th1, nl.theta, b2, f2] + ([np.zeros(ne * nx)] if est else []))
    fixed = np.zeros(full0.size, dtype=bool)
    nb1s = int(nb1.sum())
    fixed[int(np.argmax(np.abs(th1[:nb1s])))] = True
    p2 = th1.size + nl.n_params
    if nl.output_scalable:
        fixed[p2 + int(np.argmax(np.abs(b2)))] = True
    free = np.flatnonzero(~fixed)
    chain = wh_chain(nb1, nf1, nk1, nl.pure_fn(), nl.n_params, b2.size, f2.size, nk2, nx)
    ys = [jnp.asarray(y[:, 0]) for y in data.ys]
    us = [jnp.asarray(u) for u in data.us]
    base, free_j = jnp.asarray(full0), jnp.asarray(free)

    def residual(theta_free: jax.Array) -> jax.Array:
        full = base.at[free_j].set(theta_free)
        return jnp.concatenate([y - chain(full, u, e)
                                for e, (y, u) in enumerate(zip(ys, us, strict=True))])

    lo, hi = np.full(full0.size, -np.inf), np.full(full0.size, np.inf)
    lo[th1.size:p2], hi[th1.size:p2] = nl.theta_bounds()
    if isinstance(nl, PiecewiseLinear):
        # A break point pushed beyond the data has almost no gradient, and LM's scaled damping
        # then lets it run off until its position overflows: cap every segment at 100 times
        # the start's span of break points.
        n = nl.n_breakpoints
        hi[th1.size + 1:th1.size + n] = np.log(100.0 * np.ptp(nl.breakpoints[0]))
    layout = ResidualLayout(tuple(len(y) for y in data.ys), subject="the simulation",
                            hint=_WH_HINT)

    def resume(theta0: Any, iters: int, show: bool) -> Any:
        """The search from the free parameters ``theta0`` (the same residual and gauge)."""
        return least_squares(residual, theta0, method=search, max_iter=iters, lower=lo[free],
                             upper=hi[free], progress=show, desc="nlwh", layout=layout)

    return resume(full0[free], max_iter, progress), full0, fixed, free, chain, resume
