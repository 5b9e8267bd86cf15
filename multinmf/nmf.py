"""Rank-k sparse NMF of an implicitly given (Markov) matrix.

This module factorises ``S ≈ W H`` with ``W (n, k) >= 0`` and ``H (k, m) >= 0``
by minimising the SNMF/R objective of Kim & Park (2007)::

    f(W, H) = 1/2 ||S - W H||_F^2 + mu/2 ||W||_F^2 + lam/2 sum_j ||h_j||_1^2

where ``h_j`` is column ``j`` of ``H`` and ``lam`` is called ``sparsity``.

The matrix is never formed: ``S = diag(row_scale) @ A`` with ``A`` a dense
(n, m) float32 array (typically a symmetric face-affinity matrix) and
``row_scale`` typically ``1 / A.sum(1)`` so that ``S`` is row-stochastic.
Only the products ``S H^T`` and ``W^T S`` are ever computed, each one a single
BLAS call against ``A`` with ``k`` right-hand sides, plus one blocked pass over
``A`` at the start for ``||S||_F^2``, the row sums and input validation. With
``approximation_rank`` the iterations read a low-rank ``Q T Q^T`` instead of ``A``
(:func:`symmetric_low_rank`).

Two solvers share the same API:

``"hals"`` (default)
    Vectorised hierarchical ALS (exact block-coordinate descent on the
    rows of ``W^T`` and of ``H``), with Gillis & Glineur (2012) style
    "accelerated" inner sweeps: after each expensive product, the cheap
    ``O(k^2 n)`` row sweeps are repeated until they stop making progress.
    Every row update is an exact minimisation, so ``f`` never increases.

``"anls"``
    The reference algorithm of the paper: alternating non-negative least
    squares on the augmented systems, each solved exactly by block principal
    pivoting (Kim & Park 2011, :func:`nnls_bpp`) through the normal
    equations, warm-started from the previous passive sets. The first
    iteration is a HALS pass, so that no factor is zeroed from the start.

Default regularisation
----------------------
Only the product ``mu * lam`` changes the shape of the solution: the gauge
``(W, H) -> (a W, H / a)`` maps the problem with ``(mu, lam)`` onto the one
with ``(mu a^2, lam / a^2)``, and memberships are normalised per column, so
the ratio ``mu / lam`` only fixes the scale of ``W`` against ``H``.  For a
block-structured row-stochastic ``S`` (entries ~ ``1 / block size``) the
dimensionless strength of the penalties is ``rho = sqrt(mu lam m / n) / c``,
``c`` the mean row sum of ``S`` (1 for a Markov matrix): at the
planted solution ``lam / ||w_r||^2 ~ mu / (H H^T)_rr ~ rho``, so an entry of
a column of ``H`` smaller than about ``rho`` times the column's dominant entry
is driven to zero.  :func:`default_regularization` picks ``rho = 1e-3`` and the
gauge in which the columns of ``H`` sum to ~1 and those of ``W`` to ~``c``::

    lam = rho * c^2 * k * n / m^2      (= rho k / n   for a square Markov S)
    mu  = rho * m / k                  (= rho n / k)

Fixed absolute values would not work across resolutions: the reference
choice ``mu = max(S)^2, lam = 0.01`` gives ``rho ~ 1e-4`` (no visible
sparsity) for a 30k-face Markov matrix.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
import scipy.linalg
from scipy.sparse.linalg import LinearOperator, svds

from .errors import ParameterError
from .validation import check_choice, check_integer, check_non_negative

__all__ = [
    "NMFResult",
    "sparse_nmf",
    "symmetric_matmul",
    "symmetric_low_rank",
    "objective",
    "nnls_bpp",
    "default_regularization",
    "normalize_memberships",
    "DEFAULT_RHO",
    "SOLVERS",
    "INITS",
    "SVDS",
    "MEMBERSHIP_EPS",
]

#: Dimensionless penalty strength used by :func:`default_regularization`.
DEFAULT_RHO: float = 1e-3
#: Floor applied to normalised memberships (before renormalisation).
MEMBERSHIP_EPS: float = 1e-6

SOLVERS = ("hals", "anls")
INITS = ("nndsvd", "random", "kmeans")
#: Truncated SVDs of NNDSVD: ARPACK (converged singular vectors), or a randomized range finder
#: (Halko, Martinsson & Tropp 2011: a few block products instead of ~4k + 30 single-vector ones).
SVDS = ("arpack", "randomized")
# Randomized SVD: columns beyond k in the sketch, and power iterations.
_RSVD_OVERSAMPLE = 10
_RSVD_POWER_ITER = 2
# HALS inner sweeps per product ("accelerated HALS"): at most this many ...
_HALS_MAX_INNER = 10
# ... and stop once ||dX||^2 of a sweep <= _HALS_INNER_EPS * ||dX||^2 of the first.
_HALS_INNER_EPS = 1e-2
# Rows of the panels of symmetric_matmul (the fastest of 256, 384 and 512 at 5000 faces and k = 6:
# 0.79x the time of square 256-row blocks with the product on the other side, and 0.65x one sgemm).
_SYMMETRIC_BLOCK = 384
# ... and the factor's rows are padded with zeros to a multiple of this: OpenBLAS's sgemm takes
# them four at a time and its kernels for a remainder of 1-3 rows are slower than a full four
# (k = 6 padded to 8: 0.84x the time of the product; 3 to 4: 0.63x). One row stays a matrix-vector
# product, which is faster still.
_FACTOR_ROWS_MULTIPLE = 4
# Elements of A (as float64) per block in the one-off validation / norm pass: 512 KiB, so that a
# block stays in L2 cache through its four reductions (whole rows per block: same sums at any size).
_BLOCK_ELEMS = 1 << 16


@dataclass(frozen=True)
class NMFResult:
    """Result of :func:`sparse_nmf`.

    Attributes
    ----------
    W : ndarray, shape (n, k), float64
        Non-negative basis.
    H : ndarray, shape (k, m), float64
        Raw non-negative coefficients (``S ≈ W @ H``).
    memberships : ndarray, shape (k, m), float32
        ``H`` with each column divided by its sum, floored at
        :data:`MEMBERSHIP_EPS` and renormalised: columns sum to 1 and all
        entries are strictly positive (safe for ``-log``).  All-zero columns
        of ``H`` become uniform ``1/k``.
    objective : ndarray, shape (n_iter + 1,), float64
        Objective after initialisation and after each iteration.
    n_iter : int
        Number of iterations performed.
    converged : bool
        True if the relative objective change fell below ``tol``.
    sparsity : float
        The ``lam`` actually used (resolved default if ``None`` was given).
    mu : float
        The ``mu`` actually used.
    solver : str
        ``"hals"`` or ``"anls"``.
    """

    W: np.ndarray
    H: np.ndarray
    memberships: np.ndarray
    objective: np.ndarray
    n_iter: int
    converged: bool = False
    sparsity: float = float("nan")
    mu: float = float("nan")
    solver: str = "hals"


# --------------------------------------------------------------------------
# Implicit matrix S = diag(row_scale) @ A
# --------------------------------------------------------------------------


def symmetric_matmul(A: np.ndarray, Xt: np.ndarray, block: int = _SYMMETRIC_BLOCK) -> np.ndarray:
    """``Xt @ A`` for a symmetric ``A (m, m)``, reading only the blocks on and above the diagonal.

    Each row panel ``P = A[rows, rows.start:]`` (the diagonal block and those right of it) adds
    ``Xt[:, rows.start:] @ P.T`` to the columns ``rows`` of the product and, while it is in cache,
    ``Xt[:, rows] @ P`` (without the diagonal block) to the columns right of them: about 55 % of
    the memory traffic of one matrix product at 5000 rows, in two BLAS calls a panel (a product of
    the wide operand ``Xt (k, m)`` with a panel, the faster orientation for small k; its rows padded
    with zeros to a multiple of four, which BLAS multiplies faster). The panels' products are in
    ``A.dtype``, their sums in float64.

    Parameters
    ----------
    A : (m, m) float array
        Symmetric (only the blocks on and above the diagonal are read).
    Xt : (k, m) array of ``A.dtype``
    block : int
        Rows of a panel.

    Returns
    -------
    (k, m) float64 array
    """
    m, k = len(A), len(Xt)
    padded = k if k == 1 else -(-k // _FACTOR_ROWS_MULTIPLE) * _FACTOR_ROWS_MULTIPLE
    if padded > k:
        Xt = np.concatenate([Xt, np.zeros((padded - k, m), Xt.dtype)])
    product = np.zeros((padded, m))
    for first in range(0, m, block):
        rows, right = slice(first, first + block), slice(first + block, m)
        panel = A[rows, first:]
        product[:, rows] += Xt[:, first:] @ panel.T
        if first + block < m:
            product[:, right] += Xt[:, rows] @ panel[:, block:]
    return product[:k]


class _ImplicitS:
    """Products with ``S = diag(row_scale) @ A`` without forming ``S`` (with ``blocked``, the
    products of the iterations by :func:`symmetric_matmul`)."""

    def __init__(self, A: np.ndarray, row_scale: np.ndarray | None, symmetric: bool, blocked: bool = False):
        self.A = A
        self.n, self.m = A.shape
        self.dtype = A.dtype
        self.rs = row_scale  # float64 (n,) or None
        self.symmetric = symmetric
        self.blocked = blocked

    def _times(self, X: np.ndarray) -> np.ndarray:
        """``A @ X`` for ``X (m, c)`` of ``A.dtype``; one column of a symmetric ``A`` by BLAS's
        ``symv``, which reads one triangle (ARPACK's products: 0.6x the time of ``gemv`` at 5000
        faces)."""
        if self.symmetric and X.shape[1] == 1:
            symv = scipy.linalg.blas.get_blas_funcs("symv", (self.A,))
            return symv(1.0, self.A.T, X[:, 0])[:, None]  # A.T: the same matrix, in Fortran order
        return self.A @ X

    def S_Ht(self, H: np.ndarray) -> np.ndarray:
        """``S @ H.T`` for ``H (k, m)``; returns (n, k) float64."""
        if self.blocked:
            P = symmetric_matmul(self.A, np.ascontiguousarray(H, dtype=self.dtype)).T
        else:
            Hc = np.ascontiguousarray(H, dtype=self.dtype)
            P = self._times(Hc.T).astype(np.float64)
        if self.rs is not None:
            P *= self.rs[:, None]
        return P

    def Wt_S(self, Wt: np.ndarray) -> np.ndarray:
        """``W.T @ S`` given ``Wt = W.T (k, n)``; returns (k, m) float64."""
        X = Wt * self.rs[None, :] if self.rs is not None else Wt
        if self.blocked:
            return symmetric_matmul(self.A, np.ascontiguousarray(X, dtype=self.dtype))
        # (n, k) C-ordered operand: the fastest layouts for sgemm with C-ordered A.
        Xn = np.ascontiguousarray(X.T, dtype=self.dtype)
        if self.symmetric:
            P = self._times(Xn)  # = A^T (rs W)   (n, k)
            return np.ascontiguousarray(P.T, dtype=np.float64)
        return np.ascontiguousarray(Xn.T @ self.A, dtype=np.float64)

    # ----- LinearOperator pieces for svds (float64 in/out, A.dtype inside)
    def matmat(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X)
        vec = X.ndim == 1
        X2 = X.reshape(self.m, -1)
        P = self._times(np.ascontiguousarray(X2, dtype=self.dtype)).astype(np.float64)
        if self.rs is not None:
            P *= self.rs[:, None]
        return P.ravel() if vec else P

    def rmatmat(self, Y: np.ndarray) -> np.ndarray:
        Y = np.asarray(Y)
        vec = Y.ndim == 1
        Y2 = Y.reshape(self.n, -1)
        if self.rs is not None:
            Y2 = Y2 * self.rs[:, None]
        Y2 = np.ascontiguousarray(Y2, dtype=self.dtype)
        if self.symmetric:
            P = self._times(Y2)
        else:
            P = (Y2.T @ self.A).T
        P = P.astype(np.float64)
        return P.ravel() if vec else P

    def operator(self) -> LinearOperator:
        return LinearOperator(
            (self.n, self.m),
            matvec=self.matmat,
            rmatvec=self.rmatmat,
            matmat=self.matmat,
            rmatmat=self.rmatmat,
            dtype=np.float64,
        )

    def dense(self) -> np.ndarray:
        """Explicit ``S`` (float64). Only used when ``min(n, m)`` is tiny."""
        S = np.asarray(self.A, dtype=np.float64)
        return S * self.rs[:, None] if self.rs is not None else S.copy()


class _LowRankS(_ImplicitS):
    """Products with ``S = diag(row_scale) @ Q T Q^T``, a rank-r approximation of a symmetric
    ``A`` (:func:`symmetric_low_rank`): three thin products instead of a pass over ``A``."""

    def __init__(self, A: np.ndarray, row_scale: np.ndarray | None, rank: int, rng: np.random.Generator):
        super().__init__(A, row_scale, symmetric=True)
        self.Q, self.T = symmetric_low_rank(A, rank, rng)

    def _times(self, X: np.ndarray) -> np.ndarray:
        return self.Q @ (self.T @ (self.Q.T @ X))


def symmetric_low_rank(A: np.ndarray, rank: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(Q, T)`` with ``A ≈ Q T Q^T`` for a symmetric ``A``, by a randomized range finder.

    ``Q`` is an orthonormal basis of ``A^2 G`` (``G`` an (m, rank) Gaussian matrix: one power
    iteration), ``T = Q^T A Q`` (Halko, Martinsson & Tropp 2011, algorithms 4.3 and 5.3): three
    products of ``A`` with ``rank`` columns and one QR.

    Parameters
    ----------
    A : (m, m) float array
        Symmetric.
    rank : int
        Columns of ``Q``, ``<= m``.
    rng : numpy.random.Generator
        Draws ``G``.

    Returns
    -------
    Q : (m, rank) array of ``A.dtype``
    T : (rank, rank) array of ``A.dtype``, symmetric
    """
    Y = A @ rng.standard_normal((len(A), rank)).astype(A.dtype)
    Y /= np.maximum(np.linalg.norm(Y, axis=0), np.finfo(A.dtype).tiny)
    Q = np.linalg.qr(A @ Y)[0]
    T = Q.T @ (A @ Q)
    return Q, (T + T.T) / 2


