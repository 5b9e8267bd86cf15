"""Synthetic closed triangle meshes with ground-truth part labels.

Each shape is the zero level set of a signed distance function (SDF) built
from a few primitives (ellipsoids, tapered capsules, rounded boxes).  One
primitive group is the *body*; every other part is attached to it with a
polynomial smooth minimum whose blend radius is small compared to the parts,
so every junction is a concave crease or neck -- the geometric cue that real
segmentation benchmarks (and this library) rely on.

The level set is extracted with a vectorised "naive surface nets" on a
regular grid fine enough to give comfortably more faces than requested, and
the result is decimated with :func:`fast_simplification.simplify` to the
requested face count.  The ground-truth label of a face is the part whose
primitive SDF is smallest at the face centroid (the part whose own surface is
nearest), which puts label boundaries on the creases.

Every mesh returned is a closed, consistently outward-wound, single-component
2-manifold of genus 0 (Euler characteristic 2) without degenerate faces, and
generation is deterministic: equal arguments give identical arrays.

Coordinates are in arbitrary model units; all shapes are roughly 2-5 units
across.

Examples
--------
>>> from multinmf import datasets
>>> mesh = datasets.starfish(n_faces=3000)
>>> mesh.faces.shape[0] in range(2940, 3061)
True
>>> mesh.n_parts
6
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray

__all__ = [
    "SHAPES",
    "SyntheticMesh",
    "hand",
    "make",
    "starfish",
    "table",
]

#: An SDF takes three broadcastable coordinate arrays ``x, y, z`` and returns
#: the signed distance (negative inside) broadcast to their common shape.
_SDF = Callable[[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]

# Raw (pre-decimation) face count as a multiple of the requested count.
_OVERSAMPLE = 3.0
# Smallest accepted request; below this the decimated parts get too coarse
# for thin limbs to stay manifold.
_MIN_FACES = 300
# Relative tolerance on the delivered face count.
_COUNT_RTOL = 0.02
# Stand-in SDF value far from a primitive (finite, so differences stay finite).
_FAR = 1.0e6


# --------------------------------------------------------------------------
# Public container
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SyntheticMesh:
    """A closed triangle mesh with one ground-truth part label per face.

    Attributes
    ----------
    vertices : numpy.ndarray
        ``(n_vertices, 3)`` float64 vertex positions, in arbitrary model
        units.
    faces : numpy.ndarray
        ``(n_faces, 3)`` int64 vertex indices, wound counter-clockwise when
        seen from outside (outward normals, positive signed volume).
    labels : numpy.ndarray
        ``(n_faces,)`` int64 part label of each face, in ``0..n_parts-1``.
        Label 0 is always the body (starfish body, table top, palm).
    name : str
        Shape name (a key of :data:`SHAPES`).
    n_parts : int
        Number of parts; every label in ``0..n_parts-1`` occurs.
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    labels: NDArray[np.int64]
    name: str
    n_parts: int

    def __post_init__(self) -> None:
        # Freeze the arrays too, so the dataclass is frozen in spirit.
        for arr in (self.vertices, self.faces, self.labels):
            arr.setflags(write=False)

    @property
    def n_faces(self) -> int:
        """Number of faces, ``faces.shape[0]``."""
        return int(self.faces.shape[0])

    def to_trimesh(self) -> trimesh.Trimesh:
        """Return a :class:`trimesh.Trimesh` copy (no processing applied).

        Returns
        -------
        trimesh.Trimesh
            Mesh with the same vertices and faces (copied, writeable); the
            labels are stored in ``face_attributes["label"]``.
        """
        return trimesh.Trimesh(
            vertices=np.array(self.vertices),
            faces=np.array(self.faces),
            face_attributes={"label": np.array(self.labels)},
            process=False,
            validate=False,
        )

    def __repr__(self) -> str:
        return (
            f"SyntheticMesh(name={self.name!r}, n_vertices={self.vertices.shape[0]}, "
            f"n_faces={self.faces.shape[0]}, n_parts={self.n_parts})"
        )


