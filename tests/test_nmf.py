"""Tests of multinmf.nmf: NNLS by block principal pivoting and the sparse NMF solvers.

Everything runs with BLAS limited to one thread: the products are small, and on a
loaded 2-core machine multi-threaded OpenBLAS is up to 10x slower than one thread.

The real-affinity tests use the synthetic meshes of :mod:`multinmf.datasets` at
``MESH_FACES`` faces (dense ``m x m`` Gaussian affinity, Markov row scaling) and the
library defaults (``max_iter=300``, ``tol=1e-5``, NNDSVD init, default regularisation).
"""

from __future__ import annotations

import itertools
import warnings
from functools import lru_cache

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st
from threadpoolctl import threadpool_limits

from multinmf import datasets
from multinmf.formats import as_mesh
from multinmf.metrics import compare
from multinmf.nmf import (
    DEFAULT_RHO,
    MEMBERSHIP_EPS,
    default_regularization,
    nnls_bpp,
    normalize_memberships,
    objective,
    sparse_nmf,
    symmetric_low_rank,
    symmetric_matmul,
)
from multinmf.affinity import prepare_affinity

SHAPES = ("table", "starfish", "hand")
MESH_FACES = 500
HYP = settings(max_examples=60, deadline=None, derandomize=True, database=None)


@pytest.fixture(scope="module", autouse=True)
def _one_blas_thread():
    with threadpool_limits(limits=1):
        yield


# --------------------------------------------------------------------------- helpers
def dense_objective(A, W, H, *, row_scale=None, sparsity, mu):
    """f(W, H) computed directly in float64 with S formed explicitly."""
    S = np.asarray(A, dtype=np.float64)
    if row_scale is not None:
        S = np.asarray(row_scale, dtype=np.float64)[:, None] * S
    R = S - W @ H
    return 0.5 * np.sum(R * R) + 0.5 * mu * np.sum(W * W) + 0.5 * sparsity * np.sum(np.abs(H).sum(axis=0) ** 2)


def random_matrix(seed, n, m, *, symmetric, dtype=np.float64):
    rng = np.random.default_rng(seed)
    A = rng.random((n, m)) ** 3  # skewed entries: many small, a few large
    if symmetric:
        A = 0.5 * (A + A.T)
    return A.astype(dtype)


def is_permutation_of(labels, truth):
    """True iff ``labels`` equals ``truth`` up to a renaming of the labels (bijection)."""
    la = np.unique(labels, return_inverse=True)[1]
    lb = np.unique(truth, return_inverse=True)[1]
    C = np.zeros((la.max() + 1, lb.max() + 1), dtype=np.int64)
    np.add.at(C, (la, lb), 1)
    return C.shape[0] == C.shape[1] and bool(
        np.all(np.count_nonzero(C, axis=0) == 1) and np.all(np.count_nonzero(C, axis=1) == 1)
    )


def planted_blocks(seed, sizes=(15, 25, 35, 45), noise=0.02):
    """Block-diagonal (shuffled) symmetric affinity plus uniform noise, and its Markov scaling."""
    rng = np.random.default_rng(seed)
    truth = np.repeat(np.arange(len(sizes)), sizes)
    perm = rng.permutation(truth.size)
    truth = truth[perm]
    A = (truth[:, None] == truth[None, :]).astype(np.float64)
    N = noise * rng.random(A.shape)
    A = (A + 0.5 * (N + N.T)).astype(np.float32)
    row_scale = 1.0 / A.astype(np.float64).sum(axis=1)
    return A, row_scale, truth


def assert_monotone(trace, rtol):
    trace = np.asarray(trace)
    inc = np.diff(trace) / np.maximum(np.abs(trace[:-1]), np.finfo(float).tiny)
    assert inc.max(initial=-np.inf) <= rtol, f"objective increased by {inc.max():.3e} (relative) at {int(np.argmax(inc))}"


# --------------------------------------------------------------------------- nnls_bpp
@st.composite
def nnls_problems(draw):
    k = draw(st.integers(1, 8))
    r = draw(st.integers(1, 50))
    extra = draw(st.integers(2, 20))
    seed = draw(st.integers(0, 2**32 - 1))
    nonneg_C = draw(st.booleans())
    rng = np.random.default_rng(seed)
    C = rng.standard_normal((k + extra, k))
    if nonneg_C:
        C = np.abs(C)  # NMF-like: correlated, non-negative columns
    B = rng.standard_normal((k + extra, r))
    passive = rng.random((k, r)) < draw(st.floats(0.0, 1.0))
    return C, B, passive


