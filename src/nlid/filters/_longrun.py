"""Long records in bounded memory: the filter run over fixed-size chunks, summaries only.

``run_filter(..., store="none")`` does not keep per-sample histories. The record is cut into
chunks of a fixed number of samples (a multiple of every correction period, so that the rate
pattern continues across chunk borders; only the last period of the record stores its
covariances, for the final one); one compiled ``lax.scan`` runs each chunk from the
filter state the previous chunk ended in, and reduces it on the device to a few numbers
(:class:`~nlid.filters._scan.ChunkStats`) that are merged on the host. Peak memory is then that
of one chunk, whatever the record length, and the record itself may arrive as an iterator of
``(y, u)`` blocks of any sizes (re-cut here to the chunk length). The results equal those of
the whole-record run to rounding: the same steps in the same order; only the fit and MSE sums
are accumulated per chunk.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..data._data import IOData
from ._common import raise_status
from ._protocols import OnlineFilter
from ._scan import compiled_run

__all__ = ["FilterSummary", "is_chunk_iterator", "run_summary"]


@dataclass
class FilterSummary:
    """What :func:`nlid.run_filter` returns with ``store="none"``: statistics, no histories.

    Attributes:
        n_samples: samples filtered.
        log_likelihood: ``Σ log N(y; ŷ, Pyy)`` over the corrections (particle filter: the sum
            of the log mean incremental weights), as :attr:`FilterResult.log_likelihood`.
        fit_percent: fit of the predicted outputs ``h(x(k|k-1), u(k))`` against the measured
            ones over the samples with every output finite, per output (``None`` without an
            output function or with fewer than two such samples).
        mse: mean squared output prediction error over the same samples, per output.
        n_corrected: number of corrections per measurement.
        final_state: ``x(N-1|N-1)``, the estimate at the last sample (the last row of
            :attr:`FilterResult.states`).
        final_covariance: ``P(N-1|N-1)``.
    """

    n_samples: int
    log_likelihood: float
    fit_percent: np.ndarray | None
    mse: np.ndarray | None
    n_corrected: np.ndarray
    final_state: np.ndarray
    final_covariance: np.ndarray

    def __repr__(self) -> str:
        fit = None if self.fit_percent is None else np.round(self.fit_percent, 2).tolist()
        return (f"FilterSummary(N={self.n_samples}, log_likelihood={self.log_likelihood:.6g}, "
                f"fit_percent={fit})")


def is_chunk_iterator(data: Any) -> bool:
    """Whether ``data`` is a stream of ``(y, u)`` chunks rather than one record."""
    return (not isinstance(data, (IOData, tuple, list, np.ndarray, dict, str, bytes))
            and hasattr(data, "__iter__"))


def _chunk_arrays(item: Any, batched: bool, i: int) -> tuple[np.ndarray, np.ndarray]:
    """A chunk ``(y, u)`` as float arrays (n, ny), (n, nu) (or (B, n, ·) for a fleet)."""
    if not (isinstance(item, tuple) and len(item) == 2):
        raise TypeError(f"'data' chunk {i} must be a (y, u) tuple; got {type(item).__name__}")
    nd = 3 if batched else 2
    y = np.asarray(item[0], dtype=float)
    if y.ndim == nd - 1:
        y = y[..., None]
    if y.ndim != nd:
        raise ValueError(f"'data' chunk {i}: y must have {nd} dimensions "
                         f"({'(units, n, ny)' if batched else '(n, ny)'}); got shape {y.shape}")
    if item[1] is None:
        u = np.zeros(y.shape[:-1] + (0,))
    else:
        u = np.asarray(item[1], dtype=float)
        if u.ndim == nd - 1:
            u = u[..., None]
        if u.ndim != nd or u.shape[:-1] != y.shape[:-1]:
            raise ValueError(f"'data' chunk {i}: u must have shape {y.shape[:-1]} + (nu,) like "
                             f"y; got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"'data' chunk {i}: 'u' must be finite (only outputs may be NaN "
                             "= missing)")
    return y, u


def _rechunk(source: Iterator[Any], size: int, batched: bool
             ) -> Iterator[tuple[np.ndarray, np.ndarray, bool]]:
    """Re-cut a stream of chunks into chunks of ``size`` samples, flagging the last one."""
    ys: list[np.ndarray] = []
    us: list[np.ndarray] = []
    n = 0
    pending = None
    shape = None
    for i, item in enumerate(source):
        y, u = _chunk_arrays(item, batched, i)
        if shape is None:
            shape = (y.shape[:-2], y.shape[-1], u.shape[-1])
        elif (y.shape[:-2], y.shape[-1], u.shape[-1]) != shape:
            raise ValueError(f"'data' chunk {i} has y {y.shape}, u {u.shape}; the first chunk "
                             f"had {shape[1]} output(s) and {shape[2]} input(s)"
                             + (f" for {shape[0][0]} units" if batched else ""))
        ys.append(y)
        us.append(u)
        n += y.shape[-2]
        while n >= size:
            # One block is used as is (views, no copy of a record given whole).
            yb = ys[0] if len(ys) == 1 else np.concatenate(ys, axis=-2)
            ub = us[0] if len(us) == 1 else np.concatenate(us, axis=-2)
            if pending is not None:
                yield pending + (False,)
            pending = (yb[..., :size, :], ub[..., :size, :])
            ys, us = [yb[..., size:, :]], [ub[..., size:, :]]
            n -= size
    if n:
        if pending is not None:
            yield pending + (False,)
        pending = (np.concatenate(ys, axis=-2), np.concatenate(us, axis=-2))
    if pending is None:
        raise ValueError("'data' holds no samples")
    yield pending + (True,)


class _Totals:
    """Host-side merge of the chunk statistics (arrays with a leading unit axis if batched)."""

    def __init__(self) -> None:
        self.n: Any = 0
        self.mean: Any = 0.0
        self.m2: Any = 0.0
        self.sse: Any = 0.0
        self.ll: Any = 0.0
        self.ncorr: Any = 0

    def add(self, s: Any) -> None:
        nb = np.asarray(s.n, float)
        na = np.asarray(self.n, float)
        n = na + nb
        w = np.divide(nb, n, out=np.zeros_like(n), where=n > 0)[..., None]
        d = np.asarray(s.mean) - self.mean
        self.mean = self.mean + d * w
        self.m2 = self.m2 + np.asarray(s.m2) + d * d * (na[..., None] * w)
        self.sse = self.sse + np.asarray(s.sse)
        self.n = self.n + np.asarray(s.n)
        self.ll = self.ll + np.asarray(s.loglik)
        self.ncorr = self.ncorr + np.asarray(s.n_corrected)


def run_summary(make_plan: Callable[[int, int], Any], filt: OnlineFilter, chunks: Iterator[Any],
                axes: tuple | None, args: tuple, chunk_size: int, batched: bool,
                index: list[int] | None = None, label: str = "unit"
                ) -> FilterSummary | list[FilterSummary]:
    """Run ``filt`` over a stream of ``(y, u)`` chunks, keeping only the summary.

    Args:
        make_plan: ``make_plan(ny, nu)`` gives the run's plan (measurements, rates, scan kind).
        filt: the filter (or fleet); the run starts from its current estimate.
        chunks: iterator of ``(y, u)`` blocks of any lengths.
        axes: ``vmap`` axes for a batch (fleet units or experiments), or ``None``.
        args: the function arguments (per-unit ones first for a fleet).
        chunk_size: samples per compiled chunk (rounded up to the correction period).
        batched: the blocks have a leading batch axis.
        index, label: numbering of the batch in error messages.

    Returns:
        One :class:`FilterSummary`, or a list (one per batch member).

    Raises:
        ValueError: malformed chunks; TypeError: a chunk that is not a ``(y, u)`` pair.
        NotPositiveDefiniteError, FilterDivergedError: a step failed (names the sample).
    """
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"'chunk_size' must be a positive integer; got {chunk_size!r}")
    first = next(chunks, None)
    if first is None:
        raise ValueError("'data' holds no samples")
    y0, u0 = _chunk_arrays(first, batched, 0)
    pl = make_plan(y0.shape[-1], u0.shape[-1])
    params, st = filt.core_params, filt.core_state
    size = math.ceil(int(chunk_size) / pl.period) * pl.period
    if batched and y0.shape[0] != getattr(filt, "n_units", y0.shape[0]):
        raise ValueError(f"'data' has records for {y0.shape[0]} units; the fleet has "
                         f"{filt.n_units}")
    if batched and axes[3] is None:
        # Experiments of one filter: each carries its own state from chunk to chunk.
        st = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (y0.shape[0],) + a.shape), st)
        axes = axes[:3] + (0,) + axes[4:]
    mid = compiled_run(pl.core, pl.meas_static, False, False, pl.blocked, axes, "chunk")
    last = compiled_run(pl.core, pl.meas_static, False, True, pl.blocked, axes, "chunk")
    tot = _Totals()
    offset = 0
    stats = None

    def stream() -> Iterator[Any]:
        yield (y0, u0)
        yield from chunks

    def pieces() -> Iterator[tuple[np.ndarray, np.ndarray, bool]]:
        # The last chunk stores covariances (for the final one) only over its last period.
        for Yc, Uc, is_last in _rechunk(stream(), size, batched):
            cut = (Yc.shape[-2] - 1) // pl.period * pl.period if is_last else 0
            if cut:
                yield Yc[..., :cut, :], Uc[..., :cut, :], False
            yield Yc[..., cut:, :], Uc[..., cut:, :], is_last

    for Yc, Uc, is_last in pieces():
        fn = last if is_last else mid
        st, stats = fn(params, pl.mnoises, pl.rates, st, jnp.asarray(Yc), jnp.asarray(Uc), args)
        stats = jax.tree_util.tree_map(np.asarray, stats)
        bad = np.atleast_1d(stats.bad)
        hit = np.flatnonzero(bad >= 0)
        if hit.size:
            b = int(hit[0])
            who = (f" in {label} {index[b] if index else b}" if batched else "")
            raise_status(int(np.atleast_1d(stats.status)[b]),
                         f"{who} at sample {offset + int(bad[b])}")
        tot.add(stats)
        offset += Yc.shape[-2]
    has_out = np.shape(tot.sse)[-1:] != (0,) and np.ndim(tot.sse) > 0

    def one(b: Any) -> FilterSummary:
        pick = (lambda a: np.asarray(a)[b]) if batched else np.asarray
        n = int(pick(tot.n))
        fit = mse = None
        if has_out and n > 0:
            sse, m2 = pick(tot.sse), pick(tot.m2)
            mse = sse / n
            if n > 1:
                with np.errstate(divide="ignore", invalid="ignore"):
                    fit = 100.0 * (1.0 - np.sqrt(sse) / np.sqrt(m2))
        return FilterSummary(offset, float(pick(tot.ll)), fit, mse, pick(tot.ncorr),
                             pick(stats.last_x), pick(stats.last_P))

    if batched:
        return [one(b) for b in range(np.shape(tot.ll)[0])]
    return one(None)
