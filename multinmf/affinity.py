"""Affinity from all-pairs distances, and the degrees that make it a Markov matrix.

The NMF never stores ``S = D^-1 A``: it keeps the symmetric ``A`` once and the degrees
``d = A 1``, and applies ``D^-1`` on the fly.
"""

from __future__ import annotations

import numpy as np

from .errors import ParameterError

AFFINITIES = ("reciprocal", "gaussian")
_BLOCK_ROWS_BYTES = 64 << 20


def _row_blocks(m: int, n_cols: int):
    rows = max(1, _BLOCK_ROWS_BYTES // (4 * max(n_cols, 1)))
    for start in range(0, m, rows):
        yield slice(start, min(m, start + rows))


def mean_finite_distance(G: np.ndarray) -> float:
    """Mean of the finite off-diagonal entries of ``G`` (the automatic Gaussian sigma)."""
    total, count = 0.0, 0
    for rows in _row_blocks(len(G), G.shape[1]):
        block = G[rows]
        finite = np.isfinite(block)
        total += float(block[finite].sum(dtype=np.float64))
        count += int(finite.sum())
    count -= len(G)  # the zero diagonal
    return total / count if count > 0 else 1.0


def affinity_inplace(G: np.ndarray, kind: str = "reciprocal", sigma: float | None = None) -> np.ndarray:
    """Turn distances into affinities, overwriting ``G``.

    Parameters
    ----------
    G : (m, m) float32 array
        Symmetric shortest-path distances, 0 on the diagonal, ``inf`` across components.
        Overwritten.
    kind : {"reciprocal", "gaussian"}
        ``reciprocal``: ``A_ij = 1 / G_ij`` (the paper's Eq. 2). The diagonal, where ``G`` is 0,
        is set to the row's largest off-diagonal affinity (the nearest face's), so a face is as
        similar to itself as to its closest neighbour instead of infinitely similar.
        ``gaussian``: ``A_ij = exp(-G_ij^2 / (2 sigma^2))``, 1 on the diagonal.
        Pairs in different components get 0 either way.
    sigma : float, optional
        Gaussian width in distance units; default the mean finite distance.

    Returns
    -------
    (m, m) float32 array
        ``G`` itself, now holding the affinity.
    """
    if kind not in AFFINITIES:
        raise ParameterError(f"affinity must be one of {AFFINITIES}, got {kind!r}")
    m = len(G)
    if kind == "gaussian":
        if sigma is None:
            sigma = mean_finite_distance(G)
        if not np.isfinite(sigma) or sigma <= 0:
            raise ParameterError(f"sigma must be a positive number, got {sigma}")
        scale = np.float32(-0.5 / sigma**2)
        for rows in _row_blocks(m, m):
            block = G[rows]
            np.square(block, out=block)
            block *= scale
            np.exp(block, out=block)
        return G
    diagonal = np.arange(m)
    for rows in _row_blocks(m, m):
        block = G[rows]
        local = diagonal[rows]
        block[local - rows.start, local] = np.inf
        with np.errstate(divide="ignore"):
            np.reciprocal(block, out=block)
        nearest = block.max(axis=1)
        block[local - rows.start, local] = np.where(nearest > 0, nearest, 1.0)
    return G


def degrees(A: np.ndarray) -> np.ndarray:
    """Row sums ``d = A 1`` as float64, (m,); strictly positive for the affinities above."""
    d = np.empty(len(A), dtype=np.float64)
    for rows in _row_blocks(len(A), A.shape[1]):
        d[rows] = A[rows].sum(axis=1, dtype=np.float64)
    return d