def scipy_nnls(C, B):
    return np.stack([scipy.optimize.nnls(C, B[:, j])[0] for j in range(B.shape[1])], axis=1)


@HYP
@given(nnls_problems())
def test_nnls_bpp_matches_scipy_nnls(problem):
    C, B, passive = problem
    if np.linalg.cond(C) > 1e4:  # normal equations square the condition number
        return
    CtC, CtB = C.T @ C, C.T @ B
    ref = scipy_nnls(C, B)
    tol = 1e-8 * max(1.0, float(np.abs(ref).max()))

    X = nnls_bpp(CtC, CtB)
    assert X.shape == ref.shape and X.dtype == np.float64
    assert np.all(X >= 0)
    np.testing.assert_allclose(X, ref, rtol=0, atol=tol)

    # warm start from an arbitrary passive set, and from the optimal one: same answer
    np.testing.assert_allclose(nnls_bpp(CtC, CtB, passive_init=passive), ref, rtol=0, atol=tol)
    np.testing.assert_allclose(nnls_bpp(CtC, CtB, passive_init=ref > 0), ref, rtol=0, atol=tol)

    # vector right-hand side: 1-D in, 1-D out, same solution as the column
    x0 = nnls_bpp(CtC, CtB[:, 0])
    assert x0.shape == (C.shape[1],)
    np.testing.assert_allclose(x0, ref[:, 0], rtol=0, atol=tol)
    x0w = nnls_bpp(CtC, CtB[:, 0], passive_init=passive[:, 0])
    np.testing.assert_allclose(x0w, ref[:, 0], rtol=0, atol=tol)

    # KKT: gradient non-negative, zero on the support
    G = CtC @ X - CtB
    gtol = 1e-8 * max(1.0, float(np.abs(CtB).max()))
    assert np.all(G >= -gtol)
    assert np.all(np.abs(G[X > 0]) <= gtol)


def test_nnls_bpp_special_cases():
    rng = np.random.default_rng(0)
    C = rng.standard_normal((12, 5))
    CtC = C.T @ C
    # all-negative right-hand sides: x = 0
    assert np.array_equal(nnls_bpp(CtC, -np.abs(rng.standard_normal((5, 3)))), np.zeros((5, 3)))
    # interior solution: the unconstrained solve
    x = rng.random((5, 4)) + 0.5
    np.testing.assert_allclose(nnls_bpp(CtC, CtC @ x), x, rtol=1e-10, atol=1e-12)
    # no right-hand sides
    assert nnls_bpp(CtC, np.zeros((5, 0))).shape == (5, 0)
    # shape mismatch
    with pytest.raises(ValueError):
        nnls_bpp(CtC, np.ones((4, 2)))
    with pytest.raises(ValueError):
        nnls_bpp(np.ones((5, 4)), np.ones((5, 2)))
    # pivoting cap hit: warning, result still non-negative
    B = C.T @ rng.standard_normal((12, 6))
    with pytest.warns(RuntimeWarning, match="not converged"):
        X = nnls_bpp(CtC, B, max_iter=0)
    assert np.all(X >= 0)


# --------------------------------------------------------------------------- objective
MONOTONE_CASES = list(itertools.product(("hals", "anls"), ("nndsvd", "random", "kmeans"), (False, True),
                                        (False, True)))


@pytest.mark.parametrize("solver,init,use_row_scale,symmetric", MONOTONE_CASES)
def test_objective_never_increases(solver, init, use_row_scale, symmetric):
    for seed in (0, 1, 2):
        n, m = 30, (30 if symmetric else 24)
        A = random_matrix(seed, n, m, symmetric=symmetric)  # float64: exact products
        rs = 1.0 / A.sum(axis=1) if use_row_scale else None
        r = sparse_nmf(A, 3, row_scale=rs, symmetric=symmetric, solver=solver, init=init, seed=seed,
                       max_iter=60, tol=0.0)
        assert r.objective.shape == (r.n_iter + 1,)
        assert np.all(np.isfinite(r.objective))
        assert_monotone(r.objective, 1e-9)
        assert r.objective[-1] < r.objective[0]
        # the reported trace is the objective of the returned factors
        f = dense_objective(A, r.W, r.H, row_scale=rs, sparsity=r.sparsity, mu=r.mu)
        assert r.objective[-1] == pytest.approx(f, rel=1e-10)


