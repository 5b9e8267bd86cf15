"""Mesh reading keeps the file's face order; bad files get one clear message."""

import struct

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings, strategies as st

from multinmf.errors import MeshError
from multinmf.formats import as_mesh, load_mesh
from multinmf.mesh import BLOCK_FACES, for_each_block, from_arrays, weighted_blocks

from conftest import grid, shared_file, tetrahedron

# A unit square split into a quad and two triangles; face 1 is the quad.
MIXED_V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0.5]], dtype=float)
MIXED_FACES = [[0, 1, 4], [1, 2, 5, 4], [0, 4, 3]]


def write_off(path, V, faces):
    lines = ["OFF", f"{len(V)} {len(faces)} 0"] + [" ".join(map(str, v)) for v in V]
    lines += [" ".join(map(str, [len(f), *f])) for f in faces]
    path.write_text("\n".join(lines) + "\n")


def write_ply_ascii(path, V, faces):
    header = ["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x",
              "property float y", "property float z", f"element face {len(faces)}",
              "property list uchar int vertex_indices", "end_header"]
    body = [" ".join(map(str, v)) for v in V] + [" ".join(map(str, [len(f), *f])) for f in faces]
    path.write_text("\n".join(header + body) + "\n")


def write_ply_binary(path, V, faces, declared_faces=None):
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces) if declared_faces is None else declared_faces}\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    body = np.asarray(V, "<f4").tobytes()
    body += b"".join(struct.pack(f"<B{len(f)}i", len(f), *f) for f in faces)
    path.write_bytes(header + body)


def write_obj(path, V, faces):
    lines = [f"v {x} {y} {z}" for x, y, z in V]
    lines += ["f " + " ".join(f"{i + 1}/1/1" for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("writer,suffix", [(write_off, ".off"), (write_ply_ascii, ".ply"),
                                           (write_ply_binary, ".ply"), (write_obj, ".obj")])
def test_polygons_are_triangulated_and_mapped_back_in_file_order(tmp_path, writer, suffix):
    path = tmp_path / f"mixed{suffix}"
    writer(path, MIXED_V, MIXED_FACES)
    mesh = load_mesh(path)
    assert mesh.n_source_faces == 3
    assert mesh.faces.tolist() == [[0, 1, 4], [1, 2, 5], [1, 5, 4], [0, 4, 3]]
    assert mesh.face_origin.tolist() == [0, 1, 1, 2]
    per_source = mesh.to_source(np.array([10, 11, 12, 13]))
    assert per_source[0] == 10 and per_source[2] == 13 and per_source[1] in (11, 12)


def test_obj_negative_indices(tmp_path):
    path = tmp_path / "neg.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n")
    assert load_mesh(path).faces.tolist() == [[0, 1, 2]]


def test_binary_ply_matches_trimesh_on_a_real_mesh():
    path = shared_file("meshes/horse.ply")
    ours = load_mesh(path)
    theirs = trimesh.load(path, process=False)
    assert np.array_equal(ours.faces, theirs.faces)
    assert np.allclose(ours.vertices, theirs.vertices)


def test_off_matches_trimesh_on_a_benchmark_model():
    path = shared_file("psb/off/341.off")
    assert np.array_equal(load_mesh(path).faces, trimesh.load(path, process=False).faces)


def test_stl_goes_through_trimesh_and_is_welded(tmp_path):
    path = tmp_path / "tet.stl"
    trimesh.Trimesh(*tetrahedron()).export(path)
    mesh = load_mesh(path)
    assert mesh.n_faces == 4
    assert len(np.unique(mesh.welded_faces)) == 4


def test_welding_merges_duplicate_vertices():
    V, F = tetrahedron()
    soup_V = V[F].reshape(-1, 3)
    soup_F = np.arange(12).reshape(4, 3)
    welded = from_arrays(soup_V, soup_F).welded_faces
    assert len(np.unique(welded)) == 4
    assert np.array_equal(soup_V[welded.ravel()], soup_V[soup_F.ravel()])


def test_geometry_of_a_flat_grid():
    mesh = as_mesh(*grid(2, 2))
    assert np.allclose(mesh.face_areas, 0.5)
    assert np.allclose(np.abs(mesh.face_normals[:, 2]), 1.0)


def test_degenerate_face_has_zero_normal():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], float)
    mesh = from_arrays(V, [[0, 1, 2], [0, 1, 3]])
    assert mesh.face_areas[1] == 0 and not mesh.face_normals[1].any()


