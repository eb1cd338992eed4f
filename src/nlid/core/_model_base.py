"""What every identified model shares: names, sizes, report, simulation and prediction API."""

from __future__ import annotations

import abc
import warnings
from typing import Any

import jax.numpy as jnp
import numpy as np

from ..data._data import IOData, short_names
from ..data._validation import as_float_array, check_finite
from ._report import EstimationReport, format_summary, report_from_state, report_to_state
from ._statespace import ModelSource, StateSpaceForm

__all__ = ["IdentifiedModel", "is_simulation_horizon", "model_meta_state", "restore_model_meta",
           "renamed_keywords"]


def is_simulation_horizon(horizon: Any) -> bool:
    """Whether ``horizon`` means free-run simulation (``None`` or ``inf``).

    Args:
        horizon: ``None``, ``inf`` or a positive integer number of steps.

    Returns:
        ``True`` for simulation, ``False`` for a k-step-ahead prediction.

    Raises:
        TypeError: ``horizon`` is not a number (e.g. the string ``'10'``).
        ValueError: ``horizon`` is a number but not a positive integer or inf.
    """
    if horizon is None:
        return True
    if isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, (int, float, np.integer,
                                                                         np.floating)):
        raise TypeError(f"'horizon' must be a positive integer or inf (a number); got "
                        f"{type(horizon).__name__} {horizon!r}")
    if np.isinf(horizon):
        return True
    if np.isnan(horizon) or int(horizon) != horizon or horizon < 1:
        raise ValueError(f"'horizon' must be a positive integer or inf; got {horizon!r}")
    return False


def renamed_keywords(call: str, given: dict[str, Any], renames: dict[str, str],
                     values: dict[str, Any]) -> dict[str, Any]:
    """Map keywords of an earlier release onto their current names, with a warning.

    Args:
        call: the function's name for the messages, e.g. ``"state_space()"``.
        given: the extra keyword arguments the call received (``**kwargs``).
        renames: ``{old name: current name}``.
        values: the current keywords' values as passed (None when not passed).

    Returns:
        ``values`` with the old keywords' values filled in.

    Raises:
        TypeError: an unknown keyword, or both an old and its current name.
    """
    out = dict(values)
    for old, value in given.items():
        if old not in renames:
            raise TypeError(f"{call} got an unexpected keyword argument {old!r}")
        new = renames[old]
        if out.get(new) is not None:
            raise TypeError(f"{call}: pass {new!r} only ({old!r} is its former name)")
        warnings.warn(f"{call}: {old!r} is now called {new!r}", DeprecationWarning, stacklevel=3)
        out[new] = value
    return out