@pytest.mark.parametrize("solver", ["hals", "anls"])
def test_objective_never_increases_long_run_float32(solver):
    """Near convergence, float32 A: the trace is evaluated with float32 products.

    Its own rounding is ~1e-7 relative (float32), so the check is at 1e-6 here; the
    float64 test above checks 1e-9.
    """
    for seed, (sym, use_rs) in enumerate([(True, True), (False, False)]):
        n, m = 30, (30 if sym else 24)
        A = random_matrix(seed, n, m, symmetric=sym, dtype=np.float32)
        rs = 1.0 / A.astype(np.float64).sum(axis=1) if use_rs else None
        r = sparse_nmf(A, 3, row_scale=rs, symmetric=sym, solver=solver, init="random", seed=seed,
                       max_iter=200, tol=0.0)
        assert_monotone(r.objective, 1e-6)


@pytest.mark.parametrize("m,block", [(1, 1), (7, 3), (40, 8), (40, 40), (41, 64)])
@pytest.mark.parametrize("k", [1, 3, 4, 6])  # 3 and 6 are multiplied padded with zero rows
def test_symmetric_matmul_reads_one_triangle(m, block, k):
    A = random_matrix(m, m, m, symmetric=True)
    X = np.random.default_rng(m).random((m, k))
    block_of = np.arange(m) // block
    upper = A.copy()
    upper[block_of[:, None] > block_of[None, :]] = np.nan  # the blocks under the diagonal are never read
    got = symmetric_matmul(upper, np.ascontiguousarray(X.T), block)
    assert got.dtype == np.float64 and got.shape == (k, m) and got.flags.c_contiguous
    np.testing.assert_allclose(got, X.T @ A, rtol=1e-12)


def test_blocked_products_give_the_same_factorisation_up_to_rounding():
    shape, problem = mesh_problem("starfish")
    A, rs, k = problem.affinity, problem.row_scale, shape.n_parts
    assert len(A) > 256  # more than one block
    whole = sparse_nmf(A, k, row_scale=rs, symmetric=True)
    blocked = sparse_nmf(A, k, row_scale=rs, symmetric=True, blocked=True)
    assert blocked.n_iter == whole.n_iter
    assert np.array_equal(blocked.memberships.argmax(axis=0), whole.memberships.argmax(axis=0))
    np.testing.assert_allclose(blocked.objective, whole.objective, rtol=1e-5)
    with pytest.raises(ValueError, match="symmetric"):
        sparse_nmf(A, k, row_scale=rs, blocked=True)


@pytest.mark.parametrize("dtype,rtol", [(np.float64, 1e-10), (np.float32, 2e-5)])
@pytest.mark.parametrize("use_row_scale", [False, True])
@pytest.mark.parametrize("symmetric", [False, True])
def test_objective_function_matches_dense(dtype, rtol, use_row_scale, symmetric):
    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        n = int(rng.integers(5, 40))
        m = n if symmetric else int(rng.integers(5, 40))
        k = int(rng.integers(1, 6))
        A = random_matrix(seed, n, m, symmetric=symmetric, dtype=dtype)
        rs = rng.random(n) + 0.1 if use_row_scale else None
        W, H = rng.random((n, k)), rng.random((k, m))
        H[rng.random(H.shape) < 0.3] = 0.0
        lam, mu = float(rng.random()), float(rng.random())
        got = objective(A, W, H, row_scale=rs, sparsity=lam, mu=mu, symmetric=symmetric)
        want = dense_objective(A, W, H, row_scale=rs, sparsity=lam, mu=mu)
        assert isinstance(got, float)
        assert got == pytest.approx(want, rel=rtol)
    # each penalty term separately: lam and mu enter linearly with the documented factors
    base = objective(A, W, H, row_scale=rs, sparsity=0.0, mu=0.0, symmetric=symmetric)
    with_mu = objective(A, W, H, row_scale=rs, sparsity=0.0, mu=2.0, symmetric=symmetric)
    with_lam = objective(A, W, H, row_scale=rs, sparsity=3.0, mu=0.0, symmetric=symmetric)
    assert with_mu - base == pytest.approx(np.sum(W * W), rel=1e-6)
    assert with_lam - base == pytest.approx(1.5 * np.sum(H.sum(axis=0) ** 2), rel=1e-6)