def test_trimesh_input_is_accepted():
    mesh = as_mesh(trimesh.creation.icosphere(1))
    assert mesh.n_faces == 80


def _truncated_off(p):
    p.write_text("OFF\n4 4 0\n0 0 0\n1 0 0\n")


def _huge_header_off(p):
    p.write_text("OFF\n100000000000 100000000000 0\n0 0 0\n")


def _wrong_count_ply(p):
    write_ply_binary(p, MIXED_V, [[0, 1, 4], [0, 4, 3]], declared_faces=1000)


@pytest.mark.parametrize("name,make,message", [
    ("missing.off", None, "no such file"),
    ("empty.off", lambda p: p.write_text(""), "empty"),
    ("mesh.xyz", lambda p: p.write_text("1 2 3\n"), "unknown mesh format"),
    ("trunc.off", _truncated_off, "truncated"),
    ("huge.off", _huge_header_off, "truncated"),
    ("count.ply", _wrong_count_ply, "truncated|wrong element count"),
    ("cloud.ply", lambda p: write_ply_ascii(p, MIXED_V, []), "no faces"),
    ("nan.off", lambda p: write_off(p, [[0, 0, float("nan")], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]), "NaN"),
    ("range.off", lambda p: write_off(p, MIXED_V[:3], [[0, 1, 7]]), "out of range"),
    ("flat.off", lambda p: write_off(p, [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]]), "degenerate"),
    ("garbage.off", lambda p: p.write_text("OFF\n3 1 0\na b c\n1 0 0\n0 1 0\n3 0 1 2\n"), "corrupt"),
    ("notply.ply", lambda p: p.write_text("hello\n"), "not a PLY"),
])
def test_bad_files_are_refused_with_a_clear_message(tmp_path, name, make, message):
    path = tmp_path / name
    if make is not None:
        make(path)
    with pytest.raises(MeshError, match=message) as info:
        load_mesh(path)
    assert str(path) in str(info.value)


def test_directory_is_refused(tmp_path):
    with pytest.raises(MeshError, match="directory"):
        load_mesh(tmp_path)


@pytest.mark.parametrize("V,F,message", [
    (np.zeros((3, 2)), [[0, 1, 2]], "vertices must have shape"),
    (np.eye(3), [[0, 1]], "faces must have shape"),
    (np.eye(3), np.zeros((0, 3), int), "no faces"),
    (np.eye(3), [[0.5, 1, 2]], "integers"),
])
def test_bad_arrays_are_refused(V, F, message):
    with pytest.raises(MeshError, match=message):
        from_arrays(V, F)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(0, 30), max_size=60), st.integers(1, 40))
def test_weighted_blocks_cover_the_items_in_order_within_the_weight(weights, max_weight):
    weights = np.array(weights, dtype=np.int64)
    found = list(weighted_blocks(weights, max_weight))
    assert [i for block in found for i in range(len(weights))[block]] == list(range(len(weights)))
    for block in found:
        assert weights[block].sum() <= max_weight or block.stop - block.start == 1
    for block, after in zip(found, found[1:]):  # each block as long as the weight allows
        assert weights[block.start:after.start + 1].sum() > max_weight


@pytest.mark.parametrize("n", [0, 1, BLOCK_FACES, 3 * BLOCK_FACES + 5])
def test_for_each_block_visits_every_item_once(n):
    visits = np.zeros(n, dtype=np.int64)

    def body(block: slice) -> None:
        visits[block] += 1  # blocks are disjoint, so the threads never add to the same item

    for_each_block(n, body)
    assert np.array_equal(visits, np.ones(n, dtype=np.int64))


def test_for_each_block_raises_what_its_body_raises():
    def body(block: slice) -> None:
        raise ValueError(f"block {block.start}")

    with pytest.raises(ValueError, match="block"):
        for_each_block(2 * BLOCK_FACES, body)
