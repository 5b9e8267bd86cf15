"""Reliability of mesh reading (issue 20, causes 2-4): memory follows the header, never the file
size; corrupt counts and indices are refused; any finite scale segments as scale 1 does."""

from __future__ import annotations

import struct
import tracemalloc
import warnings

import numpy as np
import pytest
import trimesh

from multinmf import datasets, segment
from multinmf.errors import MeshError
from multinmf.formats import load_mesh
from multinmf.formats import write_labelled_mesh
from multinmf.mesh import from_arrays
from multinmf.metrics import rand_index_error

SPHERE = trimesh.creation.icosphere(4)  # 5120 faces: its text files outgrow the 64 KiB header read
SPHERE_V, SPHERE_F = np.asarray(SPHERE.vertices), np.asarray(SPHERE.faces)
TRI_V, TRI_F = np.eye(3), np.array([[0, 1, 2]])
PADDED_SIZE = 12 * 10**9  # apparent size of the sparse files: nothing is written
MEMORY_BOUND = 16 << 20  # bytes Python may allocate while refusing one (tracemalloc sees numpy too)


def off_bytes(V, F, n_faces=None) -> bytes:
    lines = ["OFF", f"{len(V)} {len(F) if n_faces is None else n_faces} 0"]
    lines += [" ".join(repr(float(x)) for x in v) for v in V] + [" ".join(map(str, [len(f), *f])) for f in F]
    return ("\n".join(lines) + "\n").encode()


def ply_ascii_bytes(V, F) -> bytes:
    header = ["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x", "property float y",
              "property float z", f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    body = [" ".join(repr(float(x)) for x in v) for v in V] + [" ".join(map(str, [len(f), *f])) for f in F]
    return ("\n".join(header + body) + "\n").encode()


def ply_binary_bytes(V, faces, index_type="int", count_type="uchar") -> bytes:
    codes = {"int": "i", "float": "f", "double": "d", "uchar": "B"}
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list {count_type} {index_type} vertex_indices\nend_header\n")
    records = b"".join(struct.pack(f"<{codes[count_type]}{len(f)}{codes[index_type]}", len(f), *f) for f in faces)
    return header.encode() + np.asarray(V, "<f4").tobytes() + records


def obj_bytes(V, F, indent="") -> bytes:
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in V]
    lines += [indent + "f " + " ".join(str(i + 1) for i in f) for f in F]
    return ("\n".join(lines) + "\n").encode()


def stl_bytes(V, F) -> bytes:
    return trimesh.Trimesh(V, F, process=False).export(file_type="stl")


VALID = {
    "sphere.off": lambda: off_bytes(SPHERE_V, SPHERE_F),
    "sphere_ascii.ply": lambda: ply_ascii_bytes(SPHERE_V, SPHERE_F),
    "sphere_binary.ply": lambda: ply_binary_bytes(SPHERE_V, SPHERE_F),
    "sphere.obj": lambda: obj_bytes(SPHERE_V, SPHERE_F),
    "sphere.stl": lambda: stl_bytes(SPHERE_V, SPHERE_F),
    "triangle.off": lambda: off_bytes(TRI_V, TRI_F),
    "triangle_binary.ply": lambda: ply_binary_bytes(TRI_V, TRI_F),
    "triangle_mixed.ply": lambda: ply_binary_bytes(np.vstack([TRI_V, [[1, 1, 0]]]), [[0, 1, 2], [0, 1, 3, 2]]),
}


def refusal_and_peak(path, **options) -> tuple[str, int]:
    """The one-line message refusing ``path`` and the peak bytes Python allocated meanwhile."""
    tracemalloc.start()
    try:
        with pytest.raises(MeshError) as info:
            load_mesh(path, **options)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    return message, peak


