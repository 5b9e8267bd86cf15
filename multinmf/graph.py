"""Dual graph of the faces and the local face distance.

The local distance between two faces that share an edge mixes a geodesic and an angular term
(Katz & Tal 2003; Liu & Zhang 2004)::

    d_ij = delta * geod_ij / mean(geod) + (1 - delta) * ang_ij / mean(ang) + thickness * sdf_ij / mean(sdf)
    geod_ij = |c_i - m_e| + |m_e - c_j|      (centroid -> shared-edge midpoint -> centroid)
    ang_ij  = eta_ij * theta_ij              eta = 1 on concave edges, ``eta`` on convex ones
    sdf_ij  = |log SDF_i - log SDF_j|        the change of thickness (shape diameter function)

``theta_ij`` is the dihedral angle between the face normals (``angular="angle"``, the default).
Katz & Tal's ``1 - cos theta_ij`` (``angular="cosine"``, the paper's choice) is about
``theta^2 / 2``: refining a smoothly curved surface n times divides it by about n^2 per edge, so
the summed bend along a path fades with the resolution while sharp creases keep their weight,
and the same shape gets different distances at different face counts. The angle sums to the
total turning of the path whatever the triangulation.

The thickness term (Shapira, Shamir & Cohen-Or 2008's volumetric cue) lengthens the paths across
a change of the volume's thickness (a neck, a wrist, a fin's root) that no crease marks;
:mod:`multinmf.sdf` computes it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .forks import thread_map, usable_cpus
from .mesh import Mesh, for_each_block
from .sdf import shape_diameter
from .validation import check_choice

#: Local distances are floored at this fraction of their mean: scipy's graph routines treat a
#: zero weight as a missing edge.
_MIN_RELATIVE_DISTANCE = 1e-6
#: Angular terms of the local distance (see the module docstring).
ANGULAR_TERMS = ("angle", "cosine")
#: Default geodesic weight ``delta`` and convex-edge weight ``eta`` of the local distance (the
#: pipeline's defaults, :class:`multinmf.params.Params`).
DELTA = 0.03
ETA = 0.15
#: Weight of the thickness-change term (shape diameter function) of the local distance in the
#: multires pipeline, chosen on the benchmark's choice half (experiments/README.md, "The thickness
#: term"); ``--resolution full`` keeps the paper's local distance (weight 0).
THICKNESS = 1.0
#: Edges whose faces' normals differ by more than this many degrees are sharp creases (crease
#: snapping in :mod:`multinmf.labels`, the crease figure of :mod:`multinmf.metrics`); a fillet
#: turning the surface by more within a proxy edge is a soft crease (:func:`multinmf.labels.loose_patches`).
CREASE_ANGLE = 30.0


@dataclass(frozen=True, eq=False)
class DualGraph:
    """Faces as nodes, one edge per pair of faces sharing a mesh edge.

    Attributes
    ----------
    pairs : (e, 2) int64 array
        Face pairs ``i < j``, each pair once (duplicate faces sharing several edges give one pair),
        sorted by ``(i, j)``.
    edge_vertices : (e, 2) int64 array
        The (welded) vertex ids of the shared mesh edge of each pair.
    n_faces : int
    """

    pairs: np.ndarray
    edge_vertices: np.ndarray
    n_faces: int

    def components(self, within: np.ndarray | None = None) -> tuple[int, np.ndarray]:
        """Connected components over every pair, or over the pairs where ``within`` ((e,) bool) is
        True: ``(count, (m,) int labels)``, numbered in the order of their lowest face."""
        m = self.n_faces
        pairs = self.pairs if within is None else self.pairs[within]
        index_type = np.int32 if m < 2**31 else np.int64
        indptr = np.zeros(m + 1, dtype=index_type)
        np.cumsum(np.bincount(pairs[:, 0], minlength=m), out=indptr[1:])
        # each pair once, as (i, j): the pairs are sorted by i already, and undirected components
        # need no symmetric pattern
        upper = sp.csr_matrix((np.ones(len(pairs)), pairs[:, 1].astype(index_type), indptr), shape=(m, m))
        return connected_components(upper, directed=False)

    def adjacency(self, weights: np.ndarray | None = None) -> sp.csr_matrix:
        """Symmetric (m, m) sparse matrix with ``weights`` (default 1) on the pairs.

        The sparsity pattern is computed once per graph; each call only gathers the weights.
        """
        indptr, indices, entry_pair = self._csr_pattern
        if weights is None:
            data = np.ones(len(indices))
        else:
            data = np.asarray(weights, dtype=np.float64)[entry_pair]
        m = self.n_faces
        # copies: callers may edit the matrix in place (e.g. eliminate_zeros)
        return sp.csr_matrix((data, indices.copy(), indptr.copy()), shape=(m, m))

    @cached_property
    def _csr_pattern(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(indptr, indices, entry_pair)`` of the symmetric pattern, rows sorted by column.

        Every pair ``(i, j)`` appears as entries ``(i, j)`` and ``(j, i)``; ``entry_pair`` is
        the pair index of each stored entry.
        """
        m, e = self.n_faces, len(self.pairs)
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        index_type = np.int32 if m < 2**31 else np.int64
        # the pairs are sorted by (i, j), so row r holds the pairs (i, r) in the order of i, then
        # the pairs (r, j) in pair order; only the first part needs a sort (by j, stable)
        below = sorted_with_order(j, m)[1]
        count_below, count_above = np.bincount(j, minlength=m), np.bincount(i, minlength=m)
        indptr = np.zeros(m + 1, dtype=index_type)
        np.cumsum(count_below + count_above, out=indptr[1:])
        indices, entry_pair = np.empty(2 * e, dtype=index_type), np.empty(2 * e, dtype=np.int64)
        above_at = np.arange(e) + np.cumsum(count_below).take(i)
        indices[above_at], entry_pair[above_at] = j, np.arange(e)
        below_at = np.arange(e) + (np.cumsum(count_above) - count_above).take(j.take(below))
        indices[below_at], entry_pair[below_at] = i.take(below), below
        return indptr, indices, entry_pair


