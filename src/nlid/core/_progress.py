"""The progress bars of the estimators: one rule for when they show.

A bar shows when the caller asked for it (``progress=True``, the estimators' default) and there is
someone to watch it: standard error is a terminal, or the code runs in a notebook (where tqdm
draws a widget). Into a log file or a pipe a bar would write a ``\\r``-separated stream of
redraws, so there it stays silent; the estimation report keeps the loss history instead.
"""

from __future__ import annotations

import sys
from typing import Any

from tqdm.auto import tqdm as _auto_tqdm

# tqdm.auto picks its notebook widget inside Jupyter (a class from tqdm.notebook), else the text
# bar; the widget draws in the notebook whatever standard error is.
_NOTEBOOK = any(c.__module__ == "tqdm.notebook" for c in _auto_tqdm.__mro__)

__all__ = ["progress_bar", "shows_progress"]


def shows_progress(progress: bool, stream: Any = None) -> bool:
    """Whether a bar asked for with ``progress`` would be drawn on ``stream``.

    Args:
        progress: the caller's wish (an estimator's ``progress`` argument).
        stream: where the bar would write (default: the current ``sys.stderr``).

    Returns:
        True when ``progress`` is true and the bar has a terminal or a notebook to draw in.

    Example:
        >>> import io
        >>> shows_progress(True, io.StringIO()), shows_progress(False)
        (False, False)
    """
    if not progress:
        return False
    if _NOTEBOOK:
        return True
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


def progress_bar(progress: bool, *, total: int | None = None, desc: str = "",
                 stream: Any = None) -> Any:
    """A tqdm bar for an estimation loop, silent unless :func:`shows_progress` says otherwise.

    Args:
        progress: the caller's wish (an estimator's ``progress`` argument).
        total: the number of steps (None when unknown).
        desc: the bar's label.
        stream: where to draw (default: the current ``sys.stderr``).

    Returns:
        A ``tqdm`` object; when silent it still accepts ``update``, ``set_postfix`` and
        ``close`` and draws nothing.

    Example:
        >>> import io
        >>> out = io.StringIO()
        >>> bar = progress_bar(True, total=3, desc="fit", stream=out)
        >>> bar.update(3); bar.close()
        >>> out.getvalue()
        ''
    """
    shown = shows_progress(progress, stream)
    kw: dict[str, Any] = {} if stream is None else {"file": stream}
    return _auto_tqdm(total=total, desc=desc, disable=not shown, leave=False,
                      dynamic_ncols=True, **kw)
