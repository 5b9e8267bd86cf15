"""Result output: ``.seg`` labels, coloured PLY, JSON summary, memberships, one mesh per segment.

Every writer is atomic: it writes a temporary file in the target directory and renames it over
the target, so an error or Ctrl-C leaves either the complete old file or the complete new one.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np

from .errors import MultinmfError
from .mesh import Mesh

# Tableau-like palette: distinct at a glance; further colours come from the golden-ratio hue walk.
_PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
    (174, 199, 232), (255, 187, 120), (152, 223, 138), (255, 152, 150), (197, 176, 213),
    (196, 156, 148), (247, 182, 210), (199, 199, 199), (219, 219, 141), (158, 218, 229),
], dtype=np.uint8)


def label_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB colours, one per label, distinct for the first 20."""
    if n <= len(_PALETTE):
        return _PALETTE[:n].copy()
    hue = (np.arange(n - len(_PALETTE)) * 0.618033988749895) % 1.0
    extra = _hsv_to_rgb(hue, 0.65, 0.9)
    return np.concatenate([_PALETTE, extra])


def _hsv_to_rgb(h: np.ndarray, s: float, v: float) -> np.ndarray:
    k = (np.array([5.0, 3.0, 1.0]) + 6.0 * h[:, None]) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.round(255 * rgb).astype(np.uint8)


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; rename it onto ``path`` only on success."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise MultinmfError(f"{path}: output directory {directory} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except OSError as err:
        raise MultinmfError(f"{path}: cannot write here ({err.strerror or err})") from None
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_seg(path: str | os.PathLike, labels: np.ndarray) -> None:
    """Write one integer label per line (the Princeton benchmark's ``.seg`` format)."""
    with atomic_open(path) as handle:
        handle.write("\n".join(map(str, np.asarray(labels, dtype=np.int64).tolist())) + "\n")


def read_seg(path: str | os.PathLike) -> np.ndarray:
    """Read a ``.seg`` file: (m,) int64 labels."""
    try:
        text = Path(path).read_text()
    except OSError as err:
        raise MultinmfError(f"{path}: cannot read segmentation ({err.strerror or err})") from None
    try:
        return np.array(text.split(), dtype=np.float64).astype(np.int64)
    except ValueError:
        raise MultinmfError(f"{path}: not a segmentation file (one integer label per line)") from None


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
    _write_ply(path, mesh.vertices, mesh.faces, colors, triangle_labels)


def _write_ply(path, vertices, faces, colors, labels) -> None:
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


def write_off(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh as ASCII OFF (vertices (n, 3) float, faces (m, 3) int)."""
    with atomic_open(path) as handle:
        handle.write(f"OFF\n{len(vertices)} {len(faces)} 0\n")
        np.savetxt(handle, vertices, fmt="%.9g")
        np.savetxt(handle, np.column_stack([np.full(len(faces), 3), faces]), fmt="%d")


def write_segment_meshes(directory: str | os.PathLike, mesh: Mesh, labels: np.ndarray, stem: str) -> list[Path]:
    """One PLY per segment, ``DIR/<stem>_segNN.ply``, each with only its own vertices."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    triangle_labels = np.asarray(labels, dtype=np.int64)[mesh.face_origin]
    colors = label_colors(int(triangle_labels.max()) + 1)
    width = max(2, len(str(int(triangle_labels.max()))))
    written = []
    for label in np.unique(triangle_labels):
        faces = mesh.faces[triangle_labels == label]
        used, local = np.unique(faces, return_inverse=True)
        path = directory / f"{stem}_seg{label:0{width}d}.ply"
        _write_ply(path, mesh.vertices[used], local.reshape(-1, 3),
                   np.broadcast_to(colors[label], (len(faces), 3)), np.full(len(faces), label))
        written.append(path)
    return written


def write_json(path: str | os.PathLike, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON; ``-`` writes to stdout."""
    text = json.dumps(data, indent=2, default=_json_default) + "\n"
    if str(path) == "-":
        sys.stdout.write(text)
        return
    with atomic_open(path) as handle:
        handle.write(text)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot serialise {type(value).__name__}")


def write_memberships(path: str | os.PathLike, memberships: np.ndarray) -> None:
    """Save the (k, m) soft memberships as a float32 ``.npy`` file."""
    with atomic_open(path, "wb") as handle:
        np.save(handle, np.asarray(memberships, dtype=np.float32), allow_pickle=False)
