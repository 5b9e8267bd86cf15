"""The triangle mesh type: validated arrays, per-face geometry, the map back to the source faces.

Every later stage works on triangles. A file may hold polygons; they are fan-triangulated and
``Mesh.face_origin`` remembers which file face each triangle came from, so that labels can be
written back one per face of the file, in the file's order. Reading files is
:mod:`multinmf.formats`; simplifying meshes is :mod:`multinmf.decimate`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, Callable, Iterator

import numpy as np

from .errors import MeshError
from .forks import thread_map, usable_cpus
from .validation import parse_bytes

#: Meshes whose bounding box is wider than ``2**SAFE_SCALE_EXPONENT`` or narrower than
#: ``2**-SAFE_SCALE_EXPONENT`` are segmented rescaled (:attr:`Mesh.normalized`): products of four
#: lengths (squared areas, say) then stay far from float64's overflow and underflow.
SAFE_SCALE_EXPONENT = 64

#: Faces per block of the per-face computations that would make large temporaries (:func:`blocks`).
BLOCK_FACES = 1 << 16

#: Peak memory per face of segmenting a large mesh at the default (multiresolution) settings; the
#: default face limit (``--max-faces``) is the memory budget divided by this, about 11.3 million
#: faces for 4 GiB. Measured as the peak RSS of whole ``segment -k 8`` runs (binary PLY in, PLY
#: out) over their face counts: 517 B at 1.1M faces (575 MB), 372 B at 4.4M (1.65 GB), 322 B at
#: 10.65M (3.42 GB), i.e. about 380 MB plus 286 B a face; the figure at 4.4M, rounded up, keeps
#: every budget from 1.7 GB up (limits from 4.4M faces) within itself. Below that the fixed part
#: (interpreter, libraries, the proxy's dense matrices) weighs more and the limit is looser.
BYTES_PER_FACE = 380


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh plus the map back to the faces of its source.

    Parameters
    ----------
    vertices : (n, 3) float64 array
        Vertex positions (any length unit, any finite scale: see :attr:`normalized`).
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
    def _geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(centroids, areas, normals)`` of the triangles from :func:`face_geometry`; the normals
        overwrite the cross products a block at a time, so no (m, 3) array is kept for them."""
        cross, centroids = face_geometry(self.vertices, self.faces)
        areas = np.empty(self.n_faces)

        def normalise(block: slice) -> None:
            areas[block] = 0.5 * np.linalg.norm(cross[block], axis=1)
            norm = 2.0 * areas[block]
            safe = np.where(norm > 0, norm, 1.0)
            cross[block] = np.where(norm[:, None] > 0, cross[block] / safe[:, None], 0.0)

        for_each_block(self.n_faces, normalise)
        return centroids, areas, cross

    @property
    def face_areas(self) -> np.ndarray:
        """(m,) float64 triangle areas (length unit squared)."""
        return self._geometry[1]

    @property
    def face_normals(self) -> np.ndarray:
        """(m, 3) float64 unit normals; zero for degenerate (zero-area) triangles."""
        return self._geometry[2]

    @property
    def face_centroids(self) -> np.ndarray:
        """(m, 3) float64 triangle centroids."""
        return self._geometry[0]

    @property
    def normalized(self) -> Mesh:
        """This mesh at a scale where float64 arithmetic on it neither overflows nor underflows.

        A mesh whose bounding box lies outside ``2**±SAFE_SCALE_EXPONENT`` is scaled by the exact
        power of two :func:`scale_exponent` that makes it 1 to 2 wide; any other mesh is returned
        itself. Scaling by a power of two is exact, so areas, normals, angles and every comparison
        come out as for the mesh itself; faces, ``face_origin`` and the name are shared.
        """
        return self if self._rescaled is None else self._rescaled

    @cached_property
    def _rescaled(self) -> Mesh | None:
        """The rescaled copy behind :attr:`normalized`, None when none is needed (never ``self``: no
        reference cycle keeps a mesh alive)."""
        exponent = scale_exponent(self.vertices)
        if exponent == 0:
            return None
        return Mesh(np.ldexp(self.vertices, exponent), self.faces, self.face_origin, self.n_source_faces, self.name)

    @cached_property
    def welded_faces(self) -> np.ndarray:
        """(m, 3) int64 faces with the vertices at identical positions merged, each into the lowest
        index at its position (``faces`` itself when no two vertices share a position).

        Connectivity (dual graph, components) is computed on these, so that triangle soups such
        as STL files or meshes with duplicated vertices are still connected surfaces.
        """
        representative = lowest_index_at_position(self.vertices)
        return self.faces if representative is None else representative[self.faces]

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
        if not np.issubdtype(F.dtype, np.floating) or np.any(non_integer(F)):
            raise MeshError(f"{name}: face indices must be integers")
    V = V.astype(np.float64, copy=False)
    F = F.astype(np.int64, copy=False)
    check_vertices_and_indices(V, F, name)
    mesh = Mesh(V, F, np.arange(len(F), dtype=np.int64), len(F), name)
    check_not_degenerate(mesh)
    return mesh


