"""The package plan of docs/architecture.md, checked on the source.

Every ``import`` inside ``src/nlid`` is read with :mod:`ast` (top-level and deferred ones alike)
and mapped to the folder it lands in. The test fails when a model family imports another family,
when a lower layer imports a higher one, or when the module graph has a cycle.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "nlid"

# Which folder may import which (besides itself). The order is the layering, bottom first.
ALLOWED: dict[str, set[str]] = {
    "data": set(),
    "core": {"data"},
    "blocks": {"data", "core"},
    "filters": {"data", "core"},
    "narx": {"data", "core", "blocks"},
    "hw": {"data", "core", "blocks"},
    "nss": {"data", "core", "blocks"},
    "greybox": {"data", "core"},
    "datasets": {"data"},
    "models": {"data", "core", "greybox"},
    "scale": {"data", "core"},
    # the application layer: the public face, the command line and the demo
    "app": {"data", "core", "blocks", "filters", "narx", "hw", "nss", "greybox", "datasets",
            "models", "scale"},
}
FAMILIES = ("narx", "hw", "nss", "greybox")


def _load_graph_script():
    """``scripts/import_graph.py``: the one reader of the package's import statements."""
    spec = importlib.util.spec_from_file_location("import_graph", ROOT / "scripts" /
                                                  "import_graph.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_GRAPH = _load_graph_script()
find_cycles = _GRAPH.cycles


def _folder(module: str) -> str:
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in ALLOWED:
        return parts[1]
    return "app"


def import_graph() -> dict[str, set[str]]:
    """``{module: {imported nlid modules}}``, module-level and deferred imports alike."""
    top, late = _GRAPH.read_imports(SRC)
    return {m: top[m] | late[m] for m in top}


def test_no_import_cycles() -> None:
    graph = import_graph()
    # The package face imports everything; a module importing ``nlid`` itself would loop back.
    cycles = find_cycles(graph)
    assert not cycles, f"import cycles: {cycles}"


def test_folders_import_only_what_the_plan_allows() -> None:
    bad = []
    for mod, deps in import_graph().items():
        src = _folder(mod)
        for d in deps:
            dst = _folder(d)
            if dst != src and dst not in ALLOWED[src]:
                bad.append(f"{mod} -> {d} ({src} may not import {dst})")
    assert not bad, "imports against docs/architecture.md:\n" + "\n".join(sorted(bad))


def test_no_family_imports_another() -> None:
    for fam in FAMILIES:
        assert not (ALLOWED[fam] & set(FAMILIES)), fam


@pytest.mark.parametrize("folder", sorted(set(ALLOWED) - {"app"}))
def test_every_folder_exists(folder: str) -> None:
    assert (SRC / folder / "__init__.py").is_file()


def test_the_checker_sees_a_violation(tmp_path: Path) -> None:
    # The checker itself must be able to fail: a cycle and a forbidden edge are reported.
    graph = {"nlid.narx._a": {"nlid.hw._b"}, "nlid.hw._b": {"nlid.narx._a"}}
    assert find_cycles(graph) == [["nlid.hw._b", "nlid.narx._a"]]
    assert "hw" not in ALLOWED[_folder("nlid.narx._a")]
