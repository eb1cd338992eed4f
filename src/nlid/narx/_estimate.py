"""Estimation of nonlinear ARX models: :func:`nlarx`.

The criterion, starts and searches are described in :func:`nlarx`; the model itself, its
simulation and prediction kernels are in :mod:`._model`.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..blocks._mapping import LinearFcn, WaveletNetwork
from ..core._failure import EstimationError, ResidualLayout, review_estimate
from ..core._multistart import check_n_starts, run_in_turn, start_keys, validation_cost
from ..core._optim import least_squares
from ..core._report import StartRecord, build_report
from ..data._data import IOData
from ._model import (
    _SEARCHES,
    Focus,
    NonlinearARX,
    _check_focus,
    _make_simulator,
)
from ._regressors import LinearRegressor

__all__ = ["nlarx"]


def _parse_regularization(reg: Any, theta0: np.ndarray) -> tuple[float, np.ndarray, Any] | None:
    """``lam``, ``(lam, nominal)`` or ``(lam, nominal, R)``; nominal 'zero' or 'model'."""
    if reg is None:
        return None
    if np.isscalar(reg):
        reg = (reg,)
    if not isinstance(reg, (tuple, list)) or not 1 <= len(reg) <= 3:
        raise ValueError(
            "'regularization' must be lambda, (lambda, nominal) or (lambda, nominal, R) with "
            f"nominal 'zero' or 'model'; got {reg!r}"
        )
    lam = float(reg[0])
    if not np.isfinite(lam) or lam < 0:
        raise ValueError(f"'regularization' lambda must be a finite number >= 0; got {reg[0]!r}")
    nominal = reg[1] if len(reg) > 1 else "zero"
    if nominal not in ("zero", "model"):
        raise ValueError(f"'regularization' nominal must be 'zero' or 'model'; got {nominal!r}")
    R = reg[2] if len(reg) > 2 else None
    star = np.zeros_like(theta0) if nominal == "zero" else theta0.copy()
    return lam, star, R


_START_HINT = ("choose another start (init=, other regressors or output function, or an "
               "existing model)")


def _layout(model: NonlinearARX, ys: list[np.ndarray], focus: str) -> ResidualLayout:
    """The residuals of :func:`_residual_functions`, for the messages of a failed start."""
    D = model.regressor_set.max_lag
    return ResidualLayout(tuple(y.shape[0] - D for y in ys), model.ny, first=D,
                          subject=("the one-step prediction" if focus == "prediction"
                                   else "the simulation"), hint=_START_HINT)


def _residual_functions(model: NonlinearARX, ys: list[np.ndarray], us: list[np.ndarray],
                        focus: str) -> tuple[Callable, jax.Array]:
    """``(residual(theta) -> (m,), theta0)`` for the focus, experiments concatenated."""
    rs = model.regressor_set
    D = rs.max_lag
    g, theta0 = model._output_map()
    # Missing (NaN) measured outputs are left out of the criterion.
    masks = [jnp.asarray(np.all(np.isfinite(y[D:]), axis=1)) for y in ys]
    targets = [jnp.asarray(np.where(np.isfinite(y[D:]), y[D:], 0.0)) for y in ys]
    if focus == "prediction":
        Xs = [jnp.asarray(rs.measured_states(y, u)[:-1]) for y, u in zip(ys, us, strict=True)]
        Us = [jnp.asarray(u[D:]) for u in us]
        for X in Xs:
            if not np.all(np.isfinite(np.asarray(X))):
                raise ValueError(
                    "focus='prediction' needs finite measured outputs in the regressors; the "
                    "data hold missing outputs (fill them or use focus='simulation')"
                )
        batch = jax.vmap(g, in_axes=(None, 0, 0))

        def resid(theta: jax.Array) -> jax.Array:
            parts = [((Y - batch(theta, X, U)) * M[:, None]).ravel()
                     for Y, X, U, M in zip(targets, Xs, Us, masks, strict=True)]
            return jnp.concatenate(parts)

        return resid, theta0
    y_all = np.concatenate([y[np.all(np.isfinite(y), axis=1)] for y in ys], axis=0)
    lo, hi = y_all.min(axis=0), y_all.max(axis=0)
    span = np.maximum(hi - lo, 1e-12)
    sim = _make_simulator(g, rs, limits=(jnp.asarray(lo - span), jnp.asarray(hi + span)))
    x0s = [jnp.asarray(rs.state_from_past(y[:D], u[:D])) for y, u in zip(ys, us, strict=True)]
    Us = [jnp.asarray(u[D:]) for u in us]

    def resid_sim(theta: jax.Array) -> jax.Array:
        parts = [((Y - sim(theta, x0, U)) * M[:, None]).ravel()
                 for Y, x0, U, M in zip(targets, x0s, Us, masks, strict=True)]
        return jnp.concatenate(parts)

    return resid_sim, theta0


def nlarx(
    data: IOData,
    regressors: Any,
    output_fcn: Any = None,
    *,
    focus: Focus = "prediction",
    search: Literal["auto", "gn", "gna", "lm", "trf"] = "auto",
    max_iter: int = 20,
    regularization: Any = None,
    init: Literal["auto", "prediction", "linear"] = "auto",
    output_limits: Any = None,
    key: Any = None,
    progress: bool = True,
    name: str = "",
    n_starts: int = 1,
    validation: IOData | None = None,
) -> NonlinearARX:
    """Estimate a nonlinear ARX model (MATLAB's ``nlarx``).

    Args:
        data: estimation IOData (one or several experiments).
        regressors: a regressor or list of regressors, or an existing :class:`NonlinearARX`
            whose structure and parameters are the starting point (refinement).
        output_fcn: output function (default ``WaveletNetwork("auto")``); ignored when
            ``regressors`` is a model.
        focus: ``"prediction"`` (one-step errors, default) or ``"simulation"`` (simulation
            errors, exact gradients through the recursion).
        search: ``"auto"``, ``"gn"``, ``"gna"``, ``"lm"`` (or ``"trf"``), see
            :func:`nlid.core._optim.least_squares`.
        max_iter: maximum number of search iterations (0: the non-iterative fit only).
        regularization: ``lam``, ``(lam, nominal)`` or ``(lam, nominal, R)``: adds
            ``lam (θ−θ*)ᵀ R (θ−θ*)`` to the loss, θ* = 0 (``"zero"``) or the initial parameters
            (``"model"``).
        init: starting point of a simulation-focus search (ignored for prediction focus):
            ``"prediction"``, the output function's non-iterative one-step fit;
            ``"linear"``, a linear model on the same regressors estimated with simulation focus
            (Levenberg-Marquardt, ``max_iter`` iterations; when the regressors mix plain lags
            with other terms, first an output-error model on the plain lags alone, the other
            coefficients at zero, then on all of them), with the nonlinear part's output
            coefficients at zero, so
            the search grows the nonlinearity from a linear output-error model; ``"auto"``
            (default), whichever of the two has the lower simulation error on the estimation
            data. With ``"linear"`` and ``regularization=(lam, "model")`` the search is pulled
            towards that linear model. A one-step fit whose own-lag recursion is unstable (it
            often is on closed-loop records) is paired with a damped copy (the roots moved
            inside the unit circle, to 0.98), and the copy that simulates the data better is
            used, here and as the start of a linear output function's search.
        output_limits: saturation ``(lower, upper)`` of the model output (see
            :class:`NonlinearARX`); ``None`` (default) for none.
        key: seed or PRNG key for randomised initialisations (sigmoid network, MLP) and for
            the random starts of ``n_starts > 1`` (then required); ``None`` (default) seeds
            the single start with 0.
        progress: show a progress bar with the loss per iteration.
        name: model name.
        n_starts: number of searches from different initialisations, run in turn (default 1).
            Start 0 is the usual one (as ``n_starts=1``, including ``init``); starts 1, 2, ...
            draw new units from their own keys (split from ``key``): sigmoid and network
            functions a new random initialisation, wavelet networks the selected units with
            randomly moved centres and dilations (see ``WaveletNetwork.random_start``); they
            skip the linear start of ``init``. The start with the lowest training cost (the
            searched criterion) is returned, or with the lowest validation cost when
            ``validation`` is given; ``report.starts`` lists every start. Needs a fresh
            structure and an output function with parameters to draw (not ``LinearFcn``).
        validation: IOData on which each start's model is scored (one-step prediction for
            ``focus="prediction"``, simulation otherwise; mean squared error) to choose among
            the starts; only used when ``n_starts > 1``.

    Returns:
        The estimated :class:`NonlinearARX`; ``m.report`` holds fit, MSE, FPE, iterations,
        termination reason and elapsed time.

    Raises:
        ValueError: bad arguments (e.g. ``n_starts > 1`` without ``key``, with a given model or
            a linear output function), or too few usable samples for the regressors.
        EstimationError: a regressor is non-finite on the data (e.g. a custom function outside
            its domain), or the one-step prediction (or simulation) from the start is
            non-finite or overflows; the message names the first sample.

    Warns:
        EstimationWarning: the estimated model's prediction (or simulation, for
            ``focus="simulation"``) diverges on the estimation data or fits it far below 0 %;
            ``report.termination`` says the same.

    Example:
        >>> import numpy as np, nlid
        >>> u = np.random.default_rng(0).uniform(-2, 2, 150)
        >>> y = np.zeros(150)
        >>> for k in range(1, 150):  # a nonlinear first-order system
        ...     y[k] = 0.5 * y[k - 1] + np.tanh(u[k - 1])
        >>> d = nlid.IOData(y, u, 0.1, output_names="y", input_names="u")
        >>> m = nlid.nlarx(d, [nlid.LinearRegressor(["y", "u"], [1])], nlid.SigmoidNetwork(2),
        ...                max_iter=3, progress=False)
        >>> m.regressor_names
        ['y(t-1)', 'u(t-1)']
        >>> bool(m.report.fit_percent[0] > 75)
        True
    """
    t_start = time.perf_counter()
    if not isinstance(data, IOData):
        raise TypeError(f"'data' must be IOData; got {type(data).__name__}")
    focus = _check_focus(focus)
    if search not in _SEARCHES:
        raise ValueError(f"'search' must be one of {_SEARCHES}; got {search!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 0:
        raise ValueError(f"'max_iter' must be a non-negative integer; got {max_iter!r}")
    n_starts = check_n_starts(n_starts, key)
    if validation is not None and not isinstance(validation, IOData):
        raise TypeError(f"'validation' must be IOData or None; got {type(validation).__name__}")
    if init not in ("auto", "prediction", "linear"):
        raise ValueError(f"'init' must be 'auto', 'prediction' or 'linear'; got {init!r}")
    if n_starts > 1 and isinstance(regressors, NonlinearARX):
        raise ValueError("n_starts > 1 draws new initialisations: pass regressors and an "
                         "output function, not an estimated model (its parameters are one start)")
    keys = [0 if key is None else key, *start_keys(key, n_starts)]

    def one(i: int) -> tuple[NonlinearARX, float | None]:
        return _fit_one(data, regressors, output_fcn, i, keys[i], focus=focus, search=search,
                        max_iter=max_iter, regularization=regularization, init=init,
                        output_limits=output_limits, progress=progress, name=name,
                        t_start=t_start)

    if n_starts == 1:
        return one(0)[0]

    def scored(i: int) -> tuple[NonlinearARX, StartRecord]:
        m, cost = one(i)
        v = (None if validation is None else
             validation_cost(m, validation, 1 if focus == "prediction" else np.inf)[0])
        fit = tuple(float(f) for f in m.report.fit_percent)
        return m, StartRecord(i, float(m.report.mse if cost is None else cost), v, fit)

    best, records, pos = run_in_turn(scored, n_starts)
    best.report.starts, best.report.best_start = records, records[pos].index
    best.report.elapsed_s = time.perf_counter() - t_start
    return best


def _fit_one(data: IOData, regressors: Any, output_fcn: Any, start: int, key: Any, *,
             focus: str, search: str, max_iter: int, regularization: Any, init: str,
             output_limits: Any, progress: bool, name: str, t_start: float
             ) -> tuple[NonlinearARX, float | None]:
    """One start of :func:`nlarx`: start 0 the usual initialisation, others a random one.

    Returns:
        The model and the searched criterion at its end (None without a search).
    """
    if isinstance(regressors, NonlinearARX):
        regressors._require_fitted()
        model = copy.deepcopy(regressors)
        model.report = None
        if name:
            model.name = name
        fresh = False
    else:
        model = NonlinearARX(
            regressors, WaveletNetwork("auto") if output_fcn is None else output_fcn,
            output_names=data.output_names, input_names=data.input_names, Ts=data.Ts,
            output_units=data.output_units, input_units=data.input_units, name=name,
            output_limits=output_limits,
        )
        fresh = True
    ys, us = model._records(data)
    rs = model.regressor_set
    D = rs.max_lag
    n_rows = sum(y.shape[0] - D for y in ys)
    if n_rows < rs.n_regressors + 2:
        raise ValueError(
            f"'data' gives {n_rows} usable samples after the largest lag ({D}); at least "
            f"{rs.n_regressors + 2} are needed for {rs.n_regressors} regressors"
        )
    model.estimation_start = "given model"
    if fresh:
        _initialize(model, ys, us, key, random_start=start > 0)
        model.estimation_start = ("one-step least squares" if start == 0
                                  else f"random start #{start}")
        if focus == "simulation" and init != "prediction" and max_iter > 0 and start == 0 \
                and not isinstance(model.output_fcn, LinearFcn):
            _linear_start(model, ys, us, init, search=search, max_iter=int(max_iter),
                          progress=progress)
    damp = (fresh and focus == "simulation" and init != "prediction" and max_iter > 0
            and start == 0 and isinstance(model.output_fcn, LinearFcn))
    theta0 = model.get_theta()
    iterations, n_fev, history = 0, 0, []
    termination = "Non-iterative estimation (least squares for the linear parameters)."
    needs_search = max_iter > 0 and (model.output_fcn.needs_iterations or focus == "simulation"
                                     or regularization is not None)
    cost = None
    if needs_search:
        resid, _ = _residual_functions(model, ys, us, focus)
        if damp:
            # the whole model is linear: the search is an output-error fit, from the one-step
            # fit or, if that one's free run is unstable, its damped copy when that simulates
            # better
            damped = _stabler_start(model, resid, theta0)
            if not np.array_equal(damped, theta0):
                theta0 = damped
                model.set_theta(theta0)
                model.estimation_start = "one-step least squares, damped to a stable free run"
        reg = _parse_regularization(regularization, theta0)
        res = least_squares(resid, theta0, method=search, max_iter=int(max_iter),
                            regularization=reg, progress=progress,
                            desc=f"NLARX ({focus} focus)", layout=_layout(model, ys, focus))
        model.set_theta(res.theta)
        iterations, n_fev, history = res.n_iter, res.n_fev, res.history
        termination = res.termination
        cost = float(res.cost)
    _finish(model, data, ys, us, focus=focus, search=search if needs_search else "none",
            iterations=iterations, n_fev=n_fev, termination=termination, history=history,
            elapsed=time.perf_counter() - t_start)
    model.record_state_prior(data)
    return model, cost


def _linear_start(model: NonlinearARX, ys: list[np.ndarray], us: list[np.ndarray], init: str,
                  *, search: str, max_iter: int, progress: bool) -> None:
    """Replace the start by a simulation-focus linear model if ``init`` asks for it.

    The linear model on all regressors starts from a linear output-error model on the plain
    lagged channels (a stable start), and both are fitted by Levenberg-Marquardt.

    Args:
        model: the initialised model (normalisation and output-function parameters set).
        ys, us: the estimation records.
        init: ``"linear"`` (always take the linear model) or ``"auto"`` (only if its simulation
            error is lower than that of the one-step start).
        search: the user's search method (not used for these internal fits; kept for the
            call signature).
        max_iter: iterations of each internal fit.
        progress: show progress bars.
    """
    lim = model.output_limits
    lin = NonlinearARX(model.regressors, LinearFcn(), output_names=model.output_names,
                       input_names=model.input_names, Ts=model.Ts,
                       output_limits=None if lim is None else (lim[0], lim[1]))
    lin.normalization = model.normalization
    lin.parameters, lin.constants = [], []
    Rn, Yn = _normalized_regressors(model, ys, us)
    # Columns of plain lagged channels (LinearRegressor); the others (powers, products, custom
    # functions) are what makes the one-step fit unstable in free run.
    plain = np.concatenate([np.full(len(r.terms()), isinstance(r, LinearRegressor))
                            for r in model.regressor_set.specs])
    staged = bool(plain.any() and not plain.all())
    for j in range(model.ny):
        p, c = LinearFcn().initialize(Rn, Yn[:, j])
        if staged:
            # One-step least squares on the plain lags only, the other coefficients at zero: the
            # one-step fit with cubic regressors is often unstable in simulation, and a search
            # started in the clipped (diverging) regime does not recover.
            ps, _ = LinearFcn().initialize(Rn[:, plain], Yn[:, j])
            L = np.zeros(plain.size)
            L[plain] = np.asarray(ps["L"])
            # The centre of every column is 0 (normalised data), so d carries over.
            p = {"L": jnp.asarray(L), "d": jnp.asarray(ps["d"])}
        lin.parameters.append(jax.tree_util.tree_map(np.asarray, p))
        lin.constants.append(jax.tree_util.tree_map(np.asarray, c))
    resid_lin, th_lin = _residual_functions(lin, ys, us, "simulation")
    th_lin = _stabler_start(lin, resid_lin, np.asarray(th_lin))
    # Levenberg-Marquardt for this internal start whatever the user's search: with strongly
    # collinear lagged (and cubed) regressors the simulation Hessian has a few eigenvalues five
    # orders above the rest, and the subspace Gauss-Newton ("gna") keeps only those directions,
    # takes a negligible step and stops on the step tolerance after one iteration.
    if staged:
        # Stage 1: a linear output-error model on the plain lags (the flat parameter vector
        # is [L (m,), d] per output; the other L entries stay zero).
        free = np.concatenate([np.append(plain, True) for _ in range(model.ny)])
        idx = jnp.asarray(np.flatnonzero(free))
        base = jnp.asarray(th_lin)

        def resid_plain(phi: jax.Array) -> jax.Array:
            return resid_lin(base.at[idx].set(phi))

        res1 = least_squares(resid_plain, th_lin[free], method="lm", max_iter=max_iter,
                             progress=progress, desc="NLARX linear start (plain lags)",
                             layout=_layout(lin, ys, "simulation"))
        th_lin = th_lin.copy()
        th_lin[free] = res1.theta
    res = least_squares(resid_lin, th_lin, method="lm", max_iter=max_iter, progress=progress,
                        desc="NLARX linear start (simulation focus)",
                        layout=_layout(lin, ys, "simulation"))
    lin.set_theta(res.theta)
    candidate = []
    for fcn_p, fcn_c, lp, lc in zip(model.parameters, model.constants, lin.parameters,
                                    lin.constants, strict=True):
        # both centres are the mean of the normalised regressors; shift d if they differ
        d = np.asarray(lp["d"]) + (np.asarray(fcn_c["r"]) - np.asarray(lc["r"])) @ lp["L"]
        p = model.output_fcn.from_linear(fcn_p, fcn_c, lp["L"], d)
        candidate.append(jax.tree_util.tree_map(np.asarray, p))
    if init == "auto":
        resid, th_pred = _residual_functions(model, ys, us, "simulation")
        cost = _mean_square(resid)  # one compilation for both starts
        th_lin_full, _ = ravel_pytree(candidate)
        cost_pred, cost_lin = float(cost(th_pred)), float(cost(th_lin_full))
        if not cost_lin < cost_pred or not np.isfinite(cost_lin):
            return
    model.parameters = candidate
    model.estimation_start = "linear model (simulation focus)"


def _mean_square(resid: Callable[[jax.Array], jax.Array]) -> Callable[[jax.Array], jax.Array]:
    """The compiled mean squared residual ``θ -> mean(resid(θ)²)``, to compare starts."""
    return jax.jit(lambda th: jnp.mean(resid(th) ** 2))


def _stabler_start(model: NonlinearARX, resid: Callable[[jax.Array], jax.Array],
                   theta: np.ndarray) -> np.ndarray:
    """``theta`` or its copy with every output's own lags damped (:func:`_stable_own_lags`),
    whichever has the lower simulation error; ``theta`` when it is stable or the damped copy is
    no better.

    The damped copy is only a candidate: an integrating output (a position of a velocity) has a
    root at 1 that the one-step fit may put just outside the unit circle, and its free run over
    the record is still the better start.

    Args:
        model: the linear model ``theta`` belongs to (for its parameter layout, normalisation
            and regressors; it is not changed).
        resid: the simulation-error residual function of ``model``'s flat parameters.
        theta: the one-step fit's flat parameters.

    Returns:
        The flat parameters of the start.
    """
    _, unravel = ravel_pytree(model.parameters)
    params = unravel(jnp.asarray(theta))
    damped = np.asarray(ravel_pytree(
        [dict(p, L=jnp.asarray(_stable_own_lags(model, np.asarray(p["L"]), j)))
         for j, p in enumerate(params)])[0])
    if np.array_equal(damped, theta):
        return theta
    cost = _mean_square(resid)  # one compilation for both
    with np.errstate(over="ignore", invalid="ignore"):
        c_one, c_damped = float(cost(jnp.asarray(theta))), float(cost(jnp.asarray(damped)))
    if np.isfinite(c_damped) and (not np.isfinite(c_one) or c_damped < c_one):
        return damped
    return theta


def _stable_own_lags(model: NonlinearARX, L: np.ndarray, j: int) -> np.ndarray:
    """``L`` with output ``j``'s own-lag coefficients damped so that their recursion is stable.

    A one-step least-squares fit on a measured record, above all one taken in closed loop,
    often has an autoregressive part ``A(q) = 1 - Σ a_k q^-k`` (over the plain lags of output
    ``j``) with a root outside the unit circle: its free run grows without bound, and a search
    on the simulation error started there finds no usable gradient. Multiplying each ``a_k`` by
    ``ρ^k`` moves every root of ``A`` by the factor ρ, towards the origin, and keeps the lag
    structure (sparse lags stay sparse); ρ takes the largest root to 0.98. Stable fits are
    returned unchanged. Other outputs' lags and the input terms are left as they are.

    Args:
        model: the model whose normalisation and regressor layout ``L`` refers to.
        L: (n_regressors,) coefficients on the normalised regressors of output ``j``.
        j: the output.

    Returns:
        The (possibly) damped copy of ``L``.
    """
    L = np.array(L, dtype=float)
    name = model.output_names[j]
    nz = model.normalization
    cols, lags, col = [], [], 0
    for spec in model.regressor_set.specs:
        for _, atoms in spec.terms():
            if (isinstance(spec, LinearRegressor) and not spec.absolute and len(atoms) == 1
                    and atoms[0][0] == name):
                cols.append(col)
                lags.append(int(atoms[0][1]))
            col += 1
    if not cols:
        return L
    a = np.zeros(max(lags) + 1)
    a[0] = 1.0
    for c, k in zip(cols, lags, strict=True):
        # physical coefficient of y_j(t-k) in y_j(t): the regressors and the output are
        # normalised by their own centres and scales
        a[k] -= nz["output_scale"][j] * L[c] / nz["regressor_scale"][c]
    radius = float(np.max(np.abs(np.roots(a)))) if a.size > 1 else 0.0
    if not np.isfinite(radius) or radius < 1.0:
        return L
    rho = 0.98 / radius
    for c, k in zip(cols, lags, strict=True):
        L[c] *= rho ** k
    return L


def _measured_regressors(model: NonlinearARX, ys: list[np.ndarray], us: list[np.ndarray]
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Measured regressors and outputs of the complete (finite) rows, experiments stacked."""
    rs = model.regressor_set
    D = rs.max_lag
    Rs, Ys = [], []
    for e, (y, u) in enumerate(zip(ys, us, strict=True)):
        X = rs.measured_states(y, u)[:-1]
        ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(y[D:]), axis=1)
        R = rs.batch(X[ok], u[D:][ok])
        bad = ~np.isfinite(R)
        if bad.any():  # e.g. a custom function outside its domain (log, sqrt of the data)
            row, col = (int(v) for v in np.argwhere(bad)[0])
            of = f" of experiment {e}" if len(ys) > 1 else ""
            raise EstimationError(
                f"the regressor {rs.names[col]!r} is non-finite at sample "
                f"{int(np.flatnonzero(ok)[row]) + D}{of} of the estimation data, so the start "
                "(a least-squares fit on the measured regressors) cannot be computed: change the "
                "regressor or the data")
        Rs.append(R)
        Ys.append(y[D:][ok])
    return np.concatenate(Rs, axis=0), np.concatenate(Ys, axis=0)


