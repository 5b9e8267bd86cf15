"""Alpha-expansion against brute force on tiny graphs, a denoising known answer, and edge cases."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from multinmf.graphcut import alpha_expansion, coarsen_potts, potts_energy


def brute_force_minimum(unary, edges, weights, labels=None, fixed=None):
    """Smallest Potts energy over every labelling (fixed nodes keep ``labels``)."""
    n, n_labels = unary.shape
    every = np.array(list(itertools.product(range(n_labels), repeat=n)), dtype=np.int64)
    if fixed is not None:
        every = every[(every[:, fixed] == labels[fixed]).all(axis=1)]
    data = unary[np.arange(n), every].sum(axis=1)
    cut = every[:, edges[:, 0]] != every[:, edges[:, 1]]
    return float((data + cut @ weights).min())


def random_problem(rng, n, n_labels, density=0.5):
    """Non-negative unary costs, a random graph on ``n`` nodes with random orientations."""
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=np.int64).reshape(-1, 2)
    pairs = pairs[rng.random(len(pairs)) < density]
    flip = rng.random(len(pairs)) < 0.5
    pairs[flip] = pairs[flip, ::-1]
    return rng.random((n, n_labels)) * 3, pairs, rng.random(len(pairs)) * 2


def grid_edges(height, width):
    """4-neighbour edges of a (height, width) pixel grid, pixels numbered row by row."""
    ids = np.arange(height * width).reshape(height, width)
    horizontal = np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], axis=1)
    vertical = np.stack([ids[:-1].ravel(), ids[1:].ravel()], axis=1)
    return np.concatenate([horizontal, vertical])


@pytest.mark.parametrize("seed", range(40))
def test_within_factor_two_of_brute_force_and_exact_for_two_labels(seed):
    rng = np.random.default_rng(seed)
    n, n_labels = int(rng.integers(1, 9)), int(rng.integers(2, 4))
    unary, edges, weights = random_problem(rng, n, n_labels)
    labels = alpha_expansion(unary, edges, weights, rng.integers(0, n_labels, n), max_cycles=50)
    energy = potts_energy(labels, unary, edges, weights)
    optimum = brute_force_minimum(unary, edges, weights)
    assert energy <= 2 * optimum + 1e-9
    if n_labels == 2:
        assert energy == pytest.approx(optimum, abs=1e-9)


def test_expansion_stops_once_every_label_was_tried_on_the_final_labels(monkeypatch):
    # Everything prefers label 2: the moves for 0 (nothing to move) and 1 fail, the move for 2
    # takes every node, and after the moves for 0 and 1 on the new labels nothing is left to try.
    import multinmf.graphcut as graphcut

    tried = []
    move = graphcut._expansion_move
    monkeypatch.setattr(graphcut, "_expansion_move", lambda alpha, *args: tried.append(alpha) or move(alpha, *args))
    unary = np.tile([2.0, 1.0, 0.0], (6, 1))
    edges = np.array([[i, i + 1] for i in range(5)])
    labels = alpha_expansion(unary, edges, np.full(5, 0.1), np.zeros(6, dtype=np.int64))
    assert labels.tolist() == [2] * 6
    assert tried == [0, 1, 2, 0, 1]


def test_moves_that_only_swap_ties_are_not_improvements():
    # Labels 0 and 1 cost the same up to 1e-12: swapping them changes the energy by no more than
    # float noise, so the initial labelling is kept.
    unary = np.tile([0.1, 0.1, 5.0], (4, 1)) + np.array([[0.0, 1e-12, 0.0]])
    labels = np.array([0, 0, 1, 1])
    edges = np.array([[0, 1], [1, 2], [2, 3]])
    result = alpha_expansion(unary, edges, np.full(3, 1e-13), labels)
    assert result.tolist() == labels.tolist()


@pytest.mark.parametrize("seed", range(10))
def test_two_labels_exact_on_dense_strongly_coupled_graphs(seed):
    rng = np.random.default_rng(100 + seed)
    unary, edges, weights = random_problem(rng, 10, 2, density=0.8)
    labels = alpha_expansion(unary, edges, 3 * weights, rng.integers(0, 2, 10), max_cycles=50)
    optimum = brute_force_minimum(unary, edges, 3 * weights)
    assert potts_energy(labels, unary, edges, 3 * weights) == pytest.approx(optimum, abs=1e-9)


costs = st.floats(-20, 20, allow_nan=False, allow_subnormal=False)


@st.composite
def problems(draw):
    n = draw(st.integers(1, 8))
    n_labels = draw(st.integers(1, 4))
    unary = np.array(draw(st.lists(costs, min_size=n * n_labels, max_size=n * n_labels))).reshape(n, n_labels)
    node = st.integers(0, n - 1)
    edges = np.array(draw(st.lists(st.tuples(node, node), max_size=15)), dtype=np.int64).reshape(-1, 2)
    weights = np.array(draw(st.lists(st.floats(0, 1e3, allow_subnormal=False),
                                     min_size=len(edges), max_size=len(edges))))
    labels = np.array(draw(st.lists(st.integers(0, n_labels - 1), min_size=n, max_size=n)))
    fixed = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    return unary, edges, weights, labels, fixed


@settings(max_examples=100, deadline=None)
@given(problems())
def test_energy_never_increases_and_fixed_nodes_stay(problem):
    unary, edges, weights, labels, fixed = problem
    result = alpha_expansion(unary, edges, weights, labels, fixed=fixed)
    assert result.dtype == np.int64 and result.shape == labels.shape
    assert potts_energy(result, unary, edges, weights) <= potts_energy(labels, unary, edges, weights)
    assert np.array_equal(result[fixed], labels[fixed])


def test_denoising_two_regions_on_a_grid():
    rng = np.random.default_rng(7)
    size = 40
    rows, cols = np.mgrid[:size, :size]
    truth = ((rows - 20) ** 2 + (cols - 18) ** 2 < 12**2).astype(np.int64).ravel()
    observed = truth + rng.normal(0, 0.6, truth.shape)
    unary = (observed[:, None] - np.arange(2)[None, :]) ** 2
    edges = grid_edges(size, size)
    noisy = np.argmin(unary, axis=1)
    labels = alpha_expansion(unary, edges, np.full(len(edges), 1.0))
    assert np.mean(noisy == truth) < 0.85
    assert np.mean(labels == truth) >= 0.98


def test_fixed_nodes_keep_labels_and_the_rest_is_optimal():
    rng = np.random.default_rng(3)
    unary, edges, weights = random_problem(rng, 9, 2, density=0.6)
    fixed = np.zeros(9, bool)
    fixed[[0, 4, 7]] = True
    labels = np.argmax(unary, axis=1)  # fixed nodes start on their most expensive label
    result = alpha_expansion(unary, edges, 4 * weights, labels, fixed=fixed, max_cycles=50)
    assert np.array_equal(result[fixed], labels[fixed])
    optimum = brute_force_minimum(unary, edges, 4 * weights, labels, fixed)
    assert potts_energy(result, unary, edges, 4 * weights) == pytest.approx(optimum, abs=1e-9)


def test_all_fixed_returns_the_initial_labels():
    rng = np.random.default_rng(4)
    unary, edges, weights = random_problem(rng, 6, 3)
    labels = rng.integers(0, 3, 6)
    result = alpha_expansion(unary, edges, weights, labels, fixed=np.ones(6, bool))
    assert np.array_equal(result, labels)


def test_zero_weights_give_argmin_of_unary():
    rng = np.random.default_rng(5)
    unary = rng.random((50, 4))
    edges = rng.integers(0, 50, size=(120, 2))
    result = alpha_expansion(unary, edges, np.zeros(120), rng.integers(0, 4, 50))
    assert np.array_equal(result, np.argmin(unary, axis=1))


def test_disconnected_graph_with_isolated_nodes_and_self_loops():
    # Two triangles, a self-loop on node 6 and isolated nodes 7, 8; label 0 is cheap everywhere
    # except at node 3, whose strong ties pull it along with its triangle.
    unary = np.array([[0, 1]] * 9, float)
    unary[3] = [5, 0]
    unary[[4, 5]] = [0, 0.4]
    edges = np.array([[0, 1], [1, 2], [2, 0], [3, 4], [4, 5], [5, 3], [6, 6]])
    weights = np.array([1, 1, 1, 2, 2, 2, 9.0])
    result = alpha_expansion(unary, edges, weights, np.zeros(9, np.int64))
    assert result.tolist() == [0, 0, 0, 1, 1, 1, 0, 0, 0]


def test_single_label_and_empty_problems():
    unary = np.ones((5, 1))
    assert alpha_expansion(unary, [[0, 1]], [1.0]).tolist() == [0] * 5
    assert alpha_expansion(np.ones((3, 2)) * [0, 1], np.empty((0, 2), int), []).tolist() == [0, 0, 0]
    assert alpha_expansion(np.empty((0, 3)), [], []).shape == (0,)


def test_large_costs_and_weights_on_different_scales():
    rng = np.random.default_rng(6)
    unary, edges, weights = random_problem(rng, 8, 2, density=0.7)
    unary = np.where(unary > 1.5, -np.log(1e-6), unary)
    weights = weights * 10.0 ** rng.integers(-3, 4, len(weights))
    result = alpha_expansion(unary, edges, weights, rng.integers(0, 2, 8), max_cycles=50)
    optimum = brute_force_minimum(unary, edges, weights)
    assert potts_energy(result, unary, edges, weights) == pytest.approx(optimum, rel=1e-7)


def test_potts_energy_counts_disagreeing_edges():
    unary = np.array([[0.0, 1.0], [2.0, 0.5], [0.25, 3.0]])
    edges = np.array([[0, 1], [2, 1], [0, 2]])
    assert potts_energy([0, 1, 0], unary, edges, [1.0, 10.0, 100.0]) == pytest.approx(0.75 + 11.0)


GOOD = dict(unary=np.zeros((3, 2)), edges=np.array([[0, 1], [1, 2]]), weights=np.ones(2))


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(unary=np.zeros(3)), "unary must be an"),
        (dict(unary=np.zeros((3, 0))), "unary must be an"),
        (dict(unary=np.array([[0, 1], [np.inf, 0], [0, 0]])), "finite"),
        (dict(unary=np.array([[0, 1], [np.nan, 0], [0, 0]])), "finite"),
        (dict(edges=np.array([0, 1, 2])), "edges must be an"),
        (dict(edges=np.array([[0, 1, 2]])), "edges must be an"),
        (dict(edges=np.array([[0.0, 1.0], [1.0, 2.0]])), "integer"),
        (dict(edges=np.array([[0, 1], [1, 3]])), r"\[0, 3\)"),
        (dict(edges=np.array([[0, 1], [-1, 2]])), r"\[0, 3\)"),
        (dict(weights=np.ones(3)), "weights must have shape"),
        (dict(weights=np.array([1.0, -1.0])), "non-negative"),
        (dict(weights=np.array([1.0, np.nan])), "finite"),
        (dict(labels=np.array([0, 1])), "labels must have shape"),
        (dict(labels=np.array([0, 1, 2])), r"labels must lie in \[0, 2\)"),
        (dict(labels=np.array([0.0, 1.0, 0.0])), "labels must be integers"),
        (dict(fixed=np.array([1, 0, 0])), "fixed must be"),
        (dict(fixed=np.zeros(2, bool)), "fixed must be"),
        (dict(max_cycles=-1), "max_cycles"),
        (dict(max_cycles=1.5), "max_cycles"),
    ],
)
def test_bad_input_raises_value_error(change, message):
    with pytest.raises(ValueError, match=message):
        alpha_expansion(**{**GOOD, **change})


def test_potts_energy_validates_labels():
    with pytest.raises(ValueError, match="labels must lie"):
        potts_energy([0, 5, 0], GOOD["unary"], GOOD["edges"], GOOD["weights"])


@pytest.mark.parametrize("seed", range(6))
def test_min_cut_source_side_is_the_same_from_either_terminal(seed):
    # _source_side runs the max-flow from whichever terminal has fewer edges; the source side
    # (reachable from the source in the residual network) must not depend on that choice.
    import scipy.sparse as sp
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    from multinmf.graphcut import _source_side

    rng = np.random.default_rng(seed)
    n = 60
    source, sink = n, n + 1
    inner = sp.random(n, n, density=0.08, random_state=seed, data_rvs=lambda k: rng.integers(1, 50, k))
    terminals = rng.random(n) < (0.8 if seed % 2 else 0.2)  # most nodes on the source, or the sink
    rows = np.r_[inner.row, np.full(terminals.sum(), source), np.flatnonzero(~terminals)]
    cols = np.r_[inner.col, np.flatnonzero(terminals), np.full((~terminals).sum(), sink)]
    data = np.r_[inner.data, rng.integers(1, 100, n)].astype(np.int32)
    capacity = sp.csr_array((data, (rows, cols)), shape=(n + 2, n + 2))
    residual = sp.csr_array(capacity - maximum_flow(capacity, source, sink, method="dinic").flow)
    residual.data = (residual.data > 0).astype(np.int8)
    residual.eliminate_zeros()
    expected = np.zeros(n + 2, bool)
    expected[breadth_first_order(residual, source, directed=True, return_predecessors=False)] = True
    np.testing.assert_array_equal(_source_side(capacity, source, sink), expected)


@settings(max_examples=100, deadline=None)
@given(problems(), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_coarsened_energy_is_the_energy_of_the_broadcast_labels(problem, n_groups, seed):
    unary, edges, weights, labels, _ = problem
    rng = np.random.default_rng(seed)
    groups = rng.integers(0, n_groups, len(unary))
    coarse_unary, coarse_edges, coarse_weights = coarsen_potts(unary, edges, weights, groups, n_groups)
    assert (coarse_edges[:, 0] < coarse_edges[:, 1]).all()
    assert len(np.unique(coarse_edges, axis=0)) == len(coarse_edges)
    group_labels = rng.integers(0, unary.shape[1], n_groups)
    assert np.isclose(potts_energy(group_labels, coarse_unary, coarse_edges, coarse_weights),
                      potts_energy(group_labels[groups], unary, edges, weights), rtol=1e-9, atol=1e-9)
