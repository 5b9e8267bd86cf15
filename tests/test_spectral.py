"""Spectral clustering baseline: synthetic shapes, planted block affinities, determinism, errors."""

from functools import cache

import numpy as np
import pytest
from scipy.sparse.linalg import ArpackNoConvergence
from threadpoolctl import threadpool_limits

from multinmf import datasets, spectral
from multinmf.formats import as_mesh
from multinmf.metrics import compare
from multinmf.affinity import prepare_affinity
from multinmf.spectral import eigengap_k, spectral_segmentation

# Rand index errors measured at 1500 faces (equal for seeds 0-3): table 0.0072, starfish 0.0442,
# hand 0.0258. The bounds leave about a factor 2 of margin.
RI_BOUNDS = {"table": 0.02, "starfish": 0.08, "hand": 0.05}


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    """One BLAS/OpenMP thread: on these small problems thread start-up and contention with
    other processes cost more than the work (10x slower on a loaded two-core machine)."""
    with threadpool_limits(limits=1):
        yield


@cache
def synthetic(name: str):
    """A synthetic mesh of 1500 faces and its Gaussian affinity (computed once per shape)."""
    mesh = datasets.make(name, 1500)
    problem = prepare_affinity(as_mesh(mesh.vertices, mesh.faces), affinity="gaussian")
    return mesh, problem.affinity


@pytest.fixture(params=sorted(RI_BOUNDS))
def shape(request):
    return synthetic(request.param)


@pytest.fixture
def hand():
    return synthetic("hand")


@pytest.fixture(params=["dense", "arpack"])
def eigensolver(request, monkeypatch):
    """Run a test once with the dense eigendecomposition and once with ARPACK."""
    monkeypatch.setattr(spectral, "DENSE_MAX_FACES", 10**9 if request.param == "dense" else 0)
    return request.param


def block_affinity(sizes, coupling=0.0, seed=0):
    """Symmetric affinity with values in [0.5, 1] inside blocks and ``coupling * U(0, 1)``
    between them, rows shuffled; returns ``(A, block of every row)``."""
    rng = np.random.default_rng(seed)
    truth = rng.permutation(np.repeat(np.arange(len(sizes)), sizes))
    noise = rng.random((len(truth), len(truth)))
    noise = (noise + noise.T) / 2
    same = truth[:, None] == truth[None, :]
    A = np.where(same, 0.5 + 0.5 * noise, coupling * noise)
    return A.astype(np.float32), truth


def assert_same_partition(labels, truth):
    pairs = np.unique(np.stack([labels, truth]), axis=1)
    assert pairs.shape[1] == len(np.unique(labels)) == len(np.unique(truth))


def test_recovers_the_parts_of_synthetic_shapes(shape):
    mesh, A = shape
    result = spectral_segmentation(A, mesh.n_parts)
    assert compare(mesh.vertices, mesh.faces, result.labels, mesh.labels)["ri"] < RI_BOUNDS[mesh.name]


def test_result_shapes_and_normalisations(hand):
    mesh, A = hand
    k, m = mesh.n_parts, len(A)
    result = spectral_segmentation(A, k)
    assert result.labels.shape == (m,) and result.labels.dtype == np.int64
    assert result.memberships.shape == (k, m) and result.memberships.dtype == np.float32
    assert result.embedding.shape == (m, k) and result.embedding.dtype == np.float32
    assert np.all(result.memberships > 0)
    np.testing.assert_allclose(result.memberships.sum(axis=0), 1.0, atol=1e-5)
    np.testing.assert_array_equal(result.memberships.argmax(axis=0), result.labels)
    np.testing.assert_allclose(np.linalg.norm(result.embedding, axis=1), 1.0, atol=1e-5)
    assert result.eigenvalues.shape == (k,)
    assert np.all(np.diff(result.eigenvalues) <= 0)
    assert result.eigenvalues[0] == pytest.approx(1.0, abs=1e-5)


