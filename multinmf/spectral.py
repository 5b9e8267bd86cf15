"""Spectral clustering baseline (Liu & Zhang 2004; Algorithm 1 of "Sparse NMF for mesh segmentation").

Given the symmetric face affinity ``A`` with degrees ``d = A 1``:

1. ``N = D^-1/2 A D^-1/2`` (same eigenvectors as the Markov matrix ``S = D^-1 A`` up to the
   scaling ``D^1/2``; eigenvalues in ``[-1, 1]``, the largest is 1 once per connected component);
2. the ``k`` eigenvectors of the ``k`` largest eigenvalues, as columns of an (m, k) matrix;
3. each row scaled to unit length (the embedding);
4. k-means on the rows.

``N`` is never stored for large meshes: ARPACK (``scipy.sparse.linalg.eigsh``) only needs
products ``N x = d^-1/2 * (A (d^-1/2 * x))``, computed in ``A``'s precision. Small meshes, and
any mesh on which ARPACK fails, use a dense ``scipy.linalg.eigh`` of one float64 copy of ``N``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, LinearOperator, eigsh
from sklearn.cluster import KMeans

from .affinity import degrees, row_blocks
from .errors import ParameterError
from .nmf import MEMBERSHIP_EPS, normalize_memberships
from .validation import MAX_SEED, check_integer

__all__ = ["SpectralResult", "spectral_segmentation", "eigengap_k", "DENSE_MAX_FACES"]

#: Up to this many faces the eigenvectors come from a dense ``eigh`` (8 m^2 bytes, ~0.05 s at
#: m = 500 on one thread) instead of ARPACK; ARPACK was faster from m = 300 on the synthetic
#: shapes (0.04 s against 0.3 s at m = 1500), so it takes everything larger.
DENSE_MAX_FACES = 500
#: Relative residual asked of ARPACK; products with a float32 ``A`` are accurate to ~1e-7.
ARPACK_TOL = 1e-5
#: ``A`` counts as symmetric when ``|A - A^T| <= SYMMETRY_RTOL * max(A)`` everywhere.
SYMMETRY_RTOL = 1e-5
#: Floor of the membership temperature: embedded points lie on the unit sphere (squared
#: distances in [0, 4]), so an absolute floor keeps exactly separated clusters finite.
_MIN_TEMPERATURE = 1e-12


@dataclass(frozen=True, eq=False)
class SpectralResult:
    """Result of :func:`spectral_segmentation`.

    Attributes
    ----------
    labels : (m,) int64 array
        k-means cluster of every face, in ``0..k-1`` (raw labels, no region post-processing).
    memberships : (k, m) float32 array
        Soft memberships from the k-means distances: column ``j`` is the softmax of
        ``-|x_j - c_r|^2 / T`` over the centres ``c_r``, with ``T`` the mean squared distance of
        the points to their own centre, floored at :data:`~multinmf.nmf.MEMBERSHIP_EPS` and
        renormalised. Columns sum to 1 and every entry is strictly positive; the largest entry
        of a column is the face's label.
    embedding : (m, k) float32 array
        Rows of the top-k eigenvector matrix of ``N``, each scaled to unit length (rows of
        zero norm stay zero).
    eigenvalues : (k,) float64 array
        The k largest eigenvalues of ``N = D^-1/2 A D^-1/2``, descending.
    """

    labels: np.ndarray
    memberships: np.ndarray
    embedding: np.ndarray
    eigenvalues: np.ndarray


def spectral_segmentation(A: np.ndarray, k: int, *, seed: int = 0, n_init: int = 10) -> SpectralResult:
    """Cluster the faces into ``k`` parts by spectral clustering of the affinity ``A``.

    Parameters
    ----------
    A : (m, m) float32 or float64 array
        Symmetric, finite, non-negative affinity with positive row sums (for instance
        ``prepare_affinity(mesh, affinity="gaussian").affinity``). Not modified. Disconnected
        graphs (zero blocks between components) are fine: every component adds an eigenvalue 1.
    k : int
        Number of clusters, ``1 <= k <= m``. ``k = 1`` puts every face in cluster 0.
    seed : int
        Seed of the ARPACK start vector and of k-means; equal seeds give equal results.
    n_init : int
        Number of k-means restarts (the best inertia is kept).

    Returns
    -------
    SpectralResult

    Raises
    ------
    ParameterError (a ValueError)
        ``A`` is not a square, symmetric, finite, non-negative matrix with positive row sums,
        or ``k``, ``seed`` or ``n_init`` is out of range.
    """
    A, d = _check_affinity(A)
    m = len(A)
    k = check_integer("k", k, 1)
    if k > m:
        raise ParameterError(f"k={k} exceeds the number of faces ({m})")
    seed = check_integer("seed", seed, 0, MAX_SEED)
    n_init = check_integer("n_init", n_init, 1)
    eigenvalues, vectors = _top_eigenpairs(A, d, k, seed)
    embedding = _unit_rows(vectors).astype(np.float32)
    kmeans = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(embedding)
    return SpectralResult(
        labels=kmeans.labels_.astype(np.int64),
        memberships=_soft_memberships(kmeans, embedding),
        embedding=embedding,
        eigenvalues=eigenvalues,
    )


def eigengap_k(A: np.ndarray, k_max: int = 12, k_min: int = 2) -> int:
    """Number of clusters suggested by the largest eigengap of ``N = D^-1/2 A D^-1/2``.

    Parameters
    ----------
    A : (m, m) float array
        Affinity, as for :func:`spectral_segmentation`.
    k_max : int
        Largest candidate; needs ``k_max < m`` (the gap at ``k`` uses ``lambda_{k+1}``).
    k_min : int
        Smallest candidate, ``1 <= k_min <= k_max``.

    Returns
    -------
    int
        The ``k`` in ``[k_min, k_max]`` maximising ``lambda_k - lambda_{k+1}`` (eigenvalues
        descending, 1-based); the smallest such ``k`` on ties.
    """
    A, d = _check_affinity(A)
    k_min = check_integer("k_min", k_min, 1)
    k_max = check_integer("k_max", k_max, k_min)
    if k_max >= len(A):
        raise ParameterError(f"k_max={k_max} must be smaller than the number of faces ({len(A)})")
    eigenvalues = _top_eigenpairs(A, d, k_max + 1, seed=0, vectors=False)[0]
    gaps = eigenvalues[k_min - 1:k_max] - eigenvalues[k_min:k_max + 1]
    return k_min + int(np.argmax(gaps))


# --------------------------------------------------------------------------- eigenpairs
def _top_eigenpairs(A: np.ndarray, d: np.ndarray, n: int, seed: int, vectors: bool = True
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """The ``n`` largest eigenvalues of ``N = D^-1/2 A D^-1/2`` (``d`` the (m,) degrees), float64,
    descending, and if asked their eigenvectors: (m, n) float64 columns, each signed so that its
    largest-magnitude entry is positive (ARPACK and LAPACK return arbitrary signs)."""
    inv_sqrt_d = 1.0 / np.sqrt(d)
    m = len(A)
    if m <= DENSE_MAX_FACES or n >= m - 1:  # eigsh needs n < m; that close, dense is as cheap
        values, V = _dense_eigenpairs(A, inv_sqrt_d, n, vectors)
    else:
        try:
            values, V = _arpack_eigenpairs(A, inv_sqrt_d, n, seed, vectors)
        except (ArpackNoConvergence, ArpackError) as error:
            warnings.warn(f"ARPACK failed ({error}); using a dense eigendecomposition of "
                          f"the {m}x{m} matrix instead", RuntimeWarning, stacklevel=3)
            values, V = _dense_eigenpairs(A, inv_sqrt_d, n, vectors)
    order = np.argsort(values)[::-1]
    values = values[order]
    if not vectors:
        return values, None
    V = V[:, order]
    strongest = np.abs(V).argmax(axis=0)
    V *= np.sign(V[strongest, np.arange(n)])
    return values, V


def _dense_eigenpairs(A, inv_sqrt_d, n, vectors):
    m = len(A)
    N = A.astype(np.float64)  # the one (m, m) temporary, scaled in place
    N *= inv_sqrt_d[:, None]
    N *= inv_sqrt_d[None, :]
    result = scipy.linalg.eigh(N, subset_by_index=[m - n, m - 1], eigvals_only=not vectors,
                               overwrite_a=True, check_finite=False)
    return result if vectors else (result, None)


def _arpack_eigenpairs(A, inv_sqrt_d, n, seed, vectors):
    v0 = np.random.default_rng(seed).uniform(-1.0, 1.0, size=len(A))
    result = eigsh(_normalized_operator(A, inv_sqrt_d), k=n, which="LA", v0=v0, tol=ARPACK_TOL,
                   return_eigenvectors=vectors)
    return result if vectors else (result, None)


def _normalized_operator(A: np.ndarray, inv_sqrt_d: np.ndarray) -> LinearOperator:
    """``N = D^-1/2 A D^-1/2`` as products with ``A`` in its own dtype (no (m, m) temporary)."""

    def matvec(x: np.ndarray) -> np.ndarray:
        scaled = (inv_sqrt_d * np.ravel(x)).astype(A.dtype)
        return inv_sqrt_d * (A @ scaled)

    return LinearOperator(A.shape, matvec=matvec, dtype=np.float64)


# --------------------------------------------------------------------------- clustering
def _unit_rows(V: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(V, axis=1, keepdims=True)
    return V / np.where(norms > 0, norms, 1.0)


def _soft_memberships(kmeans: KMeans, X: np.ndarray) -> np.ndarray:
    """Softmax of ``-squared distance / T`` over the centres, ``T`` the mean squared distance
    of the points to their own centre; returns (k, m) float32 columns summing to 1."""
    squared = kmeans.transform(X).astype(np.float64) ** 2  # (m, k)
    temperature = max(kmeans.inertia_ / len(X), _MIN_TEMPERATURE)
    logits = -(squared - squared.min(axis=1, keepdims=True)) / temperature
    return normalize_memberships(np.exp(logits).T, eps=MEMBERSHIP_EPS)


# --------------------------------------------------------------------------- validation
def _check_affinity(A) -> tuple[np.ndarray, np.ndarray]:
    """Check that ``A`` is a valid affinity; return it as float32/float64 with its (m,) degrees."""
    A = np.asarray(A)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise ParameterError(f"A must be a non-empty square (m, m) matrix, got shape {A.shape}")
    if not (np.issubdtype(A.dtype, np.floating) or np.issubdtype(A.dtype, np.integer)):
        raise ParameterError(f"A must hold real numbers, got dtype {A.dtype}")
    if A.dtype not in (np.float32, np.float64):
        A = A.astype(np.float32)
    largest = 0.0
    for rows in row_blocks(len(A), A.shape[1]):
        block = A[rows]
        if not np.all(np.isfinite(block)):
            raise ParameterError("A must be finite")
        if block.min() < 0:
            raise ParameterError(f"A must be non-negative (min entry {block.min():g})")
        largest = max(largest, float(block.max()))
    for rows in row_blocks(len(A), A.shape[1]):
        if np.max(np.abs(A[rows] - A[:, rows].T)) > SYMMETRY_RTOL * largest:
            raise ParameterError("A must be symmetric")
    d = degrees(A)
    empty = np.flatnonzero(d <= 0)
    if len(empty):
        raise ParameterError(f"A has {len(empty)} rows summing to zero (first: row {empty[0]}); "
                             "every face needs a positive affinity, at least to itself")
    return A, d
