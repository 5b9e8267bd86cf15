"""All-pairs geodesic distances over the dual graph (the dense method's Dijkstra), on every core."""

from __future__ import annotations

import mmap
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra, reverse_cuthill_mckee

from .forks import fork_allowed, reaped, start_child, usable_cpus
from .graph import DualGraph

#: Fewest Dijkstra sources shared out among processes (fewer take a fraction of a second on one
#: core; the refinement's patches stay in one process), and fewest worth a process (fork: ~10 ms).
PARALLEL_MIN_FACES, _MIN_ROWS_PER_PROCESS = 1000, 500
#: Exact distances: a group of Dijkstra sources (whose rows derive those of the faces of the
#: independent set around them) holds at most 1/16 of the faces, so that the processes get their
#: shares evenly, and a quarter of ``block_bytes`` in float64 rows.
_GROUPS_AT_LEAST, _GROUPS_PER_BLOCK = 16, 4
#: The faces of the set left over are Dijkstra sources in tasks of a group's this-many-th part, so
#: that they even out the processes' shares (in whole groups, the two processes' shares of PSB 42 at
#: 5000 faces were 1872 and 1551 sources: 1.31 s and 1.08 s).
_LEFT_OVER_PARTS = 8
#: Rows of a block that stays in the processor's cache from one elementwise pass to the next.
CACHE_BLOCK_BYTES = 1 << 20


