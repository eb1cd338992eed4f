"""Output functions of nonlinear ARX models (the toolbox's "mapping objects").

Each class here is a *specification* (number of units, options). Fitting it to data gives two
pytrees of arrays:

* ``params``: the free parameters (refined by the estimation search);
* ``consts``: fixed arrays found from the data (centre, PCA projections).

``fcn.evaluate(params, consts, r)`` maps one (normalised) regressor vector ``r`` (m,) to a scalar,
as a pure JAX function. A model with several outputs holds one fitted function per output.

Formulas, with ``x`` the regressor row and ``r`` its estimation mean:

* wavelet network:
  ``F(x) = (x−r) P L + d + Σ a_s κ(b_s((x−r)Q − c_s)) + Σ a_w ψ(b_w((x−r)Q − c_w))``,
  ``κ(z) = exp(−½|z|²)``, ``ψ(z) = (q − |z|²) exp(−½|z|²)``;
* sigmoid network: ``F(x) = (x−r) P L + d + Σ a_k σ((x−r) Q b_k − c_k)``;
* linear: ``F(x) = (x−r) L + d``;
* MLP: ``F(x) = (x−r) L + d + W_n σ(… σ(W_1 (x−r) + b_1) …)``.
"""

from __future__ import annotations

import abc
import string
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from ..core._export import ACTIVATION_SOURCE, MLP_SOURCE, mlp_arrays
from ..core._serialize import register
from ._mlp import ACTIVATIONS, MLP

__all__ = ["OutputFunction", "WaveletNetwork", "SigmoidNetwork", "LinearFcn", "NetworkFcn",
           "as_output_function"]

Params = dict[str, Any]


def _key(key: Any) -> jax.Array:
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key))
    return key


