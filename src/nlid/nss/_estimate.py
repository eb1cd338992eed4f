"""Training of neural state-space models: :func:`nlssest`.

Simulation-error training: every segment starts from its *measured* state and the model runs
free over the segment with the measured inputs; the loss (mean absolute or squared error) compares
all simulated outputs (states and extra outputs) with the measured ones. Adam (optax) updates the
weights after each batch of segments: one batch of all segments per epoch by default (full-batch,
deterministic), or shuffled mini-batches. The whole update (simulation of every segment with
``vmap`` over segments and ``lax.scan`` over time, gradient, Adam, validation loss) is one
jit-compiled function; several epochs run inside one call (a ``lax.scan`` over updates) so the
Python loop only drives the progress bar.
"""

from __future__ import annotations

import functools
import time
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
from ..data._validation import check_positive
from ._model import NeuralStateSpace, NSSCore, _as_key

__all__ = ["nlssest", "segment_data"]

_START_HINT = ("initialise the networks differently (another key or smaller weights) or train "
               "on shorter windows")
_TRAIN_HINT = ("lower the learning rate, train on shorter windows or initialise the networks "
               "differently")
_RESULT_HINT = ("train longer or on longer windows (the report simulates whole experiments), or "
                "with another learning rate or initialisation")


def _int(v: Any, name: str, minimum: int) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name!r} must be an integer; got {v!r}")
    if v < minimum:
        raise ValueError(f"{name!r} must be >= {minimum}; got {v}")
    return int(v)


def segment_data(
    ys: list[np.ndarray], us: list[np.ndarray], window: int | None, overlap: int
) -> tuple[list[tuple[int, int, int]], int]:
    """Cut experiments into segments ``(experiment, start, stop)``.

    Windows of ``window`` samples start every ``window - overlap`` samples; when they do not reach
    the end of an experiment, one more window ending at the last sample is added (so every sample
    is trained on). ``window=None`` makes every experiment one segment.

    Returns:
        The segment list and the segment length (the longest segment).
    """
    segs: list[tuple[int, int, int]] = []
    for i, y in enumerate(ys):
        n = y.shape[0]
        if window is None:
            segs.append((i, 0, n))
            continue
        if window > n:
            raise ValueError(f"'window' = {window} samples is longer than experiment {i} "
                             f"({n} samples)")
        step = window - overlap
        starts = list(range(0, n - window + 1, step))
        if starts[-1] + window < n:
            starts.append(n - window)
        segs += [(i, s, s + window) for s in starts]
    length = max(b - a for _, a, b in segs)
    return segs, length


def _pack(ys: list[np.ndarray], us: list[np.ndarray], segs: list[tuple[int, int, int]],
          length: int, nx: int) -> tuple[np.ndarray, ...]:
    """Padded segment arrays: x0 (M, nx), u (M, L, nu), y (M, L, ny), weights (M, L, ny)."""
    m = len(segs)
    ny, nu = ys[0].shape[1], us[0].shape[1]
    x0 = np.zeros((m, nx))
    u = np.zeros((m, length, nu))
    y = np.zeros((m, length, ny))
    w = np.zeros((m, length, ny))
    for j, (i, a, b) in enumerate(segs):
        seg_y = ys[i][a:b]
        if not np.all(np.isfinite(seg_y[0, :nx])):
            raise ValueError(f"experiment {i}, sample {a}: the measured state that starts a "
                             "segment is not finite")
        x0[j] = seg_y[0, :nx]
        u[j, : b - a] = us[i][a:b]
        u[j, b - a:] = us[i][b - 1]  # padding: held input, masked out of the loss
        ok = np.isfinite(seg_y)  # a missing measured output does not enter the loss
        y[j, : b - a] = np.where(ok, seg_y, 0.0)
        w[j, : b - a] = ok
    return x0, u, y, w


