"""Dual graph, local distances, all-pairs distances and affinity on hand-built meshes."""

import os
import threading

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra, shortest_path

from multinmf import affinity as affinity_module
from multinmf import distances as distances_module
from multinmf.affinity import (SIGMA_FRACTION, affinity_inplace, degrees, mean_finite_distance, prepare_affinity,
                               weight_by_area)
from multinmf.distances import PARALLEL_MIN_FACES, distance_workers, geodesic_distances, independent_faces
from multinmf.graph import dual_graph, local_distances
from multinmf.mesh import from_arrays

from conftest import grid, tetrahedron


def hinge(z: float):
    """Two triangles sharing the edge (0,1); the far corner of the second is lifted by z."""
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, -1, 0], [0.5, 1, z]], float)
    return from_arrays(V, [[0, 1, 2], [1, 0, 3]])


def test_two_triangles_share_one_edge():
    graph = dual_graph(hinge(0.0))
    assert graph.pairs.tolist() == [[0, 1]]
    assert sorted(graph.edge_vertices[0].tolist()) == [0, 1]


def test_concave_edges_weigh_more_than_convex_ones():
    # Face 0 of the hinge faces -z, so a far corner lowered below the plane makes a valley.
    concave, convex = hinge(-0.5), hinge(0.5)
    both = from_arrays(np.vstack([concave.vertices, convex.vertices + [5, 0, 0]]),
                       np.vstack([concave.faces, convex.faces + 4]))
    dist = local_distances(both, dual_graph(both), delta=0.0, eta=0.15)
    assert dist[0] / dist[1] == pytest.approx(1 / 0.15)


def bent_strip(turns_deg: list[float]):
    """A unit-wide strip extruded along x from a profile in the yz plane with unit segments, each
    turning by the given angle from the previous one."""
    heading = np.radians(np.r_[0.0, np.cumsum(turns_deg)])
    profile = np.vstack([[0.0, 0.0], np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1), 0)])
    n = len(profile)
    V = np.vstack([np.c_[np.zeros(n), profile], np.c_[np.ones(n), profile]])
    s = np.arange(n - 1)
    F = np.vstack([np.stack([s, s + 1, s + n], 1), np.stack([s + 1, s + n + 1, s + n], 1)])
    return from_arrays(V, F)


@pytest.mark.parametrize("n", [3, 9, 27])
def test_angle_term_sums_to_the_same_bend_at_any_resolution(n):
    # A 90-degree crease, then a 90-degree arc made of n joints: with the dihedral angle the arc
    # is as far across as the crease whatever n; with 1 - cos it fades like 1/n.
    turns = [0.0, 90.0, 0.0] + [90.0 / n] * n + [0.0]
    mesh = bent_strip(turns)
    graph = dual_graph(mesh)
    low, high = np.sort(graph.edge_vertices, axis=1).T
    joint = high - low == len(turns) + 2  # the edge (p, p + n) at profile vertex p
    turn_of_joint = np.array(turns)[low[joint] - 1]
    for angular, expected in (("angle", 1.0), ("cosine", n * (1 - np.cos(np.pi / 2 / n)))):
        bend = local_distances(mesh, graph, delta=0.0, angular=angular)[joint]
        crease, arc = bend[turn_of_joint == 90.0].sum(), bend[turn_of_joint == 90.0 / n].sum()
        assert arc / crease == pytest.approx(expected, rel=1e-6)


def test_geodesic_term_goes_through_the_shared_edge_midpoint():
    mesh = hinge(0.0)
    dist = local_distances(mesh, dual_graph(mesh), delta=1.0)
    assert dist[0] == pytest.approx(1.0)  # normalised by its own mean


def test_non_manifold_edge_connects_every_pair():
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]], float)
    graph = dual_graph(from_arrays(V, [[0, 1, 2], [1, 0, 3], [0, 1, 4]]))
    assert graph.pairs.tolist() == [[0, 1], [0, 2], [1, 2]]


