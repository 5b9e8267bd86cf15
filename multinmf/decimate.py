"""Decimation: simplify a triangle mesh to about a target face count with fast-simplification.

Short edges are welded and very large inputs clustered on a grid first, so that quadric
decimation neither stalls nor leaves uneven faces; see :func:`decimate`.
"""

from __future__ import annotations

import fast_simplification
import numpy as np

from .mesh import BLOCK_FACES, blocks, row_hashes


def decimate(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Compact ``faces`` and decimate them to about ``target`` faces with fast-simplification.

    Quadric decimation stalls far above the target on meshes with near-coincident vertices: a
    collapse onto a point where a neighbour already sits makes a zero-normal triangle, which its
    flip test rejects (quadric decimation of a subdivided, piecewise planar mesh, for instance,
    stacks vertices on the intersections of the original planes). Its error thresholds are
    absolute, so it also stalls on large coordinates. So, before decimating, edges shorter than
    ``_WELD_FRACTION`` of the mean edge length are collapsed (degenerate and duplicate triangles
    dropped), an input more than ``_CLUSTER_RATIO`` times the target is reduced to about
    ``_CLUSTER_FACES`` times the target by vertex clustering on a grid (:func:`_cluster_vertices`),
    and the mesh is moved and scaled to a fixed box (``_BOX_EXPONENT``); decimation then runs in up to
    ``_QEM_PASSES`` passes (each re-initialises the normals its flip test compares against),
    welding again between passes, until the face count is within ``_TOLERANCE`` of the target.
    Shapes no collapse can simplify (repeated triangles, fans around one edge) are reduced by
    :func:`_unstall`.

    Parameters
    ----------
    vertices : (n, 3) float array
    faces : (f, 3) int array
        Triangles indexing ``vertices`` (welded, so that the surface is connected); degenerate
        triangles are dropped.
    target : int
        Face count sought; a smaller input is only compacted.

    Returns
    -------
    V : (n', 3) float64 array
    F : (f', 3) int64 array
        At most about ``_TOLERANCE * target`` faces, unless the surface cannot be simplified
        further without turning triangles over.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    proper = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    if not proper.all():
        faces = faces[proper]
    V, F = _compact(np.asarray(vertices, dtype=np.float64), faces)
    if len(F) <= target:
        return V, F
    V, F = _weld_short_edges(V, F)
    if len(F) > _CLUSTER_RATIO * target:
        V_clustered, F_clustered = _cluster_vertices(V, F, _CLUSTER_FACES * target)
        if len(F_clustered) >= target:  # a surface folded far beyond its box can collapse to nothing
            V, F = V_clustered, F_clustered
    origin, exponent = V.min(axis=0), _box_exponent(V)
    V = np.ldexp(V - origin, exponent)
    for _ in range(_QEM_PASSES):
        if len(F) <= _TOLERANCE * target:
            break
        V_small, F_small = fast_simplification.simplify(V, F.astype(np.int32), target_count=target)
        if len(F_small) == 0 or len(F_small) >= len(F):
            break
        V, F = _weld_short_edges(np.asarray(V_small, dtype=np.float64), np.asarray(F_small, dtype=np.int64))
    if len(F) > _STALLED * target:
        V, F = _unstall(V, F, target)
    return np.ldexp(V, -exponent) + origin, F


def _box_exponent(vertices: np.ndarray) -> int:
    """The power of two that makes the widest side of the bounding box ``2**(_BOX_EXPONENT - 1)``
    to ``2**_BOX_EXPONENT`` wide (0 for a point)."""
    size = float(np.ptp(vertices, axis=0).max())
    return _BOX_EXPONENT - int(np.frexp(size)[1]) if size > 0 else 0


#: decimate: edges shorter than this fraction of the mean edge length are collapsed first.
_WELD_FRACTION = 1e-2
#: decimate: inputs over this many times the target are clustered on a grid first (quadric
#: decimation alone leaves long thin triangles on flat parts and crowds faces on curved ones;
#: the proxy's faces are the NMF's samples, so uneven faces bias the segmentation) ...
_CLUSTER_RATIO = 8
#: ... down to about this many times the target.
_CLUSTER_FACES = 4
#: decimate: a result over this many times the target has stalled (repeated triangles, fans
#: of triangles around one edge: shapes no collapse can simplify); see :func:`_unstall`.
_STALLED = 2
#: decimate: quadric decimation runs on a copy moved to the origin and scaled by a power of two
#: to a box 4 to 8 wide: fast-simplification's error thresholds are absolute (1e-9 (iteration +
#: 3)^7), so a fixed box gives the same proxy at any scale (exactly, for scales that are powers of
#: two), and very large coordinates no longer stop its collapses early.
_BOX_EXPONENT = 3
#: decimate: at most this many quadric decimation passes ...
_QEM_PASSES = 4
#: ... stopping once the face count is within this factor of the target.
_TOLERANCE = 1.1


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep only the vertices that ``faces`` use, renumbered in their original order."""
    if len(faces) == 0:
        return vertices[:0], faces.reshape(0, 3)
    if 8 * faces.size < len(vertices):
        used, compact = np.unique(faces, return_inverse=True)
        return vertices[used], compact.reshape(-1, 3)
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    new_id = np.cumsum(used) - 1
    return vertices[used], new_id[faces]


def _unstall(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a mesh that quadric decimation could not: drop repeated triangles, then merge all
    the vertices of each cell of a grid a fraction of its box wide (connected or not, unlike
    :func:`_cluster_vertices`), coarser each time, while the result is over the target and not
    empty."""
    V, F = _merge_connected(vertices, faces, np.zeros(0, np.int64), np.zeros(0, np.int64))
    cells_across = np.sqrt(target)
    while len(F) > _STALLED * target and cells_across >= 1:
        h = float(np.ptp(V, axis=0).max()) / cells_across
        cell = np.floor((V - V.min(axis=0)) / h).astype(np.int64) if h > 0 else np.zeros_like(V, np.int64)
        _, first, same_cell = np.unique(cell, axis=0, return_index=True, return_inverse=True)
        V_clustered, F_clustered = _merge_connected(V, F, np.arange(len(V)), first[same_cell.ravel()])
        if len(F_clustered) == 0:
            break
        V, F = V_clustered, F_clustered
        cells_across /= 2
    return V, F


def _weld_short_edges(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Collapse edges shorter than ``_WELD_FRACTION`` of the mean edge length into their means."""
    if len(faces) == 0:
        return vertices, faces
    columns = [np.ascontiguousarray(vertices[:, k]) for k in range(3)]  # (n,) gathers beat (n, 3) ones
    length = np.empty(3 * len(faces))
    d = np.empty((min(len(faces), BLOCK_FACES), 3, 3))  # d[f, c] = corner c - corner c + 1 of face f
    for block in blocks(len(faces)):
        n = block.stop - block.start
        for k, x in enumerate(columns):
            corners = [x.take(faces[block, c]) for c in range(3)]
            for c in range(3):
                np.subtract(corners[c], corners[(c + 1) % 3], out=d[:n, c, k])
        length[3 * block.start:3 * block.stop] = np.einsum("ij,ij->i", d[:n].reshape(-1, 3), d[:n].reshape(-1, 3))
    np.sqrt(length, out=length)
    short = length < _WELD_FRACTION * length.mean()
    if not short.any():
        return vertices, faces
    return _merge_connected(vertices, faces, *_edge_ends(faces, short.reshape(-1, 3)))


def _edge_ends(faces: np.ndarray, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two vertices of the edges where the (f, 3) bool ``chosen`` is true, ``chosen[f, c]``
    naming the edge from corner ``c`` of face ``f`` to corner ``c + 1`` (grouped by corner)."""
    index_type = np.int32 if len(faces) == 0 or faces.max() < 2**31 else np.int64
    corners = [np.ascontiguousarray(faces[:, c], dtype=index_type) for c in range(3)]
    masks = [np.ascontiguousarray(chosen[:, c]) for c in range(3)]
    bounds = np.cumsum([0] + [int(np.count_nonzero(mask)) for mask in masks])
    a, b = np.empty(bounds[-1], dtype=index_type), np.empty(bounds[-1], dtype=index_type)
    for c, mask in enumerate(masks):
        a[bounds[c]:bounds[c + 1]] = corners[c][mask]
        b[bounds[c]:bounds[c + 1]] = corners[(c + 1) % 3][mask]
    return a, b


def _next_corners(faces: np.ndarray) -> np.ndarray:
    """(f, 3) array of each face's corners 1, 2, 0: ``faces[:, [1, 2, 0]]`` without its slow gather."""
    rolled = np.empty(faces.shape, dtype=faces.dtype)
    rolled[:, :2], rolled[:, 2] = faces[:, 1:], faces[:, 0]
    return rolled


def _cluster_vertices(vertices: np.ndarray, faces: np.ndarray, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a grid sized for about ``n_faces`` faces.

    A cell's vertices merge when they are connected by edges inside the cell, so two sheets that
    pass through one cell (the sides of a thin part) stay apart. About three faces per cell of
    area ``h^2`` come out (a surface crosses more cells than its area suggests, and each cluster
    vertex has about two faces).
    """
    stride = max(1, len(faces) // 100_000)  # the area of a regular sample is plenty for a cell size
    sample = faces[::stride]
    a, b, c = (vertices[sample[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.sqrt(np.einsum("ij,ij->i", cross, cross)).sum() * (len(faces) / len(sample))
    h = np.sqrt(3.0 * area / max(n_faces, 1))
    if not h > 0:
        return vertices, faces
    cell = vertices - vertices.min(axis=0)
    cell /= h
    cell = np.floor(cell, out=cell).astype(np.int64)
    dims = cell.max(axis=0) + 1
    cell_id = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    inside = np.empty(faces.shape, dtype=bool)  # inside[f, c]: the edge from corner c to corner c + 1
    for block in blocks(len(faces)):
        corner_cell = cell_id.take(faces[block])
        inside[block] = corner_cell == _next_corners(corner_cell)
    inside[:, 2] &= ~(inside[:, 0] & inside[:, 1])  # two edges already join a face's corners in one cell
    return _merge_connected(vertices, faces, *_edge_ends(faces, inside))


def _merge_connected(vertices: np.ndarray, faces: np.ndarray, a: np.ndarray,
                     b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge the vertices joined by the edges ``(a, b)`` into their means.

    Degenerate triangles are dropped; triangles left on the same three vertices are kept once,
    except that a pair of opposite orientations (a flat fin) goes altogether.
    """
    n_groups, group = _joined_groups(len(vertices), a, b)
    count = np.bincount(group, minlength=n_groups)
    V = np.stack([np.bincount(group, vertices[:, k], n_groups) for k in range(3)], axis=1) / count[:, None]
    F = group.take(faces)
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
    if not _may_repeat(F):
        return _compact(V, F)
    order = np.argsort(F, axis=1)
    key = np.take_along_axis(F, order, axis=1)
    # +1 when the sorted corners are a rotation of the triangle's own order, -1 otherwise
    parity = np.where((order[:, 1] - order[:, 0]) % 3 == 1, 1, -1)
    sort = np.lexsort(key.T[::-1])
    ordered = key[sort]
    starts = np.ones(len(F), dtype=bool)
    starts[1:] = np.any(ordered[1:] != ordered[:-1], axis=1)
    same = np.cumsum(starts) - 1
    net = np.bincount(same, weights=parity[sort])
    candidate = np.flatnonzero(parity[sort] == np.sign(net)[same])  # majority orientation
    first = candidate[np.unique(same[candidate], return_index=True)[1]]
    return _compact(V, F[np.sort(sort[first])])


def _joined_groups(n: int, a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of ``n`` vertices joined by the edges ``(a, b)``: ``(count, (n,) labels)``,
    numbered in the order of their lowest vertex.

    The edges are packed ``(min, max)`` into int64s and sorted, which groups them by row and drops
    repeats (each interior mesh edge comes twice) without scipy's duplicate summation.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    shift = max(n - 1, 1).bit_length()
    packed = np.minimum(a, b).astype(np.int64, copy=False)
    packed <<= shift
    packed |= np.maximum(a, b)
    packed.sort()
    packed = packed[np.r_[True, packed[1:] != packed[:-1]]] if len(packed) else packed
    index_type = np.int32 if n < 2**31 else np.int64
    indptr = np.zeros(n + 1, dtype=index_type)
    np.cumsum(np.bincount(packed >> shift, minlength=n), out=indptr[1:])
    packed &= (1 << shift) - 1
    graph = csr_matrix((np.ones(len(packed)), packed.astype(index_type), indptr), shape=(n, n))
    return connected_components(graph, directed=False)


def _may_repeat(faces: np.ndarray) -> bool:
    """False when no two triangles have the same three vertices (True may be a hash collision)."""
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    low, high = np.minimum(a, b), np.maximum(a, b)
    corners = [np.minimum(low, c), np.maximum(low, np.minimum(high, c)), np.maximum(high, c)]  # in order
    key = np.sort(row_hashes(corners))
    return bool(np.any(key[1:] == key[:-1]))