@pytest.mark.parametrize("name", sorted(VALID))
def test_memory_follows_the_header_not_the_file_size(tmp_path, name):
    """Cause 2: a valid file padded far beyond its declared elements (a sparse 12 GB file here) is
    refused without being read, in memory bounded whatever its size; up to 4 KiB of trailing
    whitespace stays accepted, more is refused; OBJ face lines are counted however they are indented."""
    content = VALID[name]()
    expected = load_mesh(_write(tmp_path / name, content))

    for blank in (b"\n", b" \n" * 2047 + b"\n"):  # up to 4 KiB of whitespace: accepted, same mesh
        mesh = load_mesh(_write(tmp_path / f"blank_{name}", content + blank))
        assert np.array_equal(mesh.faces, expected.faces) and np.array_equal(mesh.vertices, expected.vertices)

    padded = tmp_path / f"padded_{name}"
    with open(padded, "wb") as handle:
        handle.write(content)
        handle.truncate(PADDED_SIZE)
    message, peak = refusal_and_peak(padded)
    assert peak < MEMORY_BOUND, f"{peak} bytes allocated to refuse a padded file"
    assert "padded" in message or "binary data" in message

    spaces = _write(tmp_path / f"spaces_{name}", content + b" " * 5000)
    message, _ = refusal_and_peak(spaces)
    assert "padded" in message

    if name == "sphere.obj":  # the early face count sees indented face lines, before parsing
        indented = _write(tmp_path / "indented.obj", obj_bytes(SPHERE_V, SPHERE_F, indent=" \t "))
        message, peak = refusal_and_peak(indented, max_faces=1000)
        assert f"{len(SPHERE_F)} faces exceed the limit of 1000" in message
        assert peak < MEMORY_BOUND


def _write(path, content: bytes):
    path.write_bytes(content)
    return path


def _extra_faces(n_declared: int) -> bytes:
    return off_bytes(SPHERE_V, np.vstack([SPHERE_F, SPHERE_F]), n_faces=n_declared)


CORRUPT = {
    # an OFF header declaring fewer faces than the file holds: the rest is not ignored
    "more_faces.off": (lambda: _extra_faces(len(SPHERE_F)), "wrong element count"),
    "two_more_faces.off": (lambda: off_bytes(TRI_V, np.vstack([TRI_F, TRI_F, TRI_F]), n_faces=1),
                           "wrong element count: data follows the 3 vertices and 1 faces"),
    "more_lines.ply": (lambda: ply_ascii_bytes(TRI_V, TRI_F) + b"3 0 1 2\n", "wrong element count"),
    # float vertex indices that are not integers are refused, never truncated
    "float_index.ply": (lambda: ply_binary_bytes(TRI_V, [[0, 1.5, 2]], index_type="float"),
                        "face 0 has a vertex index that is not an integer \\(1.5\\)"),
    "nan_index.ply": (lambda: ply_binary_bytes(np.vstack([TRI_V, TRI_V]), [[0, 1, 2], [3, 4, float("nan")]],
                                               index_type="double"), "face 1 has a vertex index that is not"),
    "mixed_float_index.ply": (lambda: ply_binary_bytes(np.vstack([TRI_V, [[1, 1, 0]]]), [[0, 1, 2], [0, 1, 3.25, 2]],
                                                       index_type="float"), "face 1 has a vertex index that is not"),
    "float_count.ply": (lambda: ply_binary_bytes(TRI_V, [[0, 1, 2]], count_type="float"), "integer count type"),
}


@pytest.mark.parametrize("name", sorted(CORRUPT))
def test_corrupt_counts_and_indices_are_refused(tmp_path, name):
    """Cause 3: faces beyond the declared count and non-integer float vertex indices are refused
    with one line naming the file, not silently dropped or truncated."""
    make, problem = CORRUPT[name]
    path = _write(tmp_path / name, make())
    with pytest.raises(MeshError, match=problem) as info:
        load_mesh(path)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_extreme_finite_scales_segment_as_scale_one(tmp_path):
    """Cause 4: coordinates x1e300 or x1e-300 are neither degenerate nor overflow: the labels are
    those of scale 1 up to rounding (a table's top and four legs), without a warning, and outputs
    keep the original coordinates."""
    shape = datasets.make("table", 600)
    labels = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for scale in (1.0, 1e300, 1e-300):
            V = shape.vertices * scale
            labels[scale] = segment(V, shape.faces, 5, proxy_faces=300).labels
            mesh = from_arrays(V, shape.faces)
            write_labelled_mesh(tmp_path / "out.ply", mesh, labels[scale])
            np.testing.assert_allclose(load_mesh(tmp_path / "out.ply").vertices, V, rtol=1e-6)  # float32 at scale 1
    for scale in (1e300, 1e-300):
        assert rand_index_error(labels[scale], labels[1.0]) < 0.01


def test_the_proxy_and_labels_do_not_depend_on_the_scale():
    """Cause 4 at moderate scales: decimation runs in a fixed box, so any power-of-two scale gives
    the labels of scale 1 exactly (other factors differ only by rounding)."""
    shape = datasets.make("starfish", 4000)
    reference = segment(shape.vertices, shape.faces, 6, progress=False).labels
    for exponent in (-30, 40):
        scaled = segment(np.ldexp(shape.vertices, exponent), shape.faces, 6, progress=False).labels
        assert np.array_equal(scaled, reference), exponent
