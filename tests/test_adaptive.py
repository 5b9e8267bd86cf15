"""The adaptive affinity: both Gaussian widths, and the choice by how the cuts follow creases."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from multinmf import datasets
from multinmf.affinity import ADAPTIVE, prepare_affinities, prepare_affinity
from multinmf.errors import MemoryBudgetError, ParameterError
from multinmf.formats import as_mesh
from multinmf.distances import full_distance_bytes
from multinmf.graph import dual_graph
from multinmf.concavity import cut_concavity
from multinmf.mesh import from_arrays
from multinmf import segment
from multinmf.factorize import best_factorization, segmentation_score
from multinmf.forks import fork_map
from multinmf.params import Params

from conftest import grid


def valley_and_ridge():
    """A folded strip: a concave valley along x = 2 and a convex ridge along x = 4 (normals +z)."""
    V, F = grid(8, 4)
    x = V[:, 0]
    V[:, 2] = np.where(x <= 4, np.abs(x - 2), 2 - (x - 4))
    mesh = from_arrays(V, F)
    return mesh, dual_graph(mesh)


def cut_at(mesh, axis: int, value: float) -> np.ndarray:
    return (mesh.face_centroids[:, axis] > value).astype(np.int64)


def test_cut_concavity_ranks_valley_over_ridge_over_flat():
    mesh, graph = valley_and_ridge()
    valley, ridge, flat = (cut_concavity(cut_at(mesh, axis, value), mesh, graph, eta=0.15)
                           for axis, value in ((0, 2), (0, 4), (1, 2)))
    assert valley > ridge > flat >= 0
    assert valley / ridge == pytest.approx(1 / 0.15)
    assert flat < 1e-3 * ridge
    assert cut_concavity(np.zeros(mesh.n_faces, dtype=np.int64), mesh, graph) == 0.0


def two_valleys(n: int):
    """An 8 x 2 strip with n faces per unit length, folded into two concave valleys that turn by
    45 degrees each: a sharp crease at x = 2 and a smooth valley about 0.2 wide at x = 6."""
    V, F = grid(8 * n, 2 * n)
    V /= n
    x = V[:, 0]
    V[:, 2] = 0.5 * (np.abs(x - 2) + np.sqrt((x - 6) ** 2 + 0.1**2))
    mesh = from_arrays(V, F)
    return mesh, dual_graph(mesh)


def test_cut_concavity_is_consistent_across_resolutions():
    # Per cut edge, the crease's bend stays while the smooth valley's shrinks with the edge length;
    # averaged over a fixed disc both keep their turn, so their ratio does not depend on n.
    ratios = {}
    for n in (8, 16, 32):
        mesh, graph = two_valleys(n)
        for radius in (0.06, 1e-9):  # 1e-9: each cut edge's own bend
            crease, smooth = (cut_concavity(cut_at(mesh, 0, x), mesh, graph, radius=radius) for x in (2, 6))
            ratios[n, radius] = smooth / crease
    disc = [ratios[n, 0.06] for n in (8, 16, 32)]
    assert max(disc) / min(disc) < 1.1
    assert 0.5 < min(disc)
    assert ratios[32, 1e-9] < 0.4 * ratios[8, 1e-9]


def test_score_discounts_missing_parts():
    mesh, _ = valley_and_ridge()
    [problem] = prepare_affinities(mesh, affinity="gaussian")
    labels = cut_at(mesh, 0, 2)  # two regions
    two, four = (segmentation_score(labels, problem, k, 0.15) for k in (2, 4))
    assert four == pytest.approx(two / 2)


@pytest.mark.parametrize("winner", ADAPTIVE)
def test_best_factorization_keeps_the_candidate_cutting_the_valley(winner):
    mesh, _ = valley_and_ridge()
    problems = prepare_affinities(mesh, affinity="adaptive")
    valley, flat = cut_at(mesh, 0, 2), cut_at(mesh, 1, 2)
    chosen, factors, labels = best_factorization(
        problems, 2, Params(), lambda problem, factors: valley if problem.kind == winner else flat)
    assert chosen.kind == winner
    assert np.array_equal(labels, valley)
    assert factors.memberships.shape == (2, mesh.n_faces)


@pytest.mark.parametrize("k", [3, 6])
def test_candidates_factorised_at_once_give_the_labels_of_their_turns(k):
    shape = datasets.make("starfish", 800)
    problems = prepare_affinities(as_mesh(shape.vertices, shape.faces), affinity="adaptive")
    params = Params(resolution="full")

    def labels_of(problem, factors):
        return factors.memberships.argmax(axis=0)

    with threadpool_limits(limits=1, user_api="blas"):  # fork_map's own setting: the same products
        in_turn = best_factorization(problems, k, params, labels_of)
    at_once = best_factorization(problems, k, params, labels_of, fork_map)
    assert at_once[0] is in_turn[0]
    assert np.array_equal(at_once[2], in_turn[2])
    assert np.array_equal(at_once[1].memberships, in_turn[1].memberships)


def test_adaptive_shares_the_distances_and_matches_each_kind():
    shape = datasets.make("starfish", 800)
    mesh = as_mesh(shape.vertices, shape.faces)
    problems = prepare_affinities(mesh, affinity="adaptive")
    assert [p.kind for p in problems] == list(ADAPTIVE)
    assert problems[0].graph is problems[1].graph
    for problem in problems:
        single = prepare_affinity(mesh, affinity=problem.kind)
        np.testing.assert_allclose(problem.affinity, single.affinity, rtol=1e-6)
        np.testing.assert_allclose(problem.row_scale, single.row_scale, rtol=1e-6)


def test_adaptive_budget_counts_both_matrices():
    shape = datasets.make("starfish", 800)
    mesh = as_mesh(shape.vertices, shape.faces)
    budget = full_distance_bytes(mesh.n_faces) + 2 * mesh.n_faces**2
    prepare_affinity(mesh, affinity="gaussian", max_memory=budget)
    with pytest.raises(MemoryBudgetError):
        prepare_affinities(mesh, affinity="adaptive", max_memory=budget)
    with pytest.raises(ParameterError, match="prepare_affinities|affinity must be one of"):
        prepare_affinity(mesh, affinity="adaptive")


@pytest.mark.parametrize("resolution", ["multires", "full"])
def test_adaptive_labels_are_those_of_the_chosen_kind(resolution):
    shape = datasets.make("table", 2500)
    options = dict(resolution=resolution, proxy_faces=1500)
    adaptive = segment(shape.vertices, shape.faces, shape.n_parts, **options)
    assert adaptive.params["affinity"] == "adaptive"
    chosen = adaptive.info["chosen_affinity"]
    assert chosen in ADAPTIVE
    single = segment(shape.vertices, shape.faces, shape.n_parts, affinity=chosen, **options)
    assert np.array_equal(adaptive.labels, single.labels)
