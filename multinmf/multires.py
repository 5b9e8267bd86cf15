"""Multiresolution segmentation: decimated proxy -> segmentation -> projection -> refinement.

The dense method needs an (m, m) matrix, so it cannot run on a scanned mesh. Here it runs on a
proxy of about ``proxy_faces`` faces made by quadric decimation (fast-simplification), and every
face of the full mesh takes the labels and memberships of its nearest proxy face of the same
connected component. Boundaries are then refined at full resolution near the proxy's cuts
(:mod:`multinmf.refine`) and the regions are cleaned as at full resolution. Everything at full
resolution is linear in the face count.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .affinity import PROXY_ADVICE, AffinityProblem, prepare_affinities
from .decimate import decimate_parts
from .factorize import AUTO_K, Factorization, Memo, factorize_for_k
from .forks import thread_map
from .graph import DualGraph
from .labels import absorb_fragments, argmax_labels, cad_patches, finalize_labels, snap_to_creases
from .mesh import Mesh
from .params import Params
from .progress import Timer
from .refine import refine_boundaries
from .result import Segmentation, make_segmentation

#: A kept component is never decimated below this many faces.
MIN_COMPONENT_FACES = 24


@dataclass(frozen=True, eq=False)
class Proxy:
    """A decimated stand-in of a mesh and the map from the mesh's faces to it.

    Attributes
    ----------
    mesh : Mesh
        The proxy (p faces).
    nearest : (m,) int64 array
        For every face of the full mesh, the proxy face whose centroid is nearest within the
        same connected component (components too small to be in the proxy use the nearest
        proxy face anywhere).
    edge_length : float
        Mean edge length of the proxy: the scale of the projection's error.
    decimated : bool
        False when the mesh was small enough to be its own proxy.
    """

    mesh: Mesh
    nearest: np.ndarray
    edge_length: float
    decimated: bool


def build_proxy(mesh: Mesh, graph: DualGraph, target_faces: int, min_region_fraction: float) -> Proxy:
    """Decimate every connected component of ``mesh`` in proportion to its area.

    Parameters
    ----------
    mesh : Mesh
    graph : DualGraph
        Dual graph of ``mesh`` (its components are the mesh's).
    target_faces : int
        Approximate face count of the proxy.
    min_region_fraction : float
        Components with less than this fraction of the area (except the largest) are left out
        of the proxy; their faces map to the nearest proxy face, and at full resolution they
        become regions of their own when regions are split.

    Returns
    -------
    Proxy
    """
    if mesh.n_faces <= target_faces:
        return Proxy(mesh, np.arange(mesh.n_faces), mean_edge_length(mesh), False)
    n_components, component = graph.components()
    area = np.bincount(component, weights=mesh.face_areas, minlength=n_components)
    targets = component_targets(area, target_faces, min_region_fraction)
    pieces = decimate_parts(mesh.vertices, mesh.welded_faces, component, targets)
    locator = ProxyLocator.of_pieces(pieces, np.flatnonzero(targets))
    proxy = Mesh(locator.vertices, locator.faces, np.arange(len(locator.faces)), len(locator.faces),
                 f"{mesh.name} (proxy)")
    return Proxy(proxy, locator.nearest(mesh.face_centroids, component), mean_edge_length(proxy), True)


def component_targets(area: np.ndarray, target_faces: int, min_region_fraction: float) -> np.ndarray:
    """(c,) int64 proxy face count of each connected component, of areas ``area``: in proportion
    to its area (at least :data:`MIN_COMPONENT_FACES`), 0 for the components left out (less than
    ``min_region_fraction`` of the area, except the largest)."""
    kept = area >= min_region_fraction * area.sum()
    kept[np.argmax(area)] = True
    budget = target_faces * area / area[kept].sum()
    return np.where(kept, np.maximum(MIN_COMPONENT_FACES, budget.astype(np.int64)), 0)


@dataclass(frozen=True, eq=False)
class ProxyLocator:
    """The proxy of a mesh's components and, for any faces of the mesh, their proxy faces.

    Attributes
    ----------
    vertices : (n, 3) float64 array
    faces : (p, 3) int64 array
        The proxy: the decimated components one after the other.
    component_faces : dict
        Component id -> the slice of ``faces`` that is its decimated copy.
    """

    vertices: np.ndarray
    faces: np.ndarray
    component_faces: dict[int, slice]

    @classmethod
    def of_pieces(cls, pieces: Sequence[tuple[np.ndarray, np.ndarray]], components: Sequence[int]) -> ProxyLocator:
        """The proxy made of the decimated ``pieces`` ``(V, F)`` of ``components``, in order."""
        vertices, faces, component_faces = [], [], {}
        n_vertices = n_faces = 0
        for c, (V, F) in zip(components, pieces):
            vertices.append(V)
            faces.append(F + n_vertices)
            component_faces[int(c)] = slice(n_faces, n_faces + len(F))
            n_vertices, n_faces = n_vertices + len(V), n_faces + len(F)
        return cls(np.concatenate(vertices), np.concatenate(faces), component_faces)

    def nearest(self, points: np.ndarray, component: np.ndarray) -> np.ndarray:
        """(m,) int64 index of the proxy face nearest each point (face centroid) in the point's
        component, or anywhere in the proxy for the components left out of it."""
        centroids = self.vertices[self.faces].mean(axis=1)
        nearest = np.empty(len(points), dtype=np.int64)
        n_components = int(component.max(initial=-1)) + 1
        order = np.argsort(component, kind="stable")
        starts = np.r_[0, np.cumsum(np.bincount(component, minlength=n_components))]
        left_out = np.ones(n_components, dtype=bool)
        for c, faces in self.component_faces.items():
            if c >= n_components or starts[c] == starts[c + 1]:
                continue
            left_out[c] = False
            members = order[starts[c]:starts[c + 1]]
            if members[-1] - members[0] == len(members) - 1:
                members = slice(members[0], members[-1] + 1)  # contiguous: views instead of copies
            nearest[members] = faces.start + _nearest(cKDTree(centroids[faces]), points[members])
        elsewhere = left_out[component]
        if elsewhere.any():
            nearest[elsewhere] = _nearest(cKDTree(centroids), points[elsewhere])
        return nearest


def _nearest(tree: cKDTree, points: np.ndarray) -> np.ndarray:
    """``tree.query(points)[1]``, the index of each point's nearest tree point, with fewer queries.

    The points are taken in runs of ``_RUN`` (a file's faces mostly follow its surface). The mean
    of a run is queried for its two nearest tree points, at distances ``d1 <= d2``: by the triangle
    inequality, a point of the run closer than ``(d2 - d1) / 2`` to the mean has the first one as
    its only nearest tree point, and takes it without a query. A margin (``_RUN_MARGIN`` of the
    gap, and a gap far above float rounding) keeps the answer the tree's own; the other points
    are queried.
    """
    n_runs = len(points) // _RUN
    if n_runs == 0 or tree.n < 2:
        return tree.query(points, workers=-1)[1]
    in_runs = n_runs * _RUN
    columns = [np.ascontiguousarray(points[:in_runs, k]).reshape(n_runs, _RUN) for k in range(3)]
    mean = np.stack([column.mean(axis=1) for column in columns], axis=1)
    distance, index = tree.query(mean, k=2, workers=-1)
    gap = distance[:, 1] - distance[:, 0]
    scale = max(float(np.abs(points).max()), float(np.abs(tree.data).max()))
    reach = np.where(gap > 1e-9 * (distance[:, 1] + scale), _RUN_MARGIN * gap, 0.0)
    offset, difference = np.zeros((n_runs, _RUN)), np.empty((n_runs, _RUN))
    for k, column in enumerate(columns):
        np.subtract(column, mean[:, k, None], out=difference)
        difference *= difference
        offset += difference
    nearest = np.empty(len(points), dtype=np.int64)
    nearest[:in_runs] = np.repeat(index[:, 0], _RUN)
    unsure = np.ones(len(points), dtype=bool)
    unsure[:in_runs] = (offset >= (reach**2)[:, None]).ravel()
    nearest[unsure] = tree.query(points[unsure], workers=-1)[1]
    return nearest


#: _nearest: points per run ...
_RUN = 16
#: ... and the fraction of a run's gap ``d2 - d1`` within which its points skip the query.
_RUN_MARGIN = 0.45


def mean_edge_length(mesh: Mesh) -> float:
    """Mean length of the mesh's triangle edges (each interior edge counted twice)."""
    V, F = mesh.vertices, mesh.faces
    lengths = np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=2)
    return float(lengths.mean())


def proxy_problems(proxy: Mesh, params: Params) -> list[AffinityProblem]:
    """The candidate affinity problems of a proxy (its distances are exact up to float32 rounding,
    with fewer Dijkstra sources)."""
    return prepare_affinities(proxy, **params.affinity_options(), advice=PROXY_ADVICE, exact_distances=False)


def factorize_proxy(problems: Sequence[AffinityProblem], k: int | str, params: Params, timer: Timer,
                    memo: Memo | None = None) -> tuple[int, AffinityProblem, Factorization, np.ndarray]:
    """Choose k and factorise the proxy's problems: ``(k, problem, factors, proxy_labels)``, the
    best problem and its factors, and its argmax labels with small fragments absorbed (``memo``:
    see :func:`multinmf.factorize.factorize_for_k`); the candidates are factorised at once, in
    threads (:func:`multinmf.forks.thread_map`)."""
    def proxy_labels_of(problem, factors):
        return absorb_fragments(argmax_labels(factors.memberships), problem.mesh, problem.graph,
                                params.min_region_fraction)

    with timer.stage("choose_k" if k == AUTO_K else params.method):
        return factorize_for_k(problems, k, params, proxy_labels_of, memo, thread_map)


def segment_with_proxy(mesh: Mesh, graph: DualGraph, proxy: Proxy, problems: Sequence[AffinityProblem], k: int | str,
                       params: Params, shared_timings: dict[str, float], map_patches: Callable = map,
                       memo: Memo | None = None) -> Segmentation:
    """Segment ``mesh`` with ``k`` parts through its proxy's prepared affinity problems.

    Parameters
    ----------
    mesh, graph : Mesh, DualGraph
        The full-resolution mesh and its dual graph.
    proxy : Proxy
        From :func:`build_proxy`.
    problems : sequence of AffinityProblem
        The candidate affinities of ``proxy.mesh``.
    k : int or "auto"
    params : Params
    shared_timings : dict
        Seconds of the k-independent stages (graph, proxy, proxy affinity), reported first.
    map_patches : callable
        ``map``-like engine for the refinement's patch problems (see :func:`refine_boundaries`).
    memo : dict, optional
        The proxy factorisations already made (see :func:`multinmf.factorize.factorize_for_k`).

    Returns
    -------
    Segmentation
    """
    timer = Timer()
    k, problem, factors, proxy_labels = factorize_proxy(problems, k, params, timer, memo)
    with timer.stage("projection"):
        labels = proxy_labels[proxy.nearest]
        memberships = factors.memberships[:, proxy.nearest]
    band_faces = 0
    with timer.stage("creases"):
        cad = cad_patches(mesh, graph) if params.snap_creases else None
    if params.refine and k > 1:
        with timer.stage("refine"):
            patch_params = replace(params, affinity=problem.kind)  # patch NMF: the chosen affinity
            labels, memberships, band_faces = refine_boundaries(mesh, graph, labels, memberships, proxy.edge_length,
                                                                patch_params, map_patches, cad)
    with timer.stage("labels"):
        if cad is not None:
            labels = snap_to_creases(labels, mesh, graph, params.band_width * proxy.edge_length, cad)
        labels = finalize_labels(labels, mesh, graph, split=params.split_regions,
                                 min_region_fraction=params.min_region_fraction)
    info = {"proxy_faces": proxy.mesh.n_faces, "proxy_edge_length": proxy.edge_length,
            "chosen_affinity": problem.kind, "band_faces": band_faces}
    return make_segmentation(mesh, labels, factors, k, {**shared_timings, **timer.seconds}, params,
                             memberships=memberships, info=info)
