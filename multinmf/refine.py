"""Boundary refinement at full resolution: a band, optional patch-local NMF, then a graph cut.

Projection from the proxy is only accurate to about one proxy edge length, so only faces that
close to a label boundary are reconsidered (the band). An α-expansion graph cut over the band
trades the memberships against short boundaries along concave creases (the outer ring of the
band is fixed).

On a CAD part (:func:`multinmf.labels.cad_patches`), a projected boundary that runs across a
crease patch without following a soft crease (a fillet) belongs on the patch's creases: such
patches join the band whole, and cutting across them costs :data:`CAD_CUT_CONTRAST` times more,
so the cut moves onto their creases, where it costs almost nothing
(:func:`multinmf.labels.loose_patches`).

On a mesh much denser than the proxy the band holds a third of the faces, so the cut runs
coarse to fine (``multilevel``): first over groups of faces (grid cells, split at creases), then
only within a few cells of the coarse boundaries, down to the faces (:func:`smooth_boundaries`).

Optionally (``patch_nmf``), the memberships in the band are first re-estimated patch by patch:
the boundary's neighbourhood is cut into patches; each gets its own affinity and a sparse NMF of
rank = the labels present in it, started from the projected memberships so that its factors keep
their global labels. A patch larger than ``patch_faces`` is decimated for this and its
memberships interpolated back, so the patch problems follow the boundary's length at proxy
scale, not the mesh's density.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from .affinity import prepare_affinity
from .decimate import decimate
from .graph import DualGraph, edge_bend
from .graphcut import alpha_expansion_by_parts, coarsen_potts
from .labels import loose_patches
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
#: Multilevel cut: the first level's cells are this fraction of the proxy edge wide, ...
COARSE_CELL = 0.25
#: ... each next level's this many times smaller, ...
LEVEL_RATIO = 4.0
#: ... as long as they are at least this many full-resolution edges wide.
MIN_CELL_EDGES = 3.0
#: A level reconsiders the faces within this many cells of the previous level's boundaries.
LEVEL_BAND_CELLS = 2.0
#: Groups do not join faces across an edge whose crease factor (see :func:`boundary_weights`) is
#: below this: a boundary on a crease then costs the same at every level (with groups that span
#: creases, the coarse cut missed the cheap crease paths and landed elsewhere: 5 % of the 10.65M
#: mesh's faces changed; with this split its labels and the 1.1M bunny's equal the single level's).
CREASE_SPLIT = 0.75
#: On a CAD part, cutting across a loose crease patch (:func:`multinmf.labels.loose_patches`) costs
#: this many times the smoothness elsewhere, so that a cut crosses such a patch only where the
#: memberships on both sides are far more certain than in the projection's boundary zone. Boundary
#: length on creases on the fandisk at k = 6 / 8: 0.938 / 0.953 with 30, 0.958 / 0.951 with 100;
#: 150 and 200 lost a region at k = 8 (200 also at k = 6).
CAD_CUT_CONTRAST = 100.0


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
    problem = prepare_affinity(sub, **{key: options.pop(key) for key in affinity_keys})  # no thickness: an open piece
    result = sparse_nmf(problem.affinity, r, row_scale=problem.row_scale, symmetric=True,
                        init=(H0.T.copy(), H0), **options)
    to_sub = cKDTree(sub.face_centroids).query(centroids)[1]
    return result.memberships[:, to_sub]


def boundary_band(mesh: Mesh, graph: DualGraph, labels: np.ndarray, width: float) -> np.ndarray:
    """Faces within ``width`` (centroid-path length) of a face on a label boundary.

    The paths run over the faces in the grid cells (``width`` wide) next to a boundary face's
    cell: a path no longer than ``width`` cannot leave them, so the band is exact without a
    graph over the whole mesh.

    Returns
    -------
    (m,) bool array
    """
    seeds = _boundary_faces(graph.pairs, labels)
    band = np.zeros(mesh.n_faces, dtype=bool)
    if len(seeds) == 0:
        return band
    c = mesh.face_centroids
    key, span = _cell_keys(c, width, margin=1)  # a margin of one cell: neighbours never wrap around
    steps = np.array([-1, 0, 1])
    offset = ((steps[:, None, None] * span[1] + steps[None, :, None]) * span[2] + steps[None, None, :]).ravel()
    near = np.isin(key, np.unique((np.unique(key[seeds])[:, None] + offset).ravel()))
    nodes = np.flatnonzero(near)
    local = np.full(mesh.n_faces, -1, dtype=np.int64)
    local[nodes] = np.arange(len(nodes))
    pairs = local[graph.pairs[near[graph.pairs[:, 0]] & near[graph.pairs[:, 1]]]]
    band[nodes] = _within(_step_graph(c[nodes], pairs, width), local[seeds], width)
    return band


def _cell_keys(points: np.ndarray, cell: float, margin: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(key, span)``: one int64 per point naming its grid cell (``cell`` wide), ``margin`` empty
    cells around the points, and the grid's (3,) extent in cells (keys of neighbouring cells differ
    by ``(dx * span[1] + dy) * span[2] + dz``)."""
    corner = np.floor(points / cell).astype(np.int64)
    corner -= corner.min(axis=0) - margin
    span = corner.max(axis=0) + 1 + margin
    return (corner[:, 0] * span[1] + corner[:, 1]) * span[2] + corner[:, 2], span


