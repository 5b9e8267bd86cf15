"""Decimation of the parts of a mesh in one clustering pass (:func:`multinmf.decimate.decimate_parts`),
pinned to the earlier flow (weld, cluster and decimate each part on its own)."""

from __future__ import annotations

import numpy as np
import pytest

from multinmf import datasets
from multinmf import decimate as dec
from multinmf.decimate import decimate, decimate_parts


def part_by_part(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """The earlier flow of one large part: compact, weld short edges, cluster, decimate."""
    V, F = dec._weld_short_edges(*dec._compact(vertices, faces))
    V, F, _ = dec._cluster_vertices(V, F, dec._CLUSTER_FACES * target)
    return dec._simplify(V, F, target)


@pytest.fixture(scope="module")
def starfish():
    shape = datasets.make("starfish", n_faces=12_000)
    return shape.vertices, shape.faces


def test_a_large_mesh_without_short_edges_decimates_as_before(starfish):
    V, F = starfish
    assert dec._weld_short_edges(V, F)[1] is F  # no short edge: welding at full resolution did nothing
    target = 500
    assert len(F) > dec._CLUSTER_RATIO * target  # the clustering path
    new, old = decimate(V, F, target), part_by_part(V, F, target)
    np.testing.assert_array_equal(new[1], old[1])
    np.testing.assert_array_equal(new[0], old[0])


def test_parts_clustered_together_stay_apart_and_reach_their_targets(starfish):
    V, F = starfish
    shifted = V + [10.0, 0.0, 0.0]
    vertices, faces = np.vstack([V, shifted]), np.vstack([F, F + len(V)])
    part = np.repeat([0, 1], len(F))
    pieces = decimate_parts(vertices, faces, part, [600, 300])
    assert [len(p[1]) for p in pieces] == pytest.approx([600, 300], rel=dec._TOLERANCE - 1)
    for (piece_V, _), source in zip(pieces, (V, shifted)):
        assert np.all(piece_V.min(axis=0) >= source.min(axis=0) - 0.1)  # the parts are 10 apart
        assert np.all(piece_V.max(axis=0) <= source.max(axis=0) + 0.1)


def test_small_and_left_out_parts_take_the_direct_path(starfish):
    V, F = starfish
    small = datasets.make("table", n_faces=800)
    vertices, faces = np.vstack([V, small.vertices]), np.vstack([F, small.faces + len(V)])
    part = np.repeat([0, 1, 2], [len(F) - 100, 100, len(small.faces)])
    pieces = decimate_parts(vertices, faces, part, [400, 0, 300])
    assert len(pieces) == 2
    direct = decimate(small.vertices, small.faces, 300)  # 800 faces: not clustered
    np.testing.assert_array_equal(pieces[1][1], direct[1])
    np.testing.assert_allclose(pieces[1][0], direct[0])


def test_merging_reports_the_source_of_each_face():
    V = np.eye(3)
    F = np.array([[0, 1, 2], [0, 1, 1], [1, 2, 0], [0, 1, 2]])  # a degenerate face and repeats
    merged_V, merged_F, kept = dec._merge_connected(V, F, np.zeros(0, np.int64), np.zeros(0, np.int64))
    assert kept.tolist() == [0]
    np.testing.assert_array_equal(merged_F, F[kept])


def test_cell_merging_keeps_parts_apart_where_they_overlap(starfish):
    V, F = starfish
    vertices, faces = np.vstack([V, V]), np.vstack([F, F + len(V)])  # two copies in one place
    part = np.repeat([0, 1], len(F))
    merged_V, merged_F, part_of_face = dec._merge_cells(vertices, lambda: iter([(faces, part)]), len(faces), 2000)
    assert set(part_of_face.tolist()) == {0, 1}
    assert not set(merged_F[part_of_face == 0].ravel().tolist()) & set(merged_F[part_of_face == 1].ravel().tolist())


def test_inputs_far_over_the_target_are_merged_by_cells_first_and_still_reach_it(starfish):
    V, F = starfish
    target = 40
    assert len(F) > dec._FINE_CELLS * dec._CLUSTER_FACES * target
    V_small, F_small = decimate(V, F, target)
    assert 0.5 * target <= len(F_small) <= dec._TOLERANCE * target
