"""Dual graph of the faces, the local face distance, and all-pairs geodesic distances.

The local distance between two faces that share an edge mixes a geodesic and an angular term
(Katz & Tal 2003; Liu & Zhang 2004)::

    d_ij = delta * geod_ij / mean(geod) + (1 - delta) * ang_ij / mean(ang)
    geod_ij = |c_i - m_e| + |m_e - c_j|      (centroid -> shared-edge midpoint -> centroid)
    ang_ij  = eta_ij * (1 - n_i . n_j)       eta = 1 on concave edges, ``eta`` on convex ones
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from .mesh import Mesh

#: Local distances are floored at this fraction of their mean: scipy's graph routines treat a
#: zero weight as a missing edge.
_MIN_RELATIVE_DISTANCE = 1e-6


@dataclass(frozen=True, eq=False)
class DualGraph:
    """Faces as nodes, one edge per pair of faces sharing a mesh edge.

    Attributes
    ----------
    pairs : (e, 2) int64 array
        Face pairs ``i < j``, each pair once (duplicate faces sharing several edges give one pair).
    edge_vertices : (e, 2) int64 array
        The (welded) vertex ids of the shared mesh edge of each pair.
    n_faces : int
    """

    pairs: np.ndarray
    edge_vertices: np.ndarray
    n_faces: int

    def components(self) -> tuple[int, np.ndarray]:
        """Connected components: ``(count, (m,) int labels)``."""
        return connected_components(self.adjacency(), directed=False)

    def adjacency(self, weights: np.ndarray | None = None) -> sp.csr_matrix:
        """Symmetric (m, m) sparse matrix with ``weights`` (default 1) on the pairs."""
        w = np.ones(len(self.pairs)) if weights is None else weights
        i, j = self.pairs.T
        m = self.n_faces
        return sp.coo_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(m, m)).tocsr()


def dual_graph(mesh: Mesh) -> DualGraph:
    """Build the dual graph of ``mesh``.

    Faces are adjacent when they share an edge of the welded mesh. An edge shared by three or
    more faces (non-manifold) connects every pair of them; boundary edges connect nothing.

    Returns
    -------
    DualGraph
    """
    F = mesh.welded_faces
    m = len(F)
    edges = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    face_of_edge = np.repeat(np.arange(m, dtype=np.int64), 3)
    keep = edges[:, 0] != edges[:, 1]  # an edge of a degenerate face joining a vertex to itself
    edges, face_of_edge = edges[keep], face_of_edge[keep]
    n_vertices = int(F.max()) + 1
    _, edge_id, counts = np.unique(edges[:, 0] * n_vertices + edges[:, 1], return_inverse=True,
                                   return_counts=True)
    order = np.argsort(edge_id, kind="stable")
    sorted_faces, sorted_edges = face_of_edge[order], edges[order]
    sizes = counts[edge_id[order]]
    starts = np.flatnonzero(np.r_[True, edge_id[order][1:] != edge_id[order][:-1]])

    pairs, shared = [], []
    for size in np.unique(counts[counts >= 2]):
        group_starts = starts[sizes[starts] == size]
        members = sorted_faces[group_starts[:, None] + np.arange(size)]
        a, b = np.triu_indices(size, 1)
        pairs.append(np.stack([members[:, a].ravel(), members[:, b].ravel()], axis=1))
        shared.append(np.repeat(sorted_edges[group_starts], len(a), axis=0))
    if not pairs:
        return DualGraph(np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64), m)
    pairs = np.sort(np.concatenate(pairs), axis=1)
    shared = np.concatenate(shared)
    valid = pairs[:, 0] != pairs[:, 1]
    pairs, shared = pairs[valid], shared[valid]
    _, first = np.unique(pairs[:, 0] * m + pairs[:, 1], return_index=True)
    return DualGraph(pairs[first], shared[first], m)


def local_distances(
    mesh: Mesh, graph: DualGraph, delta: float = 0.03, eta: float = 0.15
) -> np.ndarray:
    """Local distance of every dual-graph edge.

    Parameters
    ----------
    mesh : Mesh
    graph : DualGraph
    delta : float
        Weight of the geodesic term, in [0, 1] (default 0.03).
    eta : float
        Weight of the angular term on convex edges (concave edges weigh 1), default 0.15.

    Returns
    -------
    (e,) float64 array
        Dimensionless distances (each term is divided by its mean), strictly positive.
    """
    if len(graph.pairs) == 0:
        return np.zeros(0)
    i, j = graph.pairs.T
    c, n = mesh.face_centroids, mesh.face_normals
    midpoint = 0.5 * (mesh.vertices[graph.edge_vertices[:, 0]] + mesh.vertices[graph.edge_vertices[:, 1]])
    geod = np.linalg.norm(c[i] - midpoint, axis=1) + np.linalg.norm(midpoint - c[j], axis=1)
    concave = np.einsum("ij,ij->i", c[j] - c[i], n[i] - n[j]) > 0
    ang = np.where(concave, 1.0, eta) * (1.0 - np.einsum("ij,ij->i", n[i], n[j]))
    dist = delta * _normalised(geod) + (1.0 - delta) * _normalised(ang)
    mean = dist.mean()
    return np.maximum(dist, _MIN_RELATIVE_DISTANCE * (mean if mean > 0 else 1.0))


def _normalised(x: np.ndarray) -> np.ndarray:
    mean = x.mean()
    return x / mean if mean > 0 else np.zeros_like(x)


def geodesic_distances(
    graph: DualGraph,
    weights: np.ndarray,
    *,
    block_bytes: int = 64 << 20,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """All-pairs shortest-path distances over the dual graph.

    Rows are computed by Dijkstra in blocks and stored as float32, so the peak memory stays at
    the (m, m) float32 result plus one float64 block of about ``block_bytes``.

    Parameters
    ----------
    graph : DualGraph
    weights : (e,) float array
        Local distance of each pair.
    block_bytes : int
        Size of one float64 block of rows.
    progress : callable, optional
        Called with the number of rows finished after each block.

    Returns
    -------
    (m, m) float32 array
        Symmetric; ``inf`` between faces in different components.
    """
    m = graph.n_faces
    csr = graph.adjacency(weights)
    out = np.empty((m, m), dtype=np.float32)
    rows = max(1, block_bytes // (8 * m))
    for start in range(0, m, rows):
        stop = min(m, start + rows)
        out[start:stop] = dijkstra(csr, directed=False, indices=np.arange(start, stop))
        if progress is not None:
            progress(stop - start)
    return out


def full_distance_bytes(n_faces: int) -> int:
    """Bytes needed by the full-resolution method on ``n_faces`` faces.

    One (m, m) float32 matrix (distances, turned into affinities in place), one float64 block
    of Dijkstra rows, and O(m) per-face arrays (about 2 KiB per face covers the mesh, the graph
    and the NMF factors at k <= 20).
    """
    return 4 * n_faces * n_faces + (64 << 20) + 2048 * n_faces
