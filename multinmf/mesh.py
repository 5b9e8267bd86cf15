"""Mesh input: load files in their own face order, validate arrays, per-face geometry.

Every later stage works on triangles. A file may hold polygons; they are fan-triangulated and
``Mesh.face_origin`` remembers which file face each triangle came from, so that labels can be
written back one per face of the file, in the file's order.
"""

from __future__ import annotations

import numbers
import os
import re
import warnings
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import IO, Any

import fast_simplification
import numpy as np

from .errors import MeshError

#: File extensions read by multinmf's own readers (face order preserved exactly).
NATIVE_EXTENSIONS = (".off", ".ply", ".obj")
#: Further extensions handed to trimesh (triangle-only formats or scenes).
TRIMESH_EXTENSIONS = (".stl", ".glb", ".gltf")
MESH_EXTENSIONS = NATIVE_EXTENSIONS + TRIMESH_EXTENSIONS

_MAX_HEADER_BYTES = 1 << 16

#: Peak memory per face of segmenting a large mesh at the default (multiresolution) settings,
#: measured for loading, decimation, the dual graph and the k-d tree; the default face limit
#: (``--max-faces``) is the memory budget divided by this, about 5.4 million faces for 4 GiB.
BYTES_PER_FACE = 800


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


def _check_vertices_and_indices(V: np.ndarray, F: np.ndarray, name: str,
                                face_origin: np.ndarray | None = None) -> None:
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        many = "vertices have" if bad.sum() > 1 else "vertex has"
        raise MeshError(f"{name}: {int(bad.sum())} {many} NaN or infinite coordinates "
                        f"(the first is vertex {int(np.argmax(bad))})")
    if F.min() < 0 or F.max() >= len(V):
        first = int(np.argmax(((F < 0) | (F >= len(V))).any(axis=1)))
        face = first if face_origin is None else int(face_origin[first])
        raise MeshError(
            f"{name}: face indices out of range (face {face} uses vertex {_bad_index(F[first], len(V))}, "
            f"but the mesh has {len(V)} vertices)"
        )


def _bad_index(face: np.ndarray, n_vertices: int) -> int:
    return int(face[(face < 0) | (face >= n_vertices)][0])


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


