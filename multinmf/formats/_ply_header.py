"""The PLY header: its elements and their properties, the elements a mesh needs, and the numpy
records of binary elements whose records all have one size. Used by the readers of :mod:`.ply`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import MeshError
from ._polygons import MAX_HEADER_BYTES

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class PlyElement:
    """One ``element`` of a PLY header and its properties, in the header's order."""

    name: str
    count: int
    properties: list[tuple[str, str, str | None]]  # (name, value type, list count type or None)


def _ply_type(token: str, name: str) -> str:
    try:
        return _PLY_TYPES[token]
    except KeyError:
        raise MeshError(f"{name}: unknown PLY property type {token!r}") from None


def parse_ply_header(data: bytes, name: str) -> tuple[str, list[PlyElement], int]:
    """``(format, elements, offset of the body)`` of the PLY header at the start of ``data``."""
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
                elements.append(PlyElement(tokens[1], int(tokens[2]), []))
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


def min_record_bytes(element: PlyElement, fmt: str) -> int:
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


def mesh_elements(elements: list[PlyElement], name: str) -> dict[str, PlyElement]:
    """The elements by name, refusing a file without vertices with x, y, z or without faces."""
    by_name = {e.name: e for e in elements}
    if "vertex" not in by_name:
        raise MeshError(f"{name}: PLY file has no vertex element")
    if not {"x", "y", "z"} <= {p[0] for p in by_name["vertex"].properties}:
        raise MeshError(f"{name}: PLY vertices lack x, y, z")
    if "face" not in by_name or by_name["face"].count == 0:
        if "tristrips" in by_name:
            raise MeshError(f"{name}: PLY triangle strips are not supported; store faces instead")
        raise MeshError(f"{name}: the file has no faces (a point cloud?)")
    return by_name


def declared_elements(elements: list[PlyElement]) -> str:
    """What a header declares, for messages: ``"8 vertex and 12 face elements"``."""
    return " and ".join(f"{e.count} {e.name}" for e in elements) + " elements"


def face_list_property(element: PlyElement, name: str) -> int:
    """Position of the ``vertex_indices`` list among the properties of the face element."""
    for i, (prop, _, count_type) in enumerate(element.properties):
        if count_type is not None and prop in ("vertex_indices", "vertex_index"):
            return i
    raise MeshError(f"{name}: PLY faces lack a 'vertex_indices' list")


def byte_order(fmt: str) -> str:
    """numpy's byte order character of a binary PLY format."""
    return "<" if fmt.endswith("little_endian") else ">"


def scalar_record(element: PlyElement, order: str, name: str) -> np.dtype:
    """The record of a binary PLY element without list properties."""
    if any(p[2] is not None for p in element.properties):
        raise MeshError(f"{name}: PLY element {element.name!r} has list properties; not supported")
    return np.dtype([(p[0], order + p[1]) for p in element.properties])


def triangle_record(faces: PlyElement, order: str, name: str) -> np.dtype:
    """The record of a binary PLY face element whose faces are triangles: ``n``, ``i`` (3,), then
    the face's scalar properties by name."""
    (_, index_type, count_type), rest = faces.properties[0], faces.properties[1:]
    if face_list_property(faces, name) != 0 or any(p[2] is not None for p in rest):
        raise MeshError(f"{name}: PLY face lists must come first in the face element, and only one")
    return np.dtype([("n", order + count_type), ("i", order + index_type, (3,))] + [(p[0], order + p[1]) for p in rest])
