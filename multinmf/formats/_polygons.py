"""What the mesh readers share: polygon blocks, their fan triangulation, numeric fast paths.

A reader takes ``(head, handle, size, name)`` (the first ``MAX_HEADER_BYTES`` of the file, the
open binary file, its size in bytes, its name for messages), reads only what the header declares
(see :mod:`._extent`), and returns ``(vertices, polygons)``: (n, 3) float vertex positions and a
list of ``(first face index, (b, c) int block)`` pairs in file order, each block holding ``b``
consecutive faces of ``c`` corners. :func:`from_polygons` turns them into a :class:`Mesh`.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import MeshError
from ..mesh import Mesh, check_not_degenerate, check_vertices_and_indices, non_integer

#: Bytes read from the start of a file for its header checks; a PLY header must end within them,
#: and the text readers look for binary data in them.
MAX_HEADER_BYTES = 1 << 16


def from_polygons(vertices: np.ndarray, polygons: list[tuple[int, np.ndarray]], name: str) -> Mesh:
    """Fan-triangulate ``polygons``: ``(first face index, (b, c) int block)`` pairs in file order."""
    n_source = sum(len(block) for _, block in polygons)
    if n_source == 0:
        raise MeshError(f"{name}: the file has no faces (a point cloud?)")
    triangles, origin = [], []
    for first_face, block in polygons:
        c = block.shape[1]
        if c < 3:
            raise MeshError(f"{name}: face {first_face} has {c} vertices (a face needs at least 3)")
        ids = first_face + np.arange(len(block), dtype=np.int64)
        for corner in range(1, c - 1):
            triangles.append(block[:, [0, corner, corner + 1]])
            origin.append(ids)
    F = np.concatenate(triangles).astype(np.int64)
    face_origin = np.concatenate(origin)
    if len(polygons) > 1 or polygons[0][1].shape[1] > 3:
        order = np.argsort(face_origin, kind="stable")
        F, face_origin = F[order], face_origin[order]
    V = np.asarray(vertices, dtype=np.float64)
    if len(V) == 0:
        raise MeshError(f"{name}: the file has faces but no vertices")
    check_vertices_and_indices(V, F, name, face_origin)
    mesh = Mesh(V, F, face_origin, n_source, name)
    check_not_degenerate(mesh)
    return mesh


def group_polygons(counts: np.ndarray, rows: list | np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Split variable-length faces into consecutive blocks of equal size.

    ``rows[i]`` holds the indices of face ``i`` (or ``rows`` is the flat int64 array of every face's
    indices in turn); returns ``(first face index, (b, c) block)``.
    """
    if len(counts) == 0:
        return []
    breaks = np.flatnonzero(np.diff(counts)) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [len(counts)]])
    if isinstance(rows, np.ndarray):
        bounds = np.concatenate([[0], np.cumsum(counts)])
        return [(int(s), rows[bounds[s]:bounds[e]].reshape(e - s, counts[s])) for s, e in zip(starts, ends)]
    return [(int(s), np.array(rows[s:e], dtype=np.int64).reshape(e - s, counts[s]))
            for s, e in zip(starts, ends)]


def tokens_as_numbers(text: str) -> np.ndarray | None:
    """All whitespace-separated numbers of ``text`` as float64, or None if one is not a number."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return np.fromstring(text, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def uniform_faces(values: np.ndarray, start: int, n_faces: int, extra: int = 0) -> np.ndarray | None:
    """Faces stored as ``c i1 .. ic [extra values]`` records with one c for all: (n, c) int64."""
    if n_faces == 0 or start >= len(values):
        return None
    c = values[start]
    if not (np.isfinite(c) and c == int(c) and 3 <= c <= 1 << 16):
        return None
    c = int(c)
    record = c + 1 + extra
    if len(values) < start + record * n_faces:
        return None
    table = values[start:start + record * n_faces].reshape(n_faces, record)
    if np.any(table[:, 0] != c):
        return None
    indices = table[:, 1:c + 1]
    if np.any(non_integer(indices)):
        return None
    return indices.astype(np.int64)
