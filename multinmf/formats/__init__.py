"""Mesh files: load them in their own face order, dispatching by suffix to one module per format.

OFF (:mod:`.off`), PLY (:mod:`.ply`) and OBJ (:mod:`.obj`) are read by multinmf's own readers;
polygons are fan-triangulated and ``Mesh.face_origin`` maps each triangle back to its file face.
STL, GLB and glTF go through trimesh (:mod:`.via_trimesh`). Header counts are checked against the
file size and the face limit before the body is read; then only the declared elements are read,
and more than 4 KiB after them is refused unread (:mod:`._extent`), so that memory follows the
header, never the file size.

Meshes are written, atomically, in the format of their extension (:data:`OUTPUT_EXTENSIONS`):
PLY, OBJ, OFF, VTK XML PolyData (:mod:`.vtk`), legacy VTK and GLB, with a colour and, where the
format has room for it, a label per face (:func:`write_labelled_mesh`).
"""

from __future__ import annotations

import numbers
import os
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import MeshError, ParameterError
from ..mesh import Mesh, from_arrays
from . import obj, off, ply, via_trimesh, vtk
from ._polygons import MAX_HEADER_BYTES, from_polygons
from ._writing import begins_with, label_width, labelled_faces, segment_name

__all__ = [
    "MESH_EXTENSIONS",
    "NATIVE_EXTENSIONS",
    "OUTPUT_EXTENSIONS",
    "TRIMESH_EXTENSIONS",
    "as_mesh",
    "check_output_format",
    "declared_face_count",
    "label_width",
    "labelled_faces",
    "load_mesh",
    "segment_name",
    "write_labelled_mesh",
    "write_mesh",
    "written_by_multinmf",
]

#: File extensions read by multinmf's own readers (face order preserved exactly).
NATIVE_EXTENSIONS = (".off", ".ply", ".obj")
#: Further extensions handed to trimesh (triangle-only formats or scenes).
TRIMESH_EXTENSIONS = (".stl", ".glb", ".gltf")
MESH_EXTENSIONS = NATIVE_EXTENSIONS + TRIMESH_EXTENSIONS

#: Reader per suffix: ``(head, handle, size, name) -> (vertices, polygons)`` (see :mod:`._polygons`);
#: other suffixes go to trimesh.
_READERS = {".off": off.read_off, ".ply": ply.read_ply, ".obj": obj.read_obj}
#: Header counts per suffix: ``(head, handle, size, name) -> (vertices, faces, minimum size) or None``.
_DECLARED_COUNTS = {".off": off.declared_counts, ".ply": ply.declared_counts, ".obj": obj.declared_counts,
                    ".stl": via_trimesh.declared_stl_counts}


def _write_off(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None,
               labels: np.ndarray | None) -> None:
    off.write_off(path, vertices, faces, colors)  # OFF has no face attribute for the labels


#: Writer per output suffix: ``(path, vertices, faces, colors, labels)`` (see :mod:`._writing`).
_WRITERS = {".ply": ply.write_ply, ".obj": obj.write_obj, ".off": _write_off, ".vtp": vtk.write_vtp,
            ".vtk": vtk.write_vtk, ".glb": via_trimesh.write_glb}
#: File extensions :func:`write_mesh` writes, each in its own format.
OUTPUT_EXTENSIONS = tuple(_WRITERS)
#: How the files multinmf writes begin, per suffix (a GLB is recognised by its ``asset.generator``).
_SIGNATURES = {".ply": ply.SIGNATURE, ".obj": obj.SIGNATURE, ".off": off.SIGNATURE, ".vtp": vtk.VTP_SIGNATURE,
               ".vtk": vtk.VTK_SIGNATURE}


