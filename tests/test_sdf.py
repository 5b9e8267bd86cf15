"""The shape diameter function and the thickness term of the local distance."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import trimesh

from multinmf.graph import THICKNESS, dual_graph, local_distances
from multinmf.mesh import from_arrays
from multinmf.params import Params
from multinmf.sdf import CONE_ANGLE, N_RAYS, cone_directions, shape_diameter


def _mesh(tm: trimesh.Trimesh):
    return from_arrays(tm.vertices, tm.faces)


def _side(mesh) -> np.ndarray:
    return np.abs(mesh.face_normals[:, 2]) < 0.1


def test_cone_directions_fill_the_cone():
    d = cone_directions()
    assert d.shape == (N_RAYS, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert d[:, 2].min() >= np.cos(np.radians(CONE_ANGLE / 2)) - 1e-12
    assert d[:, 2].max() > 0.99  # one ray close to the normal


@pytest.mark.parametrize("flip", [False, True])
def test_long_cylinder_is_its_diameter_thick(flip):
    # fine enough that the two smoothing passes over the dual graph do not reach the caps
    tm = trimesh.creation.cylinder(radius=1.0, height=20.0, sections=64).subdivide().subdivide()
    faces = tm.faces[:, ::-1] if flip else tm.faces  # inward normals: the rays follow them
    mesh = from_arrays(tm.vertices, faces)
    sdf = shape_diameter(mesh, dual_graph(mesh))
    middle = _side(mesh) & (np.abs(mesh.face_centroids[:, 2]) < 5)
    # the rays of the cone cross the circle's chords, within a few percent of the diameter 2 r
    np.testing.assert_allclose(sdf[middle], 2.0, rtol=0.05)
    assert np.all(sdf > 0)


def test_thin_part_has_the_smaller_diameter():
    thick = trimesh.creation.cylinder(radius=2.0, height=12.0, sections=64).subdivide().subdivide()
    thin = trimesh.creation.cylinder(radius=0.5, height=12.0, sections=32).subdivide().subdivide()
    thin.apply_translation([0.0, 0.0, 12.0])
    mesh = _mesh(trimesh.util.concatenate([thick, thin]))
    sdf = shape_diameter(mesh, dual_graph(mesh))
    n = len(thick.faces)
    side = _side(mesh)
    thick_side, thin_side = np.median(sdf[:n][side[:n]]), np.median(sdf[n:][side[n:]])
    assert thin_side < 0.5 * thick_side
    assert 0.8 * 4.0 < thick_side < 4.0  # a short thick part: the cone's side rays reach its ends
    np.testing.assert_allclose(thin_side, 1.0, rtol=0.1)


def test_open_surface_and_degenerate_faces_get_finite_values():
    tm = trimesh.creation.cylinder(radius=1.0, height=4.0, sections=32)
    V, F = tm.vertices, tm.faces[np.abs(tm.face_normals[:, 2]) < 0.5]  # a tube without caps
    F = np.vstack([F, [[F[0, 0], F[0, 0], F[0, 1]]]])  # and a zero-area face
    mesh = from_arrays(V, F)
    sdf = shape_diameter(mesh, dual_graph(mesh))
    assert np.all(np.isfinite(sdf)) and np.all(sdf > 0)


def test_thickness_term_lengthens_the_edges_where_the_thickness_changes():
    thick = trimesh.creation.cylinder(radius=2.0, height=12.0, sections=32)
    thin = trimesh.creation.cylinder(radius=0.5, height=12.0, sections=16)
    thin.apply_translation([0.0, 0.0, 12.0])
    mesh = _mesh(trimesh.util.concatenate([thick, thin]))
    graph = dual_graph(mesh)
    without = local_distances(mesh, graph, thickness=0.0)
    with_term = local_distances(mesh, graph, thickness=1.0)
    added = with_term - without
    assert np.all(added >= -1e-12)
    np.testing.assert_allclose(added.mean(), 1.0)  # the term is normalised by its mean


def test_the_thickness_term_is_the_multires_default_and_full_resolution_keeps_the_papers_distance():
    assert Params().local_thickness == THICKNESS > 0
    assert Params(resolution="full").local_thickness == 0.0
    assert Params(resolution="full", thickness=0.5).local_thickness == 0.5
    assert Params(thickness=0.0).affinity_options()["thickness"] == 0.0
    assert Params(resolution="full").to_json()["thickness"] == 0.0  # the JSON summary's: the weight in effect


def test_without_embreex_the_command_line_says_so_in_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    from multinmf.cli import main

    mesh = tmp_path / "starfish.off"
    assert main(["generate", "starfish", "--faces", "1000", "-o", str(mesh)]) == 0
    capsys.readouterr()
    monkeypatch.setitem(sys.modules, "embreex", None)  # an import of embreex now fails
    out = tmp_path / "out.ply"
    assert main(["segment", str(mesh), "-k", "3", "-o", str(out), "--quiet"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and str(mesh) in error and "--thickness 0" in error
    assert not out.exists()
    assert main(["segment", str(mesh), "-k", "3", "-o", str(out), "--quiet", "--thickness", "0"]) == 0