def _boundary_faces(pairs: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Sorted ids of the faces of the ``pairs`` with two labels."""
    i, j = pairs.T
    cut = labels[i] != labels[j]
    return np.unique(np.r_[i[cut], j[cut]])


def _step_graph(centroids: np.ndarray, pairs: np.ndarray, length: float) -> sp.csr_matrix:
    """Adjacency over ``pairs`` weighted by centroid distance (floored at ``1e-12 * length``, as
    scipy drops zero weights)."""
    steps = np.maximum(np.linalg.norm(centroids[pairs[:, 0]] - centroids[pairs[:, 1]], axis=1), 1e-12 * length)
    n = len(centroids)
    return sp.csr_matrix((steps, (pairs[:, 0], pairs[:, 1])), shape=(n, n))


def _within(step_graph: sp.csr_matrix, seeds: np.ndarray, width: float) -> np.ndarray:
    """Nodes within ``width`` along ``step_graph`` of a seed."""
    if len(seeds) == 0:
        return np.zeros(step_graph.shape[0], dtype=bool)
    return np.isfinite(dijkstra(step_graph, directed=False, indices=seeds, min_only=True, limit=width))


def band_patches(mesh: Mesh, graph: DualGraph, band: np.ndarray, cell: float) -> np.ndarray:
    """Cut the band into connected patches of about ``cell`` across.

    Returns
    -------
    (m,) int64 array
        Patch id of every band face, -1 elsewhere.
    """
    cells = _cell_keys(mesh.face_centroids, cell)[0]
    i, j = graph.pairs.T
    _, patch = graph.components(band[i] & band[j] & (cells[i] == cells[j]))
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
                     scale: float, eta: float) -> tuple[np.ndarray, np.ndarray]:
    """Cost of cutting each pair, in two factors: edge length / ``scale``, and ``exp(-bend / its mean)``.

    The bend is :func:`multinmf.graph.edge_bend` with :data:`CUT_ANGULAR`, concave edges weighing
    1 and convex ones ``eta`` as in the local distance, so cuts are cheap along concave creases.

    Returns
    -------
    length : (e,) float64 array
    crease : (e,) float64 array
        In (0, 1]; small on creases.
    """
    V = mesh.vertices
    length = np.linalg.norm(V[edge_vertices[:, 0]] - V[edge_vertices[:, 1]], axis=1)
    bend = edge_bend(mesh, pairs, eta, CUT_ANGULAR)
    mean_bend = bend.mean() if len(bend) else 0.0
    crease = np.exp(-bend / mean_bend) if mean_bend > 0 else np.ones_like(bend)
    return length / scale, crease


def smooth_boundaries(mesh: Mesh, graph: DualGraph, labels: np.ndarray, memberships: np.ndarray,
                      band: np.ndarray, scale: float, smoothing: float, eta: float,
                      map_patches: Callable = map, cells: Sequence[float] = (),
                      loose: np.ndarray | None = None) -> np.ndarray:
    """α-expansion over the band with the band's outer ring fixed, coarse to fine.

    Data cost of face f taking label l: ``-log(max(memberships[l, f], eps)) * area_f / scale^2``;
    smoothness: ``smoothing`` times the product of :func:`boundary_weights` for neighbours with
    different labels, and times :data:`CAD_CUT_CONTRAST` between two ``loose`` faces ((m,) bool,
    :func:`multinmf.labels.loose_patches`).
    Both are per unit of surface at the proxy's scale, so the balance does not depend on the
    full mesh's density. The band's connected parts are independent cuts, solved through
    ``map_patches`` (see :func:`refine_boundaries`).

    With ``cells`` (decreasing lengths, see :func:`level_cells`), the same energy is first
    minimised over groups of faces (the connected pieces of the free faces in each grid cell of
    that size, not joined across creases, :data:`CREASE_SPLIT`; every group takes one label),
    and each next level, and then the faces, only
    reconsider what lies within :data:`LEVEL_BAND_CELLS` cells of the previous level's
    boundaries. The face-level band is then a few fine cells wide instead of the whole band.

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
    pairs, edge_vertices = local[graph.pairs[touches]], graph.edge_vertices[touches]
    length, crease = boundary_weights(mesh, graph, graph.pairs[touches], edge_vertices, scale, eta)
    weights = smoothing * length * crease
    if loose is not None:
        weights = np.where(loose[graph.pairs[touches]].all(axis=1), CAD_CUT_CONTRAST * weights, weights)
    area = mesh.face_areas[nodes] / scale**2
    unary = -np.log(np.maximum(memberships[:, nodes].T.astype(np.float64), MEMBERSHIP_EPS)) * area[:, None]
    current = labels[nodes].copy()
    free = band[nodes]
    current[free] = np.argmax(memberships[:, nodes[free]], axis=0)
    if len(cells):
        current, free = _coarse_levels(mesh.face_centroids[nodes], pairs, weights, crease >= CREASE_SPLIT, unary,
                                       current, free, cells, map_patches)
    # the band falls apart into one piece per boundary (usually between two labels): each is
    # solved on its own with the labels present in it
    result = alpha_expansion_by_parts(unary, pairs, weights, current, ~free, map_parts=map_patches)
    out = labels.copy()
    out[nodes] = result
    return out


def _coarse_levels(centroids, pairs, weights, joinable, unary, labels, free, cells, map_patches):
    """Labels after the cuts of the grouped levels, and the nodes the next level leaves free."""
    step_graph = _step_graph(centroids, pairs, cells[-1])
    for cell in cells:
        n_groups, group = _cell_groups(centroids, pairs[joinable], free, labels, cell)
        labels = _group_cut(unary, pairs, weights, labels, free, group, n_groups, map_patches)
        free = free & _within(step_graph, _boundary_faces(pairs, labels), LEVEL_BAND_CELLS * cell)
    return labels, free


def level_cells(scale: float, edge: float) -> list[float]:
    """Cell sizes of the coarse levels: from ``COARSE_CELL * scale`` down by :data:`LEVEL_RATIO`
    while at least :data:`MIN_CELL_EDGES` full-resolution edges (``edge``) wide."""
    cells = []
    cell = COARSE_CELL * scale
    while cell >= MIN_CELL_EDGES * edge:
        cells.append(cell)
        cell /= LEVEL_RATIO
    return cells


def _cell_groups(centroids: np.ndarray, pairs: np.ndarray, free: np.ndarray, labels: np.ndarray,
                 cell: float) -> tuple[int, np.ndarray]:
    """Connected pieces of the nodes in each grid cell; fixed nodes group only with fixed nodes of
    their label (a group takes one label)."""
    key = _cell_keys(centroids, cell)[0]
    i, j = pairs.T
    joined = (key[i] == key[j]) & (free[i] == free[j]) & (free[i] | (labels[i] == labels[j]))
    n = len(centroids)
    graph = sp.csr_matrix((np.ones(int(joined.sum()), dtype=np.int8), (i[joined], j[joined])), shape=(n, n))
    return connected_components(graph, directed=False)


def _group_cut(unary, pairs, weights, labels, free, group, n_groups, map_patches) -> np.ndarray:
    """Labels from the cut of the grouped problem (free groups start from their majority label)."""
    coarse_unary, coarse_pairs, coarse_weights = coarsen_potts(unary, pairs, weights, group, n_groups)
    n_labels = unary.shape[1]
    votes = np.bincount(group * n_labels + labels, minlength=n_groups * n_labels).reshape(n_groups, n_labels)
    start = np.argmax(votes, axis=1)
    fixed = np.zeros(n_groups, dtype=bool)
    fixed[group[~free]] = True
    result = alpha_expansion_by_parts(coarse_unary, coarse_pairs, coarse_weights, start, fixed,
                                      map_parts=map_patches)
    return result[group]


def _equilateral_edge(mesh: Mesh) -> float:
    """Edge length of an equilateral triangle of the mesh's mean face area."""
    return float(np.sqrt(mesh.face_areas.mean() * 4 / np.sqrt(3)))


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
                      scale: float, params, map_patches: Callable = map,
                      cad: tuple[int, np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, int]:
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
    cad : tuple, optional
        :func:`multinmf.labels.cad_patches` of a CAD part: with a graph cut (``smoothing > 0``), its
        loose patches (:func:`multinmf.labels.loose_patches`) join the band and are cut across at
        :data:`CAD_CUT_CONTRAST` times the cost.

    Returns
    -------
    labels : (m,) int64 array
    memberships : (k, m) float32 array
    band_faces : int
    """
    band = boundary_band(mesh, graph, labels, params.band_width * scale)
    if not band.any():
        return labels, memberships, 0
    loose = None
    if cad is not None and params.smoothing > 0:
        near = np.flatnonzero(band[graph.pairs].any(axis=1))
        loose = loose_patches(mesh, graph, labels, cad, near, scale, params.eta)
        band |= loose
    if params.patch_nmf:
        patch_map = _with_progress(map_patches, "patch NMF", params.progress)
        memberships = _patch_nmf(mesh, graph, labels, memberships, band, scale, params, patch_map)
    if params.smoothing > 0:
        cut_map = _with_progress(map_patches, "graph cut", params.progress)
        cells = level_cells(scale, _equilateral_edge(mesh)) if params.multilevel else []
        labels = smooth_boundaries(mesh, graph, labels, memberships, band, scale, params.smoothing, params.eta,
                                   cut_map, cells, loose)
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