def default_max_faces(max_memory_bytes: int) -> int:
    """Largest face count loaded under a memory budget: ``max_memory_bytes // BYTES_PER_FACE``."""
    return max(1, int(max_memory_bytes) // BYTES_PER_FACE)


def load_mesh(path: str | os.PathLike, max_faces: int | None = None) -> Mesh:
    """Read a mesh file, keeping the file's face order.

    OFF, PLY (ASCII and binary) and OBJ are read by multinmf's own readers; polygons are
    fan-triangulated and mapped back through ``face_origin``. STL, GLB and glTF go through
    trimesh (their faces are triangles already). Nothing in the file is unpickled or evaluated.

    Parameters
    ----------
    path : str or path-like
    max_faces : int, optional
        Refuse files with more faces (or, after triangulation, triangles) than this. For OFF,
        PLY, OBJ and binary STL the face count of the header is checked before the file is read
        into memory.

    Raises
    ------
    MeshError
        One message naming the file and the problem.
    """
    path = Path(path)
    name = str(path)
    if not path.exists():
        if path.is_symlink():
            raise MeshError(f"{name}: broken symbolic link")
        raise MeshError(f"{name}: no such file")
    if path.is_dir():
        raise MeshError(f"{name}: is a directory, not a mesh file")
    if not path.is_file():
        raise MeshError(f"{name}: not a regular file")
    suffix = path.suffix.lower()
    if suffix not in MESH_EXTENSIONS:
        known = ", ".join(MESH_EXTENSIONS)
        raise MeshError(f"{name}: unknown mesh format {suffix or '(no extension)'!r} (known: {known})")
    if max_faces is not None and (isinstance(max_faces, bool) or not isinstance(max_faces, numbers.Integral)
                                  or max_faces < 1):
        raise MeshError(f"{name}: max_faces must be a positive integer, got {max_faces!r}")
    try:
        with path.open("rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            head = handle.read(_MAX_HEADER_BYTES)
            if size <= len(head) and not head.strip():
                raise MeshError(f"{name}: the file is empty")
            _check_declared_counts(head, handle, suffix, size, name, max_faces)
            handle.seek(0)
            data = handle.read()
    except OSError as err:
        raise MeshError(f"{name}: cannot read file ({err.strerror or err})") from None
    if not data.strip():
        raise MeshError(f"{name}: the file is empty")
    reader = {".off": _read_off, ".ply": _read_ply, ".obj": _read_obj}.get(suffix, _read_trimesh)
    try:
        vertices, polygons = reader(data, path)
    except MeshError:
        raise
    except (ValueError, LookupError, TypeError, UnicodeDecodeError, OverflowError) as err:
        raise MeshError(f"{name}: corrupt {suffix[1:].upper()} file ({err})") from None
    del data
    if max_faces is not None:
        _check_face_limit(sum(len(block) for _, block in polygons), max_faces, name)
    mesh = _from_polygons(vertices, polygons, name)
    if max_faces is not None and mesh.n_faces > max_faces:
        raise MeshError(
            f"{name}: {mesh.n_source_faces} faces make {mesh.n_faces} triangles, more than the limit "
            f"of {max_faces} (--max-faces; raise it or --max-memory)"
        )
    return mesh


def declared_face_count(path: str | os.PathLike) -> int | None:
    """Face count declared by the header of a mesh file, without reading the rest.

    Returns None when the format has no header count (GLB, glTF, ASCII STL), the header cannot
    be read, or the file is not there (:func:`load_mesh` then says what is wrong). For OBJ the
    face lines are counted by streaming through the file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        with path.open("rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            declared = _declared_counts(handle.read(_MAX_HEADER_BYTES), handle, suffix, size, str(path))
    except (OSError, MeshError, ValueError, LookupError, TypeError, OverflowError):
        return None
    return None if declared is None else int(declared[1])


def _check_face_limit(n_faces: int, max_faces: int, name: str) -> None:
    if n_faces > max_faces:
        raise MeshError(
            f"{name}: {n_faces} faces exceed the limit of {max_faces} faces "
            f"(--max-faces; raise it or --max-memory)"
        )


def _check_declared_counts(head: bytes, handle: IO[bytes], suffix: str, size: int, name: str,
                           max_faces: int | None) -> None:
    """Refuse, from the header alone, a file too short for its counts or above ``max_faces``."""
    if suffix == ".obj" and max_faces is None:
        return  # OBJ has no header: counting its faces only serves the face limit
    try:
        declared = _declared_counts(head, handle, suffix, size, name)
    except MeshError:
        raise
    except (ValueError, LookupError, TypeError, UnicodeDecodeError, OverflowError):
        return  # the reader reports what is wrong with this header
    if declared is None:
        return
    n_vertices, n_faces, min_bytes = declared
    if min_bytes > size:
        vertices = "" if n_vertices is None else f"{n_vertices} vertices and "
        raise MeshError(
            f"{name}: truncated file or wrong header: the header declares {vertices}{n_faces} faces, "
            f"which need at least {min_bytes} bytes, but the file has {size}"
        )
    if max_faces is not None:
        _check_face_limit(n_faces, max_faces, name)


def _declared_counts(head: bytes, handle: IO[bytes], suffix: str, size: int,
                     name: str) -> tuple[int | None, int, int] | None:
    """``(vertices, faces, minimum file size)`` declared by the start of a file, when known."""
    if suffix == ".off":
        parsed = _off_header(head.decode("ascii", errors="replace"))
        if parsed is None:
            return None
        _, n_vertices, n_faces, _ = parsed
        # "0 0 0\n" per vertex and "3 0 0 0\n" per face at the least
        return n_vertices, n_faces, 6 * n_vertices + 8 * n_faces - 1
    if suffix == ".ply":
        fmt, elements, body_start = _parse_ply_header(head, name)
        by_name = {e.name: e for e in elements}
        n_vertices = by_name["vertex"].count if "vertex" in by_name else 0
        n_faces = by_name["face"].count if "face" in by_name else 0
        body = sum(_min_record_bytes(e, fmt) * e.count for e in elements)
        return n_vertices, n_faces, body_start + body - (fmt == "ascii" and body > 0)
    if suffix == ".obj":
        return _count_obj_lines(handle, (b"v", b"f")) + (0,)
    if suffix == ".stl" and len(head) >= 84:
        n_faces = int(np.frombuffer(head, "<u4", 1, 80)[0])
        binary = size == 84 + 50 * n_faces or not head.lstrip().startswith(b"solid")
        return (None, n_faces, 84 + 50 * n_faces) if binary else None
    return None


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


def _from_polygons(vertices: np.ndarray, polygons: list[tuple[int, np.ndarray]], name: str) -> Mesh:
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
    _check_vertices_and_indices(V, F, name, face_origin)
    mesh = Mesh(V, F, face_origin, n_source, name)
    if not np.any(mesh.face_areas > 0):
        raise MeshError(f"{name}: all {n_source} faces are degenerate (zero area)")
    return mesh


def _group_polygons(counts: np.ndarray, rows: list) -> list[tuple[int, np.ndarray]]:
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


def _tokens_as_numbers(text: str) -> np.ndarray | None:
    """All whitespace-separated numbers of ``text`` as float64, or None if one is not a number."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return np.fromstring(text, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def _uniform_faces(values: np.ndarray, start: int, n_faces: int, extra: int = 0) -> np.ndarray | None:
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
    if np.any(indices != np.round(indices)) or np.any(np.abs(indices) > 2**62):
        return None
    return indices.astype(np.int64)


# ----------------------------------------------------------------------------- OFF


def _data_lines(text: str) -> list[str]:
    lines = (line.split("#", 1)[0].strip() for line in text.splitlines())
    return [line for line in lines if line]


def _off_header(text: str) -> tuple[str, int, int, int] | None:
    """Keyword, vertex and face counts and the offset of the body of an OFF text, or None.

    The counts follow the keyword on its line or on the next non-comment line.
    """
    position, data_lines = 0, []
    while len(data_lines) < 2 and position < len(text):
        end = text.find("\n", position)
        end = len(text) if end < 0 else end + 1
        tokens = text[position:end].split("#", 1)[0].split()
        position = end
        if tokens:
            data_lines.append(tokens)
            if len(data_lines) == 1 and len(tokens) > 1:
                break
    if not data_lines or not data_lines[0][0].upper().endswith("OFF"):
        return None
    keyword = data_lines[0][0]
    counts = data_lines[0][1:] if len(data_lines[0]) > 1 else (data_lines[1] if len(data_lines) > 1 else [])
    if len(counts) < 2 or any(t.upper() == "BINARY" for t in counts):
        return None
    try:
        n_vertices, n_faces = int(counts[0]), int(counts[1])
    except ValueError:
        return None
    if n_vertices < 0 or n_faces < 0:
        return None
    return keyword, n_vertices, n_faces, position


def _read_off(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    name = str(path)
    if data.lstrip()[:3].upper() == b"OFF" and b"BINARY" in data[:64].upper().split(b"\n", 1)[0]:
        raise MeshError(f"{name}: binary OFF is not supported; convert it to PLY")
    if b"\0" in data[:_MAX_HEADER_BYTES]:
        raise MeshError(f"{name}: not a text OFF file (it contains binary data)")
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        text = data.decode("utf-8", errors="replace")  # non-ASCII comments are harmless
    header = _off_header(text)
    if header is not None and header[0].upper() == "OFF":
        fast = _read_off_fast(text, header, name)
        if fast is not None:
            return fast
    return _read_off_lines(text, name)


def _read_off_fast(text: str, header: tuple[str, int, int, int], name: str) -> tuple[np.ndarray, list] | None:
    """Plain OFF with one polygon size and no colours, parsed by numpy in one pass."""
    _, n_vertices, n_faces, body = header
    if "#" in text[body:]:
        text = re.sub(r"#[^\n]*", " ", text[body:])
        body = 0
    values = _tokens_as_numbers(text[body:])
    if values is None or len(values) < 3 * n_vertices:
        return None
    start = 3 * n_vertices
    if n_faces == 0:
        faces = np.zeros((0, 3), np.int64)
    else:
        faces = _uniform_faces(values, start, n_faces)
        if faces is None:
            return None
    if len(values) != start + (faces.shape[1] + 1) * n_faces:
        return None  # edges, colours, or a wrong count: the line reader says which
    vertices = values[:start].reshape(n_vertices, 3)
    return vertices, [(0, faces)] if n_faces else []


def _read_off_lines(text: str, name: str) -> tuple[np.ndarray, list]:
    lines = _data_lines(text)
    if not lines:
        raise MeshError(f"{name}: missing OFF header (the file holds only comments)")
    head = lines[0].split()
    keyword = head[0].upper()
    if not keyword.endswith("OFF"):
        raise MeshError(f"{name}: missing OFF header (first line is {lines[0][:40]!r})")
    if "BINARY" in (t.upper() for t in head[1:]):
        raise MeshError(f"{name}: binary OFF is not supported; convert it to PLY")
    if len(head) == 1 and len(lines) < 2:
        raise MeshError(f"{name}: OFF header lacks vertex and face counts")
    counts_tokens = head[1:] if len(head) > 1 else lines[1].split()
    body = lines[1:] if len(head) > 1 else lines[2:]
    if len(counts_tokens) < 2:
        raise MeshError(f"{name}: OFF header lacks vertex and face counts")
    try:
        n_vertices, n_faces = int(counts_tokens[0]), int(counts_tokens[1])
    except ValueError:
        raise MeshError(f"{name}: OFF header counts are not integers ({' '.join(counts_tokens[:3])!r})") from None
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
    bad = np.flatnonzero((counts < 0) | (np.array([len(r) for r in face_rows], dtype=np.int64) < counts + 1))
    if len(bad):
        raise MeshError(f"{name}: truncated or malformed line of face {bad[0]}")
    rows = [row[1:c + 1] for row, c in zip(face_rows, counts)]
    return vertices, _group_polygons(counts, rows)


def _parse_vertex_lines(lines: list[str], name: str) -> np.ndarray:
    rows = [line.split()[:3] for line in lines]
    short = [i for i, r in enumerate(rows) if len(r) < 3]
    if short:
        raise MeshError(f"{name}: vertex {short[0]} has fewer than 3 coordinates")
    return np.array(rows, dtype=np.float64).reshape(len(rows), 3)


# ----------------------------------------------------------------------------- OBJ


def _read_obj(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    if b"\0" in data[:_MAX_HEADER_BYTES]:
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


def _ply_type(token: str, name: str) -> str:
    try:
        return _PLY_TYPES[token]
    except KeyError:
        raise MeshError(f"{name}: unknown PLY property type {token!r}") from None


def _parse_ply_header(data: bytes, name: str) -> tuple[str, list[_PlyElement], int]:
    end = data.find(b"end_header", 0, _MAX_HEADER_BYTES)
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


def _read_ply(data: bytes, path: Path) -> tuple[np.ndarray, list]:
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
            out["face"] = _group_polygons(counts, [r[1:c + 1] for r, c in zip(block, counts)])
    return out


def _read_ply_ascii_fast(text: str, elements: list[_PlyElement], name: str) -> dict | None:
    """ASCII PLY whose faces all have one size, parsed by numpy in one pass (None otherwise)."""
    values = _tokens_as_numbers(text)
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
            faces = _uniform_faces(values, position, element.count, extra=len(element.properties) - 1)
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

    Quadric decimation stalls far above the target on meshes with near-coincident vertices: a
    collapse onto a point where a neighbour already sits makes a zero-normal triangle, which its
    flip test rejects (quadric decimation of a subdivided, piecewise planar mesh, for instance,
    stacks vertices on the intersections of the original planes). Its error thresholds are
    absolute, so it also stalls on large coordinates. So, before decimating, edges shorter than
    ``_WELD_FRACTION`` of the mean edge length are collapsed (degenerate and duplicate triangles
    dropped), an input more than ``_CLUSTER_RATIO`` times the target is reduced to about
    ``_CLUSTER_FACES`` times the target by vertex clustering on a grid (:func:`_cluster_vertices`),
    and large coordinates are scaled down to a box ``_MAX_EXTENT`` wide; decimation then runs in up to
    ``_QEM_PASSES`` passes (each re-initialises the normals its flip test compares against),
    welding again between passes, until the face count is within ``_TOLERANCE`` of the target.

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
        At most about ``_TOLERANCE * target`` faces, unless the surface cannot be simplified
        further without turning triangles over.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])]
    V, F = _compact(np.asarray(vertices, dtype=np.float64), faces)
    if len(F) <= target:
        return V, F
    V, F = _weld_short_edges(V, F)
    if len(F) > _CLUSTER_RATIO * target:
        V, F = _cluster_vertices(V, F, _CLUSTER_FACES * target)
    size = float(np.ptp(V, axis=0).max()) if len(V) else 0.0
    origin, scale = (V.min(axis=0), size / _MAX_EXTENT) if size > _MAX_EXTENT else (np.zeros(3), 1.0)
    if scale != 1.0:
        V = (V - origin) / scale
    for _ in range(_QEM_PASSES):
        if len(F) <= _TOLERANCE * target:
            break
        V_small, F_small = fast_simplification.simplify(V, F.astype(np.int32), target_count=target)
        if len(F_small) == 0 or len(F_small) >= len(F):
            break
        V, F = _weld_short_edges(np.asarray(V_small, dtype=np.float64), np.asarray(F_small, dtype=np.int64))
    return (V * scale + origin if scale != 1.0 else V), F


#: decimate: edges shorter than this fraction of the mean edge length are collapsed first.
_WELD_FRACTION = 1e-2
#: decimate: inputs over this many times the target are clustered on a grid first (quadric
#: decimation alone leaves long thin triangles on flat parts and crowds faces on curved ones;
#: the proxy's faces are the NMF's samples, so uneven faces bias the segmentation) ...
_CLUSTER_RATIO = 8
#: ... down to about this many times the target.
_CLUSTER_FACES = 4
#: decimate: meshes wider than this are scaled down to it (fast-simplification's error thresholds
#: are absolute: 1e-9 (iteration + 3)^7, so very large coordinates stop its collapses early).
_MAX_EXTENT = 10.0
#: decimate: at most this many quadric decimation passes ...
_QEM_PASSES = 4
#: ... stopping once the face count is within this factor of the target.
_TOLERANCE = 1.1


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep only the vertices that ``faces`` use, renumbered in their original order."""
    if len(faces) == 0:
        return vertices[:0], faces.reshape(0, 3)
    if 8 * faces.size < len(vertices):
        used, compact = np.unique(faces, return_inverse=True)
        return vertices[used], compact.reshape(-1, 3)
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    new_id = np.cumsum(used) - 1
    return vertices[used], new_id[faces]


def _weld_short_edges(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Collapse edges shorter than ``_WELD_FRACTION`` of the mean edge length into their means."""
    if len(faces) == 0:
        return vertices, faces
    a, b = faces.ravel(), faces[:, [1, 2, 0]].ravel()
    d = vertices[a] - vertices[b]
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    short = length < _WELD_FRACTION * length.mean()
    if not short.any():
        return vertices, faces
    return _merge_connected(vertices, faces, a[short], b[short])


def _cluster_vertices(vertices: np.ndarray, faces: np.ndarray, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a grid sized for about ``n_faces`` faces.

    A cell's vertices merge when they are connected by edges inside the cell, so two sheets that
    pass through one cell (the sides of a thin part) stay apart. About three faces per cell of
    area ``h^2`` come out (a surface crosses more cells than its area suggests, and each cluster
    vertex has about two faces).
    """
    stride = max(1, len(faces) // 100_000)  # the area of a regular sample is plenty for a cell size
    sample = faces[::stride]
    a, b, c = (vertices[sample[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.sqrt(np.einsum("ij,ij->i", cross, cross)).sum() * (len(faces) / len(sample))
    h = np.sqrt(3.0 * area / max(n_faces, 1))
    if not h > 0:
        return vertices, faces
    cell = np.floor((vertices - vertices.min(axis=0)) / h).astype(np.int64)
    dims = cell.max(axis=0) + 1
    cell_id = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    i, j = faces.ravel(), faces[:, [1, 2, 0]].ravel()
    inside = cell_id[i] == cell_id[j]
    return _merge_connected(vertices, faces, i[inside], j[inside])


def _merge_connected(vertices: np.ndarray, faces: np.ndarray, a: np.ndarray,
                     b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge the vertices joined by the edges ``(a, b)`` into their means.

    Degenerate triangles are dropped; triangles left on the same three vertices are kept once,
    except that a pair of opposite orientations (a flat fin) goes altogether.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    graph = sp.csr_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(n, n))
    n_groups, group = connected_components(graph, directed=False)
    count = np.bincount(group, minlength=n_groups)
    V = np.stack([np.bincount(group, vertices[:, k], n_groups) for k in range(3)], axis=1) / count[:, None]
    F = group[faces]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
    order = np.argsort(F, axis=1)
    key = np.take_along_axis(F, order, axis=1)
    # +1 when the sorted corners are a rotation of the triangle's own order, -1 otherwise
    parity = np.where((order[:, 1] - order[:, 0]) % 3 == 1, 1, -1)
    sort = np.lexsort(key.T[::-1])
    ordered = key[sort]
    starts = np.ones(len(F), dtype=bool)
    starts[1:] = np.any(ordered[1:] != ordered[:-1], axis=1)
    same = np.cumsum(starts) - 1
    net = np.bincount(same, weights=parity[sort])
    candidate = np.flatnonzero(parity[sort] == np.sign(net)[same])  # majority orientation
    first = candidate[np.unique(same[candidate], return_index=True)[1]]
    return _compact(V, F[np.sort(sort[first])])
