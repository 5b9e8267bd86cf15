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
