"""``nlid.sweep``: one fit per grid point, run as Dask tasks.

Scheduling is Dask's (``dask.distributed``): a ``LocalCluster`` of worker processes made for the
call, or the cluster the user's ``Client`` points at. nlid adds only what a structure sweep
needs around it: the grid, the check of the grid against the fit function before anything is
submitted, per-point error capture, and the models sent back as bytes of nlid's own file format
(:func:`nlid.core._serialize.save_bytes`), so a result never depends on unpickling model internals.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import time
import traceback
import uuid
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..core._compare import compare
from ..core._progress import progress_bar
from ..core._serialize import save_bytes
from ..data._data import IOData
from ._grid import check_fit_keys, grid_points
from ._result import SweepResult, SweepRow

__all__ = ["sweep"]

_NO_DASK = ("nlid.sweep needs dask.distributed, which is not installed: pip install "
            "'nlid[distributed]' (or run the points in this process with client='serial')")

# One XLA thread per worker process: the cluster has one worker per core, and XLA's own thread
# pool in every worker would oversubscribe the cores. Set only where the user has not.
_WORKER_ENV = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
               "OMP_NUM_THREADS": "1"}


def _mean(v: Any) -> float:
    a = np.asarray(v, dtype=float)
    return float(np.mean(a)) if a.size else math.nan


def _run_point(fit: Callable[..., Any], index: int, point: dict[str, Any], data: Any,
               validation: IOData | None, with_data: bool) -> dict[str, Any]:
    """Fit one point and score it; never raises for the point's own errors (a worker task)."""
    out: dict[str, Any] = {"index": index, "point": point}
    t0 = time.perf_counter()
    try:
        model = fit(data, **point) if with_data else fit(**point)
    except Exception as err:  # noqa: BLE001 - a failing point is recorded, the sweep goes on
        out.update(time_s=time.perf_counter() - t0, error=f"{type(err).__name__}: {err}",
                   traceback=traceback.format_exc())
        return out
    out["time_s"] = time.perf_counter() - t0
    try:
        out["model_bytes"] = save_bytes(model)
    except Exception as err:  # noqa: BLE001
        out.update(error=f"fit returned {type(model).__name__}, which cannot be saved as an nlid "
                   f"model ({type(err).__name__}: {err})", traceback=traceback.format_exc())
        return out
    rep = getattr(model, "report", None)
    if rep is not None:
        out.update(fit_percent=_mean(rep.fit_percent), mse=float(rep.mse), fpe=float(rep.fpe),
                   aic=float(rep.aic), bic=float(rep.bic), n_params=int(rep.n_params))
    if validation is not None:
        try:
            out["validation_fit_percent"] = _mean(compare(validation, model,
                                                          names=["model"]).fits["model"])
        except Exception as err:  # noqa: BLE001
            out.update(error=f"validation: {type(err).__name__}: {err}",
                       traceback=traceback.format_exc())
    return out


def _infrastructure_failure(index: int, point: dict[str, Any], err: BaseException) -> dict:
    """A task that Dask itself could not run (worker lost, fit not importable on the worker)."""
    return {"index": index, "point": point, "error": f"{type(err).__name__}: {err}",
            "traceback": "".join(traceback.format_exception(err))}


def _check_n_workers(n_workers: Any) -> None:
    if n_workers is None:
        return
    if isinstance(n_workers, bool) or not isinstance(n_workers, (int, np.integer)) \
            or n_workers < 1:
        raise ValueError(f"'n_workers' must be a positive integer or None; got {n_workers!r}")


def _check_client(client: Any) -> None:
    try:
        from distributed import Client
    except ImportError:
        raise ImportError(_NO_DASK) from None
    if not isinstance(client, Client):
        raise TypeError("'client' must be a dask.distributed.Client, 'serial' or None (a "
                        f"LocalCluster made for the call); got {type(client).__name__}")
    if client.status != "running":
        raise ValueError(f"'client' is not connected (its status is {client.status!r}): it was "
                         "closed or never started. Pass a running Client, or client=None for a "
                         "LocalCluster made for the call")


_MAIN_GUARD = ("worker processes start by importing the main module, so a script that calls "
               "nlid.sweep without a client must call it under 'if __name__ == \"__main__\":'")


def _local_cluster(local_cluster: Any, n_workers: int) -> Any:
    """A LocalCluster of ``n_workers`` single-threaded worker processes, no dashboard."""
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        # This process is itself a worker being started, re-running an unguarded script.
        raise RuntimeError(f"nlid.sweep was called while a worker process was starting: "
                           f"{_MAIN_GUARD}")
    env = {k: v for k, v in _WORKER_ENV.items() if k not in os.environ}
    try:
        return local_cluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                             dashboard_address=None, silence_logs=logging.ERROR, env=env)
    except RuntimeError as err:
        raise RuntimeError(f"the Dask worker processes did not start ({err}). A common cause: "
                           f"{_MAIN_GUARD}") from err


def _run_dask(client: Any, fit: Callable[..., Any], points: list[dict[str, Any]], data: Any,
              validation: IOData | None, with_data: bool, bar: Any) -> list[dict[str, Any]]:
    from distributed import as_completed

    # The records go to every worker once, not once per task.
    shared = client.scatter([data, validation], broadcast=True, hash=False)
    token = uuid.uuid4().hex[:12]
    try:
        futures = {client.submit(_run_point, fit, i, p, shared[0], shared[1], with_data,
                                 key=f"nlid-sweep-{token}-{i}", pure=False): i
                   for i, p in enumerate(points)}
    except Exception as err:  # noqa: BLE001 - e.g. a fit function that cannot be pickled
        client.cancel(shared)
        raise TypeError(f"'fit' cannot be sent to the Dask workers ({type(err).__name__}: "
                        f"{err}); use a module-level function (or a functools.partial of one) "
                        "that holds no locks, open files or other unpicklable state, or "
                        "client='serial'") from None
    outcomes: list[dict[str, Any]] = []
    try:
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                outcomes.append(fut.result())
            except Exception as err:  # noqa: BLE001 - recorded per point like a fit's error
                outcomes.append(_infrastructure_failure(i, points[i], err))
            bar.update(1)
    finally:
        client.cancel(list(futures) + list(shared))
    return outcomes


