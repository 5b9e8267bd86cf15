"""PLY files: the ASCII and binary readers, and :class:`BinaryPly`, which reads a binary PLY of
triangles a block of faces at a time (out of core).

The header, its elements and the records of binary elements are :mod:`._ply_header`'s; the binary
writer (colour and ``label`` per face), :func:`write_ply` and its block-by-block twin
:func:`write_ply_stream`, is :mod:`._ply_writer`'s, re-exported here."""

from __future__ import annotations

import os
import struct
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterator

import numpy as np

from ..errors import MeshError
from ..mesh import check_indices, check_vertices, non_integer
from ._extent import CHUNK_BYTES, check_trailing, data_end
from ._ply_header import (PlyElement, byte_order, declared_elements, face_list_property, mesh_elements,
                          min_record_bytes, parse_ply_header, scalar_record, triangle_record)
from ._ply_writer import BLOCK_RECORDS, SIGNATURE, write_ply, write_ply_stream
from ._polygons import MAX_HEADER_BYTES, group_polygons, tokens_as_numbers, uniform_faces

__all__ = ["SIGNATURE", "BinaryPly", "declared_counts", "ply_face_count", "read_face_labels", "read_ply",
           "write_ply", "write_ply_stream"]

#: struct's byte order character per numpy byte order (``|`` for one-byte types).
_STRUCT_ORDER = {"<": "<", ">": ">", "=": "=", "|": "<"}


def ply_face_count(path: str | os.PathLike) -> int | None:
    """The ``element face`` count of a PLY file's header, read as :func:`read_ply` reads it.

    Returns None when the file cannot be read, is not a PLY file, its header is malformed, or it
    declares no face element.
    """
    try:
        with open(path, "rb") as handle:
            head = handle.read(MAX_HEADER_BYTES)
        _, elements, _ = parse_ply_header(head, str(path))
    except (OSError, MeshError):
        return None
    by_name = {e.name: e for e in elements}
    return by_name["face"].count if "face" in by_name else None


