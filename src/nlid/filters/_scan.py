"""The compiled whole-record scans, their batched (``vmap``) forms and per-chunk summaries.

Order of operations at sample ``k`` (the order of MATLAB's Simulink multi-rate estimator
blocks): every measurement due at ``k`` corrects the estimate (in list order; a measurement with
a NaN channel is skipped), then the filter predicts to ``k+1`` with ``u(k)``.

:func:`compiled_run` builds (and caches) one jitted function per filter core and static options,
either for one record or ``vmap``-ed over a batch of records (the experiments of one IOData, or
the units of a filter fleet), and either returning the per-sample histories or, for a chunk of
a long record, only the final filter state and the chunk's summary statistics.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ._common import cached_jit, zero_info
from ._protocols import FilterCore

__all__ = ["ChunkStats", "compiled_run", "MAX_UNROLL", "TILE", "tiled"]


def _scan_impl(core: FilterCore, meas_static: tuple, keep_cross: bool, keep_cov: bool, params: Any,
               mnoises: tuple,
               rates: tuple, st0: Any, Y: jax.Array, U: jax.Array, args: tuple
               ) -> tuple[Any, ...]:
    """The whole-record run (jitted): see the module docstring for the order of operations."""
    return _scan_carry(core, meas_static, keep_cross, keep_cov, params, mnoises, rates, st0, Y,
                       U, args)[1]


def _scan_carry(core: FilterCore, meas_static: tuple, keep_cross: bool, keep_cov: bool,
                params: Any, mnoises: tuple, rates: tuple, st0: Any, Y: jax.Array, U: jax.Array,
                args: tuple) -> tuple[Any, tuple[Any, ...]]:
    """:func:`_scan_impl` that also returns the final filter state (the next prediction)."""
    ny_primary = meas_static[0][0].ny or Y.shape[1]

    def body(st: Any, inp: tuple) -> tuple[Any, tuple]:
        u, y, k = inp
        xp, Pp = core.moments(st)
        yhat = core.output(params, st, u, args) if core.has_output else jnp.zeros(0)
        ll = jnp.zeros(())
        status = jnp.zeros((), jnp.int32)
        g = jnp.zeros(())
        yc = jnp.zeros(ny_primary)
        flags = []
        for (spec, cols, primary), mnoise, (every, offset) in zip(meas_static, mnoises, rates,
                                                                   strict=True):
            yj = y[jnp.asarray(cols)]
            due = (k % every == offset) & jnp.all(jnp.isfinite(yj))
            ysafe = jnp.where(due, yj, 0.0)

            def do(s: Any, spec: Any = spec, mnoise: Any = mnoise, ysafe: Any = ysafe) -> Any:
                return core.correct(params, s, ysafe, u, args, spec, mnoise)

            st, info = jax.lax.cond(due, do, lambda s, do=do: (s, zero_info(lambda t: do(t)[1], s)),
                                    st)
            ll = ll + info.loglik
            status = status | info.status
            flags.append(due)
            if primary and core.correlated:
                g = due.astype(jnp.float64)
                yc = ysafe
        # Moments after the corrections (without one st is unchanged and these equal xp, Pp);
        # the covariances are left to dead-code elimination when they are not stored.
        xc, Pc = core.moments(st)
        if not keep_cov:
            Pp = Pc = jnp.zeros((0, 0))
        st, cross, status_p = core.predict(params, st, u, args, yc, g)
        out = (xp, Pp, xc, Pc, yhat, ll, status | status_p, jnp.stack(flags))
        if keep_cross:
            out = out + (cross,)
        return st, out

    ks = jnp.arange(Y.shape[0])
    return jax.lax.scan(body, st0, (U, Y, ks))


# Largest correction period run by the blocked scan (its body holds ``every`` predicts, so its
# compile time grows with it); longer periods use the per-step scan.
MAX_UNROLL = 16


def _blocked_scan_impl(core: FilterCore, spec: Any, keep_cross: bool, keep_cov: bool, every: int,
                       params: Any, mnoise: Any, st0: Any, Y: jax.Array, U: jax.Array,
                       args: tuple) -> tuple[Any, ...]:
    """:func:`_blocked_scan_carry` without the final state."""
    return _blocked_scan_carry(core, spec, keep_cross, keep_cov, every, params, mnoise, st0, Y, U,
                               args)[1]


def _blocked_scan_carry(core: FilterCore, spec: Any, keep_cross: bool, keep_cov: bool, every: int,
                        params: Any, mnoise: Any, st0: Any, Y: jax.Array, U: jax.Array,
                        args: tuple) -> tuple[Any, tuple[Any, ...]]:
    """The whole-record run for the filter's own measurement every ``every``-th sample (jitted).

    Same order of operations and results as :func:`_scan_impl`, arranged as a scan over blocks
    of ``every`` samples: one (conditional) correction and predict, then ``every − 1`` plain
    predicts unrolled in the same loop body. On CPU the per-step cost of a 10-state Kalman
    filter is mostly fixed overhead (loop iteration, ``cond``, rate test); this removes it from
    the steps without a measurement (measured: 10–25 % faster EKF/UKF runs at ``every = 10``;
    an inner ``lax.scan`` instead of the unrolled predicts was slower than the flat scan). The
    record is padded to whole blocks (NaN outputs: no corrections) and the padded steps are
    dropped (so the returned final state is the next prediction only when ``every`` divides
    the record length). The results are bitwise those of :func:`_scan_impl` for the EKF; the
    UKF's differ by rounding (XLA fuses the two programs differently, and the α = 1e-3
    weights amplify it: ~1e-8 on the 14-state benchmark model, tested).
    """
    n, ny = Y.shape
    nb = -(-n // every)
    pad = nb * every - n
    if pad:
        Y = jnp.concatenate([Y, jnp.full((pad, ny), jnp.nan, Y.dtype)])
        U = jnp.concatenate([U, jnp.zeros((pad, U.shape[1]), U.dtype)])
    Yb = Y[::every]
    Ub = U.reshape(nb, every, U.shape[1])
    ny_primary = spec.ny or ny
    yc0 = jnp.zeros(ny_primary)
    g0 = jnp.zeros(())
    no_cov = jnp.zeros((0, 0))
    # The loop stores the predicted moments once per sample and the corrected ones once per
    # block (they coincide at the samples without a measurement); the full corrected arrays are
    # assembled after the loop (measured: EKF 226k -> 249k steps/s on the 14-state benchmark).

    def moments(st: Any) -> tuple[jax.Array, jax.Array]:
        x, P = core.moments(st)
        return x, (P if keep_cov else no_cov)

    def output(st: Any, u: jax.Array) -> jax.Array:
        return core.output(params, st, u, args) if core.has_output else jnp.zeros(0)

    def inner(st: Any, u: jax.Array) -> tuple[Any, tuple]:
        xp, Pp = moments(st)
        yhat = output(st, u)
        st, cross, status = core.predict(params, st, u, args, yc0, g0)
        out = (xp, Pp, yhat, jnp.zeros(()), status, jnp.zeros((1,), bool))
        return st, (out + (cross,) if keep_cross else out)

    def do(s: Any, ysafe: jax.Array, u: jax.Array) -> Any:
        return core.correct(params, s, ysafe, u, args, spec, mnoise)

    def outer(st: Any, inp: tuple) -> tuple[Any, tuple]:
        ub, y = inp
        u = ub[0]
        xp, Pp = moments(st)
        yhat = output(st, u)
        due = jnp.all(jnp.isfinite(y))
        ysafe = jnp.where(due, y, 0.0)
        st, info = jax.lax.cond(
            due, lambda s: do(s, ysafe, u),
            lambda s: (s, zero_info(lambda t: do(t, ysafe, u)[1], s)), st)
        # Without a correction st is unchanged, so these equal (xp, Pp).
        xc, Pc = moments(st)
        if core.correlated:
            g, yc = due.astype(jnp.float64), ysafe
        else:
            g, yc = g0, yc0
        st, cross, status_p = core.predict(params, st, u, args, yc, g)
        out0 = (xp, Pp, yhat, info.loglik, info.status | status_p, due[None])
        if keep_cross:
            out0 = out0 + (cross,)
        outs = [out0]
        for j in range(1, every):
            st, o = inner(st, ub[j])
            outs.append(o)
        return st, (tuple(jnp.stack(z) for z in zip(*outs, strict=True)), (xc, Pc))

    st_end, (outs, (xc0, pc0)) = jax.lax.scan(outer, st0, (Ub, Yb))
    xp_b, pp_b = outs[0], outs[1]
    xc_b = xp_b.at[:, 0].set(xc0)
    pc_b = pp_b.at[:, 0].set(pc0) if keep_cov else pp_b
    full = (xp_b, pp_b, xc_b, pc_b) + tuple(outs[2:])
    return st_end, tuple(o.reshape((nb * every,) + o.shape[2:])[:n] for o in full)



class ChunkStats(NamedTuple):
    """Summary statistics of one chunk of a record (per output channel where a vector).

    ``n``, ``mean``, ``m2``: count, mean and sum of squared deviations of the outputs over the
    samples with every output finite (merged across chunks by Chan's pairwise update, which does
    not lose precision the way a running sum of squares does); ``sse``: sum of squared output
    prediction errors over the same samples.
    """

    n: jax.Array
    mean: jax.Array
    m2: jax.Array
    sse: jax.Array
    loglik: jax.Array
    n_corrected: jax.Array
    bad: jax.Array      # index of the first sample with a non-zero status, -1 if none
    status: jax.Array   # its status code
    last_x: jax.Array   # x(k|k) at the chunk's last sample
    last_P: jax.Array   # P(k|k) there (empty unless the chunk stores covariances)


def _chunk_stats(core: FilterCore, outs: tuple, Y: jax.Array) -> ChunkStats:
    _, _, xc, Pc, yhat, ll, status, flags = outs[:8]
    if core.has_output and yhat.shape == Y.shape:
        ok = jnp.all(jnp.isfinite(Y), axis=1)[:, None]
        n = jnp.sum(ok[:, 0])
        ys = jnp.where(ok, Y, 0.0)
        mean = jnp.sum(ys, axis=0) / jnp.maximum(n, 1)
        m2 = jnp.sum(jnp.where(ok, (Y - mean) ** 2, 0.0), axis=0)
        sse = jnp.sum(jnp.where(ok, (Y - yhat) ** 2, 0.0), axis=0)
    else:
        n = jnp.zeros((), jnp.int32)
        mean = m2 = sse = jnp.zeros(0)
    badmask = status != 0
    bad = jnp.where(jnp.any(badmask), jnp.argmax(badmask), -1)
    return ChunkStats(n, mean, m2, sse, jnp.sum(ll), jnp.sum(flags, axis=0), bad,
                      status[jnp.maximum(bad, 0)], xc[-1], Pc[-1])


def compiled_run(core: FilterCore, meas_static: tuple, keep_cross: bool, keep_cov: bool,
                 blocked: int | None, axes: tuple | None, mode: str = "histories"
                 ) -> Any:
    """The jitted run ``fn(params, mnoises, rates, st0, Y, U, args)`` (cached per options).

    Args:
        core: the filter core.
        meas_static: static measurement list (see the runner's ``_measurement_list``).
        keep_cross, keep_cov: store cross-covariances / covariance histories.
        blocked: the correction period for the blocked scan (own measurement only), or ``None``
            for the per-step scan (``rates`` then gives the periods as traced integers).
        axes: ``vmap`` ``in_axes`` of the seven arguments for a batch, ``None`` for one record.
        mode: ``"histories"`` (the per-sample outputs) or ``"chunk"`` (the final filter state
            and the :class:`ChunkStats` of the record, for chunked long records).

    Returns:
        The compiled function.
    """
    def build() -> Any:
        def run(params: Any, mnoises: tuple, rates: tuple, st0: Any, Y: jax.Array,
                U: jax.Array, args: tuple) -> Any:
            if blocked is not None:
                st, outs = _blocked_scan_carry(core, meas_static[0][0], keep_cross, keep_cov,
                                               blocked, params, mnoises[0], st0, Y, U, args)
            else:
                st, outs = _scan_carry(core, meas_static, keep_cross, keep_cov, params,
                                       mnoises, rates, st0, Y, U, args)
            if mode == "chunk":
                return st, _chunk_stats(core, outs, Y)
            return outs

        return run if axes is None else tiled(jax.vmap(run, in_axes=axes), axes, tile)

    tile = TILE if axes is not None else None
    return cached_jit((core, "run", meas_static, keep_cross, keep_cov, blocked, axes, mode, tile),
                      build)


# Units per tile of a batched run. A filter's working set is a few (nx, nx) matrices per unit:
# over a whole fleet of 1,000 units of 14 states they no longer fit in the CPU's caches and every
# step streams them from memory, so the batch is run tile by tile, each tile through the whole
# record (measured on the 14-state benchmark model, 1,000 units: 2.1 us per EKF unit-step at 32
# units a tile, 2.6 at 128, 9.8 at 1,000 in one; UKF 6.3, 9.5, 12.4 us).
TILE = 32


def tiled(fn: Any, axes: tuple, tile: int = TILE) -> Any:
    """``fn`` (a ``vmap``-ed function, batch axis 0 where ``axes`` says 0) run tile by tile.

    The batch is cut into equal tiles of at most ``tile`` members (the last one padded with
    copies of the first member, whose results are dropped) that run one after another
    (``lax.map``); each member's computation is the same as in ``fn``. Batches of at most
    ``tile`` members call ``fn`` directly.
    """
    def run(*args: Any) -> Any:
        flat, treedef = jax.tree_util.tree_flatten(args)
        # The vmap axes are a prefix of the arguments' tree: one axis (-1: none) per leaf.
        in_ax = jax.tree_util.tree_leaves(jax.tree_util.tree_map(
            lambda ax, a: jax.tree_util.tree_map(lambda _: -1 if ax is None else ax, a),
            axes, args, is_leaf=lambda a: a is None))
        sizes = {leaf.shape[0] for leaf, ax in zip(flat, in_ax, strict=True) if ax == 0}
        n = sizes.pop() if sizes else 0
        if n <= tile:
            return fn(*args)
        nt = -(-n // tile)
        size = -(-n // nt)  # tiles of equal size, at most `tile`: least padding
        pad = nt * size - n

        def cut(a: jax.Array) -> jax.Array:
            if pad:
                a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])])
            return a.reshape((nt, size) + a.shape[1:])

        batched = [cut(a) for a, ax in zip(flat, in_ax, strict=True) if ax == 0]

        def one(parts: list) -> Any:
            it = iter(parts)
            leaves = [next(it) if ax == 0 else a for a, ax in zip(flat, in_ax, strict=True)]
            return fn(*jax.tree_util.tree_unflatten(treedef, leaves))

        out = jax.lax.map(one, batched)
        return jax.tree_util.tree_map(lambda o: o.reshape((nt * size,) + o.shape[2:])[:n], out)

    return run
