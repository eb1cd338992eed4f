"""Several starts inside one fit: the start keys, the record of each start and the choice.

Every estimator with ``n_starts=`` follows the same rules, kept here:

* start 0 is the estimator's usual start (so ``n_starts=1`` is the single fit, unchanged);
  starts ``1 … n_starts-1`` are drawn from ``key`` (:func:`start_keys`), which is then required;
* each start ends in a :class:`StartRecord` (training cost, validation cost when a validation
  record is given, fit %);
* the chosen start (:func:`select_start`) has the lowest validation cost when every start has
  one, the lowest training cost otherwise; a start that failed (non-finite cost) is never
  chosen, and ties go to the lower index;
* the report of the chosen model lists every start (``report.starts``, ``report.best_start``).

Families that cannot batch the starts run them in turn through :func:`run_in_turn`, which keeps
the warnings of the chosen start only (a discarded start's warnings say nothing about the model
returned).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import jax
import numpy as np

from ._compare import compare
from ._failure import EstimationError
from ._report import StartRecord

__all__ = ["StartRecord", "check_n_starts", "start_keys", "select_start", "run_in_turn",
           "validation_cost"]

T = TypeVar("T")


def check_n_starts(n_starts: Any, key: Any) -> int:
    """Validate ``n_starts`` (an integer >= 1) and require ``key`` when it is above 1.

    Raises:
        TypeError: ``n_starts`` is not an integer, or ``key`` is neither an int seed nor a
            jax PRNG key.
        ValueError: ``n_starts < 1``, or ``n_starts > 1`` without ``key``.
    """
    if isinstance(n_starts, (bool, np.bool_)) or not isinstance(n_starts, (int, np.integer)):
        raise TypeError(f"'n_starts' must be an integer >= 1; got {n_starts!r}")
    if n_starts < 1:
        raise ValueError(f"'n_starts' must be an integer >= 1; got {n_starts}")
    if n_starts > 1 and key is None:
        raise ValueError(f"n_starts={int(n_starts)} draws random starts: pass key= (an int "
                         "seed or a jax PRNG key) so that the fit can be repeated")
    if key is not None:
        _as_key(key)
    return int(n_starts)


def _as_key(key: Any) -> jax.Array:
    if isinstance(key, (bool, np.bool_)):
        raise TypeError(f"'key' must be an int seed or a jax PRNG key; got {key!r}")
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key))
    try:
        arr = jax.numpy.asarray(key)
    except TypeError:
        arr = None
    if arr is None or not (jax.dtypes.issubdtype(arr.dtype, jax.dtypes.prng_key)
            or (arr.dtype == np.uint32 and arr.shape == (2,))):
        raise TypeError(f"'key' must be an int seed or a jax PRNG key; got {key!r}")
    return arr


def start_keys(key: Any, n_starts: int) -> list[jax.Array]:
    """The keys of starts ``1 … n_starts-1`` (start 0 needs none): one split of ``key``.

    Args:
        key: int seed or jax PRNG key (see :func:`check_n_starts`).
        n_starts: number of starts.

    Returns:
        ``n_starts - 1`` independent keys.

    Example:
        >>> from nlid.core._multistart import start_keys
        >>> len(start_keys(0, 4))
        3
    """
    if n_starts < 2:
        return []
    return list(jax.random.split(_as_key(key), n_starts - 1))


def select_start(records: list[StartRecord]) -> int:
    """Position in ``records`` of the chosen start (see the module notes).

    Raises:
        EstimationError: every start failed.
    """
    use_val = all(r.validation_cost is not None for r in records)

    def cost(r: StartRecord) -> float:
        c = r.validation_cost if use_val else r.training_cost
        return c if c is not None and math.isfinite(c) and math.isfinite(r.training_cost) \
            else math.inf

    costs = [cost(r) for r in records]
    best = int(np.argmin(costs))
    if not math.isfinite(costs[best]):
        notes = "; ".join(f"#{r.index}: {r.note or 'non-finite cost'}" for r in records)
        raise EstimationError(f"every one of the {len(records)} starts failed ({notes})")
    return best


def run_in_turn(fit_one: Callable[[int], tuple[T, StartRecord]], n_starts: int
                ) -> tuple[T, list[StartRecord], int]:
    """Run ``fit_one(0) … fit_one(n_starts-1)`` and keep the chosen start.

    A start that raises :class:`EstimationError` is recorded as failed (infinite cost) and the
    others go on; the warnings of the chosen start are issued again, the others' dropped.

    Returns:
        ``(result of the chosen start, every start's record, position of the chosen start)``.

    Raises:
        EstimationError: every start failed (the first start's error).
    """
    results: list[Any] = []
    records: list[StartRecord] = []
    caught: list[list[warnings.WarningMessage]] = []
    first_error: EstimationError | None = None
    for i in range(n_starts):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            try:
                res, rec = fit_one(i)
            except EstimationError as err:
                first_error = first_error or err
                res, rec = None, StartRecord(i, math.inf, note=str(err).splitlines()[0][:200])
        results.append(res)
        records.append(rec)
        caught.append(w)
    if all(r is None for r in results):
        assert first_error is not None
        raise first_error
    best = select_start(records)
    for w in caught[best]:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return results[best], records, best


def validation_cost(model: Any, validation: Any, horizon: float = math.inf
                    ) -> tuple[float, tuple[float, ...]]:
    """Mean squared error and fit % of ``model`` on the ``validation`` record.

    The model is simulated (``horizon=inf``) or predicted ``horizon`` steps ahead, each
    experiment from the model's own default start (as ``compare(initial_state="model")``).

    Returns:
        ``(mse over the finite samples of all outputs, fit % per output)``; ``inf`` when the
        model's outputs are non-finite.
    """
    res = compare(validation, model, horizon=horizon, names=["m"], initial_state="model")
    errs = []
    for y, yh in zip(validation.ys, res.outputs["m"].ys, strict=True):
        ok = np.all(np.isfinite(y), axis=1)
        errs.append((np.asarray(y)[ok] - np.asarray(yh)[ok]).ravel())
    e = np.concatenate(errs)
    mse = float(np.mean(e ** 2)) if np.all(np.isfinite(e)) else math.inf
    return mse, tuple(float(v) for v in np.mean(res.fits["m"], axis=0))
