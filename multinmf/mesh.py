"""The triangle mesh type: validated arrays, per-face geometry, the map back to the source faces.

Every later stage works on triangles. A file may hold polygons; they are fan-triangulated and
``Mesh.face_origin`` remembers which file face each triangle came from, so that labels can be
written back one per face of the file, in the file's order. Reading files is
:mod:`multinmf.formats`; simplifying meshes is :mod:`multinmf.decimate`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from .errors import MeshError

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
    check_vertices_and_indices(V, F, name)
    mesh = Mesh(V, F, np.arange(len(F), dtype=np.int64), len(F), name)
    if not np.any(mesh.face_areas > 0):
        raise MeshError(f"{name}: all {len(F)} faces are degenerate (zero area)")
    return mesh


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


def default_max_faces(max_memory_bytes: int) -> int:
    """Largest face count loaded under a memory budget: ``max_memory_bytes // BYTES_PER_FACE``."""
    return max(1, int(max_memory_bytes) // BYTES_PER_FACE)
