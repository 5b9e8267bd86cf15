"""Pictures of a mesh and its segmentation: several views in one PNG, headless.

A pure numpy z-buffer rasteriser (no display, no OpenGL): the mesh, or a decimated *display copy*
of a large one (:func:`display_copy`), is drawn orthographically from four directions around
its up axis (:func:`up_axis`), one flat colour per region (:func:`multinmf.colors.label_colors`)
under a two-sided Lambert light from the camera, with dark outlines along the region
boundaries and the silhouette, supersampled and averaged for smooth edges. A caption line
tells what is shown (:func:`caption_text`). Pillow writes the PNG and draws the text.
"""

from __future__ import annotations

import os
from typing import Iterator

import numpy as np

from .colors import colors_of
from .errors import MultinmfError, ParameterError
from .fileio import atomic_open
from .mesh import Mesh, weighted_blocks
from .validation import check_integer

#: Background of every picture (RGB).
BACKGROUND = (255, 255, 255)
#: Colour of a mesh drawn without labels (RGB).
NEUTRAL = (190, 190, 190)
#: Colour of region boundaries and silhouettes, and of the caption text (RGB).
OUTLINE = (40, 40, 40)
#: Narrowest picture (pixels).
MIN_WIDTH = 800
#: Widest picture (pixels): larger ones would only cost time and memory.
MAX_WIDTH = 8000
#: Views (azimuth about the up axis, elevation above the horizon, degrees): front, side, back
#: and three-quarter from above; the front looks at the mesh's broad side.
VIEWS = ((0.0, 10.0), (90.0, 10.0), (180.0, 10.0), (45.0, 35.0))
#: Fraction of the panel width left free around the mesh.
MARGIN = 0.06
#: Panels are at most this many times as tall as wide (for standing figures).
MAX_ASPECT = 1.5
#: Each pixel is the mean of SUPERSAMPLE x SUPERSAMPLE samples (anti-aliasing).
SUPERSAMPLE = 2
#: Light reaching faces turned away from it (the rest is Lambert's cosine law).
AMBIENT = 0.3
#: Direction the light comes from, in camera coordinates (x right, y up, z towards the viewer):
#: a headlight tilted up and left, so that faces facing the viewer are not all equally bright.
LIGHT = np.array([-0.35, 0.45, 1.0]) / np.linalg.norm([-0.35, 0.45, 1.0])
#: Triangles covering fewer (supersampled) pixels than this are lit with smoothed normals.
FACET_PIXELS = 16.0
#: display_copy: meshes with more triangles are simplified to at most this many by default ...
DISPLAY_FACES = 200_000
#: ... and pictures draw at most this many (drawing time grows with them; more show no more).
PICTURE_FACES = 100_000
#: display_copy: first grid cells of this many times the area per triangle sought (2 gave 0.7 to
#: 1.3 times the target on scans, figures and CAD models: the first grid is usually within it)
_CLUSTER_FACES_PER_CELL = 2.6
#: display_copy: the surface area is estimated from about this many triangles.
_AREA_SAMPLES = 100_000
#: display_copy: at most this many grid cells along the widest side (grid indices fit int64).
_MAX_CELLS_ACROSS = 1_000_000
#: Candidate pixels rasterised at once (bounds the memory to about 100 bytes each).
_CHUNK_PIXELS = 1 << 22
#: up_axis: a mesh's base is its vertices within this fraction of its height from its lowest point ...
BASE_SLAB = 0.02
#: ... and a base scoring less than this (fraction of the cross-section, weighted) does not count.
MIN_BASE = 0.05
#: up_axis: weight of each axis (x, y, z) as the up axis, from the conventions of mesh files; y
#: wins unless z stands on a base 1.7 times as wide (x: 2.5 times).
UP_PRIOR = (0.4, 1.0, 0.6)
#: up_axis: at most about this many vertices are looked at.
_UP_SAMPLES = 200_000
#: Barycentric coordinates this far below 0 still count as inside (no cracks between neighbours).
_INSIDE_TOLERANCE = 1e-5
#: Axis names accepted for ``up``.
AXES = "xyz"
#: What a picture's file name ends with.
PNG_SUFFIXES = (".png",)


