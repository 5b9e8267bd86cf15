"""Mesh input: load files in their own face order, validate arrays, per-face geometry.

Every later stage works on triangles. A file may hold polygons; they are fan-triangulated and
``Mesh.face_origin`` remembers which file face each triangle came from, so that labels can be
written back one per face of the file, in the file's order.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import fast_simplification
import numpy as np

from .errors import MeshError

#: File extensions read by multinmf's own readers (face order preserved exactly).
NATIVE_EXTENSIONS = (".off", ".ply", ".obj")
#: Further extensions handed to trimesh (triangle-only formats or scenes).
TRIMESH_EXTENSIONS = (".stl", ".glb", ".gltf")
MESH_EXTENSIONS = NATIVE_EXTENSIONS + TRIMESH_EXTENSIONS

_MAX_HEADER_BYTES = 1 << 16


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh plus the map back to the faces of its source.

    Parameters
    ----------
    vertices : (n, 3) float64 array
        Vertex positions (any length unit; results are scale invariant).
    faces : (m, 3) int64 array
        Triangles as vertex indices.
    face_origin : (m,) int64 array
        Index of the source face each triangle comes from (``arange(m)`` for a triangle mesh).
    n_source_faces : int
        Number of faces in the source (file faces; equals ``m`` for triangle input).
    name : str
        Where the mesh came from, used in messages.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_origin: np.ndarray
    n_source_faces: int
    name: str = "<array>"

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @cached_property
    def _face_corners(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        V, F = self.vertices, self.faces
        return V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]

    @cached_property
    def _cross(self) -> np.ndarray:
        a, b, c = self._face_corners
        return np.cross(b - a, c - a)

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(m,) float64 triangle areas (length unit squared)."""
        return 0.5 * np.linalg.norm(self._cross, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(m, 3) float64 unit normals; zero for degenerate (zero-area) triangles."""
        norm = 2.0 * self.face_areas
        safe = np.where(norm > 0, norm, 1.0)
        return np.where(norm[:, None] > 0, self._cross / safe[:, None], 0.0)

    @cached_property
    def face_centroids(self) -> np.ndarray:
        """(m, 3) float64 triangle centroids."""
        a, b, c = self._face_corners
        return (a + b + c) / 3.0

    @cached_property
    def welded_faces(self) -> np.ndarray:
        """(m, 3) int64 faces with vertices at identical positions merged.

        Connectivity (dual graph, components) is computed on these, so that triangle soups such
        as STL files or meshes with duplicated vertices are still connected surfaces.
        """
        V = self.vertices
        order = np.lexsort(V.T[::-1])
        sorted_v = V[order]
        new_group = np.ones(len(V), dtype=bool)
        new_group[1:] = np.any(sorted_v[1:] != sorted_v[:-1], axis=1)
        first_of_group = order[new_group]
        representative = np.empty(len(V), dtype=np.int64)
        representative[order] = first_of_group[np.cumsum(new_group) - 1]
        return representative[self.faces]

    def to_source(self, per_triangle: np.ndarray) -> np.ndarray:
        """Map per-triangle values to per-source-face values.

        A source polygon takes the value of its largest triangle.

        Parameters
        ----------
        per_triangle : (m, ...) array
            One value (or row of values) per triangle.

        Returns
        -------
        (n_source_faces, ...) array
        """
        if self.n_source_faces == self.n_faces:
            return per_triangle
        order = np.lexsort((-self.face_areas, self.face_origin))
        first = np.ones(len(order), dtype=bool)
        first[1:] = self.face_origin[order][1:] != self.face_origin[order][:-1]
        chosen = order[first]
        out = np.empty((self.n_source_faces,) + per_triangle.shape[1:], per_triangle.dtype)
        out[self.face_origin[chosen]] = per_triangle[chosen]
        return out

    def to_trimesh(self) -> Any:
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def from_arrays(vertices: Any, faces: Any, name: str = "<array>") -> Mesh:
    """Validate ``(V, F)`` arrays and wrap them as a :class:`Mesh`.

    Parameters
    ----------
    vertices : (n, 3) array_like of float
    faces : (m, 3) array_like of int
    name : str
        Used in error messages.

    Raises
    ------
    MeshError
        Wrong shapes, non-finite coordinates, indices out of range, no faces, or only
        degenerate faces.
    """
    V = np.asarray(vertices)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"{name}: vertices must have shape (n, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise MeshError(f"{name}: faces must have shape (m, 3) (triangles), got {F.shape}")
    if len(F) == 0:
        raise MeshError(f"{name}: the mesh has no faces")
    if not np.issubdtype(F.dtype, np.integer):
        if not np.issubdtype(F.dtype, np.floating) or np.any(F != np.round(F)):
            raise MeshError(f"{name}: face indices must be integers")
    V = V.astype(np.float64, copy=False)
    F = F.astype(np.int64, copy=False)
    _check_vertices_and_indices(V, F, name)
    mesh = Mesh(V, F, np.arange(len(F), dtype=np.int64), len(F), name)
    if not np.any(mesh.face_areas > 0):
        raise MeshError(f"{name}: all {len(F)} faces are degenerate (zero area)")
    return mesh


def _check_vertices_and_indices(V: np.ndarray, F: np.ndarray, name: str) -> None:
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        raise MeshError(f"{name}: {int(bad.sum())} vertices have NaN or infinite coordinates")
    if F.min() < 0 or F.max() >= len(V):
        raise MeshError(
            f"{name}: face indices out of range (indices {F.min()}..{F.max()}, "
            f"but the mesh has {len(V)} vertices)"
        )


def as_mesh(mesh_or_vertices: Any, faces: Any = None) -> Mesh:
    """Accept a :class:`Mesh`, a ``trimesh.Trimesh``, ``(V, F)`` arrays or a file path.

    Returns
    -------
    Mesh
    """
    if isinstance(mesh_or_vertices, Mesh):
        return mesh_or_vertices
    if isinstance(mesh_or_vertices, (str, os.PathLike)):
        return load_mesh(mesh_or_vertices)
    if faces is None:
        if hasattr(mesh_or_vertices, "vertices") and hasattr(mesh_or_vertices, "faces"):
            return from_arrays(mesh_or_vertices.vertices, mesh_or_vertices.faces, "<trimesh>")
        raise MeshError("pass a Mesh, a trimesh.Trimesh, a file path, or vertices and faces")
    return from_arrays(mesh_or_vertices, faces)


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read a mesh file, keeping the file's face order.

    OFF, PLY (ASCII and binary) and OBJ are read by multinmf's own readers; polygons are
    fan-triangulated and mapped back through ``face_origin``. STL, GLB and glTF go through
    trimesh (their faces are triangles already).

    Parameters
    ----------
    path : str or path-like

    Raises
    ------
    MeshError
        One message naming the file and the problem.
    """
    path = Path(path)
    name = str(path)
    if not path.exists():
        raise MeshError(f"{name}: no such file")
    if path.is_dir():
        raise MeshError(f"{name}: is a directory, not a mesh file")
    suffix = path.suffix.lower()
    if suffix not in MESH_EXTENSIONS:
        known = ", ".join(MESH_EXTENSIONS)
        raise MeshError(f"{name}: unknown mesh format {suffix or '(no extension)'!r} (known: {known})")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise MeshError(f"{name}: cannot read file ({err.strerror or err})") from None
    if not data.strip():
        raise MeshError(f"{name}: the file is empty")
    reader = {".off": _read_off, ".ply": _read_ply, ".obj": _read_obj}.get(suffix, _read_trimesh)
    try:
        vertices, polygons = reader(data, path)
    except MeshError:
        raise
    except (ValueError, IndexError, TypeError, UnicodeDecodeError, OverflowError) as err:
        raise MeshError(f"{name}: corrupt {suffix[1:].upper()} file ({err})") from None
    return _from_polygons(vertices, polygons, name)


def _from_polygons(vertices: np.ndarray, polygons: list[np.ndarray], name: str) -> Mesh:
    """Fan-triangulate ``polygons``: ``(first face index, (b, c) int block)`` pairs in file order."""
    n_source = sum(len(block) for _, block in polygons)
    if n_source == 0:
        raise MeshError(f"{name}: the file has no faces (a point cloud?)")
    triangles, origin = [], []
    for first_face, block in polygons:
        c = block.shape[1]
        if c < 3:
            raise MeshError(f"{name}: a face has fewer than 3 vertices")
        ids = first_face + np.arange(len(block), dtype=np.int64)
        for corner in range(1, c - 1):
            triangles.append(block[:, [0, corner, corner + 1]])
            origin.append(ids)
    F = np.concatenate(triangles).astype(np.int64)
    face_origin = np.concatenate(origin)
    order = np.argsort(face_origin, kind="stable")
    V = np.asarray(vertices, dtype=np.float64)
    if len(V) == 0:
        raise MeshError(f"{name}: the file has faces but no vertices")
    _check_vertices_and_indices(V, F, name)
    mesh = Mesh(V, F[order], face_origin[order], n_source, name)
    if not np.any(mesh.face_areas > 0):
        raise MeshError(f"{name}: all {n_source} faces are degenerate (zero area)")
    return mesh


def _group_polygons(counts: np.ndarray, rows: list[np.ndarray]) -> list[tuple[int, np.ndarray]]:
    """Split variable-length faces into consecutive blocks of equal size.

    ``rows[i]`` holds the indices of face ``i``; returns ``(first face index, (b, c) block)``.
    """
    if len(counts) == 0:
        return []
    breaks = np.flatnonzero(np.diff(counts)) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [len(counts)]])
    return [(int(s), np.array(rows[s:e], dtype=np.int64).reshape(e - s, counts[s]))
            for s, e in zip(starts, ends)]


