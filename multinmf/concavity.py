"""The minima rule's scores: how closely the cuts between regions follow concave creases.

Human part boundaries run along concave creases (the minima rule). These functions measure the
bend of the surface around cut edges at a fixed scale, so that the same shape scores alike on a
proxy and on the full mesh: per cut edge (:func:`cut_bend_density`), per boundary between two
regions (:func:`boundary_strengths`), and for a whole segmentation (:func:`cut_concavity`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .graph import ETA, DualGraph, local_distances, shared_edge_lengths
from .mesh import Mesh


#: Radius of the disc over which :func:`cut_concavity` averages the bend, as a fraction of the
#: square root of the surface area: about two mean edge lengths of the default 3000-face proxy
#: (0.032 sqrt(area) on the shared benchmark models), so the proxy resolves it.
SCORE_RADIUS = 0.06


def cut_concavity(labels: np.ndarray, mesh: Mesh, graph: DualGraph, eta: float = ETA,
                  angular: str = "angle", radius: float = SCORE_RADIUS) -> float:
    """How closely the cuts between regions follow concave creases (the minima rule), measured at a
    fixed scale so that the same shape scores alike at any face count.

    The bend of a dual edge is ``ℓ w b(θ)``: edge length, ``w`` = 1 on concave edges and ``eta``
    on convex ones, and the angular term ``b``. Around the midpoint of every cut edge, the bend of
    the edges within ``r = radius * sqrt(area)`` is summed with the weight ``1 - (d / r)²``
    (Epanechnikov) and divided by that kernel's integral ``π r² / 2``: a bend per unit area. The
    score is the length-weighted mean of that density over the cut edges, divided by the density
    of the whole surface (total bend / area). A sharp crease and a smooth valley with the same
    turn then score alike at any face count, as long as the valley is narrower than the disc. A
    score per cut edge would weigh a crease like 1 / (edge length) against a smooth valley, and
    so choose differently on a proxy and on the full mesh.

    Parameters
    ----------
    labels : (m,) int array
    mesh, graph : Mesh, DualGraph
    eta : float
        Weight of convex edges relative to concave ones, as in the local distance.
    angular : {"angle", "cosine"}
        The angular term ``b(θ)``, as in the local distance.
    radius : float
        Kernel radius over the square root of the surface area (dimensionless).

    Returns
    -------
    float
        Dimensionless, higher for cuts along deeper concave creases, 0 without cuts.
    """
    i, j = graph.pairs.T
    cut = np.asarray(labels)[i] != np.asarray(labels)[j]
    if not cut.any():
        return 0.0
    density, length = cut_bend_density(cut, mesh, graph, eta, angular, radius)
    if length.sum() <= 0:
        return float(density.mean()) if len(density) else 0.0
    return float(np.dot(density, length) / length.sum())


def cut_bend_density(cut: np.ndarray, mesh: Mesh, graph: DualGraph, eta: float = ETA,
                     angular: str = "angle", radius: float = SCORE_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """The bend density around every cut pair, relative to the surface's (see :func:`cut_concavity`).

    Parameters
    ----------
    cut : (e,) bool array
        The pairs of ``graph`` that are cut.
    mesh, graph : Mesh, DualGraph
    eta, angular, radius
        As in :func:`cut_concavity`.

    Returns
    -------
    density : (c,) float64 array
        For each cut pair (in pair order), the kernel bend density at its mesh edge over the
        surface's mean density (dimensionless; 1 = as bent as the surface on average); zeros on a
        flat surface.
    length : (c,) float64 array
        The cut length each pair stands for: its edge's length, shared among the cut pairs of a
        non-manifold fan (so that the lengths sum to the cut's length).
    """
    cut = np.asarray(cut, dtype=bool)
    edge, first = _mesh_edges(graph)
    length = shared_edge_lengths(mesh, graph)
    bend = np.bincount(edge, weights=local_distances(mesh, graph, delta=0.0, eta=eta, angular=angular) * length)
    cut_weight = np.bincount(edge, weights=np.where(cut, length, 0.0))
    cut_pairs_of_edge = np.bincount(edge, weights=cut)
    is_cut = cut_pairs_of_edge > 0
    area = float(mesh.face_areas.sum())
    r = radius * np.sqrt(area)
    pair_edge = edge[cut]
    pair_length = (cut_weight / np.maximum(cut_pairs_of_edge, 1))[pair_edge]
    if bend.sum() <= 0 or r <= 0:
        return np.zeros(len(pair_edge)), pair_length
    ends = graph.edge_vertices[first]
    midpoints = 0.5 * (mesh.vertices[ends[:, 0]] + mesh.vertices[ends[:, 1]])
    near = cKDTree(midpoints[is_cut]).sparse_distance_matrix(cKDTree(midpoints), r, output_type="ndarray")
    weight = 1.0 - (near["v"] / r) ** 2
    density = np.bincount(near["i"], weights=weight * bend[near["j"]], minlength=int(is_cut.sum())).astype(float)
    density /= 0.5 * np.pi * r * r * (bend.sum() / area)
    edge_density = np.zeros(len(is_cut))
    edge_density[is_cut] = density
    return edge_density[pair_edge], pair_length


def boundary_strengths(regions: np.ndarray, mesh: Mesh, graph: DualGraph, eta: float = ETA,
                       angular: str = "angle") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The strength of the boundary between every two adjacent regions.

    Parameters
    ----------
    regions : (m,) int array
        Region labels (connected regions, e.g. from :func:`split_disconnected`).
    mesh, graph : Mesh, DualGraph
    eta, angular
        As in :func:`cut_concavity`.

    Returns
    -------
    pairs : (b, 2) int64 array
        The adjacent region pairs ``(a, b)``, ``a < b``, in label order.
    strength : (b,) float64 array
        The length-weighted mean of :func:`cut_bend_density` along each boundary (dimensionless;
        higher = a deeper concave crease).
    length : (b,) float64 array
        The length of each boundary (mesh units).
    """
    cut, pairs, boundary = region_boundaries(regions, graph)
    density, length = cut_bend_density(cut, mesh, graph, eta, angular)
    total = np.bincount(boundary, weights=length, minlength=len(pairs))
    bend = np.bincount(boundary, weights=density * length, minlength=len(pairs))
    return pairs, np.divide(bend, total, out=np.zeros(len(pairs)), where=total > 0), total


def region_boundaries(regions: np.ndarray, graph: DualGraph) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The boundaries between adjacent regions.

    Returns
    -------
    cut : (e,) bool array
        The pairs of ``graph`` whose faces lie in different regions.
    pairs : (b, 2) int64 array
        The adjacent region pairs ``(a, b)``, ``a < b``, in label order.
    boundary : (c,) int64 array
        For each cut pair (in pair order), the row of ``pairs`` it belongs to.
    """
    regions = np.asarray(regions, dtype=np.int64)
    i, j = graph.pairs.T
    cut = regions[i] != regions[j]
    ends = np.sort(np.stack([regions[i][cut], regions[j][cut]], axis=1), axis=1)
    pairs, boundary = np.unique(ends, axis=0, return_inverse=True)
    return cut, pairs.reshape(-1, 2), boundary.ravel()


def weakest_boundary(regions: np.ndarray, mesh: Mesh, graph: DualGraph, eta: float = ETA,
                     angular: str = "angle") -> float:
    """The strength of the weakest boundary between two regions (:func:`boundary_strengths`);
    0 for a single region."""
    strength = boundary_strengths(regions, mesh, graph, eta, angular)[1]
    return float(strength.min()) if len(strength) else 0.0


def _mesh_edges(graph: DualGraph) -> tuple[np.ndarray, np.ndarray]:
    """The mesh edge of every dual pair, numbered in the order of their first pair.

    The faces of a non-manifold fan share one edge; the score treats it as one edge (its pairs'
    bends summed), so that a fan costs O(its size), not O(size²) kernel neighbours.

    Returns
    -------
    edge : (e,) int64 array
        The edge number of each pair.
    first : (n_edges,) int64 array
        The first pair of each edge; on a manifold mesh, ``edge`` and ``first`` are ``arange(e)``.
    """
    a, b = graph.edge_vertices.T
    key = a * np.int64(int(graph.edge_vertices.max(initial=0)) + 1) + b
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[inverse.ravel()], first[order]