def _pca(R: np.ndarray, rtol: float = 1e-8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre, orthonormal projection P (m, p) and whitening projection Q (m, p) of ``R``.

    Components with singular values below ``rtol`` times the largest are dropped (linearly
    dependent regressors), so p <= m.
    """
    r = R.mean(axis=0)
    Xc = R - r
    _, s, vt = np.linalg.svd(Xc / np.sqrt(R.shape[0]), full_matrices=False)
    if s.size == 0 or s[0] == 0:
        raise ValueError("the regressors are constant over the estimation data; nothing to fit")
    k = int(np.sum(s > rtol * s[0]))
    P = vt[:k].T
    Q = P / s[:k]  # whitened coordinates: unit variance along every principal direction
    return r, P, Q


def _lstsq(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    return coef

# NumPy forms of the output functions, for ``export_python``. Each is a ``string.Template``
# whose fields are ``$name`` (the function defined), ``$prefix`` (the key prefix of its arrays in
# the exported module's ``_P``) and, for networks, ``$n_layers``, ``$activation`` and
# ``$linear_term``. Every function returns the value at the normalised regressors ``r`` and
# its gradient with respect to ``r``; with ``xc = r − r̄`` and ``z = xc Q``:
#
# * linear: ``∇F = L``;
# * wavelet network: ``∇F = P L + Q ∇_z``, ``∇_z = Σ_s −a_s e_s b_s² (z − c_s)
#   + Σ_w a_w e_w (−2 − (q − s_w)) b_w² (z − c_w)`` with ``s = |b (z − c)|²``, ``e = exp(−s/2)``;
# * sigmoid network: ``∇F = P L + Q bᵀ (a ⊙ σ'(b z − c))``;
# * MLP: the network's input Jacobian (the exporter's ``_mlp`` helper) plus ``L``.
_LINEAR_NUMPY = string.Template('''
def $name(r):
    """Linear output function at the normalised regressors r: value and gradient."""
    p = "$prefix"
    return (r - _P[p + "r"]) @ _P[p + "L"] + _P[p + "d"], _P[p + "L"].copy()
''')

_WAVELET_NUMPY = string.Template('''
def $name(r):
    """Wavelet network at the normalised regressors r: value and gradient."""
    p = "$prefix"
    xc = r - _P[p + "r"]
    z = xc @ _P[p + "Q"]
    q = z.shape[0]
    y = xc @ _P[p + "P"] @ _P[p + "L"] + _P[p + "d"]
    ds = z[None, :] - _P[p + "c_s"]
    s_s = np.sum((_P[p + "b_s"][:, None] * ds) ** 2, axis=1)
    e_s = np.exp(-0.5 * s_s)
    dw = z[None, :] - _P[p + "c_w"]
    s_w = np.sum((_P[p + "b_w"][:, None] * dw) ** 2, axis=1)
    e_w = np.exp(-0.5 * s_w)
    y = y + np.sum(_P[p + "a_s"] * e_s)
    y = y + np.sum(_P[p + "a_w"] * (q - s_w) * e_w)
    # d/ds exp(-s/2) = -e/2 and d/ds (q - s) exp(-s/2) = -e (1 + (q - s)/2); ds/dz = 2 b² (z - c)
    g_s = -_P[p + "a_s"] * e_s * _P[p + "b_s"] ** 2
    g_w = _P[p + "a_w"] * e_w * (-2.0 - (q - s_w)) * _P[p + "b_w"] ** 2
    grad_z = g_s @ ds + g_w @ dw
    return y, _P[p + "P"] @ _P[p + "L"] + _P[p + "Q"] @ grad_z
''')

_SIGMOID_NUMPY = string.Template('''
def $name(r):
    """Sigmoid network at the normalised regressors r: value and gradient."""
    p = "$prefix"
    xc = r - _P[p + "r"]
    z = xc @ _P[p + "Q"]
    s = 1.0 / (1.0 + np.exp(-(_P[p + "b"] @ z - _P[p + "c"])))
    y = xc @ _P[p + "P"] @ _P[p + "L"] + _P[p + "d"] + np.sum(_P[p + "a"] * s)
    grad_z = _P[p + "b"].T @ (_P[p + "a"] * s * (1.0 - s))
    return y, _P[p + "P"] @ _P[p + "L"] + _P[p + "Q"] @ grad_z
''')

_NETWORK_NUMPY = string.Template('''
def $name(r):
    """Network (plus linear term) at the normalised regressors r: value and gradient."""
    p = "$prefix"
    xc = r - _P[p + "r"]
    out, jac = _mlp(xc, p + "net", $n_layers, $activation)
    y, grad = out[0], jac[0]
    if $linear_term:
        y = y + xc @ _P[p + "L"]
        grad = grad + _P[p + "L"]
    return y, grad
''')


class OutputFunction(abc.ABC):
    """Base class of the output-function specifications."""

    @abc.abstractmethod
    def initialize(self, R: np.ndarray, y: np.ndarray, *, key: Any = 0) -> tuple[Params, Params]:
        """Non-iterative fit to normalised regressors ``R`` (N, m) and output ``y`` (N,).

        Returns:
            ``(params, consts)``.
        """

    @abc.abstractmethod
    def evaluate(self, params: Params, consts: Params, r: jax.Array) -> jax.Array:
        """The output (scalar) at one regressor vector ``r`` (m,)."""

    @abc.abstractmethod
    def describe(self, params: Params) -> str:
        """One line for the model display, e.g. ``"Wavelet network with 3 units"``."""

    @property
    def needs_iterations(self) -> bool:
        """False when the initial fit is already the least-squares optimum (linear in params)."""
        return True

    def random_start(self, R: np.ndarray, y: np.ndarray, *, key: jax.Array
                     ) -> tuple[Params, Params]:
        """A random start for a multi-start estimation (``nlarx(n_starts=)``).

        Default: :meth:`initialize` seeded by ``key`` (the networks draw their units from it).

        Raises:
            ValueError: the function is linear in its parameters (one start is the optimum).
        """
        if not self.needs_iterations:
            raise ValueError(f"{type(self).__name__} is linear in its parameters: its one "
                             "start is the least-squares optimum, so n_starts > 1 has nothing "
                             "to draw")
        return self.initialize(R, y, key=key)

    def from_linear(self, params: Params, consts: Params, L: Any, d: Any) -> Params:
        """Parameters that make the function the affine map ``(x − r) L + d`` (r = the centre
        of ``consts``): the nonlinear part's output coefficients are set to zero and its inner
        parameters (dilations, translations, hidden weights) are kept, so a search can grow the
        nonlinearity from a linear model.

        Args:
            params, consts: a fitted function's parameters and constants.
            L: (m,) linear coefficients on the centred regressors.
            d: offset.
        """
        raise NotImplementedError(f"{type(self).__name__} cannot start from a linear model")

    # NumPy form (export): the class's template, filled by ``numpy_form``.
    _numpy_template: string.Template | None = None

    def numpy_form(self, params: Params, consts: Params, *, name: str, prefix: str
                   ) -> tuple[dict[str, np.ndarray], str, list[str]]:
        """The function as NumPy source for an exported module.

        Args:
            params, consts: the fitted function's parameters and constants.
            name: the name of the Python function the source defines, ``name(r) -> (value,
                gradient)`` at one normalised regressor vector ``r``.
            prefix: the key prefix of this function's arrays in the module's ``_P`` dict, so
                several functions can live in one module.

        Returns:
            ``(arrays, source, helpers)``: the arrays under their prefixed keys, the function's
            source and the shared helper sources it needs (added once per module).

        Raises:
            TypeError: the function has no NumPy form.
        """
        if self._numpy_template is None:
            raise TypeError(f"output function {self!r} has no NumPy form to export")
        arrays = {prefix + k: np.asarray(v, dtype=np.float64) for k, v in consts.items()}
        arrays.update({prefix + k: np.asarray(v, dtype=np.float64) for k, v in params.items()})
        return arrays, self._numpy_template.substitute(name=name, prefix=prefix), []

    def evaluate_batch(self, params: Params, consts: Params, R: jax.Array) -> jax.Array:
        """``evaluate`` over the rows of ``R`` (N, m) -> (N,)."""
        return jax.vmap(lambda r: self.evaluate(params, consts, r))(R)


def _linear_part(params: Params, consts: Params, r: jax.Array) -> tuple[jax.Array, jax.Array]:
    xc = r - consts["r"]
    return xc, xc @ consts["P"] @ params["L"] + params["d"]


# ---------------------------------------------------------------------- wavelet network
@register
class WaveletNetwork(OutputFunction):
    """Wavelet network (MATLAB's ``idWaveletNetwork``): linear term, offset, radial scaling
    functions and wavelets on a PCA projection of the regressors.

    Initialisation is non-iterative (Zhang 1997): a library of candidate units on a dyadic lattice
    of the whitened regressor space (scaling functions at the coarsest level, wavelets at levels
    ``0 … max_levels-1`` with dilation ``dilation_step**j`` and translation step
    ``translation_step / dilation``), only where at least ``min_points`` samples fall in a unit's
    support (where the wavelet is positive); units are picked by orthogonal least squares and the
    linear coefficients are solved by least squares. ``n_units="auto"`` picks the number that
    minimises the generalised cross-validation score ``N·RSS / (N − p)²``, where p counts the
    linear terms plus ``1 + ln C`` per unit (C = library size: each unit is the best of C
    candidates, so it costs more than one degree of freedom). The estimation search then
    refines every parameter but the projections.

    Args:
        n_units: number of units (scaling functions plus wavelets), or ``"auto"``.
        dilation_step: ratio of the dilations of successive levels (> 1).
        translation_step: lattice step in units of the unit's width (> 0).
        max_levels: number of wavelet levels in the candidate library.
        min_points: fewest samples in a candidate's support.
        max_candidates: cap on the library size (the best-populated cells are kept per level).
        max_units: largest number considered by ``"auto"``.
    """

    _numpy_template = _WAVELET_NUMPY

    def __init__(
        self,
        n_units: int | Literal["auto"] = "auto",
        *,
        dilation_step: float = 2.0,
        translation_step: float = 1.0,
        max_levels: int = 10,
        min_points: int = 10,
        max_candidates: int = 400,
        max_units: int = 100,
    ) -> None:
        if n_units != "auto" and (
            isinstance(n_units, bool) or not isinstance(n_units, (int, np.integer)) or n_units < 0
        ):
            raise ValueError(
                "WaveletNetwork: 'n_units' must be a non-negative integer or 'auto'; "
                f"got {n_units!r}"
            )
        if not dilation_step > 1:
            raise ValueError(f"WaveletNetwork: 'dilation_step' must be > 1; got {dilation_step!r}")
        if not translation_step > 0:
            raise ValueError(
                f"WaveletNetwork: 'translation_step' must be > 0; got {translation_step!r}"
            )
        for name, v in (("max_levels", max_levels), ("min_points", min_points),
                        ("max_candidates", max_candidates), ("max_units", max_units)):
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"WaveletNetwork: {name!r} must be a positive integer; got {v!r}")
        self.n_units = n_units if n_units == "auto" else int(n_units)
        self.dilation_step = float(dilation_step)
        self.translation_step = float(translation_step)
        self.max_levels = int(max_levels)
        self.min_points = int(min_points)
        self.max_candidates = int(max_candidates)
        self.max_units = int(max_units)

    def __repr__(self) -> str:
        return f"WaveletNetwork({self.n_units!r})"

    # saving (nlid format, see nlid.core._serialize): the specification only; the fitted arrays
    # belong to the model that uses it
    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        return {"n_units": self.n_units, "dilation_step": self.dilation_step,
                "translation_step": self.translation_step, "max_levels": self.max_levels,
                "min_points": self.min_points, "max_candidates": self.max_candidates,
                "max_units": self.max_units}, {}

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> WaveletNetwork:
        n = meta["n_units"]
        return cls(n if n == "auto" else int(n), dilation_step=float(meta["dilation_step"]),
                   translation_step=float(meta["translation_step"]),
                   max_levels=int(meta["max_levels"]), min_points=int(meta["min_points"]),
                   max_candidates=int(meta["max_candidates"]), max_units=int(meta["max_units"]))

    # -- candidate library
    def _library(self, Z: np.ndarray) -> list[tuple[str, float, np.ndarray]]:
        """Candidates ``(kind, dilation, translation)`` on the dyadic lattice, where data is."""
        N, q = Z.shape
        norms = np.linalg.norm(Z, axis=1)
        # Coarsest dilation: one unit centred on the data spans (nearly) all of it, i.e. the radial
        # argument |b (z - c)|² stays near 1 over the bulk of the samples.
        b0 = 1.0 / max(float(np.quantile(norms, 0.9)), 1e-12)
        out: list[tuple[str, float, np.ndarray]] = [("s", b0, np.zeros(q))]
        per_level = max(1, self.max_candidates // self.max_levels)
        for j in range(self.max_levels):
            b = b0 * self.dilation_step**j
            h = self.translation_step / b
            cells, counts = np.unique(np.round(Z / h).astype(np.int64), axis=0, return_counts=True)
            order = np.argsort(-counts, kind="stable")
            kept = 0
            # The support holds the cell, so only well-populated cells are worth checking.
            for ci in order[: 4 * per_level]:
                c = cells[ci] * h
                support = np.sum(np.sum((b * (Z - c)) ** 2, axis=1) < q)
                if support < self.min_points:
                    continue
                out.append(("w", b, c))
                kept += 1
                if kept >= per_level:
                    break
            if kept == 0:
                break  # finer levels have even smaller supports
        return out

    @staticmethod
    def _unit_column(kind: str, b: float, c: np.ndarray, Z: np.ndarray) -> np.ndarray:
        s = np.sum((b * (Z - c)) ** 2, axis=1)
        g = np.exp(-0.5 * s)
        return g if kind == "s" else (Z.shape[1] - s) * g

    def initialize(self, R: np.ndarray, y: np.ndarray, *, key: Any = 0) -> tuple[Params, Params]:
        R = np.asarray(R, float)
        y = np.asarray(y, float).reshape(-1)
        N = R.shape[0]
        r, P, Q = _pca(R)
        Xc = R - r
        Z = Xc @ Q
        A_lin = np.column_stack([Xc @ P, np.ones(N)])
        n_lin = A_lin.shape[1]
        lib = self._library(Z)
        G = np.column_stack([self._unit_column(k, b, c, Z) for k, b, c in lib])
        # Orthogonal least squares: work in the complement of the linear part.
        qa, _ = np.linalg.qr(A_lin)
        e = y - qa @ (qa.T @ y)
        Gp = G - qa @ (qa.T @ G)
        rss = [float(e @ e)]
        chosen: list[int] = []
        avail = np.ones(len(lib), dtype=bool)
        limit = self.max_units if self.n_units == "auto" else self.n_units
        limit = min(limit, len(lib), max(N - n_lin - 1, 0))
        if self.n_units != "auto" and limit < self.n_units:
            raise ValueError(
                f"WaveletNetwork: only {min(len(lib), limit)} candidate units fit the data "
                f"(N = {N}); cannot select n_units = {self.n_units}; use fewer units or 'auto'"
            )
        for _ in range(limit):
            nrm2 = np.sum(Gp**2, axis=0)
            ok = avail & (nrm2 > 1e-10 * max(float(np.max(nrm2)), 1e-300))
            if not ok.any():
                break
            gain = np.where(ok, (Gp.T @ e) ** 2 / np.where(ok, nrm2, 1.0), -np.inf)
            k = int(np.argmax(gain))
            g = Gp[:, k] / np.sqrt(nrm2[k])
            e = e - g * (g @ e)
            Gp = Gp - np.outer(g, g @ Gp)
            avail[k] = False
            chosen.append(k)
            rss.append(float(e @ e))
        if self.n_units == "auto":
            # Each unit is the best of len(lib) candidates, so it buys more than one degree of
            # freedom: count it as 1 + ln(C) parameters (risk inflation); plain GCV with one
            # parameter per unit keeps fitting noise with greedy selection.
            n = np.arange(len(rss))
            dof = n_lin + n * (1.0 + np.log(max(len(lib), 1)))
            gcv = N * np.asarray(rss) / np.maximum(N - dof, 1) ** 2
            chosen = chosen[: int(np.argmin(gcv))]
        elif len(chosen) < self.n_units:
            raise ValueError(
                f"WaveletNetwork: the candidate library holds only {len(chosen)} independent "
                f"units; cannot select n_units = {self.n_units}"
            )
        units = [lib[k] for k in chosen]
        A = np.column_stack([A_lin] + [G[:, k] for k in chosen])
        coef = _lstsq(A, y)
        q = Z.shape[1]
        sc = [(i, u) for i, u in enumerate(units) if u[0] == "s"]
        wv = [(i, u) for i, u in enumerate(units) if u[0] == "w"]
        a = coef[n_lin:]
        params = {
            "L": coef[: P.shape[1]],
            "d": np.asarray(coef[P.shape[1]]),
            "a_s": np.array([a[i] for i, _ in sc]),
            "b_s": np.array([u[1] for _, u in sc]),
            "c_s": np.array([u[2] for _, u in sc]).reshape(-1, q),
            "a_w": np.array([a[i] for i, _ in wv]),
            "b_w": np.array([u[1] for _, u in wv]),
            "c_w": np.array([u[2] for _, u in wv]).reshape(-1, q),
        }
        return _as_jnp(params), _as_jnp({"r": r, "P": P, "Q": Q})

    def random_start(self, R: np.ndarray, y: np.ndarray, *, key: jax.Array
                     ) -> tuple[Params, Params]:
        """The units chosen by :meth:`initialize`, moved at random; linear coefficients refitted.

        Every unit's dilation is multiplied by a log-uniform factor in [1/2, 2] and its centre
        moved by a normal step of 0.5/dilation per coordinate (of the whitened regressors);
        then the linear term, offset and unit coefficients are solved again by least squares.
        """
        params, consts = self.initialize(R, y)
        R = np.asarray(R, float)
        y = np.asarray(y, float).reshape(-1)
        r, P, Q = (np.asarray(consts[k]) for k in ("r", "P", "Q"))
        Xc = R - r
        Z = Xc @ Q
        q = Z.shape[1]
        ks = jax.random.split(key, 4)
        out = {k: np.asarray(v) for k, v in params.items()}
        cols = []
        for kind, kb, kc in (("s", ks[0], ks[1]), ("w", ks[2], ks[3])):
            b, c = out[f"b_{kind}"], out[f"c_{kind}"]
            b = b * 2.0 ** np.asarray(jax.random.uniform(kb, b.shape, minval=-1.0, maxval=1.0))
            c = c + np.asarray(jax.random.normal(kc, c.shape)) * (0.5 / b)[:, None]
            out[f"b_{kind}"], out[f"c_{kind}"] = b, c
            s_ = np.sum((b[None, :, None] * (Z[:, None, :] - c[None])) ** 2, axis=2)
            cols.append(np.exp(-0.5 * s_) if kind == "s" else (q - s_) * np.exp(-0.5 * s_))
        A = np.column_stack([Xc @ P, np.ones(len(y)), *cols])
        coef = _lstsq(A, y)
        n_l, n_s = P.shape[1], out["b_s"].size
        out["L"], out["d"] = coef[:n_l], np.asarray(coef[n_l])
        out["a_s"], out["a_w"] = coef[n_l + 1:n_l + 1 + n_s], coef[n_l + 1 + n_s:]
        return _as_jnp(out), consts

    def evaluate(self, params: Params, consts: Params, r: jax.Array) -> jax.Array:
        xc, y = _linear_part(params, consts, r)
        z = xc @ consts["Q"]
        q = z.shape[0]
        s_s = jnp.sum((params["b_s"][:, None] * (z[None, :] - params["c_s"])) ** 2, axis=1)
        s_w = jnp.sum((params["b_w"][:, None] * (z[None, :] - params["c_w"])) ** 2, axis=1)
        y = y + jnp.sum(params["a_s"] * jnp.exp(-0.5 * s_s))
        return y + jnp.sum(params["a_w"] * (q - s_w) * jnp.exp(-0.5 * s_w))

    def from_linear(self, params: Params, consts: Params, L: Any, d: Any) -> Params:
        out = dict(params)
        # (x − r) P L_p = (x − r) L for L in the span of P (P orthonormal, PCA of the data)
        out["L"] = jnp.asarray(consts["P"]).T @ jnp.asarray(L)
        out["d"] = jnp.asarray(d, dtype=jnp.float64)
        out["a_s"] = jnp.zeros_like(params["a_s"])
        out["a_w"] = jnp.zeros_like(params["a_w"])
        return out

    def describe(self, params: Params) -> str:
        n = int(np.size(params["a_s"]) + np.size(params["a_w"]))
        return f"Wavelet network with {n} unit{'s' if n != 1 else ''}"


# ---------------------------------------------------------------------- sigmoid network
@register
class SigmoidNetwork(OutputFunction):
    """Sigmoid network (MATLAB's ``idSigmoidNetwork``): linear term, offset and ``n_units`` ridge
    sigmoids on a whitened PCA projection.

    Initialisation: random ridge directions with dilations in [1, 3] (from ``key``), each
    sigmoid centred at a randomly drawn estimation sample, then least squares for the linear
    coefficients ``(L, d, a)``; the search refines everything afterwards.

    Args:
        n_units: number of sigmoid units (>= 0; default 10).
    """

    _numpy_template = _SIGMOID_NUMPY

    def __init__(self, n_units: int = 10) -> None:
        if isinstance(n_units, bool) or not isinstance(n_units, (int, np.integer)) or n_units < 0:
            raise ValueError(
                f"SigmoidNetwork: 'n_units' must be a non-negative integer; got {n_units!r}"
            )
        self.n_units = int(n_units)

    def __repr__(self) -> str:
        return f"SigmoidNetwork({self.n_units})"

    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        return {"n_units": self.n_units}, {}

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> SigmoidNetwork:
        return cls(int(meta["n_units"]))

    def initialize(self, R: np.ndarray, y: np.ndarray, *, key: Any = 0) -> tuple[Params, Params]:
        R = np.asarray(R, float)
        y = np.asarray(y, float).reshape(-1)
        N = R.shape[0]
        r, P, Q = _pca(R)
        Xc = R - r
        Z = Xc @ Q
        q = Z.shape[1]
        k1, k2, k3 = jax.random.split(_key(key), 3)
        n = self.n_units
        dirs = np.array(jax.random.normal(k1, (n, q)))
        dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
        dil = np.asarray(jax.random.uniform(k2, (n,), minval=1.0, maxval=3.0))
        b = dirs * dil[:, None]
        centre = np.asarray(jax.random.randint(k3, (n,), 0, N))
        c = np.sum(b * Z[centre], axis=1)
        S = 1.0 / (1.0 + np.exp(-(Z @ b.T - c)))
        A = np.column_stack([Xc @ P, np.ones(N), S])
        coef = _lstsq(A, y)
        p = P.shape[1]
        params = {"L": coef[:p], "d": np.asarray(coef[p]), "a": coef[p + 1:], "b": b, "c": c}
        return _as_jnp(params), _as_jnp({"r": r, "P": P, "Q": Q})

    def evaluate(self, params: Params, consts: Params, r: jax.Array) -> jax.Array:
        xc, y = _linear_part(params, consts, r)
        z = xc @ consts["Q"]
        return y + jnp.sum(params["a"] * jax.nn.sigmoid(params["b"] @ z - params["c"]))

    def from_linear(self, params: Params, consts: Params, L: Any, d: Any) -> Params:
        out = dict(params)
        out["L"] = jnp.asarray(consts["P"]).T @ jnp.asarray(L)
        out["d"] = jnp.asarray(d, dtype=jnp.float64)
        out["a"] = jnp.zeros_like(params["a"])
        return out

    def describe(self, params: Params) -> str:
        n = int(np.size(params["a"]))
        return f"Sigmoid network with {n} unit{'s' if n != 1 else ''}"


# ---------------------------------------------------------------------- linear
@register
class LinearFcn(OutputFunction):
    """Linear output function ``F(x) = (x − r) L + d`` (MATLAB's ``idLinear``), fitted by linear
    least squares; a nonlinear ARX model with it and linear regressors is an ARX model."""

    _numpy_template = _LINEAR_NUMPY

    def __repr__(self) -> str:
        return "LinearFcn()"

    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        return {}, {}

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> LinearFcn:
        return cls()

    @property
    def needs_iterations(self) -> bool:
        return False

    def initialize(self, R: np.ndarray, y: np.ndarray, *, key: Any = 0) -> tuple[Params, Params]:
        R = np.asarray(R, float)
        y = np.asarray(y, float).reshape(-1)
        r = R.mean(axis=0)
        coef = _lstsq(np.column_stack([R - r, np.ones(R.shape[0])]), y)
        return _as_jnp({"L": coef[:-1], "d": np.asarray(coef[-1])}), _as_jnp({"r": r})

    def evaluate(self, params: Params, consts: Params, r: jax.Array) -> jax.Array:
        return (r - consts["r"]) @ params["L"] + params["d"]

    def from_linear(self, params: Params, consts: Params, L: Any, d: Any) -> Params:
        return {"L": jnp.asarray(L, dtype=jnp.float64), "d": jnp.asarray(d, dtype=jnp.float64)}

    def describe(self, params: Params) -> str:
        return "Linear with offset"


# ---------------------------------------------------------------------- MLP adapter
@register
class NetworkFcn(OutputFunction):
    """An :class:`nlid.MLP` used as output function, in parallel with a linear term and offset.

    The hidden layers start from the MLP's own initialiser (seeded by ``key``); the output layer,
    the linear term and the offset are then solved by least squares, and the search refines
    everything.

    Args:
        mlp: the network specification (hidden layer sizes, activation, initialisers).
        linear: include the linear term ``(x − r) L`` (the offset is always present).
    """

    _numpy_template = _NETWORK_NUMPY

    def __init__(self, mlp: MLP, linear: bool = True) -> None:
        if not isinstance(mlp, MLP):
            raise TypeError(f"NetworkFcn: 'mlp' must be an nlid.MLP; got {type(mlp).__name__}")
        self.mlp = mlp
        self.linear = bool(linear)

    def __repr__(self) -> str:
        return f"NetworkFcn(MLP({list(self.mlp.layers)}, {self.mlp.activation!r}))"

    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        m = self.mlp  # the specification; a built MLP's weights are not used by NetworkFcn
        return {"layers": [int(n) for n in m.layers], "activation": m.activation,
                "weights_init": m.weights_init, "bias_init": m.bias_init,
                "linear": self.linear}, {}

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> NetworkFcn:
        mlp = MLP([int(n) for n in meta["layers"]], str(meta["activation"]),
                  str(meta["weights_init"]), str(meta["bias_init"]))  # type: ignore[arg-type]
        return cls(mlp, linear=bool(meta["linear"]))

    def _hidden(self, params: Params, xc: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.mlp.activation]
        h = xc
        for w, b in zip(params["W"], params["b"], strict=True):
            h = act(w @ h + b)
        return h

    def initialize(self, R: np.ndarray, y: np.ndarray, *, key: Any = 0) -> tuple[Params, Params]:
        R = np.asarray(R, float)
        y = np.asarray(y, float).reshape(-1)
        N, m = R.shape
        r = R.mean(axis=0)
        Xc = R - r
        net = self.mlp.build(m, 1, key=_key(key))
        W = [np.asarray(w) for w in net.weights[:-1]]
        b = [np.asarray(v) for v in net.biases[:-1]]
        H = np.asarray(jax.vmap(lambda x: self._hidden({"W": W, "b": b}, x))(jnp.asarray(Xc)))
        cols = [H, np.ones((N, 1))] + ([Xc] if self.linear else [])
        coef = _lstsq(np.column_stack(cols), y)
        nh = H.shape[1]
        params = {"W": W, "b": b, "w_out": coef[:nh], "d": np.asarray(coef[nh])}
        if self.linear:
            params["L"] = coef[nh + 1:]
        return _as_jnp(params), _as_jnp({"r": r})

    def evaluate(self, params: Params, consts: Params, r: jax.Array) -> jax.Array:
        xc = r - consts["r"]
        y = self._hidden(params, xc) @ params["w_out"] + params["d"]
        if self.linear:
            y = y + xc @ params["L"]
        return y

    def from_linear(self, params: Params, consts: Params, L: Any, d: Any) -> Params:
        if not self.linear:
            raise NotImplementedError("a NetworkFcn without linear term cannot start from a "
                                      "linear model")
        out = dict(params)
        out["L"] = jnp.asarray(L, dtype=jnp.float64)
        out["d"] = jnp.asarray(d, dtype=jnp.float64)
        out["w_out"] = jnp.zeros_like(params["w_out"])
        return out

    def numpy_form(self, params: Params, consts: Params, *, name: str, prefix: str
                   ) -> tuple[dict[str, np.ndarray], str, list[str]]:
        W = [np.asarray(w, dtype=np.float64) for w in params["W"]]
        b = [np.asarray(v, dtype=np.float64) for v in params["b"]]
        W.append(np.asarray(params["w_out"], dtype=np.float64).reshape(1, -1))
        b.append(np.asarray(params["d"], dtype=np.float64).reshape(1))
        arrays = {prefix + "r": np.asarray(consts["r"], dtype=np.float64),
                  **mlp_arrays(prefix + "net", W, b)}
        if self.linear:
            arrays[prefix + "L"] = np.asarray(params["L"], dtype=np.float64)
        src = _NETWORK_NUMPY.substitute(name=name, prefix=prefix, n_layers=len(W),
                                        activation=repr(self.mlp.activation),
                                        linear_term=repr(self.linear))
        return arrays, src, [ACTIVATION_SOURCE, MLP_SOURCE]

    def describe(self, params: Params) -> str:
        return (f"Multi-layer network, hidden layers {list(self.mlp.layers)} "
                f"({self.mlp.activation})" + (" with linear term" if self.linear else ""))


def _as_jnp(tree: Params) -> Params:
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.float64), tree)


def as_output_function(obj: Any, label: str = "output_fcn") -> OutputFunction:
    """An :class:`OutputFunction` from a specification (an ``nlid.MLP`` is wrapped)."""
    if isinstance(obj, OutputFunction):
        return obj
    if isinstance(obj, MLP):
        return NetworkFcn(obj)
    if isinstance(obj, str):
        names = {"wavenet": WaveletNetwork, "waveletnetwork": WaveletNetwork,
                 "sigmoidnet": SigmoidNetwork, "sigmoidnetwork": SigmoidNetwork,
                 "linear": LinearFcn}
        if obj.lower() in names:
            return names[obj.lower()]()
        raise ValueError(f"{label!r}: unknown output function name {obj!r}; use one of "
                         f"{sorted(names)} or an object such as nlid.WaveletNetwork(3)")
    raise TypeError(
        f"{label!r} must be an output function (nlid.WaveletNetwork, nlid.SigmoidNetwork, "
        f"nlid.LinearFcn, nlid.MLP); got {type(obj).__name__}"
    )