def test_duplicate_faces_give_one_pair():
    V, F = tetrahedron()
    graph = dual_graph(from_arrays(V, np.vstack([F, F[:1]])))
    pairs = {tuple(p) for p in graph.pairs.tolist()}
    assert len(pairs) == len(graph.pairs)
    assert (0, 4) in pairs


def test_boundary_edges_connect_nothing_and_components_are_found():
    V1, F1 = tetrahedron()
    V2, F2 = tetrahedron(offset=3.0)
    mesh = from_arrays(np.vstack([V1, V2]), np.vstack([F1, F2 + 4]))
    count, labels = dual_graph(mesh).components()
    assert count == 2 and labels[:4].tolist() == [labels[0]] * 4
    assert len(dual_graph(from_arrays(*grid(1, 1))).pairs) == 1


def test_all_pairs_distances_match_scipy_in_any_block_size():
    mesh = from_arrays(*grid(6, 5))
    graph = dual_graph(mesh)
    w = local_distances(mesh, graph, delta=0.5)
    expected = dijkstra(graph.adjacency(w), directed=False)
    for block in (8 * mesh.n_faces, 8 * mesh.n_faces * 7, 1 << 20):
        got = geodesic_distances(graph, w, block_bytes=block)
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, expected, rtol=1e-6)


def _grid_and_tetrahedron():
    """A 20 x 15 grid (600 faces) and a tetrahedron apart: two components, with their local distances."""
    V, F = grid(20, 15)
    T, TF = tetrahedron(offset=30.0)
    mesh = from_arrays(np.vstack([V, T]), np.vstack([F, TF + len(V)]))
    graph = dual_graph(mesh)
    return graph, local_distances(mesh, graph, delta=0.5)


@pytest.mark.parametrize("workers", [2, 3])
def test_rows_shared_among_processes_equal_one_process_and_floyd_warshall(workers):
    graph, w = _grid_and_tetrahedron()
    reference = shortest_path(graph.adjacency(w).toarray(), method="FW", directed=False)
    alone = geodesic_distances(graph, w, workers=1)
    rows = []
    shared = geodesic_distances(graph, w, workers=workers, block_bytes=8 * graph.n_faces * 50, progress=rows.append)
    assert shared.dtype == np.float32 and shared.shape == (graph.n_faces, graph.n_faces)
    assert np.array_equal(shared, alone), "the processes compute every row as one process does"
    assert sum(rows) == graph.n_faces
    assert np.array_equal(np.isinf(shared), np.isinf(reference)) and np.isinf(shared[0, -1])
    finite = np.isfinite(reference)
    np.testing.assert_allclose(shared[finite], reference[finite], rtol=1e-6)


@pytest.mark.parametrize("sizes", [[312] * 11 + [32] * 12, [5, 1, 1, 1], [7], [3, 3, 3, 3, 3]])
@pytest.mark.parametrize("workers", [1, 2, 3])
def test_every_task_goes_to_one_share_and_the_shares_differ_by_at_most_the_largest_task(sizes, workers):
    tasks = [distances_module._Task(np.arange(size)) for size in sizes]
    shares = distances_module._balanced_shares(tasks, workers)
    assert len(shares) == workers
    assert sorted(map(id, (task for share in shares for task in share))) == sorted(map(id, tasks))
    sources = [sum(len(task.sources) for task in share) for share in shares]
    assert max(sources) - min(sources) <= max(sizes)
    if sizes[0] == 312 and workers == 2:  # the smaller tasks even out the groups: PSB 42's case
        assert max(sources) - min(sources) <= 32


@pytest.mark.parametrize("failure", [("_child_rows", lambda *args: os._exit(3)),  # the process dies
                                     ("start_child", lambda *args: None)])  # no process to be had
def test_rows_of_a_process_that_failed_are_computed_by_the_caller(monkeypatch, failure):
    graph, w = _grid_and_tetrahedron()
    monkeypatch.setattr(distances_module, *failure)
    rows = []
    got = geodesic_distances(graph, w, workers=2, progress=rows.append)
    assert np.array_equal(got, geodesic_distances(graph, w, workers=1)) and sum(rows) == graph.n_faces