# --------------------------------------------------------------------------
# Signed distance primitives (x, y, z broadcastable arrays -> distances)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Prim:
    """A primitive: its SDF and an axis-aligned bounding box of its solid."""

    sdf: _SDF
    lo: NDArray[np.float64]
    hi: NDArray[np.float64]


def _ellipsoid(center: Sequence[float], radii: Sequence[float]) -> _Prim:
    """Approximate ellipsoid SDF (Quilez' bound; exact on the surface)."""
    c = np.asarray(center, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)

    def sdf(x, y, z):
        qx, qy, qz = (x - c[0]) / r[0], (y - c[1]) / r[1], (z - c[2]) / r[2]
        k0 = np.sqrt(qx * qx + qy * qy + qz * qz)
        k1 = np.sqrt((qx / r[0]) ** 2 + (qy / r[1]) ** 2 + (qz / r[2]) ** 2)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)

    return _Prim(sdf, c - r, c + r)


def _capsule(a: Sequence[float], b: Sequence[float], ra: float, rb: float | None = None) -> _Prim:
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
    return _Prim(sdf, np.minimum(a_ - ra, b_ - rb), np.maximum(a_ + ra, b_ + rb))


def _rounded_box(center: Sequence[float], half: Sequence[float], radius: float) -> _Prim:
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

    return _Prim(sdf, c - b - radius, c + b + radius)


def _smooth_min(a: NDArray[np.float64], b: NDArray[np.float64], k: float) -> NDArray[np.float64]:
    """Polynomial smooth minimum with blend radius ``k`` (``<= min(a, b)``)."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * (0.25 * k)


@dataclass(frozen=True)
class _Spec:
    """An SDF shape: part 0 is the body, parts 1.. are attached to it.

    The solid is ``smooth_min(body, min(attachments), blend)``: attachments
    are blended into the body with a small radius (concave creases) but not
    into each other.
    """

    name: str
    parts: tuple[_Prim, ...]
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
        # smooth_min >= min - blend/4, so the blend bulges at most blend/4.
        lo = np.min([p.lo for p in self.parts], axis=0) - self.blend
        hi = np.max([p.hi for p in self.parts], axis=0) + self.blend
        return lo, hi

    def labels(self, points: NDArray[np.float64]) -> NDArray[np.int64]:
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
        raise ValueError("the solid touches the grid boundary")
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
# Meshing pipeline
# --------------------------------------------------------------------------


def _extract(spec: _Spec, h: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Sample ``spec`` on a grid of spacing ``h`` and run surface nets."""
    lo, hi = spec.bounds()
    origin = lo - 2.0 * h
    n = np.ceil((hi - lo + 4.0 * h) / h).astype(int) + 1
    axes = [origin[d] + h * np.arange(n[d]) for d in range(3)]
    return _surface_nets(spec.sample(axes, h), origin, h)