class IdentifiedModel(abc.ABC):
    """Base of the identified models (nonlinear ARX, Hammerstein-Wiener, neural SS, grey box).

    Subclasses set the attributes below in their constructor and implement :meth:`simulate`,
    :meth:`state_space` and :meth:`_summary_header`; output-error models inherit
    :meth:`predict` (k-step prediction equals simulation).

    Attributes:
        Ts: sample time (0 for continuous time).
        nx, nu, ny: numbers of states, inputs and outputs.
        state_names, input_names, output_names, input_units, output_units: channel metadata.
        name: model name.
        report: the :class:`EstimationReport` (None before estimation).
        noise_variance: (ny, ny) covariance of the model's errors.
    """

    Ts: float
    nx: int
    nu: int
    ny: int
    state_names: list[str]
    input_names: list[str]
    output_names: list[str]
    input_units: list[str]
    output_units: list[str]
    name: str
    report: EstimationReport | None
    noise_variance: np.ndarray
    # True when simulate() accepts x0="estimate" (every nlid family); compare() then starts
    # simulations from estimated initial states. A subclass without it keeps its own start.
    estimates_initial_state: bool = False
    # (mean (nx,), covariance (nx, nx)) of the states along the estimation data, set by the
    # estimators; the default x0 / P0 of state_space() (see record_state_prior).
    state_prior: tuple[np.ndarray, np.ndarray] | None = None

    def _init_metadata(self, *, Ts: float, nx: int, nu: int, ny: int,
                       state_names: list[str] | None = None,
                       input_names: list[str] | None = None,
                       output_names: list[str] | None = None,
                       input_units: list[str] | None = None,
                       output_units: list[str] | None = None,
                       name: str = "") -> None:
        """Set the common attributes with defaults (x1.., u1.., y1..)."""
        self.Ts = float(Ts)
        self.nx, self.nu, self.ny = int(nx), int(nu), int(ny)
        self.state_names = list(state_names) if state_names else [f"x{i + 1}" for i in range(nx)]
        self.input_names = list(input_names) if input_names else [f"u{i + 1}" for i in range(nu)]
        self.output_names = (list(output_names) if output_names
                             else [f"y{i + 1}" for i in range(ny)])
        self.input_units = list(input_units) if input_units else [""] * nu
        self.output_units = list(output_units) if output_units else [""] * ny
        self.name = name
        self.report = None
        self.noise_variance = np.eye(ny)

    # ------------------------------------------------------------------ API
    @abc.abstractmethod
    def simulate(self, data_or_u: Any, x0: Any = None, *, return_states: bool = False) -> Any:
        """Free-run simulation; returns IOData (and the states if ``return_states``)."""

    def predict(self, data: IOData, horizon: Any = 1) -> IOData:
        """k-step-ahead prediction. Output-error models: identical to simulation for every k."""
        is_simulation_horizon(horizon)
        self._check_data(data)
        return self.simulate(data)

    @abc.abstractmethod
    def state_space(self, **kw: Any) -> StateSpaceForm:
        """The model as ``x+ = f(x, u) + w``, ``y = h(x, u) + v`` with noise covariances."""

    @abc.abstractmethod
    def _summary_header(self) -> list[str]:
        """Structure lines of the display (the first lines of ``str(model)``)."""

    def _repr_structure(self) -> list[str]:
        """``key=value`` items of the structure for the one-line ``repr`` (sizes by default)."""
        return [f"nx={self.nx}"]

    def __str__(self) -> str:
        """The full display (what ``print(model)`` shows): structure, then the estimation."""
        return format_summary(self._summary_header(), self.report)

    def __repr__(self) -> str:
        """One line: class, structure, sample time, channel names, name and estimation fit."""
        items = [*self._repr_structure(), f"Ts={self.Ts:g}",
                 f"inputs={short_names(self.input_names)}",
                 f"outputs={short_names(self.output_names)}"]
        if self.name:
            items.append(f"name={self.name!r}")
        if self.report is not None:
            fit = ", ".join(f"{v:.1f}" for v in np.atleast_1d(self.report.fit_percent))
            items.append(f"fit=[{fit}]%")
        return f"{type(self).__name__}({', '.join(items)})"

    def save(self, path: Any) -> Any:
        """Write the model to ``path`` in the nlid format (JSON metadata + arrays, no pickle).

        Load it back with :func:`nlid.load`.
        """
        from ._serialize import save

        return save(self, path)

    # ------------------------------------------------------------------ helpers
    def _state_space_form(self, f: Any, h: Any, *, kwargs: dict[str, Any], Q: Any, R: Any,
                          S: Any = None, x0: Any = None, P0: Any = None, nx: int | None = None,
                          Ts: float | None = None,
                          state_names: Any = None) -> StateSpaceForm:
        """The one place a model's :class:`StateSpaceForm` is assembled.

        Every family's ``state_space()`` builds its ``f``, ``h`` and noise here, with the
        model's names, sizes and sample time, and records the (resolved) keyword arguments of the
        call so that saving the form stores the model and loading rebuilds the same ``f``, ``h``.

        Args:
            f, h: the state-transition and measurement functions (JAX).
            kwargs: the ``state_space()`` arguments that rebuild this form (arrays or None).
            Q, R, S, x0, P0: the noise covariances, initial state and its covariance.
            nx: number of states of the form (default the model's).
            Ts: the form's sample period (default the model's).
            state_names: the form's state names (default the model's).

        ``x0`` and ``P0`` left as None default to the model's :attr:`state_prior` (the mean and
        covariance of its states along the estimation data) when it has one.

        Returns:
            The :class:`StateSpaceForm`.
        """
        n = self.nx if nx is None else nx
        prior = self.state_prior
        if prior is not None and prior[0].shape == (n,):
            x0 = prior[0].copy() if x0 is None else x0
            P0 = prior[1].copy() if P0 is None else P0
        return StateSpaceForm(
            f=f, h=h, nx=n, Q=Q, R=R, S=S, x0=x0, P0=P0,
            Ts=self.Ts if Ts is None else Ts, nu=self.nu,
            state_names=self.state_names if state_names is None else state_names,
            input_names=self.input_names, output_names=self.output_names, name=self.name,
            source=ModelSource(self, dict(kwargs), f, h))

    def _estimated_initial_states(self, data: Any, starts: list[np.ndarray],
                                  ss: StateSpaceForm | None = None) -> list[np.ndarray]:
        """One estimated initial state per experiment of ``data`` (``x0="estimate"``).

        The state at the first sample that minimises the free-run simulation error through the
        model's state-space form (see :mod:`nlid.core._initial_state`), searched from ``starts``.

        Raises:
            ValueError: ``data`` is not IOData holding the model's outputs.
        """
        from ._initial_state import fit_initial_state, simulate_form

        if not isinstance(data, IOData) or data.ny != self.ny:
            raise ValueError("x0='estimate' needs IOData holding the measured outputs "
                             f"{self.output_names} to estimate the initial state from")
        self._check_data(data)
        ss = self.state_space() if ss is None else ss
        run = simulate_form(ss)
        out = []
        for y, u, x in zip(data.ys, data.us, starts, strict=True):
            uj = jnp.asarray(u)
            out.append(fit_initial_state(lambda x0, uj=uj: run(x0, uj), y, x))
        return out

    def _state_vector_x0s(self, data_or_u: Any, n_exp: int, x0: Any,
                          ss: StateSpaceForm | None = None) -> list[np.ndarray | None]:
        """Per-experiment initial states of a model whose ``x0`` is one state vector.

        ``None`` or ``"zero"`` give None (rest), an (nx,) array is used for every experiment, and
        ``"estimate"`` fits one per experiment through the form ``ss`` (default
        ``state_space()``; see :meth:`_estimated_initial_states`).

        Raises:
            ValueError: ``x0`` of another shape.
        """
        if isinstance(x0, str) and x0 == "estimate":
            return list(self._estimated_initial_states(data_or_u, [np.zeros(self.nx)] * n_exp,
                                                       ss))
        x0a = None
        if x0 is not None and not (isinstance(x0, str) and x0 == "zero"):
            x0a = as_float_array(x0, "x0").reshape(-1)
            if x0a.shape != (self.nx,):
                raise ValueError(f"'x0' must have shape ({self.nx},); got {np.shape(x0)}")
        return [x0a] * n_exp

    def record_state_prior(self, data: IOData, x0: Any = None) -> None:
        """Set :attr:`state_prior` from the states along ``data`` (the estimation data).

        A filter started on a new record knows nothing of that record's initial state but
        where the system usually is: the prior of the state at the first sample is the spread
        of the states over typical operation. The states are those of the model's free run on
        each experiment (the states the model's state-space form uses), from the initial state
        the estimator found, or from rest, pooled over all samples (a start from rest widens
        the spread a little, the safe side for a prior); their mean becomes the default ``x0``
        and their covariance, with eigenvalues floored at 1e-9 of the largest so that it is
        positive definite, the default ``P0`` of :meth:`state_space`. A small default ``P0``
        (the identity, MATLAB's) is narrower than the motion of most machines: the filter then
        trusts a start that is tens of units off and takes hundreds of samples to recover.

        Args:
            data: the estimation data.
            x0: the initial state of the free run (``simulate``'s ``x0``; default None, the
                model's own start). Estimating one here (``"estimate"``) would cost a compiled
                search per fit for a statistic that hardly depends on it.

        Example:
            >>> m.record_state_prior(est)                  # doctest: +SKIP
            >>> mean, cov = m.state_prior                  # doctest: +SKIP
        """
        self.state_prior = None
        try:
            _, xs = self.simulate(data, x0=x0, return_states=True)
        except (ValueError, FloatingPointError):
            return
        X = np.concatenate([np.asarray(x, float).reshape(len(x), -1) for x in xs], axis=0)
        X = X[np.all(np.isfinite(X), axis=1)]
        if X.shape[0] < 2 or X.shape[1] == 0:
            return
        with np.errstate(over="ignore", invalid="ignore"):
            mean = X.mean(axis=0)
            C = np.atleast_2d(np.cov(X, rowvar=False))
        if not (np.all(np.isfinite(C)) and np.all(np.isfinite(mean))):
            # states finite but beyond the float range once squared (a free run that grows
            # without bound): there is no spread of "typical operation" to record
            return
        w, V = np.linalg.eigh(0.5 * (C + C.T))
        top = float(max(w.max(), 0.0))
        if not top > 0:
            return
        C = (V * np.maximum(w, 1e-9 * top)) @ V.T
        self.state_prior = (mean, 0.5 * (C + C.T))

    def _check_data(self, data: IOData, *, need_outputs: bool = True) -> None:
        """Raise if ``data``'s channels differ from the model's."""
        if not isinstance(data, IOData):
            raise TypeError(f"'data' must be IOData; got {type(data).__name__}")
        if data.nu != self.nu:
            raise ValueError(f"'data' has {data.nu} input(s); the model has {self.nu}")
        if data.input_names != self.input_names:
            raise ValueError(
                f"'data' input names {data.input_names} differ from the model's "
                f"{self.input_names}"
            )
        if need_outputs:
            if data.ny != self.ny:
                raise ValueError(f"'data' has {data.ny} output(s); the model has {self.ny}")
            if data.output_names != self.output_names:
                raise ValueError(
                    f"'data' output names {data.output_names} differ from the model's "
                    f"{self.output_names}"
                )
        if self.Ts > 0 and not np.isclose(data.Ts, self.Ts, rtol=1e-9, atol=0):
            raise ValueError(f"'data' has Ts = {data.Ts:g} s; the model has Ts = {self.Ts:g} s")

    def _input_records(self, data_or_u: Any) -> list[np.ndarray]:
        """Inputs as one (N, nu) array per experiment, from IOData or an array."""
        if isinstance(data_or_u, IOData):
            self._check_data(data_or_u, need_outputs=False)
            return data_or_u.us
        u = as_float_array(data_or_u, "u")
        if u.ndim == 1:
            u = u[:, None] if self.nu == 1 else u[None, :]
        if u.ndim != 2 or u.shape[1] != self.nu:
            raise ValueError(f"'u' must have shape (N, {self.nu}); got {np.shape(data_or_u)}")
        return [check_finite(u, "u")]

    def _output_data(self, yhats: list[np.ndarray], like: Any = None, name: str = "") -> IOData:
        """Wrap model outputs as IOData with the model's channel names."""
        kw: dict[str, Any] = dict(output_names=self.output_names,
                                  output_units=self.output_units, name=name or self.name)
        Ts = self.Ts if self.Ts > 0 else 1.0
        if isinstance(like, IOData):
            kw.update(input_names=like.input_names, input_units=like.input_units,
                      tstart=like._tstart, experiment_names=like.experiment_names)
            Ts = like.Ts
            us: Any = like.us if len(yhats) > 1 else like.us[0]
        else:
            us = None
        ys: Any = yhats if len(yhats) > 1 else yhats[0]
        return IOData(ys, us, Ts, missing="keep", **kw)


