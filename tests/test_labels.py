"""Region post-processing: split disconnected labels, merge fragments, number by area."""

import numpy as np

from multinmf.graph import dual_graph
from multinmf.labels import (finalize_labels, merge_small_regions, number_by_area, pieces_per_label,
                             shared_edge_lengths, split_disconnected)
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
