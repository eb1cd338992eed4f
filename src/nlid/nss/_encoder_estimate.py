"""Training of the encoder neural state space on input/output records: :func:`nlssest_io`.

Truncated-simulation training (SUBNET): every sample ``s`` of the record that has ``n_window``
samples before it and ``horizon`` samples from it on starts a *section*; the encoder reads the
window before ``s`` and the model simulates ``horizon`` steps from the state it gives. The loss is
the mean squared error of the simulated outputs over a batch of sections (normalised units),
``vmap``-ed over the sections; Adam updates the weights after every batch, the batches drawn
afresh every epoch. One compiled call runs an epoch (a ``lax.scan`` over its batches). After every
epoch the whole validation record is simulated from its encoded start and the weights with the
lowest validation error are kept (early stopping on that error with ``patience``).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..blocks._mlp import MLP
from ..core._failure import EstimationError, review_estimate
from ..core._multistart import check_n_starts, select_start, start_keys
from ..core._progress import progress_bar
from ..core._report import StartRecord, build_report
from ..data._data import IOData
from ..data._validation import check_positive, nonfinite_positions
from ._encoder_model import INTEGRATORS, EncoderCore, EncoderStateSpace, _run, init_core
from ._model import _as_key, _count

__all__ = ["nlssest_io"]

_HINT = ("lower the learning rate, use a shorter horizon or more states, or train longer")


def _lags(v: Any) -> tuple[int, int]:
    if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
        v = (v, v)
    if not isinstance(v, (tuple, list)) or len(v) != 2:
        raise TypeError(f"'encoder_lags' must be (na, nb), two integers (past outputs, past "
                        f"inputs), or one integer for both; got {v!r}")
    na = _count(v[0], "encoder_lags[0] (na)", minimum=1)
    nb = _count(v[1], "encoder_lags[1] (nb)", minimum=0)
    return na, nb


def _checked(data: Any, arg: str) -> IOData:
    if not isinstance(data, IOData):
        raise TypeError(f"{arg!r} must be IOData; got {type(data).__name__}")
    for i, (y, u) in enumerate(zip(data.ys, data.us, strict=True)):
        for what, a in (("outputs", y), ("inputs", u)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{arg!r}: experiment {i} holds non-finite {what} (NaN or "
                                 f"inf) at {nonfinite_positions(a)}; expected finite samples "
                                 "(remove or fill them before training)")
    return data


def _split(data: IOData, validation: IOData | None, fraction: float, need: int,
           n_win: int) -> tuple[list[np.ndarray], ...]:
    """Training and validation experiments (y, u lists); the tails when no record is given."""
    ys, us = list(data.ys), list(data.us)
    if validation is not None:
        return ys, us, list(validation.ys), list(validation.us)
    if fraction == 0:
        return ys, us, [], []
    ty, tu, vy, vu = [], [], [], []
    for i, (y, u) in enumerate(zip(ys, us, strict=True)):
        n_val = int(round(fraction * y.shape[0]))
        if n_val <= n_win or y.shape[0] - n_val < need:
            raise ValueError(
                f"'validation_fraction' = {fraction:g} splits experiment {i} ({y.shape[0]} "
                f"samples) into {y.shape[0] - n_val} training and {n_val} validation samples; "
                f"expected at least n_window + horizon = {need} training and n_window + 1 = "
                f"{n_win + 1} validation samples: pass validation=... or another "
                "validation_fraction (0: no validation)")
        ty.append(y[:-n_val])
        tu.append(u[:-n_val])
        vy.append(y[-n_val:])
        vu.append(u[-n_val:])
    return ty, tu, vy, vu


def nlssest_io(
    data: IOData,
    nx: int,
    *,
    key: Any,
    encoder_lags: int | tuple[int, int] = (20, 20),
    horizon: int = 50,
    batch_size: int = 256,
    epochs: int | None = None,
    learning_rate: float = 1e-3,
    schedule: Literal["cosine", "constant"] = "cosine",
    weight_decay: float = 0.0,
    validation: IOData | None = None,
    validation_fraction: float = 0.2,
    patience: int | None = None,
    n_starts: int = 1,
    state_network: MLP | None = None,
    output_network: MLP | None = None,
    encoder_network: MLP | None = None,
    output_integrator: bool = False,
    continuous: bool = False,
    method: Literal["euler", "rk4"] = "rk4",
    substeps: int = 1,
    time_scale: float | None = None,
    progress: bool = True,
    name: str = "",
) -> EncoderStateSpace:
    """Fit a neural state space with an encoder to an input/output record (SUBNET).

    The sibling of :func:`nlid.nlssest` for records whose states are not measured: any number
    of inputs and outputs, several experiments allowed. The model (:class:`EncoderStateSpace`)
    learns the state equation, the output map and an encoder that estimates the state from the
    ``na`` past outputs and ``nb`` past inputs; inputs and outputs are normalised inside it.

    Args:
        data: the estimation record (IOData, finite samples).
        nx: number of states.
        key: int seed or jax PRNG key: the initial weights (start 0 uses ``key`` itself, starts
            1.. keys split from it) and the batches.
        encoder_lags: ``(na, nb)``: past outputs and inputs the encoder reads (one integer for
            both); ``n_window = max(na, nb)`` samples precede every simulation.
        horizon: ``T``, the steps each training section is simulated (default 50).
        batch_size: sections per Adam update (default 256; fewer when there are fewer sections).
        epochs: passes over all sections. ``None``: ``ceil(5000 / updates per epoch)``
            bounded to 10..2000 epochs (about 5,000 updates: a 100,000-sample record with
            the default networks trains in about 13 epochs).
        learning_rate: Adam's initial step.
        schedule: ``"cosine"`` (decay to 1 % of ``learning_rate`` over all updates) or
            ``"constant"``.
        weight_decay: decoupled weight decay (AdamW: every update also shrinks each weight
            by ``weight_decay`` times the current step size); default 0, plain Adam. On short
            records (a thousand samples) a network fitted without it can match the training
            record far better than any other record.
        validation: a validation record; its free run from the encoded start after every
            epoch chooses the weights returned (and the start, with ``n_starts``).
        validation_fraction: without ``validation``, the fraction of every experiment's end
            held out for it (default 0.2; 0 trains on everything and returns the last weights).
        patience: stop when the validation error has not improved for this many epochs.
        n_starts: trainings from different initial weights, one after the other; the one with
            the lowest validation error (training loss without validation) is returned and
            ``report.starts`` lists them all.
        state_network, output_network, encoder_network: :class:`nlid.MLP` specifications of
            F, H and G (default ``MLP((64, 64), "tanh")`` each).
        output_integrator: add ``ny`` states that integrate the output map (``y = q``,
            ``q+ = q + s·(C x + H(x))``): for outputs that are positions of a velocity.
        continuous: ``τ dx/dt = A x + B u + F(x, u)``, integrated over each sample with
            ``method`` (``"euler"`` or ``"rk4"``) in ``substeps`` steps, instead of the
            discrete ``x+ = x + A x + B u + F(x, u)``.
        time_scale: τ in seconds (continuous time; default the sample time).
        progress: show a progress bar (``False`` to silence it).
        name: model name.

    Returns:
        The trained :class:`EncoderStateSpace`, with ``report`` (fit of the free run of every
        training experiment after its encoder window, ``report.best_start`` with ``n_starts``),
        ``noise_variance``, ``process_noise`` and ``training_history``.

    Raises:
        TypeError: ``data`` or ``validation`` is not IOData, or an integer option is not one.
        ValueError: non-finite samples; the encoder window not shorter than an experiment; an
            experiment shorter than one section (``n_window + horizon``); an option out of range.
        EstimationError: the loss becomes non-finite in the first epoch of every start.

    Example:
        >>> import numpy as np, nlid
        >>> from scipy.signal import lfilter
        >>> u = np.random.default_rng(0).uniform(-1, 1, 400)
        >>> d = nlid.IOData(lfilter([0, 0.5], [1, -0.7], u), u, 1.0)
        >>> net = nlid.MLP([8])
        >>> m = nlid.nlssest_io(d, 2, key=0, encoder_lags=4, horizon=10, epochs=20,
        ...                     learning_rate=1e-2, batch_size=32, state_network=net,
        ...                     output_network=net, encoder_network=net, progress=False)
        >>> m.n_window, bool(m.report.fit_percent[0] > 80)
        (4, True)
    """
    t_start = time.perf_counter()
    data = _checked(data, "data")
    if validation is not None:
        validation = _checked(validation, "validation")
        if validation.nu != data.nu or validation.ny != data.ny:
            raise ValueError(f"'validation' has {validation.nu} input(s) and {validation.ny} "
                             f"output(s); 'data' has {data.nu} and {data.ny}")
    nx = _count(nx, "nx", minimum=1)
    na, nb = _lags(encoder_lags)
    n_win = max(na, nb)
    T = _count(horizon, "horizon", minimum=1)
    bsz = _count(batch_size, "batch_size", minimum=1)
    n_starts = check_n_starts(n_starts, key)
    lr = check_positive(learning_rate, "learning_rate")
    wd = float(weight_decay)
    if not np.isfinite(wd) or wd < 0:
        raise ValueError(f"'weight_decay' must be a finite number >= 0; got {weight_decay!r}")
    if schedule not in ("cosine", "constant"):
        raise ValueError(f"'schedule' must be 'cosine' or 'constant'; got {schedule!r}")
    if method not in INTEGRATORS:
        raise ValueError(f"'method' must be one of {sorted(INTEGRATORS)}; got {method!r}")
    substeps = _count(substeps, "substeps", minimum=1)
    tau = float(data.Ts) if time_scale is None else check_positive(time_scale, "time_scale")
    if patience is not None:
        patience = _count(patience, "patience", minimum=1)
    fraction = float(validation_fraction)
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"'validation_fraction' must be in [0, 1); got {validation_fraction!r}")
    shortest = min(y.shape[0] for y in data.ys)
    if n_win >= shortest:
        raise ValueError(f"'encoder_lags' = ({na}, {nb}) reads {n_win} samples; the shortest "
                         f"experiment of 'data' has {shortest}: expected a window shorter than "
                         "the record")
    need = n_win + T
    if need > shortest:
        raise ValueError(f"'horizon' = {T} with an encoder window of {n_win} samples needs "
                         f"sections of {need} samples; the shortest experiment of 'data' has "
                         f"{shortest}: expected horizon <= {shortest - n_win}")
    if validation is None and fraction == 0 and patience is not None:
        raise ValueError("'patience' needs a validation record (validation=... or "
                         "validation_fraction > 0)")
    ty, tu, vy, vu = _split(data, validation, fraction, need, n_win)
    if validation is not None:
        for i, y in enumerate(vy):
            if y.shape[0] <= n_win:
                raise ValueError(f"'validation': experiment {i} has {y.shape[0]} samples; "
                                 f"the encoder window alone has {n_win}")

    # Normalisation of the training part; a constant channel keeps unit scale.
    Y, U = np.concatenate(ty), np.concatenate(tu)
    y_mean, u_mean = Y.mean(axis=0), U.mean(axis=0)
    y_std, u_std = Y.std(axis=0), U.std(axis=0)
    y_std, u_std = np.where(y_std > 0, y_std, 1.0), np.where(u_std > 0, u_std, 1.0)
    yn = [(y - y_mean) / y_std for y in ty]
    un = [(u - u_mean) / u_std for u in tu]
    inc = np.concatenate([np.diff(y, axis=0) for y in yn])
    increment_scale = float(np.sqrt(np.mean(inc ** 2))) or 1.0
    starts, off = [], 0
    for y in yn:
        starts.append(np.arange(off + n_win, off + y.shape[0] - T + 1))
        off += y.shape[0]
    starts_all = np.concatenate(starts).astype(np.int32)
    n_sec = starts_all.size
    bsz = min(bsz, n_sec)
    n_batches = n_sec // bsz
    if epochs is None:
        epochs = int(min(2000, max(10, math.ceil(5000 / n_batches))))
    epochs = _count(epochs, "epochs", minimum=1)
    n_updates = epochs * n_batches
    Yj, Uj = jnp.asarray(np.concatenate(yn)), jnp.asarray(np.concatenate(un))
    val = [(jnp.asarray((u[n_win - nb:n_win] - u_mean) / u_std),
            jnp.asarray((y[n_win - na:n_win] - y_mean) / y_std),
            jnp.asarray((u[n_win:] - u_mean) / u_std), (y[n_win:] - y_mean) / y_std)
           for y, u in zip(vy, vu, strict=True)]
    dt = float(data.Ts)

    specs = [MLP((64, 64), "tanh") if n is None else n
             for n in (state_network, output_network, encoder_network)]
    for arg, n in zip(("state_network", "output_network", "encoder_network"), specs,
                      strict=True):
        if not isinstance(n, MLP):
            raise TypeError(f"{arg!r} must be an nlid.MLP; got {type(n).__name__}")
    keys = [_as_key(key)] + start_keys(key, n_starts)
    lr_spec = (("cosine", lr, n_updates) if schedule == "cosine" else ("constant", lr, 0)) + (wd,)

    records: list[StartRecord] = []
    results: list[tuple[Any, list[float], list[float], str]] = []
    bar = progress_bar(progress, total=epochs * n_starts, desc="nlssest_io (adam)")
    try:
        for i, k in enumerate(keys):
            k_init, k_batch = jax.random.split(k)
            core0 = init_core(nx, data.nu, data.ny, na, nb, k_init, state_network=specs[0],
                              output_network=specs[1], encoder_network=specs[2],
                              integrator=output_integrator, increment_scale=increment_scale,
                              continuous=continuous, method=method, substeps=substeps,
                              time_scale=tau)
            res = _train_one(core0, Yj, Uj, starts_all, val, k_batch, epochs, bsz, n_batches,
                             T, lr_spec, dt, patience, bar)
            results.append(res)
            params, th, vh, note = res
            records.append(StartRecord(i, th[-1] if th and math.isfinite(th[-1]) else math.inf,
                                       (min(vh) if vh else math.inf) if val else None,
                                       note=note))
    finally:
        bar.close()
    best = select_start(records)
    params, train_hist, val_hist, termination = results[best]
    core = params

    model = EncoderStateSpace(core, dt, u_mean=u_mean, u_std=u_std, y_mean=y_mean,
                              y_std=y_std, input_names=data.input_names,
                              output_names=data.output_names, input_units=data.input_units,
                              output_units=data.output_units, name=name)
    model.training_history = {"train_loss": train_hist, "validation_loss": val_hist}
    n_train = len(ty)
    train_data = IOData(ty if n_train > 1 else ty[0], tu if n_train > 1 else tu[0], dt,
                        output_names=data.output_names, input_names=data.input_names,
                        output_units=data.output_units, input_units=data.input_units,
                        name=data.name)
    sim, zs = model.simulate(train_data, return_states=True)
    model.report = build_report(
        train_data.ys, sim.ys, n_params=model.n_params, method="NLSSEST_IO", search="adam",
        focus="simulation", iterations=len(train_hist) * n_batches,
        n_fev=len(train_hist) * n_batches, termination=termination,
        elapsed_s=time.perf_counter() - t_start, loss_history=train_hist, data_name=data.name,
        skip=n_win, noise_dof_correction=False)
    review_estimate(model.report, train_data.ys, sim.ys, skip=n_win, hint=_HINT,
                    start_cost=train_hist[0], final_cost=train_hist[-1],
                    cost_name="training loss")
    if n_starts > 1:
        model.report.starts = records
        model.report.best_start = best
    model.noise_variance = model.report.noise_variance
    model.process_noise = _process_noise(core, yn, un, dt)
    model.record_state_prior(train_data)
    return model


def _train_one(core0: EncoderCore, Y: jax.Array, U: jax.Array, starts: np.ndarray,
               val: list[tuple[Any, ...]], key: jax.Array, epochs: int, bsz: int,
               n_batches: int, T: int, lr_spec: tuple[str, float, int, float], dt: float,
               patience: int | None, bar: Any) -> tuple[Any, list[float], list[float], str]:
    """One start: its best (or last) core, training and validation history, termination."""
    params, static = eqx.partition(core0, eqx.is_inexact_array)
    opt, epoch_fn = _make_epoch(static, lr_spec, bsz, T, dt)
    opt_state = opt.init(params)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel())
    th: list[float] = []
    vh: list[float] = []
    best = (math.inf, params, -1)
    termination = f"Maximum number of epochs ({epochs}) reached."
    for e in range(epochs):
        idx = rng.permutation(starts)[: n_batches * bsz].reshape(n_batches, bsz)
        new_params, new_state, losses = epoch_fn(params, opt_state, Y, U, jnp.asarray(idx))
        loss = float(np.mean(np.asarray(losses)))
        if not math.isfinite(loss):
            bar.update(epochs - e)
            if best[2] < 0:
                if e == 0:
                    raise EstimationError(f"the training loss is non-finite in the first epoch: "
                                          f"{_HINT}")
                termination = (f"Training loss became non-finite at epoch {e + 1}; the last "
                               "finite weights are kept.")
                best = (math.inf, params, e - 1)
            else:
                termination = (f"Training loss became non-finite at epoch {e + 1}; the weights "
                               f"of epoch {best[2] + 1} (lowest validation error) are kept.")
            break
        params, opt_state = new_params, new_state
        th.append(loss)
        post = {"loss": f"{loss:.4g}"}
        if val:
            v = _validation_error(eqx.combine(params, static), val, dt)
            vh.append(v)
            post["val"] = f"{v:.4g}"
            if v < best[0]:
                best = (v, params, e)
            elif patience is not None and e - best[2] >= patience:
                termination = (f"Validation error did not improve for {patience} epochs; "
                               f"stopped at epoch {e + 1}, weights of epoch {best[2] + 1} kept.")
                bar.set_postfix(post, refresh=False)
                bar.update(epochs - e)
                break
        bar.set_postfix(post, refresh=False)
        bar.update(1)
    if not th:
        th = [math.inf]
    chosen = best[1] if (val or best[2] >= 0) and best[1] is not None else params
    if val and best[2] >= 0:
        termination += f" Lowest validation error at epoch {best[2] + 1}."
    return eqx.combine(chosen, static), th, vh, termination


def _validation_error(core: EncoderCore, val: list[tuple[Any, ...]], dt: float) -> float:
    """Mean squared error (normalised) of the free runs of the validation experiments."""
    se, n = 0.0, 0
    for up, yp, us, y in val:
        _, yhat = _run(core, up, yp, us, dt)
        e = np.asarray(yhat) - y
        se += float(np.sum(e ** 2))
        n += e.size
    out = se / n
    return out if math.isfinite(out) else math.inf


def section_loss(params: Any, static: EncoderCore, Y: jax.Array, U: jax.Array,
                 idx: jax.Array, T: int, dt: float) -> jax.Array:
    """Mean squared error of the sections that start at samples ``idx`` (normalised units).

    Section ``s``: the encoder reads outputs ``s-na..s-1`` and inputs ``s-nb..s-1`` of the
    concatenated record ``Y``, ``U``; the model simulates ``T`` steps with inputs ``s..s+T-1``
    and is compared with outputs ``s..s+T-1``.
    """
    core = eqx.combine(params, static)

    def one(s):
        up = jax.lax.dynamic_slice_in_dim(U, s - core.nb, core.nb)
        yp = jax.lax.dynamic_slice_in_dim(Y, s - core.na, core.na)
        us = jax.lax.dynamic_slice_in_dim(U, s, T)
        ys = jax.lax.dynamic_slice_in_dim(Y, s, T)
        _, yhat = core.simulate(core.encode(up, yp), us, dt)
        return jnp.mean((yhat - ys) ** 2)

    return jnp.mean(jax.vmap(one)(idx))


@functools.lru_cache(maxsize=16)
def _make_epoch(static: EncoderCore, lr_spec: tuple[str, float, int, float], bsz: int, T: int,
                dt: float):
    """Adam and the compiled epoch (a scan of updates over the batches of section starts)."""
    kind, lr, n_updates, wd = lr_spec
    rate = optax.cosine_decay_schedule(lr, n_updates, alpha=0.01) if kind == "cosine" else lr
    opt = optax.adamw(rate, weight_decay=wd) if wd > 0 else optax.adam(rate)
    grad_fn = jax.value_and_grad(section_loss)

    @jax.jit
    def epoch(params, opt_state, Y, U, idx):
        def one(carry, ib):
            p, s = carry
            val, g = grad_fn(p, static, Y, U, ib, T, dt)
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), val

        (params, opt_state), losses = jax.lax.scan(one, (params, opt_state), idx)
        return params, opt_state, losses

    return opt, epoch


def _process_noise(core: EncoderCore, yn: Sequence[np.ndarray], un: Sequence[np.ndarray],
                   dt: float) -> np.ndarray | None:
    """Covariance of encoder(k+1) - f(encoder(k), u(k)) over the training samples."""
    n = max(core.na, core.nb)

    @jax.jit
    def mismatch(Y, U):
        ks = jnp.arange(n, Y.shape[0])

        def enc(k):
            return core.encode(jax.lax.dynamic_slice_in_dim(U, k - core.nb, core.nb),
                               jax.lax.dynamic_slice_in_dim(Y, k - core.na, core.na))

        z = jax.lax.map(enc, ks, batch_size=512)
        z_next = jax.vmap(lambda a, b: core.step(a, b, dt))(z[:-1], U[n:-1])
        return z[1:] - z_next

    d = np.concatenate([np.asarray(mismatch(jnp.asarray(y), jnp.asarray(u)))
                        for y, u in zip(yn, un, strict=True) if y.shape[0] > n + 1])
    d = d[np.all(np.isfinite(d), axis=1)]
    if d.shape[0] < 2:
        return None
    return np.atleast_2d(np.cov(d, rowvar=False))
