"""Segmentation files (``.seg``): one integer label per face, the Princeton benchmark's format."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import MultinmfError
from ..fileio import atomic_open
from ..mesh import Mesh, dense_ids


def write_seg(path: str | os.PathLike, labels: np.ndarray) -> None:
    """Write one integer label per line (the Princeton benchmark's ``.seg`` format)."""
    write_seg_stream(path, [labels])


def write_seg_stream(path: str | os.PathLike, label_blocks: Iterable[np.ndarray]) -> None:
    """:func:`write_seg` of the labels of consecutive blocks of faces, one block at a time (the same
    bytes as ``write_seg`` of the blocks concatenated).

    Written atomically (:func:`multinmf.fileio.atomic_open`): an error, also one raised by
    ``label_blocks``, leaves no file behind.
    """
    with atomic_open(path, "wb") as handle:
        for labels in label_blocks:
            handle.write(seg_bytes(labels))


def seg_bytes(labels: np.ndarray) -> bytes:
    """The text of a ``.seg`` file, built with array operations (10M labels in well under a
    second; formatting every label in Python took seconds)."""
    labels = np.asarray(labels, dtype=np.int64).ravel()
    index, n_values = dense_ids(labels)
    values = np.empty(n_values, dtype=np.int64)
    values[index] = labels
    texts = [f"{value}\n".encode("ascii") for value in values.tolist()]
    table = np.frombuffer(b"".join(texts), dtype=np.uint8)
    length = np.array([len(text) for text in texts], dtype=np.int64)
    text_start = np.cumsum(length) - length
    line_length = length[index]
    line_start = np.cumsum(line_length) - line_length
    source = np.arange(int(line_length.sum())) + np.repeat(text_start[index] - line_start, line_length)
    return table[source].tobytes()


def read_seg(path: str | os.PathLike) -> np.ndarray:
    """Read a ``.seg`` file: (m,) int64 labels."""
    try:
        text = Path(path).read_bytes().decode("ascii")
    except OSError as err:
        raise MultinmfError(f"{path}: cannot read segmentation ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise MultinmfError(f"{path}: not a segmentation file (byte {err.start} is not ASCII text; "
                            "expected one integer label per line)") from None
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise MultinmfError(f"{path}: not a segmentation file (one integer label per line)") from None
    bad = ~np.isfinite(values) | (values != np.round(values)) | (np.abs(values) > 2**53)
    if bad.any():
        raise MultinmfError(f"{path}: label {int(np.argmax(bad))} is not an integer "
                            f"({text.split()[int(np.argmax(bad))]!r})")
    return values.astype(np.int64)


def read_seg_of(path: str | os.PathLike, mesh: Mesh) -> np.ndarray:
    """Read a ``.seg`` file of ``mesh``: (mesh.n_source_faces,) int64 labels, one per file face.

    Raises
    ------
    MultinmfError
        The file cannot be read, or holds another number of labels than ``mesh`` has faces.
    """
    labels = read_seg(path)
    if len(labels) != mesh.n_source_faces:
        raise MultinmfError(f"{path}: {len(labels)} labels for the {mesh.n_source_faces} faces of {mesh.name}")
    return labels
