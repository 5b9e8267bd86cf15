"""Tests of multinmf.datasets: synthetic closed meshes with ground-truth part labels.

Mesh properties are checked with plain numpy / scipy (no trimesh), on sorted edge keys.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from multinmf import datasets

SHAPES = ("starfish", "table", "hand")
N_PARTS = {"starfish": 6, "table": 5, "hand": 6}
COUNTS = (300, 777, 1000, 3000, 5000, 10000)


@lru_cache(maxsize=None)
def generated(name, n_faces):
    return datasets.make(name, n_faces)


# --------------------------------------------------------------------------- helpers
def edge_table(F):
    """Directed half-edges of ``F``: (start, end) vertex pairs and the face of each."""
    F = np.asarray(F)
    start = F.ravel()
    end = F[:, [1, 2, 0]].ravel()
    face = np.repeat(np.arange(len(F)), 3)
    return start, end, face


def face_adjacency(F):
    """Sparse symmetric face adjacency (faces sharing an edge), assuming a closed 2-manifold."""
    start, end, face = edge_table(F)
    key = np.minimum(start, end) * (int(F.max()) + 1) + np.maximum(start, end)
    order = np.argsort(key, kind="stable")
    f = face[order]
    # on a closed manifold each undirected edge occurs exactly twice: consecutive pairs
    i, j = f[0::2], f[1::2]
    m = len(F)
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(m, m)).tocsr()
    return (A + A.T).tocsr()


def signed_volume(V, F):
    p = V[F]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def check_closed_oriented(V, F):
    start, end, _ = edge_table(F)
    n = int(F.max()) + 1
    undirected = np.minimum(start, end) * n + np.maximum(start, end)
    _, counts = np.unique(undirected, return_counts=True)
    assert np.all(counts == 2), f"{np.sum(counts != 2)} edges not shared by exactly two faces"
    directed = start * n + end
    assert np.unique(directed).size == directed.size, "a directed edge occurs twice: inconsistent winding"
    return undirected.size // 2  # number of edges


# --------------------------------------------------------------------------- per shape and size
def check_synthetic(s, n_faces):
    """Every documented property of a generated mesh requested with ``n_faces`` faces."""
    V, F, L = s.vertices, s.faces, s.labels
    assert isinstance(s, datasets.SyntheticMesh)

    # arrays
    assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 3 and np.all(np.isfinite(V))
    assert F.dtype == np.int64 and F.ndim == 2 and F.shape[1] == 3
    assert L.dtype == np.int64 and L.shape == (len(F),)
    assert s.n_faces == len(F)
    assert abs(len(F) - n_faces) <= 0.02 * n_faces, len(F)
    assert F.min() == 0 and F.max() == len(V) - 1
    assert np.unique(F).size == len(V), "unreferenced vertices"
    assert np.all((F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])), "repeated vertex in a face"
    areas = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    assert areas.min() > 1e-8 * areas.mean(), "degenerate face"
    assert np.unique(np.sort(F, axis=1), axis=0).shape[0] == len(F), "duplicate face"

    # closed, consistently wound outwards, one component, sphere topology
    n_edges = check_closed_oriented(V, F)
    assert signed_volume(V, F) > 0
    adj = face_adjacency(F)
    assert connected_components(adj, directed=False)[0] == 1
    assert len(V) - n_edges + len(F) == 2, "Euler characteristic != 2"

    # labels: exactly 0..n_parts-1, each one connected region of the face graph
    assert np.array_equal(np.unique(L), np.arange(s.n_parts))
    for part in range(s.n_parts):
        idx = np.flatnonzero(L == part)
        n_comp = connected_components(adj[idx][:, idx], directed=False)[0]
        assert n_comp == 1, f"part {part} is split into {n_comp} regions"
    # every part touches the body (label 0); no two non-body parts touch
    i, j = sp.triu(adj).nonzero()
    touching = {(int(a), int(b)) for a, b in zip(np.minimum(L[i], L[j]), np.maximum(L[i], L[j])) if a != b}
    assert touching == {(0, p) for p in range(1, s.n_parts)}, touching

    # the arrays are frozen
    for arr in (V, F, L):
        assert not arr.flags.writeable


@pytest.mark.parametrize("n_faces", COUNTS)
@pytest.mark.parametrize("name", SHAPES)
def test_shape_mesh_and_labels(name, n_faces):
    s = generated(name, n_faces)
    assert s.name == name and s.n_parts == N_PARTS[name]
    check_synthetic(s, n_faces)


@pytest.mark.parametrize("name", SHAPES)
def test_deterministic(name):
    a = datasets.make(name, 1000)
    b = datasets.make(name, 1000)
    c = datasets.SHAPES[name](1000)
    for other in (b, c):
        assert np.array_equal(a.vertices, other.vertices)
        assert np.array_equal(a.faces, other.faces)
        assert np.array_equal(a.labels, other.labels)
        assert a.n_parts == other.n_parts


def test_make_matches_shape_functions_defaults():
    assert set(datasets.SHAPES) == set(SHAPES)
    s = datasets.make("table")
    assert abs(s.n_faces - 3000) <= 60


# --------------------------------------------------------------------------- starfish parameters
@pytest.mark.parametrize("n_limbs", [1, 3, 8])
def test_starfish_n_limbs_changes_n_parts(n_limbs):
    s = datasets.starfish(1000, n_limbs=n_limbs)
    assert s.n_parts == n_limbs + 1
    check_synthetic(s, 1000)


@pytest.mark.parametrize("n_limbs", [2, 7])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_starfish_seed_jitters_reproducibly(seed, n_limbs):
    canonical = datasets.starfish(800, n_limbs=n_limbs)
    a = datasets.starfish(800, n_limbs=n_limbs, seed=seed)
    b = datasets.starfish(800, n_limbs=n_limbs, seed=seed)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.labels, b.labels)
    assert a.n_parts == canonical.n_parts == n_limbs + 1
    assert a.vertices.shape != canonical.vertices.shape or not np.allclose(a.vertices, canonical.vertices)
    check_synthetic(a, 800)


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize("name", ["octopus", "Table", "", None, 3])
def test_unknown_name_raises(name):
    with pytest.raises(ValueError):
        datasets.make(name, 1000)


@pytest.mark.parametrize("n_limbs", [0, 9, -1])
def test_starfish_bad_n_limbs(n_limbs):
    with pytest.raises(ValueError):
        datasets.starfish(1000, n_limbs=n_limbs)


@pytest.mark.parametrize("name", SHAPES)
def test_too_few_faces(name):
    with pytest.raises(ValueError):
        datasets.make(name, 299)
