"""From soft memberships to final regions: argmax, split, merge small fragments, renumber.

Argmax labels of NMF memberships can be disconnected (the paper's own caveat). Every label is
split into its connected pieces on the dual graph, fragments smaller than a fraction of the
surface are merged into the neighbour they share the longest boundary with, and the regions are
numbered by decreasing area (0 = largest), so ids and colours are stable across runs.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .graph import DualGraph
from .mesh import Mesh


def argmax_labels(memberships: np.ndarray) -> np.ndarray:
    """(k, m) memberships -> (m,) int64 label of the largest membership of each face."""
    return np.argmax(memberships, axis=0).astype(np.int64)


def shared_edge_lengths(mesh: Mesh, graph: DualGraph) -> np.ndarray:
    """(e,) float64 length of the mesh edge shared by each dual-graph pair."""
    a, b = graph.edge_vertices.T
    return np.linalg.norm(mesh.vertices[a] - mesh.vertices[b], axis=1)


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
    same = labels[i] == labels[j]
    m = len(labels)
    adjacency = sp.coo_matrix((np.ones(int(same.sum())), (i[same], j[same])), shape=(m, m))
    _, regions = connected_components(adjacency, directed=False)
    return regions.astype(np.int64)


def merge_small_regions(
    labels: np.ndarray,
    graph: DualGraph,
    areas: np.ndarray,
    edge_lengths: np.ndarray,
    min_area: float,
) -> np.ndarray:
    """Merge every region smaller than ``min_area`` into its longest-boundary neighbour.

    Regions are merged smallest first, so a fragment joins a real part rather than another
    fragment; a region with no neighbour (a whole small mesh component) stays as it is.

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
    labels = np.unique(labels, return_inverse=True)[1].ravel()
    i, j = graph.pairs.T
    while True:
        n = int(labels.max()) + 1
        region_area = np.bincount(labels, weights=areas, minlength=n)
        li, lj = labels[i], labels[j]
        cut = li != lj
        boundary = sp.coo_matrix(
            (np.r_[edge_lengths[cut], edge_lengths[cut]], (np.r_[li[cut], lj[cut]], np.r_[lj[cut], li[cut]])),
            shape=(n, n),
        ).tocsr()
        has_neighbour = np.diff(boundary.indptr) > 0
        small = np.flatnonzero((region_area < min_area) & has_neighbour)
        if len(small) == 0:
            return labels
        smallest = small[np.argmin(region_area[small])]
        row = boundary.getrow(smallest)
        target = row.indices[np.argmax(row.data)]
        labels = np.where(labels == smallest, target, labels)
        labels = np.unique(labels, return_inverse=True)[1].ravel()


def number_by_area(labels: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """Renumber labels ``0..r-1`` by decreasing total area (ties: lower old label first)."""
    uniques, dense = np.unique(labels, return_inverse=True)
    dense = dense.ravel()
    region_area = np.bincount(dense, weights=areas, minlength=len(uniques))
    order = np.lexsort((np.arange(len(uniques)), -region_area))
    rank = np.empty(len(uniques), dtype=np.int64)
    rank[order] = np.arange(len(uniques))
    return rank[dense]


def finalize_labels(
    labels: np.ndarray,
    mesh: Mesh,
    graph: DualGraph,
    *,
    split: bool = True,
    min_region_fraction: float = 0.005,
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
