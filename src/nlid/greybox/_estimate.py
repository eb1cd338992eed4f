"""``nlgreyest``: estimate the free parameters and initial states of a grey-box model.

The criterion is the toolbox's

    V(θ) = (1/m) Σ e(t, θ)² + (λ/m) (θ − θ*)ᵀ R (θ − θ*),

i.e. ``Σ e² + λ (θ − θ*)ᵀ R (θ − θ*)`` up to the factor 1/m (the regularised criterion of the
toolbox, whose Bayesian reading is the prior θ ~ N(θ*, σ²/λ R⁻¹); with the penalty added to the
*mean* instead, the MathWorks example's predictor-form gain K3 = 44.8 at λ = 0.1 would be
impossible), with
``e`` the simulation error of every output sample of every experiment (for a model in
predictor form, the one-step prediction error of its corrected ODE), θ the free parameter
elements followed by the free initial states, and θ* zero (``"zero"``) or the initial model's
values (``"model"``). Initial states are not regularised.

The residual Jacobian is ``jax.jacfwd`` of the whole multi-experiment simulation: forward-mode
derivatives pushed through every step of the ODE solver (``diffrax.ForwardMode``), i.e. the exact
derivatives of the computed trajectory, at roughly the cost of (1 + number of free parameters)
simulations run side by side. The residual and its Jacobian are compiled once per estimation.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from ..core._failure import EstimationError, ResidualLayout, review_estimate
from ..core._multistart import check_n_starts, run_in_turn, start_keys, validation_cost
from ..core._optim import least_squares
from ..core._report import StartRecord, build_report
from ..data._data import IOData
from ..data._validation import as_float_array
from ._model import GreyBox
from ._simulate import SimulationError, _data_key, _describe_failure

__all__ = ["nlgreyest"]

_SEARCHES = ("lm", "gn", "gna", "auto", "trf")
_HINT = "choose other initial parameter values or bounds"


class StartSimulationError(SimulationError, EstimationError):
    """The solver fails on the initial model: a simulation failure that stops the estimation.

    Both a :class:`SimulationError` (what happened, with the time) and an
    :class:`nlid.EstimationError` (why the estimation stopped), so either can be caught.
    """


def _free_initial_mask(model: GreyBox, n_exp: int, mode: Any) -> tuple[np.ndarray, np.ndarray]:
    """(n_exp, nx) initial values and the mask of those that are estimated."""
    if isinstance(mode, str):
        if mode not in ("model", "estimate", "fixed", "zero"):
            raise ValueError("'initial_states' must be 'model', 'estimate', 'fixed', 'zero' or "
                             f"an array; got {mode!r}")
        x0 = np.zeros((n_exp, model.nx)) if mode == "zero" else model.initial_state_values(n_exp)
        if mode == "model":
            free = np.zeros((n_exp, model.nx), dtype=bool)
            for i, p in enumerate(model.initial_states):
                f = ~p.fixed.reshape(-1)
                free[:, i] = f[0] if f.size == 1 else f
        else:
            free = np.full((n_exp, model.nx), mode == "estimate")
        return x0, free
    x0 = model._x0_matrix(as_float_array(mode, "initial_states"), n_exp)
    return x0, np.zeros((n_exp, model.nx), dtype=bool)


def nlgreyest(
    data: IOData,
    model: GreyBox,
    *,
    search: Literal["lm", "gn", "gna", "auto", "trf"] = "lm",
    max_iter: int = 20,
    regularization: tuple[Any, ...] | None = None,
    estimate_covariance: bool = True,
    initial_states: Any = "model",
    ftol: float = 1e-5,
    xtol: float = 1e-6,
    progress: bool = True,
    n_starts: int = 1,
    key: Any = None,
    validation: IOData | None = None,
) -> GreyBox:
    """Estimate a grey-box model by minimising its simulation (or prediction) error.

    Args:
        data: estimation data (IOData, one or several experiments, outputs required). A NaN
            output sample is left out of the criterion.
        model: the :class:`nlid.GreyBox` with initial parameter values, bounds and fixed flags.
        search: ``"lm"`` (Levenberg-Marquardt, the MathWorks example's choice), ``"gn"``, ``"gna"``,
            ``"auto"`` or ``"trf"`` (SciPy's trust-region reflective on the same Jacobian).
        max_iter: maximum number of iterations.
        regularization: ``None``, ``(lam, "zero" | "model")`` or ``(lam, nominal, R)`` with
            ``R`` a weight per free parameter element (or a matrix when no initial state is
            estimated): adds ``lam (θ − θ*)ᵀ R (θ − θ*)`` to the sum of squared errors
            (see the module notes).
        estimate_covariance: compute the parameter covariance ``(JᵀΛ⁻¹J)⁻¹`` (``λ (JᵀJ)⁻¹``
            for one output) and standard deviations at the optimum.
        initial_states: ``"model"`` (estimate the initial states whose ``fixed`` flag is False),
            ``"estimate"`` (all), ``"fixed"`` (none; the model's values), ``"zero"`` or an array
            (nx,) / (n_experiments, nx) of fixed values.
        ftol, xtol: termination tolerances (function and step).
        progress: show a progress bar with the loss per iteration.
        n_starts: number of searches from different starting points, run in turn (default 1,
            the model's values only). Start 0 is the model's values; each further start draws
            every free parameter element anew: uniformly between its bounds when both are
            finite, otherwise its value times a log-uniform factor in [1/2, 2] (a value of 0:
            uniformly in [-1, 1]), kept within the one finite bound. Initial states keep their
            start values. The start with the lowest training cost is returned, or with the
            lowest validation cost when ``validation`` is given; ``report.starts`` lists every
            start's costs and fit.
        key: int seed or jax PRNG key of the random starts (required when ``n_starts > 1``).
        validation: IOData on which every start's model is simulated (mean squared error) to
            choose among the starts; only used when ``n_starts > 1``.

    Returns:
        A new :class:`nlid.GreyBox` with the estimates, ``report`` (fit, MSE, FPE, iterations,
        parameter covariance and std), ``noise_variance`` and ``covariance``.

    Raises:
        ValueError: bad arguments or data that do not match the model.
        EstimationError: the simulation (or prediction) from the initial values overflows or
            becomes non-finite (the message names the first sample); when the ODE solver fails
            on the initial model, the error is also a :class:`nlid.SimulationError` and names
            the time where it failed.

    Warns:
        EstimationWarning: the estimated model fits the estimation data far below 0 % (e.g. an
            unstable model found from an unstable start); ``report.termination`` says the same.


    Example:
        >>> import numpy as np, nlid
        >>> def first_order(t, x, u, p, args):  # dx/dt = -a x + b u, y = x
        ...     return [-p["a"] * x[0] + p["b"] * u[0]], [x[0]]
        >>> start = nlid.GreyBox(first_order, 1, 1, 1,
        ...                      [nlid.Parameter("a", 1.0), nlid.Parameter("b", 0.5)],
        ...                      solver="rk4")
        >>> u = np.sign(np.sin(0.05 * np.arange(200)))
        >>> y = start.with_parameters(a=2.0, b=1.0).simulate(u, Ts=0.1).y
        >>> m = nlid.nlgreyest(nlid.IOData(y, u, 0.1), start, max_iter=10, progress=False)
        >>> {k: round(float(v), 3) for k, v in m.parameter_values.items()}
        {'a': 2.0, 'b': 1.0}
    """
    t_start = time.perf_counter()
    if not isinstance(model, GreyBox):
        raise TypeError(f"'model' must be an nlid.GreyBox; got {type(model).__name__}")
    if not isinstance(data, IOData):
        raise TypeError(f"'data' must be IOData; got {type(data).__name__}")
    if search not in _SEARCHES:
        raise ValueError(f"'search' must be one of {_SEARCHES}; got {search!r}")
    n_starts = check_n_starts(n_starts, key)
    model._check_data(data)
    if validation is not None:
        if not isinstance(validation, IOData):
            raise TypeError(f"'validation' must be IOData or None; got "
                            f"{type(validation).__name__}")
        model._check_data(validation)
    us, ys, t0s, Ts = model._records(data, None)
    n_exp = len(us)
    core = model._core

    # --- the free vector θ = [free parameter elements, free initial states]
    pvec0 = model._pvec()
    fixed = np.concatenate([p.fixed.reshape(-1) for p in model.parameters]) if \
        model.parameters else np.zeros(0, bool)
    lo_p = np.concatenate([p.minimum.reshape(-1) for p in model.parameters]) if \
        model.parameters else np.zeros(0)
    hi_p = np.concatenate([p.maximum.reshape(-1) for p in model.parameters]) if \
        model.parameters else np.zeros(0)
    free_p = np.flatnonzero(~fixed)
    x0_mat, free_x = _free_initial_mask(model, n_exp, initial_states)
    free_x_idx = np.argwhere(free_x)  # (k, 2): experiment, state
    lo_x = np.array([model.initial_states[i].minimum.reshape(-1)[
        0 if model.initial_states[i].minimum.size == 1 else e] for e, i in free_x_idx])
    hi_x = np.array([model.initial_states[i].maximum.reshape(-1)[
        0 if model.initial_states[i].maximum.size == 1 else e] for e, i in free_x_idx])
    theta0 = np.concatenate([pvec0[free_p], x0_mat[free_x]])
    lower = np.concatenate([lo_p[free_p], lo_x.reshape(-1)])
    upper = np.concatenate([hi_p[free_p], hi_x.reshape(-1)])
    n_tp, n_theta = free_p.size, theta0.size
    if n_theta == 0:
        raise ValueError("the model has no free parameters or initial states to estimate")
    if np.any(theta0 < lower) or np.any(theta0 > upper):
        raise ValueError("an initial state lies outside its bounds")

    # --- regularisation (λ, θ*, R) on the parameter elements only
    n_resid = int(sum(y.size for y in data.ys))
    reg = None
    if regularization is not None:
        if not isinstance(regularization, (tuple, list)) or len(regularization) not in (2, 3):
            raise ValueError("'regularization' must be (lam, 'zero' | 'model') or (lam, nominal, "
                             f"R); got {regularization!r}")
        lam, nominal = float(regularization[0]), regularization[1]
        if not np.isfinite(lam) or lam < 0:
            raise ValueError(f"regularization lambda must be a finite number >= 0; got {lam}")
        if nominal not in ("zero", "model"):
            raise ValueError(f"regularization nominal must be 'zero' or 'model'; got {nominal!r}")
        star = theta0.copy()
        if nominal == "zero":
            star[:n_tp] = 0.0
        R = regularization[2] if len(regularization) == 3 else None
        if R is None:
            Rw: Any = np.concatenate([np.ones(n_tp), np.zeros(n_theta - n_tp)])
        else:
            R = as_float_array(R, "regularization R")
            if R.ndim == 1 or R.ndim == 0:
                R = np.broadcast_to(R, (n_tp,))
                Rw = np.concatenate([R, np.zeros(n_theta - n_tp)])
            elif R.shape == (n_tp, n_tp):
                if n_theta > n_tp:
                    raise ValueError("a regularization matrix R needs initial_states that are not "
                                     "estimated (pass weights per parameter instead)")
                Rw = R
            else:
                raise ValueError(f"regularization R must be {n_tp} weights or ({n_tp}, {n_tp}); "
                                 f"got shape {R.shape}")
        # The toolbox's λ weighs the penalty against the *sum* of squared errors (the Bayesian
        # reading: prior N(θ*, σ²/λ R⁻¹)); least_squares adds it to the *mean*, hence λ/m.
        reg = (lam / n_resid, star, Rw)

    # --- residuals of all experiments, one compiled function
    correct = model.is_predictor
    u_j = [jnp.asarray(u) for u in us]
    y_np = [np.asarray(y) for y in data.ys]
    y_j = [jnp.asarray(np.nan_to_num(y)) for y in y_np]
    ok_j = [jnp.asarray(np.isfinite(y)) for y in y_np]
    ym_j = [None if y is None else jnp.asarray(y) for y in ys]  # for the ODE's interpolant
    free_p_j = jnp.asarray(free_p)
    fx_e = jnp.asarray(free_x_idx[:, 0]) if free_x_idx.size else jnp.zeros(0, int)
    fx_i = jnp.asarray(free_x_idx[:, 1]) if free_x_idx.size else jnp.zeros(0, int)
    args = model.args

    def unpack(theta: jax.Array) -> tuple[jax.Array, jax.Array]:
        pvec = jnp.asarray(pvec0).at[free_p_j].set(theta[:n_tp])
        x0 = jnp.asarray(x0_mat).at[fx_e, fx_i].set(theta[n_tp:])
        return pvec, x0

    def simulate_all(theta: jax.Array) -> tuple[list[jax.Array], list[jax.Array]]:
        pvec, x0 = unpack(theta)
        outs, codes = [], []
        for e in range(n_exp):
            yh, _, c = core.simulate(pvec, x0[e], u_j[e], ym_j[e], args, t0s[e], Ts, correct)
            outs.append(yh)
            codes.append(c)
        return outs, codes

    def residual_fn(theta: jax.Array) -> jax.Array:
        outs, codes = simulate_all(theta)
        parts = []
        for e in range(n_exp):
            r = jnp.where(ok_j[e], y_j[e] - outs[e], 0.0).reshape(-1)
            # A failed simulation gives NaN residuals: the search rejects the trial step.
            parts.append(jnp.where(jnp.all(codes[e] == 0), r, jnp.nan))
        return jnp.concatenate(parts)

    layout = ResidualLayout(tuple(y.shape[0] for y in y_np), model.ny,
                            subject="the prediction" if correct else "the simulation",
                            hint=_HINT)
    jac_fn = jax.jacfwd(residual_fn)  # one object: every start reuses its compilation

    def search_from(th0: np.ndarray) -> Any:
        try:
            return least_squares(
                residual_fn, th0, method=search, max_iter=max_iter, lower=lower, upper=upper,
                regularization=reg, jac_fn=jac_fn, ftol=ftol, xtol=xtol,
                progress=progress, desc="nlgreyest", layout=layout,
            )
        except EstimationError:
            # Say where the solver fails on the start, if it does (compiled only in this
            # case, to keep the normal path at one compilation of the residual and of its
            # Jacobian).
            _, codes0 = jax.jit(simulate_all)(jnp.asarray(th0))
            for e, c in enumerate(codes0):
                msg = _describe_failure(np.asarray(c), t0s[e], Ts, e, n_exp)
                if msg is not None:
                    raise StartSimulationError(
                        f"the initial model cannot be simulated on the data: {msg}: {_HINT}"
                    ) from None
            raise

    def fit_from(th0: np.ndarray) -> tuple[GreyBox, float]:
        res = search_from(th0)
        theta = np.clip(res.theta, lower, upper)
        return _estimated_model(model, data, res, theta, y_np, pvec0, free_p, x0_mat, free_x,
                                free_x_idx, n_exp, n_tp, n_theta, Ts, search, correct,
                                estimate_covariance, t_start), float(res.cost)

    if n_starts == 1:
        return fit_from(theta0)[0]
    starts = [theta0] + [_random_start(theta0, lower, upper, n_tp, k)
                         for k in start_keys(key, n_starts)]

    def one(i: int) -> tuple[GreyBox, StartRecord]:
        m, cost = fit_from(starts[i])
        v = (None, ()) if validation is None else validation_cost(m, validation)
        return m, StartRecord(i, cost, v[0], tuple(float(f) for f in m.report.fit_percent))

    best, records, pos = run_in_turn(one, n_starts)
    best.report.starts, best.report.best_start = records, records[pos].index
    best.report.elapsed_s = time.perf_counter() - t_start
    return best


def _random_start(theta0: np.ndarray, lower: np.ndarray, upper: np.ndarray, n_tp: int,
                  key: jax.Array) -> np.ndarray:
    """A random start of the free parameter elements (see ``nlgreyest(n_starts=)``)."""
    u = np.asarray(jax.random.uniform(key, (n_tp,), minval=-1.0, maxval=1.0))
    th = theta0.copy()
    lo, hi, v = lower[:n_tp], upper[:n_tp], theta0[:n_tp]
    boxed = np.isfinite(lo) & np.isfinite(hi)
    draw = np.where(v != 0, v * 2.0 ** u, u)
    draw = np.where(boxed, lo + (u + 1) / 2 * (hi - lo), np.clip(draw, lo, hi))
    th[:n_tp] = draw
    return th


def _estimated_model(model: GreyBox, data: IOData, res: Any, theta: np.ndarray,
                     y_np: list[np.ndarray], pvec0: np.ndarray, free_p: np.ndarray,
                     x0_mat: np.ndarray, free_x: np.ndarray, free_x_idx: np.ndarray, n_exp: int,
                     n_tp: int, n_theta: int, Ts: float, search: str, correct: bool,
                     estimate_covariance: bool, t_start: float) -> GreyBox:
    """The estimated grey box and its report from the search result."""
    # --- the estimated model
    pvec = pvec0.copy()
    pvec[free_p] = theta[:n_tp]
    new_params, o = [], 0
    for p in model.parameters:
        new_params.append(p.replace(value=pvec[o:o + p.size].reshape(p.shape)))
        o += p.size
    x0_new = x0_mat.copy()
    x0_new[free_x] = theta[n_tp:]
    new_states = []
    for i, p in enumerate(model.initial_states):
        col = x0_new[:, i]
        if n_exp == 1 and p.value.size == 1:
            new_states.append(p.replace(value=col[0], minimum=p.minimum.reshape(-1)[0],
                                        maximum=p.maximum.reshape(-1)[0],
                                        fixed=bool(p.fixed.reshape(-1)[0])))
        else:  # one value per experiment
            def per_exp(a: np.ndarray) -> np.ndarray:
                return np.array(np.broadcast_to(a.reshape(-1), (n_exp,)))
            new_states.append(p.replace(value=col, minimum=per_exp(p.minimum),
                                        maximum=per_exp(p.maximum), fixed=per_exp(p.fixed)))
    new = model._copy_with(parameters=new_params, initial_states=new_states)

    # Model outputs at the optimum from the residuals (no extra compile): ŷ = y − e.
    yhats, o = [], 0
    for y in y_np:
        n = y.size
        yhats.append(y - res.residuals[o:o + n].reshape(y.shape))
        o += n
    report = build_report(
        y_np, yhats, n_params=n_theta, method="NLGREYEST", search=search,
        focus="prediction" if correct else "simulation", iterations=res.n_iter,
        n_fev=res.n_fev, termination=res.termination,
        elapsed_s=time.perf_counter() - t_start, loss_history=res.history,
        data_name=data.name,
    )
    review_estimate(report, y_np, yhats, hint=_HINT)
    names = _theta_names(model, free_p, free_x_idx, n_exp)
    report.parameter_names = names
    new.noise_variance = report.noise_variance
    new.data_Ts = Ts
    # The estimated initial states belong to this record: predicting another one estimates its
    # own (GreyBox._initial_states_for).
    new._estimation_data_key = _data_key(data)
    if estimate_covariance:
        cov = _covariance(res.jacobian, report.noise_variance, model.ny, y_np)
        if np.all(np.isnan(cov)):
            report.termination += (" The parameter covariance is not available: the "
                                   "sensitivities at the estimate are not finite.")
        report.parameter_covariance = cov
        std_all = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        report.parameter_std = _std_by_name(model, free_p, std_all[:n_tp])
        new.covariance = cov
    new.report = report
    # The states along the record from the initial states just estimated.
    new.record_state_prior(data)
    return new


def _theta_names(model: GreyBox, free_p: np.ndarray, free_x_idx: np.ndarray,
                 n_exp: int) -> list[str]:
    labels = []
    for p in model.parameters:
        labels += [p.name] if p.size == 1 else [f"{p.name}[{j}]" for j in range(p.size)]
    names = [labels[i] for i in free_p]
    for e, i in free_x_idx:
        s = model.initial_states[i].name
        names.append(f"x0[{s}]" if n_exp == 1 else f"x0[{s}, exp {e}]")
    return names


def _std_by_name(model: GreyBox, free_p: np.ndarray, std: np.ndarray) -> dict[str, np.ndarray]:
    full = np.full(sum(p.size for p in model.parameters), np.nan)
    full[free_p] = std
    out, o = {}, 0
    for p in model.parameters:
        v = full[o:o + p.size].reshape(p.shape)
        out[p.name] = v if p.shape else np.asarray(float(v))
        o += p.size
    return out


def _covariance(J: np.ndarray, lam: np.ndarray, ny: int, ys: list[np.ndarray]) -> np.ndarray:
    """``(Jᵀ (I ⊗ Λ⁻¹) J)⁻¹`` of the output-error criterion at the optimum; all NaN when the
    Jacobian ``J`` is not finite there."""
    J = np.asarray(J)
    if ny == 1:
        H = J.T @ J / float(lam[0, 0])
    else:
        Li = np.linalg.inv(np.linalg.cholesky(lam))
        Jw = np.einsum("ij,njp->nip", Li, J.reshape(-1, ny, J.shape[1]))
        Jw = Jw.reshape(-1, J.shape[1])
        H = Jw.T @ Jw
    if not np.all(np.isfinite(H)):
        # sensitivities that overflow at the estimate (a search that ended in a stiff or
        # diverging region): the covariance is unknown, not a number to compute
        return np.full(H.shape, np.nan)
    # pinv: a parameter without influence (or at an active bound) gives a singular H.
    return np.linalg.pinv(H, rcond=1e-12, hermitian=True)
