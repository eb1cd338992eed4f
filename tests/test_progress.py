"""Progress bars (nlid.core._progress): shown on a terminal only, and off with progress=False.

A bar drawn into a log file or a pipe is a stream of ``\\r`` redraws; the estimators must write
nothing there, draw on a terminal when asked, and stay silent with ``progress=False``.
"""

from __future__ import annotations

import io
import subprocess
import sys

import numpy as np
import pytest

import nlid
from nlid.core._optim import least_squares
from nlid.core._progress import progress_bar, shows_progress


class _Terminal(io.StringIO):
    """A text stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


class _Closed(io.StringIO):
    def isatty(self) -> bool:
        raise ValueError("I/O operation on closed file")


def _record(N: int = 120) -> nlid.IOData:
    rng = np.random.default_rng(3)
    u = rng.uniform(-1.0, 1.0, N)
    y = np.convolve(u, [0.0, 0.6, 0.2])[:N] + 0.01 * rng.standard_normal(N)
    return nlid.IOData(y, u, 0.1)


def test_shown_only_when_asked_and_on_a_terminal() -> None:
    assert shows_progress(True, _Terminal())
    assert not shows_progress(False, _Terminal())
    assert not shows_progress(True, io.StringIO())
    assert not shows_progress(True, _Closed())
    assert not shows_progress(True, object())  # no isatty at all


def test_bar_draws_on_a_terminal_and_not_elsewhere() -> None:
    for stream, drawn in ((_Terminal(), True), (io.StringIO(), False)):
        bar = progress_bar(True, total=3, desc="fit", stream=stream)
        for _ in range(3):
            bar.set_postfix(loss="1.0")
            bar.update(1)
        bar.close()
        assert ("\r" in stream.getvalue()) is drawn
        assert ("fit" in stream.getvalue()) is drawn


@pytest.mark.parametrize("method", ["lm", "trf"])
def test_search_bars_follow_the_rule(method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # Both bars of the least-squares search (its own loop and SciPy's trf) use the rule.
    def resid(th):
        return th - np.array([1.0, 2.0])

    for stream, progress, drawn in ((_Terminal(), True, True), (_Terminal(), False, False),
                                    (io.StringIO(), True, False)):
        monkeypatch.setattr(sys, "stderr", stream)
        least_squares(resid, np.zeros(2), method=method, max_iter=3, progress=progress,
                      desc="search")
        assert ("\r" in stream.getvalue()) is drawn, (method, progress)


@pytest.mark.slow
def test_estimators_write_no_carriage_returns_into_a_pipe() -> None:
    # A fresh process whose standard error is a pipe, the bars asked for (nlarx's default).
    code = (
        "import numpy as np, nlid\n"
        "rng = np.random.default_rng(0)\n"
        "u = rng.uniform(-1, 1, 100)\n"
        "d = nlid.IOData(np.convolve(u, [0, .6, .2])[:100] + .01 * rng.standard_normal(100),"
        " u, 0.1)\n"
        "nlid.nlarx(d, [nlid.LinearRegressor(['y1', 'u1'], [1, 2])], nlid.SigmoidNetwork(2),"
        " max_iter=2)\n"
        "nlid.oe(d, (2, 1, 1), max_iter=2, progress=True)\n"
        "print('done')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "done"
    assert "\r" not in res.stderr and "it/s" not in res.stderr, res.stderr[-500:]


def test_nlssest_bar_on_a_terminal_and_off(monkeypatch: pytest.MonkeyPatch) -> None:
    d = _record()
    for progress in (True, False):
        tty = _Terminal()
        monkeypatch.setattr(sys, "stderr", tty)
        m0 = nlid.NeuralStateSpace(1, 1, 1, 0.1, state_network=nlid.MLP([3]), key=0)
        nlid.nlssest(d, m0, epochs=3, progress=progress)
        assert ("nlssest" in tty.getvalue()) is progress
