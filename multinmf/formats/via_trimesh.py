"""STL, GLB and glTF files, read through trimesh (their faces are triangles already).

trimesh reads a whole file, so it is first checked not to be padded: a binary STL and a GLB declare
their length, and at most 4 KiB of blank bytes may follow it (unread beyond that); an ASCII STL or a
glTF file must not end in more than 4 KiB of blank bytes.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import IO

import numpy as np

from ..errors import MeshError
from ._extent import check_blank_tail, check_trailing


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
