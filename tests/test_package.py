"""The package face (nlid/__init__.py): lazy names, what ``import nlid`` loads, float64.

``import nlid`` must stay light (no JAX, no model family) so that ``nlid --help`` answers at once;
every public name still resolves, and JAX still runs in float64 whoever imports it first. The
start-up times are measured in ``benchmarks/import_time.py``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import nlid

INIT = Path(nlid.__file__)


def _run(code: str) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter (this process has long imported everything)."""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    return res


def test_every_public_name_resolves() -> None:
    assert len(nlid.__all__) == len(set(nlid.__all__)) > 60
    for name in nlid.__all__:
        namespace: dict = {}
        exec(f"from nlid import {name}", namespace)
        assert namespace[name] is getattr(nlid, name), name
    assert set(nlid.__all__) <= set(dir(nlid))
    assert isinstance(nlid.__version__, str) and nlid.models.robot_arm and nlid.datasets.robot_arm


def test_type_checking_imports_match_the_public_names() -> None:
    # Editors and type checkers read the `if TYPE_CHECKING:` block; it must list the same names.
    tree = ast.parse(INIT.read_text(encoding="utf-8"))
    block = next(n for n in tree.body if isinstance(n, ast.If)
                 and getattr(n.test, "id", None) == "TYPE_CHECKING")
    names = {a.asname or a.name for n in ast.walk(block) if isinstance(n, ast.ImportFrom)
             for a in n.names}
    assert names == set(nlid.__all__)


def test_an_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="module 'nlid' has no attribute 'nlarxx'"):
        nlid.nlarxx  # noqa: B018
    assert not hasattr(nlid, "_no_such_thing")


def test_import_nlid_loads_neither_jax_nor_a_family() -> None:
    out = _run("import sys, nlid\n"
               "print(sorted(m for m in sys.modules if m.split('.')[0] in "
               "('jax', 'numpy', 'scipy', 'matplotlib', 'equinox', 'tqdm')))\n"
               "print(sorted(m for m in sys.modules if m.startswith('nlid.')))\n")
    assert out.stdout.splitlines() == ["[]", "[]"]


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["fit", "--help"]])
def test_cli_help_and_version_do_not_import_jax(args: list[str]) -> None:
    out = _run("import sys\nfrom nlid._cli import main\n"
               f"try:\n    code = main({args!r})\nexcept SystemExit as e:\n    code = e.code\n"
               "assert code in (0, None), code\n"
               "print('jax' in sys.modules, 'numpy' in sys.modules)\n")
    assert out.stdout.splitlines()[-1] == "False False"


def test_version_of_the_console_command() -> None:
    res = subprocess.run([sys.executable, "-m", "nlid._cli", "--version"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == f"nlid {nlid.__version__}"


@pytest.mark.parametrize("first", [
    "import nlid\nimport jax.numpy as jnp",  # JAX imported after nlid
    "import jax.numpy as jnp\nimport nlid",  # JAX imported before nlid
    "import nlid.hw._linear\nimport jax.numpy as jnp",  # a private module imported directly
])
def test_jax_runs_in_float64_whoever_imports_it_first(first: str) -> None:
    out = _run(f"{first}\nimport jax\n"
               "print(jax.config.jax_enable_x64, jnp.ones(2).dtype, jnp.asarray(0.1).dtype)\n"
               "print(type(jax.__spec__.loader).__name__)\n"
               "import sys\nprint(sum('X64' in type(f).__name__ for f in sys.meta_path))\n")
    lines = out.stdout.splitlines()
    assert lines[0] == "True float64 float64"
    # JAX keeps its own loader, and nlid's import hook is gone once JAX is imported
    assert "X64" not in lines[1] and lines[2] == "0"


@pytest.mark.slow
def test_load_in_a_fresh_process_finds_every_family(tmp_path: Path) -> None:
    # nlid.load must know a family's class even when nothing has imported that family yet.
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, 120)
    y = np.convolve(u, [0.0, 0.5, 0.3])[:120] + 0.01 * rng.standard_normal(120)
    d = nlid.IOData(y, u, 0.1)
    m = nlid.nlhw(d, (2, 1, 1), nlid.PiecewiseLinear(3), nlid.UnitGain(), max_iter=1,
                  progress=False)
    path = m.save(tmp_path / "hw.nlid")
    out = _run(f"import nlid\nm = nlid.load({str(path)!r})\nprint(type(m).__name__)\n")
    assert out.stdout.strip() == "HammersteinWiener"