def nlssest(
    data: IOData,
    model: NeuralStateSpace,
    epochs: int = 100,
    learning_rate: float | optax.Schedule = 0.001,
    batch_size: int | None = None,
    window: int | None = None,
    overlap: int = 0,
    loss: Literal["mae", "mse"] = "mae",
    validate_last_experiment: bool = False,
    *,
    weight_decay: float = 0.0,
    schedule: Literal["cosine", "constant"] = "cosine",
    patience: int | None = None,
    key: Any = None,
    beta1: float = 0.9,
    beta2: float = 0.999,
    eps: float = 1e-8,
    epochs_per_call: int = 25,
    progress: bool = True,
    n_starts: int = 1,
) -> NeuralStateSpace:
    """Train a neural state-space model on measured states and outputs (MATLAB's ``nlssest``).

    Args:
        data: IOData whose outputs are the model's: the ``nx`` measured states first, then the
            extra outputs (``model.ny`` in all); several experiments allowed.
        model: the :class:`NeuralStateSpace` to train (not modified; a trained copy is returned).
        epochs: number of passes over the training segments.
        learning_rate: Adam's initial step size (positive; see ``schedule``), or an optax
            schedule (a function of the update count), used as given.
        batch_size: segments per update. ``None`` or at least the number of segments: full batch
            (one deterministic update per epoch, the toolbox default). Smaller: the segment
            order is shuffled every epoch (needs ``key``) and the weights are updated after
            every mini-batch.
        window: segment length in samples; ``None`` uses each experiment as one segment.
        overlap: samples shared by consecutive segments (``0 <= overlap < window``).
        loss: ``"mae"`` (mean absolute error, default) or ``"mse"``, over all outputs and samples.
        validate_last_experiment: hold the last experiment out of training; it is simulated from
            its first measured state after every update and its loss is shown and recorded.
        weight_decay: λ of the penalty ``λ Σ w²`` over the network weights (not the biases).
        schedule: how a numeric ``learning_rate`` changes over the updates: ``"cosine"``
            (default) decays it from ``learning_rate`` to 0 along a half cosine over all
            ``epochs`` (every update of every epoch); ``"constant"`` keeps it. Ignored when
            ``learning_rate`` is a schedule.
        patience: early stopping (needs ``validate_last_experiment``): stop when the validation
            loss has not improved for this many epochs and return the weights with the lowest
            validation loss. ``None`` (default) trains all epochs and returns the last weights.
        key: seed or PRNG key for the mini-batch shuffling (required for mini-batches).
        beta1, beta2, eps: Adam's decay factors and ε.
        epochs_per_call: epochs run inside one compiled call (the bar updates in between); 1 when
            early stopping is on, so that it acts after exactly ``patience`` epochs.
        progress: show a tqdm bar with the training and validation loss.
        n_starts: number of trainings from different initial weights, run side by side in one
            compiled loop (``vmap`` over the weights; default 1). Start 0 is ``model``'s
            weights; start i > 0 draws new weights for every network from the network's
            ``weights_init`` with a key split from ``key`` (then required); a state network
            whose output layer is zero (``state_init="identity"``) keeps it zero. The start
            with the lowest final training loss is returned, or with the lowest loss on the
            held-out last experiment with ``validate_last_experiment``; ``report.starts``
            lists every start. Not combined with ``patience``.

    Raises:
        TypeError: ``model`` is not a NeuralStateSpace, ``data`` not IOData, or an integer
            option is not an integer.
        ValueError: sizes or sample times of ``data`` and ``model`` disagree, or an option is
            out of range or inconsistent (e.g. ``patience`` without validation, mini-batches
            without ``key``).
        EstimationError: the simulation of the initial model diverges on the training segments
            (the message names the first sample), or the training loss becomes non-finite
            (unless early stopping has kept finite weights).

    Warns:
        EstimationWarning: the trained model's simulation of a training experiment diverges or
            fits it far below 0 %, or the final training loss is above the first epoch's;
            ``report.termination`` says the same.

    Returns:
        The trained model, with ``report`` (fit of the simulated outputs on every training
        experiment, each simulated from its first measured state), ``noise_variance`` (from those
        output residuals), ``process_noise`` (covariance of simulated minus measured states on
        the training experiments) and ``training_history``.

    Example:
        >>> import numpy as np, nlid
        >>> from scipy.signal import lfilter
        >>> u = np.random.default_rng(0).uniform(-2, 2, 150)
        >>> x = lfilter([0, 1], [1, -0.5], np.tanh(u))  # one measured state
        >>> m0 = nlid.NeuralStateSpace(1, 1, 1, 0.1, state_network=nlid.MLP([4]), key=0)
        >>> m = nlid.nlssest(nlid.IOData(x, u, 0.1), m0, epochs=50, learning_rate=0.05,
        ...                  progress=False)
        >>> history = m.report.loss_history
        >>> len(history), bool(history[-1] < history[0])
        (50, True)
    """
    t_start = time.perf_counter()
    if not isinstance(model, NeuralStateSpace):
        raise TypeError(f"'model' must be a NeuralStateSpace; got {type(model).__name__}")
    if not isinstance(data, IOData):
        raise TypeError(f"'data' must be IOData; got {type(data).__name__}")
    nx, ny = model.nx, model.ny
    if data.ny != ny:
        extra = ny - nx
        raise ValueError(
            f"'data' has {data.ny} output(s); the model needs {ny}: its {nx} state(s) followed by "
            f"{extra} extra output(s) (a neural state-space model is trained on measured states)"
        )
    if data.nu != model.nu:
        raise ValueError(f"'data' has {data.nu} input(s); the model has {model.nu}")
    if not model.continuous and not np.isclose(data.Ts, model.Ts, rtol=1e-9, atol=0):
        raise ValueError(f"'data' has Ts = {data.Ts:g} s; the discrete-time model has "
                         f"Ts = {model.Ts:g} s")
    epochs = _int(epochs, "epochs", 1)
    if not callable(learning_rate):
        learning_rate = check_positive(learning_rate, "learning_rate")
    if window is not None:
        window = _int(window, "window", 2)
        overlap = _int(overlap, "overlap", 0)
        if overlap >= window:
            raise ValueError(f"'overlap' must be smaller than 'window' = {window}; got {overlap}")
    elif overlap != 0:
        raise ValueError("'overlap' needs 'window' (segments of a given length)")
    if loss not in ("mae", "mse"):
        raise ValueError(f"'loss' must be 'mae' or 'mse'; got {loss!r}")
    if schedule not in ("cosine", "constant"):
        raise ValueError(f"'schedule' must be 'cosine' or 'constant'; got {schedule!r}")
    weight_decay = check_positive(weight_decay, "weight_decay", allow_zero=True)
    n_starts = check_n_starts(n_starts, key)
    if n_starts > 1 and patience is not None:
        raise ValueError("'patience' (early stopping) is not combined with n_starts > 1; pass "
                         "one of them")
    epochs_per_call = min(_int(epochs_per_call, "epochs_per_call", 1), epochs)
    ys, us = data.ys, data.us
    if validate_last_experiment:
        if data.n_experiments < 2:
            raise ValueError("validate_last_experiment=True needs at least two experiments in "
                             f"'data'; got {data.n_experiments}")
        (ys, y_val), (us, u_val) = (ys[:-1], ys[-1]), (us[:-1], us[-1])
    if patience is not None:
        patience = _int(patience, "patience", 1)
        if not validate_last_experiment:
            raise ValueError("'patience' (early stopping) needs validate_last_experiment=True")
        epochs_per_call = 1
    segs, length = segment_data(ys, us, window, overlap)
    n_seg = len(segs)
    if length < 2:
        raise ValueError("segments must hold at least 2 samples")
    full_batch = batch_size is None or _int(batch_size, "batch_size", 1) >= n_seg
    if full_batch:
        bsz, n_batches = n_seg, 1
    else:
        bsz = int(batch_size)
        n_batches = -(-n_seg // bsz)
        if key is None:
            raise ValueError("mini-batch training (batch_size < number of segments = "
                             f"{n_seg}) shuffles the segments: pass key=...")
    rng = np.random.default_rng(np.asarray(jax.random.key_data(_as_key(key))).ravel()) \
        if not full_batch else None

    if schedule == "cosine" and not callable(learning_rate):
        # A constant step leaves Adam rattling around the minimum it has found (the loss of
        # long free-run simulations is very uneven); decaying it to zero over the run lets the
        # last epochs settle, which matters more for long simulations than the training loss
        # shows. A tuple (not a closure) keeps the cached compiled step reusable.
        lr_spec: Any = ("cosine", float(learning_rate), epochs * n_batches)
    else:
        lr_spec = learning_rate
    dt = float(data.Ts)
    x0, u, y, w = (jnp.asarray(a) for a in _pack(ys, us, segs, length, nx))
    if validate_last_experiment:
        xv, uv, yv, wv = (jnp.asarray(a) for a in _pack([y_val], [u_val], [(0, 0, len(y_val))],
                                                         len(y_val), nx))
    else:
        xv = uv = yv = wv = None
    params, static = eqx.partition(model.core, eqx.is_inexact_array)
    opt, step = _make_step(static, lr_spec, float(beta1), float(beta2), float(eps), loss,
                           weight_decay, dt, validate_last_experiment, n_starts > 1)
    if n_starts > 1:
        cores = [model.core] + [_random_core(model.core, k) for k in start_keys(key, n_starts)]
        params = jax.tree_util.tree_map(
            lambda *a: jnp.stack(a), *[eqx.partition(c, eqx.is_inexact_array)[0] for c in cores])
        opt_state = jax.vmap(opt.init)(params)
    else:
        opt_state = opt.init(params)

    # Index plan: each update uses `bsz` segment indices with weights (0 = padding of the last
    # mini-batch), so every call has the same shapes and compiles once.
    def plan(n_epochs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = epochs_per_call * n_batches
        idx = np.zeros((rows, bsz), dtype=np.int32)
        bw = np.zeros((rows, bsz))
        bw[n_epochs * n_batches:] = 1.0  # padding rows: never applied, but finite
        active = np.arange(rows) < n_epochs * n_batches
        for e in range(n_epochs):
            order = np.arange(n_seg) if full_batch else rng.permutation(n_seg)
            for b in range(n_batches):
                part = order[b * bsz:(b + 1) * bsz]
                r = e * n_batches + b
                idx[r, : len(part)] = part
                bw[r, : len(part)] = 1.0
        return idx, bw, active

    train_hist: list[float] = []
    val_hist: list[float] = []
    best = (np.inf, params, 0)  # (validation loss, params, epoch)
    termination = f"Maximum number of epochs ({epochs}) reached."
    bar = progress_bar(progress, total=epochs, desc="nlssest (adam)")
    done = 0
    findings: list[str] = []
    start_hist: list[np.ndarray] = []  # n_starts > 1: (starts, epochs) blocks
    start_val: list[np.ndarray] = []
    try:
        while done < epochs:
            k = min(epochs_per_call, epochs - done)
            idx, bw, active = plan(k)
            prev = params
            params, opt_state, tl, vl = step(params, opt_state, x0, u, y, w, xv, uv, yv, wv,
                                             jnp.asarray(idx), jnp.asarray(bw),
                                             jnp.asarray(active))
            if n_starts > 1:  # (starts, updates): every start's loss in its own history
                tls = np.asarray(tl)[:, : k * n_batches].reshape(n_starts, k, n_batches)
                start_hist.append(tls.mean(axis=2))
                if validate_last_experiment:
                    start_val.append(np.asarray(vl)[:, : k * n_batches]
                                     .reshape(n_starts, k, n_batches)[:, :, 0])
                done += k
                bar.set_postfix({"best loss": f"{np.nanmin(tls.mean(axis=2)[:, -1]):.4g}"},
                                refresh=False)
                bar.update(k)
                continue
            first_update = float(np.asarray(tl)[0])  # loss of the weights before this call
            tl = np.asarray(tl)[: k * n_batches].reshape(k, n_batches).mean(axis=1)
            train_hist += tl.tolist()
            if validate_last_experiment:
                # the validation loss before each epoch's first update
                vl = np.asarray(vl)[: k * n_batches].reshape(k, n_batches)[:, 0]
                val_hist += vl.tolist()
            if not np.all(np.isfinite(tl)):
                epoch = done + int(np.argmax(~np.isfinite(tl))) + 1
                if done == 0 and not np.isfinite(first_update):
                    raise EstimationError(_start_failure(model, static, x0, u, w, segs, dt))
                if patience is None or not best[0] < np.inf:
                    raise EstimationError(
                        f"the training diverged: the loss became non-finite at epoch {epoch}"
                        + (f" (after {train_hist[epoch - 2]:.4g} at epoch {epoch - 1})"
                           if epoch > 1 else "")
                        + f", and the weights with it: {_TRAIN_HINT}")
                termination = (f"Training loss became non-finite at epoch {epoch}; the weights "
                               f"of epoch {best[2]} (lowest validation loss) are kept.")
                findings.append(f"the training diverged at epoch {epoch} (non-finite loss); "
                                f"the weights of epoch {best[2]} are returned")
                done += k
                break
            done += k
            post = {"loss": f"{train_hist[-1]:.4g}"}
            if validate_last_experiment:
                post["val"] = f"{val_hist[-1]:.4g}"
            bar.set_postfix(post, refresh=False)
            bar.update(k)
            if patience is not None:
                # k == 1: val_hist[-1] is the loss of `prev` (the weights before this epoch)
                if val_hist[-1] < best[0]:
                    best = (val_hist[-1], prev, done - 1)
                elif done - 1 - best[2] >= patience:
                    termination = (f"Validation loss did not improve for {patience} epochs; "
                                   f"stopped at epoch {done}, weights of epoch {best[2]} kept.")
                    break
    finally:
        bar.close()
    records: list[StartRecord] = []
    if n_starts > 1:
        params, train_hist, val_hist, records, best_start = _choose_start(
            params, np.concatenate(start_hist, axis=1),
            np.concatenate(start_val, axis=1) if start_val else None, static, loss, dt,
            (xv, uv, yv, wv) if validate_last_experiment else None)
    # Training loss of the returned weights (of the batch before their update).
    final_loss = train_hist[-1]
    if patience is not None and best[0] < np.inf:
        params = best[1]
        final_loss = train_hist[best[2]]
    core = eqx.combine(params, static)
    trained = model.with_core(core)
    trained.input_names = list(data.input_names)
    trained.output_names = list(data.output_names)
    trained.input_units = list(data.input_units)
    trained.output_units = list(data.output_units)
    trained.state_names = list(data.output_names[:nx])
    trained.training_history = {"train_loss": train_hist, "validation_loss": val_hist}

    # Report on the training experiments, each simulated from its first measured state.
    n_train = len(ys)
    train_data = data.experiment(list(range(n_train)))
    sim, xs = trained.simulate(train_data, "measured", return_states=True)
    trained.report = build_report(
        train_data.ys, sim.ys, n_params=trained.n_params, method="NLSSEST", search="adam",
        focus="simulation", iterations=len(train_hist) * n_batches,
        n_fev=len(train_hist) * n_batches, termination=termination,
        elapsed_s=time.perf_counter() - t_start, loss_history=train_hist,
        data_name=data.name,
    )
    review_estimate(trained.report, train_data.ys, sim.ys, findings=findings,
                    hint=_TRAIN_HINT if findings else _RESULT_HINT,
                    start_cost=train_hist[0], final_cost=final_loss,
                    cost_name="training loss")
    if records:
        trained.report.starts = records
        trained.report.best_start = best_start
    trained.noise_variance = trained.report.noise_variance
    dx = np.concatenate([a - b[:, :nx] for a, b in zip(xs, train_data.ys, strict=True)])
    dx = dx[np.all(np.isfinite(dx), axis=1)]
    trained.process_noise = np.atleast_2d(np.cov(dx, rowvar=False)) if len(dx) > 1 else None
    trained.record_state_prior(train_data, x0="measured")
    return trained


def _random_core(core: NSSCore, key: jax.Array) -> NSSCore:
    """``core`` with new weights drawn from each network's initialiser (see ``n_starts``)."""
    k_state, k_out = jax.random.split(key)

    def redraw(net: MLP, k: jax.Array, keep_zero_output: bool) -> MLP:
        new = net.build(net.n_in, net.n_out, key=k)
        if keep_zero_output:
            new = eqx.tree_at(lambda n: (n.weights[-1], n.biases[-1]), new,
                              (jnp.zeros_like(new.weights[-1]), jnp.zeros_like(new.biases[-1])))
        return new

    sn = core.state_net
    zero_out = not (np.any(np.asarray(sn.weights[-1])) or np.any(np.asarray(sn.biases[-1])))
    out = eqx.tree_at(lambda c: c.state_net, core, redraw(sn, k_state, zero_out))
    if core.output_net is not None:
        out = eqx.tree_at(lambda c: c.output_net, out, redraw(core.output_net, k_out, False))
    return out


def _choose_start(params: Any, hist: np.ndarray, val: np.ndarray | None, static: NSSCore,
                  loss: str, dt: float, held_out: tuple[jax.Array, ...] | None
                  ) -> tuple[Any, list[float], list[float], list[StartRecord], int]:
    """The chosen start of a batched training: its weights, histories, and every record.

    The training cost of a start is its loss in the last epoch (as for one start); the
    validation cost is the loss of its final weights on the held-out experiment.
    """
    vcost = None
    if held_out is not None:
        err_fn = jnp.abs if loss == "mae" else jnp.square
        data_loss, _ = _make_losses(static, err_fn, 0.0, dt)
        xv, uv, yv, wv = held_out
        vcost = np.asarray(jax.jit(jax.vmap(data_loss, in_axes=(0, None, None, None, None,
                                                                None)))(
            params, xv, uv, yv, wv, jnp.ones(1)))
    records = [StartRecord(i, float(hist[i, -1]) if np.isfinite(hist[i, -1]) else np.inf,
                           None if vcost is None else float(vcost[i]))
               for i in range(hist.shape[0])]
    best = select_start(records)
    chosen = jax.tree_util.tree_map(lambda a: a[best], params)
    return (chosen, hist[best].tolist(), [] if val is None else val[best].tolist(), records,
            best)


def _start_failure(model: NeuralStateSpace, static: NSSCore, x0: jax.Array, u: jax.Array,
                   w: jax.Array, segs: list[tuple[int, int, int]], dt: float) -> str:
    """Where the initial model's simulation of the training segments turns non-finite."""
    params, _ = eqx.partition(model.core, eqx.is_inexact_array)
    core = eqx.combine(params, static)
    _, yhat = jax.jit(jax.vmap(core.simulate, in_axes=(0, 0, None)))(x0, u, dt)
    bad = (~np.isfinite(np.asarray(yhat))) & (np.asarray(w) > 0)
    where = ""
    if bad.any():
        j, k = (int(v) for v in np.argwhere(bad.any(axis=2))[0])
        i, a, _ = segs[j]
        where = f" (non-finite at sample {a + k} of experiment {i})"
    return (f"the simulation of the initial model diverges on the training segments{where}: the "
            f"loss is non-finite before the first update: {_START_HINT}")


def _make_losses(static: NSSCore, err_fn: Any, weight_decay: float, dt: float):
    """``(data_loss, total_loss)`` of the trainable arrays on a weighted batch of segments.

    ``data_loss`` is the mean of ``err_fn(simulated - measured)`` over the valid (weight 1)
    entries; ``total_loss`` adds ``weight_decay * Σ w²`` over the network weights.
    """

    def data_loss(params, x0, u, y, w, bw):
        core = eqx.combine(params, static)
        _, yhat = jax.vmap(core.simulate, in_axes=(0, 0, None))(x0, u, dt)
        ww = w * bw[:, None, None]
        return jnp.sum(ww * err_fn(yhat - y)) / jnp.sum(ww)

    def total_loss(params, x0, u, y, w, bw):
        val = data_loss(params, x0, u, y, w, bw)
        if weight_decay:
            nets = [params.state_net]
            if params.output_net is not None:
                nets.append(params.output_net)
            val = val + weight_decay * sum(jnp.sum(m ** 2) for n in nets for m in n.weights)
        return val

    return data_loss, total_loss


@functools.lru_cache(maxsize=16)
def _make_step(static: NSSCore, learning_rate: Any, b1: float, b2: float, eps: float, loss: str,
               weight_decay: float, dt: float, validate: bool, batched: bool = False):
    """Adam and the jit-compiled training step (a scan over updates: batch loss, grad, Adam).

    Cached on the model structure and the options, so repeated trainings of the same structure
    reuse the compiled step. ``batched``: the step maps over a leading axis of the weights and
    Adam states (several starts in one compiled loop), the data shared.
    """
    if isinstance(learning_rate, tuple):  # ("cosine", initial rate, number of updates)
        learning_rate = optax.cosine_decay_schedule(learning_rate[1], learning_rate[2])
    opt = optax.adam(learning_rate, b1=b1, b2=b2, eps=eps)
    err_fn = jnp.abs if loss == "mae" else jnp.square
    data_loss, total_loss = _make_losses(static, err_fn, weight_decay, dt)
    grad_fn = jax.value_and_grad(total_loss)

    def step(params, opt_state, x0, u, y, w, xv, uv, yv, wv, idx, bw, active):
        def one(carry, ib):
            p, s = carry
            i, b, on = ib
            lval, g = grad_fn(p, x0[i], u[i], y[i], w[i], b)
            # validation loss of the same weights (before this update)
            v = data_loss(p, xv, uv, yv, wv, jnp.ones(1)) if validate else jnp.zeros(())
            upd, s_new = opt.update(g, s, p)
            p_new = optax.apply_updates(p, upd)
            # padding updates (active = False) of the last call leave everything unchanged,
            # so every call has the same shapes and the step compiles once
            keep = jax.tree_util.tree_map(lambda a, b: jnp.where(on, a, b), (p_new, s_new), (p, s))
            return keep, (lval, v)

        (params, opt_state), (tl, vl) = jax.lax.scan(one, (params, opt_state), (idx, bw, active))
        return params, opt_state, tl, vl

    if batched:
        return opt, jax.jit(jax.vmap(step, in_axes=(0, 0) + (None,) * 11))
    return opt, jax.jit(step)
