"""Output formats follow the extension of ``-o`` (issue 19): PLY, OBJ, OFF, VTP, VTK and GLB.

Each written file is read back by an independent reader (trimesh, meshio, pyvista when installed,
or a few lines of numpy for the VTP layout) and must hold the triangles in order with the label
of their file face (``labels[mesh.face_origin]``) and its colour; ``--split-dir`` parts take the
format of ``-o`` and the parts of an earlier run are replaced whatever their format.
"""

from __future__ import annotations

import json
import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import trimesh

from multinmf import datasets
from multinmf.cli import main
from multinmf.colors import label_colors
from multinmf.errors import MultinmfError, ParameterError
from multinmf.formats import (OUTPUT_EXTENSIONS, check_output_format, load_mesh, write_labelled_mesh, write_mesh,
                              written_by_multinmf)
from multinmf.formats.seg import read_seg

FAST = ["-k", "3", "--proxy-faces", "50", "--quiet"]


@pytest.fixture(scope="module")
def quads(tmp_path_factory) -> tuple:
    """A mesh read from an OFF of quads and triangles (so that ``face_origin`` matters), a label per
    file face, and the label and colour expected per written triangle."""
    grid_x, grid_y = np.meshgrid(np.arange(5.0), np.arange(4.0), indexing="ij")
    vertices = np.column_stack([grid_x.ravel(), grid_y.ravel(), 0.1 * grid_x.ravel() ** 2])
    index = np.arange(20).reshape(5, 4)
    quad_rows = np.column_stack([index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(),
                                 index[:-1, 1:].ravel()])
    lines = [f"4 {' '.join(map(str, row))}" for row in quad_rows[:8]]
    lines += [f"3 {a} {b} {c}\n3 {a} {c} {d}" for a, b, c, d in quad_rows[8:]]
    path = tmp_path_factory.mktemp("quads") / "quads.off"
    n_faces = 8 + 2 * (len(quad_rows) - 8)
    path.write_text(f"OFF\n{len(vertices)} {n_faces} 0\n" + "\n".join(" ".join(map(str, v)) for v in vertices)
                    + "\n" + "\n".join(lines) + "\n")
    mesh = load_mesh(path)
    assert mesh.n_source_faces == n_faces and mesh.n_faces == 2 * len(quad_rows)
    labels = np.arange(n_faces) % 3 + 2 * (np.arange(n_faces) >= 10)  # runs and repeats, labels 0..4
    triangle_labels = labels[mesh.face_origin]
    return mesh, labels, triangle_labels, label_colors(int(labels.max()) + 1)[triangle_labels]


def corners(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    return np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]


@pytest.mark.parametrize("suffix", OUTPUT_EXTENSIONS)
def test_every_format_is_recognised_as_multinmf_output_and_a_foreign_file_is_not(tmp_path, quads, suffix):
    mesh, labels, _, _ = quads
    ours = tmp_path / f"ours{suffix.upper() if suffix == '.ply' else suffix}"
    write_labelled_mesh(ours, mesh, labels)
    assert written_by_multinmf(ours)
    assert {path.name for path in tmp_path.iterdir()} == {ours.name}, "a temporary file was left"
    if suffix not in (".vtp", ".vtk"):  # trimesh writes neither
        foreign = tmp_path / f"foreign{suffix}"
        mesh.to_trimesh().export(foreign)
        assert not written_by_multinmf(foreign)
    fifo = tmp_path / f"fifo{suffix}"
    os.mkfifo(fifo)
    assert not written_by_multinmf(fifo)  # and does not block


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off", ".glb"])
def test_multinmf_reads_its_own_outputs_back_triangle_for_triangle(tmp_path, quads, suffix):
    mesh, labels, _, _ = quads
    write_labelled_mesh(tmp_path / f"out{suffix}", mesh, labels)
    again = load_mesh(tmp_path / f"out{suffix}")
    assert again.n_faces == mesh.n_faces
    np.testing.assert_allclose(corners(again.vertices, again.faces), corners(mesh.vertices, mesh.faces), atol=1e-6)


