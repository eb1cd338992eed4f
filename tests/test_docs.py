"""Every ```python block of the user guides (docs/*.md) and README.md runs, and so do the
examples in the docstrings of the main entry points.

The blocks of one file are executed in order in one namespace (a guide builds on its earlier
snippets), in a temporary working folder (snippets that write files write there). A block right
after a ``<!-- skip-test -->`` line is not run (slow or illustrative blocks; used sparingly).
The docstring examples are doctests: each one's printed results must match.
"""

from __future__ import annotations

import doctest
import importlib
import re
from pathlib import Path

import matplotlib.pyplot as plt
import pytest

import nlid

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

_FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
_SKIP = "<!-- skip-test -->"


def python_blocks(text: str) -> list[tuple[int, str, bool]]:
    """``(line number, code, skipped)`` for every fenced python block of a markdown text."""
    blocks = []
    for m in _FENCE.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        before = text[: m.start()].rstrip("\n").splitlines()
        skipped = bool(before) and before[-1].strip() == _SKIP
        blocks.append((line, m.group(1), skipped))
    return blocks


def test_block_extraction() -> None:
    text = ("a\n```python\nx = 1\n```\n<!-- skip-test -->\n```python\nraise SystemExit\n```\n"
            "```bash\nls\n```\n```python\ny = x + 1\n```\n")
    blocks = python_blocks(text)
    assert [(b[1], b[2]) for b in blocks] == [("x = 1\n", False), ("raise SystemExit\n", True),
                                             ("y = x + 1\n", False)]
    assert blocks[0][0] == 2


def test_guides_exist() -> None:
    names = {p.name for p in FILES}
    for guide in ("index.md", "data.md", "narx.md", "hammerstein_wiener.md",
                  "neural_state_space.md", "grey_box.md", "estimators.md",
                  "saving_and_cli.md"):
        assert guide in names, f"docs/{guide} is missing"


def test_no_machine_paths() -> None:
    for p in FILES:
        text = p.read_text(encoding="utf-8")
        assert "/work/" not in text and "/tmp/" not in text, f"{p.name} holds a local path"


# Guides whose snippets fit and filter for a minute or more run in the slow set; the others,
# the README included, run by default.
SLOW_DOCS = {"estimators.md", "index.md", "hammerstein_wiener.md", "narx.md",
             "saving_and_cli.md", "neural_state_space.md", "nss_io.md", "grey_box.md",
             "wiener_hammerstein.md", "sweeps.md"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW_DOCS
                                  else p for p in FILES], ids=[p.name for p in FILES])
def test_snippets_run(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocks = python_blocks(path.read_text(encoding="utf-8"))
    runnable = [(line, code) for line, code, skipped in blocks if not skipped]
    if not runnable:
        pytest.skip(f"{path.name} has no runnable python block")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": f"docs_{path.stem}"}
    try:
        for line, code in runnable:
            try:
                exec(compile(code, f"{path.name}:{line}", "exec"), namespace)
            except Exception as err:
                raise AssertionError(f"{path.name}, block at line {line} failed: "
                                     f"{type(err).__name__}: {err}") from err
    finally:
        plt.close("all")


# The entry points a new user meets first: each docstring carries a short example that runs.
ENTRY_POINTS = ["nlarx", "nlhw", "nlwh", "WienerHammerstein", "oe", "arx", "nlssest",
                "nlssest_io", "nlgreyest", "compare", "estimator", "run_filter", "IOData",
                "IOData.from_dataframe", "IOData.to_dataframe", "ParticleFilter"]
# Other docstrings with examples (helpers): kept true by the same runner.
HELPERS = ["nlid.core._progress.shows_progress", "nlid.core._progress.progress_bar",
           "nlid.data._data.short_names"]


def _resolve(path: str) -> object:
    if path.startswith("nlid."):
        module, _, name = path.rpartition(".")
        return getattr(importlib.import_module(module), name)
    obj: object = nlid
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


@pytest.mark.parametrize("path", ENTRY_POINTS + HELPERS)
def test_docstring_examples_run(path: str) -> None:
    if "dataframe" in path:
        pytest.importorskip("pandas")
    obj = _resolve(path)
    # A helper's example uses its module's names; an entry point's example imports nlid itself.
    globs = dict(vars(importlib.import_module(obj.__module__))) if path in HELPERS else {}
    tests = doctest.DocTestFinder(recurse=False).find(obj, path, globs=globs)
    examples = [ex for t in tests for ex in t.examples]
    assert examples, f"{path}: the docstring has no example (a '>>>' section)"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    report: list[str] = []
    try:
        for t in tests:
            runner.run(t, out=report.append)
    finally:
        plt.close("all")
    assert runner.failures == 0, "".join(report)
