"""Out-of-core segmentation (:mod:`multinmf.outofcore`, :mod:`multinmf.tiles`): the same labels as in
memory, through tiles, stitched; the pieces it is built from."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings, strategies as st
from scipy.sparse.csgraph import connected_components

from multinmf import OutOfCoreSolver, datasets, outofcore, segment
from multinmf.cli import main
from multinmf.errors import MemoryBudgetError
from multinmf.formats import load_mesh
from multinmf.formats.ply import read_face_labels, write_ply
from multinmf.formats.seg import read_seg
from multinmf.graph import dual_graph
from multinmf.labels import pieces_per_label
from multinmf.metrics import rand_index_error
from multinmf.outofcore import memory_floor, vertex_components
from multinmf.tiles import TileGrid, spool_record, spool_tiles

FACES = 24_000


@pytest.fixture(scope="module")
def hand_file(tmp_path_factory):
    shape = datasets.make("hand", FACES)
    path = tmp_path_factory.mktemp("ooc") / "hand.ply"
    write_ply(path, shape.vertices, shape.faces)
    return path, shape


@pytest.fixture(scope="module")
def in_memory(hand_file):
    path, shape = hand_file
    return segment(load_mesh(path), None, shape.n_parts)


def out_of_core(path, k, **options):
    return OutOfCoreSolver(path, **options).segment(k)


def test_one_tile_gives_the_labels_of_the_mesh_in_memory(hand_file, in_memory):
    path, shape = hand_file
    result = out_of_core(path, shape.n_parts)
    assert result.info["out_of_core"]["tiles"] == 1
    np.testing.assert_array_equal(result.labels, in_memory.labels)


def test_many_tiles_agree_with_the_mesh_in_memory(hand_file, in_memory):
    path, shape = hand_file
    result = out_of_core(path, shape.n_parts, tile_faces=2000)
    assert result.info["out_of_core"]["tiles"] >= 8
    assert result.n_regions == in_memory.n_regions
    assert 1 - rand_index_error(result.labels, in_memory.labels) >= 0.99


def test_the_per_vertex_arrays_are_on_disk_while_the_tiles_are_refined_and_back_after(hand_file, tmp_path):
    _, shape = hand_file
    faces = shape.faces.copy()
    faces[::2] += len(shape.vertices)  # every other face on a copy of the vertices: a weld map
    path = tmp_path / "split.ply"
    write_ply(path, np.r_[shape.vertices, shape.vertices], faces)
    seen = []

    def map_tiles(function, paths):
        run = solver.run
        seen.append([isinstance(a, np.memmap) for a in (run.mesh.vertices, run.mesh.weld, run.component)])
        return map(function, paths)

    solver = OutOfCoreSolver(path, map_tiles=map_tiles)
    held = [solver.mesh.vertices.copy(), solver.mesh.weld.copy(), solver.run.component.copy()]
    results = list(solver.segments([shape.n_parts, shape.n_parts]))
    assert seen == [[True, True, True]] * 2
    for before, after in zip(held, (solver.mesh.vertices, solver.mesh.weld, solver.run.component)):
        assert not isinstance(after, np.memmap)
        np.testing.assert_array_equal(after, before)
    expected = segment(load_mesh(path), None, shape.n_parts).labels
    for result in results:
        np.testing.assert_array_equal(result.labels, expected)


def test_stitched_regions_are_connected_and_numbered_by_area(hand_file):
    path, shape = hand_file
    labels = out_of_core(path, shape.n_parts, tile_faces=2000).labels
    mesh = load_mesh(path)
    assert np.all(pieces_per_label(labels, dual_graph(mesh)) == 1)
    area = np.bincount(labels, weights=mesh.face_areas)
    assert np.all(np.diff(area) <= 0)


def test_components_far_apart_are_tiled_and_segmented_apart(tmp_path):
    a, b = datasets.make("starfish", 8000), datasets.make("table", 8000)
    V = np.vstack([a.vertices, b.vertices + [10.0, 0, 0]])
    F = np.vstack([a.faces, b.faces + len(a.vertices)])
    write_ply(tmp_path / "two.ply", V, F)
    labels = out_of_core(tmp_path / "two.ply", 8, tile_faces=1500).labels
    first, second = set(labels[:len(a.faces)].tolist()), set(labels[len(a.faces):].tolist())
    assert first and second and not first & second


def test_a_budget_below_the_floor_is_refused_before_the_mesh_is_read(hand_file, monkeypatch):
    path, _ = hand_file
    from multinmf.formats.ply import BinaryPly

    monkeypatch.setattr(BinaryPly, "read_vertices", lambda self: pytest.fail("the mesh was read"))
    floor = memory_floor(FACES // 2 + 2, FACES)
    with pytest.raises(MemoryBudgetError, match="below the"):
        OutOfCoreSolver(path, max_memory=floor // 2)


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 60), st.integers(1, 80), st.integers(0, 2**31))
def test_vertex_components_are_those_of_the_face_graph(n_vertices, n_faces, seed):
    rng = np.random.default_rng(seed)
    faces = rng.integers(0, n_vertices, (n_faces, 3))
    blocks = ((start, faces[start:start + 7]) for start in range(0, n_faces, 7))
    component = vertex_components(n_vertices, blocks)
    edges = np.r_[faces[:, [0, 1]], faces[:, [1, 2]]]
    graph = sp.coo_matrix((np.ones(len(edges)), edges.T), shape=(n_vertices, n_vertices))
    expected = connected_components(graph, directed=False)[1]
    same, same_expected = component[:, None] == component, expected[:, None] == expected
    np.testing.assert_array_equal(same, same_expected)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31), st.integers(5, 400), st.integers(1, 3))
def test_tiles_hold_at_most_their_faces_and_halos_are_the_neighbouring_cells(seed, max_faces, layers):
    rng = np.random.default_rng(seed)
    points = rng.random((2000, 3)) * [3.0, 1.0, 0.5]
    grid = TileGrid.covering(points.min(axis=0), points.max(axis=0), 0.2, layers)
    cells = grid.cells_of(points)
    counts = np.bincount(cells, minlength=len(grid.tile_of_cell))
    grid = grid.split(counts, max_faces)
    indptr, halo = grid.halo_tiles(counts > 0)
    core = np.bincount(grid.tile_of_cell[cells], minlength=grid.n_tiles)
    n_halo = np.repeat(counts, np.diff(indptr))
    with_halo = core + np.bincount(halo, weights=n_halo, minlength=grid.n_tiles)
    single_cell = np.bincount(grid.tile_of_cell, minlength=grid.n_tiles) == 1
    assert np.all((with_halo <= max_faces) | single_cell)
    assert np.all(with_halo[single_cell & (core > 0)] <= grid.largest_cell_with_halo(counts))
    ijk = np.stack(np.unravel_index(np.arange(len(grid.tile_of_cell)), tuple(grid.dims)), axis=1)
    for cell in rng.choice(np.flatnonzero(counts), 20):
        near = np.all(np.abs(ijk - ijk[cell]) <= layers, axis=1)
        expected = set(grid.tile_of_cell[near].tolist()) - {int(grid.tile_of_cell[cell])}
        assert set(halo[indptr[cell]:indptr[cell + 1]].tolist()) == expected


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31), st.integers(1, 50))
def test_spooled_tiles_hold_their_core_and_halo_faces_in_order_whatever_the_slices(tmp_path_factory, seed,
                                                                                  max_halo_records):
    rng = np.random.default_rng(seed)
    points = rng.random((600, 3)) * [3.0, 1.0, 0.5]
    faces = rng.integers(0, 1000, (600, 3))
    grid = TileGrid.covering(points.min(axis=0), points.max(axis=0), 0.2, 2)
    cells = grid.cells_of(points)
    grid = grid.split(np.bincount(cells, minlength=len(grid.tile_of_cell)), 80)
    record = spool_record(1000, 600)
    directory = tmp_path_factory.mktemp("spool")
    spool_tiles(grid, cells, [(0, faces[:250]), (250, faces[250:])], record, directory, max_halo_records)
    indptr, halo = grid.halo_tiles(np.bincount(cells, minlength=len(grid.tile_of_cell)) > 0)
    for t in range(grid.n_tiles):
        in_halo = [f for f in range(600) if t in halo[indptr[cells[f]]:indptr[cells[f] + 1]]]
        for kind, expected in ("core", np.flatnonzero(grid.tile_of_cell[cells] == t)), ("halo", in_halo):
            path = directory / f"{kind}_{t}.bin"
            spooled = np.fromfile(path, dtype=record) if path.exists() else np.zeros(0, record)
            np.testing.assert_array_equal(spooled["id"], expected)
            np.testing.assert_array_equal(spooled["v"], faces[expected].reshape(-1, 3))


def test_the_cli_segments_out_of_core_and_streams_its_outputs(hand_file, in_memory, tmp_path):
    path, shape = hand_file
    out = tmp_path / "out.ply"
    code = main(["segment", str(path), "-k", str(shape.n_parts), "-o", str(out), "--seg", str(tmp_path / "out.seg"),
                 "--json", str(tmp_path / "out.json"), "--out-of-core", "--tile-faces", "3000", "--quiet"])
    assert code == 0
    labels = read_seg(tmp_path / "out.seg")
    assert len(labels) == FACES
    np.testing.assert_array_equal(read_face_labels(out), labels)
    summary = json.loads((tmp_path / "out.json").read_text())
    assert summary["out_of_core"]["tiles"] >= 4 and summary["n_faces"] == FACES
    assert 1 - rand_index_error(labels, in_memory.labels) >= 0.99


def test_the_cli_refuses_what_out_of_core_cannot_write(hand_file, tmp_path, capsys):
    path, _ = hand_file
    code = main(["segment", str(path), "-k", "4", "-o", str(tmp_path / "o.ply"), "--png", str(tmp_path / "o.png"),
                 "--out-of-core"])
    assert code == 2
    assert "--png: not available out of core" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_budget_too_small_for_the_densest_cell_and_its_halo_is_refused(hand_file, tmp_path, capsys,
                                                                          monkeypatch):
    path, _ = hand_file
    monkeypatch.setattr(outofcore, "MIN_TILE_FACES", 1000)  # the hand's densest cell holds 2222 with its halo
    out = tmp_path / "out"
    out.mkdir()
    code = main(["segment", str(path), "-k", "4", "-o", str(out / "o.ply"), "--out-of-core", "--max-memory",
                 str(outofcore.tile_budget(1500)), "--tile-dir", str(tmp_path), "--quiet"])
    assert code == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "densest part of the mesh needs tiles of 2222 faces" in error
    assert list(out.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    needed = error.split("it needs at least ")[1]  # rounded up: enough when given back
    assert len(OutOfCoreSolver(path, max_memory=needed).segment(4).labels) == FACES


def test_the_cli_needs_binary_ply_out_of_core(tmp_path, capsys):
    shape = datasets.make("table", 500)
    source = tmp_path / "table.off"
    source.write_text("OFF\n%d %d 0\n" % (len(shape.vertices), len(shape.faces))
                      + "".join("%r %r %r\n" % tuple(v) for v in shape.vertices)
                      + "".join("3 %d %d %d\n" % tuple(f) for f in shape.faces))
    code = main(["segment", str(source), "-k", "4", "-o", str(tmp_path / "o.ply"), "--out-of-core"])
    err = capsys.readouterr().err
    assert code == 2 and str(source) in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o.ply").exists()


def test_tiles_on_a_local_dask_cluster_give_the_labels_of_one_process(hand_file, tmp_path):
    pytest.importorskip("distributed")
    path, shape = hand_file
    outputs = {}
    for name, extra in (("alone", []), ("dask", ["--workers", "2"])):
        seg = tmp_path / f"{name}.seg"
        assert main(["segment", str(path), "-k", str(shape.n_parts), "-o", str(tmp_path / f"{name}.ply"),
                     "--seg", str(seg), "--out-of-core", "--tile-faces", "3000", "--quiet", *extra]) == 0
        outputs[name] = read_seg(seg)
    np.testing.assert_array_equal(outputs["dask"], outputs["alone"])
