"""What the mesh writers share: the multinmf marker, per-face labels and colours, segment names,
coordinate precision and fast text rows.

Every writer takes ``(path, vertices, faces, colors=None, labels=None)``: (n, 3) float vertices,
(m, 3) int triangles, (m, 3) uint8 RGB per face and (m,) int label per face; it writes atomically
and leaves :data:`MARKER` where its format has room for it, so that later runs recognise
multinmf's own files (e.g. the stale parts of a ``--split-dir``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..colors import colors_of
from ..errors import ParameterError
from ..mesh import Mesh, blocks

#: The words every file written by multinmf carries near its start (a comment, title or generator).
MARKER = "written by multinmf"


def labelled_faces(mesh: Mesh, labels: np.ndarray, path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Label and colour of every triangle of ``mesh`` from the labels of its file faces.

    Parameters
    ----------
    mesh : Mesh
    labels : (n_source_faces,) int array
        Label per file face; the triangles of one polygon share it.
    path : path-like
        The file about to be written, named by the error.

    Returns
    -------
    triangle_labels : (m,) int64 array
    colors : (m, 3) uint8 array
        :func:`multinmf.colors.label_colors` of each triangle's label.

    Raises
    ------
    ParameterError
        ``labels`` does not hold one label per file face.
    """
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if len(labels) != mesh.n_source_faces:
        raise ParameterError(f"{path}: {len(labels)} labels for a mesh of {mesh.n_source_faces} faces")
    triangle_labels = labels[mesh.face_origin]
    colors = colors_of(triangle_labels)
    return triangle_labels, colors


def label_width(labels: np.ndarray) -> int:
    """Digits of the segment numbers of ``labels``: at least 2, enough for the largest."""
    return max(2, len(str(int(np.max(labels, initial=0)))))


#: The name of a segment (OBJ groups, ``--split-dir`` parts) as a %-format of ``(width, label)``.
SEGMENT_FORMAT = "seg%0*d"


def segment_name(label: int, width: int) -> str:
    """``segNN``: the name of segment ``label`` in ``width`` digits."""
    return SEGMENT_FORMAT % (width, label)


def fits_float32(values: np.ndarray) -> bool:
    """Whether every value is 0 or of a magnitude float32 holds as a normal number (checked a
    block of rows at a time: no copy of the array)."""
    info = np.finfo(np.float32)
    for block in blocks(len(values)):
        magnitude = np.abs(values[block])
        magnitude = magnitude[magnitude != 0]
        if len(magnitude) and not (magnitude.max() <= info.max and magnitude.min() >= info.tiny):
            return False
    return True


def begins_with(path: str | os.PathLike, prefix: bytes) -> bool:
    """True for a regular file whose first bytes are ``prefix``."""
    path = Path(path)
    try:
        if not path.is_file():  # never open a FIFO (it would block) or a device
            return False
        with open(path, "rb") as handle:
            return handle.read(len(prefix)) == prefix
    except OSError:
        return False


def text_rows(row: str, values: np.ndarray) -> str:
    """``row`` (a %-format with one field per column) filled with every row of ``values``, in one pass.

    About three times faster than :func:`numpy.savetxt`: the formatting runs in C, not per row.
    """
    values = np.asarray(values)
    return (row * len(values)) % tuple(values.reshape(-1).tolist())


def vertex_colors(n_vertices: int, faces: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """(n_vertices, 3) uint8: each vertex takes the colour of the first face (in file order) using it;
    grey for a vertex no face uses."""
    first_face = np.full(n_vertices, len(faces), dtype=np.int64)
    np.minimum.at(first_face, np.asarray(faces).reshape(-1), np.repeat(np.arange(len(faces)), 3))
    grey = np.full((1, 3), 128, dtype=np.uint8)
    return np.concatenate([np.asarray(colors, dtype=np.uint8).reshape(-1, 3), grey])[first_face]
