"""Tests of multinmf.factorize: the proxy's NMF settings and the full-resolution method."""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from multinmf import datasets
from multinmf.affinity import prepare_affinity
from multinmf.factorize import PROXY_TOL, factorize
from multinmf.formats import as_mesh
from multinmf.nmf import sparse_nmf
from multinmf.params import Params


@pytest.fixture(scope="module", autouse=True)
def _one_blas_thread():
    with threadpool_limits(limits=1):
        yield


@lru_cache(maxsize=None)
def starfish_problem():
    shape = datasets.make("starfish", 600)
    return shape, prepare_affinity(as_mesh(shape.vertices, shape.faces), affinity="gaussian")


def test_full_resolution_is_the_solvers_default_run_with_blocked_products():
    shape, problem = starfish_problem()
    factors = factorize(problem, shape.n_parts, Params(resolution="full"))
    reference = sparse_nmf(problem.affinity, shape.n_parts, row_scale=problem.row_scale, symmetric=True,
                           blocked=True)
    assert np.array_equal(factors.memberships, reference.memberships)
    assert np.array_equal(factors.objective, reference.objective)
    whole = sparse_nmf(problem.affinity, shape.n_parts, row_scale=problem.row_scale, symmetric=True)
    assert whole.n_iter == factors.n_iter
    assert np.array_equal(whole.memberships.argmax(axis=0), factors.memberships.argmax(axis=0))
    np.testing.assert_allclose(whole.objective, factors.objective, rtol=1e-5)


def test_proxy_stops_at_the_proxy_tolerance():
    shape, problem = starfish_problem()
    full = factorize(problem, shape.n_parts, Params(resolution="full"))
    proxy = factorize(problem, shape.n_parts, Params(resolution="multires"))
    assert proxy.n_iter < full.n_iter
    last = proxy.objective[-2:]
    assert abs(last[0] - last[1]) <= PROXY_TOL * last[0]
    agree = np.mean(proxy.memberships.argmax(axis=0) == full.memberships.argmax(axis=0))
    assert agree >= 0.97


def test_an_explicit_tolerance_holds_on_the_proxy():
    shape, problem = starfish_problem()
    params = replace(Params(resolution="multires"), tol=1e-4)
    tight = factorize(problem, shape.n_parts, params)
    assert tight.n_iter > factorize(problem, shape.n_parts, Params(resolution="multires")).n_iter
    last = tight.objective[-2:]
    assert abs(last[0] - last[1]) <= 1e-4 * last[0] or tight.n_iter == 200


def test_auto_k_finds_the_parts_of_a_table_and_matches_its_k():
    """-k auto on a table (four legs and a top) chooses 5, with the labels of -k 5."""
    from multinmf import SegmentationSolver

    shape = datasets.make("table", 2000)
    solver = SegmentationSolver(shape.vertices, shape.faces, progress=False)
    chosen = solver.segment("auto")
    assert chosen.n_segments == shape.n_parts == 5
    np.testing.assert_array_equal(chosen.labels, solver.segment(5).labels)
    assert "choose_k" in chosen.timings


def test_weakest_boundary_and_strengths():
    """Regions of a table: the legs' boundaries with the top follow concave creases (strong);
    a cut through the middle of the top runs across flat surface (weak)."""
    from multinmf.graph import dual_graph
    from multinmf.concavity import boundary_strengths, weakest_boundary

    shape = datasets.make("table", 2000)
    mesh = as_mesh(shape.vertices, shape.faces)
    graph = dual_graph(mesh)
    parts = np.asarray(shape.labels)
    pairs, strength, length = boundary_strengths(parts, mesh, graph)
    assert len(pairs) == 4 and strength.min() > 2.0 and (length > 0).all()
    top = np.bincount(parts).argmax()
    halves = np.where((parts == top) & (mesh.face_centroids[:, 0] > np.median(mesh.face_centroids[:, 0])), 99, parts)
    assert weakest_boundary(halves, mesh, graph) < 0.5 < strength.min()
    assert weakest_boundary(np.zeros(mesh.n_faces, int), mesh, graph) == 0.0
