"""Shape diameter function (Shapira, Shamir & Cohen-Or 2008): the local thickness of the volume
under every face.

From each face a cone of :data:`N_RAYS` rays (:data:`CONE_ANGLE` degrees wide) is cast against
the face's normal, into the volume. The distances to the first face each ray hits from the
inside are kept within one standard deviation of their median and averaged, weighted by the
cosine of each ray to the inward normal. Faces whose rays leave the volume unhit (holes, a
flipped face) take the mean of their neighbours' values.

Rays are cast by Embree through ``embreex`` (a 3000-face proxy: about 0.05 s for its 90,000 rays;
a 30,000-face mesh 0.9 s).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from .errors import MultinmfError
from .mesh import Mesh

#: Rays per face and the full opening angle of their cone, in degrees (the paper's values).
N_RAYS = 30
CONE_ANGLE = 120.0
#: Rays start this fraction of the bounding diagonal inside the face (no hit on the face itself).
_OFFSET = 1e-6
#: Neighbour-averaging passes over the log SDF on the dual graph (a light smoothing of the
#: ray-sampling noise; the paper smooths too).
SMOOTHING_PASSES = 2
#: Passes that spread values from the faces with hits into those without; faces farther away
#: take the median.
_FILL_PASSES = 50


def cone_directions(n_rays: int = N_RAYS, angle: float = CONE_ANGLE) -> np.ndarray:
    """(n_rays, 3) unit directions spread evenly (a Fibonacci spiral in area) over the cap of
    half-angle ``angle / 2`` around +z."""
    k = np.arange(n_rays) + 0.5
    z = 1.0 - (1.0 - np.cos(np.radians(angle / 2))) * k / n_rays
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents of every unit normal, (m, 3) each."""
    helper = np.eye(3)[np.argmin(np.abs(normals), axis=1)]
    t1 = np.cross(normals, helper)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1), 1e-300)[:, None]
    return t1, np.cross(normals, t1)


def _first_hits(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(r,) int index of the first face hit by each ray of unit ``directions``, -1 for a miss.

    Embree works in float32, so the scene is moved to the origin and scaled to a unit box first
    (as trimesh does), which keeps the precision of the hits the same at any scale."""
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError as err:
        raise MultinmfError(f"the thickness term casts rays with embreex ({err}): pip install embreex, "
                            "or leave the term out (--thickness 0)") from None
    low = vertices.min(axis=0)
    scale = 1.0 / (float(np.ptp(vertices, axis=0).max()) or 1.0)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene=scene, vertices=((vertices - low) * scale).astype(np.float32), indices=faces.astype(np.int32))
    return np.asarray(scene.run(((origins - low) * scale).astype(np.float32), directions.astype(np.float32)),
                      dtype=np.int64)


def shape_diameter(mesh: Mesh, graph: Any, n_rays: int = N_RAYS, angle: float = CONE_ANGLE) -> np.ndarray:
    """(m,) float64 SDF of every face, in the mesh's length unit.

    The mesh's orientation is read from its signed volume: if it is negative (normals inward),
    the rays are cast along the normals instead. Over ``graph`` (the mesh's
    :class:`multinmf.graph.DualGraph`) faces without a valid hit take their neighbours' mean and
    the log SDF is smoothed by :data:`SMOOTHING_PASSES` neighbour-averaging passes (faces without
    neighbours take the median).
    """
    V, F = mesh.vertices, mesh.faces
    m = len(F)
    c, n, area = mesh.face_centroids, mesh.face_normals, mesh.face_areas
    if m == 0:
        return np.zeros(0)
    diagonal = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) or 1.0
    volume = float(np.einsum("ij,ij->", c, n * area[:, None])) / 3.0
    inward = -n if volume >= 0 else n
    t1, t2 = _frames(inward)
    cone = cone_directions(n_rays, angle)  # (r, 3): x, y tangent, z inward
    directions = (cone[None, :, 0, None] * t1[:, None] + cone[None, :, 1, None] * t2[:, None]
                  + cone[None, :, 2, None] * inward[:, None]).reshape(-1, 3)
    origins = np.repeat(c + _OFFSET * diagonal * inward, n_rays, axis=0)
    hit = _first_hits(V, F, origins, directions)
    # distance along the ray to the plane of the face hit; only hits leaving the volume count
    # (the hit face's outward normal along the ray), so rays through a crack are not kept
    ok = hit >= 0
    h = np.where(ok, hit, 0)
    outward_hit = -inward[h]
    along = np.einsum("ij,ij->i", directions, outward_hit)
    depth = np.einsum("ij,ij->i", c[h] - origins, outward_hit)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = depth / along
    ok &= (along > 1e-6) & np.isfinite(t) & (t > 0)
    t = np.where(ok, t, np.nan).reshape(m, n_rays)
    # keep the distances within one standard deviation of the median, cosine-weighted mean
    with warnings.catch_warnings():  # faces without a hit: all-NaN rows, whose NaN is wanted
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(t, axis=1)
        spread = np.nanstd(t, axis=1)
    keep = np.abs(t - median[:, None]) <= spread[:, None] + 1e-12 * diagonal
    weight = np.where(keep, cone[None, :, 2], 0.0)
    total = weight.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        sdf = (np.where(keep, t, 0.0) * weight).sum(axis=1) / total
    valid = total > 0
    if not valid.any():
        return np.full(m, diagonal)
    if len(graph.pairs) == 0:
        sdf[~valid] = np.median(sdf[valid])
        return sdf
    return np.exp(_smooth_log(np.log(np.where(valid, sdf, 1.0)), valid, graph))


def _smooth_log(log_sdf: np.ndarray, valid: np.ndarray, graph: Any) -> np.ndarray:
    """Fill the invalid faces from their neighbours, then average each face with its neighbours
    :data:`SMOOTHING_PASSES` times (values in log scale)."""
    A = graph.adjacency()
    x, known = log_sdf.copy(), valid.astype(np.float64)
    x[~valid] = 0.0
    for _ in range(_FILL_PASSES):  # fill: mean of the known neighbours, spreading inwards
        if known.all():
            break
        count = A @ known
        fill = (known == 0) & (count > 0)
        if not fill.any():  # the rest has no known neighbour: it takes the median below
            break
        x[fill] = (A @ (x * known))[fill] / count[fill]
        known[fill] = 1.0
    x[known == 0] = np.median(x[known > 0])
    degree = np.asarray(A.sum(axis=1)).ravel()
    for _ in range(SMOOTHING_PASSES):
        x = (x + A @ x) / (1.0 + degree)
    return x