def test_objective_trace_start_is_objective_of_init():
    A = random_matrix(3, 25, 25, symmetric=True)
    rs = 1.0 / A.sum(axis=1)
    rng = np.random.default_rng(3)
    W0, H0 = rng.random((25, 4)), rng.random((4, 25))
    for solver in ("hals", "anls"):
        r = sparse_nmf(A, 4, row_scale=rs, symmetric=True, solver=solver, init=(W0, H0), max_iter=5)
        f0 = objective(A, W0, H0, row_scale=rs, sparsity=r.sparsity, mu=r.mu, symmetric=True)
        assert r.objective[0] == pytest.approx(f0, rel=1e-12)


def test_default_regularization():
    # Markov (row-stochastic) S: lam = rho k / n, mu = rho n / k
    lam, mu = default_regularization(200, 200, 5)
    assert lam == pytest.approx(DEFAULT_RHO * 5 / 200) and mu == pytest.approx(DEFAULT_RHO * 200 / 5)
    lam, mu = default_regularization(30, 60, 3, mean_row_sum=2.0, rho=0.5)
    assert lam == pytest.approx(0.5 * 4.0 * 3 * 30 / 60**2) and mu == pytest.approx(0.5 * 60 / 3)
    # the values sparse_nmf resolves when sparsity/mu are None
    A = random_matrix(0, 40, 40, symmetric=True)
    rs = 1.0 / A.sum(axis=1)
    r = sparse_nmf(A, 4, row_scale=rs, symmetric=True, max_iter=1)
    lam, mu = default_regularization(40, 40, 4, mean_row_sum=1.0)
    assert r.sparsity == pytest.approx(lam, rel=1e-12) and r.mu == pytest.approx(mu, rel=1e-12)
    r = sparse_nmf(A, 4, row_scale=rs, symmetric=True, max_iter=1, sparsity=0.25, mu=0.0)
    assert r.sparsity == 0.25 and r.mu == 0.0


