"""Signed distance primitives and their zero level set as a triangle mesh.

A shape is a :class:`Spec`: a body primitive with other primitives (its
parts) attached by a polynomial smooth minimum.  The primitives are
ellipsoids, tapered capsules and rounded boxes, each an SDF (negative
inside) with a bounding box of its solid.  :func:`extract` samples a spec on
a regular grid and extracts the zero level set with a vectorised "naive
surface nets"; :func:`is_clean` tells whether a mesh is a closed,
outward-wound, single-component genus-0 manifold without degenerate faces.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Prim",
    "Spec",
    "capsule",
    "ellipsoid",
    "extract",
    "is_clean",
    "rounded_box",
]

#: An SDF takes three broadcastable coordinate arrays ``x, y, z`` and returns
#: the signed distance (negative inside) broadcast to their common shape.
_SDF = Callable[[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]

# Stand-in SDF value far from a primitive (finite, so differences stay finite).
_FAR = 1.0e6


# --------------------------------------------------------------------------
# Signed distance primitives (x, y, z broadcastable arrays -> distances)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Prim:
    """A primitive: its SDF and an axis-aligned bounding box of its solid."""

    sdf: _SDF
    lo: NDArray[np.float64]
    hi: NDArray[np.float64]


def ellipsoid(center: Sequence[float], radii: Sequence[float]) -> Prim:
    """Approximate ellipsoid SDF (Quilez' bound; exact on the surface)."""
    c = np.asarray(center, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)

    def sdf(x, y, z):
        qx, qy, qz = (x - c[0]) / r[0], (y - c[1]) / r[1], (z - c[2]) / r[2]
        k0 = np.sqrt(qx * qx + qy * qy + qz * qz)
        k1 = np.sqrt((qx / r[0]) ** 2 + (qy / r[1]) ** 2 + (qz / r[2]) ** 2)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)

    return Prim(sdf, c - r, c + r)


def capsule(a: Sequence[float], b: Sequence[float], ra: float, rb: float | None = None) -> Prim:
    """Capsule from ``a`` (radius ``ra``) to ``b`` (radius ``rb``), linear taper."""
    a_ = np.asarray(a, dtype=np.float64)
    ba = np.asarray(b, dtype=np.float64) - a_
    rb = ra if rb is None else rb
    inv_len2 = 1.0 / float(ba @ ba)

    def sdf(x, y, z):
        px, py, pz = x - a_[0], y - a_[1], z - a_[2]
        h = np.clip((px * ba[0] + py * ba[1] + pz * ba[2]) * inv_len2, 0.0, 1.0)
        dx, dy, dz = px - h * ba[0], py - h * ba[1], pz - h * ba[2]
        return np.sqrt(dx * dx + dy * dy + dz * dz) - (ra + (rb - ra) * h)

    b_ = a_ + ba
    return Prim(sdf, np.minimum(a_ - ra, b_ - rb), np.maximum(a_ + ra, b_ + rb))


def rounded_box(center: Sequence[float], half: Sequence[float], radius: float) -> Prim:
    """Axis-aligned box with half-extents ``half`` and edges rounded by ``radius``."""
    c = np.asarray(center, dtype=np.float64)
    b = np.asarray(half, dtype=np.float64) - radius

    def sdf(x, y, z):
        qx = np.abs(x - c[0]) - b[0]
        qy = np.abs(y - c[1]) - b[1]
        qz = np.abs(z - c[2]) - b[2]
        ox, oy, oz = np.maximum(qx, 0.0), np.maximum(qy, 0.0), np.maximum(qz, 0.0)
        outside = np.sqrt(ox * ox + oy * oy + oz * oz)
        inside = np.minimum(np.maximum(qx, np.maximum(qy, qz)), 0.0)
        return outside + inside - radius

    return Prim(sdf, c - b - radius, c + b + radius)