def test_ply_labels_and_colours_read_by_trimesh(tmp_path, quads):
    mesh, labels, triangle_labels, colors = quads
    write_labelled_mesh(tmp_path / "out.ply", mesh, labels)
    loaded = trimesh.load(tmp_path / "out.ply", process=False)
    face_data = loaded.metadata["_ply_raw"]["face"]["data"]
    np.testing.assert_array_equal(face_data["label"].ravel(), triangle_labels)
    np.testing.assert_array_equal(loaded.visual.face_colors[:, :3], colors)
    np.testing.assert_array_equal(loaded.faces, mesh.faces)


def test_obj_groups_and_vertex_colours_read_by_trimesh(tmp_path, quads):
    mesh, labels, triangle_labels, colors = quads
    path = tmp_path / "out.obj"
    write_labelled_mesh(path, mesh, labels)
    groups = trimesh.load(path, process=False, split_groups=True).geometry
    sizes = {name: len(geometry.faces) for name, geometry in groups.items()}
    assert sizes == {f"seg{label:02d}": int((triangle_labels == label).sum()) for label in np.unique(labels)}
    for name, geometry in groups.items():
        inside = triangle_labels == int(name[3:])
        np.testing.assert_allclose(np.sort(corners(geometry.vertices, geometry.faces).reshape(-1, 3), axis=0),
                                   np.sort(corners(mesh.vertices, mesh.faces[inside]).reshape(-1, 3), axis=0),
                                   atol=1e-6)
    whole = trimesh.load(path, process=False)
    first_face = np.array([np.flatnonzero((mesh.faces == v).any(axis=1))[0] for v in range(len(mesh.vertices))])
    np.testing.assert_array_equal(whole.visual.vertex_colors[:, :3], colors[first_face])
    text = path.read_text().splitlines()
    group_lines = [line for line in text if line.startswith("g ")]
    assert len(group_lines) == 1 + int(np.count_nonzero(np.diff(triangle_labels)))  # one per run, in face order


def test_off_face_colours(tmp_path, quads):
    mesh, labels, _, colors = quads
    path = tmp_path / "out.off"
    write_labelled_mesh(path, mesh, labels)
    lines = path.read_text().splitlines()
    assert lines[0] == "OFF" and lines[1].startswith("#")
    n_vertices, n_faces, _ = map(int, lines[2].split())
    face_rows = np.array([line.split() for line in lines[3 + n_vertices:]], dtype=np.int64)
    assert n_faces == len(face_rows) == mesh.n_faces
    np.testing.assert_array_equal(face_rows[:, :4], np.column_stack([np.full(n_faces, 3), mesh.faces]))
    np.testing.assert_array_equal(face_rows[:, 4:], colors)
    assert len(trimesh.load(path, process=False).faces) == mesh.n_faces


def test_glb_labels_and_colours_read_by_trimesh(tmp_path, quads):
    mesh, labels, triangle_labels, colors = quads
    path = tmp_path / "out.glb"
    write_labelled_mesh(path, mesh, labels)
    loaded = trimesh.load(path, process=False, force="mesh")
    assert len(loaded.vertices) == 3 * mesh.n_faces  # three vertices per triangle: exact face colours
    np.testing.assert_array_equal(loaded.vertex_attributes["_LABEL"].reshape(-1)[::3], triangle_labels)
    np.testing.assert_array_equal(loaded.visual.vertex_colors[::3, :3], colors)
    np.testing.assert_allclose(loaded.vertices.reshape(-1, 3, 3), corners(mesh.vertices, mesh.faces), atol=1e-6)


