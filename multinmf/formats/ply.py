"""PLY files: the header parser, the ASCII and binary readers, and the labelled binary writer."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from ..colors import label_colors
from ..errors import MeshError
from ..fileio import atomic_open
from ..mesh import Mesh
from ._polygons import MAX_HEADER_BYTES, group_polygons, tokens_as_numbers, uniform_faces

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


def read_ply(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    """Vertices and polygon blocks (see :mod:`._polygons`) of the bytes of an ASCII or binary PLY file."""
    name = str(path)
    fmt, elements, offset = _parse_ply_header(data, name)
    by_name = {e.name: e for e in elements}
    if "vertex" not in by_name:
        raise MeshError(f"{name}: PLY file has no vertex element")
    if not {"x", "y", "z"} <= {p[0] for p in by_name["vertex"].properties}:
        raise MeshError(f"{name}: PLY vertices lack x, y, z")
    if "face" not in by_name or by_name["face"].count == 0:
        if "tristrips" in by_name:
            raise MeshError(f"{name}: PLY triangle strips are not supported; store faces instead")
        raise MeshError(f"{name}: the file has no faces (a point cloud?)")
    if fmt == "ascii":
        parsed = _read_ply_ascii(data[offset:], elements, name)
    else:
        parsed = _read_ply_binary(data, offset, elements, "<" if fmt.endswith("little_endian") else ">", name)
    vertices = np.stack([np.asarray(parsed["vertex"][axis]) for axis in "xyz"], axis=1).astype(np.float64)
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
    if needed < len(lines):
        raise MeshError(
            f"{name}: wrong element count: header declares {needed} element lines, found {len(lines)}"
        )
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


def _read_ply_binary(data: bytes, offset: int, elements: list[_PlyElement], order: str, name: str) -> dict:
    out = {}
    for element in elements:
        if element.name == "face":
            out["face"], offset = _read_binary_faces(data, offset, element, order, name)
            continue
        if any(p[2] is not None for p in element.properties):
            raise MeshError(f"{name}: PLY element {element.name!r} has list properties; not supported")
        dtype = np.dtype([(p[0], order + p[1]) for p in element.properties])
        size = dtype.itemsize * element.count
        if offset + size > len(data):
            raise MeshError(
                f"{name}: truncated file or wrong element count: {element.count} "
                f"{element.name} records need {size} bytes, {len(data) - offset} remain"
            )
        out[element.name] = np.frombuffer(data, dtype, element.count, offset)
        offset += size
    trailing = len(data) - offset
    if trailing > 0 and data[offset:].strip(b" \t\r\n\0"):
        raise MeshError(
            f"{name}: wrong element count: {trailing} bytes follow the last element the header declares"
        )
    return out


def _read_binary_faces(data: bytes, offset: int, element: _PlyElement, order: str, name: str):
    """Faces of a binary PLY: a fast path when every face has the same vertex count."""
    list_index = _face_list_property(element, name)
    if list_index != 0:
        raise MeshError(f"{name}: PLY face lists must come first in the face element")
    _, index_type, count_type = element.properties[0]
    extra = [(p[0], order + p[1]) for p in element.properties[1:]]
    if any(p[2] is not None for p in element.properties[1:]):
        raise MeshError(f"{name}: PLY faces with several list properties are not supported")
    count_dtype, index_dtype = np.dtype(order + count_type), np.dtype(order + index_type)
    n = element.count
    if n == 0:
        return [], offset
    if offset + count_dtype.itemsize > len(data):
        raise MeshError(f"{name}: truncated file: no face data")
    c = int(np.frombuffer(data, count_dtype, 1, offset)[0])
    if 3 <= c <= 1 << 16:
        uniform = np.dtype([("n", count_dtype), ("i", index_dtype, (c,))] + extra)
        end = offset + uniform.itemsize * n
        if end <= len(data):
            table = np.frombuffer(data, uniform, n, offset)
            if np.all(table["n"] == c):
                return [(0, table["i"].astype(np.int64))], end
    return _read_binary_faces_mixed(data, offset, n, count_dtype, index_dtype, extra, name)


def _read_binary_faces_mixed(data, offset, n, count_dtype, index_dtype, extra, name):
    """Variable-length faces: each record's offset depends on the previous count, so this
    walks the records; only files that mix polygon sizes take this path."""
    extra_size = np.dtype(extra).itemsize if extra else 0
    min_record = count_dtype.itemsize + 3 * index_dtype.itemsize + extra_size
    if offset + n * min_record > len(data):
        raise MeshError(f"{name}: truncated file or wrong element count: {n} faces cannot fit")
    counts = np.empty(n, np.int64)
    rows = []
    for i in range(n):
        c = int(np.frombuffer(data, count_dtype, 1, offset)[0])
        offset += count_dtype.itemsize
        if c < 3:
            raise MeshError(f"{name}: face {i} has {c} vertices (a face needs at least 3; "
                            f"or a wrong element count)")
        if offset + c * index_dtype.itemsize + extra_size > len(data):
            raise MeshError(f"{name}: truncated file: face {i} runs past the end")
        rows.append(np.frombuffer(data, index_dtype, c, offset))
        counts[i] = c
        offset += c * index_dtype.itemsize + extra_size
    return group_polygons(counts, rows), offset


def write_labelled_ply(path: str | os.PathLike, mesh: Mesh, labels: np.ndarray) -> None:
    """Binary PLY of the (triangulated) mesh, coloured by label.

    Each face carries ``red green blue`` (uchar) and ``label`` (int) properties; triangles from
    one source polygon share its label. MeshLab shows the face colours directly.

    Parameters
    ----------
    mesh : Mesh
    labels : (n_source_faces,) int array
        Label per source face.
    """
    triangle_labels = np.asarray(labels, dtype=np.int64)[mesh.face_origin]
    colors = label_colors(int(triangle_labels.max()) + 1)[triangle_labels]
    write_ply(path, mesh.vertices, mesh.faces, colors, triangle_labels)


def write_ply(path, vertices, faces, colors, labels) -> None:
    """Binary little-endian PLY of a triangle mesh with a colour and a label per face.

    Parameters
    ----------
    path : str or path-like
        Written atomically (:func:`multinmf.fileio.atomic_open`).
    vertices : (n, 3) float array
        Stored as float32.
    faces : (m, 3) int array
    colors : (m, 3) uint8 array
        ``red green blue`` per face.
    labels : (m,) int array
        ``label`` per face.
    """
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by multinmf\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int label\n"
        "end_header\n"
    )
    face_dtype = np.dtype([("n", "u1"), ("v", "<i4", (3,)), ("rgb", "u1", (3,)), ("label", "<i4")])
    table = np.empty(len(faces), dtype=face_dtype)
    table["n"], table["v"], table["rgb"], table["label"] = 3, faces, colors, labels
    with atomic_open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(np.asarray(vertices, dtype="<f4").tobytes())
        handle.write(table.tobytes())
