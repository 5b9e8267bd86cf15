"""OBJ files: the reader (``v`` and ``f`` lines; polygons, relative indices) and face counting."""

from __future__ import annotations

from pathlib import Path
from typing import IO

import numpy as np

from ..errors import MeshError
from ._polygons import MAX_HEADER_BYTES, group_polygons


def _count_obj_lines(handle: IO[bytes], keywords: tuple[bytes, ...]) -> tuple[int, ...]:
    """Count the lines starting with each one-letter keyword (``v``, ``f``), streaming the file.

    A pattern such as ``\\nf `` is 3 bytes long; carrying the last 2 bytes of a chunk into the
    next counts every occurrence exactly once.
    """
    handle.seek(0)
    patterns = [[b"\n" + keyword + b" ", b"\n" + keyword + b"\t"] for keyword in keywords]
    counts = [0] * len(keywords)
    tail = b"\n"
    while chunk := handle.read(1 << 24):
        text = tail + chunk
        for i, pair in enumerate(patterns):
            counts[i] += sum(text.count(pattern) for pattern in pair)
        tail = text[-2:]
    return tuple(counts)


def declared_counts(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[int, int, int]:
    """``(vertices, faces, 0)`` of an OBJ file, counted by streaming through it (no header)."""
    return _count_obj_lines(handle, (b"v", b"f")) + (0,)


def read_obj(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    """Vertices and polygon blocks (see :mod:`._polygons`) of the bytes of an OBJ file."""
    if b"\0" in data[:MAX_HEADER_BYTES]:
        raise MeshError(f"{path}: not a text OBJ file (it contains binary data)")
    text = data.decode("utf-8", errors="replace")
    vertex_rows, face_rows, vertex_count_at_face = [], [], []
    for line in text.splitlines():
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
        raise MeshError(f"{path}: vertex {short[0] + 1} has fewer than 3 coordinates")
    vertices = np.array(vertex_rows, dtype=np.float64).reshape(len(vertex_rows), 3)
    counts = np.array([len(r) for r in face_rows], dtype=np.int64)
    rows = []
    for face, (row, n_before) in enumerate(zip(face_rows, vertex_count_at_face)):
        if 0 in row:
            raise MeshError(f"{path}: face {face} uses vertex index 0 (OBJ indices start at 1)")
        rows.append([i - 1 if i > 0 else n_before + i for i in row])  # 1-based; negatives are relative
    return vertices, group_polygons(counts, rows)