def face_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cross products and centroids of triangles, as :attr:`Mesh.face_areas` and
    :attr:`Mesh.face_centroids` use them.

    Parameters
    ----------
    vertices : (n, 3) float array
        float32 coordinates are computed with as float64.
    faces : (m, 3) int array

    Returns
    -------
    cross : (m, 3) float64 array
        ``(b - a) x (c - a)`` of each triangle ``(a, b, c)``, with ``np.cross``'s products and
        differences (the same bits).
    centroids : (m, 3) float64 array
        ``(a + b + c) / 3``.
    """
    m = len(faces)
    cross, centroids = np.empty((m, 3)), np.empty((m, 3))
    columns = [np.ascontiguousarray(vertices[:, k], dtype=np.float64) for k in range(3)]  # (n,) gathers beat (n, 3)

    def fill(block: slice) -> None:
        u, v = [], []
        for k, x in enumerate(columns):
            a, b, c = (x.take(faces[block, corner]) for corner in range(3))
            np.add(a, b, out=centroids[block, k])
            centroids[block, k] += c
            centroids[block, k] /= 3.0
            u.append(np.subtract(b, a, out=b))
            v.append(np.subtract(c, a, out=c))
        for k, (i, j) in enumerate([(1, 2), (2, 0), (0, 1)]):  # np.cross's products and differences
            np.multiply(u[i], v[j], out=cross[block, k])
            cross[block, k] -= u[j] * v[i]

    for_each_block(m, fill)
    return cross, centroids


def block_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`face_geometry` of a block of faces of a large mesh (the same bits): the corners are
    gathered as rows, where :func:`face_geometry` copies whole columns of ``vertices`` first."""
    a, b, c = (np.asarray(vertices.take(faces[:, corner], axis=0), dtype=np.float64) for corner in range(3))
    centroids = a + b
    centroids += c
    centroids /= 3.0
    return np.cross(b - a, c - a), centroids


def row_hashes(columns: list[np.ndarray]) -> np.ndarray:
    """(n,) int64 hash of the rows of up to three (n,) integer columns: equal rows, equal hashes
    (for sorting into groups that an exact comparison then confirms)."""
    key = np.zeros(len(columns[0]), dtype=np.uint64)
    for column, multiplier in zip(columns, _HASH_MULTIPLIERS, strict=False):
        key ^= column.astype(np.uint64, copy=False)
        key ^= key >> np.uint64(31)  # high bits into low ones: float bits often end in zeros
        key *= multiplier  # wraps around
    key ^= key >> np.uint64(29)
    return key.view(np.int64)


def blocks(n: int) -> Iterator[slice]:
    """Slices of ``BLOCK_FACES`` over ``range(n)``: per-face computations made a block at a time
    keep their temporaries in the cache (and out of the peak memory)."""
    return (slice(start, min(start + BLOCK_FACES, n)) for start in range(0, n, BLOCK_FACES))


