"""Region post-processing: split disconnected labels, merge fragments, number by area."""

import numpy as np

from multinmf.graph import dual_graph
from multinmf.labels import (cad_patches, finalize_labels, merge_small_regions, number_by_area, pieces_per_label,
                             shared_edge_lengths, snap_to_creases, split_disconnected)
from multinmf.mesh import from_arrays

from conftest import grid


def strip(n=6):
    """A 1 x n strip of unit cells: faces 2c and 2c+1 form cell c... ordered along x."""
    mesh = from_arrays(*grid(n, 1))
    cell = np.r_[np.arange(n), np.arange(n)]  # grid() lists all 'abc' triangles, then all 'acd'
    return mesh, dual_graph(mesh), cell


def test_split_gives_each_connected_piece_its_own_label():
    mesh, graph, cell = strip()
    labels = np.where((cell < 2) | (cell >= 4), 0, 1)
    regions = split_disconnected(labels, graph)
    assert len(np.unique(regions)) == 3
    assert len(np.unique(regions[cell < 2])) == 1 and regions[cell < 2][0] != regions[cell >= 4][0]


def test_small_fragment_joins_the_neighbour_with_the_longest_boundary():
    mesh = from_arrays(*grid(4, 4))
    graph = dual_graph(mesh)
    centroids = mesh.face_centroids
    labels = np.where(centroids[:, 0] < 2, 0, 1)
    fragment = np.flatnonzero((centroids[:, 0] > 1) & (centroids[:, 0] < 2) & (centroids[:, 1] < 1))
    labels[fragment[0]] = 2  # one triangle touching region 0 on two edges... or region 1
    merged = merge_small_regions(labels, graph, mesh.face_areas, shared_edge_lengths(mesh, graph), min_area=1.0)
    assert len(np.unique(merged)) == 2
    assert merged[fragment[0]] == merged[fragment[1]]


def test_region_that_is_a_whole_component_is_kept():
    V, F = grid(2, 2)
    V2 = np.vstack([V, V + [10, 0, 0]])
    mesh = from_arrays(V2, np.vstack([F, F + len(V)]))
    graph = dual_graph(mesh)
    labels = np.r_[np.zeros(len(F)), np.ones(len(F))].astype(int)
    merged = merge_small_regions(labels, graph, mesh.face_areas, shared_edge_lengths(mesh, graph), min_area=100.0)
    assert len(np.unique(merged)) == 2


def test_numbering_is_by_decreasing_area():
    areas = np.array([1.0, 1.0, 5.0, 2.0, 2.0])
    assert number_by_area(np.array([7, 7, 3, 9, 9]), areas).tolist() == [2, 2, 0, 1, 1]


def test_finalize_yields_connected_regions():
    mesh, graph, cell = strip(8)
    labels = cell % 2  # alternating cells: every label is disconnected
    final = finalize_labels(labels, mesh, graph, min_region_fraction=0.0)
    assert final.max() + 1 == 8
    final = finalize_labels(labels, mesh, graph, min_region_fraction=0.2)
    assert final.max() + 1 < 8
    for region in np.unique(final):
        assert len(np.unique(split_disconnected((final == region).astype(int), graph)[final == region])) == 1


def test_pieces_per_label_counts_connected_pieces():
    mesh, graph, cell = strip(8)
    labels = np.where(cell < 2, 0, np.where(cell < 4, 1, np.where(cell < 6, 0, 3)))
    assert pieces_per_label(labels, graph).tolist() == [2, 1, 0, 1]  # label 2 is absent
    assert pieces_per_label(finalize_labels(labels, mesh, graph, min_region_fraction=0.0), graph).tolist() == [1] * 4


def _fine_box():
    import trimesh

    box = trimesh.creation.box().subdivide().subdivide().subdivide()  # 768 faces, 6 flat sides
    return from_arrays(box.vertices, box.faces)


def test_slivers_beside_creases_snap_onto_them_and_real_cuts_stay():
    mesh = _fine_box()
    graph = dual_graph(mesh)
    side = np.argmax(np.abs(mesh.face_normals), axis=1) * 2 + (mesh.face_normals.sum(axis=1) > 0)
    y, z = mesh.face_centroids[:, 1], mesh.face_centroids[:, 2]
    jagged = np.where((side == 0) & (y > 0.3), 2, side)  # a strip of side 0 along its crease with side 2
    np.testing.assert_array_equal(snap_to_creases(jagged, mesh, graph, reach=0.3), side)
    halved = np.where((side == 0) & (z > 0), 6, side)  # a cut across the middle of side 0
    np.testing.assert_array_equal(snap_to_creases(halved, mesh, graph, reach=0.3), halved)


def test_smooth_surfaces_and_label_losses_are_left_alone():
    import trimesh

    sphere = trimesh.creation.icosphere(3)
    mesh = from_arrays(sphere.vertices, sphere.faces)
    labels = (mesh.face_centroids[:, 0] > 0.1).astype(int)
    np.testing.assert_array_equal(snap_to_creases(labels, mesh, dual_graph(mesh), reach=1.0), labels)
    box = _fine_box()
    side = np.argmax(np.abs(box.face_normals), axis=1) * 2 + (box.face_normals.sum(axis=1) > 0)
    y, z = box.face_centroids[:, 1], box.face_centroids[:, 2]
    strips = np.select([(side == 0) & (y > 0.3), (side == 0) & (y < -0.3), (side == 0) & (z > 0.3)],
                       [10, 11, 12], side)  # three labels living only in slivers: snapping would lose them
    np.testing.assert_array_equal(snap_to_creases(strips, box, dual_graph(box), reach=0.3), strips)


def test_cad_parts_are_meshes_of_small_crease_patches():
    import trimesh

    box = _fine_box()
    count, patch, smooth = cad_patches(box, dual_graph(box))
    assert count == 6 and len(np.unique(patch)) == 6 and not smooth.all()
    sphere = trimesh.creation.icosphere(3)
    mesh = from_arrays(sphere.vertices, sphere.faces)
    assert cad_patches(mesh, dual_graph(mesh)) is None  # one smooth patch
