"""The package's structure: modules in data-flow layers, imports only downwards, small modules."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "multinmf"
#: The README's "the method" table, top to bottom: a module may import only modules before it.
LAYERS = ["errors", "validation", "progress", "fileio", "colors", "forks", "mesh", "formats", "decimate", "sdf",
          "graph", "distances", "affinity", "nmf", "spectral", "graphcut", "metrics", "concavity", "labels", "hierarchy",
          "datasets", "params", "factorize",
          "result", "refine", "multires", "tiles", "outofcore", "api", "estimator", "render", "viewer", "outputs", "cluster", "batch", "evaluate", "cli"]
#: One algorithm, kept whole.
LONG_MODULES = {"nmf.py"}
IMPORT = re.compile(r"^\s*from (\.+)([\w.]*) import", re.MULTILINE)


def _modules() -> list[Path]:
    return sorted(path for path in PACKAGE.rglob("*.py") if path.name != "__main__.py")


def _layer(path: Path) -> str:
    top = path.relative_to(PACKAGE).parts[0]
    return top.removesuffix(".py")


def _imported_layers(path: Path) -> set[str]:
    inside_subpackage = len(path.relative_to(PACKAGE).parts) > 1
    layers = set()
    for dots, module in IMPORT.findall(path.read_text()):
        if inside_subpackage and len(dots) == 1:
            continue  # a sibling in the same subpackage
        if module:
            layers.add(module.split(".")[0])
    return layers


def test_every_module_has_a_layer():
    assert {_layer(path) for path in _modules()} - {"__init__"} == set(LAYERS)


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_only_go_down_the_layers(path):
    if path.relative_to(PACKAGE) == Path("__init__.py"):
        return  # the public face imports from the top lazily
    layer = LAYERS.index(_layer(path))
    upward = {name for name in _imported_layers(path) if name != "__init__" and name in LAYERS
              and LAYERS.index(name) > layer}
    assert not upward, f"{path.name} imports from higher layers {sorted(upward)}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_modules_stay_small(path):
    if path.name in LONG_MODULES:
        return
    assert len(path.read_text().splitlines()) <= 500


def test_no_submodule_is_named_like_a_public_function():
    import multinmf

    names = {path.stem for path in PACKAGE.iterdir()} | {path.name for path in PACKAGE.iterdir() if path.is_dir()}
    assert not names & set(multinmf.__all__)
    assert callable(multinmf.segment) and callable(multinmf.segment_many)