def _smooth_min(a: NDArray[np.float64], b: NDArray[np.float64], k: float) -> NDArray[np.float64]:
    """Polynomial smooth minimum with blend radius ``k`` (``<= min(a, b)``)."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * (0.25 * k)


@dataclass(frozen=True)
class Spec:
    """An SDF shape: part 0 is the body, parts 1.. are attached to it.

    The solid is ``smooth_min(body, min(attachments), blend)``: attachments
    are blended into the body with a small radius (concave creases) but not
    into each other.
    """

    name: str
    parts: tuple[Prim, ...]
    blend: float  # smooth-min blend radius between body and attachments
    feature: float  # grid spacing never exceeds this (resolves thin parts)

    def sample(self, axes: Sequence[NDArray[np.float64]], h: float) -> NDArray[np.float64]:
        """Sample the SDF on the grid ``axes[0] x axes[1] x axes[2]`` (spacing ``h``).

        Each primitive is only evaluated inside its bounding box grown by a
        margin; elsewhere it is replaced by a large constant.  That leaves
        the sign everywhere and the values near the surface unchanged (the
        primitive is farther than the margin there, and the blend only
        reaches ``blend`` beyond the nearer part), and saves most of the work
        for spread-out shapes.
        """
        shape = tuple(len(a) for a in axes)
        margin = 2.0 * self.blend + 3.0 * h
        fields = []
        for group in (self.parts[:1], self.parts[1:]):
            if not group:
                continue
            field = np.full(shape, _FAR)
            for p in group:
                block = []
                for a, lo, hi in zip(axes, p.lo - margin, p.hi + margin):
                    block.append(slice(int(np.searchsorted(a, lo)), int(np.searchsorted(a, hi, side="right"))))
                block = tuple(block)
                x = axes[0][block[0], None, None]
                y = axes[1][None, block[1], None]
                z = axes[2][None, None, block[2]]
                np.minimum(field[block], p.sdf(x, y, z), out=field[block])
            fields.append(field)
        if len(fields) == 1:
            return fields[0]
        return _smooth_min(fields[0], fields[1], self.blend)

    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Axis-aligned box containing the solid.

        Returns
        -------
        lo, hi : numpy.ndarray
            ``(3,)`` float64 corners: the union of the parts' boxes grown by
            ``blend``.
        """
        # smooth_min >= min - blend/4, so the blend bulges at most blend/4.
        lo = np.min([p.lo for p in self.parts], axis=0) - self.blend
        hi = np.max([p.hi for p in self.parts], axis=0) + self.blend
        return lo, hi

    def labels(self, points: NDArray[np.float64]) -> NDArray[np.int64]:
        """Part whose own SDF is smallest at each point.

        Parameters
        ----------
        points : numpy.ndarray
            ``(n, 3)`` float64 positions.

        Returns
        -------
        numpy.ndarray
            ``(n,)`` int64 indices into ``parts``.
        """
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        d = np.stack([p.sdf(x, y, z) for p in self.parts])
        return np.argmin(d, axis=0).astype(np.int64)


# --------------------------------------------------------------------------
# Naive surface nets
# --------------------------------------------------------------------------


