"""Shared test helpers: where the shared data lives, and tiny hand-built meshes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

DATA = Path(os.environ.get("MULTINMF_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


def shared_file(relative: str) -> Path:
    """Path of a file of the shared data set; skips the test when it is absent."""
    path = DATA / relative
    if not path.exists():
        pytest.skip(f"shared data file {path} not found (set MULTINMF_DATA)")
    return path


def grid(nx: int = 4, ny: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A flat (nx x ny)-cell square grid in the z=0 plane, two triangles per cell."""
    xs, ys = np.meshgrid(np.arange(nx + 1, dtype=float), np.arange(ny + 1, dtype=float), indexing="ij")
    V = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    idx = np.arange(V.shape[0]).reshape(nx + 1, ny + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


def tetrahedron(offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed, outward-oriented tetrahedron shifted by ``offset`` along x."""
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float) + [offset, 0, 0]
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return V, F
