"""Robustness (issue 5): every bad input is refused cleanly, messy meshes still segment, results
are reproducible.

Every refusal must exit with code 2, print one ``multinmf: error: <file>: <problem>`` line (no
traceback) and leave no file behind, not even a temporary one. Messy but valid meshes must get
one label per face of the file, in the file's order.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components
from threadpoolctl import threadpool_limits

from multinmf import __version__, datasets
from multinmf.cli import main
from multinmf.formats import as_mesh, load_mesh, off
from multinmf.formats.seg import read_seg
from multinmf.graph import dual_graph
from multinmf.labels import split_disconnected
from multinmf.mesh import BYTES_PER_FACE
from multinmf.metrics import compare
from multinmf import segment

IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
ROOT_REASON = "running as root: permission bits do not stop root, so chmod cannot make this case"

SPHERE = trimesh.creation.icosphere(2)  # 320 faces, closed
SPHERE_V, SPHERE_F = np.asarray(SPHERE.vertices), np.asarray(SPHERE.faces)


# ----------------------------------------------------------------------------- file writers


def off_text(V, faces, counts=None) -> str:
    counts = f"{len(V)} {len(faces)} 0" if counts is None else counts
    lines = ["OFF", counts] + [" ".join(repr(float(x)) for x in v) for v in V]
    lines += [" ".join(map(str, [len(f), *f])) for f in faces]
    return "\n".join(lines) + "\n"


def write_off(path: Path, V, faces) -> Path:
    path.write_text(off_text(V, faces))
    return path


def ply_ascii_text(V, faces, n_vertices=None, n_faces=None, face_type="int") -> str:
    header = ["ply", "format ascii 1.0", f"element vertex {len(V) if n_vertices is None else n_vertices}",
              "property float x", "property float y", "property float z",
              f"element face {len(faces) if n_faces is None else n_faces}",
              f"property list uchar {face_type} vertex_indices", "end_header"]
    body = [" ".join(map(str, v)) for v in V] + [" ".join(map(str, [len(f), *f])) for f in faces]
    return "\n".join(header + body) + "\n"


def ply_binary_bytes(V, faces, n_vertices=None, n_faces=None) -> bytes:
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(V) if n_vertices is None else n_vertices}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces) if n_faces is None else n_faces}\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    body = np.asarray(V, "<f4").tobytes()
    return header + body + b"".join(struct.pack(f"<B{len(f)}i", len(f), *f) for f in faces)


def obj_text(V, faces) -> str:
    return "\n".join([f"v {x} {y} {z}" for x, y, z in V] + ["f " + " ".join(str(i + 1) for i in f) for f in faces]) + "\n"


def files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*")}


# ----------------------------------------------------------------------------- bad inputs
#
# Each case builds its input in ``tmp`` and returns ``(argv after "segment", text the message must
# contain, regex of the problem)``. The outputs go to tmp/out/o.{ply,seg,json} unless the case is
# about the output path.

TRI = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]


def _standard(tmp: Path, mesh: Path, *extra: str) -> list[str]:
    out = tmp / "out"
    out.mkdir(exist_ok=True)
    return [str(mesh), "-k", "3", "-o", str(out / "o.ply"), "--seg", str(out / "o.seg"),
            "--json", str(out / "o.json"), "--quiet", *extra]


def _file(name: str, content: str | bytes | None = None, *extra: str):
    """A case whose input file ``name`` holds ``content`` (None: the file does not exist)."""
    def make(tmp: Path):
        path = tmp / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        elif content is not None:
            path.write_text(content)
        return _standard(tmp, path, *extra), str(path)
    return make


def _good(*extra: str, name: str = "good.off"):
    """The good sphere (as OFF or OBJ), with extra (bad) arguments."""
    def make(tmp: Path):
        path = tmp / name
        if path.suffix == ".obj":
            path.write_text(obj_text(SPHERE_V, SPHERE_F))
        else:
            write_off(path, SPHERE_V, SPHERE_F)
        return _standard(tmp, path, *extra), str(path)
    return make


def _directory(tmp):
    folder = tmp / "folder.off"
    folder.mkdir()
    return _standard(tmp, folder), str(folder)


def _unreadable(tmp):
    path = write_off(tmp / "secret.off", SPHERE_V, SPHERE_F)
    path.chmod(0)
    return _standard(tmp, path), str(path)


def _truncated_binary_ply(tmp):
    data = ply_binary_bytes(SPHERE_V, SPHERE_F)
    path = tmp / "cut.ply"
    path.write_bytes(data[:len(data) - 100])
    return _standard(tmp, path), str(path)


def _strips_ply(tmp):
    header = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              "property float z\nelement tristrips 1\nproperty list int int vertex_indices\nend_header\n")
    path = tmp / "strips.ply"
    path.write_text(header + "0 0 0\n1 0 0\n0 1 0\n1 1 0\n4 0 1 2 3\n")
    return _standard(tmp, path), str(path)


def _limit_before_parsing(tmp):
    """A header claiming 2000 faces over a body of garbage of the right size: the face limit
    must refuse it from the header, before the body is parsed."""
    header = ply_binary_bytes(np.zeros((0, 3)), [], n_vertices=1000, n_faces=2000)
    path = tmp / "big.ply"
    path.write_bytes(header + b"\xff" * (1000 * 12 + 2000 * 13))
    return _standard(tmp, path, "--max-faces", "1000"), str(path)


def _quads_over_limit(tmp):
    """600 quads are 1200 triangles: over a limit of 1000 after triangulation."""
    xs, ys = np.meshgrid(np.arange(31.0), np.arange(21.0), indexing="ij")
    V = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], 1)
    idx = np.arange(len(V)).reshape(31, 21)
    quads = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)
    path = write_off(tmp / "quads.off", V, quads.tolist())
    return _standard(tmp, path, "--max-faces", "1000"), str(path)


def _output_case(kind: str):
    def make(tmp: Path):
        mesh = write_off(tmp / "good.off", SPHERE_V, SPHERE_F)
        base = [str(mesh), "-k", "3", "--quiet"]
        if kind == "missing_dir":
            target = tmp / "no" / "such" / "dir" / "o.ply"
            return base + ["-o", str(target)], str(target)
        if kind == "parent_is_file":
            (tmp / "plain.txt").write_text("not a directory\n")
            target = tmp / "plain.txt" / "o.ply"
            return base + ["-o", str(target)], str(target)
        if kind == "unwritable_dir":
            locked = tmp / "locked"
            locked.mkdir()
            locked.chmod(0o555)
            return base + ["-o", str(locked / "o.ply")], str(locked / "o.ply")
        if kind == "is_directory":
            (tmp / "taken.ply").mkdir()
            return base + ["-o", str(tmp / "taken.ply")], str(tmp / "taken.ply")
        if kind == "equals_input":
            return base + ["-o", str(mesh)], str(mesh)
        if kind == "seg_equals_input":
            return base + ["-o", str(tmp / "o.ply"), "--seg", str(mesh)], str(mesh)
        if kind == "two_outputs_same_file":
            return base + ["-o", str(tmp / "o.ply"), "--json", str(tmp / "o.ply")], str(tmp / "o.ply")
        if kind == "split_dir_is_file":
            (tmp / "parts").write_text("a file\n")
            return base + ["-o", str(tmp / "o.ply"), "--split-dir", str(tmp / "parts")], str(tmp / "parts")
        raise AssertionError(kind)
    return make


HUGE = 10**12
root_only_skip = pytest.mark.skipif(IS_ROOT, reason=ROOT_REASON)

BAD_INPUTS = [
    # the file itself
    pytest.param(_file("missing.off"), "no such file", id="missing-file"),
    pytest.param(_directory, "is a directory", id="directory"),
    pytest.param(_unreadable, "cannot read file.*[Pp]ermission", id="unreadable", marks=root_only_skip),
    pytest.param(_file("mesh.xyz", "0 0 0\n"), "unknown mesh format '.xyz'", id="unknown-extension"),
    pytest.param(_file("mesh", "OFF\n"), "unknown mesh format", id="no-extension"),
    pytest.param(_file("empty.off", ""), "empty", id="empty-off"),
    pytest.param(_file("blank.ply", "  \n\n"), "empty", id="blank-ply"),
    # truncated or corrupt OFF
    pytest.param(_file("trunc.off", off_text(SPHERE_V, SPHERE_F)[:2000]), "truncated", id="off-truncated"),
    pytest.param(_file("cutface.off", off_text(TRI, [[0, 1, 2]]).rstrip()[:-2] + "\n"),
                 "truncated or malformed line of face 0", id="off-truncated-face-line"),
    pytest.param(_file("token.off", "OFF\n3 1 0\n0 0 zero\n1 0 0\n0 1 0\n3 0 1 2\n"), "corrupt OFF",
                 id="off-bad-number"),
    pytest.param(_file("comments.off", "# only a comment\n"), "missing OFF header", id="off-only-comments"),
    pytest.param(_file("nocounts.off", "OFF\n"), "lacks vertex and face counts", id="off-no-counts"),
    pytest.param(_file("counts.off", "OFF\nthree one 0\n"), "counts are not integers", id="off-bad-counts"),
    pytest.param(_file("noheader.off", "3 1 0\n0 0 0\n"), "missing OFF header", id="off-no-keyword"),
    pytest.param(_file("binary.off", b"OFF\n\x00\x01\x02\x03" * 20), "not a text OFF", id="off-binary-garbage"),
    pytest.param(_file("neg.off", "OFF\n-3 1 0\n"), "negative counts", id="off-negative-counts"),
    pytest.param(_file("twoverts.off", off_text(TRI, [[0, 1]])), "face 0 has 2 vertices", id="off-two-vertex-face"),
    # truncated or corrupt OBJ
    pytest.param(_file("cut.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n"), "face 0 has 2 vertices", id="obj-truncated-face"),
    pytest.param(_file("short.obj", "v 0 0 0\nv 1 0\n"), "vertex 2 has fewer than 3 coordinates",
                 id="obj-truncated-vertex"),
    pytest.param(_file("bad.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 two 3\n"), "corrupt OBJ", id="obj-bad-index"),
    pytest.param(_file("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"), "index 0", id="obj-index-zero"),
    pytest.param(_file("binary.obj", b"\x89PNG\r\n\x1a\n\x00\x00" * 30), "not a text OBJ", id="obj-binary-garbage"),
    # truncated or corrupt PLY
    pytest.param(_file("notply.ply", "hello\n"), "not a PLY", id="ply-no-magic"),
    pytest.param(_file("noend.ply", "ply\nformat ascii 1.0\nelement vertex 3\n"), "not a PLY", id="ply-no-end-header"),
    pytest.param(_file("trunc.ply", ply_ascii_text(SPHERE_V, SPHERE_F)[:-400]), "truncated", id="ply-ascii-truncated"),
    pytest.param(_truncated_binary_ply, "truncated", id="ply-binary-truncated"),
    pytest.param(_file("more.ply", ply_binary_bytes(SPHERE_V, SPHERE_F, n_faces=400)),
                 "truncated|wrong element count", id="ply-binary-count-too-high"),
    pytest.param(_file("fewer.ply", ply_binary_bytes(SPHERE_V, SPHERE_F, n_faces=300)),
                 "wrong element count", id="ply-binary-count-too-low"),
    pytest.param(_file("vcount.ply", ply_binary_bytes(SPHERE_V, SPHERE_F, n_vertices=len(SPHERE_V) - 7)),
                 "wrong element count|face 0 has|out of range", id="ply-binary-vertex-count-wrong"),
    pytest.param(_file("extra.ply", ply_ascii_text(SPHERE_V, SPHERE_F, n_faces=300)),
                 "wrong element count", id="ply-ascii-count-too-low"),
    pytest.param(_file("type.ply", ply_ascii_text(TRI, [[0, 1, 2]], face_type="int128")),
                 "unknown PLY property type 'int128'", id="ply-unknown-type"),
    pytest.param(_file("fmt.ply", ply_ascii_text(TRI, [[0, 1, 2]]).replace("ascii", "utf8")),
                 "unknown PLY format", id="ply-unknown-format"),
    pytest.param(_file("noxyz.ply", ply_ascii_text(TRI, [[0, 1, 2]]).replace("property float z", "property float w")),
                 "lack x, y, z", id="ply-no-z"),
    # other formats
    pytest.param(_file("bad.stl", b"\x00" * 80 + struct.pack("<I", 1000) + b"\x00" * 50),
                 "truncated file or wrong header", id="stl-wrong-count"),
    pytest.param(_file("bad.glb", "this is not glTF"), "cannot parse GLB", id="glb-garbage"),
    # parses, but nothing to segment
    pytest.param(_file("cloud.off", off_text(SPHERE_V, [])), "no faces", id="point-cloud-off"),
    pytest.param(_file("cloud.ply", ply_ascii_text(SPHERE_V, [])), "no faces", id="point-cloud-ply"),
    pytest.param(_file("cloud.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"), "no faces", id="point-cloud-obj"),
    pytest.param(_strips_ply, "triangle strips are not supported", id="ply-tristrips-only"),
    pytest.param(_file("flat.off", off_text([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2], [0, 0, 1], [2, 2, 2]])),
                 "all 3 faces are degenerate", id="only-degenerate-faces"),
    pytest.param(_file("range.off", off_text(TRI, [[0, 1, 2], [0, 2, 7]])), "face 1 uses vertex 7.*3 vertices",
                 id="face-indexes-missing-vertex"),
    pytest.param(_file("negative.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -5\n"), "out of range",
                 id="obj-relative-index-out-of-range"),
    pytest.param(_file("nan.off", off_text([[0, 0, float("nan")], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])),
                 "NaN or infinite.*vertex 0", id="nan-coordinate"),
    pytest.param(_file("inf.ply", ply_ascii_text([[0, 0, 0], [1, float("inf"), 0], [0, 1, 0]], [[0, 1, 2]])),
                 "NaN or infinite.*vertex 1", id="inf-coordinate"),
    # hostile headers: refused from the header, before anything of that size exists
    pytest.param(_file("huge.off", f"OFF\n{HUGE} {HUGE} 0\n0 0 0\n"), "header declares .* need at least",
                 id="off-header-claims-too-much"),
    pytest.param(_file("huge.ply", ply_binary_bytes(TRI, [[0, 1, 2]], n_faces=HUGE)),
                 "header declares .* need at least", id="ply-binary-header-claims-too-much"),
    pytest.param(_file("hugev.ply", ply_binary_bytes(TRI, [[0, 1, 2]], n_vertices=HUGE)),
                 "header declares .* need at least", id="ply-binary-vertex-count-huge"),
    pytest.param(_file("huge_ascii.ply", ply_ascii_text(TRI, [[0, 1, 2]], n_faces=HUGE)),
                 "header declares .* need at least", id="ply-ascii-header-claims-too-much"),
    pytest.param(_limit_before_parsing, "2000 faces exceed the limit of 1000", id="above-max-faces-from-header"),
    pytest.param(_quads_over_limit, "600 faces make 1200 triangles.*limit of 1000", id="above-max-faces-after-triangulation"),
    pytest.param(_good("--max-memory", "100KiB"), f"320 faces exceed the limit of {100 * 1024 // BYTES_PER_FACE}",
                 id="above-default-max-faces-from-memory-budget"),
    pytest.param(_good("--max-faces", "100", name="good.obj"), "320 faces exceed the limit of 100", id="obj-above-max-faces"),
    # parameters
    pytest.param(_good("-k", "321"), "n_segments=321 exceeds the number of faces", id="k-above-faces"),
    pytest.param(_good("-k", "200", "--proxy-faces", "50", "--resolution", "multires", name="big.off"),
                 r"n_segments=200 exceeds the 50 faces of the proxy; raise --proxy-faces", id="k-above-proxy-faces"),
    pytest.param(_good("--delta", "2"), "--delta must lie in", id="delta-above-one"),
    pytest.param(_good("--seed", "-1"), "--seed must be at least 0", id="negative-seed"),
    pytest.param(_good("--proxy-faces", "10"), "--proxy-faces must be at least 50", id="proxy-faces-too-small"),
    pytest.param(_good("--max-memory", "lots"), "cannot read memory size", id="bad-memory-size"),
    pytest.param(_good("--resolution", "full", "--max-memory", "100KiB", "--max-faces", "100000"),
                 "320 faces need about", id="full-resolution-over-budget"),
    # outputs
    pytest.param(_output_case("missing_dir"), "does not exist", id="output-dir-missing"),
    pytest.param(_output_case("parent_is_file"), "is not a directory", id="output-parent-is-a-file"),
    pytest.param(_output_case("unwritable_dir"), "cannot write", id="output-dir-not-writable", marks=root_only_skip),
    pytest.param(_output_case("is_directory"), "is a directory", id="output-is-a-directory"),
    pytest.param(_output_case("equals_input"), "overwrite the input", id="output-equals-input"),
    pytest.param(_output_case("seg_equals_input"), "overwrite the input", id="seg-output-equals-input"),
    pytest.param(_output_case("two_outputs_same_file"), "two outputs", id="two-outputs-same-file"),
    pytest.param(_output_case("split_dir_is_file"), "not a directory", id="split-dir-is-a-file"),
]


@pytest.mark.parametrize("make,problem", BAD_INPUTS)
def test_bad_input_is_refused_cleanly(tmp_path, capsys, make, problem):
    argv, named = make(tmp_path)
    before = files_under(tmp_path)
    start = time.perf_counter()
    code = main(["segment", *argv])
    elapsed = time.perf_counter() - start
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("multinmf: error: "), err
    assert named in lines[0], f"message does not name {named}: {err}"
    assert __import__("re").search(problem, lines[0]), f"{problem!r} not in {err}"
    assert files_under(tmp_path) == before, "an output or temporary file was left behind"
    assert elapsed < 10, "a refusal should come quickly"


@pytest.mark.parametrize("argv,option", [
    (["-k", "0"], "-k"), (["-k", "-2"], "-k"), (["-k", "2.5"], "-k"), (["-k", "nan"], "-k"),
    (["-k", "3", "--sigma", "-1"], "--sigma"), (["-k", "3", "--sigma", "nan"], "--sigma"),
    (["-k", "3", "--delta", "-0.1"], "--delta"), (["-k", "3", "--eta", "nan"], "--eta"),
    (["-k", "3", "--smoothing", "inf"], "--smoothing"), (["-k", "3", "--proxy-faces", "0"], "--proxy-faces"),
    (["-k", "3", "--threads", "0"], "--threads"), (["-k", "3", "--max-faces", "-5"], "--max-faces"),
    (["-k", "3", "--patch-faces", "1.5"], "--patch-faces"), (["-k", "3", "--seed", "x"], "--seed"),
])
def test_bad_parameters_are_refused_by_the_parser(tmp_path, capsys, argv, option):
    mesh = write_off(tmp_path / "good.off", SPHERE_V, SPHERE_F)
    before = files_under(tmp_path)
    code = main(["segment", str(mesh), "-o", str(tmp_path / "o.ply"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert option in err.strip().splitlines()[-1]
    assert files_under(tmp_path) == before


def test_hostile_header_is_refused_without_allocating(tmp_path):
    """A 10^12-face claim is refused from the header: fast, and far below that size in memory."""
    import tracemalloc

    path = tmp_path / "huge.ply"
    path.write_bytes(ply_binary_bytes(TRI, [[0, 1, 2]], n_vertices=HUGE, n_faces=HUGE))
    tracemalloc.start()
    with pytest.raises(Exception, match="header declares"):
        load_mesh(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 10 << 20


def test_subprocess_reports_a_corrupt_file_without_traceback(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(ply_binary_bytes(SPHERE_V, SPHERE_F, n_faces=10**9))
    run = subprocess.run([sys.executable, "-m", "multinmf", "segment", str(bad), "-k", "3", "-o",
                          str(tmp_path / "o.ply")], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith(f"multinmf: error: {bad}: ") and "Traceback" not in run.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.ply"]


# ----------------------------------------------------------------------------- messy meshes that must segment


def _vertex_components(V: np.ndarray, polygons: list[list[int]]) -> np.ndarray:
    """Component of every polygon, joining polygons that share a vertex position."""
    _, weld = np.unique(np.asarray(V), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    rows = np.repeat(np.arange(len(polygons)), [len(p) for p in polygons])
    cols = weld[np.concatenate([np.asarray(p, dtype=np.int64) for p in polygons])]
    incidence = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(polygons), weld.max() + 1)).tocsr()
    return connected_components(incidence @ incidence.T, directed=False)[1]


def _with_far_sphere(V, polygons, seed=0):
    """Add a far-away sphere and shuffle all faces: labels in the wrong order would mix the two."""
    V = np.asarray(V, dtype=float)
    far = SPHERE_V * 0.5 + [100.0, 0, 0]
    polygons = [list(p) for p in polygons] + (SPHERE_F + len(V)).tolist()
    order = np.random.default_rng(seed).permutation(len(polygons))
    return np.vstack([V, far]), [polygons[i] for i in order]


def _polygon_sphere():
    """The sphere with its triangles merged pairwise into quads where possible, plus a pentagon."""
    polys, used = [], set()
    F = SPHERE_F.tolist()
    edge_face = {}
    for i, f in enumerate(F):
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            edge_face[(a, b)] = i
    for i, f in enumerate(F):
        if i in used:
            continue
        a, b, c = f
        j = edge_face.get((b, a))
        if j is not None and j not in used and j != i:
            d = [v for v in F[j] if v not in (a, b)][0]
            polys.append([a, d, b, c])
            used |= {i, j}
        else:
            polys.append(f)
            used.add(i)
    return SPHERE_V, polys


def _messy(kind: str):
    V, F = SPHERE_V.copy(), SPHERE_F.tolist()
    if kind == "duplicate-vertices":  # a triangle soup: every face has its own three vertices
        V = SPHERE_V[SPHERE_F].reshape(-1, 3)
        F = np.arange(len(V)).reshape(-1, 3).tolist()
    elif kind == "duplicate-faces":
        F = F + F[:40]
    elif kind == "zero-area-and-slivers":
        a, b, c = F[0]
        mid = len(V)
        V = np.vstack([V, (V[a] + V[b]) / 2 + 1e-9 * V[c]])
        F = F[1:] + [[a, mid, c], [mid, b, c], [a, b, mid], [a, a, b], [b, b, b]]
    elif kind == "inconsistent-orientation":
        F = [f[::-1] if i % 2 else f for i, f in enumerate(F)]
    elif kind == "non-manifold-edge":  # a fin: three faces on one edge
        a, b, _ = F[0]
        V = np.vstack([V, (V[a] + V[b]) * 0.75])
        F = F + [[a, b, len(V) - 1]]
    elif kind == "non-manifold-vertex":  # two spheres touching in one vertex
        other = -SPHERE_V + 2 * SPHERE_V[0]
        V = np.vstack([V, other])
        F = F + (SPHERE_F + len(SPHERE_V)).tolist()
    elif kind == "many-components":
        small = trimesh.creation.icosphere(0)
        V = np.vstack([small.vertices * 0.3 + [3 * (i % 5), 3 * (i // 5), 0] for i in range(20)])
        F = np.vstack([small.faces + 12 * i for i in range(20)]).tolist()
    elif kind == "isolated-triangles":
        rng = np.random.default_rng(1)
        extra = rng.normal(size=(15, 3)) * 0.05 + [0, 0, 5]
        F = F + (len(V) + np.arange(15).reshape(5, 3)).tolist()
        V = np.vstack([V, extra])
    elif kind == "quads-and-polygons":
        V, F = _polygon_sphere()
        quad = next(i for i, f in enumerate(F) if len(f) == 4)
        a, d, b, c = F[quad]
        V = np.vstack([V, (V[c] + V[a]) / 2])
        F[quad] = [a, d, b, c, len(V) - 1]  # a pentagon (with a T-junction on its last edge)
        tri = next(i for i, f in enumerate(F) if len(f) == 3)
        F[tri] = F[tri] + [F[tri][0]]  # a quad with a repeated vertex
        assert {3, 4, 5} <= {len(f) for f in F}
    elif kind == "unused-vertices":
        V = np.vstack([V, np.random.default_rng(2).normal(size=(50, 3)) + 20])
    elif kind == "tiny-scale":
        V = V * 1e-9
    elif kind == "huge-scale":
        V = V * 1e9 + 1e9
    else:
        raise AssertionError(kind)
    return np.asarray(V, dtype=float), F


MESSY = ["duplicate-vertices", "duplicate-faces", "zero-area-and-slivers", "inconsistent-orientation",
         "non-manifold-edge", "non-manifold-vertex", "many-components", "isolated-triangles",
         "quads-and-polygons", "unused-vertices", "tiny-scale", "huge-scale"]


@pytest.mark.parametrize("kind", MESSY)
@pytest.mark.parametrize("fmt", ["off", "ply"])
def test_messy_mesh_gets_one_label_per_file_face_in_file_order(tmp_path, kind, fmt):
    V, polygons = _with_far_sphere(*_messy(kind))
    path = tmp_path / f"messy.{fmt}"
    if fmt == "off":
        write_off(path, V, polygons)
    else:
        path.write_bytes(ply_binary_bytes(V, polygons))
    seg = tmp_path / "o.seg"
    assert main(["segment", str(path), "-k", "3", "-o", str(tmp_path / "o.ply"), "--seg", str(seg),
                 "--proxy-faces", "200", "--quiet"]) == 0
    labels = read_seg(seg)
    assert len(labels) == len(polygons)
    assert labels.min() == 0 and np.array_equal(np.unique(labels), np.arange(labels.max() + 1))
    component = _vertex_components(V, polygons)
    for label in np.unique(labels):  # a region never spans two pieces of the file
        assert len(np.unique(component[labels == label])) == 1, f"label {label} mixes components"


def test_single_triangle_and_tiny_meshes_segment(tmp_path):
    path = write_off(tmp_path / "one.off", TRI, [[0, 1, 2]])
    assert main(["segment", str(path), "-k", "1", "-o", str(tmp_path / "o.ply"), "--seg", str(tmp_path / "o.seg"),
                 "--quiet"]) == 0
    assert read_seg(tmp_path / "o.seg").tolist() == [0]
    tet_v = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    path = write_off(tmp_path / "tet.off", tet_v, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    assert main(["segment", str(path), "-k", "4", "-o", str(tmp_path / "t.ply"), "--seg", str(tmp_path / "t.seg"),
                 "--quiet"]) == 0
    assert len(read_seg(tmp_path / "t.seg")) == 4


def test_proxy_larger_than_mesh_uses_the_mesh_itself(tmp_path):
    path = write_off(tmp_path / "s.off", SPHERE_V, SPHERE_F)
    out = tmp_path / "o.json"
    assert main(["segment", str(path), "-k", "3", "-o", str(tmp_path / "o.ply"), "--json", str(out),
                 "--proxy-faces", "1000000", "--quiet"]) == 0
    summary = json.loads(out.read_text())
    assert summary["n_faces"] == 320 and summary["proxy_faces"] == 320


# ----------------------------------------------------------------------------- atomic outputs


def test_existing_outputs_survive_a_failure_and_are_replaced_whole(tmp_path, monkeypatch):
    path = write_off(tmp_path / "s.off", SPHERE_V, SPHERE_F)
    ply, seg = tmp_path / "o.ply", tmp_path / "o.seg"
    ply.write_text("old ply\n")
    seg.write_text("old seg\n")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("multinmf.formats.seg.write_seg", interrupted)  # Ctrl-C after the PLY was written
    argv = ["segment", str(path), "-k", "3", "-o", str(ply), "--seg", str(seg), "--quiet"]
    assert main(argv) == 130
    assert ply.read_text() == "old ply\n" and seg.read_text() == "old seg\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.ply", "o.seg", "s.off"]
    monkeypatch.undo()
    assert main(argv) == 0
    assert load_mesh(ply).n_faces == 320 and len(read_seg(seg)) == 320
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.ply", "o.seg", "s.off"]


# ----------------------------------------------------------------------------- property tests


def _primitive(draw) -> trimesh.Trimesh:
    kind = draw(st.sampled_from(["icosphere", "box", "capsule", "cylinder", "annulus", "cone", "torus"]))
    if kind == "icosphere":
        return trimesh.creation.icosphere(subdivisions=draw(st.integers(1, 3)))
    if kind == "box":
        return trimesh.creation.box(extents=draw(st.tuples(*[st.floats(0.2, 3.0)] * 3)))
    if kind == "capsule":
        return trimesh.creation.capsule(height=draw(st.floats(0.5, 3.0)), radius=0.5,
                                        count=[draw(st.integers(6, 16))] * 2)
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=0.5, height=draw(st.floats(0.5, 4.0)),
                                         sections=draw(st.integers(6, 32)))
    if kind == "annulus":
        return trimesh.creation.annulus(r_min=0.3, r_max=0.6, height=draw(st.floats(0.2, 2.0)),
                                        sections=draw(st.integers(6, 32)))
    if kind == "cone":
        return trimesh.creation.cone(radius=0.5, height=draw(st.floats(0.5, 3.0)), sections=draw(st.integers(6, 32)))
    return trimesh.creation.torus(1.0, draw(st.floats(0.2, 0.5)), major_sections=draw(st.integers(8, 24)),
                                  minor_sections=draw(st.integers(6, 12)))


@settings(max_examples=15, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_random_primitives_segment_into_connected_regions_deterministically(data):
    shape = _primitive(data.draw)
    V, F = np.asarray(shape.vertices, dtype=float), np.asarray(shape.faces)
    k = data.draw(st.integers(1, min(6, len(F))), label="k")
    seed = data.draw(st.integers(0, 2**31 - 1), label="seed")
    proxy_faces = data.draw(st.sampled_from([60, 300, 3000]), label="proxy_faces")
    first = segment(V, F, k, random_state=seed, proxy_faces=proxy_faces)
    labels = first.labels
    assert labels.shape == (len(F),) and labels.dtype.kind == "i"
    assert labels.min() == 0 and labels.max() == first.n_regions - 1
    assert np.array_equal(np.unique(labels), np.arange(first.n_regions))
    graph = dual_graph(as_mesh(V, F))
    pieces = split_disconnected(labels, graph)
    assert len(np.unique(pieces)) == first.n_regions, "a region is not connected"
    again = segment(V, F, k, random_state=seed, proxy_faces=proxy_faces)
    assert np.array_equal(again.labels, labels), "same seed, different labels"


# ----------------------------------------------------------------------------- reproducibility


@pytest.fixture(scope="module")
def table():
    shape = datasets.make("table", 600)
    return np.asarray(shape.vertices), np.asarray(shape.faces)


@pytest.fixture(scope="module")
def table_labels(table):
    V, F = table
    return segment(V, F, 4, random_state=3).labels


def test_permuting_faces_permutes_the_labels(table, table_labels):
    V, F = table
    order = np.random.default_rng(7).permutation(len(F))
    permuted = segment(V, F[order], 4, random_state=3).labels
    back = np.empty_like(permuted)
    back[order] = permuted
    assert compare(V, F, back, table_labels)["ri"] == 0


def test_one_thread_and_two_threads_give_the_same_labels(table, table_labels):
    V, F = table
    with threadpool_limits(limits=1):
        one = segment(V, F, 4, random_state=3).labels
    with threadpool_limits(limits=2):
        two = segment(V, F, 4, random_state=3).labels
    assert np.array_equal(one, two) and np.array_equal(one, table_labels)


def test_cli_runs_are_reproducible_and_the_json_records_how(tmp_path, table):
    V, F = table
    mesh = tmp_path / "table.off"
    off.write_off(mesh, V, F)
    summaries, labels = [], []
    for threads in ("1", "2"):
        out = tmp_path / threads
        out.mkdir()
        assert main(["segment", str(mesh), "-k", "4", "--seed", "5", "--threads", threads, "-o", str(out / "o.ply"),
                     "--seg", str(out / "o.seg"), "--json", str(out / "o.json"), "--quiet"]) == 0
        labels.append((out / "o.seg").read_text())
        summaries.append(json.loads((out / "o.json").read_text()))
    assert labels[0] == labels[1]
    for summary in summaries:
        assert summary["version"] == __version__
        assert summary["params"]["random_state"] == 5 and summary["params"]["k"] == 4
        assert {"method", "resolution", "solver", "proxy_faces", "sparsity", "max_memory"} <= set(summary["params"])
        assert summary["input"] == str(mesh) and len(summary["input_sha256"]) == 64
        assert summary["max_faces"] == (4 << 30) // BYTES_PER_FACE


def test_an_internal_error_is_one_line_with_exit_code_1(tmp_path, capsys, monkeypatch):
    import multinmf.api

    def broken(*args, **kwargs):
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(multinmf.api, "segment_many", broken)
    path = write_off(tmp_path / "s.off", SPHERE_V, SPHERE_F)
    argv = ["segment", str(path), "-k", "3", "-o", str(tmp_path / "o.ply"), "--quiet"]
    monkeypatch.delenv("MULTINMF_DEBUG", raising=False)
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("multinmf: internal error: RuntimeError: simulated bug") and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.off"]
    monkeypatch.setenv("MULTINMF_DEBUG", "1")
    with pytest.raises(RuntimeError, match="simulated bug"):
        main(argv)
