"""Reliability on non-manifold fans and repeated faces (issue 20, cause 1): every stage stays
O(faces + mesh edges) whatever the number of faces around one edge."""

from __future__ import annotations

import tracemalloc
from itertools import combinations

import numpy as np
import pytest

from multinmf import segment
from multinmf.decimate import decimate
from multinmf.errors import ParameterError
from multinmf.graph import dual_graph
from multinmf.concavity import cut_concavity
from multinmf.mesh import from_arrays

FAN_SIZE = 4000  # faces around one edge: all pairs would be 8 million dual edges


def fan(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` triangles around the edge (0, 0, 0)-(0, 0, 1), their tips on a circle, in shuffled order."""
    angle = np.random.default_rng(0).permutation(n) * (2 * np.pi / n)
    tips = np.c_[np.cos(angle), np.sin(angle), np.full(n, 0.5)]
    V = np.vstack([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], tips])
    F = np.c_[np.zeros(n, int), np.ones(n, int), np.arange(n) + 2]
    return V, F


def repeated(n: int) -> tuple[np.ndarray, np.ndarray]:
    """One triangle, ``n`` times."""
    return np.eye(3), np.tile([0, 1, 2], (n, 1))


def test_a_fan_is_linked_in_a_ring_in_angular_order():
    V, F = fan(12)
    graph = dual_graph(from_arrays(V, F))
    assert len(graph.pairs) == 12
    assert np.all(np.bincount(graph.pairs.ravel(), minlength=12) == 2)
    angle = np.arctan2(V[2:, 1], V[2:, 0])
    gaps = np.abs(np.angle(np.exp(1j * (angle[graph.pairs[:, 0]] - angle[graph.pairs[:, 1]]))))
    np.testing.assert_allclose(gaps, 2 * np.pi / 12)  # each face is linked to its angular neighbours
    assert np.all(graph.edge_vertices == [0, 1])


def test_three_faces_on_an_edge_are_all_linked():
    V = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0]], float)
    graph = dual_graph(from_arrays(V, [[0, 1, 2], [0, 1, 3], [0, 1, 4]]))
    assert sorted(map(tuple, graph.pairs)) == list(combinations(range(3), 2))


@pytest.mark.parametrize("make", [fan, repeated], ids=["fan", "repeated"])
def test_graph_and_score_memory_is_linear_in_the_fan(make):
    mesh = from_arrays(*make(FAN_SIZE))
    tracemalloc.start()
    try:
        graph = dual_graph(mesh)
        labels = np.arange(mesh.n_faces) % 3
        score = cut_concavity(labels, mesh, graph)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(graph.pairs) <= 3 * FAN_SIZE
    assert np.isfinite(score)
    assert peak < 40 << 20  # all pairs would need hundreds of MB


def test_score_counts_a_fan_edge_once():
    V, F = fan(8)
    mesh = from_arrays(V, F)
    graph = dual_graph(mesh)
    halves = (np.arange(8) >= 4).astype(int)
    score = cut_concavity(halves, mesh, graph)
    assert score == pytest.approx(cut_concavity(np.arange(8), mesh, graph))  # one shared edge either way


@pytest.mark.parametrize("make,at_most", [(fan, 2 * 300), (repeated, 1)], ids=["fan", "repeated"])
def test_decimation_reduces_shapes_no_collapse_can_simplify(make, at_most):
    V, F = make(20_000)
    V_small, F_small = decimate(V, F, 300)
    assert 0 < len(F_small) <= at_most


def test_a_huge_fan_segments_through_a_small_proxy():
    result = segment(*fan(20_000), n_segments=3, progress=False)
    assert len(result.labels) == 20_000
    assert result.n_regions >= 1


def test_repeated_faces_are_refused_with_the_reason():
    with pytest.raises(ParameterError, match="distinct faces"):
        segment(*repeated(20_000), n_segments=3, progress=False)