def display_copy(mesh: Mesh, labels: np.ndarray | None,
                 max_faces: int = DISPLAY_FACES) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The mesh to draw: the mesh itself when small enough, else a simplified copy.

    A larger mesh is simplified by vertex clustering (Rossignac and Borrel): its vertices are
    merged into their means over the cells of a grid sized for about ``max_faces`` triangles, and
    each triangle left (not collapsed, not repeated) keeps the label of the full-mesh triangle it
    came from. For pictures this is as good as quadric decimation and an order of magnitude faster
    (0.3 s against 2.1 s of CPU for 1.1M faces), and the labels come across exactly, region
    boundaries as crisp as the cells allow.

    Parameters
    ----------
    mesh : Mesh
    labels : (mesh.n_source_faces,) int array, optional
        One label per file face, integers >= 0.
    max_faces : int
        Largest triangle count returned; a larger mesh is simplified to at most this many
        (usually 60 to 100 % of it).

    Returns
    -------
    vertices : (n, 3) float32 array
    triangles : (t, 3) int32 array
    triangle_labels : (t,) int64 array or None
        ``None`` when ``labels`` is.

    Raises
    ------
    MultinmfError
        ``labels`` does not have one non-negative integer per file face, or ``max_faces`` < 1.
    """
    per_triangle = None if labels is None else triangle_labels(mesh, labels)
    check_integer("max_faces", max_faces, 1)
    if mesh.n_faces <= max_faces:
        return mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32), per_triangle
    vertices, triangles, origin = _cluster_vertices(mesh, max_faces)
    return (vertices.astype(np.float32), triangles.astype(np.int32),
            None if per_triangle is None else per_triangle[origin])


def _cluster_vertices(mesh: Mesh, max_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering on a grid for at most ``max_faces`` triangles: (n, 3) float64 vertices,
    (t, 3) int64 triangles and, for each, the (t,) index of the triangle of ``mesh`` it came from.

    The first grid has cells of ``_CLUSTER_FACES_PER_CELL`` times the area per triangle sought; a
    result over ``max_faces`` is redone on a coarser grid (unless that leaves none). Unlike :mod:`multinmf.decimate`'s
    clustering (which keeps the two sides of a thin part apart for the segmentation), every vertex
    of a cell merges: a picture may fold a thin sheet into one.
    """
    cell_size = max(np.sqrt(_CLUSTER_FACES_PER_CELL * _surface_area(mesh) / max_faces),
                    float(np.ptp(mesh.vertices, axis=0).max()) / _MAX_CELLS_ACROSS)
    group, origin = _merge_in_cells(mesh, cell_size)
    while len(origin) > max_faces:
        cell_size *= 1.05 * np.sqrt(len(origin) / max_faces)
        coarser = _merge_in_cells(mesh, cell_size)
        if len(coarser[1]) == 0:  # a handful of cells would swallow every triangle
            break
        group, origin = coarser
    V = mesh.vertices
    used, triangles = np.unique(group[mesh.faces[origin]], return_inverse=True)
    count = np.bincount(group)[used]
    means = np.stack([np.bincount(group, V[:, k])[used] for k in range(3)], axis=1) / count[:, None]
    return means, triangles.reshape(-1, 3), origin