def _normalized_regressors(model: NonlinearARX, ys: list[np.ndarray], us: list[np.ndarray]
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised measured regressors and outputs of the complete rows."""
    R, Y = _measured_regressors(model, ys, us)
    nz = model.normalization
    return ((R - nz["regressor_center"]) / nz["regressor_scale"],
            (Y - nz["output_center"]) / nz["output_scale"])


def _initialize(model: NonlinearARX, ys: list[np.ndarray], us: list[np.ndarray],
                key: Any, *, random_start: bool = False) -> None:
    """Normalisation from the estimation regressors, then the non-iterative fit per output
    (``random_start``: the output function's random start instead)."""
    rs = model.regressor_set
    R, Y = _measured_regressors(model, ys, us)
    if R.shape[0] < rs.n_regressors + 2:
        raise ValueError(
            f"'data' gives only {R.shape[0]} complete (finite) regressor rows; at least "
            f"{rs.n_regressors + 2} are needed"
        )
    rc, rsc = R.mean(axis=0), R.std(axis=0)
    rsc = np.where(rsc > 0, rsc, 1.0)  # a constant regressor is only centred
    oc, osc = Y.mean(axis=0), Y.std(axis=0)
    osc = np.where(osc > 0, osc, 1.0)
    model.normalization = {"regressor_center": rc, "regressor_scale": rsc,
                           "output_center": oc, "output_scale": osc}
    Rn = (R - rc) / rsc
    keys = jax.random.split(jax.random.PRNGKey(key) if isinstance(key, (int, np.integer))
                            else key, model.ny)
    params, consts = [], []
    for j in range(model.ny):
        init = model.output_fcn.random_start if random_start else model.output_fcn.initialize
        p, c = init(Rn, (Y[:, j] - oc[j]) / osc[j], key=keys[j])
        params.append(jax.tree_util.tree_map(np.asarray, p))
        consts.append(jax.tree_util.tree_map(np.asarray, c))
    model.parameters, model.constants = params, consts
    model._kernels = {}


def _finish(model: NonlinearARX, data: IOData, ys: list[np.ndarray], us: list[np.ndarray], *,
            focus: str, search: str, iterations: int, n_fev: int, termination: str,
            history: list[float], elapsed: float) -> None:
    """Report (focus-dependent outputs) and the innovations variance."""
    D = model.max_lag
    one_step = model.predict(data, horizon=1)
    yhat = one_step.ys if focus == "prediction" else model.simulate(data).ys
    d = model.n_params
    model.report = build_report(
        ys, yhat, n_params=d, method="NLARX", search=search, focus=focus,
        iterations=iterations, n_fev=n_fev, termination=termination, elapsed_s=elapsed,
        loss_history=history, data_name=data.name, skip=D,
    )
    hint = _START_HINT
    if focus == "simulation" and search != "none":
        hint += ("; during the search the fed-back output was limited to the data range widened "
                 "by its span on each side, the simulation here is not")
    review_estimate(model.report, ys, yhat, skip=D, hint=hint, stacklevel=4)
    E = np.concatenate([(y - yh)[D:] for y, yh in zip(ys, one_step.ys, strict=True)], axis=0)
    E = E[np.all(np.isfinite(E), axis=1)]
    n = E.shape[0]
    denom = n - d / model.ny if n - d / model.ny > 0 else n
    model.noise_variance = E.T @ E / denom
