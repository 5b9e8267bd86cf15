"""Band and patch construction of the boundary refinement, projection from a proxy, and the
multilevel cut."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components, dijkstra

from multinmf import datasets
from multinmf.formats import as_mesh
from multinmf.graph import dual_graph
from multinmf.metrics import compare
from multinmf.multires import build_proxy
from multinmf.api import SegmentationSolver
from multinmf.metrics import rand_index_error
from multinmf.refine import COARSE_CELL, LEVEL_RATIO, MIN_CELL_EDGES, band_patches, boundary_band, level_cells


@pytest.fixture(scope="module")
def hand():
    shape = datasets.make("hand", 8000)
    mesh = as_mesh(shape.vertices, shape.faces)
    return shape, mesh, dual_graph(mesh)


def boundary_faces(graph, labels):
    i, j = graph.pairs.T
    cut = labels[i] != labels[j]
    return np.unique(np.r_[i[cut], j[cut]])


def test_projection_from_a_decimated_proxy_keeps_the_true_parts(hand):
    shape, mesh, graph = hand
    proxy = build_proxy(mesh, graph, 1500, 0.005)
    assert proxy.decimated and 1400 <= proxy.mesh.n_faces <= 1600
    # majority true label of the full faces mapped to each proxy face, projected back
    votes = np.zeros((proxy.mesh.n_faces, shape.n_parts))
    np.add.at(votes, (proxy.nearest, shape.labels), 1)
    projected = votes.argmax(axis=1)[proxy.nearest]
    assert compare(shape.vertices, shape.faces, projected, shape.labels)["ri"] <= 0.05


@pytest.mark.parametrize("width", [0.05, 0.2])
def test_band_contains_every_boundary_face_and_patches_partition_it(hand, width):
    shape, mesh, graph = hand
    band = boundary_band(mesh, graph, shape.labels, width)
    assert band[boundary_faces(graph, shape.labels)].all()
    assert 0 < band.sum() < mesh.n_faces
    patch = band_patches(mesh, graph, band, 4 * width)
    assert np.all((patch >= 0) == band)  # every band face in exactly one patch, nothing else
    ids = np.unique(patch[band])
    assert np.array_equal(ids, np.arange(len(ids)))
    adjacency = graph.adjacency().tocsr()
    for p in ids[:: max(1, len(ids) // 10)]:
        members = np.flatnonzero(patch == p)
        assert connected_components(adjacency[members][:, members], directed=False)[0] == 1


@pytest.mark.parametrize("width", [0.02, 0.1, 0.5, 5.0])
def test_band_is_every_face_within_the_width_along_the_faces(hand, width):
    shape, mesh, graph = hand
    i, j = graph.pairs.T
    c = mesh.face_centroids
    steps = np.maximum(np.linalg.norm(c[i] - c[j], axis=1), 1e-12 * width)
    seeds = boundary_faces(graph, shape.labels)
    reference = np.isfinite(dijkstra(graph.adjacency(steps), directed=False, indices=seeds, min_only=True,
                                     limit=width))
    assert np.array_equal(boundary_band(mesh, graph, shape.labels, width), reference)


def test_band_grows_with_width_and_is_empty_without_boundaries(hand):
    shape, mesh, graph = hand
    narrow, wide = (boundary_band(mesh, graph, shape.labels, w).sum() for w in (0.05, 0.2))
    assert narrow < wide
    assert not boundary_band(mesh, graph, np.zeros(mesh.n_faces, dtype=int), 0.2).any()


def test_coarse_levels_shrink_by_the_ratio_and_stop_at_a_few_faces():
    assert level_cells(1.0, 1.0) == []  # a proxy as fine as the mesh: no coarse level
    cells = level_cells(1.0, 0.001)
    assert cells[0] == COARSE_CELL
    assert np.allclose(np.divide(cells[:-1], cells[1:]), LEVEL_RATIO)
    assert cells[-1] >= MIN_CELL_EDGES * 0.001 > cells[-1] / LEVEL_RATIO


@pytest.mark.parametrize("name", ["hand", "starfish"])
def test_multilevel_cut_keeps_the_single_level_labels(name):
    # a proxy of 300 faces for 40k makes the mesh dense enough for one coarse level
    shape = datasets.make(name, 40000)
    solver = SegmentationSolver(shape.vertices, shape.faces, proxy_faces=300)
    assert len(level_cells(solver.proxy.edge_length, np.sqrt(solver.mesh.face_areas.mean() * 4 / np.sqrt(3)))) == 1
    for k in (4, 6):
        single = solver.segment(k, multilevel=False).labels
        multi = solver.segment(k, multilevel=True).labels
        assert rand_index_error(single, multi) <= 0.03
        assert rand_index_error(multi, shape.labels) <= rand_index_error(single, shape.labels) + 0.005
