"""Multi-label Potts energy minimisation by alpha-expansion graph cuts.

The energy of a labelling ``l`` of the nodes of an undirected graph is ::

    E(l) = sum_i unary[i, l_i] + sum_(i,j) w_ij [l_i != l_j]

Alpha-expansion (Boykov, Veksler & Zabih 2001) repeatedly offers every node the choice between
keeping its label and switching to ``alpha``. The best such move is an s-t minimum cut
(Kolmogorov & Zabih 2004); for Potts the move energy is submodular, so the cut is exact. A
labelling that no expansion move improves is within a factor 2 of the global minimum when the
unary costs are non-negative, and is the global minimum when there are only two labels.

Every cut is computed by scipy's Dinic max-flow, which takes int32 capacities only; see
:func:`_integer_capacities` for the scaling. An edge between two movable nodes is one edge each
way (not one edge plus terminal capacities), which keeps the flow to route small.

:func:`alpha_expansion_by_parts` splits a problem with fixed nodes into its independent connected
parts and solves each with only the labels present in it; a two-label part takes one exact cut.
On a refinement band (one part per boundary, two labels each) this is several times faster than
expansion cycles over the whole band and over every label.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike
from scipy.sparse.csgraph import breadth_first_order, connected_components, maximum_flow

from .errors import ParameterError
from .validation import check_integer

#: The flow through a node never exceeds the sum of its capacities, so keeping that sum below
#: this bound keeps every quantity of the max-flow (edge flows, residuals) inside int32.
_CAPACITY_BUDGET = 2**30
#: Relative energy decrease below which a move is not an improvement (see :func:`_lowers`).
_ENERGY_TOLERANCE = 1e-9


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

    A cycle tries an expansion move for every label in turn; moves go on until every label has
    been tried on the current labels without improving the energy, or ``max_cycles`` cycles have
    run. A move is accepted only when the exact (float) energy decreases (by more than a relative
    1e-9, float noise), so the rounding of capacities to integers can cost optimality but never
    makes the result worse than the initial labelling.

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
    check_integer("max_cycles", max_cycles, 0)
    if n_labels == 1:
        return labels

    active = (edges[:, 0] != edges[:, 1]) & (weights > 0)
    return _expand(unary, edges[active], weights[active], labels, free, max_cycles)


def alpha_expansion_by_parts(
    unary: ArrayLike,
    edges: ArrayLike,
    weights: ArrayLike,
    labels: ArrayLike,
    fixed: ArrayLike,
    *,
    max_cycles: int = 5,
    map_parts: Callable = map,
) -> np.ndarray:
    """:func:`alpha_expansion` run separately on every connected part of the free nodes.

    With ``fixed`` nodes held, the energy splits into one independent problem per connected
    component of the graph on the free nodes. Each part is solved with only the labels that
    occur in it or on its fixed neighbours: other labels are not tried (when the initial labels
    are the argmin of ``unary``, as in the boundary refinement, such a label is nowhere the
    cheapest one). A part with two such labels gets one exact binary cut (its global optimum)
    instead of expansion cycles.

    Parameters are those of :func:`alpha_expansion`; ``labels`` and ``fixed`` are required.
    ``map_parts`` is a ``map``-like function applied to :func:`solve_part` and the list of
    :class:`PartProblem` (e.g. one that runs them on a Dask cluster); it must return the
    results in order.

    Returns
    -------
    (n,) int64 array
        Labels whose energy is at most that of the initial labels, part by part.
    """
    unary, edges, weights = _validated_problem(unary, edges, weights)
    n, n_labels = unary.shape
    labels = _validated_labels(labels, n, n_labels).copy()
    free = ~_validated_fixed(fixed, n)
    check_integer("max_cycles", max_cycles, 0)
    if n_labels == 1 or max_cycles == 0 or not free.any():
        return labels
    parts = list(_parts(unary, edges, weights, labels, free, max_cycles))
    problems = [problem for _, problem in parts]
    for (nodes, problem), result in zip(parts, map_parts(solve_part, problems)):
        labels[nodes] = problem.present[result]
    return labels


def coarsen_potts(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray, groups: np.ndarray,
                  n_groups: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Potts problem on groups of nodes that each take one label.

    A labelling of the groups has the energy (see :func:`potts_energy`) of the node labelling that
    gives every node its group's label: unary costs add up within a group, and the weights of the
    edges between two groups add up into one edge (edges inside a group never pay).

    Parameters
    ----------
    unary : (n, L) float array
    edges : (e, 2) int array
    weights : (e,) float array
    groups : (n,) int array
        Group of every node, in ``[0, n_groups)``.
    n_groups : int

    Returns
    -------
    unary : (n_groups, L) float64 array
    edges : (e', 2) int64 array
        Group pairs ``a < b``, each once.
    weights : (e',) float64 array
    """
    n = len(groups)
    members = sp.csr_matrix((np.ones(n), (groups, np.arange(n))), shape=(n_groups, n))
    coarse_unary = members @ np.asarray(unary, dtype=np.float64)
    a, b = groups[edges[:, 0]], groups[edges[:, 1]]
    between = a != b
    key = np.minimum(a, b)[between].astype(np.int64) * n_groups + np.maximum(a, b)[between]
    keys, which = np.unique(key, return_inverse=True)
    coarse_weights = np.bincount(which.ravel(), np.asarray(weights, dtype=np.float64)[between], len(keys))
    return coarse_unary, np.stack([keys // n_groups, keys % n_groups], axis=1), coarse_weights


@dataclass(frozen=True, eq=False)
class PartProblem:
    """One connected part of a graph cut with fixed nodes, self-contained (solvable anywhere).

    Attributes
    ----------
    unary : (q, r) float64 array
        Costs of the part's q nodes (free nodes first, then their fixed neighbours) for its r
        labels.
    edges : (e, 2) int64 array
        Local node ids.
    weights : (e,) float64 array
    labels : (q,) int64 array
        Initial local labels (``0..r-1``).
    n_free : int
        The first ``n_free`` nodes are free.
    present : (r,) int64 array
        Global label of every local label.
    max_cycles : int
    """

    unary: np.ndarray
    edges: np.ndarray
    weights: np.ndarray
    labels: np.ndarray
    n_free: int
    present: np.ndarray
    max_cycles: int


def solve_part(part: PartProblem) -> np.ndarray:
    """Local labels (``0..r-1``) of the part's free nodes after the graph cut."""
    free = np.arange(len(part.labels)) < part.n_free
    if len(part.present) == 2:
        result = _binary_cut(part.unary, part.edges, part.weights, part.labels, free)
    else:
        result = _expand(part.unary, part.edges, part.weights, part.labels, free, part.max_cycles)
    return result[:part.n_free]


def _parts(unary, edges, weights, labels, free, max_cycles) -> Iterator[tuple[np.ndarray, PartProblem]]:
    """Yield ``(free node ids, PartProblem)`` for every connected part with two labels or more."""
    n, n_labels = unary.shape
    active = (edges[:, 0] != edges[:, 1]) & (weights > 0) & (free[edges[:, 0]] | free[edges[:, 1]])
    edges, weights = edges[active], weights[active]
    i, j = edges[:, 0], edges[:, 1]
    both = free[i] & free[j]
    graph = sp.csr_matrix((np.ones(int(both.sum()), dtype=np.int8), (i[both], j[both])), shape=(n, n))
    _, part = connected_components(graph, directed=False)
    part = np.where(free, part, -1)
    part_ids, part = np.unique(part, return_inverse=True)
    if part_ids[0] == -1:
        part -= 1  # fixed nodes -> -1, parts 0..p-1
    n_parts = len(part_ids) - int(part_ids[0] == -1)
    edge_part = np.where(free[i], part[i], part[j])

    node_order = np.argsort(part, kind="stable")
    node_bounds = np.searchsorted(part[node_order], np.arange(-1, n_parts + 1))[1:]
    edge_order = np.argsort(edge_part, kind="stable")
    edge_bounds = np.searchsorted(edge_part[edge_order], np.arange(n_parts + 1))
    local = np.full(n, -1, dtype=np.int64)  # only entries of the current part's nodes are read
    code = np.full(n_labels, -1, dtype=np.int64)
    for p in range(n_parts):
        members = node_order[node_bounds[p]:node_bounds[p + 1]]
        part_edges = edge_order[edge_bounds[p]:edge_bounds[p + 1]]
        pe = edges[part_edges]
        outside = pe[~free[pe]]
        nodes = np.concatenate([members, np.unique(outside)]) if len(outside) else members
        present = np.unique(labels[nodes])
        if len(present) < 2:
            continue
        local[nodes] = np.arange(len(nodes))
        code[present] = np.arange(len(present))
        yield members, PartProblem(unary[np.ix_(nodes, present)], local[pe], weights[part_edges],
                                   code[labels[nodes]], len(members), present, max_cycles)


def _binary_cut(unary, edges, weights, labels, free) -> np.ndarray:
    """Exact two-label optimum over the free nodes (one cut), kept only if it lowers the energy."""
    start_energy = _energy(labels, unary, edges, weights)
    trial = labels.copy()
    trial[free] = 1
    proposal = _expansion_move(0, trial, unary, edges, weights, free)
    if proposal is None:
        proposal = trial
    return proposal if _lowers(_energy(proposal, unary, edges, weights), start_energy) else labels


def _expand(unary, edges, weights, labels, free, max_cycles) -> np.ndarray:
    """Expansion moves label after label (the loop of :func:`alpha_expansion`), until every label
    has been tried on the current labels without an improvement, or ``max_cycles`` cycles ran."""
    n_labels = unary.shape[1]
    energy = _energy(labels, unary, edges, weights)
    untried = n_labels  # labels not yet tried on the current labels
    for move in range(max_cycles * n_labels):
        proposal = _expansion_move(move % n_labels, labels, unary, edges, weights, free)
        untried -= 1
        if proposal is not None:
            proposal_energy = _energy(proposal, unary, edges, weights)
            if _lowers(proposal_energy, energy):
                # the label just expanded cannot improve again until another move changes the labels
                labels, energy, untried = proposal, proposal_energy, n_labels - 1
        if untried == 0:
            break
    return labels


def _lowers(new: float, old: float) -> bool:
    """Whether ``new`` is lower than ``old`` by more than float noise. Moves that only swap tied
    nodes change the energy by about 1e-8 on a refinement band; taking them as improvements
    made expansion run extra cycles that changed nothing."""
    return new < old - _ENERGY_TOLERANCE * abs(old)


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
    # symmetrically as A/2 (1 - x_i) + A/2 (1 - x_j) + (w - A/2) [x_i != x_j]: an edge of
    # capacity w - A/2 each way. (Unlike a one-way edge with compensating terminal capacities,
    # this adds nothing to the terminal edges, so the max-flow has far less flow to route.)
    both = movable_i & movable_j
    a, b, w = local[i[both]], local[j[both]], weights[both]
    half_disagree = 0.5 * w * (labels[i[both]] != labels[j[both]])
    keep_cost += np.bincount(a, half_disagree, m) + np.bincount(b, half_disagree, m)
    pair_capacity = w - half_disagree

    switch_extra = switch_cost - keep_cost
    source, sink = m, m + 1
    rows = np.concatenate([np.full(m, source), np.arange(m), a, b])
    cols = np.concatenate([np.arange(m), np.full(m, sink), b, a])
    data = np.concatenate([np.maximum(switch_extra, 0), np.maximum(-switch_extra, 0), pair_capacity,
                           pair_capacity])
    capacity = sp.coo_array((data, (rows, cols)), shape=(m + 2, m + 2)).tocsr()
    # every neighbour contributes an edge each way
    max_degree = 2 * int(np.bincount(np.concatenate([a, b]), minlength=m).max(initial=0)) + 2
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
    capacity left by a maximum flow (the same set for every maximum flow).
    """
    from_source = capacity.indptr[source + 1] - capacity.indptr[source]
    into_sink = int(np.count_nonzero(capacity.indices == sink))
    if into_sink < from_source:
        # Dinic runs several times faster from the terminal with fewer edges (measured 2-5x on
        # refinement bands, where most nodes prefer their label and few face the sink); the
        # flow of the reversed network, transposed, is a maximum flow of this one.
        flow = maximum_flow(sp.csr_array(capacity.T), sink, source, method="dinic").flow.T
    else:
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
