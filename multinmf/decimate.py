"""Decimation: simplify a triangle mesh to about a target face count with fast-simplification.

Short edges are welded and very large inputs clustered on a grid first, so that quadric
decimation neither stalls nor leaves uneven faces; see :func:`decimate`.
"""

from __future__ import annotations

from typing import Callable, Iterable, Iterator, Sequence

import fast_simplification
import numpy as np

from .mesh import BLOCK_FACES, blocks, for_each_block, row_hashes


def decimate(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Compact ``faces`` and decimate them to about ``target`` faces with fast-simplification.

    Quadric decimation stalls far above the target on meshes with near-coincident vertices: a
    collapse onto a point where a neighbour already sits makes a zero-normal triangle, which its
    flip test rejects (quadric decimation of a subdivided, piecewise planar mesh, for instance,
    stacks vertices on the intersections of the original planes). Its error thresholds are
    absolute, so it also stalls on large coordinates. So an input more than ``_CLUSTER_RATIO``
    times the target is first reduced to about ``_CLUSTER_FACES`` times the target by vertex
    clustering on a grid (:func:`_cluster_vertices`, which merges the short edges inside its cells
    too; an input ``_FINE_CELLS`` times larger still is merged cell by cell on a finer grid before,
    :func:`_merge_cells`); otherwise edges shorter than ``_WELD_FRACTION`` of the mean edge length
    are collapsed (degenerate and duplicate triangles dropped). The mesh is then moved and scaled to a fixed box
    (``_BOX_EXPONENT``), and decimation runs in up to ``_QEM_PASSES`` passes (each re-initialises
    the normals its flip test compares against), welding again between passes, until the face
    count is within ``_TOLERANCE`` of the target. Shapes no collapse can simplify (repeated
    triangles, fans around one edge) are reduced by :func:`_unstall`.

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
    faces = np.asarray(faces).reshape(-1, 3)
    return decimate_parts(vertices, faces, np.zeros(len(faces), dtype=np.int64), [target])[0]


def decimate_parts(vertices: np.ndarray, faces: np.ndarray, part: np.ndarray,
                   targets: Sequence[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`decimate` every part of a mesh to its own target, the large parts clustered in one pass.

    The parts more than ``_CLUSTER_RATIO`` times their targets are clustered together, on one grid
    sized for ``_CLUSTER_FACES`` times their summed targets (the cell suits every part whose
    target is in proportion to its area), straight from ``faces``: at ten million faces a pass
    over each part to compact, weld and cluster it costs several times the quadric decimation.

    Parameters
    ----------
    vertices : (n, 3) float array
    faces : (f, 3) int array
        Welded triangles indexing ``vertices``.
    part : (f,) int array
        The part of each face, in ``[0, len(targets))``.
    targets : sequence of int
        Face count sought for each part; parts with a target of 0 are left out.

    Returns
    -------
    list of (V, F)
        :func:`decimate`'s ``(V, F)`` of each part with a positive target, in part order.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    part = np.asarray(part, dtype=np.int64)
    return decimate_part_blocks(np.asarray(vertices, dtype=np.float64), lambda: iter([(faces, part)]), targets)


#: A source of faces read block by block: each call starts a new pass and yields ``(faces, part)``
#: blocks, ``(b, 3)`` int64 vertex indices and the ``(b,)`` part of each face, in a fixed order.
FaceBlocks = Callable[[], Iterable[tuple[np.ndarray, np.ndarray]]]


def decimate_part_blocks(vertices: np.ndarray, face_blocks: FaceBlocks,
                         targets: Sequence[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`decimate_parts` of faces read block by block, so that a mesh larger than memory (read
    from its file a block at a time) gives the proxy the whole mesh in memory would give.

    Only the faces that the fine cell merge keeps, and those of the parts it does not merge, are
    ever held together; the passes over ``face_blocks`` number three or four.

    Parameters
    ----------
    vertices : (n, 3) float array
        float32 or float64; no float64 copy is made.
    face_blocks : FaceBlocks
        The welded triangles and their parts (degenerate triangles are skipped).
    targets : sequence of int

    Returns
    -------
    list of (V, F)
        As :func:`decimate_parts`, float64 vertices.
    """
    targets = np.asarray(targets, dtype=np.int64)
    counts = np.zeros(len(targets), dtype=np.int64)
    for _, part in _proper_blocks(face_blocks):
        counts += np.bincount(part, minlength=len(targets))
    large = (targets > 0) & (counts > _CLUSTER_RATIO * targets)
    pieces = _clustered_pieces(vertices, face_blocks, targets, large, int(counts[large].sum())) if large.any() else {}
    left = np.array([p for p in np.flatnonzero(targets > 0) if p not in pieces], dtype=np.int64)
    if len(left):
        faces, part = _gather(face_blocks, np.isin(np.arange(len(targets)), left))
        order = np.argsort(part, kind="stable")
        starts = np.r_[0, np.cumsum(np.bincount(part, minlength=len(targets)))]
        for p in left:
            V, F = _compact(vertices, faces[order[starts[p]:starts[p + 1]]])
            V = np.asarray(V, dtype=np.float64)
            pieces[p] = (V, F) if len(F) <= targets[p] else _simplify(*_weld_short_edges(V, F), int(targets[p]))
    return [pieces[p] for p in np.flatnonzero(targets > 0)]


def _proper_blocks(face_blocks: FaceBlocks) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The blocks of ``face_blocks`` without their degenerate triangles (a vertex repeated)."""
    for faces, part in face_blocks():
        proper = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
        yield (faces, part) if proper.all() else (faces[proper], part[proper])


def _parts_blocks(face_blocks: FaceBlocks, chosen: np.ndarray) -> FaceBlocks:
    """``face_blocks`` reduced to the proper faces of the parts where ``chosen`` is true."""
    def reduced() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for faces, part in _proper_blocks(face_blocks):
            inside = chosen[part]
            yield (faces, part) if inside.all() else (faces[inside], part[inside])
    return reduced


def _gather(face_blocks: FaceBlocks, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The proper faces of the parts where ``chosen`` is true, and their parts, in memory."""
    pieces = list(_parts_blocks(face_blocks, chosen)())
    if len(pieces) == 1:
        return pieces[0]
    return (np.concatenate([f for f, _ in pieces] or [np.zeros((0, 3), np.int64)]),
            np.concatenate([p for _, p in pieces] or [np.zeros(0, np.int64)]))


def _clustered_pieces(vertices: np.ndarray, face_blocks: FaceBlocks, targets: np.ndarray, large: np.ndarray,
                      n_large: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The parts where ``large`` is true (``n_large`` proper faces), clustered on one grid, then each
    decimated: ``{part: (V, F)}``, without the parts that clustering folded below their targets."""
    large_blocks = _parts_blocks(face_blocks, large)
    n_faces = _CLUSTER_FACES * int(targets[large].sum())
    merged = None
    if n_large > _FINE_CELLS * n_faces:
        merged = _merge_cells(vertices, large_blocks, n_large, _FINE_CELLS * n_faces)
        if len(merged[1]) < n_faces:  # a surface folded far beyond its box can collapse to nothing
            merged = None
    if merged is None:
        faces, part = _gather(face_blocks, large)
        vertices = np.asarray(vertices, dtype=np.float64)
    else:
        vertices, faces, part = merged
    V, F, source = _cluster_vertices(vertices, faces, n_faces)
    part_of_face = part.take(source)
    pieces = {}
    for p in np.flatnonzero(large):
        V_part, F_part = _compact(V, F[part_of_face == p])
        if len(F_part) >= targets[p]:  # a surface folded far beyond its box can collapse to nothing
            pieces[p] = _simplify(V_part, F_part, int(targets[p]))
    return pieces


def _simplify(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """The quadric decimation passes of :func:`decimate` on a compact, welded mesh, in a fixed box."""
    V, F = vertices, faces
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
#: decimate: inputs over this many times the clustered face count are first merged cell by cell, on
#: a grid with this many times more cells, whether the vertices of a cell are connected or not (a
#: sort of the vertices in place of connected components over all the mesh edges, which cost
#: seconds at ten million faces); the sides of a part thinner than a fine cell (a quarter of a
#: clustering cell) can merge there.
_FINE_CELLS = 16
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
    V, F, _ = _merge_connected(vertices, faces, np.zeros(0, np.int64), np.zeros(0, np.int64))
    cells_across = np.sqrt(target)
    while len(F) > _STALLED * target and cells_across >= 1:
        h = float(np.ptp(V, axis=0).max()) / cells_across
        cell = np.floor((V - V.min(axis=0)) / h).astype(np.int64) if h > 0 else np.zeros_like(V, np.int64)
        _, first, same_cell = np.unique(cell, axis=0, return_index=True, return_inverse=True)
        V_clustered, F_clustered, _ = _merge_connected(V, F, np.arange(len(V)), first[same_cell.ravel()])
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
    return _merge_connected(vertices, faces, *_edge_ends(faces, short.reshape(-1, 3)))[:2]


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


def _cluster_vertices(vertices: np.ndarray, faces: np.ndarray,
                      n_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering on a grid sized for about ``n_faces`` faces: ``(V, F, source)``, ``source``
    the index in ``faces`` of each face of ``F``.

    A cell's vertices merge when they are connected by edges inside the cell, so two sheets that
    pass through one cell (the sides of a thin part) stay apart. About three faces per cell of
    area ``h^2`` come out (a surface crosses more cells than its area suggests, and each cluster
    vertex has about two faces).
    """
    cell_id = _grid_cells(vertices, faces, n_faces)
    if cell_id is None:
        return vertices, faces, np.arange(len(faces))
    inside = np.empty(faces.shape, dtype=bool)  # inside[f, c]: the edge from corner c to corner c + 1

    def fill(block: slice) -> None:
        corner_cell = cell_id.take(faces[block])
        inside[block] = corner_cell == _next_corners(corner_cell)

    for_each_block(len(faces), fill)
    inside[:, 2] &= ~(inside[:, 0] & inside[:, 1])  # two edges already join a face's corners in one cell
    return _merge_connected(vertices, faces, *_edge_ends(faces, inside))


def _grid_cells(vertices: np.ndarray, faces: np.ndarray, n_faces: int) -> np.ndarray | None:
    """(n,) int64 cell of each vertex on a grid sized for about ``n_faces`` faces of the surface
    ``faces`` (cells of area ``h^2`` hold about three faces: see :func:`_cluster_vertices`), or
    None when the faces have no area."""
    return _cells_of_sample(vertices, faces[::_sample_stride(len(faces))], len(faces), n_faces)


def _sample_stride(n_faces: int) -> int:
    """Every how many faces one is sampled for the area of :func:`_grid_cells` (a regular sample
    of 100,000 faces gives plenty for a cell size)."""
    return max(1, n_faces // 100_000)


def _cells_of_sample(vertices: np.ndarray, sample: np.ndarray, n_total: int, n_faces: int) -> np.ndarray | None:
    """:func:`_grid_cells` with the area of a surface of ``n_total`` faces estimated from ``sample``."""
    if n_total == 0:
        return None
    a, b, c = (np.asarray(vertices[sample[:, i]], dtype=np.float64) for i in range(3))
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.sqrt(np.einsum("ij,ij->i", cross, cross)).sum() * (n_total / len(sample))
    h = np.sqrt(3.0 * area / max(n_faces, 1))
    if not h > 0:
        return None
    low = [float(np.min(vertices[:, k])) for k in range(3)]
    dims = [int(np.floor((float(np.max(vertices[:, k])) - low[k]) / h)) + 1 for k in range(3)]
    cell_id = np.empty(len(vertices), dtype=np.int64)
    for chunk in _vertex_chunks(len(vertices)):  # cell_id = (cell_0 * dims_1 + cell_1) * dims_2 + cell_2
        ids = cell_id[chunk]
        ids[:] = 0
        for k in range(3):
            cell = np.asarray(vertices[chunk, k], dtype=np.float64) - low[k]
            cell /= h
            ids *= dims[k]
            ids += np.floor(cell, out=cell).astype(np.int64)
    return cell_id


def _vertex_chunks(n: int) -> Iterator[slice]:
    """Slices of ``_VERTEX_CHUNK`` over ``range(n)``: per-vertex passes without (n,) temporaries."""
    return (slice(start, min(start + _VERTEX_CHUNK, n)) for start in range(0, n, _VERTEX_CHUNK))


#: Vertices per chunk of the per-vertex passes of :func:`_merge_cells`.
_VERTEX_CHUNK = 1 << 20


def _dense_in_place(keys: np.ndarray) -> int:
    """Replace every key by its rank among the distinct keys (``np.unique``'s inverse) a chunk at a
    time, without its (n,) sort; returns the number of distinct keys."""
    distinct = np.unique(np.concatenate([np.unique(keys[chunk]) for chunk in _vertex_chunks(len(keys))]))
    for chunk in _vertex_chunks(len(keys)):
        keys[chunk] = np.searchsorted(distinct, keys[chunk])
    return len(distinct)


def _merge_cells(vertices: np.ndarray, face_blocks: FaceBlocks, n_total: int,
                 n_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge the vertices of each part in each cell of a grid sized for about ``n_faces`` faces,
    connected or not: ``(V, F, part)``, ``part`` that of each face of ``F`` (a vertex that two parts
    share goes with one of them). ``face_blocks`` holds ``n_total`` proper faces."""
    stride = _sample_stride(n_total)
    vertex_part = np.zeros(len(vertices), dtype=np.int32 if len(vertices) < 2**31 else np.int64)
    sample, seen, top_part = [], 0, 0
    for faces, part in face_blocks():
        sample.append(faces[(stride - seen) % stride::stride].copy())  # a view would keep the whole block
        seen += len(faces)
        vertex_part[faces] = part[:, None]
        top_part = max(top_part, int(part.max(initial=0)))
    cell_id = _cells_of_sample(vertices, np.concatenate(sample), n_total, n_faces)
    if cell_id is None:
        return vertices[:0], np.zeros((0, 3), np.int64), np.zeros(0, np.int64)  # no area: nothing merged
    cell_id *= top_part + 1
    cell_id += vertex_part
    del vertex_part
    n_cells = _dense_in_place(cell_id)
    return _merge_tagged(vertices, n_cells, cell_id, face_blocks())


def _merge_connected(vertices: np.ndarray, faces: np.ndarray, a: np.ndarray,
                     b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge the vertices joined by the edges ``(a, b)`` into their means: ``(V, F, kept)``, ``kept``
    the index in ``faces`` of each face of ``F``.

    Degenerate triangles are dropped; triangles left on the same three vertices are kept once,
    except that a pair of opposite orientations (a flat fin) goes altogether.
    """
    return _merge_groups(vertices, faces, *_joined_groups(len(vertices), a, b))


def _merge_groups(vertices: np.ndarray, faces: np.ndarray, n_groups: int,
                  group: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge the vertices of each of ``n_groups`` groups (``group``: (n,) the group of each vertex)
    into their means, and the faces as :func:`_merge_connected` does."""
    tagged = ((faces[block], np.arange(block.start, block.stop)) for block in blocks(len(faces)))
    return _merge_tagged(vertices, n_groups, group, tagged)


def _merge_tagged(vertices: np.ndarray, n_groups: int, group: np.ndarray,
                  face_blocks: Iterable[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_merge_groups` of faces given in blocks ``(faces, tag)``: ``(V, F, tag)``, the tag of
    the face each face of ``F`` comes from (its index, or its part)."""
    count = np.bincount(group, minlength=n_groups)
    V = np.stack([np.bincount(group, vertices[:, k], n_groups) for k in range(3)], axis=1) / count[:, None]
    kept, F = [], []
    for faces, tag in face_blocks:
        for block in blocks(len(faces)):  # most faces of a fine mesh fold: a block at a time, no (f, 3) copy
            block_F = group.take(faces[block])
            proper = np.flatnonzero((block_F[:, 0] != block_F[:, 1]) & (block_F[:, 1] != block_F[:, 2])
                                    & (block_F[:, 2] != block_F[:, 0]))
            kept.append(tag[block][proper])
            F.append(block_F[proper])
    kept, F = np.concatenate(kept or [np.zeros(0, np.int64)]), np.concatenate(F or [np.zeros((0, 3), np.int64)])
    if not _may_repeat(F):
        return *_compact(V, F), kept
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
    first = np.sort(sort[candidate[np.unique(same[candidate], return_index=True)[1]]])
    return *_compact(V, F[first]), kept[first]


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