def _is_clean(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> bool:
    """Closed, outward, single-component genus-0 manifold, no degenerate faces."""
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


def _build(spec: _Spec, n_faces: int) -> SyntheticMesh:
    """Mesh ``spec`` at ``n_faces`` faces and label the faces."""
    import fast_simplification

    n_faces = int(n_faces)
    if n_faces < _MIN_FACES:
        raise ValueError(f"n_faces must be >= {_MIN_FACES}, got {n_faces}")
    target = _OVERSAMPLE * n_faces
    # The raw face count scales like 1 / h**2: probe at the coarsest
    # admissible spacing and refine from the measured count.
    h = spec.feature
    verts, faces = _extract(spec, h)
    while faces.shape[0] < target:
        h *= 0.97 * np.sqrt(faces.shape[0] / target)
        verts, faces = _extract(spec, h)
    for _ in range(6):
        v, f = fast_simplification.simplify(verts, faces, target_count=n_faces)
        v = np.asarray(v, dtype=np.float64)
        f = np.asarray(f, dtype=np.int64)
        # Drop vertices no face references (and renumber).
        used = np.unique(f)
        remap = np.full(v.shape[0], -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        v, f = np.ascontiguousarray(v[used]), np.ascontiguousarray(remap[f])
        if abs(f.shape[0] - n_faces) <= _COUNT_RTOL * n_faces and _is_clean(v, f):
            break
        # Rare: decimation produced a defect.  Re-extract on a slightly
        # finer grid (still deterministic) and try again.
        h *= 0.95
        verts, faces = _extract(spec, h)
    else:  # pragma: no cover - not observed for the built-in shapes
        raise RuntimeError(f"could not build a clean {spec.name!r} mesh with {n_faces} faces")
    labels = _one_region_per_part(v, f, spec.labels(v[f].mean(axis=1)))
    return SyntheticMesh(vertices=v, faces=f, labels=labels, name=spec.name, n_parts=len(spec.parts))


def _one_region_per_part(vertices: NDArray[np.float64], faces: NDArray[np.int64],
                         labels: NDArray[np.int64]) -> NDArray[np.int64]:
    """Give stray islands (a crease face nearer another part) the label around them.

    Every part keeps its largest connected piece; any other piece takes the label it shares
    the longest boundary with, so each part is one region of the surface.
    """
    from .graph import dual_graph
    from .labels import shared_edge_lengths, split_disconnected
    from .mesh import from_arrays

    mesh = from_arrays(vertices, faces)
    graph = dual_graph(mesh)
    lengths = shared_edge_lengths(mesh, graph)
    i, j = graph.pairs.T
    while True:
        regions = split_disconnected(labels, graph)
        area = np.bincount(regions, weights=mesh.face_areas)
        label_of = np.empty(len(area), dtype=np.int64)
        label_of[regions] = labels
        largest = np.zeros(len(area), dtype=bool)
        order = np.lexsort((-area, label_of))
        first = np.r_[True, label_of[order][1:] != label_of[order][:-1]]
        largest[order[first]] = True
        if largest.all():
            return labels
        stray = np.flatnonzero(~largest)
        cut = regions[i] != regions[j]
        for region in stray:
            inner = regions == region
            across = cut & (inner[i] ^ inner[j])
            outside = np.where(inner[i[across]], labels[j[across]], labels[i[across]])
            labels = np.where(inner, np.bincount(outside, weights=lengths[across]).argmax(), labels)


# --------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------


def _starfish_spec(n_limbs: int, seed: int | None) -> _Spec:
    body = _ellipsoid((0.0, 0.0, 0.0), (1.0, 1.0, 0.5))
    rng = None if seed is None else np.random.default_rng(seed)
    step = 2.0 * np.pi / n_limbs
    limbs = []
    for i in range(n_limbs):
        angle, length, droop, scale = i * step, 2.3, -0.25, 1.0
        if rng is not None:
            angle += rng.uniform(-0.1, 0.1) * step
            length *= rng.uniform(0.8, 1.15)
            droop = rng.uniform(-0.45, 0.1)
            scale = rng.uniform(0.85, 1.1)
        d = np.array([np.cos(angle), np.sin(angle), 0.0])
        a = 0.2 * d
        b = length * d + np.array([0.0, 0.0, droop])
        # thinner limbs when there are many, so that neighbours never touch
        thin = min(1.0, 5.0 / n_limbs)
        limbs.append(_capsule(a, b, 0.32 * scale * thin, 0.12 * scale * thin))
    return _Spec("starfish", (body, *limbs), blend=0.1, feature=0.04)


def _table_spec() -> _Spec:
    top = _rounded_box((0.0, 0.0, 1.0), (1.2, 0.75, 0.08), 0.05)
    legs = [
        _capsule((sx * 1.0, sy * 0.55, 0.9), (sx * 1.0, sy * 0.55, 0.1), 0.11, 0.08)
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]
    return _Spec("table", (top, *legs), blend=0.06, feature=0.025)


def _hand_spec() -> _Spec:
    palm = _rounded_box((0.0, 0.0, 0.0), (0.85, 1.0, 0.25), 0.2)
    # Thumb: out of the side of the palm, low, angled sideways and forwards.
    tdir = np.array([-0.75, 0.6, 0.35])
    tdir /= np.linalg.norm(tdir)
    t0 = np.array([-0.55, -0.35, 0.05])
    parts = [_capsule(t0, t0 + 1.2 * tdir, 0.18, 0.14)]
    # Fingers: index .. little, slightly fanned, out of the top of the palm.
    for x0, deg, length in ((-0.63, 9.0, 1.25), (-0.21, 3.0, 1.45), (0.21, -3.0, 1.35), (0.63, -9.0, 1.05)):
        rad = np.deg2rad(deg)
        fdir = np.array([-np.sin(rad), np.cos(rad), 0.0])
        f0 = np.array([x0, 0.65, 0.0])
        parts.append(_capsule(f0, f0 + length * fdir, 0.155, 0.12))
    return _Spec("hand", (palm, *parts), blend=0.06, feature=0.03)


def starfish(n_faces: int = 3000, n_limbs: int = 5, seed: int | None = None) -> SyntheticMesh:
    """An octopus / starfish: a flattened body with limbs radiating outwards.

    Parameters
    ----------
    n_faces : int, default 3000
        Requested number of faces (at least 300); the result is within 2 %.
    n_limbs : int, default 5
        Number of limbs, 1 to 8.
    seed : int or None, default None
        ``None`` gives the canonical shape: evenly spaced identical limbs,
        drooping slightly.  An integer jitters each limb's angle, length,
        droop and thickness reproducibly.

    Returns
    -------
    SyntheticMesh
        Body ellipsoid radii 1 x 1 x 0.5 (model units), tapered limbs about
        2.3 units long.  Labels: 0 = body, ``1..n_limbs`` = limbs in order of
        increasing azimuth, starting at the +x axis; ``n_parts = n_limbs + 1``.
    """
    if not 1 <= int(n_limbs) <= 8:
        raise ValueError(f"n_limbs must be in 1..8, got {n_limbs}")
    return _build(_starfish_spec(int(n_limbs), seed), n_faces)


def table(n_faces: int = 3000) -> SyntheticMesh:
    """A table: a thin rounded top on four tapered legs.

    Parameters
    ----------
    n_faces : int, default 3000
        Requested number of faces (at least 300); the result is within 2 %.

    Returns
    -------
    SyntheticMesh
        Top 2.4 x 1.5 x 0.16 model units at height 1 (``+z`` up).  Labels:
        0 = top, 1..4 = legs at ``(+x, +y)``, ``(-x, +y)``, ``(-x, -y)``,
        ``(+x, -y)``; ``n_parts = 5``.
    """
    return _build(_table_spec(), n_faces)


def hand(n_faces: int = 3000) -> SyntheticMesh:
    """A hand: a flat rounded palm with four fanned fingers and a thumb.

    Parameters
    ----------
    n_faces : int, default 3000
        Requested number of faces (at least 300); the result is within 2 %.

    Returns
    -------
    SyntheticMesh
        Palm 1.7 x 2.0 x 0.5 model units in the ``xy`` plane, fingers along
        ``+y``; the thumb leaves the ``-x`` side at about 50 degrees,
        tilted towards ``+z``.  Labels: 0 = palm, 1 = thumb, 2 = index,
        3 = middle, 4 = ring, 5 = little finger; ``n_parts = 6``.
    """
    return _build(_hand_spec(), n_faces)


#: Shape generators by name; each accepts ``n_faces`` as first argument.
SHAPES: dict[str, Callable[..., SyntheticMesh]] = {
    "starfish": starfish,
    "table": table,
    "hand": hand,
}


def make(name: str, n_faces: int = 3000) -> SyntheticMesh:
    """Generate the synthetic shape called ``name``.

    Parameters
    ----------
    name : str
        One of the keys of :data:`SHAPES` (``"starfish"``, ``"table"``,
        ``"hand"``).
    n_faces : int, default 3000
        Requested number of faces; the result is within 2 %.

    Returns
    -------
    SyntheticMesh
        The shape with its default parameters.

    Raises
    ------
    ValueError
        If ``name`` is not a known shape.
    """
    try:
        factory = SHAPES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown shape {name!r}; choose one of {sorted(SHAPES)}") from None
    return factory(n_faces)