def for_each_block(n: int, body: Callable[[slice], None]) -> None:
    """``body(block)`` for every slice of :func:`blocks` over ``range(n)``, the blocks shared out
    among the usable CPUs in threads (:func:`multinmf.forks.thread_map`): for bodies of NumPy
    passes, which release the GIL, that write only their own block's rows."""
    every = list(blocks(n))
    workers = min(usable_cpus(), len(every))
    thread_map(lambda share: [body(block) for block in share], [every[w::workers] for w in range(workers)])


def weighted_blocks(weights: np.ndarray, max_weight: int) -> Iterator[slice]:
    """Slices of consecutive items whose ``weights`` sum to at most ``max_weight`` (or of one item
    heavier than that): blocks sized by what their items expand to, not by their count."""
    ends = np.cumsum(weights)
    start = 0
    while start < len(ends):
        offset = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, offset + max_weight, side="right")), start + 1)
        yield slice(start, stop)
        start = stop


#: Odd 64-bit multipliers of :func:`row_hashes`.
_HASH_MULTIPLIERS = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB))


def lowest_index_at_position(vertices: np.ndarray) -> np.ndarray | None:
    """(n,) int64 lowest index of the vertices at each vertex's position (coordinates equal as
    floats: ``-0.0 == 0.0``), or None when no two vertices share a position.

    Positions are hashed and only the vertices whose hash is repeated are sorted, so a mesh
    without duplicates costs one sort of n integers instead of a lexicographic sort of n rows.
    """
    n = len(vertices)
    key = np.empty(n, dtype=np.int64)
    for block in blocks(n):  # no (n, 3) float64 copy
        bits = (np.asarray(vertices[block], dtype=np.float64) + 0.0).view(np.uint64)  # -0.0 + 0.0 is 0.0
        key[block] = row_hashes([bits[:, 0], bits[:, 1], bits[:, 2]])
    ordered = np.sort(key)
    repeated = ordered[1:][ordered[1:] == ordered[:-1]]
    if len(repeated) == 0:
        return None
    candidates = np.flatnonzero(np.isin(key, repeated))
    subset = vertices[candidates]
    order = np.lexsort(subset.T[::-1])
    sorted_v = subset[order]
    new_group = np.ones(len(subset), dtype=bool)
    new_group[1:] = np.any(sorted_v[1:] != sorted_v[:-1], axis=1)
    lowest = np.empty(len(subset), dtype=np.int64)
    lowest[order] = order[new_group][np.cumsum(new_group) - 1]
    representative = np.arange(n, dtype=np.int64)
    representative[candidates] = candidates[lowest]
    return representative


def scale_exponent(vertices: np.ndarray) -> int:
    """The power of two that rescales ``vertices`` when their scale is unsafe, else 0.

    Parameters
    ----------
    vertices : (n, 3) float64 array
        Finite coordinates.

    Returns
    -------
    int
        0 when the bounding box's widest side lies within ``2**±SAFE_SCALE_EXPONENT`` (or is 0);
        otherwise ``e`` such that ``np.ldexp(vertices, e)`` has a widest side in [1, 2).
    """
    if len(vertices) == 0:
        return 0
    columns = vertices.T  # one strided pass per axis is several times faster than axis=0 reductions
    half_extent = max(float(x.max()) / 2 - float(x.min()) / 2 for x in columns)  # halves: no overflow
    if half_extent == 0 or abs(np.log2(half_extent) + 1) <= SAFE_SCALE_EXPONENT:
        return 0
    return -int(np.frexp(half_extent)[1])


def non_integer(indices: np.ndarray) -> np.ndarray:
    """Bool mask of the vertex indices stored as floats that are not integers an int64 holds
    (such an index is refused, never truncated)."""
    return ~np.isfinite(indices) | (indices != np.round(indices)) | (np.abs(indices) > 2.0**62)


