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
from contextvars import ContextVar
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


#: Renames deferred by :func:`staged_outputs`: (temporary file, target) pairs.
_STAGED: ContextVar[list[tuple[str, Path]] | None] = ContextVar("multinmf_staged_outputs", default=None)


@contextmanager
def staged_outputs() -> Iterator[None]:
    """Defer every :func:`atomic_open` rename in the block to its end: all outputs or none.

    Each output is written completely to a temporary file beside its target; only when the block
    finishes without error are they renamed onto their targets. An error or Ctrl-C inside the
    block removes the temporary files and leaves every target as it was.
    """
    pending: list[tuple[str, Path]] = []
    token = _STAGED.set(pending)
    try:
        yield
    except BaseException:
        for tmp, _ in pending:
            Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        _STAGED.reset(token)
    for i, (tmp, path) in enumerate(pending):
        try:
            os.replace(tmp, path)
        except OSError as err:
            for rest, _ in pending[i:]:
                Path(rest).unlink(missing_ok=True)
            raise MultinmfError(f"{path}: cannot write file ({err.strerror or err})") from None


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; rename it onto ``path`` only on success.

    Raises
    ------
    MultinmfError
        The directory is missing or not writable, ``path`` is a directory, or writing fails
        (e.g. the disk is full); the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    directory = _directory_of(path)
    if not directory.is_dir():
        raise MultinmfError(f"{path}: output directory {directory} does not exist")
    if path.is_dir():
        raise MultinmfError(f"{path}: is a directory, cannot write a file there")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except OSError as err:
        raise MultinmfError(f"{path}: cannot write here ({err.strerror or err})") from None
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)
        staged = _STAGED.get()
        if staged is None:
            os.replace(tmp, path)
        else:
            for i, (earlier, target) in enumerate(staged):
                if target == path:  # written twice in one block: the last version wins
                    Path(earlier).unlink(missing_ok=True)
                    del staged[i]
                    break
            staged.append((tmp, path))
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise MultinmfError(f"{path}: cannot write file ({err.strerror or err})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _directory_of(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


def check_output_paths(paths: list[str | os.PathLike], source: str | os.PathLike | None = None) -> None:
    """Refuse, before any work, output paths that could not be written.

    Each path must be in an existing, writable directory (checked by creating and removing a
    temporary file there), must not be a directory, must not be the input ``source``, and no
    two outputs may be the same file.

    Raises
    ------
    MultinmfError
        Naming the path and the problem.
    """
    source_path = None if source is None else Path(source).resolve()
    seen: dict[Path, Path] = {}
    probed: set[Path] = set()
    for raw in paths:
        path = Path(raw)
        resolved = path.resolve()
        if source_path is not None and (resolved == source_path or _same_file(path, source_path)):
            raise MultinmfError(f"{path}: output would overwrite the input mesh")
        if resolved in seen:
            raise MultinmfError(f"{path}: given as two outputs (also {seen[resolved]})")
        seen[resolved] = path
        directory = _directory_of(path)
        if not directory.exists():
            raise MultinmfError(f"{path}: output directory {directory} does not exist")
        if not directory.is_dir():
            raise MultinmfError(f"{path}: {directory} is not a directory")
        if path.is_dir():
            raise MultinmfError(f"{path}: is a directory, cannot write a file there")
        if directory.resolve() not in probed:
            try:
                fd, tmp = tempfile.mkstemp(prefix=".multinmf-probe.", suffix=".tmp", dir=directory)
                os.close(fd)
                os.unlink(tmp)
            except OSError as err:
                raise MultinmfError(f"{path}: cannot write to {directory} ({err.strerror or err})") from None
            probed.add(directory.resolve())


def check_output_directory(directory: str | os.PathLike) -> None:
    """Refuse an output directory (``--split-dir``) that exists as a file or cannot be made."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise MultinmfError(f"{directory}: exists and is not a directory")
    parent = directory
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise MultinmfError(f"{directory}: cannot create or write into it ({parent} is not writable)")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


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
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise MultinmfError(f"{path}: not a segmentation file (one integer label per line)") from None
    bad = ~np.isfinite(values) | (values != np.round(values)) | (np.abs(values) > 2**53)
    if bad.any():
        raise MultinmfError(f"{path}: label {int(np.argmax(bad))} is not an integer "
                            f"({text.split()[int(np.argmax(bad))]!r})")
    return values.astype(np.int64)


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
    text = json.dumps(_finite(data), indent=2, default=_json_default, allow_nan=False) + "\n"
    if str(path) == "-":
        sys.stdout.write(text)
        return
    with atomic_open(path) as handle:
        handle.write(text)


def _finite(value: Any) -> Any:
    """``value`` with NaN and infinite floats replaced by None (strict JSON has neither)."""
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(item) for item in value]
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        return _finite(value.tolist())
    return value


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