# The IdentifiedModel fields every model file holds, in the order they are written.
_META_FIELDS = ("state_names", "input_names", "output_names", "input_units", "output_units")


def state_prior_to_arrays(model: IdentifiedModel, arrays: dict[str, np.ndarray]) -> None:
    """Put the model's state prior (the default ``x0``/``P0`` of its forms) into ``arrays``."""
    if model.state_prior is not None:
        arrays["state_prior_mean"] = np.asarray(model.state_prior[0], dtype=float)
        arrays["state_prior_cov"] = np.asarray(model.state_prior[1], dtype=float)


def state_prior_from_arrays(arrays: dict[str, np.ndarray]
                            ) -> tuple[np.ndarray, np.ndarray] | None:
    """Inverse of :func:`state_prior_to_arrays`; files written before the state prior existed
    have none (the forms then start at rest)."""
    if "state_prior_mean" not in arrays:
        return None
    return (np.array(arrays["state_prior_mean"], dtype=float),
            np.array(arrays["state_prior_cov"], dtype=float))


def model_meta_state(model: IdentifiedModel, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """The :class:`IdentifiedModel` fields every model file holds (names, units, Ts, report).

    ``noise_variance`` and the report's arrays go into ``arrays``; :func:`restore_model_meta`
    sets them back on a rebuilt model.
    """
    meta: dict[str, Any] = {k: [str(v) for v in getattr(model, k)] for k in _META_FIELDS}
    meta["name"] = str(model.name)
    arrays["Ts"] = np.array(model.Ts, dtype=float)
    arrays["noise_variance"] = np.asarray(model.noise_variance, dtype=float)
    state_prior_to_arrays(model, arrays)
    meta["report"] = report_to_state(model.report, "report", arrays)
    return meta


def restore_model_meta(model: IdentifiedModel, meta: dict[str, Any],
                       arrays: dict[str, np.ndarray]) -> None:
    """Inverse of :func:`model_meta_state` (on a model rebuilt from the file's parameters)."""
    for k in _META_FIELDS:
        vals = [str(v) for v in meta[k]]
        n = model.nx if k == "state_names" else model.ny if k.startswith("output") else model.nu
        if len(vals) != n:
            raise ValueError(f"the file's {k} has {len(vals)} entries; the model has {n}")
        setattr(model, k, vals)
    model.name = str(meta["name"])
    model.Ts = float(arrays["Ts"])
    model.noise_variance = np.array(arrays["noise_variance"], dtype=float)
    model.state_prior = state_prior_from_arrays(arrays)
    model.report = report_from_state(meta.get("report"), arrays, "report")