def _scan(A: np.ndarray, rs: np.ndarray | None) -> tuple[float, float]:
    """One blocked pass over ``A``: returns ``(||S||_F^2, sum(S))``.

    Also validates that ``A`` is finite and non-negative.
    """
    n, m = A.shape
    step = max(1, _BLOCK_ELEMS // max(m, 1))
    sq = np.empty(n)
    rsum = np.empty(n)
    amin = np.inf
    for i0 in range(0, n, step):
        blk = np.asarray(A[i0 : i0 + step], dtype=np.float64)
        sq[i0 : i0 + step] = np.einsum("ij,ij->i", blk, blk)
        rsum[i0 : i0 + step] = blk.sum(axis=1)
        amin = min(amin, float(blk.min())) if blk.size else amin
    if not (np.all(np.isfinite(sq)) and np.all(np.isfinite(rsum))):
        raise ParameterError("A must contain only finite values")
    if amin < 0:
        raise ParameterError(f"A must be non-negative (min entry {amin:g})")
    if rs is None:
        return float(sq.sum()), float(rsum.sum())
    return float(np.dot(rs * rs, sq)), float(np.dot(rs, rsum))


# --------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------


def _check_A(A) -> np.ndarray:
    A = np.asarray(A)
    if A.ndim != 2:
        raise ParameterError(f"A must be a 2-D array, got shape {A.shape}")
    if A.shape[0] < 1 or A.shape[1] < 1:
        raise ParameterError(f"A must be non-empty, got shape {A.shape}")
    if A.dtype not in (np.float32, np.float64):
        A = A.astype(np.float32)
    return A


def _check_row_scale(row_scale, n: int) -> np.ndarray | None:
    if row_scale is None:
        return None
    rs = np.asarray(row_scale, dtype=np.float64)
    if rs.shape != (n,):
        raise ParameterError(f"row_scale must have shape ({n},), got {rs.shape}")
    if not np.all(np.isfinite(rs)):
        raise ParameterError("row_scale must be finite (zero rows of A give 1/0 = inf)")
    if np.any(rs < 0):
        raise ParameterError("row_scale must be non-negative")
    return rs


def _check_factors(W, H, n: int, m: int, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    W = np.asarray(W, dtype=np.float64)
    H = np.asarray(H, dtype=np.float64)
    if W.ndim != 2 or H.ndim != 2:
        raise ParameterError("W and H must be 2-D arrays")
    kk = W.shape[1] if k is None else k
    if W.shape != (n, kk) or H.shape != (kk, m):
        raise ParameterError(
            f"W and H must have shapes ({n}, {kk}) and ({kk}, {m}); got {W.shape} and {H.shape}"
        )
    if not (np.all(np.isfinite(W)) and np.all(np.isfinite(H))):
        raise ParameterError("W and H must be finite")
    if W.min(initial=0.0) < 0 or H.min(initial=0.0) < 0:
        raise ParameterError("W and H must be non-negative")
    return W, H


def default_regularization(
    n: int, m: int, k: int, mean_row_sum: float = 1.0, rho: float = DEFAULT_RHO
) -> tuple[float, float]:
    """Scale-aware default ``(sparsity, mu)``.

    Parameters
    ----------
    n, m : int
        Shape of ``S``.
    k : int
        Rank.
    mean_row_sum : float
        Mean row sum ``c`` of ``S`` (1 for a row-stochastic matrix).
    rho : float
        Dimensionless strength: roughly, coefficients smaller than ``rho``
        times the dominant coefficient of a column of ``H`` are zeroed, and
        both ``W`` and ``H`` are shrunk by about ``1 / (1 + rho)``.

    Returns
    -------
    sparsity, mu : float
        ``lam = rho c^2 k n / m^2`` and ``mu = rho m / k`` (see module docs).
    """
    c = float(mean_row_sum)
    lam = rho * c * c * k * n / float(m) ** 2
    mu = rho * m / float(k)
    return float(lam), float(mu)


# --------------------------------------------------------------------------
# Memberships
# --------------------------------------------------------------------------


def normalize_memberships(H: np.ndarray, eps: float = MEMBERSHIP_EPS) -> np.ndarray:
    """Column-normalise ``H`` into strictly positive memberships.

    Parameters
    ----------
    H : ndarray, shape (k, m)
        Non-negative coefficients.
    eps : float
        Floor applied after the first normalisation.

    Returns
    -------
    ndarray, shape (k, m), float32
        Columns sum to 1 (to float32 precision), all entries ``> 0``.
        All-zero columns become uniform ``1/k``.
    """
    H = np.asarray(H, dtype=np.float64)
    k = H.shape[0]
    H = np.maximum(H, 0.0)
    s = H.sum(axis=0)
    zero = ~(s > 0)
    M = H / np.where(zero, 1.0, s)[None, :]
    M[:, zero] = 1.0 / k
    np.maximum(M, eps, out=M)
    M /= M.sum(axis=0, keepdims=True)
    return M.astype(np.float32)


# --------------------------------------------------------------------------
# NNLS by block principal pivoting
# --------------------------------------------------------------------------


def _solve_grouped(CtC: np.ndarray, CtB: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Solve ``CtC[F_j, F_j] x = CtB[F_j, j]`` for all columns ``j``.

    Columns sharing the same passive set ``F[:, j]`` are solved together
    with one Cholesky factorisation. Entries outside ``F`` are zero.
    """
    k, r = CtB.shape
    X = np.zeros((k, r))
    if r == 0:
        return X
    if k <= 62:
        codes = (F.astype(np.int64) << np.arange(k, dtype=np.int64)[:, None]).sum(axis=0)
        _, inv = np.unique(codes, return_inverse=True)
    else:
        _, inv = np.unique(F.T, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    bounds = np.flatnonzero(np.diff(inv[order])) + 1
    for cols in np.split(order, bounds):
        ii = np.flatnonzero(F[:, cols[0]])
        if ii.size == 0:
            continue
        sub = CtC[np.ix_(ii, ii)]
        rhs = CtB[np.ix_(ii, cols)]
        try:
            sol = scipy.linalg.cho_solve(scipy.linalg.cho_factor(sub, check_finite=False), rhs,
                                         check_finite=False)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(sub, rhs, rcond=None)[0]
        X[np.ix_(ii, cols)] = sol
    return X


def nnls_bpp(
    CtC: np.ndarray,
    CtB: np.ndarray,
    *,
    passive_init: np.ndarray | None = None,
    max_iter: int | None = None,
) -> np.ndarray:
    """Multi-right-hand-side NNLS by block principal pivoting.

    Solves, for every column ``j`` independently,
    ``min_{x >= 0} 1/2 x^T CtC x - CtB[:, j]^T x``, i.e.
    ``min_{x >= 0} ||C x - b_j||`` given only the normal equations
    ``CtC = C^T C`` and ``CtB = C^T B`` (Kim & Park 2011, Alg. 2 with the
    column grouping of their ``nnlsm_blockpivot``).  Columns that share the
    same passive set are solved with one factorisation.

    Parameters
    ----------
    CtC : ndarray, shape (k, k)
        Symmetric positive (semi-)definite Gram matrix.
    CtB : ndarray, shape (k, r) or (k,)
        Right-hand sides.
    passive_init : ndarray of bool, shape (k, r), optional
        Initial passive sets (e.g. ``X_prev > 0``) for warm starts.
    max_iter : int, optional
        Cap on pivoting rounds (default ``5 k + 20``); columns still
        infeasible when it is hit are returned as they are, with a warning.

    Returns
    -------
    X : ndarray, shape (k, r) or (k,), float64
        Non-negative solution.
    """
    CtC = np.asarray(CtC, dtype=np.float64)
    CtB = np.asarray(CtB, dtype=np.float64)
    vec = CtB.ndim == 1
    if vec:
        CtB = CtB[:, None]
    k, r = CtB.shape
    if CtC.shape != (k, k):
        raise ParameterError(f"CtC must have shape ({k}, {k}), got {CtC.shape}")
    if max_iter is None:
        max_iter = 5 * k + 20

    # relative tolerances (per column) for "numerically zero"
    scale_b = np.abs(CtB).max(axis=0, initial=0.0)
    tol_y = 1e-11 * scale_b
    dmax = max(float(np.max(np.diag(CtC), initial=0.0)), np.finfo(float).tiny)
    tol_x = 1e-11 * scale_b / dmax

    if passive_init is None:
        F = np.zeros((k, r), dtype=bool)
        X = np.zeros((k, r))
        Y = -CtB.copy()
    else:
        F = np.array(passive_init, dtype=bool, copy=True).reshape(k, r)
        X = _solve_grouped(CtC, CtB, F)
        Y = CtC @ X - CtB
    Y[F] = 0.0

    def violations(Xs, Ys, Fs, ty, tx):
        nonopt = (Ys < -ty) & ~Fs
        infea = (Xs < -tx) & Fs
        return nonopt, infea

    nonopt, infea = violations(X, Y, F, tol_y, tol_x)
    not_good = nonopt.sum(axis=0) + infea.sum(axis=0)
    cols = np.flatnonzero(not_good > 0)
    p_bar = 3
    P = np.full(r, p_bar)
    ninf = np.full(r, k + 1)
    it = 0
    while cols.size:
        it += 1
        if it > max_iter:
            warnings.warn(
                f"nnls_bpp: {cols.size} column(s) not converged after {max_iter} rounds",
                RuntimeWarning,
                stacklevel=2,
            )
            break
        ng = not_good[cols]
        c1 = ng < ninf[cols]
        c2 = ~c1 & (P[cols] >= 1)
        c3 = ~c1 & ~c2
        P[cols[c1]] = p_bar
        ninf[cols[c1]] = ng[c1]
        P[cols[c2]] -= 1
        viol = nonopt[:, cols] | infea[:, cols]  # (k, |cols|)
        flip = viol & (c1 | c2)[None, :]
        if c3.any():
            # backup rule: flip only the largest-index violating variable
            j3 = np.flatnonzero(c3)
            last = k - 1 - np.argmax(viol[::-1, j3], axis=0)
            flip[last, j3] = True
        Fc = F[:, cols] ^ flip
        F[:, cols] = Fc
        Bc = CtB[:, cols]
        Xc = _solve_grouped(CtC, Bc, Fc)
        Yc = CtC @ Xc - Bc
        Yc[Fc] = 0.0
        X[:, cols] = Xc
        Y[:, cols] = Yc
        no, inf_ = violations(Xc, Yc, Fc, tol_y[cols], tol_x[cols])
        nonopt[:, cols] = no
        infea[:, cols] = inf_
        not_good[cols] = no.sum(axis=0) + inf_.sum(axis=0)
        cols = cols[not_good[cols] > 0]
    np.maximum(X, 0.0, out=X)
    return X[:, 0] if vec else X


# --------------------------------------------------------------------------
# Inner solvers for  min_{X >= 0} 1/2 tr(X^T C X) - tr(B^T X)   (rows of X)
# --------------------------------------------------------------------------


def _hals_rows(X: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
    """Accelerated HALS on the rows of ``X (k, p)`` in place.

    Each row update ``x_r = [(b_r - sum_{l != r} C_rl x_l) / C_rr]_+`` is the
    exact minimiser over that row, so the block objective never increases.
    """
    k = X.shape[0]
    diag = np.diag(C).copy()
    floor = max(1e-12 * float(diag.mean()), 1e-300)
    den = np.maximum(diag, floor)
    first = None
    old, num = np.empty(X.shape[1]), np.empty(X.shape[1])  # reused by every row update
    for _ in range(_HALS_MAX_INNER):
        delta = 0.0
        for r in range(k):
            row = X[r]
            old[:] = row
            np.matmul(C[r], X, out=num)
            np.subtract(B[r], num, out=num)
            num += diag[r] * old
            num /= den[r]
            np.maximum(num, 0.0, out=row)
            old -= row
            delta += float(old @ old)
        if first is None:
            first = delta
        if delta <= _HALS_INNER_EPS * first or first == 0.0:
            break


def _anls_rows(X: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
    """Exact NNLS block solve (BPP), warm-started from ``X > 0``, in place."""
    k = C.shape[0]
    ridge = 1e-12 * max(float(np.trace(C)) / k, 1e-300)
    Cr = C + ridge * np.eye(k)
    X[...] = nnls_bpp(Cr, B, passive_init=X > 0)


# --------------------------------------------------------------------------
# Objective
# --------------------------------------------------------------------------


def _objective_from_terms(
    normS2: float, WtS: np.ndarray, WtW: np.ndarray, HHt: np.ndarray, H: np.ndarray, lam: float, mu: float
) -> float:
    """``f`` from ``||S||^2``, ``W^T S`` (for the current ``W``), the Gram matrices ``W^T W`` and
    ``H H^T`` (k, k) the solver also needs for its updates, and ``H``."""
    cross = float(np.einsum("ij,ij->", WtS, H))
    fit = normS2 - 2.0 * cross + float(np.einsum("ij,ij->", WtW, HHt))
    fit = max(fit, 0.0)
    l1 = np.abs(H).sum(axis=0)
    return 0.5 * fit + 0.5 * mu * float(np.trace(WtW)) + 0.5 * lam * float(l1 @ l1)


def objective(
    A: np.ndarray,
    W: np.ndarray,
    H: np.ndarray,
    *,
    row_scale: np.ndarray | None = None,
    sparsity: float,
    mu: float,
    symmetric: bool = False,
) -> float:
    """Evaluate ``f(W, H)`` for ``S = diag(row_scale) @ A`` without forming ``S``.

    Parameters
    ----------
    A : ndarray, shape (n, m)
        Non-negative dense matrix (float32 or float64).
    W : ndarray, shape (n, k)
    H : ndarray, shape (k, m)
    row_scale : ndarray, shape (n,), optional
        ``S = row_scale[:, None] * A``; ``None`` means ``S = A``.
    sparsity : float
        ``lam`` (use ``result.sparsity`` to reproduce a run with defaults).
    mu : float
        ``mu`` (use ``result.mu``).
    symmetric : bool
        ``A`` is symmetric (only selects the faster product layout).

    Returns
    -------
    float
        ``1/2 ||S - WH||_F^2 + mu/2 ||W||_F^2 + sparsity/2 sum_j ||h_j||_1^2``,
        computed as in :func:`sparse_nmf` (float32 products for float32 ``A``).
    """
    A = _check_A(A)
    n, m = A.shape
    rs = _check_row_scale(row_scale, n)
    lam = check_non_negative("sparsity", sparsity)
    mu = check_non_negative("mu", mu)
    W, H = _check_factors(W, H, n, m)
    if symmetric and n != m:
        raise ParameterError("symmetric=True requires a square A")
    op = _ImplicitS(A, rs, bool(symmetric))
    normS2, _ = _scan(A, rs)
    Wt = np.ascontiguousarray(W.T)
    return _objective_from_terms(normS2, op.Wt_S(Wt), Wt @ Wt.T, H @ H.T, H, lam, mu)


# --------------------------------------------------------------------------
# Initialisation
# --------------------------------------------------------------------------


def _init_random(n, m, k, mean_S, rng) -> tuple[np.ndarray, np.ndarray]:
    avg = np.sqrt(max(mean_S, 0.0) / k)
    if avg == 0:
        avg = 1.0
    W = avg * np.abs(rng.standard_normal((n, k)))
    H = avg * np.abs(rng.standard_normal((k, m)))
    return W, H


def _init_kmeans(op: _ImplicitS, k: int, mean_S: float, rng, n_iter: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """k-means of the rows of ``S`` (k-means++ seeding from ``rng``, then Lloyd iterations).

    ``H`` = the k centroids, ``W`` = the one-hot assignments with its zeros filled with a small
    fraction of ``mean(S)``: ``W H`` is the k-means approximation of ``S``. Distances come from
    products with ``S`` (``||s_i - c||^2 = ||s_i||^2 - 2 s_i . c + ||c||^2``), so no (n, m)
    temporary is formed.
    """
    n = op.n
    A = op.A
    scale = op.rs if op.rs is not None else np.ones(n)
    row_norm2 = np.einsum("ij,ij->i", A, A, dtype=np.float64) * scale**2
    chosen = [int(rng.integers(n))]
    closest = np.full(n, np.inf)
    for _ in range(1, k):  # D^2 sampling: each new centre is a row of S
        c = chosen[-1]
        dots = (A @ A[c]).astype(np.float64) * scale * scale[c]
        closest = np.minimum(closest, np.maximum(row_norm2 - 2 * dots + row_norm2[c], 0.0))
        total = closest.sum()
        chosen.append(int(rng.choice(n, p=closest / total)) if total > 0 else int(rng.integers(n)))
    onehot = np.zeros((k, n))
    onehot[np.arange(k), chosen] = 1.0
    centres = op.Wt_S(onehot)  # (k, m): the chosen rows of S
    assign = None
    for _ in range(n_iter):
        d2 = np.sum(centres**2, axis=1)[None, :] - 2 * op.S_Ht(centres)  # + ||s_i||^2, same per row
        new = np.argmin(d2, axis=1)
        if assign is not None and np.array_equal(new, assign):
            break
        assign = new
        counts = np.bincount(assign, minlength=k)
        onehot = np.zeros((k, n))
        onehot[assign, np.arange(n)] = 1.0
        empty = counts == 0
        counts[empty] = 1
        update = op.Wt_S(onehot) / counts[:, None]
        centres = np.where(empty[:, None], centres, update)  # an emptied cluster keeps its centre
    W = np.zeros((n, k))
    W[np.arange(n), assign] = 1.0
    W[W == 0] = 1e-2 * max(mean_S, np.finfo(float).tiny)
    H = np.maximum(centres, 0.0)
    return W, H


def _randomized_svd(op: _ImplicitS, k: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top-``k`` singular triplets of ``S`` from a randomized range finder with power iterations.

    Returns ``U (n, k)``, ``s (k,)`` (descending) and ``Vt (k, m)``, from ``2 + 2 *
    _RSVD_POWER_ITER`` products of ``S`` or ``S^T`` with ``k + _RSVD_OVERSAMPLE`` columns.
    """
    width = min(k + _RSVD_OVERSAMPLE, op.n, op.m)
    Y = op.matmat(rng.standard_normal((op.m, width)))  # (n, width)
    # No QR between the products, only column scaling (the span is what counts): with two power
    # iterations the k-th direction is damped by (s_k / s_1)^5 only (1e-3 to 1e-2 on mesh
    # affinities), far above float32 rounding, and each small QR is a round of BLAS threads that
    # costs more than a product on a busy machine.
    for _ in range(_RSVD_POWER_ITER):
        Y = op.matmat(op.rmatmat(Y))
        Y /= np.maximum(np.linalg.norm(Y, axis=0), np.finfo(float).tiny)
    Q = np.linalg.qr(Y)[0]
    Ub, s, Vt = np.linalg.svd(op.rmatmat(Q).T, full_matrices=False)  # of Q^T S (width, m)
    return (Q @ Ub)[:, :k], s[:k], Vt[:k]


def _init_nndsvd(op: _ImplicitS, k: int, mean_S: float, rng, svd: str = "arpack") -> tuple[np.ndarray, np.ndarray]:
    """NNDSVD (Boutsidis & Gallopoulos 2008), zeros filled with ``mean(S)``.

    The fill is the ``'nndsvda'`` variant of scikit-learn: every exact zero of
    ``W`` and ``H`` is replaced by the mean entry of ``S`` (so that HALS/ANLS
    start from a strictly positive point). ``svd`` is one of :data:`SVDS`.
    """
    n, m = op.n, op.m
    p = min(n, m)
    if p <= max(2 * k + 2, 16):
        # thin matrix: a dense SVD is cheap (p x max(n, m) doubles)
        U, s, Vt = np.linalg.svd(op.dense(), full_matrices=False)
        U, s, Vt = U[:, :k], s[:k], Vt[:k]
    elif svd == "randomized":
        U, s, Vt = _randomized_svd(op, k, rng)
    else:
        v0 = rng.uniform(-1.0, 1.0, size=p)
        U, s, Vt = svds(op.operator(), k=k, v0=v0, tol=1e-5, solver="arpack")
        order = np.argsort(s)[::-1]
        U, s, Vt = U[:, order], s[order], Vt[order]
    s = np.maximum(s, 0.0)
    # component 0: the Perron-like vector, sign-fixed by abs
    # components >= 1: dominant of the (positive, negative) parts, vectorised
    xp, xn = np.maximum(U, 0), np.maximum(-U, 0)
    yp, yn = np.maximum(Vt, 0), np.maximum(-Vt, 0)
    nxp, nxn = np.linalg.norm(xp, axis=0), np.linalg.norm(xn, axis=0)
    nyp, nyn = np.linalg.norm(yp, axis=1), np.linalg.norm(yn, axis=1)
    mp, mn = nxp * nyp, nxn * nyn
    pos = mp >= mn
    pos[0] = True
    x = np.where(pos[None, :], xp, xn)
    y = np.where(pos[:, None], yp, yn)
    nx = np.where(pos, nxp, nxn)
    ny = np.where(pos, nyp, nyn)
    sig = np.where(pos, mp, mn)
    x[:, 0], y[0] = np.abs(U[:, 0]), np.abs(Vt[0])
    nx[0], ny[0], sig[0] = 1.0, 1.0, 1.0  # singular vectors have unit norm
    tiny = np.finfo(float).tiny
    lam = np.sqrt(s * sig)
    W = x * (lam / np.maximum(nx, tiny))[None, :]
    H = y * (lam / np.maximum(ny, tiny))[:, None]
    fill = mean_S if mean_S > 0 else 1.0
    W[W == 0] = fill
    H[H == 0] = fill
    return W, H


# --------------------------------------------------------------------------
# Main entry point
# --------------------------------------------------------------------------


def sparse_nmf(
    A: np.ndarray,
    k: int,
    *,
    row_scale: np.ndarray | None = None,
    symmetric: bool = False,
    sparsity: float | None = None,
    mu: float | None = None,
    solver: Literal["hals", "anls"] = "hals",
    init: Literal["nndsvd", "random", "kmeans"] | tuple[np.ndarray, np.ndarray] = "nndsvd",
    svd: Literal["arpack", "randomized"] = "arpack",
    blocked: bool = False,
    approximation_rank: int | None = None,
    max_iter: int = 200,
    tol: float = 1e-3,
    seed: int | None = 0,
    on_iteration: Callable[[int], object] | None = None,
) -> NMFResult:
    """Sparse NMF (SNMF/R) ``S ≈ W H`` of ``S = diag(row_scale) @ A``.

    Minimises ``1/2 ||S - WH||_F^2 + mu/2 ||W||_F^2 + sparsity/2 sum_j ||h_j||_1^2``
    over ``W >= 0, H >= 0`` without ever forming ``S`` or any (n, m)
    temporary.

    Parameters
    ----------
    A : ndarray, shape (n, m)
        Dense non-negative matrix, float32 (recommended) or float64; other
        dtypes are converted to float32.  Products with ``A`` are done in
        ``A.dtype``; all small (k-sized) algebra in float64.
    k : int
        Rank, ``1 <= k <= min(n, m)``.
    row_scale : ndarray, shape (n,), optional
        ``S = row_scale[:, None] * A`` (e.g. ``1 / A.sum(1)`` for a Markov
        matrix). ``None`` means ``S = A``.
    symmetric : bool
        Declare ``A`` symmetric (``n == m``); ``W^T S`` is then computed as
        ``(A @ (row_scale * W)).T``, which is ~2x faster for C-ordered ``A``.
        A random sample of entries is checked.
    sparsity : float, optional
        ``lam >= 0``. ``None``: :func:`default_regularization` (``rho = 1e-3``).
    mu : float, optional
        ``mu >= 0``. ``None``: :func:`default_regularization`.
    solver : {"hals", "anls"}
        ``"hals"``: accelerated hierarchical ALS (fast, default).
        ``"anls"``: alternating NNLS by block principal pivoting (reference).
    init : {"nndsvd", "random", "kmeans"} or (W0, H0)
        ``"nndsvd"``: NNDSVD from a truncated SVD of ``S`` (ARPACK ``svds``
        on an implicit operator, start vector from ``seed``), zeros filled
        with ``mean(S)`` (sklearn's ``'nndsvda'``).  ``"random"``:
        ``|N(0,1)| * sqrt(mean(S) / k)`` from ``np.random.default_rng(seed)``.
        ``"kmeans"``: k-means of the rows of ``S`` with seeded k-means++ centres
        (``H`` = centroids, ``W`` = assignments).
        A tuple gives explicit starting factors of shapes (n, k) and (k, m)
        (warm starts); they are copied.
    svd : {"arpack", "randomized"}
        The truncated SVD of ``"nndsvd"``: ARPACK, or a randomized range finder
        (about 6 block products instead of ~4k + 30 single-vector ones; an
        approximate start, so the iterates differ from ARPACK's).
    blocked : bool
        With ``symmetric``: the products of the iterations by :func:`symmetric_matmul`, which reads
        only the blocks on and above the diagonal of ``A`` (faster once ``A`` outgrows the cache;
        the same products up to float32 rounding). The SVD's matrix-vector products stay BLAS's.
    approximation_rank : int, optional
        With ``symmetric``: iterate on ``A ≈ Q T Q^T`` of this rank (:func:`symmetric_low_rank`,
        drawn from ``seed``) instead of ``A``, where it is less than half of ``m`` and at least
        ``4 k`` (a rank-k factorisation of a matrix of rank near k would fit its truncation):
        three passes over ``A`` in all, then products of ``O(m r k)``. The objective keeps
        ``||S||_F^2`` of ``A`` itself. An approximation: the factors differ from those of ``A``.
    max_iter : int
        Maximum number of outer iterations (``>= 0``).
    tol : float
        Stop when ``|f_prev - f| / f_prev < tol``.
    seed : int or None
        Seed for the initialisation.
    on_iteration : callable, optional
        Called with 1 after every outer iteration (e.g. a progress bar's ``update``).

    Returns
    -------
    NMFResult
        ``W (n, k)``, ``H (k, m)``, ``memberships (k, m)`` float32 and the
        objective trace of length ``n_iter + 1``.

    Raises
    ------
    ValueError
        On invalid parameters or inputs (checked once, up front).
    """
    # ---------------- validation (cheap checks first)
    A = _check_A(A)
    n, m = A.shape
    k = check_integer("k", k, 1)
    if k > min(n, m):
        raise ParameterError(f"k must be <= min(n, m) = {min(n, m)}, got {k}")
    check_choice("solver", solver, SOLVERS)
    check_choice("svd", svd, SVDS)
    lam = None if sparsity is None else check_non_negative("sparsity", sparsity)
    mu_ = None if mu is None else check_non_negative("mu", mu)
    max_iter = check_integer("max_iter", max_iter, 0)
    tol = check_non_negative("tol", tol)
    if isinstance(init, str):
        if init not in INITS:
            raise ParameterError(f"init must be one of {INITS} or a (W0, H0) tuple, got {init!r}")
        W0 = H0 = None
    else:
        try:
            W0, H0 = init
        except (TypeError, ValueError):
            raise ParameterError("init must be 'nndsvd', 'random', 'kmeans' or a (W0, H0) tuple") from None
        W0, H0 = _check_factors(W0, H0, n, m, k)
    symmetric = bool(symmetric)
    if symmetric:
        if n != m:
            raise ParameterError(f"symmetric=True requires a square A, got shape {A.shape}")
        chk = np.random.default_rng(12345)
        ii = chk.integers(0, n, size=256)
        jj = chk.integers(0, n, size=256)
        if not np.allclose(A[ii, jj], A[jj, ii], rtol=1e-5, atol=0):
            raise ParameterError("symmetric=True but A is not symmetric")
    elif blocked:
        raise ParameterError("blocked=True requires symmetric=True")
    if approximation_rank is not None:
        approximation_rank = check_integer("approximation_rank", approximation_rank, 1)
        if not symmetric or blocked:
            raise ParameterError("approximation_rank requires symmetric=True and blocked=False")
    rs = _check_row_scale(row_scale, n)
    normS2, sumS = _scan(A, rs)  # also checks finite / non-negative

    # ---------------- defaults
    lam_d, mu_d = default_regularization(n, m, k, mean_row_sum=sumS / n)
    lam = lam_d if lam is None else lam
    mu_ = mu_d if mu_ is None else mu_
    mean_S = sumS / (n * m)

    rng = np.random.default_rng(seed)
    if approximation_rank is not None and 2 * approximation_rank < m and approximation_rank >= 4 * k:
        op = _LowRankS(A, rs, approximation_rank, rng)
    else:
        op = _ImplicitS(A, rs, symmetric, blocked)

    # ---------------- init
    if W0 is not None:
        W, H = W0.copy(), H0.copy()
    elif init == "random":
        W, H = _init_random(n, m, k, mean_S, rng)
    elif init == "kmeans":
        W, H = _init_kmeans(op, k, mean_S, rng)
    else:
        try:
            W, H = _init_nndsvd(op, k, mean_S, rng, svd)
        except Exception as exc:  # ARPACK failure: fall back, don't die
            warnings.warn(f"NNDSVD failed ({exc!r}); using random init", RuntimeWarning,
                          stacklevel=2)
            W, H = _init_random(n, m, k, mean_S, rng)

    Wt = np.ascontiguousarray(W.T)  # (k, n): rows updated in place
    H = np.ascontiguousarray(H)
    exact = _hals_rows if solver == "hals" else _anls_rows
    ones = np.ones((k, k))
    eye = np.eye(k)

    WtS = op.Wt_S(Wt)
    WtW, HHt = Wt @ Wt.T, H @ H.T
    obj = [_objective_from_terms(normS2, WtS, WtW, HHt, H, lam, mu_)]
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        # anls starts with one HALS pass: an exact solve from a random start can zero a whole
        # factor (w_r = 0, h_r = 0), a stationary point that alternating exact solves never leave.
        update = _hals_rows if it == 1 else exact
        # W-step: min_W 1/2||S - WH||^2 + mu/2||W||^2   <=>  rows of W^T
        SHt_T = np.ascontiguousarray(op.S_Ht(H).T)  # (k, n): contiguous rows for the row sweeps
        update(Wt, SHt_T, HHt + mu_ * eye)
        # H-step: min_H 1/2||S - WH||^2 + lam/2 sum_j (1^T h_j)^2
        WtS = op.Wt_S(Wt)  # (k, m) for the new W: reused by the objective
        WtW = Wt @ Wt.T
        update(H, WtS, WtW + lam * ones)
        HHt = H @ H.T  # the objective's, and the next W-step's
        f = _objective_from_terms(normS2, WtS, WtW, HHt, H, lam, mu_)
        f_prev = obj[-1]
        obj.append(f)
        if on_iteration is not None:
            on_iteration(1)
        if abs(f_prev - f) <= tol * max(abs(f_prev), np.finfo(float).tiny):
            converged = True
            break
    n_iter = it if max_iter > 0 else 0

    W = np.ascontiguousarray(Wt.T)
    return NMFResult(
        W=W,
        H=H,
        memberships=normalize_memberships(H),
        objective=np.asarray(obj, dtype=np.float64),
        n_iter=n_iter,
        converged=converged,
        sparsity=float(lam),
        mu=float(mu_),
        solver=solver,
    )
