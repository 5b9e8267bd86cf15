"""Sparse-NMF segmentation of triangle meshes, at any resolution.

>>> from multinmf import segment, datasets
>>> shape = datasets.make("table", 1500)
>>> segment(shape.vertices, shape.faces, n_segments=5).n_regions
5

The public names are imported on first use, so that ``import multinmf`` (and the command line's
``--help``) stays cheap.
"""

from importlib import import_module
from typing import Any

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_PUBLIC = {
    "segment": "api",
    "segment_many": "api",
    "segment_nested": "api",
    "NestedSegmentations": "api",
    "NMFSegmenter": "estimator",
    "SegmentationSolver": "api",
    "OutOfCoreSolver": "api",
    "segment_out_of_core": "api",
    "Segmentation": "result",
    "load_mesh": "formats",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
    if name not in _PUBLIC:
        raise AttributeError(f"module 'multinmf' has no attribute {name!r}")
    value = getattr(import_module(f".{_PUBLIC[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_PUBLIC})
