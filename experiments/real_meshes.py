"""Real meshes at k = 4..8: collapse, crease following and jagged boundaries, per option set.

For every mesh of ``$MULTINMF_DATA/meshes`` and every k, with the default pipeline and each
``--variant`` (pipeline keyword settings such as ``smoothing=2,band_width=5``):

* ``regions`` and ``big`` (regions holding at least 1 % of the faces; no collapse means
  ``big >= k - 1``), and the JSON's reason when the count is not k;
* ``crease`` — the fraction of the boundary length on edges sharper than 30°
  (:func:`multinmf.metrics.crease_fraction`; meaningful on CAD meshes such as the fandisk);
* ``jagged`` — boundary length over its length smoothed at 2 % of √area
  (:func:`multinmf.metrics.boundary_jaggedness`; 1 is smooth);
* ``seconds`` — CPU seconds of segmenting all k (single-threaded BLAS), per k.

Writes ``experiments/results/real_meshes.md``.

Usage::

    python experiments/real_meshes.py [--variant smoothing=2,band_width=5 ...] [--meshes fandisk,horse]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, data_root, header, limit_threads, log, markdown_table, write_markdown  # noqa: E402

from multinmf import SegmentationSolver  # noqa: E402
from multinmf.formats import load_mesh  # noqa: E402
from multinmf.metrics import boundary_jaggedness, crease_fraction  # noqa: E402

KS = (4, 5, 6, 7, 8)


def parse_variant(text: str) -> dict[str, object]:
    """``"smoothing=2,band_width=5.5,refine=False"`` -> ``{"smoothing": 2, "band_width": 5.5, "refine": False}``."""
    import ast

    return {name: ast.literal_eval(value) for name, value in (item.split("=") for item in text.split(",") if item)}


def mesh_rows(path: Path, name: str, settings: dict[str, object]) -> list[list]:
    mesh = load_mesh(path)
    welded = mesh.welded_faces
    start = time.process_time()
    results = SegmentationSolver(mesh, **settings).segment_many(KS)
    seconds = (time.process_time() - start) / len(KS)
    rows = []
    for k, result in zip(KS, results):
        labels = result.labels[mesh.face_origin]
        big = int((np.bincount(result.labels) >= 0.01 * len(result.labels)).sum())
        note = result.info.get("fewer_regions") or result.info.get("more_regions") or ""
        rows.append([path.name, name, k, result.n_regions, big, crease_fraction(mesh.vertices, welded, labels),
                     boundary_jaggedness(mesh.vertices, welded, labels), seconds, note[:60]])
    return rows


def main() -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", action="append", default=[], help="pipeline settings, e.g. smoothing=2")
    parser.add_argument("--meshes", help="comma-separated mesh stems (default: all)")
    parser.add_argument("--out", type=Path, default=RESULTS / "real_meshes.md")
    args = parser.parse_args()
    limit_threads(1)
    variants = {"default": {}, **{text: parse_variant(text) for text in args.variant}}
    chosen = None if args.meshes is None else set(args.meshes.split(","))
    rows = []
    for path in sorted((data_root() / "meshes").iterdir()):
        if chosen is not None and path.stem not in chosen:
            continue
        for name, settings in variants.items():
            rows += mesh_rows(path, name, settings)
            log(f"{path.name} {name}: done")
    columns = ["mesh", "variant", "k", "regions", "big (≥1 % faces)", "crease", "jagged", "s / k", "why not k"]
    lines = header("Real meshes at k = 4..8: collapse, creases, jagged boundaries",
                   ["`crease`: boundary length on edges sharper than 30° over all boundary length; "
                    "`jagged`: boundary length over its length smoothed at 2 % of √area (1 = smooth)."])
    write_markdown(args.out, lines + [markdown_table(columns, rows, digits=[0, 0, 0, 0, 0, 3, 3, 2, 0])])


if __name__ == "__main__":
    main()
