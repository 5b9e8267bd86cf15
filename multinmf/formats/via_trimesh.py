"""STL, GLB and glTF files, read through trimesh (their faces are triangles already); GLB written
through trimesh.

trimesh reads a whole file, so it is first checked not to be padded: a binary STL and a GLB declare
their length, and at most 4 KiB of blank bytes may follow it (unread beyond that); an ASCII STL or a
glTF file must not end in more than 4 KiB of blank bytes.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import MeshError, MultinmfError
from ..fileio import atomic_open
from ._extent import check_blank_tail, check_trailing
from ._writing import MARKER, fits_float32

#: ``asset.generator`` of every GLB written by :func:`write_glb`.
GLB_GENERATOR = "multinmf"
#: The per-vertex label attribute of a GLB written with labels.
GLB_LABEL_ATTRIBUTE = "_LABEL"
#: Largest JSON chunk :func:`glb_written_by_multinmf` reads.
_MAX_GLB_JSON_BYTES = 1 << 20


def declared_stl_counts(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[None, int, int] | None:
    """``(None, faces, file size)`` declared by a binary STL header; None for ASCII STL."""
    if len(head) >= 84:
        n_faces = int(np.frombuffer(head, "<u4", 1, 80)[0])
        binary = size == 84 + 50 * n_faces or not head.lstrip().startswith(b"solid")
        return (None, n_faces, 84 + 50 * n_faces) if binary else None
    return None


def read_trimesh(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[np.ndarray, list]:
    """Vertices and one triangle block of the STL, GLB or glTF file ``name``, loaded by trimesh."""
    suffix = Path(name).suffix.lower()
    declared = _declared_length(head, handle, size, name, suffix)
    if declared is None:
        check_blank_tail(handle, size, name)
    else:
        check_trailing(handle, declared[0], size, name, declared[1])
    import trimesh

    source = {"file_obj": name}
    if suffix == ".stl" and declared is not None:  # a binary STL: trimesh gets its triangles only
        handle.seek(0)
        source = {"file_obj": io.BytesIO(handle.read(declared[0])), "file_type": "stl"}
    try:
        loaded = trimesh.load(**source, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise MeshError(f"{name}: cannot parse {suffix[1:].upper()} file ({err})") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    return vertices, [(0, faces.reshape(-1, 3))] if len(faces) else []


def _declared_length(head: bytes, handle: IO[bytes], size: int, name: str,
                     suffix: str) -> tuple[int, str] | None:
    """Where a binary STL's triangles or a GLB's chunks end, and what they are; None for text files."""
    if suffix == ".glb" and head[:4] == b"glTF" and len(head) >= 12:
        length = int(np.frombuffer(head, "<u4", 1, 8)[0])
        if length > size:
            raise MeshError(f"{name}: truncated file: the GLB header declares {length} bytes, the file has {size}")
        return length, f"{length} bytes"
    if suffix == ".stl":
        stl = declared_stl_counts(head, handle, size, name)
        if stl is not None:
            return stl[2], f"{stl[1]} triangles"
    return None


def write_glb(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
              labels: np.ndarray | None = None) -> None:
    """Binary glTF (GLB) of a triangle mesh, exported by trimesh, faces in their given order.

    glTF has no face attributes, so with ``colors`` or ``labels`` every triangle gets three vertices
    of its own (3m vertices): ``COLOR_0`` holds the face colour (RGBA uint8) and the custom attribute
    ``_LABEL`` the face label (float32 scalar, exact below 2**24) at each of them.
    ``asset.generator`` is ``"multinmf"`` and ``asset.extras`` says so.

    Parameters
    ----------
    path : str or path-like
        Written atomically (:func:`multinmf.fileio.atomic_open`).
    vertices : (n, 3) float array
        Stored as float32 (glTF positions are float32).
    faces : (m, 3) int array
    colors : (m, 3) uint8 array, optional
    labels : (m,) int array, optional

    Raises
    ------
    MultinmfError
        Coordinates that float32 would turn into infinities or zeros.
    """
    import trimesh
    from trimesh.exchange.gltf import export_glb

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not fits_float32(vertices):
        raise MultinmfError(f"{path}: coordinates beyond float32's range cannot be stored in GLB; "
                            "write PLY, VTP or VTK instead")
    if colors is None and labels is None:
        mesh = trimesh.Trimesh(vertices, faces, process=False)
    else:
        mesh = trimesh.Trimesh(vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3),
                               process=False, vertex_attributes=_corner_labels(labels))
        if colors is not None:
            rgba = np.column_stack([np.asarray(colors, dtype=np.uint8), np.full(len(faces), 255, np.uint8)])
            mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.repeat(rgba, 3, axis=0))
    data = export_glb(mesh, include_normals=False, tree_postprocessor=_sign)
    with atomic_open(path, "wb") as handle:
        handle.write(data)


def _corner_labels(labels: np.ndarray | None) -> dict[str, np.ndarray]:
    """The ``_LABEL`` vertex attribute of a mesh with 3 vertices per triangle (none without labels).

    float32: glTF allows no 32-bit integers in vertex attributes, and trimesh pads 8- and 16-bit
    scalars into vectors (vertex attributes are 4-byte aligned).
    """
    if labels is None:
        return {}
    return {GLB_LABEL_ATTRIBUTE: np.repeat(np.asarray(labels), 3).astype(np.float32)}


def _sign(tree: dict[str, Any]) -> None:
    """Mark the glTF JSON ``tree`` as multinmf's (trimesh calls this before it serialises the tree)."""
    tree["asset"]["generator"] = GLB_GENERATOR
    tree["asset"]["extras"] = {"comment": MARKER}


def glb_written_by_multinmf(path: str | os.PathLike) -> bool:
    """True for a regular file that is a GLB whose ``asset.generator`` is :data:`GLB_GENERATOR`."""
    path = Path(path)
    try:
        if not path.is_file():  # never open a FIFO (it would block) or a device
            return False
        with open(path, "rb") as handle:
            head = handle.read(20)
            if len(head) < 20 or head[:4] != b"glTF" or head[16:20] != b"JSON":
                return False
            length = int(np.frombuffer(head, "<u4", 1, 12)[0])
            if length > _MAX_GLB_JSON_BYTES:
                return False
            tree = json.loads(handle.read(length))
    except (OSError, ValueError):
        return False
    return isinstance(tree, dict) and isinstance(tree.get("asset"), dict) \
        and tree["asset"].get("generator") == GLB_GENERATOR
