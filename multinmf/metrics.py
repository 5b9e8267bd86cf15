"""Segmentation-comparison metrics of the Princeton Segmentation Benchmark.

Reimplements, vectorised with numpy/scipy, the four metrics of

    X. Chen, A. Golovinskiy, T. Funkhouser, "A Benchmark for 3D Mesh
    Segmentation", ACM Transactions on Graphics 28(3) (Proc. SIGGRAPH 2009).

exactly as the benchmark's original evaluator computes them: cut discrepancy
(CD), Hamming distance (HD with its directional parts Rm and Rf), Rand index
error (RI, reported as 1 - Rand index) and the global / local consistency errors
(GCE, LCE).  All are errors: 0 means identical segmentations.

A segmentation is one integer label per face; labels may be arbitrary integers
and are relabelled to ``0..k-1`` internally.  ``a`` is the evaluated
segmentation and ``b`` the reference; only Hamming's Rm/Rf depend on the order
(swapping the roles swaps them).

Notation: N faces with areas ``area_f`` (total S); ``n_ij`` / ``A_ij`` are the
face count / area of faces labelled ``i`` in ``a`` and ``j`` in ``b``; ``a_i``,
``b_j`` the face counts and ``alpha_i``, ``beta_j`` the areas of the segments.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from .errors import ParameterError
from .graph import CREASE_ANGLE

__all__ = [
    "compare",
    "face_areas",
    "rand_index_error",
    "hamming",
    "consistency_errors",
    "cut_discrepancy",
]


# --------------------------------------------------------------------------- helpers
def _labels(labels: npt.ArrayLike, m: int | None = None, name: str = "labels") -> np.ndarray:
    """Validate a label array and relabel it to ``0..k-1`` (int64)."""
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise ParameterError(f"{name} must be a 1-D array of face labels, got shape {arr.shape}")
    if m is not None and arr.shape[0] != m:
        raise ParameterError(f"{name} must have one label per face ({m}), got {arr.shape[0]}")
    if arr.size == 0:
        raise ParameterError(f"{name} is empty")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.bool_)):
        if not np.issubdtype(arr.dtype, np.floating) or np.any(arr != np.round(arr)):
            raise ParameterError(f"{name} must hold integer labels, got dtype {arr.dtype}")
    return np.unique(arr, return_inverse=True)[1].astype(np.int64).ravel()


def _pair(a: npt.ArrayLike, b: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    la = _labels(a, name="labels_a")
    lb = _labels(b, m=la.shape[0], name="labels_b")
    return la, lb


def _mesh(V: npt.ArrayLike, F: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ParameterError(f"V must have shape (n, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise ParameterError(f"F must be an integer array of shape (m, 3), got {F.dtype} {F.shape}")
    if F.size and (F.min() < 0 or F.max() >= V.shape[0]):
        raise ParameterError("F holds vertex indices outside 0..len(V)-1")
    return V, F.astype(np.int64)


def _contingency(a: np.ndarray, b: np.ndarray, areas: np.ndarray | None = None):
    """Non-zero cells of the contingency table of two relabelled segmentations.

    Returns ``(i, j, n_ij, A_ij)``: segment indices in ``a`` and ``b`` of each
    non-empty cell, its face count (int64) and, if ``areas`` is given, its area.
    """
    kb = int(b.max()) + 1
    cells, inv = np.unique(a * kb + b, return_inverse=True)
    inv = inv.ravel()
    n_ij = np.bincount(inv)
    A_ij = None if areas is None else np.bincount(inv, weights=areas)
    return cells // kb, cells % kb, n_ij, A_ij


def _areas(areas: npt.ArrayLike, m: int) -> np.ndarray:
    w = np.asarray(areas, dtype=np.float64)
    if w.shape != (m,):
        raise ParameterError(f"areas must have shape ({m},), got {w.shape}")
    return w


def face_areas(V: npt.ArrayLike, F: npt.ArrayLike) -> np.ndarray:
    """Triangle areas ``0.5 * |(v1 - v0) x (v2 - v0)|``.

    Parameters
    ----------
    V : (n, 3) float array
        Vertex positions.
    F : (m, 3) int array
        Triangles as vertex indices.

    Returns
    -------
    (m,) float64 array
        Face areas, in squared units of ``V``.
    """
    V, F = _mesh(V, F)
    p = V[F]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


# --------------------------------------------------------------------------- metrics
def rand_index_error(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Rand index error (1 - Rand index) of two face labellings, by face counts.

    ``[sum_i C2(a_i) + sum_j C2(b_j) - 2 sum_ij C2(n_ij)] / (N * floor((N-1)/2))``
    with ``C2(x) = x(x-1)/2``.  The denominator uses integer division, like
    the benchmark's evaluator (for even N it is slightly smaller than the
    number of face pairs N(N-1)/2).

    Parameters
    ----------
    a, b : (m,) int arrays
        Face labels (arbitrary integers) of the two segmentations.

    Returns
    -------
    float
        Dimensionless error in [0, 1]; symmetric in ``a`` and ``b``.
    """
    a, b = _pair(a, b)
    n = a.shape[0]
    if n < 3:  # denominator N * floor((N-1)/2) vanishes
        return 0.0

    def c2(x: np.ndarray) -> int:
        x = x.astype(np.int64)
        return int(np.sum(x * (x - 1) // 2))

    _, _, n_ij, _ = _contingency(a, b)
    num = c2(np.bincount(a)) + c2(np.bincount(b)) - 2 * c2(n_ij)
    return num / (n * ((n - 1) // 2))


def hamming(a: npt.ArrayLike, b: npt.ArrayLike, areas: npt.ArrayLike) -> tuple[float, float, float]:
    """Area-weighted Hamming distance of an evaluated (``a``) and reference (``b``) labelling.

    ``Rm = (S - sum_j max_i A_ij) / S`` (missing rate),
    ``Rf = (S - sum_i max_j A_ij) / S`` (false-alarm rate), ``HD = (Rm + Rf) / 2``.

    Parameters
    ----------
    a, b : (m,) int arrays
        Face labels of the evaluated and the reference segmentation.
    areas : (m,) float array
        Face areas (any unit; the result is dimensionless).

    Returns
    -------
    (hd, rm, rf) : tuple of float
        Each in [0, 1].  Swapping ``a`` and ``b`` swaps ``rm`` and ``rf``.
    """
    a, b = _pair(a, b)
    w = _areas(areas, a.shape[0])
    i, j, _, A_ij = _contingency(a, b, w)
    table = sp.csr_matrix((A_ij, (i, j)))
    s = float(w.sum())
    rm = (s - table.max(axis=0).sum()) / s
    rf = (s - table.max(axis=1).sum()) / s
    return float((rm + rf) / 2), float(rm), float(rf)


def consistency_errors(
    a: npt.ArrayLike, b: npt.ArrayLike, areas: npt.ArrayLike | None = None
) -> tuple[float, float]:
    """Global and local consistency errors (Martin et al.) as published in the benchmark.

    With ``g12_ij = 1 - A_ij/alpha_i`` and ``g21_ij = 1 - A_ij/beta_j``:
    ``GCE = min(sum n_ij g12_ij, sum n_ij g21_ij) / N`` and
    ``LCE = sum n_ij min(g12_ij, g21_ij) / N`` -- area fractions, weighted by
    face counts.  Without ``areas`` every face counts 1, which gives the pure
    face-count variant.  Both are 0 when either side has 1 or N segments
    (they would be trivially 0 or misleading there, as in the evaluator).

    Parameters
    ----------
    a, b : (m,) int arrays
        Face labels of the two segmentations.
    areas : (m,) float array, optional
        Face areas (any unit); ``None`` for the face-count variant.

    Returns
    -------
    (gce, lce) : tuple of float
        Dimensionless errors in [0, 1], symmetric in ``a`` and ``b``.
    """
    a, b = _pair(a, b)
    n = a.shape[0]
    w = np.ones(n) if areas is None else _areas(areas, n)
    ka, kb = int(a.max()) + 1, int(b.max()) + 1
    if ka in (1, n) or kb in (1, n):
        return 0.0, 0.0
    i, j, n_ij, A_ij = _contingency(a, b, w)
    g12 = 1.0 - A_ij / np.bincount(a, weights=w)[i]
    g21 = 1.0 - A_ij / np.bincount(b, weights=w)[j]
    gce = min(np.dot(n_ij, g12), np.dot(n_ij, g21)) / n
    lce = np.dot(n_ij, np.minimum(g12, g21)) / n
    return float(gce), float(lce)


def _edges(F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique mesh edges and their incident faces.

    Returns ``(edges, edge_of, face_of)``: ``(e, 2)`` sorted vertex pairs, and
    for each of the ``3m`` face-edge incidences its edge index and face index.
    """
    half = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges, edge_of = np.unique(half, axis=0, return_inverse=True)
    return edges, edge_of.ravel(), np.repeat(np.arange(F.shape[0]), 3)


def _cut_vertices(edges, edge_of, face_of, labels: np.ndarray) -> np.ndarray:
    """Vertices of the edges whose incident faces do not all share one label."""
    lab = labels[face_of]
    lo = np.full(len(edges), np.iinfo(np.int64).max)
    hi = np.full(len(edges), -1)
    np.minimum.at(lo, edge_of, lab)
    np.maximum.at(hi, edge_of, lab)
    return np.unique(edges[lo != hi])  # boundary edges (one face): lo == hi, never a cut


def _cut_discrepancy(V, F, a, b, edges, edge_of, face_of, graph) -> float | None:
    ca = _cut_vertices(edges, edge_of, face_of, a)
    cb = _cut_vertices(edges, edge_of, face_of, b)
    if ca.size == 0 or cb.size == 0:
        return None
    d_a = dijkstra(graph, directed=False, indices=ca, min_only=True)  # to nearest cut of a
    d_b = dijkstra(graph, directed=False, indices=cb, min_only=True)
    d = np.concatenate([d_a[cb], d_b[ca]])
    # Cut vertices on a mesh component without any cut of the other side have no
    # defined distance: they are left out of the mean (and None if nothing is left).
    d = d[np.isfinite(d)]
    if d.size == 0:
        return None
    area = face_areas(V, F)
    centroids = V[F].mean(axis=1)
    centre = area @ centroids / area.sum()
    radius = area @ np.linalg.norm(centroids - centre, axis=1) / area.sum()
    return float(d.mean() / radius)


def _edge_graph(V: np.ndarray, edges: np.ndarray) -> sp.csr_matrix:
    length = np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1)
    n = V.shape[0]
    return sp.csr_matrix((length, (edges[:, 0], edges[:, 1])), shape=(n, n))


def cut_discrepancy(V: npt.ArrayLike, F: npt.ArrayLike, a: npt.ArrayLike, b: npt.ArrayLike) -> float | None:
    """Cut discrepancy: mean distance between the two segmentations' cuts.

    The cut of a labelling is the set ``C`` of vertices of mesh edges whose
    incident faces carry different labels (boundary edges are never cuts).
    Distances ``d(v, C)`` are shortest paths along mesh edges (Euclidean edge
    lengths, Dijkstra), and

    ``CD = [sum_{v in C_b} d(v, C_a) + sum_{v in C_a} d(v, C_b)] / (|C_a| + |C_b|) / R``

    with ``R = sum_f area_f |c_f - c| / S`` the mean distance of the surface to
    its centroid (``c_f`` face centroids, ``c`` their area-weighted mean).

    Parameters
    ----------
    V : (n, 3) float array
        Vertex positions.
    F : (m, 3) int array
        Triangles as vertex indices.
    a, b : (m,) int arrays
        Face labels of the two segmentations.

    Returns
    -------
    float or None
        Dimensionless (distances in units of ``R``); symmetric in ``a`` and
        ``b``.  ``None`` when either labelling has no cut.  On a mesh with
        several components, cut vertices that cannot reach any cut of the other
        side (infinite distance) are ignored; ``None`` if no finite distance is left.
    """
    V, F = _mesh(V, F)
    a = _labels(a, F.shape[0], "labels_a")
    b = _labels(b, F.shape[0], "labels_b")
    edges, edge_of, face_of = _edges(F)
    return _cut_discrepancy(V, F, a, b, edges, edge_of, face_of, _edge_graph(V, edges))


def compare(
    V: npt.ArrayLike, F: npt.ArrayLike, labels_a: npt.ArrayLike, labels_b: npt.ArrayLike
) -> dict[str, float | None]:
    """All benchmark metrics of an evaluated segmentation against a reference.

    Parameters
    ----------
    V : (n, 3) float array
        Vertex positions.
    F : (m, 3) int array
        Triangles as vertex indices.
    labels_a : (m,) int array
        Face labels of the evaluated segmentation (arbitrary integers).
    labels_b : (m,) int array
        Face labels of the reference segmentation.

    Returns
    -------
    dict
        Python floats under ``cd`` (or ``None``, see :func:`cut_discrepancy`),
        ``hd``, ``rm``, ``rf`` (:func:`hamming`), ``ri`` (:func:`rand_index_error`),
        ``gce``, ``lce`` (area fractions) and ``gce_faces``, ``lce_faces``
        (face counts; :func:`consistency_errors`).  All dimensionless.
    """
    V, F = _mesh(V, F)
    a = _labels(labels_a, F.shape[0], "labels_a")
    b = _labels(labels_b, F.shape[0], "labels_b")
    area = face_areas(V, F)
    edges, edge_of, face_of = _edges(F)
    hd, rm, rf = hamming(a, b, area)
    gce, lce = consistency_errors(a, b, area)
    gce_f, lce_f = consistency_errors(a, b)
    return {
        "cd": _cut_discrepancy(V, F, a, b, edges, edge_of, face_of, _edge_graph(V, edges)),
        "hd": hd,
        "rm": rm,
        "rf": rf,
        "ri": rand_index_error(a, b),
        "gce": gce,
        "lce": lce,
        "gce_faces": gce_f,
        "lce_faces": lce_f,
    }


# --------------------------------------------------------------------------- boundary quality
#
# Figures of one segmentation's boundaries (not comparisons): how much of the boundary lies on
# sharp creases, and how jagged it is.


def crease_fraction(V: npt.ArrayLike, F: npt.ArrayLike, labels: npt.ArrayLike, angle: float = CREASE_ANGLE) -> float:
    """Fraction of the boundary length on edges with a dihedral angle above ``angle`` degrees.

    The boundary is the set of mesh edges between two faces with different labels (``F`` should
    index welded vertices, so that neighbours share their vertices). NaN without a boundary.
    """
    V, F = _mesh(V, F)
    labels = _labels(labels, len(F))
    pairs, edges = _face_pairs(F)
    cut = labels[pairs[:, 0]] != labels[pairs[:, 1]]
    length = np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1)
    normal = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), np.finfo(float).tiny)
    cosine = np.einsum("ij,ij->i", normal[pairs[:, 0]], normal[pairs[:, 1]])
    sharp = cosine < np.cos(np.radians(angle))
    total = length[cut].sum()
    return float(length[cut & sharp].sum() / total) if total > 0 else float("nan")


def boundary_jaggedness(V: npt.ArrayLike, F: npt.ArrayLike, labels: npt.ArrayLike,
                        scale: float | None = None) -> float:
    """Boundary length over the length of the same boundary smoothed at ``scale``.

    The boundary curves (mesh edges between faces with different labels) are smoothed with
    Taubin's λ|μ filter, junctions and ends held fixed, for ``(scale / mean edge length)²``
    steps, a diffusion over about ``scale``; 1 means smooth, a staircase of grid steps gives
    about √2. ``scale`` defaults to 2 % of the square root of the surface area.
    """
    V, F = _mesh(V, F)
    labels = _labels(labels, len(F))
    pairs, edges = _face_pairs(F)
    edges = edges[labels[pairs[:, 0]] != labels[pairs[:, 1]]]
    if len(edges) == 0:
        return 1.0
    vertices, ends = np.unique(edges, return_inverse=True)
    ends = ends.reshape(-1, 2)
    n = len(vertices)
    adjacency = sp.coo_matrix((np.ones(2 * len(ends)), (ends.ravel(), ends[:, ::-1].ravel())), shape=(n, n)).tocsr()
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    average = sp.diags(1.0 / degree) @ adjacency
    movable = (degree == 2)[:, None]
    x = V[vertices]
    length = float(np.linalg.norm(x[ends[:, 0]] - x[ends[:, 1]], axis=1).sum())
    scale = 0.02 * np.sqrt(face_areas(V, F).sum()) if scale is None else scale
    steps = int(min(_MAX_SMOOTHING_STEPS, np.ceil((scale / (length / len(ends))) ** 2)))
    for _ in range(steps):
        for factor in _TAUBIN:
            x = np.where(movable, x + factor * (average @ x - x), x)
    smoothed = float(np.linalg.norm(x[ends[:, 0]] - x[ends[:, 1]], axis=1).sum())
    return length / smoothed if smoothed > 0 else 1.0


#: Taubin's smoothing step (λ, μ): a low-pass filter that does not shrink closed curves.
_TAUBIN = (0.5, -0.53)
_MAX_SMOOTHING_STEPS = 5000


def _face_pairs(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge (the first two faces of each edge) and that edge."""
    edges, edge_of, face_of = _edges(F)
    order = np.argsort(edge_of, kind="stable")
    edge_sorted, faces_sorted = edge_of[order], face_of[order]
    first = np.flatnonzero(np.r_[True, edge_sorted[1:] != edge_sorted[:-1]])
    shared = first[(first + 1 < len(edge_sorted)) & (edge_sorted[np.minimum(first + 1, len(edge_sorted) - 1)]
                                                     == edge_sorted[first])]
    pairs = np.stack([faces_sorted[shared], faces_sorted[shared + 1]], axis=1)
    return pairs, edges[edge_sorted[shared]]