# ----------------------------------------------------------------------------- OFF


def _data_lines(text: str) -> list[str]:
    lines = (line.split("#", 1)[0].strip() for line in text.splitlines())
    return [line for line in lines if line]


def _read_off(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    name = str(path)
    if b"\0" in data[:_MAX_HEADER_BYTES] and not data.lstrip().startswith(b"OFF BINARY"):
        raise MeshError(f"{name}: not a text OFF file")
    lines = _data_lines(data.decode("ascii", errors="strict"))
    head = lines[0].split()
    keyword = head[0].upper()
    if not keyword.endswith("OFF"):
        raise MeshError(f"{name}: missing OFF header (first line is {lines[0][:40]!r})")
    if "BINARY" in (t.upper() for t in head[1:]):
        raise MeshError(f"{name}: binary OFF is not supported; convert it to PLY")
    counts_tokens = head[1:] if len(head) > 1 else lines[1].split()
    body = lines[1:] if len(head) > 1 else lines[2:]
    if len(counts_tokens) < 2:
        raise MeshError(f"{name}: OFF header lacks vertex and face counts")
    n_vertices, n_faces = int(counts_tokens[0]), int(counts_tokens[1])
    if n_vertices < 0 or n_faces < 0:
        raise MeshError(f"{name}: negative counts in the OFF header")
    if n_vertices + n_faces > len(body):
        raise MeshError(
            f"{name}: truncated file: header declares {n_vertices} vertices and {n_faces} faces "
            f"but only {len(body)} data lines follow"
        )
    vertices = _parse_vertex_lines(body[:n_vertices], name)
    face_rows = [line.split() for line in body[n_vertices:n_vertices + n_faces]]
    counts = np.array([int(row[0]) for row in face_rows], dtype=np.int64)
    if np.any(counts < 0) or any(len(row) < c + 1 for row, c in zip(face_rows, counts)):
        raise MeshError(f"{name}: truncated or malformed face line")
    rows = [row[1:c + 1] for row, c in zip(face_rows, counts)]
    return vertices, _group_polygons(counts, rows)


def _parse_vertex_lines(lines: list[str], name: str) -> np.ndarray:
    rows = [line.split()[:3] for line in lines]
    if any(len(r) < 3 for r in rows):
        raise MeshError(f"{name}: a vertex line has fewer than 3 coordinates")
    return np.array(rows, dtype=np.float64).reshape(len(rows), 3)


# ----------------------------------------------------------------------------- OBJ


def _read_obj(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    text = data.decode("utf-8", errors="replace")
    vertex_rows, face_rows, vertex_count_at_face = [], [], []
    for line in text.splitlines():
        if line.startswith("v "):
            vertex_rows.append(line.split()[1:4])
        elif line.startswith("f "):
            face_rows.append([int(tok.split("/", 1)[0]) for tok in line.split()[1:]])
            vertex_count_at_face.append(len(vertex_rows))
    if any(len(r) < 3 for r in vertex_rows):
        raise MeshError(f"{path}: a vertex line has fewer than 3 coordinates")
    vertices = np.array(vertex_rows, dtype=np.float64).reshape(len(vertex_rows), 3)
    counts = np.array([len(r) for r in face_rows], dtype=np.int64)
    rows = [
        [i - 1 if i > 0 else n_before + i for i in row]  # OBJ is 1-based; negatives are relative
        for row, n_before in zip(face_rows, vertex_count_at_face)
    ]
    return vertices, _group_polygons(counts, rows)


# ----------------------------------------------------------------------------- PLY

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


def _parse_ply_header(data: bytes, name: str) -> tuple[str, list[_PlyElement], int]:
    end = data.find(b"end_header", 0, _MAX_HEADER_BYTES)
    if not data.startswith(b"ply") or end < 0:
        raise MeshError(f"{name}: not a PLY file (missing 'ply' magic or 'end_header')")
    body_start = data.index(b"\n", end) + 1
    fmt, elements = None, []
    for raw in data[:end].decode("ascii").splitlines()[1:]:
        tokens = raw.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        if tokens[0] == "format":
            fmt = tokens[1]
        elif tokens[0] == "element":
            elements.append(_PlyElement(tokens[1], int(tokens[2]), []))
        elif tokens[0] == "property" and elements:
            if tokens[1] == "list":
                elements[-1].properties.append((tokens[4], _PLY_TYPES[tokens[3]], _PLY_TYPES[tokens[2]]))
            else:
                elements[-1].properties.append((tokens[2], _PLY_TYPES[tokens[1]], None))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshError(f"{name}: unknown PLY format {fmt!r}")
    if any(e.count < 0 for e in elements):
        raise MeshError(f"{name}: negative element count in the PLY header")
    return fmt, elements, body_start


def _read_ply(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    name = str(path)
    fmt, elements, offset = _parse_ply_header(data, name)
    by_name = {e.name: e for e in elements}
    if "vertex" not in by_name:
        raise MeshError(f"{name}: PLY file has no vertex element")
    if "face" not in by_name or by_name["face"].count == 0:
        if "tristrips" in by_name:
            raise MeshError(f"{name}: PLY triangle strips are not supported; store faces instead")
        raise MeshError(f"{name}: the file has no faces (a point cloud?)")
    if fmt == "ascii":
        parsed = _read_ply_ascii(data[offset:], elements, name)
    else:
        parsed = _read_ply_binary(data, offset, elements, "<" if fmt.endswith("little_endian") else ">", name)
    vertex = by_name["vertex"]
    columns = [p[0] for p in vertex.properties]
    if not {"x", "y", "z"} <= set(columns):
        raise MeshError(f"{name}: PLY vertices lack x, y, z")
    vertices = np.stack([parsed["vertex"][axis] for axis in "xyz"], axis=1).astype(np.float64)
    return vertices, parsed["face"]


def _face_list_property(element: _PlyElement, name: str) -> int:
    for i, (prop, _, count_type) in enumerate(element.properties):
        if count_type is not None and prop in ("vertex_indices", "vertex_index"):
            return i
    raise MeshError(f"{name}: PLY faces lack a 'vertex_indices' list")


def _read_ply_ascii(body: bytes, elements: list[_PlyElement], name: str) -> dict:
    lines = [line for line in body.decode("ascii").splitlines() if line.strip()]
    needed = sum(e.count for e in elements)
    if needed > len(lines):
        raise MeshError(f"{name}: truncated file: header declares {needed} element lines, found {len(lines)}")
    out, start = {}, 0
    for element in elements:
        block = [line.split() for line in lines[start:start + element.count]]
        start += element.count
        if element.name == "vertex":
            cols = {p[0]: i for i, p in enumerate(element.properties)}
            table = np.array([[r[cols[a]] for a in "xyz"] for r in block], dtype=np.float64)
            out["vertex"] = {a: table[:, i] for i, a in enumerate("xyz")}
        elif element.name == "face":
            if _face_list_property(element, name) != 0:
                raise MeshError(f"{name}: PLY face lists must come first in the face element")
            counts = np.array([int(r[0]) for r in block], dtype=np.int64)
            if any(len(r) < c + 1 for r, c in zip(block, counts)):
                raise MeshError(f"{name}: truncated or malformed face line")
            out["face"] = _group_polygons(counts, [r[1:c + 1] for r, c in zip(block, counts)])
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
    uniform = np.dtype([("n", count_dtype), ("i", index_dtype, (c,))] + extra)
    end = offset + uniform.itemsize * n
    if c >= 3 and end <= len(data):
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
        if offset + c * index_dtype.itemsize > len(data):
            raise MeshError(f"{name}: truncated file: face {i} runs past the end")
        rows.append(np.frombuffer(data, index_dtype, c, offset))
        counts[i] = c
        offset += c * index_dtype.itemsize + extra_size
    return _group_polygons(counts, rows), offset


# ----------------------------------------------------------------------------- other formats


def _read_trimesh(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    import trimesh

    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise MeshError(f"{path}: cannot parse {path.suffix[1:].upper()} file ({err})") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    return vertices, [(0, faces.reshape(-1, 3))] if len(faces) else []


def decimate(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Compact ``faces`` and decimate them to about ``target`` faces with fast-simplification.

    Parameters
    ----------
    vertices : (n, 3) float array
    faces : (f, 3) int array
        Triangles indexing ``vertices`` (welded, so that the surface is connected); degenerate
        triangles are dropped.
    target : int
        Face count sought; a smaller input is only compacted.

    Returns
    -------
    V : (n', 3) float64 array
    F : (f', 3) int64 array
    """
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])]
    used, compact = np.unique(faces, return_inverse=True)
    V, F = vertices[used], compact.reshape(-1, 3)
    if len(F) > target:
        V_small, F_small = fast_simplification.simplify(V, F.astype(np.int32), target_count=target)
        if len(F_small) > 0:
            V, F = V_small, F_small
    return np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
