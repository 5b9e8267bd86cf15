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

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ..errors import ParameterError
from .isosurface import Spec, capsule, ellipsoid, extract, is_clean, rounded_box

if TYPE_CHECKING:
    import trimesh

__all__ = [
    "DEFAULT_FACES",
    "SHAPES",
    "SyntheticMesh",
    "hand",
    "make",
    "starfish",
    "table",
]

#: Face count of a shape when none is asked for (``multinmf generate`` too).
DEFAULT_FACES = 3000
# Raw (pre-decimation) face count as a multiple of the requested count.
_OVERSAMPLE = 3.0
# Smallest accepted request; below this the decimated parts get too coarse
# for thin limbs to stay manifold.
_MIN_FACES = 300
# Relative tolerance on the delivered face count.
_COUNT_RTOL = 0.02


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
        import trimesh  # only here: importing the shapes (and the command line) stays cheap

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
# Meshing pipeline
# --------------------------------------------------------------------------


def _build(spec: Spec, n_faces: int) -> SyntheticMesh:
    """Mesh ``spec`` at ``n_faces`` faces and label the faces."""
    import fast_simplification

    n_faces = int(n_faces)
    if n_faces < _MIN_FACES:
        raise ParameterError(f"n_faces must be >= {_MIN_FACES}, got {n_faces}")
    target = _OVERSAMPLE * n_faces
    # The raw face count scales like 1 / h**2: probe at the coarsest
    # admissible spacing and refine from the measured count.
    h = spec.feature
    verts, faces = extract(spec, h)
    while faces.shape[0] < target:
        h *= 0.97 * np.sqrt(faces.shape[0] / target)
        verts, faces = extract(spec, h)
    for _ in range(6):
        v, f = fast_simplification.simplify(verts, faces, target_count=n_faces)
        v = np.asarray(v, dtype=np.float64)
        f = np.asarray(f, dtype=np.int64)
        # Drop vertices no face references (and renumber).
        used = np.unique(f)
        remap = np.full(v.shape[0], -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        v, f = np.ascontiguousarray(v[used]), np.ascontiguousarray(remap[f])
        if abs(f.shape[0] - n_faces) <= _COUNT_RTOL * n_faces and is_clean(v, f):
            break
        # Rare: decimation produced a defect.  Re-extract on a slightly
        # finer grid (still deterministic) and try again.
        h *= 0.95
        verts, faces = extract(spec, h)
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
    from ..graph import dual_graph, shared_edge_lengths
    from ..labels import split_disconnected
    from ..mesh import from_arrays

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


def _starfish_spec(n_limbs: int, seed: int | None) -> Spec:
    body = ellipsoid((0.0, 0.0, 0.0), (1.0, 1.0, 0.5))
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
        limbs.append(capsule(a, b, 0.32 * scale * thin, 0.12 * scale * thin))
    return Spec("starfish", (body, *limbs), blend=0.1, feature=0.04)


def _table_spec() -> Spec:
    top = rounded_box((0.0, 0.0, 1.0), (1.2, 0.75, 0.08), 0.05)
    legs = [
        capsule((sx * 1.0, sy * 0.55, 0.9), (sx * 1.0, sy * 0.55, 0.1), 0.11, 0.08)
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]
    return Spec("table", (top, *legs), blend=0.06, feature=0.025)


def _hand_spec() -> Spec:
    palm = rounded_box((0.0, 0.0, 0.0), (0.85, 1.0, 0.25), 0.2)
    # Thumb: out of the side of the palm, low, angled sideways and forwards.
    tdir = np.array([-0.75, 0.6, 0.35])
    tdir /= np.linalg.norm(tdir)
    t0 = np.array([-0.55, -0.35, 0.05])
    parts = [capsule(t0, t0 + 1.2 * tdir, 0.18, 0.14)]
    # Fingers: index .. little, slightly fanned, out of the top of the palm.
    for x0, deg, length in ((-0.63, 9.0, 1.25), (-0.21, 3.0, 1.45), (0.21, -3.0, 1.35), (0.63, -9.0, 1.05)):
        rad = np.deg2rad(deg)
        fdir = np.array([-np.sin(rad), np.cos(rad), 0.0])
        f0 = np.array([x0, 0.65, 0.0])
        parts.append(capsule(f0, f0 + length * fdir, 0.155, 0.12))
    return Spec("hand", (palm, *parts), blend=0.06, feature=0.03)


def starfish(n_faces: int = DEFAULT_FACES, n_limbs: int = 5, seed: int | None = None) -> SyntheticMesh:
    """An octopus / starfish: a flattened body with limbs radiating outwards.

    Parameters
    ----------
    n_faces : int, default DEFAULT_FACES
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
        raise ParameterError(f"n_limbs must be in 1..8, got {n_limbs}")
    return _build(_starfish_spec(int(n_limbs), seed), n_faces)


def table(n_faces: int = DEFAULT_FACES) -> SyntheticMesh:
    """A table: a thin rounded top on four tapered legs.

    Parameters
    ----------
    n_faces : int, default DEFAULT_FACES
        Requested number of faces (at least 300); the result is within 2 %.

    Returns
    -------
    SyntheticMesh
        Top 2.4 x 1.5 x 0.16 model units at height 1 (``+z`` up).  Labels:
        0 = top, 1..4 = legs at ``(+x, +y)``, ``(-x, +y)``, ``(-x, -y)``,
        ``(+x, -y)``; ``n_parts = 5``.
    """
    return _build(_table_spec(), n_faces)


def hand(n_faces: int = DEFAULT_FACES) -> SyntheticMesh:
    """A hand: a flat rounded palm with four fanned fingers and a thumb.

    Parameters
    ----------
    n_faces : int, default DEFAULT_FACES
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


def make(name: str, n_faces: int = DEFAULT_FACES) -> SyntheticMesh:
    """Generate the synthetic shape called ``name``.

    Parameters
    ----------
    name : str
        One of the keys of :data:`SHAPES` (``"starfish"``, ``"table"``,
        ``"hand"``).
    n_faces : int, default DEFAULT_FACES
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
        raise ParameterError(f"unknown shape {name!r}; choose one of {sorted(SHAPES)}") from None
    return factory(n_faces)