#: :func:`sorted_with_order` splits the keys into at most 2 ** this many buckets (more: an argsort).
_MAX_BUCKET_BITS = 12


def sorted_with_order(keys: np.ndarray, n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """``(keys[order], order)`` with ``keys[order]`` sorted and equal keys in index order, for
    non-negative int64 ``keys`` below ``n_keys``.

    NumPy sorts values several times faster than it argsorts them (32M int64 keys: 0.43 s against
    5.1 s), so ``(key, index)`` pairs are sorted packed in one int64. When a key and an index do not
    fit in 63 bits together, the keys are first split by their top bits (a radix sort of small
    integers, stable) and each bucket is sorted packed on its keys' lower bits. Both steps share
    the work among the usable CPUs in threads (NumPy's sorts release the GIL): the first by parts
    of the keys, the second by runs of buckets of about equal size.
    """
    keys = np.asarray(keys, dtype=np.int64)
    n = len(keys)
    index_bits = max(n - 1, 0).bit_length()
    key_bits = max(n_keys - 1, 0).bit_length()
    bucket_bits = max(key_bits + index_bits - 63, 0)
    if bucket_bits > _MAX_BUCKET_BITS:
        order = np.argsort(keys, kind="stable")
        return keys.take(order), order
    index_mask = (1 << index_bits) - 1
    if bucket_bits == 0:
        packed = keys << index_bits
        packed |= np.arange(n)
        packed.sort()
        return packed >> index_bits, packed & index_mask
    low_bits = key_bits - bucket_bits
    n_buckets = 1 << bucket_bits

    def bucketed(part: slice) -> tuple[np.ndarray, np.ndarray]:
        """The indices of a part of the keys in the order of their buckets, and the bounds of each
        bucket's run among them."""
        bucket = (keys[part] >> low_bits).astype(np.uint16)
        order = np.argsort(bucket, kind="stable")
        order += part.start
        bounds = np.zeros(n_buckets + 1, dtype=np.int64)
        np.cumsum(np.bincount(bucket, minlength=n_buckets), out=bounds[1:])
        return order, bounds

    step = -(-n // usable_cpus())
    parts = [slice(first, first + step) for first in range(0, n, step)]
    by_part = thread_map(bucketed, parts)
    bounds = np.sum([part_bounds for _, part_bounds in by_part], axis=0)
    sorted_keys, order = np.empty_like(keys), np.empty(n, dtype=np.int64)

    def sort_buckets(buckets: np.ndarray) -> None:
        for b in buckets:
            index = np.concatenate([part_order[bounds_of[b]:bounds_of[b + 1]] for part_order, bounds_of in by_part])
            packed = keys.take(index)
            packed &= (1 << low_bits) - 1
            packed <<= index_bits
            packed |= index
            packed.sort()
            np.bitwise_and(packed, index_mask, out=order[bounds[b]:bounds[b + 1]])
            packed >>= index_bits
            np.bitwise_or(packed, int(b) << low_bits, out=sorted_keys[bounds[b]:bounds[b + 1]])

    filled = np.flatnonzero(np.diff(bounds))
    shares = np.searchsorted(bounds[filled], np.arange(1, len(parts)) * n / len(parts))
    thread_map(sort_buckets, np.split(filled, shares))
    return sorted_keys, order


def dual_graph(mesh: Mesh) -> DualGraph:
    """Build the dual graph of ``mesh``.

    Faces are adjacent when they share an edge of the welded mesh. The faces around an edge shared
    by three or more faces (non-manifold) are linked in a ring, in their angular order around the
    edge: each to its two neighbours, so that a fan of ``s`` faces gives ``s`` pairs, not
    ``s (s - 1) / 2`` (three faces are all linked either way). Boundary edges connect nothing.

    Returns
    -------
    DualGraph
        Pairs sorted by ``(i, j)``.
    """
    F = mesh.welded_faces
    m = len(F)
    lo, hi, n_vertices = _half_edges(F)
    vertex_bits = max(n_vertices - 1, 1).bit_length()
    key = lo.astype(np.int64)  # the edge (lo, hi) packed as lo << vertex_bits | hi: sorts as (lo, hi)
    key <<= vertex_bits
    key |= hi
    keep = lo != hi  # an edge of a degenerate face joining a vertex to itself
    del lo, hi
    if keep.all():
        key, order = sorted_with_order(key, 1 << 2 * vertex_bits)
    else:
        kept = np.flatnonzero(keep)
        key, order = sorted_with_order(key[kept], 1 << 2 * vertex_bits)
        order = kept.take(order)
    if len(order) == 0:
        return DualGraph(np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64), m)
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    sizes = np.diff(np.r_[starts, len(order)])

    first, second, corner, shared, group_sizes = [], [], [], [], []
    for size in np.flatnonzero(np.bincount(sizes)[2:]) + 2:
        group_starts = starts[sizes == size]
        if size == 2:  # the manifold case
            shared.append(key.take(group_starts))
            a = order.take(group_starts)  # half-edge 3 f + c: corner c of face f
            group_starts += 1
            b = order.take(group_starts)
            low = np.minimum(a, b)  # the half-edge of the lower face
            np.maximum(a, b, out=b)
            b //= 3
            a = low // 3
            low -= 3 * a
            first.append(a)
            second.append(b)
            corner.append(low)
        else:
            members = order[group_starts[:, None] + np.arange(size)] // 3
            edge = _unpack(key.take(group_starts), vertex_bits)
            ring = _fan_ring(mesh.normalized.vertices, F, edge, members)
            low = np.minimum(ring, np.roll(ring, -1, axis=1))
            first.append(low.ravel())
            second.append(np.maximum(ring, np.roll(ring, -1, axis=1)).ravel())
            corner.append(_edge_corner(F, low, edge).ravel())
            shared.append(np.repeat(key.take(group_starts), size))
        group_sizes.append((size, len(first[-1])))
    del key, order, starts, sizes
    if not first:
        return DualGraph(np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64), m)
    i, j, corner, shared = (np.concatenate(x) if len(x) > 1 else x[0] for x in (first, second, corner, shared))
    valid = i != j
    if not valid.all():
        i, j, corner, shared = i[valid], j[valid], corner[valid], shared[valid]
    face_bits = max(m - 1, 1).bit_length()
    pair_key = i << face_bits  # the pair (i, j) packed as i << face_bits | j
    pair_key |= j
    # the pair with the corner of face i where the shared edge starts: sorted as values (no
    # argsort), the corner then gives the shared edge
    tagged = pair_key << 2
    tagged |= corner
    tagged.sort()
    sorted_keys = tagged >> 2
    if (sorted_keys[1:] == sorted_keys[:-1]).any():
        # faces sharing several edges (duplicate faces): keep the shared edge of the smallest
        # edge group, then the lowest edge
        size = np.repeat(*zip(*group_sizes))[valid]
        u, v = _unpack(shared, vertex_bits).T
        order = np.lexsort((v, u, size, j, i))
        sorted_keys = pair_key.take(order)
        first_of_pair = np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]
        order, sorted_keys = order[first_of_pair], sorted_keys[first_of_pair]
        return DualGraph(_unpack(sorted_keys, face_bits), _unpack(shared.take(order), vertex_bits), m)
    del pair_key, shared, i, j, corner
    pairs = _unpack(sorted_keys, face_bits)
    return DualGraph(pairs, _corner_edges(F, pairs[:, 0], tagged & 3), m)