def test_symmetric_flag_and_unit_row_scale_do_not_change_the_result():
    A = random_matrix(5, 40, 40, symmetric=True)
    rs = 1.0 / A.sum(axis=1)
    for solver in ("hals", "anls"):
        a = sparse_nmf(A, 4, row_scale=rs, symmetric=True, solver=solver, max_iter=30, tol=0)
        b = sparse_nmf(A, 4, row_scale=rs, symmetric=False, solver=solver, max_iter=30, tol=0)
        np.testing.assert_allclose(a.objective, b.objective, rtol=1e-9)
        np.testing.assert_allclose(a.W, b.W, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(a.H, b.H, rtol=1e-6, atol=1e-9)
        c = sparse_nmf(A, 4, solver=solver, max_iter=30, tol=0)
        d = sparse_nmf(A, 4, row_scale=np.ones(40), solver=solver, max_iter=30, tol=0)
        np.testing.assert_allclose(c.objective, d.objective, rtol=1e-9)


# --------------------------------------------------------------------------- real affinity problems
@lru_cache(maxsize=None)
def mesh_problem(name):
    s = datasets.make(name, MESH_FACES)
    P = prepare_affinity(as_mesh(s.vertices, s.faces), affinity="gaussian")
    return s, P


@lru_cache(maxsize=None)
def mesh_run(name, solver, sparsity_factor=None):
    s, P = mesh_problem(name)
    m = P.affinity.shape[0]
    sparsity = None
    if sparsity_factor is not None:
        sparsity = sparsity_factor * default_regularization(m, m, s.n_parts)[0]
    return sparse_nmf(P.affinity, s.n_parts, row_scale=P.row_scale, symmetric=True, solver=solver,
                      sparsity=sparsity)


def rand_index(s, a, b):
    return 1.0 - compare(s.vertices, s.faces, a, b)["ri"]


@pytest.mark.parametrize("name", SHAPES)
def test_hals_and_anls_agree_on_mesh_affinity(name):
    s, P = mesh_problem(name)
    assert P.affinity.dtype == np.float32 and P.affinity.shape == (s.n_faces, s.n_faces)
    h, a = mesh_run(name, "hals"), mesh_run(name, "anls")
    for r in (h, a):
        assert_monotone(r.objective, 1e-6)  # float32 affinity: float32 products
        assert r.W.shape == (s.n_faces, s.n_parts) and r.H.shape == (s.n_parts, s.n_faces)
    fh, fa = h.objective[-1], a.objective[-1]
    assert abs(fh - fa) <= 0.01 * min(fh, fa), (fh, fa)
    lh, la = h.memberships.argmax(axis=0), a.memberships.argmax(axis=0)
    assert rand_index(s, lh, la) >= 0.95
    # both actually segment the shape: every component is used
    assert len(np.unique(lh)) == s.n_parts and len(np.unique(la)) == s.n_parts


@pytest.mark.parametrize("name", SHAPES)
def test_randomized_svd_start_matches_arpack(name):
    s, P = mesh_problem(name)
    arpack = mesh_run(name, "hals")
    randomized = sparse_nmf(P.affinity, s.n_parts, row_scale=P.row_scale, symmetric=True, svd="randomized")
    assert_monotone(randomized.objective, 1e-6)
    # the same singular vectors to a few digits: the same start, hence nearly the same run
    assert randomized.objective[0] == pytest.approx(arpack.objective[0], rel=1e-3)
    assert randomized.objective[-1] == pytest.approx(arpack.objective[-1], rel=1e-3)
    lr, la = randomized.memberships.argmax(axis=0), arpack.memberships.argmax(axis=0)
    assert rand_index(s, lr, la) >= 0.99


@pytest.mark.parametrize("m,rank", [(30, 8), (200, 20)])
def test_symmetric_low_rank_reproduces_a_matrix_of_that_rank(m, rank):
    rng = np.random.default_rng(m)
    U = np.linalg.qr(rng.standard_normal((m, rank)))[0]
    A = (U * rng.uniform(1.0, 10.0, rank)) @ U.T
    Q, T = symmetric_low_rank(A, rank, np.random.default_rng(0))
    assert Q.shape == (m, rank) and T.shape == (rank, rank)
    np.testing.assert_allclose(Q.T @ Q, np.eye(rank), atol=1e-10)
    np.testing.assert_allclose(T, T.T)
    np.testing.assert_allclose(Q @ T @ Q.T, A, atol=1e-9 * np.abs(A).max())


@pytest.mark.parametrize("name", SHAPES)
def test_low_rank_iterations_give_the_parts_of_the_full_affinity(name):
    s, P = mesh_problem(name)
    full = mesh_run(name, "hals")
    approximate = sparse_nmf(P.affinity, s.n_parts, row_scale=P.row_scale, symmetric=True, approximation_rank=64)
    assert_monotone(approximate.objective, 1e-6)
    assert approximate.objective[-1] == pytest.approx(full.objective[-1], rel=0.02)
    assert not np.array_equal(approximate.H, full.H)  # the approximation did run
    la, lf = approximate.memberships.argmax(axis=0), full.memberships.argmax(axis=0)
    assert rand_index(s, la, lf) >= 0.99
    again = sparse_nmf(P.affinity, s.n_parts, row_scale=P.row_scale, symmetric=True, approximation_rank=64)
    np.testing.assert_array_equal(again.H, approximate.H)


def test_approximation_rank_of_half_the_matrix_or_below_4k_iterates_on_the_matrix_itself():
    s, P = mesh_problem("table")
    m = P.affinity.shape[0]
    for rank in (m // 2, m, 4 * s.n_parts - 1):
        result = sparse_nmf(P.affinity, s.n_parts, row_scale=P.row_scale, symmetric=True, approximation_rank=rank)
        np.testing.assert_array_equal(result.H, mesh_run("table", "hals").H)


@pytest.mark.parametrize("name", SHAPES)
def test_larger_sparsity_gives_sparser_memberships(name):
    factors = (0.0, 1.0, 10.0, 100.0)  # times the default lam
    fractions = []
    for f in factors:
        r = mesh_run(name, "hals", f)
        if f == 1.0:
            assert r.sparsity == pytest.approx(mesh_run(name, "hals").sparsity)
        fractions.append(float(np.mean(r.memberships < 1e-3)))
    assert all(b >= a for a, b in zip(fractions, fractions[1:])), fractions
    assert fractions[-1] > fractions[0], fractions


# --------------------------------------------------------------------------- memberships
def check_memberships(M, k, m):
    assert M.dtype == np.float32 and M.shape == (k, m)
    assert np.all(M > 0)
    np.testing.assert_allclose(M.sum(axis=0, dtype=np.float64), 1.0, rtol=0, atol=1e-5)


@HYP
@given(st.integers(1, 10), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_normalize_memberships(k, m, seed):
    rng = np.random.default_rng(seed)
    H = rng.random((k, m)) * 10.0 ** rng.uniform(-3, 3)
    H[rng.random(H.shape) < 0.4] = 0.0
    H[:, rng.random(m) < 0.2] = 0.0
    zero_cols = H.sum(axis=0) == 0  # forced or by chance
    M = normalize_memberships(H)
    check_memberships(M, k, m)
    np.testing.assert_array_equal(M[:, zero_cols], np.float32(1.0 / k))
    # non-zero columns are the normalised columns of H (up to the eps floor)
    live = ~zero_cols
    if live.any():
        P = H[:, live] / H[:, live].sum(axis=0)
        np.testing.assert_allclose(M[:, live], P, rtol=0, atol=k * MEMBERSHIP_EPS + 1e-6)
    # columns sum to 1 to float32 precision, also after the eps floor
    np.testing.assert_allclose(M.sum(axis=0, dtype=np.float64), 1.0, rtol=0, atol=1e-6)
    # a one-hot column: the other entries are floored at eps, then renormalised
    E = np.zeros((k, 2))
    E[0] = [2.0, 1e-12]
    E[-1, 1] = 3.0
    ME = normalize_memberships(E).astype(np.float64)
    z = 1.0 + (k - 1) * MEMBERSHIP_EPS
    np.testing.assert_allclose(ME[:, 0], np.r_[1.0, np.full(k - 1, MEMBERSHIP_EPS)] / z, rtol=1e-6)
    np.testing.assert_allclose(ME.sum(axis=0), 1.0, rtol=0, atol=1e-6)
    # input is not modified
    H2 = H.copy()
    normalize_memberships(H2)
    np.testing.assert_array_equal(H, H2)


def test_nmf_memberships_and_zero_columns():
    # a zero column of A gives a zero column of H, hence uniform memberships
    A = random_matrix(0, 30, 20, symmetric=False)
    A[:, 5] = 0.0
    for solver, init in itertools.product(("hals", "anls"), ("nndsvd", "random")):
        r = sparse_nmf(A, 3, solver=solver, init=init)
        check_memberships(r.memberships, 3, 20)
        np.testing.assert_array_equal(r.H[:, 5], 0.0)
        np.testing.assert_array_equal(r.memberships[:, 5], np.float32(1 / 3))
        np.testing.assert_array_equal(r.memberships, normalize_memberships(r.H))
        assert r.W.dtype == np.float64 and r.H.dtype == np.float64
        assert np.all(r.W >= 0) and np.all(r.H >= 0)


# --------------------------------------------------------------------------- planted solution
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("init", ["nndsvd", "random", "kmeans"])
@pytest.mark.parametrize("solver", ["hals", "anls"])
def test_planted_blocks_are_recovered(solver, init, seed):
    A, rs, truth = planted_blocks(seed)
    r = sparse_nmf(A, 4, row_scale=rs, symmetric=True, solver=solver, init=init, seed=seed, max_iter=100)
    labels = r.memberships.argmax(axis=0)
    assert np.all(r.H.sum(axis=1) > 0), "a component died (zero row of H)"
    assert is_permutation_of(labels, truth)
    assert r.memberships.max(axis=0).min() >= 0.98  # near one-hot
    S = A.astype(np.float64) * rs[:, None]
    assert np.linalg.norm(S - r.W @ r.H) <= 0.02 * np.linalg.norm(S)


def test_kmeans_init_is_the_kmeans_approximation():
    A, rs, truth = planted_blocks(0)
    start = sparse_nmf(A, 4, row_scale=rs, symmetric=True, init="kmeans", seed=0, max_iter=0)
    assert is_permutation_of(start.W.argmax(axis=1), truth)  # W: the (filled) one-hot assignments
    S = A.astype(np.float64) * rs[:, None]
    for r in range(4):  # H: the centroid of each cluster's rows of S
        members = start.W.argmax(axis=1) == r
        np.testing.assert_allclose(start.H[r], S[members].mean(axis=0), rtol=1e-5, atol=1e-12)


# --------------------------------------------------------------------------- determinism / init
@pytest.mark.parametrize("solver", ["hals", "anls"])
@pytest.mark.parametrize("init", ["nndsvd", "random", "kmeans"])
def test_same_seed_same_result(solver, init):
    A = random_matrix(7, 60, 60, symmetric=True, dtype=np.float32)  # 60 > 16: NNDSVD goes through ARPACK
    rs = 1.0 / A.astype(np.float64).sum(axis=1)
    runs = [sparse_nmf(A, 4, row_scale=rs, symmetric=True, solver=solver, init=init, seed=11, max_iter=20)
            for _ in range(2)]
    np.testing.assert_array_equal(runs[0].W, runs[1].W)
    np.testing.assert_array_equal(runs[0].H, runs[1].H)
    np.testing.assert_array_equal(runs[0].objective, runs[1].objective)
    np.testing.assert_array_equal(runs[0].memberships, runs[1].memberships)
    if init != "nndsvd":
        other = sparse_nmf(A, 4, row_scale=rs, symmetric=True, solver=solver, init=init, seed=12, max_iter=0)
        first = sparse_nmf(A, 4, row_scale=rs, symmetric=True, solver=solver, init=init, seed=11, max_iter=0)
        assert not np.array_equal(other.W, first.W)


@pytest.mark.parametrize("solver", ["hals", "anls"])
def test_explicit_init_is_used_and_copied(solver):
    A = random_matrix(8, 30, 20, symmetric=False)
    rng = np.random.default_rng(8)
    W0, H0 = rng.random((30, 3)), rng.random((3, 20))
    W0c, H0c = W0.copy(), H0.copy()

    r0 = sparse_nmf(A, 3, solver=solver, init=(W0, H0), max_iter=0)
    assert r0.n_iter == 0 and r0.objective.shape == (1,)
    np.testing.assert_array_equal(r0.W, W0)
    np.testing.assert_array_equal(r0.H, H0)
    assert not np.shares_memory(r0.W, W0) and not np.shares_memory(r0.H, H0)

    r = sparse_nmf(A, 3, solver=solver, init=(W0, H0), max_iter=10, tol=0)
    np.testing.assert_array_equal(W0, W0c)  # caller's arrays untouched
    np.testing.assert_array_equal(H0, H0c)
    assert not np.shares_memory(r.W, W0) and not np.shares_memory(r.H, H0)
    # the seed is irrelevant with explicit factors; the start point is the given one
    r2 = sparse_nmf(A, 3, solver=solver, init=(W0, H0), max_iter=10, tol=0, seed=999)
    np.testing.assert_array_equal(r.W, r2.W)
    np.testing.assert_array_equal(r.H, r2.H)
    f0 = objective(A, W0, H0, sparsity=r.sparsity, mu=r.mu)
    assert r.objective[0] == pytest.approx(f0, rel=1e-12)
    # a different start gives a different trajectory
    r3 = sparse_nmf(A, 3, solver=solver, init=(W0 + 0.5, H0), max_iter=10, tol=0)
    assert r3.objective[0] != r.objective[0]
    # other dtypes / layouts of the start factors are accepted and not modified either
    W1, H1 = np.asfortranarray(W0.astype(np.float32)), np.asfortranarray(H0.astype(np.float32))
    r4 = sparse_nmf(A, 3, solver=solver, init=(W1, H1), max_iter=0)
    np.testing.assert_allclose(r4.W, W1, rtol=0, atol=0)
    np.testing.assert_array_equal(W1, W0.astype(np.float32))


# --------------------------------------------------------------------------- input validation
_RNG = np.random.default_rng(0)
_SYM = 0.5 * (lambda X: X + X.T)(_RNG.random((10, 10)))
_RECT = _RNG.random((10, 8))
_NONSYM = _RNG.random((10, 10)) + np.triu(np.ones((10, 10)))
_W, _H = np.ones((10, 2)), np.ones((2, 10))

INVALID = {
    "k=0": (_SYM, 0, {}),
    "k<0": (_SYM, -1, {}),
    "k float": (_SYM, 2.0, {}),
    "k bool": (_SYM, True, {}),
    "k str": (_SYM, "2", {}),
    "k None": (_SYM, None, {}),
    "k>min(n,m)": (_RECT, 9, {}),
    "negative A": (_SYM - 0.5, 2, {}),
    "NaN in A": (np.where(_RECT > 0.9, np.nan, _RECT), 2, {}),
    "inf in A": (np.where(_RECT > 0.9, np.inf, _RECT), 2, {}),
    "NaN in symmetric A": (np.where(np.eye(10) > 0, np.nan, _SYM), 2, {"symmetric": True}),
    "A 1-D": (_SYM[0], 2, {}),
    "A 3-D": (_SYM[None], 2, {}),
    "A scalar": (np.float64(1.0), 1, {}),
    "A empty": (np.zeros((0, 3)), 1, {}),
    "bad solver": (_SYM, 2, {"solver": "mu"}),
    "solver None": (_SYM, 2, {"solver": None}),
    "bad init": (_SYM, 2, {"init": "nndsvda"}),
    "init None": (_SYM, 2, {"init": None}),
    "init 1-tuple": (_SYM, 2, {"init": (_W,)}),
    "init 3-tuple": (_SYM, 2, {"init": (_W, _H, _H)}),
    "init wrong k": (_SYM, 3, {"init": (_W, _H)}),
    "init wrong n": (_SYM, 2, {"init": (np.ones((9, 2)), _H)}),
    "init W 1-D": (_SYM, 2, {"init": (np.ones(10), _H)}),
    "init negative": (_SYM, 2, {"init": (-_W, _H)}),
    "init NaN": (_SYM, 2, {"init": (_W, np.full((2, 10), np.nan))}),
    "non-symmetric A": (_NONSYM, 2, {"symmetric": True}),
    "symmetric non-square": (_RECT, 2, {"symmetric": True}),
    "row_scale shape": (_SYM, 2, {"row_scale": np.ones(9)}),
    "row_scale negative": (_SYM, 2, {"row_scale": -np.ones(10)}),
    "row_scale inf": (_SYM, 2, {"row_scale": np.full(10, np.inf)}),
    "row_scale NaN": (_SYM, 2, {"row_scale": np.full(10, np.nan)}),
    "sparsity<0": (_SYM, 2, {"sparsity": -1.0}),
    "sparsity NaN": (_SYM, 2, {"sparsity": float("nan")}),
    "sparsity str": (_SYM, 2, {"sparsity": "0.1"}),
    "mu inf": (_SYM, 2, {"mu": float("inf")}),
    "mu<0": (_SYM, 2, {"mu": -1e-3}),
    "max_iter<0": (_SYM, 2, {"max_iter": -1}),
    "max_iter float": (_SYM, 2, {"max_iter": 10.0}),
    "tol<0": (_SYM, 2, {"tol": -1.0}),
    "bad svd": (_SYM, 2, {"svd": "lanczos"}),
    "approximation_rank 0": (_SYM, 2, {"symmetric": True, "approximation_rank": 0}),
    "approximation_rank, not symmetric": (_SYM, 2, {"approximation_rank": 2}),
    "approximation_rank and blocked": (_SYM, 2, {"symmetric": True, "blocked": True, "approximation_rank": 2}),
}


@pytest.mark.parametrize("A,k,kwargs", list(INVALID.values()), ids=list(INVALID))
def test_sparse_nmf_rejects_invalid_input(A, k, kwargs):
    with pytest.raises(ValueError):
        sparse_nmf(A, k, **kwargs)


def test_objective_rejects_invalid_input():
    ok = dict(sparsity=0.0, mu=0.0)
    for A, W, H, kw in [
        (_SYM, _W, np.ones((3, 10)), ok),
        (_SYM - 1.0, _W, _H, ok),
        (np.where(_SYM > 0.9, np.nan, _SYM), _W, _H, ok),
        (_SYM, -_W, _H, ok),
        (_SYM, _W, _H, dict(sparsity=-1.0, mu=0.0)),
        (_SYM, _W, _H, dict(sparsity=0.0, mu=float("nan"))),
        (_SYM, _W, _H, dict(ok, row_scale=np.ones(3))),
        (_RECT, _W, np.ones((2, 8)), dict(ok, symmetric=True)),
    ]:
        with pytest.raises(ValueError):
            objective(A, W, H, **kw)


def test_valid_edge_cases_do_not_raise():
    # k = min(n, m), a single row, integer input (converted to float32), max_iter = 0
    rng = np.random.default_rng(1)
    for A, k in [(rng.random((5, 7)), 5), (rng.random((1, 30)), 1), (rng.integers(0, 5, (20, 20)), 3)]:
        for solver in ("hals", "anls"):
            r = sparse_nmf(A, k, solver=solver, max_iter=20)
            assert np.all(np.isfinite(r.W)) and np.all(np.isfinite(r.H))
            check_memberships(r.memberships, k, A.shape[1])
            assert_monotone(r.objective, 1e-6)
    # all-zero A: NNDSVD cannot run (warning, random fallback); result is all-uniform memberships
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = sparse_nmf(np.zeros((20, 20), np.float32), 3)
    assert r.objective[-1] == 0.0
    np.testing.assert_array_equal(r.memberships, np.float32(1 / 3))
