"""The binary PLY writer: a triangle mesh with a colour and a ``label`` per face, written from whole
arrays (:func:`write_ply`) or a block of faces at a time (:func:`write_ply_stream`), the same bytes
either way. Re-exported by :mod:`.ply`."""

from __future__ import annotations

import os
from typing import IO, Iterable

import numpy as np

from ..errors import ParameterError
from ..fileio import atomic_open
from ._writing import MARKER, fits_float32

#: Records read or written at a time by the out-of-core reader (:class:`.ply.BinaryPly`) and writer.
BLOCK_RECORDS = 1 << 20

#: How every PLY written by :func:`write_ply` begins.
SIGNATURE = f"ply\nformat binary_little_endian 1.0\ncomment {MARKER}\n".encode("ascii")


def write_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
              labels: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of a triangle mesh, with a colour and a label per face when given.

    Parameters
    ----------
    path : str or path-like
        Written atomically (:func:`multinmf.fileio.atomic_open`).
    vertices : (n, 3) float array
        Stored as float32, or as float64 where float32 would turn coordinates into infinities or zeros.
    faces : (m, 3) int array
    colors : (m, 3) uint8 array, optional
        ``red green blue`` per face.
    labels : (m,) int array, optional
        ``label`` per face.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    header, coordinate, record = _ply_layout(vertices, len(faces), colors is not None, labels is not None)
    with atomic_open(path, "wb") as handle:
        handle.write(header)
        _write_vertices(handle, vertices, coordinate)
        handle.write(_face_table(record, faces, colors, labels))


def write_ply_stream(path: str | os.PathLike, vertices: np.ndarray, n_faces: int,
                     blocks: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """:func:`write_ply`'s file of a mesh with a colour and a label per face, its faces written a block
    at a time (the same bytes as ``write_ply(path, vertices, faces, colors, labels)`` of the blocks
    concatenated).

    Parameters
    ----------
    path : str or path-like
        Written atomically (:func:`multinmf.fileio.atomic_open`): an error, also one raised by
        ``blocks``, leaves no file behind.
    vertices : (n, 3) float array
    n_faces : int
        The faces of all blocks together, declared by the header before they are written.
    blocks : iterable of ((c, 3) int array, (c, 3) uint8 array, (c,) int array)
        Faces, colours and labels of consecutive faces, in file order; ``c`` may differ from block
        to block and be 0.

    Raises
    ------
    ParameterError
        The blocks do not hold ``n_faces`` faces (no more are read once they exceed it).
    MultinmfError
        The file cannot be written.
    """
    vertices = np.asarray(vertices)
    if not np.issubdtype(vertices.dtype, np.floating):
        vertices = vertices.astype(np.float64)  # float32 stays as it is: no float64 copy of a large mesh
    header, coordinate, record = _ply_layout(vertices, n_faces, True, True)
    written = 0
    with atomic_open(path, "wb") as handle:
        handle.write(header)
        _write_vertices(handle, vertices, coordinate)
        for faces, colors, labels in blocks:
            written += len(faces)
            if written > n_faces:
                break
            handle.write(_face_table(record, faces, colors, labels))
        if written != n_faces:
            held = f"more than {n_faces}" if written > n_faces else str(written)
            raise ParameterError(f"{path}: the face blocks hold {held} faces, the header declares {n_faces}")


def _ply_layout(vertices: np.ndarray, n_faces: int, colors: bool, labels: bool) -> tuple[bytes, str, np.dtype]:
    """The header of :func:`write_ply`'s file, the numpy type of its coordinates and its face record."""
    kind, coordinate = ("float", "<f4") if fits_float32(vertices) else ("double", "<f8")
    fields = [("n", "u1"), ("v", "<i4", (3,))]
    properties = "property list uchar int vertex_indices\n"
    if colors:
        fields.append(("rgb", "u1", (3,)))
        properties += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    if labels:
        fields.append(("label", "<i4"))
        properties += "property int label\n"
    header = SIGNATURE.decode("ascii") + (
        f"element vertex {len(vertices)}\nproperty {kind} x\nproperty {kind} y\nproperty {kind} z\n"
        f"element face {n_faces}\n{properties}end_header\n"
    )
    return header.encode("ascii"), coordinate, np.dtype(fields)


def _write_vertices(handle: IO[bytes], vertices: np.ndarray, coordinate: str) -> None:
    """``vertices`` as ``coordinate`` values, converted a block at a time."""
    for start in range(0, len(vertices), BLOCK_RECORDS):
        handle.write(vertices[start:start + BLOCK_RECORDS].astype(coordinate))


def _face_table(record: np.dtype, faces: np.ndarray, colors: np.ndarray | None,
                labels: np.ndarray | None) -> np.ndarray:
    """The face records of :func:`_ply_layout` for ``faces`` and, when the record has them, their colours
    and labels."""
    table = np.empty(len(faces), dtype=record)
    table["n"], table["v"] = 3, faces
    if colors is not None:
        table["rgb"] = colors
    if labels is not None:
        table["label"] = labels
    return table
