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
from multinmf.labels import cad_patches, crease_patches, loose_patches, soft_crease_turn
from multinmf.mesh import from_arrays
from multinmf.metrics import crease_fraction
from multinmf.params import Params
from multinmf.refine import (COARSE_CELL, LEVEL_RATIO, MIN_CELL_EDGES, band_patches, boundary_band, level_cells,
                             refine_boundaries)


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


def _fine_box():
    import trimesh

    box = trimesh.creation.box().subdivide().subdivide().subdivide().subdivide()  # 3072 faces, 6 flat sides
    return from_arrays(box.vertices, box.faces)


def _memberships(x, at, width):
    """Two labels' memberships changing from label 0 to label 1 around ``x = at``, (2, m) float32."""
    one = 1.0 / (1.0 + np.exp(-(x - at) / width))
    return np.stack([1.0 - one, one]).astype(np.float32)


@pytest.mark.parametrize("at", [0.2, -0.25])
def test_a_cut_across_flat_sides_of_a_cad_part_moves_onto_a_crease(at):
    mesh = _fine_box()
    graph = dual_graph(mesh)
    x = mesh.face_centroids[:, 0]
    memberships = _memberships(x, at, 0.05)
    labels = np.argmax(memberships, axis=0)
    scale = 0.1  # the band (1.5 scale) reaches no crease from the cut
    plain, _, _ = refine_boundaries(mesh, graph, labels, memberships, scale, Params())
    assert crease_fraction(mesh.vertices, mesh.welded_faces, plain) < 0.05
    cad = cad_patches(mesh, graph)
    assert cad is not None and cad[0] == 6
    moved, _, _ = refine_boundaries(mesh, graph, labels, memberships, scale, Params(), cad=cad)
    assert crease_fraction(mesh.vertices, mesh.welded_faces, moved) > 0.99
    # the four crossed sides go to the label holding most of them; the end faces keep theirs
    majority = int(at < 0)
    crossed = np.abs(mesh.face_normals[:, 0]) < 0.5
    assert (moved[crossed] == majority).all()
    assert (moved[x < -0.49] == 0).all() and (moved[x > 0.49] == 1).all()


def _filleted_step(radius=0.1, n=40):
    """A strip (1 wide along y) lying flat on z = 0 for x < 0, turning up through a quarter-circle
    fillet of ``radius`` (concave side up) into a wall x = radius, z > radius; ``n`` rows per unit."""
    flat = np.linspace(-1.0, 0.0, n + 1)
    arc = np.linspace(0.0, np.pi / 2, max(int(n * radius * np.pi / 2), 4) + 1)[1:] if radius > 0 else np.zeros(0)
    wall = np.linspace(radius, 1.0 + radius, n + 1)[1:]
    profile = np.r_[np.c_[flat, np.zeros_like(flat)], np.c_[radius * np.sin(arc), radius * (1 - np.cos(arc))],
                    np.c_[np.full_like(wall, radius), wall]]
    ys = np.linspace(0.0, 1.0, n + 1)
    V = np.stack([np.repeat(profile[:, 0], len(ys)), np.tile(ys, len(profile)), np.repeat(profile[:, 1], len(ys))],
                 axis=1)
    idx = np.arange(len(V)).reshape(len(profile), len(ys))
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return from_arrays(V, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]))


def test_soft_crease_turn_measures_a_fillet_and_ignores_flat_faces_and_sharp_creases():
    fillet = _filleted_step(radius=0.1)
    graph = dual_graph(fillet)
    _, _, smooth = crease_patches(fillet, graph)
    assert smooth.all()  # the fillet has no edge sharper than the crease angle
    points = np.array([[0.1 * np.sin(np.pi / 4), 0.5, 0.1 * (1 - np.cos(np.pi / 4))], [-0.6, 0.5, 0.0]])
    every = np.arange(len(graph.pairs))
    turn = soft_crease_turn(fillet, graph, smooth, points, every, radius=0.3, eta=1.0)
    assert abs(np.degrees(turn[0]) - 90) < 15 and np.degrees(turn[1]) < 1
    sharp = _filleted_step(radius=0.0)  # the same step with a sharp corner: a crease, not a fillet
    sharp_graph = dual_graph(sharp)
    _, _, sharp_smooth = crease_patches(sharp, sharp_graph)
    assert not sharp_smooth.all()
    corner = soft_crease_turn(sharp, sharp_graph, sharp_smooth, points[:1], np.arange(len(sharp_graph.pairs)),
                              radius=0.3, eta=1.0)
    assert np.degrees(corner[0]) < 1


def test_only_patches_crossed_away_from_a_fillet_are_loose():
    mesh = _filleted_step(radius=0.1)
    graph = dual_graph(mesh)
    patches = crease_patches(mesh, graph)
    c = mesh.face_centroids
    every = np.arange(len(graph.pairs))
    along_fillet = (c[:, 0] > 0.1 * np.sin(np.pi / 4)).astype(int)
    assert not loose_patches(mesh, graph, along_fillet, patches, every, radius=0.3, eta=1.0).any()
    across_flat = (c[:, 0] > -0.6).astype(int)
    assert loose_patches(mesh, graph, across_flat, patches, every, radius=0.3, eta=1.0).all()
    assert not loose_patches(mesh, graph, np.zeros(mesh.n_faces, int), patches, every, 0.3, 1.0).any()