def test_vtk_labels_read_by_meshio(tmp_path, quads):
    meshio = pytest.importorskip("meshio", reason="meshio is in the 'test' extra: pip install -e '.[test]'")
    mesh, labels, triangle_labels, _ = quads
    write_labelled_mesh(tmp_path / "out.vtk", mesh, labels)
    loaded = meshio.read(tmp_path / "out.vtk")
    np.testing.assert_array_equal(loaded.cells_dict["triangle"], mesh.faces)
    np.testing.assert_array_equal(loaded.cell_data["label"][0].reshape(-1), triangle_labels)
    np.testing.assert_allclose(loaded.points, mesh.vertices, rtol=1e-6)


def _vtp_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every DataArray of a raw-appended VTP written by multinmf, decoded with numpy alone."""
    data = path.read_bytes()
    start = data.index(b"_", data.index(b"<AppendedData")) + 1
    root = ET.fromstring(data[:data.index(b"<AppendedData")] + b"</VTKFile>")
    types = {"Float32": "<f4", "Float64": "<f8", "Int32": "<i4", "Int64": "<i8", "UInt8": "u1"}
    arrays = {}
    for element in root.iter("DataArray"):
        at = start + int(element.get("offset"))
        size = int(np.frombuffer(data, "<u8", 1, at)[0])
        values = np.frombuffer(data, types[element.get("type")], size // np.dtype(types[element.get("type")]).itemsize,
                               at + 8)
        arrays[element.get("Name")] = values.reshape(-1, int(element.get("NumberOfComponents")))
    return arrays


def test_vtp_layout_holds_triangles_labels_and_colours(tmp_path, quads):
    mesh, labels, triangle_labels, colors = quads
    write_labelled_mesh(tmp_path / "out.vtp", mesh, labels)
    arrays = _vtp_arrays(tmp_path / "out.vtp")
    np.testing.assert_allclose(arrays["Points"], mesh.vertices, rtol=1e-6)
    np.testing.assert_array_equal(arrays["connectivity"].reshape(-1, 3), mesh.faces)
    np.testing.assert_array_equal(arrays["offsets"].ravel(), 3 * np.arange(1, mesh.n_faces + 1))
    np.testing.assert_array_equal(arrays["label"].ravel(), triangle_labels)
    np.testing.assert_array_equal(arrays["colors"], colors)


@pytest.mark.parametrize("suffix", [".vtp", ".vtk"])
def test_vtk_files_read_by_pyvista(tmp_path, quads, suffix):
    pyvista = pytest.importorskip("pyvista", reason="pyvista is in the 'test' extra: pip install -e '.[test]'")
    mesh, labels, triangle_labels, colors = quads
    write_labelled_mesh(tmp_path / f"out{suffix}", mesh, labels)
    loaded = pyvista.read(tmp_path / f"out{suffix}")
    assert loaded.n_cells == mesh.n_faces
    np.testing.assert_array_equal(loaded.cell_data["label"], triangle_labels)
    np.testing.assert_array_equal(loaded.cell_data["colors"], colors)
    np.testing.assert_allclose(loaded.points, mesh.vertices, rtol=1e-6)


def test_coordinates_beyond_float32_are_kept_or_refused(tmp_path, quads):
    mesh, labels, _, _ = quads
    huge = mesh.vertices * 1e300
    write_mesh(tmp_path / "huge.vtp", huge, mesh.faces)
    np.testing.assert_allclose(_vtp_arrays(tmp_path / "huge.vtp")["Points"], huge, rtol=1e-15)
    with pytest.raises(MultinmfError, match="huge.glb: coordinates beyond float32"):
        write_mesh(tmp_path / "huge.glb", huge, mesh.faces)
    assert {path.name for path in tmp_path.iterdir()} == {"huge.vtp"}


@pytest.mark.parametrize("name", ["out.stl", "out", "out.ply.bak"])
def test_an_unknown_output_extension_is_a_one_line_parameter_error(name):
    with pytest.raises(ParameterError, match=rf"^{re.escape(name)}: cannot write mesh format .*\(known: \.ply"):
        check_output_format(name)


def test_the_labels_must_be_one_per_file_face(tmp_path, quads):
    mesh, labels, _, _ = quads
    with pytest.raises(ParameterError, match=f"{mesh.n_source_faces - 1} labels for a mesh of {mesh.n_source_faces}"):
        write_labelled_mesh(tmp_path / "out.ply", mesh, labels[:-1])


# ----------------------------------------------------------------------------- the command line

@pytest.fixture
def table(tmp_path) -> Path:
    path = tmp_path / "table.off"
    assert main(["generate", "table", "--faces", "300", "-o", str(path)]) == 0
    return path


def test_segment_writes_the_format_of_o_and_its_parts_replace_other_formats(tmp_path, table, capsys):
    parts = tmp_path / "parts"
    (parts / "keep").mkdir(parents=True)
    runs = {}
    for k, suffix in (("6", ".obj"), ("2", ".vtp")):
        out = tmp_path / f"o{suffix}"
        code = main(["segment", str(table), "-k", k, "--proxy-faces", "50", "--quiet", "-o", str(out),
                     "--seg", str(tmp_path / "o.seg"), "--json", str(tmp_path / "o.json"), "--split-dir", str(parts)])
        assert code == 0, capsys.readouterr().err
        assert written_by_multinmf(out)
        runs[suffix] = json.loads((tmp_path / "o.json").read_text())["n_regions"]
        if suffix == ".obj":
            assert {p.name for p in parts.glob("o_seg*")} == {f"o_seg{i:02d}.obj" for i in range(runs[".obj"])}
            (parts / "o_seg99.obj").write_text("v 0 0 0\n")  # a user's file of a part's name: kept
    labels = read_seg(tmp_path / "o.seg")
    assert {p.name for p in parts.glob("o_seg*")} == {f"o_seg{i:02d}.vtp" for i in range(runs[".vtp"])} | {"o_seg99.obj"}
    part_labels = np.concatenate([_vtp_arrays(parts / f"o_seg{i:02d}.vtp")["label"].ravel() for i in range(runs[".vtp"])])
    assert np.array_equal(np.sort(part_labels), np.sort(labels))  # a triangle mesh: one triangle per face


def test_an_unknown_output_extension_is_refused_before_computing(tmp_path, table, capsys, monkeypatch):
    monkeypatch.setattr("multinmf.api.segment_many", lambda *a, **k: pytest.fail("computed before refusing"))
    code = main(["segment", str(table), *FAST, "-o", str(tmp_path / "o.stl")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "o.stl: cannot write mesh format '.stl'" in lines[0], lines
    assert {p.name for p in tmp_path.iterdir()} == {"table.off"}


@pytest.mark.parametrize("suffix", OUTPUT_EXTENSIONS)
def test_generate_writes_a_plain_mesh_in_the_format_of_o(tmp_path, capsys, suffix):
    out, truth = tmp_path / f"t{suffix}", tmp_path / "t.seg"
    assert main(["generate", "table", "--faces", "300", "-o", str(out), "--seg", str(truth)]) == 0
    expected = datasets.make("table", 300)
    assert written_by_multinmf(out)
    if suffix == ".vtp":
        arrays = _vtp_arrays(out)
        assert set(arrays) == {"Points", "connectivity", "offsets"}, "a plain mesh has no cell data"
        np.testing.assert_array_equal(arrays["connectivity"].reshape(-1, 3), expected.faces)
    elif suffix == ".vtk":
        assert b"CELL_DATA" not in out.read_bytes()
    else:
        mesh = load_mesh(out)
        np.testing.assert_array_equal(mesh.faces, expected.faces)
        np.testing.assert_allclose(mesh.vertices, expected.vertices, rtol=1e-6)
    if suffix == ".ply":
        assert b"property int label" not in out.read_bytes()[:1000]
    assert len(read_seg(truth)) == len(expected.faces)
