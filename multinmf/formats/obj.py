"""OBJ files: the reader (``v`` and ``f`` lines; polygons, relative indices) and face counting.

OBJ has no header: the file is streamed in blocks of whole lines (:func:`._extent.line_blocks`),
of which only those starting with ``v`` or ``f`` are decoded, and a file ending in more than
4 KiB of blank bytes is refused as padded.
"""

from __future__ import annotations

from typing import IO

import numpy as np

from ..errors import MeshError
from ._extent import check_blank_tail, count_keyword_lines, line_blocks
from ._polygons import group_polygons


def declared_counts(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[int, int, int]:
    """``(vertices, faces, 0)`` of an OBJ file: its lines whose first token is ``v`` or ``f``, streamed
    (a padded file is refused first)."""
    check_blank_tail(handle, size, name)
    return count_keyword_lines(handle, (b"v", b"f"), name) + (0,)


def read_obj(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[np.ndarray, list]:
    """Vertices and polygon blocks (see :mod:`._polygons`) of an OBJ file."""
    if b"\0" in head:
        raise MeshError(f"{name}: not a text OBJ file (it contains binary data)")
    check_blank_tail(handle, size, name)
    vertex_rows, face_rows, vertex_count_at_face = [], [], []
    for lines in line_blocks(handle, 0, name):
        for line in lines.select(lines.starting_with(b"vf")).decode("utf-8", errors="replace").splitlines():
            tokens = line.split()
            if not tokens:
                continue
            if tokens[0] == "v":
                vertex_rows.append(tokens[1:4])
            elif tokens[0] == "f":
                face_rows.append([int(tok.split("/", 1)[0]) for tok in tokens[1:]])
                vertex_count_at_face.append(len(vertex_rows))
    short = [i for i, r in enumerate(vertex_rows) if len(r) < 3]
    if short:
        raise MeshError(f"{name}: vertex {short[0] + 1} has fewer than 3 coordinates")
    vertices = np.array(vertex_rows, dtype=np.float64).reshape(len(vertex_rows), 3)
    counts = np.array([len(r) for r in face_rows], dtype=np.int64)
    rows = []
    for face, (row, n_before) in enumerate(zip(face_rows, vertex_count_at_face)):
        if 0 in row:
            raise MeshError(f"{name}: face {face} uses vertex index 0 (OBJ indices start at 1)")
        rows.append([i - 1 if i > 0 else n_before + i for i in row])  # 1-based; negatives are relative
    return vertices, group_polygons(counts, rows)
