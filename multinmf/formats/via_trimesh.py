"""STL, GLB and glTF files, read through trimesh (their faces are triangles already)."""

from __future__ import annotations

from pathlib import Path
from typing import IO

import numpy as np

from ..errors import MeshError


def declared_stl_counts(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[None, int, int] | None:
    """``(None, faces, file size)`` declared by a binary STL header; None for ASCII STL."""
    if len(head) >= 84:
        n_faces = int(np.frombuffer(head, "<u4", 1, 80)[0])
        binary = size == 84 + 50 * n_faces or not head.lstrip().startswith(b"solid")
        return (None, n_faces, 84 + 50 * n_faces) if binary else None
    return None


def read_trimesh(data: bytes, path: Path) -> tuple[np.ndarray, list]:
    """Vertices and one triangle block of the file at ``path``, loaded by trimesh (``data`` is unused)."""
    import trimesh

    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise MeshError(f"{path}: cannot parse {path.suffix[1:].upper()} file ({err})") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    return vertices, [(0, faces.reshape(-1, 3))] if len(faces) else []