def sweep(fit: Callable[..., Any], grid: Any, *, data: Any = None,
          validation: IOData | None = None, client: Any = None, n_workers: int | None = None,
          progress: bool = True,
          allow_functions: bool | Sequence[str] = False) -> SweepResult:
    """Fit one model per grid point, as Dask tasks, and tabulate the results.

    Each point runs as one task: on a ``dask.distributed.LocalCluster`` made for the call (one
    single-threaded worker process per point, at most one per CPU core, closed afterwards), or
    on whatever cluster ``client`` is connected to, with the same code. Workers made here get
    one XLA thread each (``XLA_FLAGS``, ``OMP_NUM_THREADS``) unless the environment sets them.
    The models come back as bytes of nlid's file format; a point whose fit raises is recorded
    with its error and the sweep goes on.

    Args:
        fit: called as ``fit(**point)``, or ``fit(data, **point)`` when ``data`` is given;
            returns an identified nlid model. With a cluster it must be picklable (a
            module-level function, or a ``functools.partial`` of one, is safest).
        grid: a dict of lists (their Cartesian product, the first key varying slowest) or a list
            of dicts (the points as given). Keys are keyword arguments of ``fit``.
        data: passed to ``fit`` as its first argument; sent to each worker once.
        validation: IOData on which every model is simulated (``nlid.compare``, initial state
            estimated) for ``validation_fit_percent``.
        client: None (a LocalCluster for this call), a running ``dask.distributed.Client``, or
            ``"serial"`` (the points one after another in this process, without Dask: for
            debugging and for the reference of a distributed run).
        n_workers: worker processes of the LocalCluster (default: ``min(points, cpu count)``);
            only with ``client=None``.
        progress: show a tqdm bar that advances as points finish.
        allow_functions: passed to :func:`nlid.load` when ``result.models`` reads a model that
            names user functions.

    Returns:
        :class:`SweepResult`: one row per point (grid point, fit %, validation fit %, MSE, FPE,
        AIC, BIC, time, error text), ``best(metric)``, ``to_pandas()``, ``models``.

    Raises:
        TypeError: ``fit`` is not callable or cannot be sent to the workers; a malformed grid;
            ``validation`` is not IOData; ``client`` is not a Client.
        ValueError: an empty grid; grid keys ``fit`` does not accept or required parameters a
            point misses (raised before anything is submitted); a closed client; a bad
            ``n_workers``.
        ImportError: dask.distributed is not installed (only needed without ``"serial"``).

    Example:
        >>> import nlid, numpy as np
        >>> rng = np.random.default_rng(0)
        >>> u = rng.normal(size=300)
        >>> y = np.convolve(u, [0.0, 0.5, 0.25])[:300] + 0.01 * rng.normal(size=300)
        >>> d = nlid.IOData(y, u, 1.0)
        >>> def fit(d, na, nb):
        ...     return nlid.arx(d, (na, nb, 1))
        >>> res = nlid.sweep(fit, {"na": [1, 2], "nb": [1, 2]}, data=d, client="serial",
        ...                  progress=False)
        >>> res.best("aic").point
        {'na': 1, 'nb': 2}
    """
    points = grid_points(grid)
    with_data = data is not None
    check_fit_keys(fit, points, with_data=with_data)
    if validation is not None and not isinstance(validation, IOData):
        raise TypeError(f"'validation' must be IOData or None; got {type(validation).__name__}")
    _check_n_workers(n_workers)
    serial = isinstance(client, str) and client == "serial"
    if isinstance(client, str) and not serial:
        raise ValueError(f"'client' must be a dask.distributed.Client, 'serial' or None; got "
                         f"{client!r}")
    if n_workers is not None and client is not None:
        raise ValueError("'n_workers' sizes the LocalCluster made for the call; it cannot be "
                         f"combined with client={client!r} (size that cluster instead)")
    if client is not None and not serial:
        _check_client(client)
    t0 = time.perf_counter()
    bar = progress_bar(progress, total=len(points), desc="nlid.sweep")
    try:
        if serial:
            used = 1
            outcomes = []
            for i, p in enumerate(points):
                outcomes.append(_run_point(fit, i, p, data, validation, with_data))
                bar.update(1)
        elif client is not None:
            used = len(client.scheduler_info().get("workers", {})) or 1
            outcomes = _run_dask(client, fit, points, data, validation, with_data, bar)
        else:
            try:
                from distributed import Client, LocalCluster
            except ImportError:
                raise ImportError(_NO_DASK) from None
            used = int(n_workers or min(len(points), os.cpu_count() or 1))
            with _local_cluster(LocalCluster, used) as cluster, Client(cluster) as own:
                outcomes = _run_dask(own, fit, points, data, validation, with_data, bar)
    finally:
        bar.close()
    rows = [SweepRow(**o) for o in sorted(outcomes, key=lambda o: o["index"])]
    return SweepResult(rows, n_workers=used, wall_s=time.perf_counter() - t0,
                       allow_functions=allow_functions)
