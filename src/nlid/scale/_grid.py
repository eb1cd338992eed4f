"""The points of a sweep: a grid expanded to keyword dicts, checked against the fit function.

Everything here runs before a single task is submitted, so a misspelt grid key or a point that
leaves a required parameter out fails at once instead of once per point on the workers.
"""

from __future__ import annotations

import inspect
import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["grid_points", "check_fit_keys", "RESULT_COLUMNS"]

# The columns a sweep adds to each point; a grid key of the same name would make the table
# ambiguous (``to_pandas`` puts the grid keys and these side by side).
RESULT_COLUMNS = ("fit_percent", "validation_fit_percent", "mse", "fpe", "aic", "bic",
                  "n_params", "time_s", "error")


def _check_key(key: Any, where: str) -> None:
    if not isinstance(key, str) or not key.isidentifier():
        raise ValueError(f"{where}: grid keys must be parameter names of 'fit' (identifiers); "
                         f"got {key!r}")
    if key in RESULT_COLUMNS:
        raise ValueError(f"{where}: the grid key {key!r} is also a column of the sweep's result "
                         f"({', '.join(RESULT_COLUMNS)}); rename the parameter of 'fit'")


def grid_points(grid: Any) -> list[dict[str, Any]]:
    """The grid points, in order, as keyword dicts.

    Args:
        grid: a dict of lists (the Cartesian product, the first key varying slowest) or a list
            of dicts (the points as given).

    Returns:
        One dict per point.

    Raises:
        TypeError: ``grid`` is neither, a value of a dict grid is not a list, or an item of a
            list grid is not a dict.
        ValueError: the grid has no points, or a key is not an identifier or names a result
            column.
    """
    if isinstance(grid, Mapping):
        if not grid:
            raise ValueError("'grid' is empty: give a dict of lists of values (the Cartesian "
                             "product is swept) or a list of dicts; got {}")
        for key, values in grid.items():
            _check_key(key, "'grid'")
            if not isinstance(values, (list, tuple, range, np.ndarray)):
                raise TypeError(f"'grid[{key!r}]' must be a list of the values to sweep; got "
                                f"{type(values).__name__} {values!r} (write [{values!r}] for a "
                                "single value)")
            if len(values) == 0:
                raise ValueError(f"'grid[{key!r}]' is an empty list, so the grid has no points")
        keys = list(grid)
        return [dict(zip(keys, combo, strict=True))
                for combo in itertools.product(*(list(grid[k]) for k in keys))]
    if isinstance(grid, Sequence) and not isinstance(grid, (str, bytes)):
        if len(grid) == 0:
            raise ValueError("'grid' is an empty list: the sweep has no points")
        points = []
        for i, p in enumerate(grid):
            if not isinstance(p, Mapping):
                raise TypeError(f"'grid[{i}]' must be a dict of keyword arguments of 'fit'; got "
                                f"{type(p).__name__}")
            for key in p:
                _check_key(key, f"'grid[{i}]'")
            points.append(dict(p))
        return points
    raise TypeError("'grid' must be a dict of lists (Cartesian product) or a list of dicts; got "
                    f"{type(grid).__name__}")


def _fit_name(fit: Callable[..., Any]) -> str:
    return getattr(fit, "__qualname__", None) or getattr(getattr(fit, "func", None),
                                                         "__qualname__", None) or repr(fit)


def check_fit_keys(fit: Callable[..., Any], points: Sequence[Mapping[str, Any]], *,
                   with_data: bool) -> None:
    """Raise unless every point is a valid set of keyword arguments of ``fit``.

    ``fit`` is called as ``fit(**point)``, or ``fit(data, **point)`` when ``with_data``. Keys
    that are not parameters of ``fit`` (unless it takes ``**kwargs``) and required parameters
    that a point does not give are refused. A callable whose signature cannot be read (some
    built-ins) is not checked.

    Args:
        fit: the fit function.
        points: the grid points.
        with_data: whether the data go in as the first positional argument.

    Raises:
        TypeError: ``fit`` is not callable, or takes no positional argument for the data.
        ValueError: a grid key ``fit`` does not accept, or a required parameter a point misses.
    """
    if not callable(fit):
        raise TypeError(f"'fit' must be a function mapping a grid point to a model; got "
                        f"{type(fit).__name__}")
    try:
        params = list(inspect.signature(fit).parameters.values())
    except (TypeError, ValueError):
        return
    P = inspect.Parameter
    name = _fit_name(fit)
    if with_data:
        positional = [p for p in params if p.kind in (P.POSITIONAL_ONLY, P.POSITIONAL_OR_KEYWORD)]
        if positional:
            params.remove(positional[0])
        elif not any(p.kind == P.VAR_POSITIONAL for p in params):
            raise TypeError(f"'fit' ({name}) takes no positional parameter for 'data'; it is "
                            "called as fit(data, **point)")
    takes_any = any(p.kind == P.VAR_KEYWORD for p in params)
    named = [p for p in params if p.kind in (P.POSITIONAL_OR_KEYWORD, P.KEYWORD_ONLY)]
    accepted = {p.name for p in named}
    required = [p.name for p in named if p.default is P.empty]
    stuck = [p.name for p in params if p.kind == P.POSITIONAL_ONLY and p.default is P.empty]
    if stuck:
        raise TypeError(f"'fit' ({name}) has positional-only parameter(s) {stuck} that a grid "
                        "point cannot give by keyword")
    if not takes_any:
        unknown: dict[str, int] = {}
        for i, p in enumerate(points):
            for k in p:
                if k not in accepted:
                    unknown.setdefault(k, i)
        if unknown:
            first = min(unknown.values())
            raise ValueError(
                f"grid key(s) {sorted(unknown)} are not parameters of 'fit' ({name}); first in "
                f"point {first} {dict(points[first])!r}. 'fit' accepts: "
                f"{', '.join(sorted(accepted)) or '(no keyword arguments)'}. Nothing was run")
    for i, p in enumerate(points):
        missing = [r for r in required if r not in p]
        if missing:
            hint = "" if with_data else " (pass data=... to give the first argument)"
            raise ValueError(f"grid point {i} {dict(p)!r} does not give {missing}, which 'fit' "
                             f"({name}) requires{hint}. Nothing was run")