def check_output_format(path: str | os.PathLike) -> None:
    """Refuse, before any work, an output mesh whose extension names no format :func:`write_mesh` writes.

    Raises
    ------
    ParameterError
        Naming the file, its extension and the known ones.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in _WRITERS:
        known = ", ".join(OUTPUT_EXTENSIONS)
        raise ParameterError(f"{path}: cannot write mesh format {suffix or '(no extension)'!r} (known: {known})")


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
               labels: np.ndarray | None = None) -> None:
    """Write a triangle mesh atomically in the format of ``path``'s extension.

    Parameters
    ----------
    path : str or path-like
        Its extension (any case) is one of :data:`OUTPUT_EXTENSIONS`.
    vertices : (n, 3) float array
    faces : (m, 3) int array
    colors : (m, 3) uint8 array, optional
        RGB per face: PLY ``red green blue``, OBJ vertex colours (of each vertex's first face),
        OFF ``3 a b c r g b``, VTP/VTK ``colors`` cell array, GLB ``COLOR_0``.
    labels : (m,) int array, optional
        Label per face: PLY ``label`` property, OBJ ``g segNN`` groups, VTP/VTK ``label`` cell
        array, GLB ``_LABEL`` vertex attribute; OFF has no room for them.

    Raises
    ------
    ParameterError
        An unknown extension (:func:`check_output_format`).
    MultinmfError
        The file cannot be written.
    """
    check_output_format(path)
    _WRITERS[Path(path).suffix.lower()](path, vertices, faces, colors, labels)


def write_labelled_mesh(path: str | os.PathLike, mesh: Mesh, labels: np.ndarray) -> None:
    """Write the triangles of ``mesh`` coloured and labelled by segment, in the format of ``path``.

    Parameters
    ----------
    path : str or path-like
        See :func:`write_mesh`.
    mesh : Mesh
    labels : (n_source_faces,) int array
        Label per file face; the triangles of one polygon share it (``labels[mesh.face_origin]``).
    """
    triangle_labels, colors = labelled_faces(mesh, labels, path)
    write_mesh(path, mesh.vertices, mesh.faces, colors, triangle_labels)


def written_by_multinmf(path: str | os.PathLike) -> bool:
    """True for a regular file that begins as :func:`write_mesh` writes files of its extension."""
    suffix = Path(path).suffix.lower()
    if suffix == ".glb":
        return via_trimesh.glb_written_by_multinmf(path)
    signature = _SIGNATURES.get(suffix)
    return signature is not None and begins_with(path, signature)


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
            head = handle.read(MAX_HEADER_BYTES)
            if not head.strip():
                raise MeshError(f"{name}: the file is empty" if size <= len(head) else
                                f"{name}: the file starts with {len(head)} blank bytes (not a mesh file)")
            _check_declared_counts(head, handle, suffix, size, name, max_faces)
            vertices, polygons = _read(head, handle, size, suffix, name)
    except OSError as err:
        raise MeshError(f"{name}: cannot read file ({err.strerror or err})") from None
    if max_faces is not None:
        _check_face_limit(sum(len(block) for _, block in polygons), max_faces, name)
    mesh = from_polygons(vertices, polygons, name)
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
            declared = _declared_counts(handle.read(MAX_HEADER_BYTES), handle, suffix, size, str(path))
    except (OSError, MeshError, ValueError, LookupError, TypeError, OverflowError):
        return None
    return None if declared is None else int(declared[1])


def _read(head: bytes, handle: IO[bytes], size: int, suffix: str, name: str) -> tuple[np.ndarray, list]:
    """The reader's ``(vertices, polygons)``; a parser's own exception becomes a one-line MeshError."""
    reader = _READERS.get(suffix, via_trimesh.read_trimesh)
    try:
        return reader(head, handle, size, name)
    except MeshError:
        raise
    except (ValueError, LookupError, TypeError, UnicodeDecodeError, OverflowError) as err:
        raise MeshError(f"{name}: corrupt {suffix[1:].upper()} file ({err})") from None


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
    counts = _DECLARED_COUNTS.get(suffix)
    return None if counts is None else counts(head, handle, size, name)
