"""From soft memberships to final regions: argmax, split, merge small fragments, renumber.

Argmax labels of NMF memberships can be disconnected (the paper's own caveat). Every label is
split into its connected pieces on the dual graph, fragments smaller than a fraction of the
surface are merged into the neighbour they share the longest boundary with, and the regions are
numbered by decreasing area (0 = largest), so ids and colours are stable across runs.
"""

from __future__ import annotations

import heapq

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .graph import CREASE_ANGLE, DualGraph, edge_bend, shared_edge_lengths
from .mesh import Mesh, dense_ids, for_each_block

#: Default smallest region, as a fraction of the surface area (the pipeline's
#: ``min_region_fraction``, :class:`multinmf.params.Params`).
MIN_REGION_FRACTION = 0.005


def argmax_labels(memberships: np.ndarray) -> np.ndarray:
    """(k, m) memberships -> (m,) int64 label of the largest membership of each face."""
    return np.argmax(memberships, axis=0).astype(np.int64)


def split_disconnected(labels: np.ndarray, graph: DualGraph) -> np.ndarray:
    """Give every connected piece of every label its own label.

    Parameters
    ----------
    labels : (m,) int array
    graph : DualGraph

    Returns
    -------
    (m,) int64 array
        Labels ``0..r-1``, one per connected region.
    """
    i, j = graph.pairs.T
    _, regions = graph.components(labels[i] == labels[j])
    return regions.astype(np.int64)


def pieces_per_label(labels: np.ndarray, graph: DualGraph) -> np.ndarray:
    """Number of connected pieces of every label (1 everywhere = every region is connected).

    Returns
    -------
    (labels.max() + 1,) int64 array
        0 for label values that do not occur.
    """
    labels = np.asarray(labels, dtype=np.int64)
    pieces = split_disconnected(labels, graph)
    first = np.unique(pieces, return_index=True)[1]
    return np.bincount(labels[first], minlength=int(labels.max()) + 1 if len(labels) else 0)


def merge_small_regions(
    labels: np.ndarray,
    graph: DualGraph,
    areas: np.ndarray,
    edge_lengths: np.ndarray,
    min_area: float,
) -> np.ndarray:
    """Merge every region smaller than ``min_area`` into its longest-boundary neighbour.

    Regions are merged smallest first, so a fragment joins a real part rather than another
    fragment; a region with no neighbour (a whole small mesh component) stays as it is. The
    merging runs on the region adjacency graph, so its cost follows the number of regions, not
    the number of faces.

    Parameters
    ----------
    labels : (m,) int array
        Connected regions, e.g. from :func:`split_disconnected`.
    graph : DualGraph
    areas : (m,) float array
        Face areas.
    edge_lengths : (e,) float array
        Shared edge length of each pair of ``graph``.
    min_area : float
        Area threshold (same unit as ``areas``).

    Returns
    -------
    (m,) int64 array
        Region labels (not renumbered; see :func:`number_by_area`).
    """
    labels, n = dense_ids(labels)
    region_area = np.bincount(labels, weights=areas, minlength=n)
    i, j = graph.pairs.T
    li, lj = labels[i], labels[j]
    cut = li != lj
    boundary = sp.coo_matrix((edge_lengths[cut], (li[cut], lj[cut])), shape=(n, n))
    return merge_region_graph(region_area, boundary, min_area)[labels]


