"""OFF files: the ASCII reader (polygons of any size, comments) and the triangle writer (a colour per
face)."""

from __future__ import annotations

import os
import re
from typing import IO

import numpy as np

from ..errors import MeshError
from ..fileio import atomic_open
from ._extent import check_trailing, data_end
from ._polygons import group_polygons, tokens_as_numbers, uniform_faces
from ._writing import MARKER, text_rows

#: How every OFF written by :func:`write_off` begins.
SIGNATURE = f"OFF\n# {MARKER}\n".encode("ascii")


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


def declared_counts(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[int, int, int] | None:
    """``(vertices, faces, minimum file size)`` declared by an OFF header, or None without one."""
    parsed = _off_header(head.decode("ascii", errors="replace"))
    if parsed is None:
        return None
    _, n_vertices, n_faces, _ = parsed
    # "0 0 0\n" per vertex and "3 0 0 0\n" per face at the least
    return n_vertices, n_faces, 6 * n_vertices + 8 * n_faces - 1


def read_off(head: bytes, handle: IO[bytes], size: int, name: str) -> tuple[np.ndarray, list]:
    """Vertices and polygon blocks (see :mod:`._polygons`) of an ASCII OFF file.

    Only the declared vertex and face lines are read; after them only blank lines and comments
    may follow (:func:`._extent.check_trailing`).
    """
    if head.lstrip()[:3].upper() == b"OFF" and b"BINARY" in head[:64].upper().split(b"\n", 1)[0]:
        raise MeshError(f"{name}: binary OFF is not supported; convert it to PLY")
    if b"\0" in head:
        raise MeshError(f"{name}: not a text OFF file (it contains binary data)")
    header = _off_header(head.decode("ascii", errors="replace"))
    if header is None:
        _read_off_lines(_decode(head), name)  # raises, saying what is wrong with the header
        raise MeshError(f"{name}: no OFF header in the first {len(head)} bytes")
    _, n_vertices, n_faces, body = header
    end = data_end(handle, body, n_vertices + n_faces, name, comment=b"#")
    check_trailing(handle, end, size, name, f"{n_vertices} vertices and {n_faces} faces", comment=b"#")
    handle.seek(0)
    text = _decode(handle.read(end))
    header = _off_header(text)
    if header is not None and header[0].upper() == "OFF":
        fast = _read_off_fast(text, header, name)
        if fast is not None:
            return fast
    return _read_off_lines(text, name)


def _decode(data: bytes) -> str:
    try:
        return data.decode("ascii")
    except UnicodeDecodeError:
        return data.decode("utf-8", errors="replace")  # non-ASCII comments are harmless


def _read_off_fast(text: str, header: tuple[str, int, int, int], name: str) -> tuple[np.ndarray, list] | None:
    """Plain OFF with one polygon size and no colours, parsed by numpy in one pass."""
    _, n_vertices, n_faces, body = header
    if "#" in text[body:]:
        text = re.sub(r"#[^\n]*", " ", text[body:])
        body = 0
    values = tokens_as_numbers(text[body:])
    if values is None or len(values) < 3 * n_vertices:
        return None
    start = 3 * n_vertices
    if n_faces == 0:
        faces = np.zeros((0, 3), np.int64)
    else:
        faces = uniform_faces(values, start, n_faces)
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
    return vertices, group_polygons(counts, rows)


def _parse_vertex_lines(lines: list[str], name: str) -> np.ndarray:
    rows = [line.split()[:3] for line in lines]
    short = [i for i, r in enumerate(rows) if len(r) < 3]
    if short:
        raise MeshError(f"{name}: vertex {short[0]} has fewer than 3 coordinates")
    return np.array(rows, dtype=np.float64).reshape(len(rows), 3)


def write_off(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              colors: np.ndarray | None = None) -> None:
    """ASCII OFF of a triangle mesh: ``3 a b c`` per face, ``3 a b c r g b`` (0-255) with ``colors``.

    OFF has no other face attribute: a segmentation's labels show only through their colours.

    Parameters
    ----------
    path : str or path-like
        Written atomically (:func:`multinmf.fileio.atomic_open`).
    vertices : (n, 3) float array
        Written with 9 significant digits (what float32 holds).
    faces : (m, 3) int array
    colors : (m, 3) uint8 array, optional
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    with atomic_open(path) as handle:
        handle.write(f"{SIGNATURE.decode('ascii')}{len(vertices)} {len(faces)} 0\n")
        handle.write(text_rows("%.9g %.9g %.9g\n", vertices))
        if colors is None:
            handle.write(text_rows("3 %d %d %d\n", faces))
        else:
            handle.write(text_rows("3 %d %d %d %d %d %d\n", np.column_stack([faces, colors])))