def _resolve_ambiguous_faces(values: NDArray[np.float64], max_iter: int = 20) -> NDArray[np.float64]:
    """Remove checkerboard cell faces, the one source of non-manifold edges.

    A grid face whose corners alternate in sign (inside on one diagonal,
    outside on the other) makes surface nets emit four quads on the dual
    edge through it.  On a smooth SDF this happens only where the surface
    is almost tangent to a grid plane at a saddle, with tiny sample values,
    so we resolve it by moving the smaller-magnitude inside corner just
    outside (``f -> -f``).  Corners only ever move outwards, so the loop
    terminates; in practice one or two passes suffice.

    Parameters
    ----------
    values : numpy.ndarray
        ``(nx, ny, nz)`` SDF samples, negative inside.

    Returns
    -------
    numpy.ndarray
        The samples with no ambiguous face (a copy if anything changed).
    """
    copied = False
    for _ in range(max_iter):
        inside = values < 0.0
        flip = []
        for axis in range(3):
            u, v = (axis + 1) % 3, (axis + 2) % 3

            def corner(du: int, dv: int) -> tuple[slice, ...]:
                sl = [slice(None)] * 3
                sl[u] = slice(du, values.shape[u] - 1 + du)
                sl[v] = slice(dv, values.shape[v] - 1 + dv)
                return tuple(sl)

            c00, c11, c10, c01 = corner(0, 0), corner(1, 1), corner(1, 0), corner(0, 1)
            a00 = inside[c00]
            amb = (a00 == inside[c11]) & (inside[c10] == inside[c01]) & (a00 != inside[c10])
            if not amb.any():
                continue
            idx = np.nonzero(amb)
            in00 = a00[idx]  # inside diagonal is (00, 11), else (10, 01)
            cand = []
            for du, dv in ((0, 0), (1, 1), (1, 0), (0, 1)):
                c = [idx[0].copy(), idx[1].copy(), idx[2].copy()]
                c[u] += du
                c[v] += dv
                cand.append(np.ravel_multi_index(c, values.shape))
            p = np.where(in00, cand[0], cand[2])
            q = np.where(in00, cand[1], cand[3])
            flat = values.ravel()
            flip.append(np.where(np.abs(flat[p]) <= np.abs(flat[q]), p, q))
        if not flip:
            return values
        if not copied:
            values = values.copy()
            copied = True
        nodes = np.unique(np.concatenate(flip))
        flat = values.reshape(-1)
        flat[nodes] = -flat[nodes]
    return values  # pragma: no cover - _build rejects any remaining defect


