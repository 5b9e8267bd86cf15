"""Multi-label Potts energy minimisation by alpha-expansion graph cuts.

The energy of a labelling ``l`` of the nodes of an undirected graph is ::

    E(l) = sum_i unary[i, l_i] + sum_(i,j) w_ij [l_i != l_j]

Alpha-expansion (Boykov, Veksler & Zabih 2001) repeatedly offers every node the choice between
keeping its label and switching to ``alpha``. The best such move is an s-t minimum cut
(Kolmogorov & Zabih 2004); for Potts the move energy is submodular, so the cut is exact. A
labelling that no expansion move improves is within a factor 2 of the global minimum when the
unary costs are non-negative, and is the global minimum when there are only two labels.

Every cut is computed by scipy's Dinic max-flow, which takes int32 capacities only; see
:func:`_integer_capacities` for the scaling.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike
from scipy.sparse.csgraph import breadth_first_order, maximum_flow

from .errors import ParameterError

#: The flow through a node never exceeds the sum of its capacities, so keeping that sum below
#: this bound keeps every quantity of the max-flow (edge flows, residuals) inside int32.
_CAPACITY_BUDGET = 2**30


def potts_energy(labels: ArrayLike, unary: ArrayLike, edges: ArrayLike, weights: ArrayLike) -> float:
    """Potts energy of a labelling.

    Parameters
    ----------
    labels : (n,) int array
        Label of every node, in ``[0, L)``.
    unary : (n, L) float array
        ``unary[i, l]`` is the cost of giving label ``l`` to node ``i``.
    edges : (e, 2) int array
        Node pairs, each undirected edge once, in either orientation.
    weights : (e,) float array
        Non-negative cost paid when the two ends of an edge get different labels.

    Returns
    -------
    float
        ``sum_i unary[i, labels[i]] + sum_k weights[k] * [labels[i_k] != labels[j_k]]``.
    """
    unary, edges, weights = _validated_problem(unary, edges, weights)
    labels = _validated_labels(labels, *unary.shape)
    return _energy(labels, unary, edges, weights)


def alpha_expansion(
    unary: ArrayLike,
    edges: ArrayLike,
    weights: ArrayLike,
    labels: ArrayLike | None = None,
    *,
    fixed: ArrayLike | None = None,
    max_cycles: int = 5,
) -> np.ndarray:
    """Minimise the Potts energy (see :func:`potts_energy`) by alpha-expansion.

    A cycle tries an expansion move for every label in turn; cycles repeat until no label
    improves the energy or ``max_cycles`` cycles have run. A move is accepted only when the
    exact (float) energy strictly decreases, so the rounding of capacities to integers can cost
    optimality but never makes the result worse than the initial labelling.

    Parameters
    ----------
    unary : (n, L) float array
        Finite cost of every label at every node.
    edges : (e, 2) int array
        Node pairs, each undirected edge once, in either orientation. Self-loops are ignored.
    weights : (e,) float array
        Finite, non-negative Potts weight of every edge.
    labels : (n,) int array, optional
        Initial labels in ``[0, L)``; default ``argmin`` of ``unary`` per node.
    fixed : (n,) bool array, optional
        Nodes whose label never changes.
    max_cycles : int
        Maximum number of cycles over all labels (``0`` returns the initial labels).

    Returns
    -------
    (n,) int64 array
        Labels whose energy is at most that of the initial labels.
    """
    unary, edges, weights = _validated_problem(unary, edges, weights)
    n, n_labels = unary.shape
    if labels is None:
        labels = np.argmin(unary, axis=1).astype(np.int64)
    else:
        labels = _validated_labels(labels, n, n_labels).copy()
    free = np.ones(n, bool) if fixed is None else ~_validated_fixed(fixed, n)
    _validate_max_cycles(max_cycles)
    if n_labels == 1:
        return labels

    active = (edges[:, 0] != edges[:, 1]) & (weights > 0)
    edges, weights = edges[active], weights[active]
    energy = _energy(labels, unary, edges, weights)
    for _ in range(max_cycles):
        improved = False
        for alpha in range(n_labels):
            proposal = _expansion_move(alpha, labels, unary, edges, weights, free)
            if proposal is None:
                continue
            proposal_energy = _energy(proposal, unary, edges, weights)
            if proposal_energy < energy:
                labels, energy, improved = proposal, proposal_energy, True
        if not improved:
            break
    return labels


def _energy(labels: np.ndarray, unary: np.ndarray, edges: np.ndarray, weights: np.ndarray) -> float:
    data = unary[np.arange(len(labels)), labels].sum()
    cut = labels[edges[:, 0]] != labels[edges[:, 1]]
    return float(data + weights[cut].sum())


def _expansion_move(
    alpha: int,
    labels: np.ndarray,
    unary: np.ndarray,
    edges: np.ndarray,
    weights: np.ndarray,
    free: np.ndarray,
) -> np.ndarray | None:
    """Labels after the (approximately) best alpha-expansion, or None if no node can switch.

    Only free nodes not labelled ``alpha`` get a binary move variable ``x`` (1 = switch to
    alpha); in the flow network ``x = 0`` is the source side of the cut.
    """
    movable = free & (labels != alpha)
    nodes = np.flatnonzero(movable)
    if nodes.size == 0:
        return None
    m = nodes.size
    local = np.full(len(labels), -1, dtype=np.int64)
    local[nodes] = np.arange(m)
    keep_cost = unary[nodes, labels[nodes]].copy()
    switch_cost = unary[nodes, alpha].copy()

    i, j = edges[:, 0], edges[:, 1]
    movable_i, movable_j = movable[i], movable[j]

    # An edge to a node whose label is fixed during the move only depends on the movable end.
    one_end = movable_i ^ movable_j
    mover = np.where(movable_i, i, j)[one_end]
    other = np.where(movable_i, j, i)[one_end]
    w = weights[one_end]
    keep_cost += np.bincount(local[mover], w * (labels[mover] != labels[other]), m)
    switch_cost += np.bincount(local[mover], w * (labels[other] != alpha), m)

    # Both ends movable: E(0,0) = A = w [l_i != l_j], E(0,1) = E(1,0) = w, E(1,1) = 0, written
    # as A + (w - A) x_i - w x_j + (2w - A) (1 - x_i) x_j; the last term is the edge i -> j.
    both = movable_i & movable_j
    a, b, w = local[i[both]], local[j[both]], weights[both]
    disagree = w * (labels[i[both]] != labels[j[both]])
    switch_cost += np.bincount(a, w - disagree, m) - np.bincount(b, w, m)
    pair_capacity = 2 * w - disagree

    switch_extra = switch_cost - keep_cost
    source, sink = m, m + 1
    rows = np.concatenate([np.full(m, source), np.arange(m), a])
    cols = np.concatenate([np.arange(m), np.full(m, sink), b])
    data = np.concatenate([np.maximum(switch_extra, 0), np.maximum(-switch_extra, 0), pair_capacity])
    capacity = sp.coo_array((data, (rows, cols)), shape=(m + 2, m + 2)).tocsr()
    max_degree = int(np.bincount(np.concatenate([a, b]), minlength=m).max()) + 2
    capacity = _integer_capacities(capacity, max_degree)
    if capacity.nnz == 0:
        return None

    keep = _source_side(capacity, source, sink)[:m]
    proposal = labels.copy()
    proposal[nodes[~keep]] = alpha
    return proposal


def _integer_capacities(capacity: sp.csr_array, max_degree: int) -> sp.csr_array:
    """Scale float capacities to int32 so the largest maps to ``_CAPACITY_BUDGET / max_degree``.

    ``max_degree`` bounds the number of edges at a node (pair edges plus the two terminals),
    so the capacities at any node sum to less than ``_CAPACITY_BUDGET``. The input is
    non-negative by construction, so rounding needs no clamp. The rounding error of each
    capacity is at most ``largest * max_degree / 2**31``; entries that round to zero are dropped.
    """
    largest = capacity.data.max(initial=0.0)
    if largest <= 0:
        return sp.csr_array(capacity.shape, dtype=np.int32)
    scaled = capacity.copy()
    # Divide first: a tiny ``largest`` would overflow the scale factor.
    scaled.data = np.rint(capacity.data / largest * (_CAPACITY_BUDGET // max_degree)).astype(np.int32)
    scaled.eliminate_zeros()
    return scaled


def _source_side(capacity: sp.csr_array, source: int, sink: int) -> np.ndarray:
    """(nodes,) bool mask of the source side of a minimum s-t cut.

    The source side is everything reachable from the source through edges with residual
    capacity left by a maximum flow.
    """
    flow = maximum_flow(capacity, source, sink, method="dinic").flow
    residual = sp.csr_array(capacity - flow)
    residual.data = (residual.data > 0).astype(np.int8)
    residual.eliminate_zeros()
    reached = breadth_first_order(residual, source, directed=True, return_predecessors=False)
    side = np.zeros(capacity.shape[0], bool)
    side[reached] = True
    return side


def _validated_problem(
    unary: ArrayLike, edges: ArrayLike, weights: ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check shapes and values; return float64 unary, (e, 2) int64 edges, float64 weights."""
    unary = np.asarray(unary, dtype=np.float64)
    if unary.ndim != 2 or unary.shape[1] == 0:
        raise ParameterError(f"unary must be an (n, L) array with L >= 1, got shape {unary.shape}")
    if not np.isfinite(unary).all():
        raise ParameterError("unary costs must be finite (no inf or nan)")
    n = unary.shape[0]

    edges = np.asarray(edges)
    if edges.size == 0:
        edges = np.empty((0, 2), dtype=np.int64)
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ParameterError(f"edges must be an (e, 2) array of node pairs, got shape {edges.shape}")
    if not np.issubdtype(edges.dtype, np.integer):
        raise ParameterError(f"edges must hold integer node ids, got dtype {edges.dtype}")
    edges = edges.astype(np.int64)
    if edges.size and (edges.min() < 0 or edges.max() >= n):
        raise ParameterError(f"edges must hold node ids in [0, {n}), got [{edges.min()}, {edges.max()}]")

    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != (len(edges),):
        raise ParameterError(f"weights must have shape ({len(edges)},) like edges, got {weights.shape}")
    if not np.isfinite(weights).all() or (weights < 0).any():
        raise ParameterError("weights must be finite and non-negative")
    return unary, edges, weights


def _validated_labels(labels: ArrayLike, n: int, n_labels: int) -> np.ndarray:
    labels = np.asarray(labels)
    if labels.shape != (n,):
        raise ParameterError(f"labels must have shape ({n},), got {labels.shape}")
    if labels.size and not np.issubdtype(labels.dtype, np.integer):
        raise ParameterError(f"labels must be integers, got dtype {labels.dtype}")
    labels = labels.astype(np.int64)
    if labels.size and (labels.min() < 0 or labels.max() >= n_labels):
        raise ParameterError(f"labels must lie in [0, {n_labels}), got [{labels.min()}, {labels.max()}]")
    return labels


def _validated_fixed(fixed: ArrayLike, n: int) -> np.ndarray:
    fixed = np.asarray(fixed)
    if fixed.shape != (n,) or fixed.dtype != np.bool_:
        raise ParameterError(f"fixed must be an ({n},) bool mask, got shape {fixed.shape} dtype {fixed.dtype}")
    return fixed


def _validate_max_cycles(max_cycles: int) -> None:
    if isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer)) or max_cycles < 0:
        raise ParameterError(f"max_cycles must be a non-negative integer, got {max_cycles!r}")