def _edge_corner(faces: np.ndarray, members: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """(g, s) corner of each of the ``members`` (g, s) faces where the ``edge`` (g, 2) of its row
    (``lo < hi``) starts (half-edge ``c`` joins corners ``c`` and ``c + 1``)."""
    a = faces[members]
    b = np.roll(a, -1, axis=2)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    return np.argmax((lo == edge[:, None, :1]) & (hi == edge[:, None, 1:]), axis=2)


def _corner_edges(faces: np.ndarray, face: np.ndarray, corner: np.ndarray) -> np.ndarray:
    """(e, 2) int64 ``(lo, hi)`` vertices of half-edge ``corner`` of each ``face``."""
    flat = faces.ravel()
    at = 3 * face
    at += corner
    start = flat.take(at)
    at += 1  # the next corner, 0 after 2
    at[corner == 2] -= 3
    end = flat.take(at)
    out = np.empty((len(face), 2), dtype=np.int64)
    np.minimum(start, end, out=out[:, 0])
    np.maximum(start, end, out=out[:, 1])
    return out


def _half_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """``(lo, hi, n)``: the lower and higher vertex of every half-edge, half-edge ``3 f + c``
    joining corners ``c`` and ``c + 1`` of face ``f`` (int32 when the vertex ids fit), and one more
    than the highest vertex id."""
    n_vertices = int(faces.max()) + 1 if len(faces) else 0
    index_type = np.int32 if n_vertices < 2**31 else np.int64
    a = faces.astype(index_type, order="C")
    b = np.empty_like(a)
    b[:, :2], b[:, 2] = a[:, 1:], a[:, 0]
    hi = np.maximum(a, b)
    return np.minimum(a, b, out=a).ravel(), hi.ravel(), n_vertices


def _unpack(packed: np.ndarray, bits: int) -> np.ndarray:
    """(len(packed), 2) int64 array of ``(packed >> bits, packed & (2**bits - 1))``."""
    out = np.empty((len(packed), 2), dtype=np.int64)
    np.right_shift(packed, bits, out=out[:, 0])
    np.bitwise_and(packed, (1 << bits) - 1, out=out[:, 1])
    return out


def _fan_ring(vertices: np.ndarray, faces: np.ndarray, edge: np.ndarray, members: np.ndarray) -> np.ndarray:
    """The faces of each fan sorted by their angle around the fan's edge.

    Parameters
    ----------
    vertices : (n, 3) float array
    faces : (m, 3) int array
        Welded faces.
    edge : (g, 2) int array
        The shared edge ``(u, v)`` of each of ``g`` fans.
    members : (g, s) int array
        The ``s`` faces around each edge.

    Returns
    -------
    (g, s) int array
        ``members`` of each row in the order of the angle of their third vertex about the edge
        axis (ties in face order).
    """
    members = np.sort(members, axis=1)
    u, v = vertices[edge[:, 0]], vertices[edge[:, 1]]
    axis = v - u
    x = np.cross(axis, np.eye(3)[np.argmin(np.abs(axis), axis=1)])  # any direction across the edge
    y = np.cross(axis, x)
    third = vertices[faces[members].sum(axis=2) - edge.sum(axis=1)[:, None]] - u[:, None, :]
    angle = np.arctan2(np.einsum("gsk,gk->gs", third, y), np.einsum("gsk,gk->gs", third, x))
    return np.take_along_axis(members, np.argsort(angle, axis=1, kind="stable"), axis=1)


def shared_edge_lengths(mesh: Mesh, graph: DualGraph) -> np.ndarray:
    """(e,) float64 length of the mesh edge shared by each dual-graph pair."""
    a, b = graph.edge_vertices.T
    d = mesh.vertices[a] - mesh.vertices[b]
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def edge_bend(mesh: Mesh, pairs: np.ndarray, eta: float, angular: str) -> np.ndarray:
    """Weighted angular term ``eta_ij * b(theta_ij)`` of face pairs (see the module docstring).

    An edge is concave when the faces turn towards each other, ``(c_j - c_i) . (n_i - n_j) > 0``;
    it weighs 1, a convex edge ``eta``. ``b`` is the dihedral angle θ between the face normals
    in radians (``angular="angle"``) or ``1 - cos θ`` (``"cosine"``).

    Parameters
    ----------
    mesh : Mesh
    pairs : (e, 2) int array
        Face pairs sharing an edge.
    eta : float
    angular : {"angle", "cosine"}

    Returns
    -------
    (e,) float64 array
        Non-negative bends.
    """
    check_choice("angular", angular, ANGULAR_TERMS)
    c, n = mesh.face_centroids, mesh.face_normals
    bend = np.empty(len(pairs))

    def fill(block: slice) -> None:  # small gathers: (e, 3) copies of every pair cost 2x the time
        i, j = pairs[block, 0], pairs[block, 1]
        ni, nj = n.take(i, axis=0), n.take(j, axis=0)
        concave = np.einsum("ij,ij->i", c.take(j, axis=0) - c.take(i, axis=0), ni - nj) > 0
        cosine = np.einsum("ij,ij->i", ni, nj)
        turn = np.arccos(np.clip(cosine, -1.0, 1.0)) if angular == "angle" else 1.0 - cosine
        bend[block] = np.where(concave, 1.0, eta) * turn

    for_each_block(len(pairs), fill)
    return bend


def local_distances(
    mesh: Mesh, graph: DualGraph, delta: float = DELTA, eta: float = ETA, angular: str = "angle",
    thickness: float = 0.0,
) -> np.ndarray:
    """Local distance of every dual-graph edge.

    Parameters
    ----------
    mesh : Mesh
    graph : DualGraph
    delta : float
        Weight of the geodesic term, in [0, 1].
    eta : float
        Weight of the angular term on convex edges (concave edges weigh 1).
    angular : {"angle", "cosine"}
        Angular term: the dihedral angle θ in radians, or ``1 - cos θ`` (see the module docstring).
    thickness : float
        Weight of a third term, the change of thickness ``|log sdf_i - log sdf_j|`` over its mean
        (shape diameter function, :func:`multinmf.sdf.shape_diameter`: 30 rays a face, for
        meshes of a few thousand faces such as a proxy); 0, the paper's distance, leaves it out.

    Returns
    -------
    (e,) float64 array
        Dimensionless distances (each term is divided by its mean), strictly positive.
    """
    check_choice("angular", angular, ANGULAR_TERMS)
    if len(graph.pairs) == 0:
        return np.zeros(0)
    i, j = graph.pairs.T
    c = mesh.face_centroids
    midpoint = 0.5 * (mesh.vertices[graph.edge_vertices[:, 0]] + mesh.vertices[graph.edge_vertices[:, 1]])
    geod = np.linalg.norm(c[i] - midpoint, axis=1) + np.linalg.norm(midpoint - c[j], axis=1)
    ang = edge_bend(mesh, graph.pairs, eta, angular)
    dist = delta * _normalised(geod) + (1.0 - delta) * _normalised(ang)
    if thickness > 0:
        log_sdf = np.log(shape_diameter(mesh, graph))
        dist += thickness * _normalised(np.abs(log_sdf[i] - log_sdf[j]))
    mean = dist.mean()
    return np.maximum(dist, _MIN_RELATIVE_DISTANCE * (mean if mean > 0 else 1.0))


def _normalised(x: np.ndarray) -> np.ndarray:
    mean = x.mean()
    return x / mean if mean > 0 else np.zeros_like(x)