def _surface_nets(
    values: NDArray[np.float64], origin: NDArray[np.float64], spacing: float
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Extract the zero level set of a sampled SDF with naive surface nets.

    Parameters
    ----------
    values : numpy.ndarray
        ``(nx, ny, nz)`` float SDF samples on a regular grid, negative
        inside.  All samples on the grid boundary must be non-negative.
    origin : numpy.ndarray
        ``(3,)`` position of sample ``[0, 0, 0]``.
    spacing : float
        Grid spacing (same on all axes).

    Returns
    -------
    vertices : numpy.ndarray
        ``(n, 3)`` float64; one vertex per sign-changing cell, at the mean of
        the linear-interpolated crossings on the cell's edges.
    faces : numpy.ndarray
        ``(m, 3)`` int64 triangles, two per sign-changing grid edge (the quad
        joining the four cells around the edge, split along its shorter
        diagonal), wound so normals point towards positive values.
    """
    values = _resolve_ambiguous_faces(values)
    inside = values < 0.0
    if inside[0].any() or inside[-1].any() or inside[:, 0].any() or inside[:, -1].any() \
            or inside[:, :, 0].any() or inside[:, :, -1].any():
        raise RuntimeError("the solid touches the grid boundary")  # a shape spec with too small bounds
    shape = np.array(values.shape)
    cshape = tuple(shape - 1)  # cell grid
    n_cells = int(np.prod(cshape))
    sums = np.zeros((3, n_cells))
    counts = np.zeros(n_cells)

    edges = []  # per axis: (cell ids of the 4 surrounding cells, inside at lower node)
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis] = slice(None, -1)
        hi[axis] = slice(1, None)
        lo, hi = tuple(lo), tuple(hi)
        change = inside[lo] != inside[hi]
        idx = np.nonzero(change)  # lower node of each sign-changing edge
        f0 = values[lo][change]
        f1 = values[hi][change]
        t = f0 / (f0 - f1)
        pts = np.stack([i.astype(np.float64) for i in idx])  # (3, e), grid units
        pts[axis] += t
        # The four cells around the edge, in counter-clockwise order about
        # +axis: offsets over the two other axes (u, v) with u x v = axis.
        u, v = (axis + 1) % 3, (axis + 2) % 3
        ring = []
        for du, dv in ((1, 1), (0, 1), (0, 0), (1, 0)):
            c = [idx[0], idx[1], idx[2]]
            c[u] = c[u] - 1 + du
            c[v] = c[v] - 1 + dv
            ring.append(np.ravel_multi_index(c, cshape))
        ring = np.stack(ring, axis=1)  # (e, 4)
        cells = ring.ravel()
        counts += np.bincount(cells, minlength=n_cells)
        for d in range(3):
            sums[d] += np.bincount(cells, weights=np.repeat(pts[d], 4), minlength=n_cells)
        edges.append((ring, inside[lo][change]))

    active = counts > 0
    vid = np.full(n_cells, -1, dtype=np.int64)
    vid[active] = np.arange(int(active.sum()))
    verts = (sums[:, active] / counts[active]).T * spacing + origin

    quads = []
    for ring, lower_inside in edges:
        q = vid[ring]
        # Ring is counter-clockwise about +axis; the outward normal is +axis
        # when the lower node is inside, otherwise reverse the ring.
        q[~lower_inside] = q[~lower_inside, ::-1]
        quads.append(q)
    quads = np.concatenate(quads)
    # Split each quad along its shorter diagonal.
    d02 = np.sum((verts[quads[:, 0]] - verts[quads[:, 2]]) ** 2, axis=1)
    d13 = np.sum((verts[quads[:, 1]] - verts[quads[:, 3]]) ** 2, axis=1)
    use02 = d02 <= d13
    tri_a = np.where(use02[:, None], quads[:, [0, 1, 2]], quads[:, [0, 1, 3]])
    tri_b = np.where(use02[:, None], quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])
    faces = np.concatenate([tri_a, tri_b]).astype(np.int64)
    return verts, faces


# --------------------------------------------------------------------------
# Grid sampling and mesh checks
# --------------------------------------------------------------------------


def extract(spec: Spec, h: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Sample ``spec`` on a grid of spacing ``h`` and run surface nets.

    Parameters
    ----------
    spec : Spec
        The shape.
    h : float
        Grid spacing; the grid covers :meth:`Spec.bounds` with two spare
        samples on each side.

    Returns
    -------
    vertices : numpy.ndarray
        ``(n, 3)`` float64 vertex positions.
    faces : numpy.ndarray
        ``(m, 3)`` int64 triangles, wound with outward normals.
    """
    lo, hi = spec.bounds()
    origin = lo - 2.0 * h
    n = np.ceil((hi - lo + 4.0 * h) / h).astype(int) + 1
    axes = [origin[d] + h * np.arange(n[d]) for d in range(3)]
    return _surface_nets(spec.sample(axes, h), origin, h)


def is_clean(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> bool:
    """Whether a mesh is a closed, outward, single-component genus-0 manifold.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(n, 3)`` float64 vertex positions.
    faces : numpy.ndarray
        ``(m, 3)`` int64 vertex indices.

    Returns
    -------
    bool
        True if the mesh is non-empty, has no duplicate or degenerate
        (zero-area) faces, is watertight with consistent winding, is one
        component with Euler characteristic 2, and has positive volume.
    """
    import trimesh  # only when a shape is built: importing the shapes stays cheap

    if faces.shape[0] == 0:
        return False
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    if len(np.unique(np.sort(faces, axis=1), axis=0)) != len(faces):
        return False  # duplicate faces
    area = mesh.area_faces
    if area.min() <= 1e-8 * area.mean():
        return False  # degenerate (zero-area) faces
    # Watertight: every edge shared by exactly two faces, in opposite directions.
    if not (mesh.is_watertight and mesh.is_winding_consistent):
        return False
    # One component and Euler characteristic 2 (a topological sphere): this
    # also rules out non-manifold "bow-tie" vertices.
    if mesh.body_count != 1 or mesh.euler_number != 2:
        return False
    return bool(mesh.volume > 0.0)