def test_an_independent_set_is_maximal_and_leaves_lone_faces_out():
    graph, _ = _grid_and_tetrahedron()
    lone = from_arrays(np.vstack([grid(2, 2)[0], [[9, 9, 0], [10, 9, 0], [9, 10, 0]]]),
                       np.vstack([grid(2, 2)[1], [[9, 10, 11]]]))
    for g in (graph, dual_graph(lone)):
        chosen = independent_faces(g)
        i, j = g.pairs.T
        assert not (chosen[i] & chosen[j]).any(), "no two chosen faces are neighbours"
        neighbours = np.bincount(g.pairs.ravel(), minlength=g.n_faces)
        touched = np.bincount(np.r_[i[chosen[j]], j[chosen[i]]], minlength=g.n_faces) > 0
        assert np.all(chosen | touched | (neighbours == 0)), "every other face with a neighbour touches one"
        assert not chosen[neighbours == 0].any()
    assert 0.3 < independent_faces(graph).mean() < 0.5


@pytest.mark.parametrize("workers", [1, 2])
def test_rows_from_the_neighbours_rows_equal_dijkstra_up_to_float32_rounding(workers):
    graph, w = _grid_and_tetrahedron()
    exact = geodesic_distances(graph, w, workers=1)
    rows = []
    got = geodesic_distances(graph, w, workers=workers, exact=False, progress=rows.append)
    assert got.dtype == np.float32 and sum(rows) == graph.n_faces
    assert np.array_equal(np.isinf(got), np.isinf(exact)) and np.all(np.diag(got) == 0)
    finite = np.isfinite(exact)
    np.testing.assert_allclose(got[finite], exact[finite], rtol=3e-7)
    chosen = independent_faces(graph)
    assert np.array_equal(got[~chosen], exact[~chosen]), "the rows outside the set are Dijkstra's"


def test_distances_use_one_process_on_small_graphs_and_off_the_main_thread():
    assert distance_workers(PARALLEL_MIN_FACES - 1) == 1
    if len(os.sched_getaffinity(0)) > 1:
        assert distance_workers(3000) > 1
    seen = []
    thread = threading.Thread(target=lambda: seen.append(distance_workers(3000)))
    thread.start()
    thread.join()
    assert seen == [1]


def _two_components_distances():
    V1, F1 = tetrahedron()
    V2, F2 = tetrahedron(offset=3.0)
    mesh = from_arrays(np.vstack([V1, V2]), np.vstack([F1, F2 + 4]))
    graph = dual_graph(mesh)
    return geodesic_distances(graph, local_distances(mesh, graph))


def test_reciprocal_affinity_diagonal_is_the_nearest_neighbours():
    G = _two_components_distances()
    expected_off = 1.0 / G[0, 1]
    A = affinity_inplace(G.copy(), "reciprocal")
    assert A[0, 1] == pytest.approx(expected_off)
    off = A - np.diag(np.diag(A))
    np.testing.assert_allclose(np.diag(A), off.max(axis=1))
    assert np.all(A[:4, 4:] == 0) and np.allclose(A, A.T)


def test_gaussian_affinity_uses_half_the_mean_distance():
    G = _two_components_distances()
    sigma = SIGMA_FRACTION * mean_finite_distance(G)
    finite = np.isfinite(G) & ~np.eye(len(G), dtype=bool)
    assert sigma == pytest.approx(0.5 * G[finite].mean(), rel=1e-6)
    A = affinity_inplace(G.copy(), "gaussian")
    np.testing.assert_allclose(A[finite], np.exp(-G[finite] ** 2 / (2 * sigma**2)), rtol=1e-5)
    assert np.all(np.diag(A) == 1) and np.all(A[:4, 4:] == 0)
    np.testing.assert_allclose(degrees(A), A.sum(axis=1), rtol=1e-6)


