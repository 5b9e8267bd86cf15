"""All-pairs geodesic distances over the dual graph (the dense method's Dijkstra), on every core."""

from __future__ import annotations

import mmap
import multiprocessing
import os
import sys
import threading
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from .graph import DualGraph

#: Fewest Dijkstra sources shared out among processes (fewer take a fraction of a second on one
#: core; the refinement's patches stay in one process), and fewest worth a process (fork: ~10 ms).
PARALLEL_MIN_FACES, _MIN_ROWS_PER_PROCESS = 1000, 500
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

    Rows are computed by Dijkstra in float64 blocks of about ``block_bytes`` in all and stored as
    float32. scipy's Dijkstra holds the GIL, so the rows are shared out among forked processes
    writing into the result in shared memory; a row is the same computation in any of them.

    With ``exact=False`` Dijkstra runs only from the faces outside an independent set
    (:func:`independent_faces`, about 38 % of the faces of a triangle mesh): each face ``t`` of
    the set has the rows of all its neighbours ``n``, so its row is ``min_n w_tn + d(n, .)``.
    Those rows are the same up to float32 rounding (about one entry in ten is one unit in the
    last place away), for the multiresolution proxy; the full-resolution labels are kept to the bit.

    Parameters
    ----------
    graph : DualGraph
    weights : (e,) float array
        Local distance of each pair.
    block_bytes : int
        Size of the float64 blocks of rows of all processes together.
    workers : int, optional
        Processes computing rows (the calling one included); default :func:`distance_workers`.
    exact : bool
        Dijkstra from every face (True), or from the faces outside an independent set.
    progress : callable, optional
        Called with the number of rows finished after each block.

    Returns
    -------
    (m, m) float32 array
        Symmetric; ``inf`` between faces in different components.
    """
    m = graph.n_faces
    csr = graph.adjacency(weights)
    filled = np.zeros(m, dtype=bool) if exact else independent_faces(graph)
    sources = np.flatnonzero(~filled)
    workers = max(1, min(distance_workers(len(sources)) if workers is None else workers, len(sources)))
    if workers > 1:  # anonymous shared memory, written by the forked children too
        out = np.frombuffer(mmap.mmap(-1, 4 * m * m), dtype=np.float32).reshape(m, m)
    else:
        out = np.empty((m, m), dtype=np.float32)
    bounds = np.linspace(0, len(sources), workers + 1).round().astype(int)
    rows = max(1, block_bytes // (8 * m * workers))
    shares = np.split(sources, bounds[1:-1])
    children = [_start_child(csr, out, share, rows) for share in shares[1:]]
    try:
        _dijkstra_rows(csr, out, shares[0], rows, progress)
    except BaseException:  # interrupted: the children hold nothing but their rows
        for child in filter(None, children):
            child.kill()
        raise
    finally:
        for child in filter(None, children):
            child.join()
    for child, share in zip(children, shares[1:]):
        if child is None or child.exitcode != 0:  # no process could be had, or it died: the rows are done here
            _dijkstra_rows(csr, out, share, rows, progress)
        elif progress is not None:
            progress(len(share))
    _rows_from_neighbours(csr, out, np.flatnonzero(filled), progress)
    return out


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
    ``_MIN_ROWS_PER_PROCESS`` rows each; one on small graphs, outside Linux (fork is unsafe with
    macOS system libraries, absent on Windows), off the main thread (other threads may hold locks
    that a forked child would never see released) and in daemon processes (Dask workers)."""
    if n_faces < PARALLEL_MIN_FACES or not sys.platform.startswith("linux"):
        return 1
    if threading.current_thread() is not threading.main_thread() or multiprocessing.current_process().daemon:
        return 1
    return max(1, min(len(os.sched_getaffinity(0)), n_faces // _MIN_ROWS_PER_PROCESS))


def _dijkstra_rows(csr: sp.csr_matrix, out: np.ndarray, sources: np.ndarray, rows: int,
                   progress: Callable[[int], None] | None = None) -> None:
    """Fill the rows ``sources`` of ``out`` with Dijkstra distances, ``rows`` at a time."""
    for first in range(0, len(sources), rows):
        block = sources[first:first + rows]
        # symmetric adjacency: directed=True, or scipy would build the transpose for every block
        out[block] = dijkstra(csr, directed=True, indices=block)
        if progress is not None:
            progress(len(block))


def _start_child(csr: sp.csr_matrix, out: np.ndarray, sources: np.ndarray,
                 rows: int) -> multiprocessing.process.BaseProcess | None:
    """A forked process computing the rows ``sources`` of ``out``, or None when fork fails (short of
    memory or of processes)."""
    child = multiprocessing.get_context("fork").Process(target=_child_rows, args=(csr, out, sources, rows))
    child.daemon = True
    try:
        child.start()
    except OSError:
        return None
    return child


def _child_rows(csr: sp.csr_matrix, out: np.ndarray, sources: np.ndarray, rows: int) -> None:
    """:func:`_dijkstra_rows` in a forked child."""
    try:
        _dijkstra_rows(csr, out, sources, rows)
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group: the parent reports it
        raise SystemExit(1) from None


def full_distance_bytes(n_faces: int) -> int:
    """Bytes needed by the full-resolution method on ``n_faces`` faces.

    One (m, m) float32 matrix (distances, turned into affinities in place), one float64 block
    of Dijkstra rows, and O(m) per-face arrays (about 2 KiB per face covers the mesh, the graph
    and the NMF factors at k <= 20).
    """
    return 4 * n_faces * n_faces + (64 << 20) + 2048 * n_faces
