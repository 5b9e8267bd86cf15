"""PLY files: the header parser, the ASCII and binary readers, and the binary writer (colour and
``label`` per face)."""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from typing import IO

import numpy as np

from ..errors import MeshError
from ..fileio import atomic_open
from ..mesh import non_integer
from ._extent import CHUNK_BYTES, check_trailing, data_end
from ._polygons import MAX_HEADER_BYTES, group_polygons, tokens_as_numbers, uniform_faces
from ._writing import MARKER, fits_float32

#: struct's byte order character per numpy byte order (``|`` for one-byte types).
_STRUCT_ORDER = {"<": "<", ">": ">", "=": "=", "|": "<"}

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list[tuple[str, str, str | None]]  # (name, value type, list count type or None)


def _ply_type(token: str, name: str) -> str:
    try:
        return _PLY_TYPES[token]
    except KeyError:
        raise MeshError(f"{name}: unknown PLY property type {token!r}") from None


def _parse_ply_header(data: bytes, name: str) -> tuple[str, list[_PlyElement], int]:
    end = data.find(b"end_header", 0, MAX_HEADER_BYTES)
    if not data.startswith(b"ply") or end < 0:
        raise MeshError(f"{name}: not a PLY file (missing 'ply' magic or 'end_header')")
    newline = data.find(b"\n", end)
    if newline < 0:
        raise MeshError(f"{name}: truncated file: nothing after 'end_header'")
    body_start = newline + 1
    fmt, elements = None, []
    for raw in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        tokens = raw.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        try:
            if tokens[0] == "format":
                fmt = tokens[1]
            elif tokens[0] == "element":
                elements.append(_PlyElement(tokens[1], int(tokens[2]), []))
            elif tokens[0] == "property" and elements:
                if tokens[1] == "list":
                    elements[-1].properties.append(
                        (tokens[4], _ply_type(tokens[3], name), _ply_type(tokens[2], name)))
                else:
                    elements[-1].properties.append((tokens[2], _ply_type(tokens[1], name), None))
        except MeshError:
            raise
        except (IndexError, ValueError):
            raise MeshError(f"{name}: malformed PLY header line {raw.strip()[:60]!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshError(f"{name}: unknown PLY format {fmt!r}")
    if any(e.count < 0 for e in elements):
        raise MeshError(f"{name}: negative element count in the PLY header")
    return fmt, elements, body_start


def ply_face_count(path: str | os.PathLike) -> int | None:
    """The ``element face`` count of a PLY file's header, read as :func:`read_ply` reads it.

    Returns None when the file cannot be read, is not a PLY file, its header is malformed, or it
    declares no face element.
    """
    try:
        with open(path, "rb") as handle:
            head = handle.read(MAX_HEADER_BYTES)
        _, elements, _ = _parse_ply_header(head, str(path))
    except (OSError, MeshError):
        return None
    by_name = {e.name: e for e in elements}
    return by_name["face"].count if "face" in by_name else None


def declared_counts(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[int, int, int]:
    """``(vertices, faces, minimum file size)`` declared by a PLY header."""
    fmt, elements, body_start = _parse_ply_header(head, name)
    by_name = {e.name: e for e in elements}
    n_vertices = by_name["vertex"].count if "vertex" in by_name else 0
    n_faces = by_name["face"].count if "face" in by_name else 0
    body = sum(_min_record_bytes(e, fmt) * e.count for e in elements)
    return n_vertices, n_faces, body_start + body - (fmt == "ascii" and body > 0)


def _min_record_bytes(element: _PlyElement, fmt: str) -> int:
    """Fewest bytes one record of ``element`` can take."""
    total = 0
    for prop, value_type, count_type in element.properties:
        is_face_list = element.name == "face" and prop in ("vertex_indices", "vertex_index")
        if fmt == "ascii":
            total += 8 if is_face_list else 2  # "3 0 0 0 " or "0 "
        elif count_type is None:
            total += np.dtype(value_type).itemsize
        else:
            total += np.dtype(count_type).itemsize + (3 * np.dtype(value_type).itemsize if is_face_list else 0)
    return total


def read_ply(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[np.ndarray, list]:
    """Vertices and polygon blocks (see :mod:`._polygons`) of an ASCII or binary PLY file.

    Only the declared elements are read; after them only blank bytes may follow
    (:func:`._extent.check_trailing`).
    """
    fmt, elements, offset = _parse_ply_header(head, name)
    by_name = {e.name: e for e in elements}
    if "vertex" not in by_name:
        raise MeshError(f"{name}: PLY file has no vertex element")
    if not {"x", "y", "z"} <= {p[0] for p in by_name["vertex"].properties}:
        raise MeshError(f"{name}: PLY vertices lack x, y, z")
    if "face" not in by_name or by_name["face"].count == 0:
        if "tristrips" in by_name:
            raise MeshError(f"{name}: PLY triangle strips are not supported; store faces instead")
        raise MeshError(f"{name}: the file has no faces (a point cloud?)")
    declared = " and ".join(f"{e.count} {e.name}" for e in elements) + " elements"
    if fmt == "ascii":
        end = data_end(handle, offset, sum(e.count for e in elements), name)
        check_trailing(handle, end, size, name, declared)
        handle.seek(offset)
        parsed = _read_ply_ascii(handle.read(end - offset), elements, name)
    else:
        order = "<" if fmt.endswith("little_endian") else ">"
        parsed, end = _read_ply_binary(handle, offset, size, elements, order, name)
        check_trailing(handle, end, size, name, declared)
    vertex = parsed["vertex"]
    vertices = np.empty((len(vertex["x"]), 3))
    for k, axis in enumerate("xyz"):
        vertices[:, k] = vertex[axis]
    return vertices, parsed["face"]


def _face_list_property(element: _PlyElement, name: str) -> int:
    for i, (prop, _, count_type) in enumerate(element.properties):
        if count_type is not None and prop in ("vertex_indices", "vertex_index"):
            return i
    raise MeshError(f"{name}: PLY faces lack a 'vertex_indices' list")


def _read_ply_ascii(body: bytes, elements: list[_PlyElement], name: str) -> dict:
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
            if _face_list_property(element, name) != 0:
                raise MeshError(f"{name}: PLY face lists must come first in the face element")
            counts = np.array([int(r[0]) for r in block], dtype=np.int64)
            bad = np.flatnonzero((counts < 0) | (np.array([len(r) for r in block], dtype=np.int64) < counts + 1))
            if len(bad):
                raise MeshError(f"{name}: truncated or malformed line of face {bad[0]}")
            out["face"] = group_polygons(counts, [r[1:c + 1] for r, c in zip(block, counts)])
    return out


def _read_ply_ascii_fast(text: str, elements: list[_PlyElement], name: str) -> dict | None:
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


def _read_ply_binary(handle: IO[bytes], offset: int, size: int, elements: list[_PlyElement], order: str,
                     name: str) -> tuple[dict, int]:
    """The declared elements of a binary PLY body starting at byte ``offset`` of a file of ``size``
    bytes, and the offset where they end."""
    out = {}
    for element in elements:
        if element.name == "face":
            out["face"], offset = _read_binary_faces(handle, offset, size, element, order, name)
            continue
        if any(p[2] is not None for p in element.properties):
            raise MeshError(f"{name}: PLY element {element.name!r} has list properties; not supported")
        dtype = np.dtype([(p[0], order + p[1]) for p in element.properties])
        n_bytes = dtype.itemsize * element.count
        if offset + n_bytes > size:
            raise MeshError(
                f"{name}: truncated file or wrong element count: {element.count} "
                f"{element.name} records need {n_bytes} bytes, {size - offset} remain"
            )
        out[element.name] = np.frombuffer(_read_at(handle, offset, n_bytes, name), dtype, element.count)
        offset += n_bytes
    return out, offset


def _read_binary_faces(handle: IO[bytes], offset: int, size: int, element: _PlyElement, order: str,
                       name: str) -> tuple[list, int]:
    """Faces of a binary PLY and where they end: a fast path when every face has the same vertex count."""
    list_index = _face_list_property(element, name)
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


def _integer_indices(indices: np.ndarray, name: str, counts: np.ndarray | None = None) -> np.ndarray:
    """``indices`` as integers: stored integers as they are (no copy; :func:`._polygons.from_polygons`
    makes them int64), stored floats as int64, refusing those that are not integers (never truncated).

    ``indices`` holds one row per face, or, with ``counts`` (corners per face), all faces' indices in one row.
    """
    bad = non_integer(indices).reshape(-1) if indices.dtype.kind == "f" else None
    if bad is not None and bad.any():
        first = int(np.argmax(bad))
        face = first // indices.shape[1] if counts is None else int(np.searchsorted(np.cumsum(counts), first, "right"))
        raise MeshError(f"{name}: face {face} has a vertex index that is not an integer "
                        f"({float(indices.reshape(-1)[first])!r})")
    return indices if bad is None else indices.astype(np.int64)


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
    kind, dtype = ("float", "<f4") if fits_float32(vertices) else ("double", "<f8")
    fields = [("n", "u1"), ("v", "<i4", (3,))]
    properties = "property list uchar int vertex_indices\n"
    if colors is not None:
        fields.append(("rgb", "u1", (3,)))
        properties += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    if labels is not None:
        fields.append(("label", "<i4"))
        properties += "property int label\n"
    header = SIGNATURE.decode("ascii") + (
        f"element vertex {len(vertices)}\nproperty {kind} x\nproperty {kind} y\nproperty {kind} z\n"
        f"element face {len(faces)}\n{properties}end_header\n"
    )
    table = np.empty(len(faces), dtype=np.dtype(fields))
    table["n"], table["v"] = 3, faces
    if colors is not None:
        table["rgb"] = colors
    if labels is not None:
        table["label"] = labels
    with atomic_open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(vertices.astype(dtype).tobytes())
        handle.write(table.tobytes())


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
    try:
        with open(path, "rb") as handle:
            fmt, elements, offset = _parse_ply_header(handle.read(MAX_HEADER_BYTES), name)
            faces = next((e for e in elements if e.name == "face"), None)
            if faces is None or "label" not in [p[0] for p in faces.properties]:
                return None
            if fmt == "ascii":
                raise MeshError(f"{name}: face labels are read from binary PLY files only "
                                "(as 'multinmf segment' writes them)")
            order = "<" if fmt.endswith("little_endian") else ">"
            offset += sum(_scalar_record(e, order, name).itemsize * e.count for e in elements[:elements.index(faces)])
            records = _triangle_record(faces, order, name)
            table = np.frombuffer(_read_at(handle, offset, records.itemsize * faces.count, name), records, faces.count)
    except OSError as err:
        raise MeshError(f"{name}: cannot read file ({err.strerror or err})") from None
    if np.any(table["n"] != 3):
        raise MeshError(f"{name}: face {int(np.argmax(table['n'] != 3))} is not a triangle; "
                        "face labels are read from PLY files of triangles only")
    labels = table["label"]
    if labels.dtype.kind == "f" and non_integer(labels).any():
        raise MeshError(f"{name}: the label of face {int(np.argmax(non_integer(labels)))} is not an integer")
    return labels.astype(np.int64)


def _scalar_record(element: _PlyElement, order: str, name: str) -> np.dtype:
    """The record of a binary PLY element without list properties."""
    if any(p[2] is not None for p in element.properties):
        raise MeshError(f"{name}: PLY element {element.name!r} has list properties; not supported")
    return np.dtype([(p[0], order + p[1]) for p in element.properties])


def _triangle_record(faces: _PlyElement, order: str, name: str) -> np.dtype:
    """The record of a binary PLY face element whose faces are triangles: ``n``, ``i`` (3,), then
    the face's scalar properties by name."""
    (_, index_type, count_type), rest = faces.properties[0], faces.properties[1:]
    if _face_list_property(faces, name) != 0 or any(p[2] is not None for p in rest):
        raise MeshError(f"{name}: PLY face lists must come first in the face element, and only one")
    return np.dtype([("n", order + count_type), ("i", order + index_type, (3,))] + [(p[0], order + p[1]) for p in rest])
