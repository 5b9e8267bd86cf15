"""OBJ files: the reader (``v`` and ``f`` lines; polygons, relative indices), face counting and the
writer (vertex colours, one ``g segNN`` group per run of faces of one label).

OBJ has no header: the file is streamed in blocks of whole lines (:func:`._extent.line_blocks`),
of which only those starting with ``v`` or ``f`` are decoded, and a file ending in more than
4 KiB of blank bytes is refused as padded.
"""

from __future__ import annotations

import os
from typing import IO

import numpy as np

from ..errors import MeshError
from ..fileio import atomic_open
from ._extent import check_blank_tail, count_keyword_lines, line_blocks
from ._polygons import group_polygons
from ._writing import MARKER, SEGMENT_FORMAT, label_width, text_rows, vertex_colors

#: How every OBJ written by :func:`write_obj` begins.
SIGNATURE = f"# {MARKER}\n".encode("ascii")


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


def write_obj(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
              labels: np.ndarray | None = None) -> None:
    """Text OBJ of a triangle mesh, faces in their given order.

    OBJ has no face attributes. With ``colors`` every vertex line is ``v x y z r g b`` (0-1 floats:
    the colour of the first face using the vertex); with ``labels`` each run of consecutive faces
    of one label is preceded by a ``g segNN`` line (``trimesh.load(path, split_groups=True)``
    gives one geometry per run, named after its group).

    Parameters
    ----------
    path : str or path-like
        Written atomically (:func:`multinmf.fileio.atomic_open`).
    vertices : (n, 3) float array
        Written with 9 significant digits (what float32 holds).
    faces : (m, 3) int array
    colors : (m, 3) uint8 array, optional
    labels : (m,) int array, optional
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    with atomic_open(path) as handle:
        handle.write(SIGNATURE.decode("ascii"))
        if colors is None:
            handle.write(text_rows("v %.9g %.9g %.9g\n", vertices))
        else:
            rgb = vertex_colors(len(vertices), faces, colors) / 255.0
            handle.write(text_rows("v %.9g %.9g %.9g %.4g %.4g %.4g\n", np.column_stack([vertices, rgb])))
        handle.write(_face_lines(faces + 1, labels))


def _face_lines(faces: np.ndarray, labels: np.ndarray | None) -> str:
    """``f a b c`` lines of the (m, 3) 1-based ``faces``, with a ``g segNN`` line wherever the label changes."""
    if labels is None:
        return text_rows("f %d %d %d\n", faces)
    labels = np.asarray(labels, dtype=np.int64)
    starts = np.ones(len(faces), dtype=bool)
    starts[1:] = labels[1:] != labels[:-1]
    template = np.where(starts, f"g {SEGMENT_FORMAT}\nf %d %d %d\n", "f %d %d %d\n")
    # each face holds its 3 indices, preceded by the group name's width and label where a group starts
    first = 3 * np.arange(len(faces)) + 2 * np.cumsum(starts)
    values = np.empty(3 * len(faces) + 2 * int(starts.sum()), dtype=np.int64)
    values[first[starts] - 2] = label_width(labels)
    values[first[starts] - 1] = labels[starts]
    values[(first[:, None] + np.arange(3)).reshape(-1)] = faces.reshape(-1)
    return "".join(template.tolist()) % tuple(values.tolist())