def declared_counts(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[int, int, int]:
    """``(vertices, faces, minimum file size)`` declared by a PLY header."""
    fmt, elements, body_start = parse_ply_header(head, name)
    by_name = {e.name: e for e in elements}
    n_vertices = by_name["vertex"].count if "vertex" in by_name else 0
    n_faces = by_name["face"].count if "face" in by_name else 0
    body = sum(min_record_bytes(e, fmt) * e.count for e in elements)
    return n_vertices, n_faces, body_start + body - (fmt == "ascii" and body > 0)


def read_ply(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[np.ndarray, list]:
    """Vertices and polygon blocks (see :mod:`._polygons`) of an ASCII or binary PLY file.

    Only the declared elements are read; after them only blank bytes may follow
    (:func:`._extent.check_trailing`).
    """
    fmt, elements, offset = parse_ply_header(head, name)
    mesh_elements(elements, name)
    declared = declared_elements(elements)
    if fmt == "ascii":
        end = data_end(handle, offset, sum(e.count for e in elements), name)
        check_trailing(handle, end, size, name, declared)
        handle.seek(offset)
        parsed = _read_ply_ascii(handle.read(end - offset), elements, name)
    else:
        order = byte_order(fmt)
        parsed, end = _read_ply_binary(handle, offset, size, elements, order, name)
        check_trailing(handle, end, size, name, declared)
    vertex = parsed["vertex"]
    vertices = np.empty((len(vertex["x"]), 3))
    for k, axis in enumerate("xyz"):
        vertices[:, k] = vertex[axis]
    return vertices, parsed["face"]


def _read_ply_ascii(body: bytes, elements: list[PlyElement], name: str) -> dict:
    text = body.decode("ascii", errors="replace")
    fast = _read_ply_ascii_fast(text, elements, name)
    if fast is not None:
        return fast
    lines = [line for line in text.splitlines() if line.strip()]
    needed = sum(e.count for e in elements)
    if needed > len(lines):
        raise MeshError(f"{name}: truncated file: header declares {needed} element lines, found {len(lines)}")
    out, start = {}, 0
    for element in elements:
        block = [line.split() for line in lines[start:start + element.count]]
        start += element.count
        if element.name == "vertex":
            cols = {p[0]: i for i, p in enumerate(element.properties)}
            if any(len(r) < len(element.properties) for r in block):
                raise MeshError(f"{name}: a PLY vertex line has fewer values than the header declares")
            table = np.array([[r[cols[a]] for a in "xyz"] for r in block], dtype=np.float64).reshape(-1, 3)
            out["vertex"] = {a: table[:, i].reshape(-1) for i, a in enumerate("xyz")}
        elif element.name == "face":
            if face_list_property(element, name) != 0:
                raise MeshError(f"{name}: PLY face lists must come first in the face element")
            counts = np.array([int(r[0]) for r in block], dtype=np.int64)
            bad = np.flatnonzero((counts < 0) | (np.array([len(r) for r in block], dtype=np.int64) < counts + 1))
            if len(bad):
                raise MeshError(f"{name}: truncated or malformed line of face {bad[0]}")
            out["face"] = group_polygons(counts, [r[1:c + 1] for r, c in zip(block, counts)])
    return out


def _read_ply_ascii_fast(text: str, elements: list[PlyElement], name: str) -> dict | None:
    """ASCII PLY whose faces all have one size, parsed by numpy in one pass (None otherwise)."""
    values = tokens_as_numbers(text)
    if values is None:
        return None
    out, position = {}, 0
    for element in elements:
        lists = [i for i, p in enumerate(element.properties) if p[2] is not None]
        if not lists:
            width = len(element.properties)
            if len(values) < position + width * element.count:
                return None
            table = values[position:position + width * element.count].reshape(element.count, width)
            position += width * element.count
            if element.name == "vertex":
                cols = {p[0]: i for i, p in enumerate(element.properties)}
                out["vertex"] = {a: table[:, cols[a]] for a in "xyz"}
        elif element.name == "face" and lists == [0] and element.properties[0][0] in ("vertex_indices", "vertex_index"):
            faces = uniform_faces(values, position, element.count, extra=len(element.properties) - 1)
            if faces is None:
                return None
            out["face"] = [(0, faces)]
            position += (faces.shape[1] + len(element.properties)) * element.count
        else:
            return None
    if position != len(values) or "vertex" not in out or "face" not in out:
        return None
    return out


def _read_ply_binary(handle: IO[bytes], offset: int, size: int, elements: list[PlyElement], order: str,
                     name: str) -> tuple[dict, int]:
    """The declared elements of a binary PLY body starting at byte ``offset`` of a file of ``size``
    bytes, and the offset where they end."""
    out = {}
    for element in elements:
        if element.name == "face":
            out["face"], offset = _read_binary_faces(handle, offset, size, element, order, name)
            continue
        dtype = scalar_record(element, order, name)
        n_bytes = dtype.itemsize * element.count
        if offset + n_bytes > size:
            raise MeshError(
                f"{name}: truncated file or wrong element count: {element.count} "
                f"{element.name} records need {n_bytes} bytes, {size - offset} remain"
            )
        out[element.name] = np.frombuffer(_read_at(handle, offset, n_bytes, name), dtype, element.count)
        offset += n_bytes
    return out, offset


def _read_binary_faces(handle: IO[bytes], offset: int, size: int, element: PlyElement, order: str,
                       name: str) -> tuple[list, int]:
    """Faces of a binary PLY and where they end: a fast path when every face has the same vertex count."""
    list_index = face_list_property(element, name)
    if list_index != 0:
        raise MeshError(f"{name}: PLY face lists must come first in the face element")
    _, index_type, count_type = element.properties[0]
    extra = [(p[0], order + p[1]) for p in element.properties[1:]]
    if any(p[2] is not None for p in element.properties[1:]):
        raise MeshError(f"{name}: PLY faces with several list properties are not supported")
    count_dtype, index_dtype = np.dtype(order + count_type), np.dtype(order + index_type)
    if count_dtype.kind == "f":
        raise MeshError(f"{name}: PLY face lists need an integer count type, not {count_dtype.name}")
    n = element.count
    if n == 0:
        return [], offset
    if offset + count_dtype.itemsize > size:
        raise MeshError(f"{name}: truncated file: no face data")
    c = int(np.frombuffer(_read_at(handle, offset, count_dtype.itemsize, name), count_dtype)[0])
    if 3 <= c <= 1 << 16:
        uniform = np.dtype([("n", count_dtype), ("i", index_dtype, (c,))] + extra)
        end = offset + uniform.itemsize * n
        if end <= size:
            table = np.frombuffer(_read_at(handle, offset, end - offset, name), uniform, n)
            if np.all(table["n"] == c):
                return [(0, _integer_indices(table["i"], name))], end
    extra_size = np.dtype(extra).itemsize if extra else 0
    return _read_binary_faces_mixed(handle, offset, size, n, count_dtype, index_dtype, extra_size, name)


def _read_binary_faces_mixed(handle: IO[bytes], offset: int, size: int, n: int, count_dtype: np.dtype,
                             index_dtype: np.dtype, extra_size: int, name: str) -> tuple[list, int]:
    """Variable-length faces (only files that mix polygon sizes take this path).

    Each record's offset depends on the previous count, so a first pass walks the count fields
    (:func:`_face_records`); numpy then gathers every index from the bytes of the records at once.
    """
    min_record = count_dtype.itemsize + 3 * index_dtype.itemsize + extra_size
    if offset + n * min_record > size:
        raise MeshError(f"{name}: truncated file or wrong element count: {n} faces cannot fit")
    starts, counts, end = _face_records(handle, offset, size, n, count_dtype, index_dtype.itemsize, extra_size, name)
    records = _read_at(handle, offset, end - offset, name)
    corner = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    position = np.repeat(starts - offset + count_dtype.itemsize, counts) + corner * index_dtype.itemsize
    indices = np.empty(len(position), dtype=index_dtype)
    for alignment in range(index_dtype.itemsize):  # the records put indices at any byte offset
        at = position % index_dtype.itemsize == alignment
        aligned = np.frombuffer(records, index_dtype, (len(records) - alignment) // index_dtype.itemsize, alignment)
        indices[at] = aligned[position[at] // index_dtype.itemsize]
    return group_polygons(counts, _integer_indices(indices, name, counts)), end


def _face_records(handle: IO[bytes], offset: int, size: int, n: int, count_dtype: np.dtype, index_size: int,
                  extra_size: int, name: str) -> tuple[np.ndarray, np.ndarray, int]:
    """File offsets and vertex counts of ``n`` variable-length face records from ``offset`` on, and
    where they end; the file is read ``CHUNK_BYTES`` at a time."""
    count = struct.Struct(_STRUCT_ORDER[count_dtype.byteorder] + count_dtype.char)
    starts, counts = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    data, base, position = b"", offset, offset
    for i in range(n):
        if position + count.size > base + len(data):
            data, base = _read_at(handle, position, CHUNK_BYTES, name, count.size), position
        c = count.unpack_from(data, position - base)[0]
        if c < 3:
            raise MeshError(f"{name}: face {i} has {c} vertices (a face needs at least 3; "
                            f"or a wrong element count)")
        starts[i], counts[i] = position, c
        position += count.size + c * index_size + extra_size
        if position > size:
            raise MeshError(f"{name}: truncated file: face {i} runs past the end")
    return starts, counts, position


def _read_at(handle: IO[bytes], offset: int, n_bytes: int, name: str, needed: int | None = None) -> bytes:
    """``n_bytes`` of the file from ``offset`` on, or fewer where the file ends but at least ``needed``
    (default: all)."""
    handle.seek(offset)
    data = handle.read(n_bytes)
    if len(data) < (n_bytes if needed is None else needed):
        raise MeshError(f"{name}: truncated file: it ends at byte {offset + len(data)}, inside the declared elements")
    return data


def _integer_indices(indices: np.ndarray, name: str, counts: np.ndarray | None = None,
                     first_face: int = 0) -> np.ndarray:
    """``indices`` as integers: stored integers as they are (no copy; :func:`._polygons.from_polygons`
    makes them int64), stored floats as int64, refusing those that are not integers (never truncated).

    ``indices`` holds one row per face, or, with ``counts`` (corners per face), all faces' indices in one row;
    the message numbers its first face ``first_face``.
    """
    bad = non_integer(indices).reshape(-1) if indices.dtype.kind == "f" else None
    if bad is not None and bad.any():
        first = int(np.argmax(bad))
        face = first_face + (first // indices.shape[1] if counts is None else
                             int(np.searchsorted(np.cumsum(counts), first, "right")))
        raise MeshError(f"{name}: face {face} has a vertex index that is not an integer "
                        f"({float(indices.reshape(-1)[first])!r})")
    return indices if bad is None else indices.astype(np.int64)


def read_face_labels(path: str | os.PathLike) -> np.ndarray | None:
    """The ``label`` property of every face of a binary PLY file of triangles, as :func:`write_ply`
    writes it (the output of ``multinmf segment``).

    Returns
    -------
    (m,) int64 array or None
        One label per face of the file, in the file's order; None when its faces have no ``label``.

    Raises
    ------
    MeshError
        The file cannot be read, is ASCII PLY, its faces are not all triangles, or a label is
        not an integer.
    """
    name = str(path)
    with _reading(path) as handle:
        fmt, elements, offset = parse_ply_header(handle.read(MAX_HEADER_BYTES), name)
        faces = next((e for e in elements if e.name == "face"), None)
        if faces is None or "label" not in [p[0] for p in faces.properties]:
            return None
        if fmt == "ascii":
            raise MeshError(f"{name}: face labels are read from binary PLY files only "
                            "(as 'multinmf segment' writes them)")
        order = byte_order(fmt)
        offset += sum(scalar_record(e, order, name).itemsize * e.count for e in elements[:elements.index(faces)])
        records = triangle_record(faces, order, name)
        table = np.frombuffer(_read_at(handle, offset, records.itemsize * faces.count, name), records, faces.count)
    if np.any(table["n"] != 3):
        raise MeshError(f"{name}: face {int(np.argmax(table['n'] != 3))} is not a triangle; "
                        "face labels are read from PLY files of triangles only")
    labels = table["label"]
    if labels.dtype.kind == "f" and non_integer(labels).any():
        raise MeshError(f"{name}: the label of face {int(np.argmax(non_integer(labels)))} is not an integer")
    return labels.astype(np.int64)


@contextmanager
def _reading(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """``path`` opened for binary reading; an OSError in the block becomes a MeshError naming the file."""
    try:
        with open(path, "rb") as handle:
            yield handle
    except OSError as err:
        raise MeshError(f"{path}: cannot read file ({err.strerror or err})") from None


@dataclass(frozen=True)
class BinaryPly:
    """A binary PLY file of triangles, read a block of faces at a time: memory follows the block, not
    the file (files are read, never memory-mapped, so that no page of them stays resident).

    Attributes
    ----------
    path : Path
    n_vertices, n_faces : int
        As the header declares them.
    """

    path: Path
    n_vertices: int
    n_faces: int
    _vertex_offset: int = field(repr=False)  # file offset of the first vertex record
    _vertex_record: np.dtype = field(repr=False)  # :func:`scalar_record`
    _face_offset: int = field(repr=False)
    _face_record: np.dtype = field(repr=False)  # :func:`triangle_record`

    @classmethod
    def open(cls, path: str | os.PathLike) -> BinaryPly:
        """Read the header of ``path``; nothing of its body.

        Raises
        ------
        MeshError
            The file cannot be read, is not a PLY file or is ASCII PLY, lacks vertices with x, y, z
            or faces, has records of varying size (a face list after other face properties, other
            list properties), or is shorter than its header declares.
        """
        name = str(path)
        with _reading(path) as handle:
            size = os.fstat(handle.fileno()).st_size
            fmt, elements, offset = parse_ply_header(handle.read(MAX_HEADER_BYTES), name)
        if fmt == "ascii":
            raise MeshError(f"{name}: out-of-core reading needs binary PLY, and this file is ASCII PLY")
        by_name = mesh_elements(elements, name)
        order = byte_order(fmt)
        layout = {}
        for element in elements:
            record = (triangle_record if element.name == "face" else scalar_record)(element, order, name)
            layout[element.name] = offset, record
            offset += record.itemsize * element.count
        if offset > size:
            raise MeshError(f"{name}: truncated file: the header declares {declared_elements(elements)}, which "
                            f"need {offset} bytes (as triangles), but the file has {size}")
        return cls(Path(path), by_name["vertex"].count, by_name["face"].count, *layout["vertex"], *layout["face"])

    def read_vertices(self) -> np.ndarray:
        """(n_vertices, 3) float64 positions, read ``BLOCK_RECORDS`` records at a time.

        Raises
        ------
        MeshError
            The file cannot be read or ends early, or a coordinate is NaN or infinite.
        """
        vertices = np.empty((self.n_vertices, 3))
        with _reading(self.path) as handle:
            for start in range(0, self.n_vertices, BLOCK_RECORDS):
                stop = min(start + BLOCK_RECORDS, self.n_vertices)
                table = self._records(handle, self._vertex_offset, self._vertex_record, start, stop)
                for k, axis in enumerate("xyz"):
                    vertices[start:stop, k] = table[axis]
        check_vertices(vertices, str(self.path))
        return vertices

    def faces(self, start: int, stop: int) -> np.ndarray:
        """(stop - start, 3) int64 vertex indices of faces ``start`` to ``stop`` (excluded).

        Raises
        ------
        MeshError
            The file cannot be read or ends early, or one of these faces is not a triangle, has an
            index that is not an integer or not in ``[0, n_vertices)``; the message numbers the face
            in the file.
        """
        if not 0 <= start <= stop <= self.n_faces:
            raise ValueError(f"{self.path}: faces [{start}, {stop}) are not among its {self.n_faces}")
        name = str(self.path)
        with _reading(self.path) as handle:
            table = self._records(handle, self._face_offset, self._face_record, start, stop)
        not_triangle = table["n"] != 3
        if not_triangle.any():
            raise MeshError(f"{name}: face {start + int(np.argmax(not_triangle))} is not a triangle; "
                            "out-of-core reading needs triangle faces")
        faces = np.ascontiguousarray(_integer_indices(table["i"], name, first_face=start), dtype=np.int64)
        check_indices(faces, self.n_vertices, name, first_face=start)
        return faces

    def face_blocks(self, block_faces: int = BLOCK_RECORDS) -> Iterator[tuple[int, np.ndarray]]:
        """``(start, faces(start, start + block_faces))`` over the whole file, in order (the last block
        may be shorter)."""
        if block_faces < 1:
            raise ValueError(f"block_faces must be positive, got {block_faces}")
        for start in range(0, self.n_faces, block_faces):
            yield start, self.faces(start, min(start + block_faces, self.n_faces))

    def _records(self, handle: IO[bytes], offset: int, record: np.dtype, start: int, stop: int) -> np.ndarray:
        """Records ``start`` to ``stop`` of the element whose first record is at byte ``offset``."""
        data = _read_at(handle, offset + start * record.itemsize, (stop - start) * record.itemsize, str(self.path))
        return np.frombuffer(data, record, stop - start)
