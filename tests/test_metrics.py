"""Tests of multinmf.metrics: the Princeton Segmentation Benchmark metrics.

The reference test reproduces every metric of the pairs in
``$MULTINMF_DATA/psb/reference_metrics.tsv`` (computed by the benchmark's original
evaluator) to 1e-6; the other tests use small synthetic meshes.
"""

from __future__ import annotations

import csv
import os
from functools import lru_cache
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
import trimesh

from multinmf.metrics import (
    compare,
    consistency_errors,
    cut_discrepancy,
    face_areas,
    hamming,
    rand_index_error,
)

DATA = Path(os.environ.get("MULTINMF_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PSB = DATA / "psb"
REFERENCE = PSB / "reference_metrics.tsv"
TOL = 1e-6
# reference column -> compare() key
COLUMNS = {
    "CD": "cd", "HD": "hd", "Rm": "rm", "Rf": "rf", "RI": "ri",
    "GCE": "gce", "LCE": "lce", "GCEf": "gce_faces", "LCEf": "lce_faces",
}
KEYS = set(COLUMNS.values())


# --------------------------------------------------------------------------- PSB data
def _reference_rows() -> dict[str, list[dict[str, str]]]:
    by_mesh: dict[str, list[dict[str, str]]] = {}
    if REFERENCE.is_file():
        with REFERENCE.open(newline="") as fh:
            for row in csv.DictReader(fh, delimiter="\t"):
                by_mesh.setdefault(row["mesh"], []).append(row)
    return by_mesh


ROWS = _reference_rows()
MESH_PARAMS = list(ROWS) or [
    pytest.param(None, marks=pytest.mark.skip(reason=f"PSB reference data not found at {REFERENCE} (set MULTINMF_DATA)"))
]


def read_off(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Plain triangle OFF reader that keeps the file's vertex and face order."""
    tokens = path.read_text().split()
    if tokens[0] != "OFF":
        raise ValueError(f"{path}: not a plain OFF file")
    nv, nf = int(tokens[1]), int(tokens[2])
    V = np.array(tokens[4 : 4 + 3 * nv], dtype=np.float64).reshape(nv, 3)
    F = np.array(tokens[4 + 3 * nv : 4 + 3 * nv + 4 * nf], dtype=np.int64).reshape(nf, 4)
    assert np.all(F[:, 0] == 3), f"{path}: non-triangle faces"
    return V, F[:, 1:]


@lru_cache(maxsize=None)
def load_mesh(mesh: str) -> tuple[np.ndarray, np.ndarray]:
    return read_off(PSB / "off" / f"{mesh}.off")


@lru_cache(maxsize=None)
def load_seg(mesh: str, seg: str) -> np.ndarray:
    return np.array((PSB / "seg" / mesh / f"{seg}.seg").read_text().split(), dtype=np.int64)


@pytest.mark.parametrize("mesh", MESH_PARAMS)
def test_reproduces_reference_metrics(mesh):
    V, F = load_mesh(mesh)
    worst = {col: (0.0, "") for col in COLUMNS}
    for row in ROWS[mesh]:
        a, b = load_seg(mesh, row["seg_a"]), load_seg(mesh, row["seg_b"])
        assert len(a) == len(F) == int(row["nfaces"])
        got = compare(V, F, a, b)
        for col, key in COLUMNS.items():
            ref = float(row[col])
            err = np.inf if got[key] is None else abs(got[key] - ref)
            if err >= worst[col][0]:
                worst[col] = (err, f"{row['seg_a']} vs {row['seg_b']}: got {got[key]!r}, reference {ref!r}")
    bad = {col: w for col, w in worst.items() if not w[0] <= TOL}
    summary = ", ".join(f"{col} {w[0]:.2e}" for col, w in worst.items())
    assert not bad, f"mesh {mesh}: max abs error per metric: {summary}; worst: " + "; ".join(
        f"{col} {w[1]}" for col, w in bad.items()
    )


# --------------------------------------------------------------------------- synthetic meshes
@lru_cache(maxsize=None)
def sphere() -> tuple[np.ndarray, np.ndarray]:
    """Closed icosphere, 320 faces (a watertight 2-manifold)."""
    s = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64)


def grid(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Open unit-square grid on [0, nx] x [0, ny], each square split along its (0,0)-(1,1) diagonal."""
    x, y = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), indexing="ij")
    V = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)]).astype(np.float64)
    vid = np.arange(V.shape[0]).reshape(nx + 1, ny + 1)
    v00, v10, v01, v11 = vid[:-1, :-1].ravel(), vid[1:, :-1].ravel(), vid[:-1, 1:].ravel(), vid[1:, 1:].ravel()
    F = np.concatenate([np.column_stack([v00, v10, v11]), np.column_stack([v00, v11, v01])])
    return V, F


def mean_radius(V: np.ndarray, F: np.ndarray) -> float:
    area, c = face_areas(V, F), V[F].mean(axis=1)
    centre = area @ c / area.sum()
    return float(area @ np.linalg.norm(c - centre, axis=1) / area.sum())


def sphere_labels(kind: str) -> np.ndarray:
    V, F = sphere()
    c = V[F].mean(axis=1)
    return {
        "one": np.zeros(len(F), dtype=np.int64),
        "halves": (c[:, 2] > 0).astype(np.int64),
        "octants": ((c[:, 0] > 0) * 4 + (c[:, 1] > 0) * 2 + (c[:, 2] > 0)).astype(np.int64),
        "bands": np.digitize(c[:, 2], [-0.5, 0.0, 0.5]),
        "faces": np.arange(len(F)),
    }[kind]


KINDS = ["one", "halves", "octants", "bands", "faces"]


def brute_force(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> dict[str, float]:
    """Direct per-face / per-pair definitions, to check the vectorised code against."""
    n = len(a)
    same_a, same_b = a[:, None] == a[None, :], b[:, None] == b[None, :]
    disagree = np.triu(same_a != same_b, k=1).sum()
    out = {"ri": disagree / (n * ((n - 1) // 2))}
    for suffix, wt in (("", w), ("_faces", np.ones(n))):
        # Martin's local refinement error per face, with region sizes measured by wt
        inter = (same_a & same_b) @ wt
        e12, e21 = 1 - inter / (same_a @ wt), 1 - inter / (same_b @ wt)
        trivial = {len(np.unique(a)), len(np.unique(b))} & {1, n}
        out["gce" + suffix] = 0.0 if trivial else min(e12.sum(), e21.sum()) / n
        out["lce" + suffix] = 0.0 if trivial else np.minimum(e12, e21).sum() / n
    return out


@pytest.mark.parametrize("ka, kb", list(combinations(KINDS, 2)) + [(k, k) for k in KINDS])
def test_matches_brute_force_definitions(ka, kb):
    V, F = sphere()
    a, b = sphere_labels(ka), sphere_labels(kb)
    got = compare(V, F, a, b)
    for key, value in brute_force(a, b, face_areas(V, F)).items():
        assert got[key] == pytest.approx(value, abs=1e-12), key


@pytest.mark.parametrize("kind", ["halves", "octants", "bands"])
def test_identical_segmentations_score_zero(kind):
    V, F = sphere()
    got = compare(V, F, sphere_labels(kind), sphere_labels(kind))
    assert set(got) == KEYS
    assert all(type(v) is float for v in got.values())
    assert all(v == pytest.approx(0.0, abs=1e-15) for v in got.values())


def test_all_in_one_against_halves():
    V, F = sphere()
    one, halves = sphere_labels("one"), sphere_labels("halves")
    area, n = face_areas(V, F), len(F)
    got = compare(V, F, one, halves)
    beta = np.bincount(halves, weights=area)
    sizes = np.bincount(halves)
    assert got["rm"] == pytest.approx(0.0, abs=1e-15)
    assert got["rf"] == pytest.approx(1 - beta.max() / area.sum())
    assert got["hd"] == pytest.approx(got["rf"] / 2)
    c2 = lambda x: x * (x - 1) // 2  # noqa: E731
    assert got["ri"] == pytest.approx((c2(n) - c2(sizes).sum()) / (n * ((n - 1) // 2)))
    assert got["gce"] == got["lce"] == got["gce_faces"] == got["lce_faces"] == 0.0
    assert got["cd"] is None


def test_one_segment_per_face():
    V, F = sphere()
    faces, octants = sphere_labels("faces"), sphere_labels("octants")
    area, n = face_areas(V, F), len(F)
    got = compare(V, F, faces, octants)
    sizes = np.bincount(octants)
    assert got["ri"] == pytest.approx(np.sum(sizes * (sizes - 1) // 2) / (n * ((n - 1) // 2)))
    best = np.zeros(octants.max() + 1)
    np.maximum.at(best, octants, area)
    assert got["rm"] == pytest.approx(1 - best.sum() / area.sum())
    assert got["rf"] == pytest.approx(0.0, abs=1e-15)
    assert got["gce"] == got["lce"] == got["gce_faces"] == got["lce_faces"] == 0.0
    assert got["cd"] is not None and got["cd"] > 0


@pytest.mark.parametrize("ka, kb", [("halves", "octants"), ("bands", "octants"), ("halves", "bands")])
def test_label_values_do_not_matter(ka, kb):
    V, F = sphere()
    a, b = sphere_labels(ka), sphere_labels(kb)
    rng = np.random.default_rng(0)
    relabel_a = rng.permutation(100)[: a.max() + 1] * 7 - 300  # arbitrary, negative, gapped ints
    relabel_b = rng.permutation(b.max() + 1)
    assert compare(V, F, relabel_a[a], relabel_b[b]) == pytest.approx(compare(V, F, a, b), abs=1e-15)


@pytest.mark.parametrize("ka, kb", [("halves", "octants"), ("bands", "octants"), ("one", "faces")])
def test_swapping_roles_swaps_rm_and_rf(ka, kb):
    V, F = sphere()
    ab = compare(V, F, sphere_labels(ka), sphere_labels(kb))
    ba = compare(V, F, sphere_labels(kb), sphere_labels(ka))
    assert ab["rm"] == pytest.approx(ba["rf"]) and ab["rf"] == pytest.approx(ba["rm"])
    for key in KEYS - {"rm", "rf"}:
        assert ab[key] == pytest.approx(ba[key]), key


def test_individual_functions_agree_with_compare():
    V, F = sphere()
    a, b = sphere_labels("bands"), sphere_labels("octants")
    area = face_areas(V, F)
    got = compare(V, F, a, b)
    assert hamming(a, b, area) == pytest.approx((got["hd"], got["rm"], got["rf"]))
    assert consistency_errors(a, b, area) == pytest.approx((got["gce"], got["lce"]))
    assert consistency_errors(a, b) == pytest.approx((got["gce_faces"], got["lce_faces"]))
    assert rand_index_error(a, b) == pytest.approx(got["ri"])
    assert cut_discrepancy(V, F, a, b) == pytest.approx(got["cd"])


def test_face_areas_of_unit_grid():
    V, F = grid(3, 2)
    np.testing.assert_allclose(face_areas(V, F), 0.5)


# --------------------------------------------------------------------------- cut discrepancy
@pytest.mark.parametrize(
    "a, b",
    [("one", "one"), ("one", "halves"), ("octants", "one")],
)
def test_cut_discrepancy_none_without_cut(a, b):
    V, F = sphere()
    assert cut_discrepancy(V, F, sphere_labels(a), sphere_labels(b)) is None


@pytest.mark.parametrize("xa, xb, expected", [(2, 3, 1.0), (1, 3, 2.0), (2, 2, 0.0)])
def test_cut_discrepancy_on_grid(xa, xb, expected):
    # cuts along the vertical lines x = xa and x = xb: every cut vertex is |xa - xb|
    # mesh-edge steps (horizontal unit edges) from the other cut
    V, F = grid(4, 2)
    cx = V[F].mean(axis=1)[:, 0]
    got = cut_discrepancy(V, F, (cx < xa).astype(int), (cx < xb).astype(int))
    assert got == pytest.approx(expected / mean_radius(V, F))


def test_boundary_edges_are_never_cuts():
    # one square, two triangles: the only interior edge is the diagonal (0,0)-(1,1);
    # labelling them differently makes its two vertices the whole cut
    V, F = grid(1, 1)
    assert cut_discrepancy(V, F, [0, 1], [5, 7]) == 0.0
    # a single triangle has only boundary edges
    assert cut_discrepancy(V, F[:1], [0], [1]) is None


@pytest.mark.parametrize("labels, has_cut", [([0, 0, 1], True), ([2, 2, 2], False)])
def test_non_manifold_edge_cut_on_any_difference(labels, has_cut):
    # three triangles sharing the edge (0, 1)
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]], dtype=float)
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    got = cut_discrepancy(V, F, labels, [0, 1, 1])
    assert (got == 0.0) if has_cut else (got is None)


def test_cut_discrepancy_ignores_unreachable_vertices():
    V1, F1 = grid(4, 2)
    V = np.vstack([V1, V1 + [0, 0, 10]])
    F = np.vstack([F1, F1 + len(V1)])
    left = (V1[F1].mean(axis=1)[:, 0] < 2).astype(int)
    # a cuts component 1 only; b cuts both at the same place: b's cut vertices on
    # component 2 cannot reach a's cut and are left out, the rest coincide
    a = np.concatenate([left, np.zeros_like(left)])
    b = np.concatenate([left, left])
    assert cut_discrepancy(V, F, a, b) == 0.0
    # cuts on different components only: no finite distance at all
    assert cut_discrepancy(V, F, a, np.concatenate([np.zeros_like(left), left])) is None


# --------------------------------------------------------------------------- input validation
@pytest.mark.parametrize(
    "a, b, match",
    [
        (np.zeros((320, 1), int), np.zeros(320, int), "labels_a must be a 1-D"),
        (np.zeros(320, int), np.zeros(319, int), r"labels_b must have one label per face \(320\), got 319"),
        (np.zeros(321, int), np.zeros(320, int), r"labels_a must have one label per face"),
        (np.full(320, 0.5), np.zeros(320, int), "labels_a must hold integer labels"),
        (np.zeros(320, int), np.array(["x"] * 320), "labels_b must hold integer labels"),
    ],
)
def test_bad_labels_raise(a, b, match):
    V, F = sphere()
    with pytest.raises(ValueError, match=match):
        compare(V, F, a, b)


def test_bad_mesh_and_areas_raise():
    V, F = sphere()
    a = sphere_labels("halves")
    with pytest.raises(ValueError, match=r"V must have shape \(n, 3\)"):
        compare(V[:, :2], F, a, a)
    with pytest.raises(ValueError, match="F must be an integer array"):
        compare(V, F.astype(float), a, a)
    with pytest.raises(ValueError, match="outside"):
        compare(V, F + len(V), a, a)
    with pytest.raises(ValueError, match=r"areas must have shape \(320,\)"):
        hamming(a, a, np.ones(3))
    with pytest.raises(ValueError, match="labels_b must have one label per face"):
        rand_index_error(a, a[:-1])


def _grid(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat n x n grid of unit squares, two triangles each, and the (i, j) cell of each triangle."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    V = np.c_[i.ravel(), j.ravel(), np.zeros(i.size)].astype(float)
    ci, cj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (ci * (n + 1) + cj).ravel()
    b, c, d = a + (n + 1), a + (n + 2), a + 1
    F = np.concatenate([np.c_[a, b, c], np.c_[a, c, d]])
    cells = np.tile(np.c_[ci.ravel(), cj.ravel()], (2, 1))
    return V, F, cells


def test_a_straight_boundary_is_smooth_and_a_staircase_is_not():
    from multinmf.metrics import boundary_jaggedness

    V, F, cells = _grid(40)
    straight = boundary_jaggedness(V, F, cells[:, 0] < 20)
    staircase = boundary_jaggedness(V, F, cells.sum(axis=1) < 40, scale=4.0)
    assert straight == pytest.approx(1.0, abs=1e-6)
    assert 1.3 < staircase < 1.45  # a staircase of unit steps is √2 as long as its diagonal
    assert boundary_jaggedness(V, F, np.zeros(len(F), int)) == 1.0


def test_crease_fraction_counts_boundary_length_on_sharp_edges():
    import trimesh

    from multinmf.metrics import crease_fraction

    box = trimesh.creation.box()
    side = np.argmax(np.abs(box.face_normals), axis=1) * 2 + (box.face_normals.sum(axis=1) > 0)
    assert crease_fraction(box.vertices, box.faces, side) == pytest.approx(1.0)
    V, F, cells = _grid(10)
    assert crease_fraction(V, F, cells[:, 0] < 5) == 0.0
    assert np.isnan(crease_fraction(V, F, np.zeros(len(F), int)))
