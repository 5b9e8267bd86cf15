"""Boundary refinement at full resolution: a band, optional patch-local NMF, then a graph cut.

Projection from the proxy is only accurate to about one proxy edge length, so only faces that
close to a label boundary are reconsidered (the band). An α-expansion graph cut over the band
trades the memberships against short boundaries along concave creases (the outer ring of the
band is fixed).

Optionally (``patch_nmf``), the memberships in the band are first re-estimated patch by patch:
the boundary's neighbourhood is cut into patches; each gets its own affinity and a sparse NMF of
rank = the labels present in it, started from the projected memberships so that its factors keep
their global labels. A patch larger than ``patch_faces`` is decimated for this and its
memberships interpolated back, so the patch problems follow the boundary's length at proxy
scale, not the mesh's density.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from .affinity import prepare_affinity
from .decimate import decimate
from .graph import DualGraph, edge_bend
from .graphcut import alpha_expansion_by_parts
from .mesh import Mesh
from .nmf import MEMBERSHIP_EPS, normalize_memberships, sparse_nmf
from .progress import bar

#: Patch cells are this many proxy edge lengths wide.
PATCH_CELL_EDGES = 8.0
#: Patches with fewer faces are left to the graph cut.
MIN_PATCH_FACES = 12
#: Patches are cut from a band this many times wider than the refined one, so that each side
#: of the boundary is well represented in the patch's own affinity.
PATCH_CONTEXT = 3.0
#: Angular term of the graph cut's smoothness cost: ``1 - cos θ`` whatever ``angular`` the local
#: distance uses, as when the refinement's defaults were measured (changing it changes labels).
CUT_ANGULAR = "cosine"


@dataclass(frozen=True, eq=False)
class PatchProblem:
    """One patch of the band, self-contained so that it can be solved anywhere.

    Attributes
    ----------
    vertices : (n, 3) float64 array
    faces : (f, 3) int64 array
        The patch's full-resolution faces (compact vertex ids).
    memberships : (r, f) float32 array
        Projected memberships of the r labels present.
    options : dict
        Affinity and NMF options.
    """

    vertices: np.ndarray
    faces: np.ndarray
    memberships: np.ndarray
    options: dict


def solve_patch(patch: PatchProblem) -> np.ndarray:
    """Patch-local sparse NMF, warm-started from the projected memberships.

    Returns
    -------
    (r, f) float32 array
        Refined memberships of the patch faces (columns sum to 1).
    """
    options = dict(patch.options)
    V, F = decimate(patch.vertices, patch.faces, options.pop("patch_faces"))
    sub = Mesh(V, F, np.arange(len(F)), len(F), "patch")
    centroids = patch.vertices[patch.faces].mean(axis=1)
    r = len(patch.memberships)
    if len(F) <= r:
        return patch.memberships
    to_patch = cKDTree(centroids).query(sub.face_centroids)[1]
    H0 = normalize_memberships(patch.memberships[:, to_patch]).astype(np.float64)
    affinity_keys = ("affinity", "sigma", "delta", "eta", "angular", "area_weighted")
    problem = prepare_affinity(sub, **{key: options.pop(key) for key in affinity_keys})
    result = sparse_nmf(problem.affinity, r, row_scale=problem.row_scale, symmetric=True,
                        init=(H0.T.copy(), H0), **options)
    to_sub = cKDTree(sub.face_centroids).query(centroids)[1]
    return result.memberships[:, to_sub]


def boundary_band(mesh: Mesh, graph: DualGraph, labels: np.ndarray, width: float) -> np.ndarray:
    """Faces within ``width`` (centroid-path length) of a face on a label boundary.

    Returns
    -------
    (m,) bool array
    """
    i, j = graph.pairs.T
    cut = labels[i] != labels[j]
    seeds = np.unique(np.r_[i[cut], j[cut]])
    band = np.zeros(mesh.n_faces, dtype=bool)
    if len(seeds) == 0:
        return band
    c = mesh.face_centroids
    steps = np.maximum(np.linalg.norm(c[i] - c[j], axis=1), 1e-12 * width)
    distance = dijkstra(graph.adjacency(steps), directed=False, indices=seeds, min_only=True, limit=width)
    return np.isfinite(distance)


def band_patches(mesh: Mesh, graph: DualGraph, band: np.ndarray, cell: float) -> np.ndarray:
    """Cut the band into connected patches of about ``cell`` across.

    Returns
    -------
    (m,) int64 array
        Patch id of every band face, -1 elsewhere.
    """
    c = mesh.face_centroids
    cells = np.unique(np.floor(c / cell).astype(np.int64), axis=0, return_inverse=True)[1].ravel()
    i, j = graph.pairs.T
    keep = band[i] & band[j] & (cells[i] == cells[j])
    adjacency = graph.adjacency(keep.astype(np.float64))
    adjacency.eliminate_zeros()
    _, patch = connected_components(adjacency, directed=False)
    patch = np.where(band, patch, -1)
    ids = np.unique(patch[band], return_inverse=True)[1].ravel()
    patch[band] = ids
    return patch


def patch_problems(mesh: Mesh, labels: np.ndarray, memberships: np.ndarray, patch: np.ndarray,
                   options: dict) -> Iterable[tuple[np.ndarray, np.ndarray, PatchProblem]]:
    """Yield ``(faces, present_labels, problem)`` for every patch with two labels or more."""
    in_band = np.flatnonzero(patch >= 0)
    order = in_band[np.argsort(patch[in_band], kind="stable")]
    bounds = np.flatnonzero(np.diff(patch[order])) + 1
    for faces in np.split(order, bounds):
        present = np.unique(labels[faces])
        if len(present) < 2 or len(faces) < MIN_PATCH_FACES:
            continue
        used, compact = np.unique(mesh.welded_faces[faces], return_inverse=True)
        problem = PatchProblem(mesh.vertices[used], compact.reshape(-1, 3),
                               memberships[np.ix_(present, faces)], options)
        yield faces, present, problem


def boundary_weights(mesh: Mesh, graph: DualGraph, pairs: np.ndarray, edge_vertices: np.ndarray,
                     scale: float, eta: float) -> np.ndarray:
    """Cost of cutting each pair: edge length / ``scale`` times ``exp(-bend / its mean)``.

    The bend is :func:`multinmf.graph.edge_bend` with :data:`CUT_ANGULAR`, concave edges weighing
    1 and convex ones ``eta`` as in the local distance, so cuts are cheap along concave creases.
    """
    V = mesh.vertices
    length = np.linalg.norm(V[edge_vertices[:, 0]] - V[edge_vertices[:, 1]], axis=1)
    bend = edge_bend(mesh, pairs, eta, CUT_ANGULAR)
    mean_bend = bend.mean() if len(bend) else 0.0
    crease = np.exp(-bend / mean_bend) if mean_bend > 0 else np.ones_like(bend)
    return length / scale * crease


def smooth_boundaries(mesh: Mesh, graph: DualGraph, labels: np.ndarray, memberships: np.ndarray,
                      band: np.ndarray, scale: float, smoothing: float, eta: float,
                      map_patches: Callable = map) -> np.ndarray:
    """α-expansion over the band with the band's outer ring fixed.

    Data cost of face f taking label l: ``-log(max(memberships[l, f], eps)) * area_f / scale^2``;
    smoothness: ``smoothing`` times :func:`boundary_weights` for neighbours with different labels.
    Both are per unit of surface at the proxy's scale, so the balance does not depend on the
    full mesh's density. The band's connected parts are independent cuts, solved through
    ``map_patches`` (see :func:`refine_boundaries`).

    Returns
    -------
    (m,) int64 array
        Labels, changed only inside the band.
    """
    i, j = graph.pairs.T
    touches = band[i] | band[j]
    nodes = np.flatnonzero(band | _ring(band, graph.pairs[touches], mesh.n_faces))
    local = np.full(mesh.n_faces, -1, dtype=np.int64)
    local[nodes] = np.arange(len(nodes))
    pairs, edge_vertices = graph.pairs[touches], graph.edge_vertices[touches]
    weights = smoothing * boundary_weights(mesh, graph, pairs, edge_vertices, scale, eta)
    area = mesh.face_areas[nodes] / scale**2
    unary = -np.log(np.maximum(memberships[:, nodes].T.astype(np.float64), MEMBERSHIP_EPS)) * area[:, None]
    start = labels[nodes].copy()
    inside = band[nodes]
    start[inside] = np.argmax(memberships[:, nodes[inside]], axis=0)
    # the band falls apart into one piece per boundary (usually between two labels): each is
    # solved on its own with the labels present in it
    result = alpha_expansion_by_parts(unary, local[pairs], weights, start, ~inside, map_parts=map_patches)
    out = labels.copy()
    out[nodes] = result
    return out


def _ring(band: np.ndarray, pairs: np.ndarray, m: int) -> np.ndarray:
    ring = np.zeros(m, dtype=bool)
    ring[pairs.ravel()] = True
    return ring & ~band


def _patch_nmf(mesh, graph, labels, memberships, band, scale, params, map_patches) -> np.ndarray:
    """Memberships of the band faces re-estimated by patch-local NMF."""
    memberships = memberships.copy()
    context = boundary_band(mesh, graph, labels, PATCH_CONTEXT * params.band_width * scale)
    patch = band_patches(mesh, graph, context, PATCH_CELL_EDGES * scale)
    options = dict(affinity=params.affinity, sigma=None, delta=params.delta, eta=params.eta,
                   angular=params.angular, area_weighted=params.area_weighted,
                   solver=params.solver, seed=params.random_state, patch_faces=params.patch_faces)
    jobs = list(patch_problems(mesh, labels, memberships, patch, options))
    for (faces, present, _), refined in zip(jobs, map_patches(solve_patch, [job[2] for job in jobs])):
        block = np.full((memberships.shape[0], len(faces)), MEMBERSHIP_EPS, dtype=np.float32)
        # geometric mean: the patch factorisation adjusts the projection rather than replacing it
        block[present] = np.sqrt(refined * memberships[np.ix_(present, faces)])
        inside = band[faces]
        memberships[:, faces[inside]] = (block / block.sum(axis=0, keepdims=True))[:, inside]
    return memberships


def refine_boundaries(mesh: Mesh, graph: DualGraph, labels: np.ndarray, memberships: np.ndarray,
                      scale: float, params, map_patches: Callable = map) -> tuple[np.ndarray, np.ndarray, int]:
    """Refine projected labels and memberships near their boundaries.

    Parameters
    ----------
    mesh, graph : Mesh, DualGraph
        The full-resolution mesh.
    labels : (m,) int array
        Projected labels in ``0..k-1``.
    memberships : (k, m) float32 array
        Projected memberships.
    scale : float
        The proxy's mean edge length (length unit).
    params : Params
        ``band_width`` (in units of ``scale``), ``patch_faces``, ``smoothing`` and the affinity and
        NMF options.
    map_patches : callable
        ``map(function, problems)``-like: returns the results in order. Solves the patch-local
        NMF problems and the band's graph-cut parts; every problem is a pure function of its
        inputs, so any engine (e.g. :class:`multinmf.cluster.ClusterMap` on Dask) gives the same
        labels as the default ``map``.

    Returns
    -------
    labels : (m,) int64 array
    memberships : (k, m) float32 array
    band_faces : int
    """
    band = boundary_band(mesh, graph, labels, params.band_width * scale)
    if not band.any():
        return labels, memberships, 0
    if params.patch_nmf:
        patch_map = _with_progress(map_patches, "patch NMF", params.progress)
        memberships = _patch_nmf(mesh, graph, labels, memberships, band, scale, params, patch_map)
    if params.smoothing > 0:
        cut_map = _with_progress(map_patches, "graph cut", params.progress)
        labels = smooth_boundaries(mesh, graph, labels, memberships, band, scale, params.smoothing, params.eta,
                                   cut_map)
    else:
        labels = labels.copy()
        labels[band] = np.argmax(memberships[:, band], axis=0)
    return labels, memberships, int(band.sum())


def _with_progress(map_patches: Callable, desc: str, enabled: bool) -> Callable:
    """``map_patches`` with a progress bar over the problems on stderr."""
    if not enabled:
        return map_patches

    def mapped(function, problems):
        problems = list(problems)
        yield from bar(map_patches(function, problems), total=len(problems), desc=desc, enabled=True, unit="patch")

    return mapped
