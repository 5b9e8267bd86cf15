"""The dual graph against a reference built edge by edge, on meshes that reach every branch of
:func:`multinmf.graph.dual_graph` (manifold edges, fans, duplicate faces, degenerate faces) with
vertex and face ids wide enough to need the full width of the packed keys."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from multinmf import datasets
from multinmf.graph import dual_graph, sorted_with_order
from multinmf.mesh import from_arrays


def reference_pairs(faces: np.ndarray) -> dict[tuple[int, int], tuple[int, int]]:
    """``{(i, j): shared edge}`` of the faces around each edge with exactly two faces (the manifold
    case, where the fan ring and the duplicate rules of dual_graph do not apply)."""
    around = defaultdict(list)
    for f, face in enumerate(faces.tolist()):
        for c in range(3):
            u, v = face[c], face[(c + 1) % 3]
            if u != v:
                around[min(u, v), max(u, v)].append(f)
    pairs = {}
    for edge, members in around.items():
        if len(members) == 2 and members[0] != members[1]:
            pairs.setdefault((min(members), max(members)), edge)
    return pairs


def spread(shape: datasets.SyntheticMesh, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """The shape with ``offset`` unused vertices in front, so vertex ids need more bits."""
    V = np.vstack([np.zeros((offset, 3)), shape.vertices])
    return V, shape.faces + offset


@pytest.mark.parametrize("offset", [0, 1, (1 << 17) - 5])
def test_manifold_pairs_and_shared_edges_match_the_reference(offset):
    V, F = spread(datasets.make("starfish", n_faces=1500), offset)
    graph = dual_graph(from_arrays(V, F))
    expected = reference_pairs(F)
    assert graph.pairs.dtype == np.int64 and graph.edge_vertices.dtype == np.int64
    assert graph.pairs.tolist() == sorted(map(list, expected))
    assert [tuple(e) for e in graph.edge_vertices.tolist()] == [expected[tuple(p)] for p in graph.pairs.tolist()]


def test_fans_duplicates_and_degenerate_faces_keep_their_rules():
    V, F = spread(datasets.make("table", n_faces=800), (1 << 16) + 3)
    rng = np.random.default_rng(3)
    extra_fan = np.c_[F[:5, :2].repeat(2, axis=0), rng.integers(F.min(), F.max(), 10)]  # 3+ faces on an edge
    duplicates = F[10:20, ::-1]  # the same triangles, turned over
    degenerate = np.c_[F[30:35, 0], F[30:35, 0], F[30:35, 1]]
    mesh = from_arrays(V, np.vstack([F, extra_fan, duplicates, degenerate]))
    graph = dual_graph(mesh)
    pairs = graph.pairs
    assert np.all(pairs[:, 0] < pairs[:, 1])
    keys = pairs[:, 0] * mesh.n_faces + pairs[:, 1]
    assert np.all(np.diff(keys) > 0)  # sorted, each pair once
    welded = mesh.welded_faces
    for (i, j), (u, v) in zip(pairs.tolist(), graph.edge_vertices.tolist()):
        assert u < v and {u, v} <= set(welded[i].tolist()) & set(welded[j].tolist())
    originals = np.arange(10, 20)
    assert np.isin(originals * mesh.n_faces + len(F) + originals, keys).all()  # each duplicate linked to its original


@pytest.mark.parametrize("key_bits, n", [(1, 5000), (20, 5000), (50, 5000), (55, 5000), (60, 5000), (62, 1 << 20)])
def test_sorted_with_order_is_a_stable_argsort(key_bits, n):
    # 5000 keys need 13 index bits: up to 50 key bits one packed sort, 55 and 60 the bucketed
    # sorts (5 and 10 bits of buckets, many left empty); 62 bits and 2**20 keys need more buckets
    # than allowed, so an argsort
    rng = np.random.default_rng(key_bits)
    keys = rng.integers(0, 1 << key_bits, n)
    keys[::7] = keys[0]  # ties
    sorted_keys, order = sorted_with_order(keys, 1 << key_bits)
    expected = np.argsort(keys, kind="stable")
    assert order.dtype == np.int64 and np.array_equal(order, expected)
    assert np.array_equal(sorted_keys, keys[expected])


def test_sorted_with_order_of_nothing():
    sorted_keys, order = sorted_with_order(np.zeros(0, dtype=np.int64), 1 << 40)
    assert len(sorted_keys) == 0 and len(order) == 0