def merge_region_graph(region_area: np.ndarray, boundary: sp.spmatrix, min_area: float) -> np.ndarray:
    """The merging of :func:`merge_small_regions` on the region adjacency graph itself.

    Parameters
    ----------
    region_area : (n,) float array
        Area of each region.
    boundary : (n, n) sparse matrix
        Boundary length between regions (an entry per shared edge or summed, either triangle or
        both: the matrix is symmetrised and duplicates summed).
    min_area : float

    Returns
    -------
    (n,) int64 array
        The region each region ends in (itself when it is kept).
    """
    n = len(region_area)
    boundary = sp.coo_matrix(boundary)
    symmetric = sp.coo_matrix((np.r_[boundary.data, boundary.data], (np.r_[boundary.row, boundary.col],
                                                                      np.r_[boundary.col, boundary.row])),
                              shape=(n, n)).tocsr()
    symmetric.sum_duplicates()
    indptr, indices, data = symmetric.indptr, symmetric.indices.tolist(), symmetric.data.tolist()
    neighbours = [dict(zip(indices[indptr[r]:indptr[r + 1]], data[indptr[r]:indptr[r + 1]])) for r in range(n)]
    region_area = np.array(region_area, dtype=np.float64)
    parent = np.arange(n)
    heap = [(region_area[r], r) for r in np.flatnonzero(region_area < min_area)]
    heapq.heapify(heap)
    while heap:
        area, region = heapq.heappop(heap)
        if parent[region] != region or area != region_area[region] or not neighbours[region]:
            continue
        target = max(neighbours[region], key=neighbours[region].get)
        _absorb(neighbours, region, target)
        parent[region] = target
        region_area[target] += region_area[region]
        if region_area[target] < min_area:
            heapq.heappush(heap, (region_area[target], target))
    while True:  # resolve chains of merges
        grand = parent[parent]
        if np.array_equal(grand, parent):
            return parent
        parent = grand


def _absorb(neighbours: list[dict[int, float]], region: int, target: int) -> None:
    """Move ``region``'s boundaries to ``target`` in the region adjacency graph."""
    for other, length in neighbours[region].items():
        del neighbours[other][region]
        if other != target:
            neighbours[target][other] = neighbours[target].get(other, 0.0) + length
            neighbours[other][target] = neighbours[other].get(target, 0.0) + length
    neighbours[region] = {}


def absorb_fragments(labels: np.ndarray, mesh: Mesh, graph: DualGraph, min_region_fraction: float) -> np.ndarray:
    """Merge small disconnected fragments into their neighbours, keeping the label ids.

    Unlike :func:`finalize_labels`, the result uses the input's label values (e.g. NMF factor
    indices), so it can still be paired with memberships: a fragment takes the label of the
    region it is merged into, and every surviving region keeps its own label.

    Parameters
    ----------
    labels : (m,) int array
    mesh, graph : Mesh, DualGraph
    min_region_fraction : float
        Fragments below this fraction of the surface area are absorbed.

    Returns
    -------
    (m,) int64 array
    """
    labels = np.asarray(labels, dtype=np.int64)
    regions = split_disconnected(labels, graph)
    areas = mesh.face_areas
    merged = merge_small_regions(regions, graph, areas, shared_edge_lengths(mesh, graph),
                                 min_region_fraction * areas.sum())
    label_of_region = np.empty(int(regions.max()) + 1, dtype=np.int64)
    label_of_region[regions] = labels
    return label_of_region[merged]


