"""Affinity from all-pairs distances, the degrees that make it a Markov matrix, and the
k-independent "affinity problem" of a mesh (dual graph -> distances -> affinity) under a memory budget.

The NMF never stores ``S = D^-1 A``: it keeps the symmetric ``A`` once and the degrees
``d = A 1``, and applies ``D^-1`` on the fly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MemoryBudgetError
from .forks import thread_map
from .distances import CACHE_BLOCK_BYTES, anonymous_matrix, full_distance_bytes, geodesic_distances
from .graph import DELTA, ETA, DualGraph, dual_graph, local_distances
from .mesh import Mesh
from .progress import Timer, progress_bar
from .validation import (check_choice, check_non_negative, check_positive, check_unit_interval, format_bytes,
                         parse_bytes)

#: Affinities of one kind (see :func:`affinity_inplace`).
KERNELS = ("reciprocal", "gaussian", "local")
#: ``"adaptive"`` prepares both Gaussian widths; the segmentation keeps the factorisation whose
#: cuts follow the more concave creases (see :func:`multinmf.factorize.best_factorization`).
ADAPTIVE = ("gaussian", "local")
AFFINITIES = (*KERNELS, "adaptive")
#: Automatic Gaussian width as a fraction of the mean finite distance.
SIGMA_FRACTION = 0.5
_BLOCK_ROWS_BYTES = 64 << 20
#: What a refusal by :func:`check_memory` suggests, for the whole mesh and for a proxy.
FULL_RESOLUTION_ADVICE = "raise --max-memory or use the multiresolution method (--resolution multires)"
PROXY_ADVICE = "raise --max-memory or lower --proxy-faces"
#: Default memory budget (the pipeline's ``max_memory``).
DEFAULT_MAX_MEMORY = "4GiB"


def row_blocks(m: int, n_cols: int, block_bytes: int = _BLOCK_ROWS_BYTES):
    """Slices of about ``block_bytes`` of float32 rows covering ``range(m)``. The elementwise passes
    (square, scale, exp, ...) and per-row sums take blocks of ``CACHE_BLOCK_BYTES``, which stay in
    cache from one pass to the next: twice as fast on 5000 faces, the same values (no sum runs
    across rows)."""
    rows = max(1, block_bytes // (4 * max(n_cols, 1)))
    for start in range(0, m, rows):
        yield slice(start, min(m, start + rows))


def mean_finite_distance(G: np.ndarray) -> float:
    """Mean of the finite off-diagonal entries of ``G`` (the automatic Gaussian sigma)."""
    total, count = 0.0, 0
    for rows in row_blocks(len(G), G.shape[1]):
        block = G[rows]
        # counted a cache block at a time: no mask of the whole block to allocate (and fault in)
        n_finite = sum(int(np.count_nonzero(np.isfinite(part)))
                       for part in map(block.__getitem__, row_blocks(len(block), G.shape[1], CACHE_BLOCK_BYTES)))
        # one component: the whole block, summed in the order (and so to the bits) of its copy
        # block[finite], without making that copy
        total += float((block if n_finite == block.size else block[np.isfinite(block)]).sum(dtype=np.float64))
        count += n_finite
    count -= len(G)  # the zero diagonal
    return total / count if count > 0 else 1.0


def _row_mean_finite(G: np.ndarray) -> np.ndarray:
    """Mean finite off-diagonal distance of every row, (m,) float32 (1 for a lone face)."""
    means = np.ones(len(G), dtype=np.float32)
    for rows in row_blocks(len(G), G.shape[1], CACHE_BLOCK_BYTES):
        block = G[rows]
        finite = np.isfinite(block)
        count = finite.sum(axis=1) - 1  # the zero diagonal
        total = np.where(finite, block, 0).sum(axis=1, dtype=np.float64)
        ok = (count > 0) & (total > 0)
        means[rows][ok] = (total[ok] / count[ok]).astype(np.float32)
    return means


def affinity_inplace(G: np.ndarray, kind: str = "reciprocal", sigma: float | None = None) -> np.ndarray:
    """Turn distances into affinities, overwriting ``G``.

    Parameters
    ----------
    G : (m, m) float32 array
        Symmetric shortest-path distances, 0 on the diagonal, ``inf`` across components.
        Overwritten.
    kind : {"reciprocal", "gaussian", "local"}
        ``reciprocal``: ``A_ij = 1 / G_ij`` (the paper's Eq. 2). The diagonal, where ``G`` is 0,
        is set to the row's largest off-diagonal affinity (the nearest face's), so a face is as
        similar to itself as to its closest neighbour instead of infinitely similar.
        ``gaussian``: ``A_ij = exp(-G_ij^2 / (2 sigma^2))``, 1 on the diagonal.
        ``local``: ``A_ij = exp(-G_ij^2 / (2 sigma_i sigma_j))`` with a width per face,
        ``sigma_i = SIGMA_FRACTION`` times the mean finite distance from face i (local scaling,
        as in self-tuning spectral clustering); ``sigma`` is ignored.
        Pairs in different components get 0 in every case.
    sigma : float, optional
        Gaussian width in distance units; default ``SIGMA_FRACTION`` (0.5) times the mean finite
        distance. Measured on the synthetic shapes: 0.5 separated parts for every seed and
        initialisation, while 1.0 blurred limbs into the body and 0.25 cut the body apart.

    Returns
    -------
    (m, m) float32 array
        ``G`` itself, now holding the affinity.
    """
    check_choice("affinity", kind, KERNELS)
    m = len(G)
    if kind == "local":
        width = np.sqrt(SIGMA_FRACTION * _row_mean_finite(G))  # sqrt(sigma_i)
        for rows in row_blocks(m, m, CACHE_BLOCK_BYTES):
            block = G[rows]
            np.square(block, out=block)
            block /= -2.0 * width[rows, None] * width[rows, None]
            block /= width[None, :] * width[None, :]
            np.exp(block, out=block)
        return G
    if kind == "gaussian":
        if sigma is None:
            sigma = SIGMA_FRACTION * mean_finite_distance(G)
        check_positive("sigma", sigma)
        scale = np.float32(-0.5 / sigma**2)
        for rows in row_blocks(m, m, CACHE_BLOCK_BYTES):
            block = G[rows]
            np.square(block, out=block)
            block *= scale
            np.exp(block, out=block)
        return G
    diagonal = np.arange(m)
    for rows in row_blocks(m, m, CACHE_BLOCK_BYTES):
        block = G[rows]
        local = diagonal[rows]
        block[local - rows.start, local] = np.inf
        with np.errstate(divide="ignore"):
            np.reciprocal(block, out=block)
        nearest = block.max(axis=1)
        block[local - rows.start, local] = np.where(nearest > 0, nearest, 1.0)
    return G


def _copy(G: np.ndarray) -> np.ndarray:
    """A copy of the (m, m) distances in :func:`multinmf.distances.anonymous_matrix` memory."""
    copy = anonymous_matrix(len(G))
    np.copyto(copy, G)
    return copy


def weight_by_area(A: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """``A_ij *= a_i a_j`` in place, ``a = areas / mean(areas)`` (stays symmetric)."""
    mean = areas.mean() if len(areas) else 1.0
    a = (areas / mean if mean > 0 else np.ones_like(areas)).astype(A.dtype)
    for rows in row_blocks(len(A), A.shape[1], CACHE_BLOCK_BYTES):
        A[rows] *= a[rows, None]
        A[rows] *= a[None, :]
    return A


def degrees(A: np.ndarray) -> np.ndarray:
    """Row sums ``d = A 1`` as float64, (m,); strictly positive for the affinities above."""
    d = np.empty(len(A), dtype=np.float64)
    for rows in row_blocks(len(A), A.shape[1], CACHE_BLOCK_BYTES):
        d[rows] = A[rows].sum(axis=1, dtype=np.float64)
    return d


@dataclass(eq=False)
class AffinityProblem:
    """The k-independent part of the full-resolution method, computed once per mesh.

    Attributes
    ----------
    mesh : Mesh
    graph : DualGraph
    affinity : (m, m) float32 array
        Symmetric affinity A.
    row_scale : (m,) float64 array
        ``1 / (A 1)``: the Markov matrix is ``S = diag(row_scale) A``.
    timings : dict
    kind : str
        The affinity kind (one of :data:`KERNELS`).
    """

    mesh: Mesh
    graph: DualGraph
    affinity: np.ndarray
    row_scale: np.ndarray
    timings: dict[str, float]
    kind: str = "gaussian"


def check_memory(n_faces: int, max_memory: int | str = DEFAULT_MAX_MEMORY, copies: int = 1,
                 advice: str = FULL_RESOLUTION_ADVICE) -> None:
    """Refuse the dense method on ``n_faces`` faces when its estimated memory exceeds the budget
    (``copies``: dense affinities kept at once, 2 for ``affinity="adaptive"``; ``advice``: what
    the message suggests, e.g. :data:`PROXY_ADVICE` when the faces are a proxy's)."""
    budget = parse_bytes(max_memory)
    needed = full_distance_bytes(n_faces) + (copies - 1) * 4 * n_faces**2  # float32 copies
    if needed > budget:
        raise MemoryBudgetError(
            f"{n_faces} faces need about {format_bytes(needed, round_up=True)} for the dense method "
            f"({n_faces}x{n_faces} float32 affinity), over the {format_bytes(budget)} budget; {advice}"
        )


def prepare_affinity(
    mesh: Mesh,
    *,
    affinity: str = "gaussian",
    delta: float = DELTA,
    eta: float = ETA,
    angular: str = "angle",
    sigma: float | None = None,
    area_weighted: bool = False,
    max_memory: int | str = DEFAULT_MAX_MEMORY,
    progress: bool = False,
    thickness: float = 0.0,
) -> AffinityProblem:
    """Dual graph, distances and affinity of ``mesh`` (everything that does not depend on k).

    ``delta``, ``eta``, ``angular`` and ``thickness`` define the local distance
    (:func:`multinmf.graph.local_distances`). With ``area_weighted`` the affinity becomes
    ``a_i K_ij a_j`` (``a``: face areas over their mean), so that the Markov matrix
    ``S_ij = K_ij a_j / sum_l K_il a_l`` averages over the surface rather than over faces,
    whatever the triangulation's density (the paper's suggestion for meshes with uneven
    triangles). ``affinity`` is one of :data:`KERNELS`; for
    ``"adaptive"`` use :func:`prepare_affinities`.

    Raises
    ------
    MemoryBudgetError
        The dense (m, m) matrix would not fit in ``max_memory``.
    """
    check_choice("affinity", affinity, KERNELS)
    [problem] = prepare_affinities(mesh, affinity=affinity, delta=delta, eta=eta, angular=angular,
                                   sigma=sigma, area_weighted=area_weighted, max_memory=max_memory,
                                   progress=progress, thickness=thickness)
    return problem


def prepare_affinities(
    mesh: Mesh,
    *,
    affinity: str = "gaussian",
    delta: float = DELTA,
    eta: float = ETA,
    angular: str = "angle",
    sigma: float | None = None,
    area_weighted: bool = False,
    max_memory: int | str = DEFAULT_MAX_MEMORY,
    progress: bool = False,
    advice: str = FULL_RESOLUTION_ADVICE,
    exact_distances: bool = True,
    thickness: float = 0.0,
) -> list[AffinityProblem]:
    """The affinity problems of ``mesh``: one per kind, two (:data:`ADAPTIVE`) for ``"adaptive"``.

    The kinds share the dual graph and the all-pairs distances, which are computed once. The
    parameters are those of :func:`prepare_affinity`; the memory budget counts one dense (m, m)
    matrix per kind, and ``advice`` is what its refusal suggests (see :func:`check_memory`).
    ``exact_distances=False`` runs Dijkstra from about 62 % of the faces and gets the other rows
    from their neighbours', equal up to float32 rounding (``exact`` of
    :func:`multinmf.distances.geodesic_distances`): for a proxy, whose labels need not be kept to the bit.
    """
    check_unit_interval("delta", delta)
    check_non_negative("eta", eta)
    check_non_negative("thickness", thickness)
    check_choice("affinity", affinity, AFFINITIES)
    kinds = ADAPTIVE if affinity == "adaptive" else (affinity,)
    check_memory(mesh.n_faces, max_memory, copies=len(kinds), advice=advice)
    timer = Timer()
    with timer.stage("graph"):
        graph = dual_graph(mesh)
        weights = local_distances(mesh, graph, delta=delta, eta=eta, angular=angular, thickness=thickness)
    with timer.stage("distances"), progress_bar(mesh.n_faces, "distances", progress) as bar:
        G = geodesic_distances(graph, weights, exact=exact_distances, progress=bar.update)

    def affinity_of(kind_and_distances: tuple[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        kind, distances = kind_and_distances
        A = affinity_inplace(distances, kind, sigma)
        if area_weighted:
            weight_by_area(A, mesh.face_areas)
        return A, 1.0 / degrees(A)

    with timer.stage("affinity"):  # the kinds at once: NumPy's element-wise passes release the GIL
        distances = [_copy(G) for _ in kinds[1:]] + [G]
        made = thread_map(affinity_of, list(zip(kinds, distances)))
    return [AffinityProblem(mesh, graph, A, row_scale, dict(timer.seconds), kind)
            for kind, (A, row_scale) in zip(kinds, made)]
