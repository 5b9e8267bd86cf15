"""A self-contained HTML page to look at a mesh's segmentations in a browser, offline.

:func:`write_viewer` writes one HTML file holding everything it needs: three.js (vendored from
the npm package ``three``, MIT licence, in ``viewer_assets/three/``) inlined as ``data:`` URLs
of an import map (a page opened from ``file://`` may not load module files beside it), the
page's own script (``viewer_assets/viewer.js``), and the mesh. A large mesh is shown through its
display copy (:func:`multinmf.render.display_copy`), so the page stays a few megabytes whatever
the mesh's size; region sizes and areas are those of the full mesh.

The mesh goes in as base64 arrays: float32 positions (centred, scaled to a unit bounding-box
diagonal), uint32 triangles and, per labeling, one uint8, uint16 or uint32 region index per
triangle. Label ``i`` has colour ``i`` of :func:`multinmf.colors.label_colors`, as in the
labelled mesh files (:mod:`multinmf.formats`).
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
from dataclasses import replace
from importlib import resources
from typing import Any, Sequence

import numpy as np

from .colors import colors_of
from .errors import ParameterError
from .fileio import atomic_open
from .mesh import Mesh
from .render import DISPLAY_FACES, display_copy, up_axis

#: The page's modules: import-map specifier -> file in ``viewer_assets/three/``.
THREE_MODULES = {
    "three/core": "three.core.min.js",
    "three": "three.module.min.js",
    "three/addons/controls/OrbitControls.js": "OrbitControls.js",
}
#: Relative imports inside the vendored files, renamed to import-map specifiers: a module loaded
#: from a ``data:`` URL has no base URL to resolve a relative specifier against.
_RENAMED_IMPORTS = {'"./three.core.min.js"': '"three/core"'}
#: First view of the mesh (degrees): azimuth about the up axis from the broad side (as the front
#: view of :mod:`multinmf.render`), and elevation above the horizon.
VIEW_AZIMUTH, VIEW_ELEVATION = 30.0, 20.0
#: Placeholders of ``viewer.html``.
_SLOT = re.compile(r"@(TITLE|IMPORTMAP|DATA|APP)@")


#: Names the page may have (any other output name is refused: it would not open as a page).
HTML_SUFFIXES = (".html", ".htm")


def write_viewer(path: str | os.PathLike, mesh: Mesh, labelings: Sequence[tuple[str, np.ndarray]], *,
                 title: str | None = None, max_faces: int = DISPLAY_FACES) -> None:
    """Write a self-contained HTML page showing ``mesh`` coloured by each of ``labelings``.

    The page rotates and zooms the mesh, tells a clicked region's id, face count and area, hides
    and shows regions from a legend, and, for several labelings, switches between them with a
    slider. It needs no network.

    Parameters
    ----------
    path : path-like
        The HTML file, written atomically (:func:`multinmf.fileio.atomic_open`).
    mesh : Mesh
    labelings : sequence of (str, (mesh.n_source_faces,) int array)
        A name for the slider (such as ``"k = 6"``) and one label per file face.
    title : str, optional
        Heading and window title; the mesh's file name by default.
    max_faces : int
        Meshes with more triangles are shown through a decimated display copy of about this many.

    Raises
    ------
    ParameterError
        No labeling, or labels that are not one integer per file face.
    MultinmfError
        The file cannot be written.
    """
    page = viewer_page(mesh, labelings, title=title, max_faces=max_faces)
    with atomic_open(path, "w") as handle:
        handle.write(page)


def viewer_page(mesh: Mesh, labelings: Sequence[tuple[str, np.ndarray]], *, title: str | None = None,
                max_faces: int = DISPLAY_FACES) -> str:
    """The HTML text :func:`write_viewer` writes (same parameters)."""
    checked = [(str(name), _checked_labels(mesh, name, labels)) for name, labels in labelings]
    if not checked:
        raise ParameterError(f"{mesh.name}: the viewer needs at least one labeling")
    title = os.path.basename(mesh.name) if title is None else title
    data = _page_data(mesh, checked, max_faces)
    template = _asset("viewer.html")
    slots = {"TITLE": html.escape(title), "IMPORTMAP": _script_json({"imports": _import_map()}),
             "DATA": _script_json(data), "APP": _asset("viewer.js")}
    return _SLOT.sub(lambda match: slots[match.group(1)], template)


def _page_data(mesh: Mesh, labelings: Sequence[tuple[str, np.ndarray]], max_faces: int) -> dict[str, Any]:
    """What the page shows, as JSON-ready values.

    Parameters
    ----------
    mesh : Mesh
    labelings : sequence of (str, (mesh.n_source_faces,) int64 array)
    max_faces : int
        Triangle bound of the display copy.

    Returns
    -------
    dict
        ``mesh`` (name, file ``faces``, ``triangles``, ``display_triangles``, total ``area``),
        ``view`` (``up`` and ``front`` directions), ``positions`` and ``triangles`` (base64
        float32 / uint32) and ``labelings``: per labeling its ``name``, ``labels`` (base64 region
        index per display triangle, of type ``dtype``) and ``regions`` (``ids``, ``colors`` as
        ``#rrggbb``, ``faces`` counted in file faces and ``areas`` in the mesh's unit squared).
    """
    regions = [_regions(mesh, labels) for _, labels in labelings]
    vertices, triangles, shown = _display(mesh, [region_of_face for _, region_of_face in regions], max_faces)
    return {
        "mesh": {"name": mesh.name, "faces": mesh.n_source_faces, "triangles": mesh.n_faces,
                 "display_triangles": len(triangles), "area": float(mesh.face_areas.sum())},
        "view": _view(mesh.vertices),
        "positions": _base64(vertices.astype("<f4")),
        "triangles": _base64(triangles.astype("<u4")),
        "labelings": [_labeling(name, table, index) for (name, _), (table, _), index in zip(labelings, regions, shown)],
    }


def _labeling(name: str, regions: dict[str, list], index: np.ndarray) -> dict[str, Any]:
    """One labeling of the page: its name, its region table, and the (t,) region index of each display
    triangle in the smallest unsigned type that holds it."""
    dtype = next(np.dtype(t) for t in ("u1", "<u2", "<u4") if len(regions["ids"]) <= np.iinfo(t).max + 1)
    return {"name": name, "regions": regions, "dtype": dtype.name, "labels": _base64(index.astype(dtype))}


def _checked_labels(mesh: Mesh, name: Any, labels: np.ndarray) -> np.ndarray:
    """``labels`` as (n_source_faces,) int64, or a ParameterError naming the labeling (labels are
    colour indices: integers from 0)."""
    labels = np.asarray(labels)
    if labels.ndim != 1 or len(labels) != mesh.n_source_faces:
        raise ParameterError(f"{mesh.name}: labeling {name!r} has {labels.size} labels for "
                             f"{mesh.n_source_faces} faces")
    if not (np.issubdtype(labels.dtype, np.integer) or labels.dtype == bool):
        raise ParameterError(f"{mesh.name}: labeling {name!r} has {labels.dtype} labels, not integers")
    if labels.min(initial=0) < 0:
        raise ParameterError(f"{mesh.name}: labeling {name!r} has a negative label ({labels.min()})")
    return labels.astype(np.int64)


def _regions(mesh: Mesh, labels: np.ndarray) -> tuple[dict[str, list], np.ndarray]:
    """The region table of one labeling (ids, colours, face counts, areas) and each file face's
    region index (the rank of its label among the labeling's distinct labels)."""
    ids, region_of_face, faces = np.unique(labels, return_inverse=True, return_counts=True)
    areas = np.bincount(region_of_face[mesh.face_origin], weights=mesh.face_areas, minlength=len(ids))
    colors = [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in colors_of(ids).tolist()]
    table = {"ids": ids.tolist(), "colors": colors, "faces": faces.tolist(), "areas": areas.tolist()}
    return table, region_of_face.reshape(-1)


def _display(mesh: Mesh, region_of_face: list[np.ndarray],
             max_faces: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Display copy of the mesh, centred and scaled to a unit bounding-box diagonal: (n, 3) float32
    vertices, (t, 3) int32 triangles and, per labeling, (t,) region indices.

    The display copy carries each file face's index as its label, so that one copy serves every
    labeling: each display triangle takes the regions of the file face it was given.
    """
    low, high = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    diagonal = float(np.linalg.norm(high - low))
    scale = diagonal if np.isfinite(diagonal) and diagonal > 0 else 1.0
    unit = replace(mesh, vertices=(mesh.vertices - (low + high) / 2) / scale)
    vertices, triangles, source_face = display_copy(unit, np.arange(mesh.n_source_faces), max_faces)
    return vertices, triangles, [regions[source_face] for regions in region_of_face]


def _view(vertices: np.ndarray) -> dict[str, list[float]]:
    """The camera's up direction and the direction from the mesh to the camera at the first view."""
    up = up_axis(vertices)
    extent = np.ptp(vertices, axis=0)
    horizontal = [axis for axis in range(3) if axis != up]
    front = min(horizontal, key=lambda axis: extent[axis])
    up_vector, front_vector = np.eye(3)[up], np.eye(3)[front]
    side = np.cross(up_vector, front_vector)
    azimuth, elevation = np.radians(VIEW_AZIMUTH), np.radians(VIEW_ELEVATION)
    direction = (np.cos(elevation) * (np.cos(azimuth) * front_vector + np.sin(azimuth) * side)
                 + np.sin(elevation) * up_vector)
    return {"up": up_vector.tolist(), "front": direction.tolist()}


def _base64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def _import_map() -> dict[str, str]:
    """Import-map entries: each vendored module as a base64 ``data:`` URL."""
    entries = {}
    for specifier, filename in THREE_MODULES.items():
        text = _asset(f"three/{filename}")
        for old, new in _RENAMED_IMPORTS.items():
            text = text.replace(old, new)
        entries[specifier] = "data:text/javascript;base64," + base64.b64encode(text.encode("utf-8")).decode("ascii")
    return entries


def _script_json(value: Any) -> str:
    """JSON to put inside a ``<script>`` element: ``<`` escaped, so that no ``</script>`` ends it early."""
    return json.dumps(value, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")


def _asset(name: str) -> str:
    return resources.files(__package__).joinpath("viewer_assets", *name.split("/")).read_text(encoding="utf-8")