def number_by_area(labels: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """Renumber labels ``0..r-1`` by decreasing total area (ties: lower old label first)."""
    dense, n = dense_ids(labels)
    region_area = np.bincount(dense, weights=areas, minlength=n)
    order = np.lexsort((np.arange(n), -region_area))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    return rank[dense]


#: :func:`cad_patches`: a mesh is made of crease-bounded patches when its largest patch holds
#: at most this fraction of the area (CAD parts: 0.16-0.34 on the shared benchmark's mechanical
#: models and 0.26 on the fandisk; scans and figures: 0.71 and more, a smooth surface being one
#: patch).
MAX_PATCH_FRACTION = 0.5


def crease_patches(mesh: Mesh, graph: DualGraph, angle: float = CREASE_ANGLE) -> tuple[int, np.ndarray, np.ndarray]:
    """Connected pieces of the surface between creases (edges sharper than ``angle`` degrees).

    Returns
    -------
    count : int
    patch : (m,) int array
        The patch of every face.
    smooth : (e,) bool array
        The dual-graph pairs inside a patch (not across a crease).
    """
    i, j = graph.pairs.T
    normals = mesh.normalized.face_normals
    smooth = np.empty(len(i), dtype=bool)

    def fill(block: slice) -> None:  # small gathers: two (e, 3) copies cost 2x the time at 10M faces
        smooth[block] = np.einsum("ij,ij->i", normals.take(i[block], axis=0),
                                  normals.take(j[block], axis=0)) > np.cos(np.radians(angle))

    for_each_block(len(i), fill)
    count, patch = graph.components(smooth)
    return count, patch, smooth


def cad_patches(mesh: Mesh, graph: DualGraph) -> tuple[int, np.ndarray, np.ndarray] | None:
    """The crease patches of a CAD part (:func:`crease_patches`), or None when the mesh is not one:
    fewer than two patches, or a largest patch over :data:`MAX_PATCH_FRACTION` of the area (scans,
    figures: one smooth surface)."""
    n_patches, patch, smooth = crease_patches(mesh, graph)
    area = mesh.face_areas
    if n_patches < 2 or np.bincount(patch, weights=area).max() > MAX_PATCH_FRACTION * area.sum():
        return None
    return n_patches, patch, smooth


def snap_to_creases(labels: np.ndarray, mesh: Mesh, graph: DualGraph, reach: float,
                    cad: tuple[int, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """On a mesh made of patches between sharp creases, move boundaries that run beside a crease
    onto it.

    A label's part of a patch that lies wholly within ``reach`` of the patch's creases (a sliver
    left by the projection beside the crease where the cut belongs) takes the patch's majority
    label. Parts reaching further into a patch are real cuts and stay: a patch may hold a smooth
    concave fillet, which the minima rule cuts. Nothing changes on a mesh that is not a CAD part
    (:func:`cad_patches`), nor when snapping would lose more than one label.

    Parameters
    ----------
    labels : (m,) int array
    mesh, graph : Mesh, DualGraph
    reach : float
        Length (mesh units): how far from a crease a sliver may reach, e.g. the refinement band.
    cad : tuple, optional
        :func:`cad_patches` of the mesh, when already computed.

    Returns
    -------
    (m,) int64 array
    """
    labels = np.asarray(labels, dtype=np.int64)
    cad = cad_patches(mesh, graph) if cad is None else cad
    if cad is None:
        return labels
    n_patches, patch, smooth = cad
    area = mesh.face_areas
    dense, n_labels = dense_ids(labels)
    votes = sp.coo_matrix((area, (patch, dense)), shape=(n_patches, n_labels)).toarray()
    majority = np.argmax(votes, axis=1)[patch]
    far = distance_from_creases(mesh, graph, smooth, reach) > reach
    piece = patch * np.int64(n_labels) + dense
    reaches_far = np.zeros(n_patches * n_labels, dtype=bool)
    reaches_far[piece[far]] = True
    sliver = ~reaches_far[piece] & (dense != majority)
    snapped = np.where(sliver, majority, dense)
    if len(np.unique(snapped)) < n_labels - 1:
        return labels
    return np.unique(labels)[snapped]


def soft_crease_turn(mesh: Mesh, graph: DualGraph, smooth: np.ndarray, points: np.ndarray,
                     among: np.ndarray, radius: float, eta: float) -> np.ndarray:
    """How much the surface turns within ``radius`` of each point through bends below the crease
    angle (fillets), in radians.

    The bends ``eta_ij θ_ij`` (:func:`multinmf.graph.edge_bend`, angle) of the ``among`` pairs inside
    a patch (``smooth``) are summed times their edge lengths with the weight ``1 - (d / r)²`` at their
    edge midpoints' distance ``d`` from the point, and scaled so that a straight bend through the
    point, of any width below ``r``, gives its angle: ``3π r / 8`` over the kernel's integral
    ``π r² / 2``.

    Parameters
    ----------
    mesh, graph : Mesh, DualGraph
    smooth : (e,) bool array
        Pairs inside a crease patch (:func:`crease_patches`).
    points : (q, 3) float array
    among : (a,) int array
        Pair ids whose bends count (e.g. the refinement band's).
    radius : float
        Mesh units.
    eta : float
        Weight of convex bends (concave ones weigh 1).

    Returns
    -------
    (q,) float64 array
    """
    pairs = among[smooth[among]]
    ends = mesh.vertices[graph.edge_vertices[pairs]]
    bend = edge_bend(mesh, graph.pairs[pairs], eta, "angle") * np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
    near = cKDTree(points).sparse_distance_matrix(cKDTree(ends.mean(axis=1)), radius, output_type="ndarray")
    weight = 1.0 - (near["v"] / radius) ** 2
    summed = np.bincount(near["i"], weights=weight * bend[near["j"]], minlength=len(points))
    return summed / (0.5 * np.pi * radius**2) * (3 * np.pi * radius / 8)


def loose_patches(mesh: Mesh, graph: DualGraph, labels: np.ndarray, cad: tuple[int, np.ndarray, np.ndarray],
                  among: np.ndarray, radius: float, eta: float) -> np.ndarray:
    """Faces of the crease patches that a boundary crosses without following a soft crease.

    A boundary inside a patch follows a soft crease (a fillet, which the minima rule cuts: a boss
    on a base) when the surface turns by more than :data:`multinmf.graph.CREASE_ANGLE` within
    ``radius`` of it (:func:`soft_crease_turn`, averaged over the patch's boundary length);
    otherwise it belongs on the patch's creases.

    Parameters
    ----------
    mesh, graph : Mesh, DualGraph
    labels : (m,) int array
    cad : tuple
        :func:`cad_patches` of the mesh.
    among : (a,) int array
        Pair ids near the boundaries (the bends counted).
    radius : float
        Mesh units, e.g. the proxy's edge length.
    eta : float
        Weight of convex bends.

    Returns
    -------
    (m,) bool array
    """
    n_patches, patch, smooth = cad
    i, j = graph.pairs.T
    inner = np.flatnonzero(smooth & (labels[i] != labels[j]))
    if len(inner) == 0:
        return np.zeros(mesh.n_faces, dtype=bool)
    ends = mesh.vertices[graph.edge_vertices[inner]]
    length = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
    turn = soft_crease_turn(mesh, graph, smooth, ends.mean(axis=1), among, radius, eta)
    where = patch[i[inner]]
    total = np.bincount(where, weights=length, minlength=n_patches)
    mean_turn = np.bincount(where, weights=turn * length, minlength=n_patches) / np.maximum(total, np.finfo(float).tiny)
    loose = (total > 0) & (mean_turn <= np.radians(CREASE_ANGLE))
    return loose[patch]


def distance_from_creases(mesh: Mesh, graph: DualGraph, smooth: np.ndarray, limit: float) -> np.ndarray:
    """(m,) distance of every face's centroid from the nearest crease, along the faces (inf past ``limit``)."""
    on_crease = np.zeros(mesh.n_faces, dtype=bool)
    on_crease[graph.pairs[~smooth].ravel()] = True
    if not on_crease.any():
        return np.full(mesh.n_faces, np.inf)
    i, j = graph.pairs[smooth].T
    c = mesh.face_centroids
    step = np.linalg.norm(c[i] - c[j], axis=1) + np.finfo(float).tiny  # scipy drops zero weights
    adjacency = sp.coo_matrix((step, (i, j)), shape=(mesh.n_faces, mesh.n_faces)).tocsr()
    return dijkstra(adjacency, directed=False, indices=np.flatnonzero(on_crease), min_only=True, limit=limit)


def finalize_labels(
    labels: np.ndarray,
    mesh: Mesh,
    graph: DualGraph,
    *,
    split: bool = True,
    min_region_fraction: float = MIN_REGION_FRACTION,
) -> np.ndarray:
    """Apply the region post-processing to raw labels.

    Parameters
    ----------
    labels : (m,) int array
        Raw labels (e.g. argmax of memberships).
    mesh, graph : Mesh, DualGraph
    split : bool
        Split disconnected labels into their connected pieces.
    min_region_fraction : float
        Merge regions smaller than this fraction of the total surface area (0 disables).

    Returns
    -------
    (m,) int64 array
        Final regions numbered by decreasing area.
    """
    areas = mesh.face_areas
    if split:
        labels = split_disconnected(labels, graph)
    if min_region_fraction > 0:
        lengths = shared_edge_lengths(mesh, graph)
        labels = merge_small_regions(labels, graph, areas, lengths, min_region_fraction * areas.sum())
    return number_by_area(labels, areas)