def check_not_degenerate(mesh: Mesh) -> None:
    """Refuse a mesh whose faces all have zero area, measured at a safe scale (:attr:`Mesh.normalized`).

    A first block of faces is measured on its own: a mesh with an area there costs no more.

    Raises
    ------
    MeshError
    """
    safe = mesh.normalized
    cross, _ = face_geometry(safe.vertices, safe.faces[:BLOCK_FACES])
    if np.any(np.linalg.norm(cross, axis=1) > 0) or np.any(safe.face_areas > 0):
        return
    raise MeshError(f"{mesh.name}: all {mesh.n_source_faces} faces are degenerate (zero area)")


def check_vertices_and_indices(V: np.ndarray, F: np.ndarray, name: str,
                               face_origin: np.ndarray | None = None) -> None:
    """Refuse non-finite vertex coordinates and face indices outside ``[0, len(V))``.

    Parameters
    ----------
    V : (n, 3) float64 array
    F : (m, 3) int64 array
    name : str
        Used in error messages.
    face_origin : (m,) int64 array, optional
        Source face of each triangle, so that the message names the face of the file.

    Raises
    ------
    MeshError
    """
    check_vertices(V, name)
    check_indices(F, len(V), name, face_origin)


def check_vertices(V: np.ndarray, name: str) -> None:
    """Refuse non-finite vertex coordinates (:class:`MeshError` naming the first such vertex)."""
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        many = "vertices have" if bad.sum() > 1 else "vertex has"
        raise MeshError(f"{name}: {int(bad.sum())} {many} NaN or infinite coordinates "
                        f"(the first is vertex {int(np.argmax(bad))})")


def check_indices(F: np.ndarray, n_vertices: int, name: str, face_origin: np.ndarray | None = None,
                  first_face: int = 0) -> None:
    """Refuse face indices outside ``[0, n_vertices)``; the message numbers the face by
    ``face_origin`` (the file face of each triangle) or as ``first_face`` plus its row."""
    if len(F) and (F.min() < 0 or F.max() >= n_vertices):
        first = int(np.argmax(((F < 0) | (F >= n_vertices)).any(axis=1)))
        face = first_face + (first if face_origin is None else int(face_origin[first]))
        raise MeshError(
            f"{name}: face indices out of range (face {face} uses vertex {_bad_index(F[first], n_vertices)}, "
            f"but the mesh has {n_vertices} vertices)"
        )


def _bad_index(face: np.ndarray, n_vertices: int) -> int:
    return int(face[(face < 0) | (face >= n_vertices)][0])


def default_max_faces(max_memory_bytes: int) -> int:
    """Largest face count loaded under a memory budget: ``max_memory_bytes // BYTES_PER_FACE``."""
    return max(1, int(max_memory_bytes) // BYTES_PER_FACE)


def face_limit(max_memory: int | str, max_faces: int | None = None) -> int:
    """The most faces a run loads: ``max_faces`` when given, else what ``max_memory`` allows.

    One rule for every command: ``segment`` and ``batch`` (per mesh) load with this limit, so a
    budget refuses the same meshes whichever command reads them.

    Parameters
    ----------
    max_memory : int or str
        The memory budget (``--max-memory``), e.g. ``"4GiB"``.
    max_faces : int, optional
        An explicit limit (``--max-faces``); it takes precedence over the budget.

    Raises
    ------
    ParameterError
        ``max_memory`` is not a memory size.
    """
    return max_faces if max_faces is not None else default_max_faces(parse_bytes(max_memory))


def dense_ids(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Labels renumbered ``0..n-1`` in increasing order of value (``np.unique``'s inverse), and n.

    Non-negative labels below a few times their count (the usual case: region or factor ids)
    are renumbered by counting, without sorting.
    """
    labels = np.asarray(labels)
    if len(labels) == 0:
        return np.zeros(0, dtype=np.int64), 0
    low, high = int(labels.min()), int(labels.max())
    if low >= 0 and high < 4 * len(labels) + 64:
        present = np.zeros(high + 1, dtype=bool)
        present[labels] = True
        new_id = np.cumsum(present, dtype=np.int64) - 1
        return new_id[labels], int(new_id[-1]) + 1
    uniques, dense = np.unique(labels, return_inverse=True)
    return dense.ravel().astype(np.int64), len(uniques)
