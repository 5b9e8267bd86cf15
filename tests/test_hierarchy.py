"""Nested segmentations (multinmf.hierarchy, SegmentationSolver.segment_nested, segment --hierarchical)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import grid
from multinmf import datasets
from multinmf.api import SegmentationSolver
from multinmf.graph import dual_graph
from multinmf.hierarchy import nest
from multinmf.labels import number_by_area
from multinmf.mesh import Mesh
from multinmf.metrics import rand_index_error


def _mesh(V, F) -> Mesh:
    return Mesh(np.asarray(V, float), np.asarray(F), np.arange(len(F)), len(F), "test")


def _strips(mesh: Mesh, n: int) -> np.ndarray:
    """Labels of ``n`` equal vertical strips of a grid (by face centroid x)."""
    x = mesh.face_centroids[:, 0]
    return np.minimum((n * (x - x.min()) / np.ptp(x)).astype(np.int64), n - 1)


def _assert_nested(hierarchy) -> None:
    for coarse, fine in zip(hierarchy.levels, hierarchy.levels[1:]):
        np.testing.assert_array_equal(coarse.labels, fine.parent[fine.labels])


def test_levels_that_already_nest_come_back_unchanged():
    mesh = _mesh(*grid(12, 3))
    graph = dual_graph(mesh)
    x = _strips(mesh, 12)
    flat = {6: x // 2, 3: x // 4, 2: x // 8}
    hierarchy = nest(flat, mesh, graph, eta=0.15, angular="angle")
    assert [level.k for level in hierarchy.levels] == [2, 3, 6]
    for level in hierarchy.levels:
        assert rand_index_error(level.labels, flat[level.k]) == 0.0
    np.testing.assert_array_equal(hierarchy.levels[0].labels, number_by_area(flat[2], mesh.face_areas))
    _assert_nested(hierarchy)


def test_a_coarse_level_that_does_not_nest_is_the_closest_merge():
    """Strips 0-3 of 4 (x in 0..16); the flat k=2 cut runs through strip 1, at x = 7: the nested
    level merges strips {0, 1} and {2, 3} (one column off the flat cut), not {0} and {1, 2, 3}."""
    mesh = _mesh(*grid(16, 2))
    graph = dual_graph(mesh)
    x = mesh.face_centroids[:, 0]
    flat = {4: _strips(mesh, 4), 2: (x > 7).astype(np.int64)}
    hierarchy = nest(flat, mesh, graph, eta=0.15, angular="angle")
    coarse = hierarchy.levels[0].labels
    np.testing.assert_array_equal(coarse, number_by_area((x > 8).astype(np.int64), mesh.face_areas))
    np.testing.assert_array_equal(hierarchy.levels[1].parent[hierarchy.levels[1].labels], coarse)


def test_split_strength_is_higher_on_a_concave_crease():
    """An L-shaped fold (a concave right angle at x = 4) cut at the fold and across the flat part."""
    V, F = grid(8, 4)
    V = V.copy()
    fold = V[:, 0] > 4
    V[fold, 2] = V[fold, 0] - 4  # bend upwards: the inside of the fold is concave seen from +z
    V[fold, 0] = 4
    mesh = _mesh(V, F)
    graph = dual_graph(mesh)
    c = mesh.face_centroids
    on_fold = np.where(c[:, 2] > 0, 2, np.where(c[:, 0] > 2, 1, 0))  # fine: flat left, flat right, wall
    hierarchy = nest({3: on_fold, 2: (c[:, 2] > 0).astype(np.int64), 1: np.zeros(len(c), np.int64)},
                     mesh, graph, eta=0.15, angular="angle")
    split_fold = hierarchy.levels[1].split_strength
    split_flat = hierarchy.levels[2].split_strength
    assert np.nanmax(split_fold) > 1.0 > np.nanmax(split_flat)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 5), min_size=96, max_size=96), st.lists(st.integers(0, 2), min_size=96, max_size=96),
       st.integers(1, 4))
def test_any_flat_levels_nest(fine, coarse, n_strips):
    mesh = _mesh(*grid(8, 6))
    graph = dual_graph(mesh)
    from multinmf.labels import split_disconnected

    flat = {6: split_disconnected(np.array(fine), graph), 3: np.array(coarse), 1: _strips(mesh, n_strips)}
    hierarchy = nest(flat, mesh, graph, eta=0.15, angular="angle")
    _assert_nested(hierarchy)
    assert rand_index_error(hierarchy.levels[-1].labels, flat[6]) == 0.0
    counts = [level.n_regions for level in hierarchy.levels]
    assert counts == sorted(counts)
    for level, finer in zip(hierarchy.levels, hierarchy.levels[1:]):
        target = len(np.unique(flat[level.k]))
        assert level.n_regions == max(min(target, finer.n_regions), 1)  # the grid is connected
        split = np.flatnonzero(np.isfinite(finer.split_strength))
        assert set(split) == {p for p in range(level.n_regions) if np.sum(finer.parent == p) > 1}
        area = np.bincount(finer.labels, weights=mesh.face_areas)
        for p in range(level.n_regions):  # the largest child keeps its parent's id
            assert finer.parent[p] == p and area[p] == area[finer.parent == p].max()


@pytest.fixture(scope="module")
def starfish_solver():
    shape = datasets.make("starfish", 2000)
    # the nesting under test, not the local distance: with the thickness term the flat k = 2 run puts
    # two arms in one factor (3 regions), so the levels' region counts would not be their k
    return SegmentationSolver(shape.vertices, shape.faces, progress=False, thickness=0.0)


def test_segment_nested_keeps_the_finest_level_and_nests(starfish_solver):
    nested = starfish_solver.segment_nested([6, 2, 4, 3])
    assert [r.n_segments for r in nested.segmentations] == [2, 3, 4, 6]
    assert rand_index_error(nested.segmentations[-1].labels, starfish_solver.segment(6).labels) == 0.0
    _assert_nested(nested.hierarchy)
    for result, level in zip(nested.segmentations, nested.hierarchy.levels):
        assert result.n_regions == level.n_regions == result.n_segments
        assert result.memberships is None and result.info["flat_regions"] == result.n_segments
    tree = json.loads(json.dumps(nested.hierarchy.tree()))
    assert [level["k"] for level in tree["levels"]] == [2, 3, 4, 6]
    assert all(len(level["splits"]) >= 1 for level in tree["levels"][1:])


def test_segment_nested_auto_nests_every_k_up_to_the_chosen_one(starfish_solver):
    chosen = starfish_solver.segment("auto").n_segments
    assert chosen == 6  # five arms and the body
    nested = starfish_solver.segment_nested(["auto"])
    assert [r.n_segments for r in nested.segmentations] == list(range(2, chosen + 1))
    assert rand_index_error(nested.segmentations[-1].labels, starfish_solver.segment(chosen).labels) == 0.0
    _assert_nested(nested.hierarchy)
    with pytest.raises(Exception, match="alone"):
        starfish_solver.segment_nested(["auto", 4])


def test_segment_hierarchical_writes_one_set_per_k_and_the_tree(tmp_path, capsys):
    from multinmf.cli import main
    from multinmf.formats.seg import read_seg

    mesh = tmp_path / "star.off"
    assert main(["generate", "starfish", "--faces", "1500", "-o", str(mesh)]) == 0
    out = tmp_path / "star.ply"
    assert main(["segment", str(mesh), "-k", "2..4,6", "--hierarchical", "-o", str(out), "--seg",
                 str(tmp_path / "star.seg"), "--json", str(tmp_path / "star.json"), "--quiet"]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(["star.off", "star_tree.json", *(f"star_k{k}.{ext}" for k in (2, 3, 4, 6)
                                                            for ext in ("ply", "seg", "json"))])
    tree = json.loads((tmp_path / "star_tree.json").read_text())
    assert [level["k"] for level in tree["levels"]] == [2, 3, 4, 6]
    labels = {k: read_seg(tmp_path / f"star_k{k}.seg") for k in (2, 3, 4, 6)}
    for coarse, fine in zip(tree["levels"], tree["levels"][1:]):
        parent = np.array(fine["parent"])
        np.testing.assert_array_equal(parent[labels[fine["k"]]], labels[coarse["k"]])
        assert fine["outputs"]["seg"] == str(tmp_path / f"star_k{fine['k']}.seg")
    summary = json.loads((tmp_path / "star_k3.json").read_text())
    assert summary["n_regions"] == 3 and summary["flat_regions"] == 3


@pytest.mark.parametrize("flags, message", [
    (["-k", "2..4", "--hierarchical", "--memberships", "m.npy"], "--memberships"),
    (["-k", "4..2"], "-k takes integers"),
    (["-k", "2..4", "--hierarchical", "--flat"], "not allowed with argument"),
])
def test_segment_hierarchical_refusals_write_nothing(tmp_path, capsys, flags, message):
    from multinmf.cli import main

    mesh = tmp_path / "star.off"
    assert main(["generate", "starfish", "--faces", "600", "-o", str(mesh)]) == 0
    capsys.readouterr()
    assert main(["segment", str(mesh), *[str(tmp_path / f) if f.endswith(".npy") else f for f in flags],
                 "-o", str(tmp_path / "out.ply"), "--quiet"]) == 2
    assert message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["star.off"]