def test_equal_seeds_give_equal_results_and_leave_the_affinity_alone(hand):
    _, A = hand
    before = A.copy()
    first, second = spectral_segmentation(A, 4, seed=7), spectral_segmentation(A, 4, seed=7)
    for name in ("labels", "memberships", "embedding", "eigenvalues"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    np.testing.assert_array_equal(A, before)


def test_disconnected_blocks_are_recovered_exactly(eigensolver):
    A, truth = block_affinity([60, 40, 90, 25, 75])
    result = spectral_segmentation(A, 5)
    assert_same_partition(result.labels, truth)
    np.testing.assert_allclose(result.eigenvalues, 1.0, atol=1e-5)  # one per component
    assert eigengap_k(A, k_max=10) == 5


def test_weakly_coupled_blocks_are_recovered_exactly(eigensolver):
    A, truth = block_affinity([70, 45, 90, 30, 65, 50], coupling=0.05, seed=3)
    assert_same_partition(spectral_segmentation(A, 6).labels, truth)
    assert eigengap_k(A, k_max=10) == 6
    assert eigengap_k(A, k_max=10, k_min=7) == 7  # the range is respected


def test_one_cluster_puts_every_face_in_cluster_zero():
    A, _ = block_affinity([30, 20], coupling=0.1)
    result = spectral_segmentation(A, 1)
    np.testing.assert_array_equal(result.labels, 0)
    np.testing.assert_array_equal(result.memberships, 1.0)
    assert result.eigenvalues == pytest.approx([1.0])


def test_as_many_clusters_as_faces():
    A, _ = block_affinity([4, 4], coupling=0.2)
    result = spectral_segmentation(A, 8)
    assert sorted(result.labels) == list(range(8))


def test_arpack_failure_falls_back_to_the_dense_solver(monkeypatch):
    monkeypatch.setattr(spectral, "DENSE_MAX_FACES", 0)
    A, truth = block_affinity([60, 40, 50], coupling=0.05)

    def failing_eigsh(*args, **kwargs):
        raise ArpackNoConvergence("no convergence", np.zeros(0), np.zeros((0, 0)))

    monkeypatch.setattr(spectral, "eigsh", failing_eigsh)
    with pytest.warns(RuntimeWarning, match="dense"):
        result = spectral_segmentation(A, 3)
    assert_same_partition(result.labels, truth)


@pytest.mark.parametrize("A, message", [
    (np.ones(4), "square"),
    (np.ones((3, 4)), "square"),
    (np.ones((0, 0)), "square"),
    (np.array([[1.0, -0.5], [-0.5, 1.0]]), "non-negative"),
    (np.array([[1.0, np.nan], [np.nan, 1.0]]), "finite"),
    (np.array([[1.0, 0.5], [0.1, 1.0]]), "symmetric"),
    (np.array([[1.0, 0.0], [0.0, 0.0]]), "rows summing to zero"),
    (np.array([["a", "b"], ["b", "a"]]), "real numbers"),
])
def test_invalid_affinities_are_rejected(A, message):
    with pytest.raises(ValueError, match=message):
        spectral_segmentation(A, 1)
    with pytest.raises(ValueError, match=message):
        eigengap_k(A, k_max=1, k_min=1)


@pytest.mark.parametrize("options, message", [
    (dict(k=5), "exceeds the number of faces"),
    (dict(k=0), "k must be at least 1"),
    (dict(k=2.0), "k must be an integer"),
    (dict(k=True), "k must be an integer"),
    (dict(k=2, seed=-1), "seed must be at least 0"),
    (dict(k=2, n_init=0), "n_init must be at least 1"),
])
def test_invalid_parameters_are_rejected(options, message):
    A, _ = block_affinity([2, 2])
    with pytest.raises(ValueError, match=message):
        spectral_segmentation(A, **options)


@pytest.mark.parametrize("options, message", [
    (dict(k_max=4), "smaller than the number of faces"),
    (dict(k_max=2, k_min=3), "k_max must be at least 3"),
    (dict(k_max=2, k_min=0), "k_min must be at least 1"),
])
def test_invalid_eigengap_range_is_rejected(options, message):
    A, _ = block_affinity([2, 2])
    with pytest.raises(ValueError, match=message):
        eigengap_k(A, **options)