def geodesic_distances(
    graph: DualGraph,
    weights: np.ndarray,
    *,
    block_bytes: int = 64 << 20,
    workers: int | None = None,
    exact: bool = True,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """All-pairs shortest-path distances over the dual graph.

    Rows are computed by Dijkstra in float64 blocks and stored as float32. scipy's Dijkstra holds
    the GIL, so the rows are shared out among forked processes writing into the result in shared
    memory; a row is the same computation in any of them, so the result does not depend on
    ``workers``.

    Dijkstra runs only from the faces outside an independent set (:func:`independent_faces`,
    about 38 % of the faces of a triangle mesh) and from the faces of the set whose rows cannot
    be had from their neighbours': each face ``t`` of the set has neighbours ``n`` outside it, so
    its row is ``min_n w_tn + d(n, .)``. With ``exact`` (the full-resolution method) that sum is
    taken in float64 from the float64 Dijkstra rows of the neighbours, computed together in one
    group (:func:`_exact_tasks`): the float32 rows are those of Dijkstra from ``t`` but for the
    order of a float64 sum (no entry differs on PSB model 42 at 5000 faces nor on the synthetic
    shapes; about one in 10^8 could). Without it, every face of the set takes its row from the
    neighbours' float32 rows (about one entry in ten one unit in the last place away), for the
    multiresolution proxy.

    Parameters
    ----------
    graph : DualGraph
    weights : (e,) float array
        Local distance of each pair.
    block_bytes : int
        Size of the float64 blocks of rows of all processes together (with ``exact``, a group is
        at most a quarter of it).
    workers : int, optional
        Processes computing rows (the calling one included); default :func:`distance_workers`.
    exact : bool
        Rows of the independent set from the neighbours' float64 rows (True) or float32 rows.
    progress : callable, optional
        Called with the number of rows finished after each block.

    Returns
    -------
    (m, m) float32 array
        Symmetric; ``inf`` between faces in different components.
    """
    m = graph.n_faces
    csr = graph.adjacency(weights)
    independent = independent_faces(graph)
    sources = np.flatnonzero(~independent)
    workers = max(1, min(distance_workers(len(sources)) if workers is None else workers, len(sources)))
    if exact:
        group = max(1, min(m // _GROUPS_AT_LEAST, block_bytes // (8 * m * _GROUPS_PER_BLOCK)))
        tasks, filled = _exact_tasks(csr, independent, group), []
    else:
        rows = max(1, min(block_bytes // (8 * m * workers), -(-len(sources) // workers)))
        tasks, filled = [_Task(sources[first:first + rows]) for first in range(0, len(sources), rows)], independent
    workers = min(workers, len(tasks))
    out = anonymous_matrix(m)
    shares = _balanced_shares(tasks, workers)
    children = [start_child(_child_rows, csr, out, share) for share in shares[1:]]
    with reaped(children):
        _dijkstra_rows(csr, out, shares[0], progress)
    for child, share in zip(children, shares[1:]):
        if child is None or child.exitcode != 0:  # no process could be had, or it died: the rows are done here
            _dijkstra_rows(csr, out, share, progress)
        elif progress is not None:
            progress(sum(task.n_rows for task in share))
    _rows_from_neighbours(csr, out, np.flatnonzero(filled), progress)
    return out


@dataclass(frozen=True)
class _Task:
    """Dijkstra rows from ``sources``, then the rows of ``derived`` from theirs in float64
    (every neighbour of a derived face is a source of the task)."""

    sources: np.ndarray
    derived: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def n_rows(self) -> int:
        return len(self.sources) + len(self.derived)


def _exact_tasks(csr: sp.csr_matrix, independent: np.ndarray, group: int) -> list[_Task]:
    """The tasks of ``exact`` distances: the faces outside the independent set in groups of
    ``group``, each deriving the faces of the set whose neighbours are all in it; then the faces
    of the set left over (neighbours in several groups) as Dijkstra sources.

    The faces outside the set are ordered by the reverse Cuthill-McKee rank of their first
    neighbour in the set (then their own), so the neighbours of a face of the set mostly fall
    together (PSB 42 at 5000 faces, groups of 256: 80 % of the set's rows are derived, 512: 89 %).
    """
    m = len(independent)
    rank = np.empty(m, dtype=np.int64)
    rank[reverse_cuthill_mckee(csr, symmetric_mode=True)] = np.arange(m)
    degree = np.diff(csr.indptr)
    face = np.repeat(np.arange(m), degree)
    owner = rank.copy()
    towards_set = independent[csr.indices] & ~independent[face]
    np.minimum.at(owner, face[towards_set], rank[csr.indices[towards_set]])
    sources = np.flatnonzero(~independent)
    sources = sources[np.lexsort((rank[sources], owner[sources]))]
    group_of = np.full(m, -1, dtype=np.int64)
    group_of[sources] = np.arange(len(sources)) // group
    lowest, highest = np.full(m, -1), np.full(m, -2)
    linked = degree > 0
    lowest[linked] = np.minimum.reduceat(group_of[csr.indices], csr.indptr[:-1][linked])
    highest[linked] = np.maximum.reduceat(group_of[csr.indices], csr.indptr[:-1][linked])
    derivable = independent & (lowest == highest)
    derived = np.flatnonzero(derivable)
    derived = derived[np.argsort(lowest[derived], kind="stable")]
    by_group = np.split(derived, np.searchsorted(lowest[derived], np.arange(1, -(-len(sources) // group))))
    tasks = [_Task(sources[first:first + group], faces)
             for first, faces in zip(range(0, len(sources), group), by_group)]
    left, small = np.flatnonzero(independent & ~derivable), max(1, group // _LEFT_OVER_PARTS)
    return tasks + [_Task(left[first:first + small]) for first in range(0, len(left), small)]


def _balanced_shares(tasks: Sequence[_Task], workers: int) -> list[list[_Task]]:
    """``tasks`` shared out among ``workers`` processes, each task in turn from the most sources
    to the fewest going to the share with the fewest sources so far (derived rows are not counted:
    one takes about an eighth of the time of a Dijkstra row)."""
    shares, sources = [[] for _ in range(workers)], np.zeros(workers, dtype=np.int64)
    for index in sorted(range(len(tasks)), key=lambda index: -len(tasks[index].sources)):
        fewest = int(np.argmin(sources))
        shares[fewest].append(tasks[index])
        sources[fewest] += len(tasks[index].sources)
    return shares


def anonymous_matrix(m: int) -> np.ndarray:
    """An uninitialised (m, m) float32 array in anonymous shared memory: forked children write
    into it too, and its small pages never wait for the kernel to compact memory into the huge
    pages numpy asks for its large arrays (100 MB: 0.7 to 1.3 s in some runs on a busy machine,
    0.1 s in small pages; the blocked NMF products are as fast on either)."""
    return np.frombuffer(mmap.mmap(-1, 4 * m * m), dtype=np.float32).reshape(m, m)


def independent_faces(graph: DualGraph) -> np.ndarray:
    """(m,) bool: a maximal independent set of the dual graph (no two chosen faces share an edge),
    by Luby's rounds with fixed random priorities: an open face whose priority beats all its open
    neighbours' joins, and they close. Faces without neighbours are left out."""
    m = graph.n_faces
    i, j = graph.pairs.T
    priority = np.random.default_rng(0).permutation(m)
    chosen = np.zeros(m, dtype=bool)
    open_ = np.bincount(graph.pairs.ravel(), minlength=m) > 0
    while open_.any():
        live = open_[i] & open_[j]
        a, b = i[live], j[live]
        beaten = np.zeros(m, dtype=bool)
        beaten[np.where(priority[a] < priority[b], a, b)] = True
        joined = open_ & ~beaten
        chosen |= joined
        open_ &= ~joined
        open_[j[joined[i]]] = open_[i[joined[j]]] = False
    return chosen


def _rows_from_neighbours(csr: sp.csr_matrix, out: np.ndarray, faces: np.ndarray,
                          progress: Callable[[int], None] | None) -> None:
    """Rows of independent ``faces`` (their neighbours' rows done) as ``min_n w_tn + d(n, .)``,
    in float32 blocks of :data:`CACHE_BLOCK_BYTES`, 0 on the diagonal."""
    degree = np.diff(csr.indptr)[faces]
    rows = max(1, CACHE_BLOCK_BYTES // (4 * out.shape[1]))
    for first in range(0, len(faces), rows):
        block, block_degree = faces[first:first + rows], degree[first:first + rows]
        nearest = np.full((len(block), out.shape[1]), np.inf, dtype=np.float32)
        for k in range(int(block_degree.max())):
            has = np.flatnonzero(block_degree > k)
            slot = csr.indptr[block[has]] + k
            nearest[has] = np.minimum(nearest[has], out[csr.indices[slot]] + csr.data[slot, None].astype(np.float32))
        nearest[np.arange(len(block)), block] = 0.0
        out[block] = nearest
        if progress is not None:
            progress(len(block))


def distance_workers(n_faces: int) -> int:
    """Processes for the distances from ``n_faces`` sources: one per usable CPU with at least
    ``_MIN_ROWS_PER_PROCESS`` rows each; one on small graphs and where forking is not allowed
    (:func:`multinmf.forks.fork_allowed`)."""
    if n_faces < PARALLEL_MIN_FACES or not fork_allowed():
        return 1
    return max(1, min(usable_cpus(), n_faces // _MIN_ROWS_PER_PROCESS))


def _dijkstra_rows(csr: sp.csr_matrix, out: np.ndarray, tasks: Sequence[_Task],
                   progress: Callable[[int], None] | None = None) -> None:
    """Fill the rows of ``tasks`` in ``out``: Dijkstra from their sources, then their derived rows."""
    for task in tasks:
        # symmetric adjacency: directed=True, or scipy would build the transpose for every block
        rows = dijkstra(csr, directed=True, indices=task.sources)
        out[task.sources] = rows
        _derived_rows(csr, out, task.derived, task.sources, rows)
        if progress is not None:
            progress(task.n_rows)


def _derived_rows(csr: sp.csr_matrix, out: np.ndarray, faces: np.ndarray, sources: np.ndarray,
                  rows: np.ndarray) -> None:
    """Rows ``faces`` of ``out``: ``min_n w_tn + rows[n]`` in float64 for each face ``t``, whose
    neighbours ``n`` are all among ``sources`` (``rows`` their Dijkstra rows), 0 on the diagonal;
    in blocks of :data:`CACHE_BLOCK_BYTES` (a fresh array of the whole would cost page faults)."""
    local = np.full(csr.shape[0], -1, dtype=np.int64)
    local[sources] = np.arange(len(sources))
    step = max(1, CACHE_BLOCK_BYTES // (8 * out.shape[1]))
    for first in range(0, len(faces), step):
        block = faces[first:first + step]
        degree = np.diff(csr.indptr)[block]
        nearest = np.full((len(block), out.shape[1]), np.inf)
        for k in range(int(degree.max())):
            has = np.flatnonzero(degree > k)
            slot = csr.indptr[block[has]] + k
            nearest[has] = np.minimum(nearest[has], rows[local[csr.indices[slot]]] + csr.data[slot, None])
        nearest[np.arange(len(block)), block] = 0.0
        out[block] = nearest


def _child_rows(csr: sp.csr_matrix, out: np.ndarray, tasks: Sequence[_Task]) -> None:
    """:func:`_dijkstra_rows` in a forked child."""
    try:
        _dijkstra_rows(csr, out, tasks)
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group: the parent reports it
        raise SystemExit(1) from None


def full_distance_bytes(n_faces: int) -> int:
    """Bytes needed by the full-resolution method on ``n_faces`` faces.

    One (m, m) float32 matrix (distances, turned into affinities in place), one float64 block
    of Dijkstra rows, and O(m) per-face arrays (about 2 KiB per face covers the mesh, the graph
    and the NMF factors at k <= 20).
    """
    return 4 * n_faces * n_faces + (64 << 20) + 2048 * n_faces