def test_area_weighting_makes_the_markov_matrix_average_over_the_surface():
    K = affinity_inplace(_two_components_distances(), "gaussian")
    areas = np.array([1.0, 2.0, 3.0, 4.0, 1.0, 1.0, 2.0, 2.0])
    A = weight_by_area(K.copy(), areas)
    a = areas / areas.mean()
    np.testing.assert_allclose(A, a[:, None] * K * a[None, :], rtol=1e-6)
    assert np.allclose(A, A.T)
    S = A / degrees(A)[:, None]  # diag(row_scale) A
    np.testing.assert_allclose(S, K * a / (K @ a)[:, None], rtol=1e-5)


def test_area_weighting_is_a_no_op_on_equal_faces():
    mesh = from_arrays(*grid(4, 4))  # all faces have the same area
    plain, weighted = (prepare_affinity(mesh, area_weighted=w) for w in (False, True))
    np.testing.assert_allclose(weighted.affinity, plain.affinity, rtol=1e-6)


def test_local_affinity_uses_a_width_per_face():
    G = _two_components_distances()
    finite = np.isfinite(G) & ~np.eye(len(G), dtype=bool)
    sigma = SIGMA_FRACTION * np.array([G[i][finite[i]].mean() for i in range(len(G))])
    A = affinity_inplace(G.copy(), "local")
    expected = np.exp(-np.where(finite, G, 0) ** 2 / (2 * np.outer(sigma, sigma)))
    np.testing.assert_allclose(A[finite], expected[finite], rtol=1e-5)
    assert np.all(np.diag(A) == 1) and np.all(A[:4, 4:] == 0) and np.allclose(A, A.T)


@pytest.mark.parametrize("kind", ["reciprocal", "gaussian", "local"])
def test_affinity_and_degrees_do_not_depend_on_the_block_of_rows(kind, monkeypatch):
    graph, w = _grid_and_tetrahedron()
    connected = from_arrays(*grid(20, 15))
    connected_graph = dual_graph(connected)
    one_component = geodesic_distances(connected_graph, local_distances(connected, connected_graph))
    for G in (geodesic_distances(graph, w), one_component):  # 604 and 600 rows: two blocks of 1 MiB
        finite = np.isfinite(G)
        assert mean_finite_distance(G) == pytest.approx(G[finite].sum() / (finite.sum() - len(G)), rel=1e-6)
        small = affinity_inplace(G.copy(), kind)
        monkeypatch.setattr(affinity_module, "CACHE_BLOCK_BYTES", 1 << 30)  # one block
        whole = affinity_inplace(G.copy(), kind)
        monkeypatch.undo()
        assert np.array_equal(small, whole) and np.array_equal(degrees(small), degrees(whole))


def test_unknown_affinity_is_refused():
    with pytest.raises(ValueError, match="affinity must be one of"):
        affinity_inplace(np.zeros((2, 2), np.float32), "cosine")


@pytest.mark.parametrize("workers,block", [(1, 64 << 20), (2, 64 << 20), (2, 8 * 1500 * 40)])
def test_exact_rows_derived_from_neighbours_are_dijkstras_to_the_bit(monkeypatch, workers, block):
    from multinmf import datasets

    shape = datasets.make("starfish", 1500)
    mesh = from_arrays(shape.vertices, shape.faces)
    graph = dual_graph(mesh)
    w = local_distances(mesh, graph)
    reference = dijkstra(graph.adjacency(w), directed=True).astype(np.float32)
    sources = []

    def counted(csr, directed, indices):
        sources.append(len(indices))
        return dijkstra(csr, directed=directed, indices=indices)

    if workers == 1:  # the count is seen in this process only
        monkeypatch.setattr(distances_module, "dijkstra", counted)
    rows = []
    got = geodesic_distances(graph, w, workers=workers, block_bytes=block, progress=rows.append)
    assert np.array_equal(got, reference) and sum(rows) == graph.n_faces
    if workers == 1:
        derived = graph.n_faces - sum(sources)
        assert 0.2 * graph.n_faces < derived <= independent_faces(graph).sum()
