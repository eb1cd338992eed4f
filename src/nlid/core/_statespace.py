"""The hand-off object between identified models and the state estimators.

Noise convention: the discrete-time model is

    x(k+1) = f(x(k), u(k)) + w(k),     y(k) = h(x(k), u(k)) + v(k),

with ``Var(w) = Q``, ``Var(v) = R`` and the *same-step* cross-covariance ``S = E[w(k) v(k)ᵀ]``.
For a nonlinear ARX model in innovations form ``x+ = F(x,u) + K e``, ``y = h(x,u) + e``,
``Var(e) = Λ`` this gives ``Q = K Λ Kᵀ``, ``S = K Λ``, ``R = Λ``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..data._validation import as_float_array, as_matrix, check_finite, check_psd
from ._serialize import arrays_to_tree, function_ref, pack, register, tree_to_arrays, unpack

__all__ = ["StateSpaceForm", "ModelSource"]


class ModelSource(NamedTuple):
    """How a model's ``state_space()`` made a form: saving the form stores the model and the
    keyword arguments, and loading rebuilds ``f`` and ``h`` by ``model.state_space(**kwargs)``.

    ``f`` and ``h`` are the functions that call returned; a form whose functions were replaced
    afterwards no longer matches them and is saved as a hand-written form.
    """

    model: Any
    kwargs: dict[str, Any]
    f: Callable[..., Any]
    h: Callable[..., Any]


@register
@dataclass(frozen=True, eq=False)
class StateSpaceForm:
    """State-transition and measurement functions with their noise covariances.

    Args:
        f: ``f(x, u) -> x_next`` over one sample period; JAX-traceable, unbatched
            (``x`` is (nx,), ``u`` is (nu,)).
        h: ``h(x, u) -> y``, (ny,).
        nx: number of states.
        Q: (nx, nx) process-noise covariance (positive semi-definite).
        R: (ny, ny) measurement-noise covariance (positive definite).
        S: (nx, ny) same-step cross-covariance ``E[w(k) v(k)ᵀ]`` or ``None``.
        x0: initial state (nx,), zeros if not given.
        Ts: sample time in seconds.
        nu: number of inputs (0 for a time series).
        P0: initial state covariance; ``Q`` plus a small multiple of the identity if not given
            is *not* assumed: ``None`` means the estimator asks for one explicitly or uses its
            own documented default.
        state_names, input_names, output_names: channel names for reports and plots.
        name: a label (the model's name).
        source: set by a model's ``state_space()`` (a :class:`ModelSource`: the model and its
            arguments); saving the form (:func:`nlid.save`) then stores the model, and loading
            rebuilds ``f`` and ``h`` from it. A hand-written form saves module-level ``f`` and
            ``h`` by import path.

    The joint covariance ``[[Q, S], [Sᵀ, R]]`` must be positive semi-definite.
    """

    f: Callable[..., Any]
    h: Callable[..., Any]
    nx: int
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray | None = None
    x0: np.ndarray | None = None
    Ts: float = 1.0
    nu: int = 1
    P0: np.ndarray | None = None
    state_names: Sequence[str] | None = None
    input_names: Sequence[str] | None = None
    output_names: Sequence[str] | None = None
    name: str = ""
    ny: int = field(init=False)
    # Set by the models' state_space() (a ModelSource), so that saving the form writes the model
    # and loading rebuilds f and h by model.state_space(**kwargs).
    source: ModelSource | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not callable(self.f):
            raise TypeError(f"'f' must be callable; got {type(self.f).__name__}")
        if not callable(self.h):
            raise TypeError(f"'h' must be callable; got {type(self.h).__name__}")
        nx = int(self.nx)
        if nx != self.nx or nx < 1:
            raise ValueError(f"'nx' must be a positive integer; got {self.nx!r}")
        nu = int(self.nu)
        if nu != self.nu or nu < 0:
            raise ValueError(f"'nu' must be a non-negative integer; got {self.nu!r}")
        x0 = np.zeros(nx) if self.x0 is None else as_float_array(self.x0, "x0").reshape(-1)
        if x0.shape != (nx,):
            raise ValueError(f"'x0' must have shape ({nx},); got {np.shape(self.x0)}")
        check_finite(x0, "x0")
        # Evaluate f and h once, abstractly, to learn ny and catch size errors early.
        xs = jax.ShapeDtypeStruct((nx,), jnp.float64)
        us = jax.ShapeDtypeStruct((nu,), jnp.float64)
        try:
            fx = jax.eval_shape(self.f, xs, us)
            hy = jax.eval_shape(self.h, xs, us)
        except Exception as err:  # noqa: BLE001 - re-raised with context
            raise ValueError(
                f"'f' and 'h' must accept (x of shape ({nx},), u of shape ({nu},)): {err}"
            ) from err
        if getattr(fx, "shape", None) != (nx,):
            raise ValueError(f"'f' must return shape ({nx},); it returns {fx.shape}")
        if len(hy.shape) != 1:
            raise ValueError(f"'h' must return a vector (ny,); it returns shape {hy.shape}")
        ny = int(hy.shape[0])
        Q = check_psd(as_matrix(self.Q, "Q", (nx, nx)), "Q", strict=False)
        R = check_psd(as_matrix(self.R, "R", (ny, ny)), "R", strict=True)
        S = None
        if self.S is not None:
            S = as_float_array(self.S, "S")
            if S.ndim == 1 and S.size == nx * ny:
                S = S.reshape(nx, ny)
            if S.shape != (nx, ny):
                raise ValueError(f"'S' must have shape ({nx}, {ny}); got {S.shape}")
            check_finite(S, "S")
            joint = np.block([[Q, S], [S.T, R]])
            check_psd(joint, "[[Q, S], [Sᵀ, R]]", strict=False, rtol=1e-8)
        P0 = None
        if self.P0 is not None:
            P0 = check_psd(as_matrix(self.P0, "P0", (nx, nx)), "P0", strict=True)
        Ts = float(self.Ts)
        if not np.isfinite(Ts) or Ts <= 0:
            raise ValueError(f"'Ts' must be a positive sample time; got {self.Ts!r}")
        for attr, val in (("nx", nx), ("nu", nu), ("x0", x0), ("Q", Q), ("R", R), ("S", S),
                          ("P0", P0), ("Ts", Ts), ("ny", ny)):
            object.__setattr__(self, attr, val)

    def __repr__(self) -> str:
        s = "None" if self.S is None else f"({self.nx}x{self.ny})"
        return (f"StateSpaceForm(name={self.name!r}, nx={self.nx}, nu={self.nu}, ny={self.ny}, "
                f"Ts={self.Ts:g}, S={s})")

    # ------------------------------------------------------------------ saving (nlid format)
    def save(self, path: Any) -> Any:
        """Write the form to ``path`` in the nlid format; load it with :func:`nlid.load`.

        A form made by a model's ``state_space()`` stores that model and the arguments; a
        hand-written one stores ``f`` and ``h`` by import path (module-level functions only),
        which :func:`nlid.load` imports only when ``allow_functions`` permits it.
        """
        from ._serialize import save

        return save(self, path)

    def _get_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        arrays: dict[str, np.ndarray] = {}
        meta: dict[str, Any] = {"nx": self.nx, "nu": self.nu, "name": str(self.name)}
        for k in ("state_names", "input_names", "output_names"):
            v = getattr(self, k)
            meta[k] = None if v is None else [str(n) for n in v]
        for k in ("Q", "R", "S", "x0", "P0"):
            v = getattr(self, k)
            if v is not None:
                arrays[k] = np.asarray(v, dtype=np.float64)
        arrays["Ts"] = np.array(self.Ts, dtype=np.float64)
        src = self.source
        if src is not None and src.f is self.f and src.h is self.h:
            meta["model"] = pack(src.model, "model", arrays)
            meta["kwargs"] = tree_to_arrays(dict(src.kwargs), "kwargs", arrays)
        else:  # hand-written (or f/h replaced after the model made it): functions by name
            try:
                meta["f"], meta["h"] = function_ref(self.f), function_ref(self.h)
            except ValueError as err:
                raise ValueError(
                    f"this StateSpaceForm cannot be saved: {err}. Save the model instead, or "
                    "build the form from module-level functions f and h") from None
        return meta, arrays

    @classmethod
    def _from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                    resolver: Any) -> StateSpaceForm:
        def opt(k: str) -> np.ndarray | None:
            return np.array(arrays[k], dtype=np.float64) if k in arrays else None

        for k in ("Q", "R", "Ts"):
            if k not in arrays:
                raise ValueError(f"the file is missing the StateSpaceForm array {k!r}")
        src = None
        if "model" in meta:
            model = unpack(meta["model"], arrays, resolver)
            kw = arrays_to_tree(meta["kwargs"], arrays)
            kw = {k: (v.item() if isinstance(v, np.ndarray) and v.ndim == 0 else v)
                  for k, v in kw.items()}
            # Arguments whose default changed since older files were written: those files
            # meant the old default (e.g. a grey box's zero-order-hold form).
            for k, v in getattr(model, "legacy_form_kwargs", {}).items():
                kw.setdefault(k, v)
            built = model.state_space(**kw)
            f, h = built.f, built.h
            src = ModelSource(model, kw, f, h)
        else:
            f, h = resolver(meta["f"]), resolver(meta["h"])
        return cls(f=f, h=h, nx=int(meta["nx"]), Q=opt("Q"), R=opt("R"), S=opt("S"),
                   x0=opt("x0"), Ts=float(arrays["Ts"]), nu=int(meta["nu"]), P0=opt("P0"),
                   state_names=meta["state_names"], input_names=meta["input_names"],
                   output_names=meta["output_names"], name=str(meta["name"]), source=src)