def _surface_area(mesh: Mesh) -> float:
    """Area of ``mesh`` (length unit squared), from a regular sample of up to ``_AREA_SAMPLES``
    triangles (plenty for a cell size; all of them would cost more than the clustering)."""
    sample = mesh.faces[:: max(1, mesh.n_faces // _AREA_SAMPLES)]
    a, b, c = (mesh.vertices[sample[:, i]] for i in range(3))
    return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()) * mesh.n_faces / len(sample)


def _merge_in_cells(mesh: Mesh, cell_size: float) -> tuple[np.ndarray, np.ndarray]:
    """The (n,) grid cell of each vertex (numbered 0..) for cells ``cell_size`` wide, and the
    (t,) triangles of ``mesh`` that neither collapse nor repeat an earlier one once merged."""
    V = mesh.vertices
    cell = np.floor((V - V.min(axis=0)) / cell_size).astype(np.int64)
    dims = cell.max(axis=0) + 1
    _, group = np.unique((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2], return_inverse=True)
    group = group.reshape(-1)
    merged = group[mesh.faces]
    alive = np.flatnonzero((merged[:, 0] != merged[:, 1]) & (merged[:, 1] != merged[:, 2])
                           & (merged[:, 2] != merged[:, 0]))
    _, first = np.unique(np.sort(merged[alive], axis=1), axis=0, return_index=True)
    return group, alive[np.sort(first)]


def triangle_labels(mesh: Mesh, labels: np.ndarray) -> np.ndarray:
    """(mesh.n_faces,) int64 labels, one per triangle, from ``labels``, one per file face.

    Raises ``MultinmfError`` when ``labels`` has not ``mesh.n_source_faces`` integers >= 0.
    """
    labels = np.asarray(labels)
    if labels.ndim != 1 or len(labels) != mesh.n_source_faces:
        raise MultinmfError(f"{mesh.name}: {labels.size} labels for the {mesh.n_source_faces} faces")
    if not np.issubdtype(labels.dtype, np.integer):
        raise MultinmfError(f"{mesh.name}: labels must be integers, got {labels.dtype}")
    if labels.min(initial=0) < 0:
        raise MultinmfError(f"{mesh.name}: labels must be >= 0, found {labels.min()}")
    return labels.astype(np.int64, copy=False)[mesh.face_origin]


def up_axis(vertices: np.ndarray) -> int:
    """Guess which coordinate axis points up: 0 (x), 1 (y) or 2 (z).

    The extents alone cannot tell (a standing figure is tallest, a cup or a teapot is not; an ant
    or a horse is longest along its body), so the guess asks on which side the mesh would
    *stand*: for each of the six axis directions, the vertices within :data:`BASE_SLAB` of the
    extreme on that side form a base, and the base counts when the centre of the vertices lies
    above it (inside its convex hull); its score is the hull's area over the bounding box's
    cross-section. Scores are weighted by how common each axis is as "up" in mesh files
    (:data:`UP_PRIOR`: y, then z, rarely x), and the best weighted score wins. A mesh with no
    base worth :data:`MIN_BASE` (a dolphin, a bird) is taken to be y-up, the usual convention.
    Only the axis is returned, not its sign: pictures are drawn with the axis's positive
    direction up.

    Parameters
    ----------
    vertices : (n, 3) float array
    """
    points = np.asarray(vertices, dtype=np.float64)
    points = points[:: max(1, len(points) // _UP_SAMPLES)]
    extent = np.ptp(points, axis=0)
    if np.count_nonzero(extent) < 3:
        return 1
    centre = points.mean(axis=0)
    scores = np.array([UP_PRIOR[axis] * max(_base_score(points, centre, extent, axis, side) for side in (-1, 1))
                       for axis in range(3)])
    return int(np.argmax(scores)) if scores.max() >= MIN_BASE else 1


def _base_score(points: np.ndarray, centre: np.ndarray, extent: np.ndarray, axis: int, side: int) -> float:
    """How well ``points`` (n, 3) stand on their ``side`` (-1: lowest, +1: highest) along ``axis``:
    the area of the base's convex hull over the bounding box's cross-section, 0 when ``centre``
    is not above the base."""
    from scipy.spatial import ConvexHull, QhullError

    height = points[:, axis] * side
    across = [other for other in range(3) if other != axis]
    base = points[height >= height.max() - BASE_SLAB * extent[axis]][:, across]
    try:
        hull = ConvexHull(base)
    except (QhullError, ValueError):  # fewer than 3 points, or all on a line
        return 0.0
    if np.any(hull.equations[:, :2] @ centre[across] + hull.equations[:, 2] > 0):
        return 0.0
    return float(hull.volume / (extent[across[0]] * extent[across[1]]))


def resolve_up(up: int | str | None, vertices: np.ndarray) -> int:
    """The up axis from ``up`` (0-2, ``"x"``, ``"y"``, ``"z"``, or None to guess with :func:`up_axis`).

    Raises ``ParameterError`` when ``up`` names no axis.
    """
    if up is None:
        return up_axis(vertices)
    if isinstance(up, str) and up.lower() in AXES and len(up) == 1:
        return AXES.index(up.lower())
    if isinstance(up, (int, np.integer)) and not isinstance(up, bool) and 0 <= up <= 2:
        return int(up)
    raise ParameterError(f"up must be x, y, z or 0, 1, 2, got {up!r}")


def caption_text(mesh: Mesh, labels: np.ndarray | None = None, k: int | None = None) -> str:
    """The default caption, e.g. ``"bunny.obj · k = 6 · 6 regions · 69,451 faces"``: the file name
    of ``mesh``, ``k`` (segments asked for) if given, the number of distinct ``labels`` (one per
    file face) if given, and the number of file faces."""
    parts = [os.path.basename(mesh.name)]
    if k is not None:
        parts.append(f"k = {k}")
    if labels is not None:
        n_regions = len(np.unique(labels))
        parts.append(f"{n_regions} region{'s' if n_regions != 1 else ''}")
    parts.append(f"{mesh.n_source_faces:,} faces")
    return " · ".join(parts)


def render_png(path: str | os.PathLike, mesh: Mesh, labels: np.ndarray | None = None, *,
               up: int | str | None = None, caption: str | None = None, width: int = 1600) -> None:
    """Write a picture of ``mesh`` (:func:`render_image`) as a PNG file, atomically.

    ``path`` is replaced only once the picture is complete; ``mesh``, ``labels``, ``up``,
    ``caption`` and ``width`` are as for :func:`render_image`.

    Raises
    ------
    MultinmfError
        Bad labels, ``up`` or ``width``, or the file cannot be written.
    """
    from PIL import Image

    image = Image.fromarray(render_image(mesh, labels, up=up, caption=caption, width=width))
    with atomic_open(path, "wb") as handle:
        image.save(handle, format="PNG", optimize=False)


def render_image(mesh: Mesh, labels: np.ndarray | None = None, *, up: int | str | None = None,
                 caption: str | None = None, width: int = 1600) -> np.ndarray:
    """Draw ``mesh`` from the four :data:`VIEWS`, side by side, with a caption line on top.

    Parameters
    ----------
    mesh : Mesh
    labels : (mesh.n_source_faces,) int array, optional
        One label per file face, integers >= 0; label ``i`` is drawn in colour ``i`` of
        :func:`multinmf.colors.label_colors`, as in the coloured mesh files. Without labels the
        mesh is drawn in :data:`NEUTRAL`.
    up : {0, 1, 2, "x", "y", "z"}, optional
        The axis drawn upwards; guessed with :func:`up_axis` when omitted.
    caption : str, optional
        Text of the caption line; :func:`caption_text` when omitted, none when ``""``.
    width : int
        Width of the picture in pixels, :data:`MIN_WIDTH` to :data:`MAX_WIDTH`.

    Returns
    -------
    (height, width, 3) uint8 array
        RGB on a :data:`BACKGROUND` ground.

    Raises
    ------
    MultinmfError
        Bad labels, ``up`` or ``width``.
    """
    check_integer("width (pixels)", width, MIN_WIDTH, MAX_WIDTH)
    up = resolve_up(up, mesh.vertices)
    safe = mesh.normalized  # centred, so that float32 keeps the detail of a mesh far from the origin
    centre = (safe.vertices.min(axis=0) + safe.vertices.max(axis=0)) / 2.0
    safe = Mesh(safe.vertices - centre, safe.faces, safe.face_origin, safe.n_source_faces, safe.name)
    vertices, triangles, per_triangle = display_copy(safe, labels, PICTURE_FACES)
    colors = _triangle_colors(per_triangle, len(triangles))
    panel_width = width // len(VIEWS)
    rotations = [_view_rotation(up, azimuth, elevation, vertices) for azimuth, elevation in VIEWS]
    scale, panel_height = _layout(vertices, rotations, panel_width)
    panels = [_draw_view(vertices @ rotation.T, triangles, colors, scale, panel_height, panel_width)
              for rotation in rotations]
    image = np.full((panel_height, width, 3), BACKGROUND, dtype=np.uint8)
    image[:, : panel_width * len(VIEWS)] = np.concatenate(panels, axis=1)
    text = caption_text(mesh, labels) if caption is None else caption
    return _with_caption(image, text) if text else image


def _triangle_colors(per_triangle: np.ndarray | None, n_triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """(t, 3) float64 RGB (0-255) and (t,) int64 label per triangle (all 0 without labels)."""
    if per_triangle is None:
        return np.tile(np.array(NEUTRAL, dtype=np.float64), (n_triangles, 1)), np.zeros(n_triangles, np.int64)
    return colors_of(per_triangle).astype(np.float64), per_triangle


def _view_rotation(up: int, azimuth: float, elevation: float, vertices: np.ndarray) -> np.ndarray:
    """(3, 3) rotation from world to camera coordinates (x right, y up, z towards the viewer).

    At azimuth 0 the camera looks along the horizontal axis of smaller extent, at the broad side.
    """
    extent = np.ptp(vertices, axis=0)
    horizontal = [axis for axis in range(3) if axis != up]
    toward = min(horizontal, key=lambda axis: extent[axis])
    up_vector, toward_vector = np.eye(3)[up], np.eye(3)[toward]
    base = np.stack([np.cross(up_vector, toward_vector), up_vector, toward_vector])
    a, e = np.radians(azimuth), np.radians(elevation)
    turn = np.array([[np.cos(a), 0.0, -np.sin(a)], [0.0, 1.0, 0.0], [np.sin(a), 0.0, np.cos(a)]])
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(e), -np.sin(e)], [0.0, np.sin(e), np.cos(e)]])
    return tilt @ turn @ base


def _layout(vertices: np.ndarray, rotations: list[np.ndarray], panel_width: int) -> tuple[float, int]:
    """The scale (pixels per length unit) shared by all views and the panels' height (pixels):
    every view fits a panel ``panel_width`` wide with :data:`MARGIN` free around it, the panels as
    tall as the tallest view needs, at most :data:`MAX_ASPECT` times their width."""
    spans = np.array([np.ptp(vertices @ rotation[:2].T, axis=0) for rotation in rotations], dtype=np.float64)
    widest, tallest = spans.max(axis=0)  # both > 0: the views from above see every surface's breadth
    room = (1.0 - 2.0 * MARGIN) * panel_width
    scale = min(room / widest, MAX_ASPECT * room / tallest)
    return float(scale), int(np.ceil(tallest * scale + 2.0 * MARGIN * panel_width))


def _draw_view(points: np.ndarray, triangles: np.ndarray, colors: tuple[np.ndarray, np.ndarray],
               scale: float, height: int, width: int) -> np.ndarray:
    """One view: (height, width, 3) uint8 RGB of the mesh at camera coordinates ``points`` (n, 3),
    centred, ``scale`` pixels per length unit; drawn ``SUPERSAMPLE`` times larger, then averaged."""
    rows, columns, pixels = height * SUPERSAMPLE, width * SUPERSAMPLE, scale * SUPERSAMPLE
    centre = (points[:, :2].min(axis=0) + points[:, :2].max(axis=0)) / 2.0
    x = (points[:, 0] - centre[0]) * pixels + columns / 2.0
    y = rows / 2.0 - (points[:, 1] - centre[1]) * pixels
    face = _rasterise(x.astype(np.float64), y.astype(np.float64), points[:, 2].astype(np.float64), triangles,
                      rows, columns)
    rgb, region = colors
    shaded = np.concatenate([rgb * _lambert(points, triangles, pixels)[:, None], [BACKGROUND]])
    image = shaded[face].reshape(rows, columns, 3)
    image[_outlines(np.where(face >= 0, region[face], -1).reshape(rows, columns))] = OUTLINE
    image = image.reshape(height, SUPERSAMPLE, width, SUPERSAMPLE, 3).mean(axis=(1, 3))
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def _lambert(points: np.ndarray, triangles: np.ndarray, pixels: float) -> np.ndarray:
    """(t,) brightness factors in [AMBIENT, 1] of the triangles under :data:`LIGHT`.

    Two-sided: normals pointing away from the viewer are turned round (files disagree on
    orientation). Triangles of :data:`FACET_PIXELS` or more pixels (``pixels`` per length unit)
    are lit flat, showing facets and creases; smaller ones take the mean normal of their corners,
    so that the noise of scans and of simplification does not speckle a smooth-looking surface.
    """
    a, b, c = (points[triangles[:, i]].astype(np.float64) for i in range(3))
    normals = np.cross(b - a, c - a)  # length: twice the area
    normals *= np.where(normals[:, 2] < 0, -1.0, 1.0)[:, None]
    corners = np.zeros((len(points), 3))
    for k in range(3):
        corners[:, k] = sum(np.bincount(triangles[:, i], normals[:, k], len(points)) for i in range(3))
    smooth = corners[triangles].sum(axis=1)
    smooth *= np.where(smooth[:, 2] < 0, -1.0, 1.0)[:, None]
    flat_weight = np.clip(0.5 * normals[:, 2] * pixels**2 / FACET_PIXELS, 0.0, 1.0)[:, None]
    shading = flat_weight * _unit(normals) + (1.0 - flat_weight) * _unit(smooth)
    return AMBIENT + (1.0 - AMBIENT) * np.clip(_unit(shading) @ LIGHT, 0.0, 1.0)


def _unit(vectors: np.ndarray) -> np.ndarray:
    """(t, 3) ``vectors`` scaled to length 1 (zero vectors stay zero)."""
    length = np.linalg.norm(vectors, axis=1)
    return vectors / np.where(length > 0, length, 1.0)[:, None]


def _outlines(region: np.ndarray) -> np.ndarray:
    """(h, w) bool: pixels next to a pixel of another region or of the background (-1)."""
    across, down = region[:, 1:] != region[:, :-1], region[1:] != region[:-1]
    edge = np.zeros(region.shape, dtype=bool)
    edge[:, 1:] |= across
    edge[:, :-1] |= across
    edge[1:] |= down
    edge[:-1] |= down
    return edge & (region >= 0)


def _rasterise(x: np.ndarray, y: np.ndarray, z: np.ndarray, triangles: np.ndarray,
               height: int, width: int) -> np.ndarray:
    """Z-buffer rasterisation: (height * width,) int64, the nearest triangle at each pixel, -1 for none.

    ``x``, ``y`` (n,) are the vertices in pixels (y downwards; pixel (i, j) has its centre at
    (j + 0.5, i + 0.5)), ``z`` (n,) their depth, larger nearer to the viewer. Every triangle is
    tested at each pixel centre of its bounding box (all triangles of a chunk at once, laid out
    with ``np.repeat``); a centre inside gets the triangle's interpolated depth, and the largest
    depth at a pixel wins.
    """
    planes, x0, y0, box_width, counts = _triangle_setup(x, y, z, triangles, height, width)
    depth = np.full(height * width, -np.inf, dtype=np.float32)
    hits = []
    for tri, dx, dy in _candidates(box_width, counts):
        c = planes[:, tri]  # rows: (w_a, w_b, depth) as c0 * dx + c1 * dy + c2 over the box
        w_a = c[0] * dx + c[1] * dy + c[2]
        w_b = c[3] * dx + c[4] * dy + c[5]
        inside = (w_a >= -_INSIDE_TOLERANCE) & (w_b >= -_INSIDE_TOLERANCE) & (w_a + w_b <= 1.0 + _INSIDE_TOLERANCE)
        tri, dx, dy = tri[inside], dx[inside], dy[inside]
        nearness = c[6, inside] * dx + c[7, inside] * dy + c[8, inside]
        pixel = (y0[tri] + dy.astype(np.int64)) * width + x0[tri] + dx.astype(np.int64)
        np.maximum.at(depth, pixel, nearness)
        hits.append((tri, pixel, nearness))
    face = np.full(height * width, -1, dtype=np.int64)
    for tri, pixel, nearness in hits:
        front = nearness >= depth[pixel]
        face[pixel[front]] = tri[front]
    return face


def _triangle_setup(x: np.ndarray, y: np.ndarray, z: np.ndarray, triangles: np.ndarray, height: int,
                    width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`_rasterise` needs of each triangle: (9, t) float32 planes, the first two
    barycentric coordinates and the depth as ``c0 * dx + c1 * dy + c2`` at (dx, dy) pixels from the
    first pixel centre of its bounding box (small numbers: float32 is exact enough); the (t,) int64
    first column and row of the box (clipped to the image), its width and its pixel count (0 for
    triangles seen edge-on or covering no pixel centre)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    x0 = np.maximum(np.ceil(np.minimum(np.minimum(x[a], x[b]), x[c]) - 0.5), 0)
    x1 = np.minimum(np.floor(np.maximum(np.maximum(x[a], x[b]), x[c]) - 0.5), width - 1)
    y0 = np.maximum(np.ceil(np.minimum(np.minimum(y[a], y[b]), y[c]) - 0.5), 0)
    y1 = np.minimum(np.floor(np.maximum(np.maximum(y[a], y[b]), y[c]) - 0.5), height - 1)
    # corners relative to the first pixel centre of the box
    xa, xb, xc = (x[i] - x0 - 0.5 for i in (a, b, c))
    ya, yb, yc = (y[i] - y0 - 0.5 for i in (a, b, c))
    area = (xb - xa) * (yc - ya) - (xc - xa) * (yb - ya)
    safe = np.where(area != 0, area, 1.0)
    # barycentric weight of a at (dx, dy): ((xb - dx)(yc - dy) - (xc - dx)(yb - dy)) / area, linear in dx, dy
    w_a = np.stack([(yb - yc) / safe, (xc - xb) / safe, (xb * yc - xc * yb) / safe])
    w_b = np.stack([(yc - ya) / safe, (xa - xc) / safe, (xc * ya - xa * yc) / safe])
    w_c = np.stack([-w_a[0] - w_b[0], -w_a[1] - w_b[1], 1.0 - w_a[2] - w_b[2]])
    depth = w_a * z[a] + w_b * z[b] + w_c * z[c]
    planes = np.concatenate([w_a, w_b, depth]).astype(np.float32)
    box_width = np.maximum(x1 - x0 + 1, 0)
    counts = np.where(area != 0, box_width * np.maximum(y1 - y0 + 1, 0), 0)
    return planes, x0.astype(np.int64), y0.astype(np.int64), box_width.astype(np.int64), counts.astype(np.int64)


def _candidates(box_width: np.ndarray, counts: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every pixel of every triangle's bounding box, in chunks of about ``_CHUNK_PIXELS``:
    (triangle, column and row within the box as float32), each (N,)."""
    drawn = np.flatnonzero(counts)
    for block in weighted_blocks(counts[drawn], _CHUNK_PIXELS):
        n = counts[drawn[block]]
        tri = np.repeat(drawn[block], n)
        local = np.arange(len(tri)) - np.repeat(np.cumsum(n) - n, n)
        row, column = np.divmod(local, box_width[tri])
        yield tri, column.astype(np.float32), row.astype(np.float32)


def _with_caption(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` (h, w, 3) uint8 with a strip above it holding ``text`` in :data:`OUTLINE`."""
    from PIL import Image, ImageDraw, ImageFont

    width = image.shape[1]
    size = max(14, width // 64)
    strip = Image.new("RGB", (width, int(size * 1.8)), BACKGROUND)
    ImageDraw.Draw(strip).text((size // 2, int(size * 0.4)), text, fill=OUTLINE,
                               font=ImageFont.load_default(size=size))
    return np.concatenate([np.asarray(strip), image], axis=0)
