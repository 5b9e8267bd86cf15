"""Out-of-core PLY: BinaryPly reads a binary PLY of triangles a block of faces at a time, and
write_ply_stream / write_seg_stream write the same bytes as write_ply / write_seg, block by block."""

from __future__ import annotations

import numpy as np
import pytest

from multinmf.colors import colors_of
from multinmf.errors import MeshError, ParameterError
from multinmf.formats import write_labelled_mesh
from multinmf.formats.ply import BinaryPly, write_ply, write_ply_stream
from multinmf.formats.seg import write_seg, write_seg_stream
from multinmf.mesh import from_arrays

#: PLY type names of numpy types.
_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}


def _mesh(n_vertices: int = 30, n_faces: int = 50, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random triangles; coordinates float32 holds exactly, so that a file written as float32 reads back equal."""
    rng = np.random.default_rng(seed)
    V = rng.random((n_vertices, 3)).astype(np.float32).astype(np.float64)
    return V, rng.integers(0, n_vertices, (n_faces, 3))


def _write_binary_ply(path, elements: list[tuple[str, np.ndarray]], order: str = "<") -> None:
    """A binary PLY of structured arrays, one per element; in a ``face`` array the fields ``n`` and
    ``i`` (the corner count and the (c,) indices) make the ``vertex_indices`` list."""
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    header, body = [f"ply\nformat {fmt} 1.0\ncomment built by test_ply_stream\n"], []
    for name, table in elements:
        header.append(f"element {name} {len(table)}\n")
        types = {field: _PLY_NAMES[table.dtype[field].base.str[1:]] for field in table.dtype.names}
        for field in table.dtype.names:
            if field == "i":
                header.append(f"property list {types['n']} {types['i']} vertex_indices\n")
            elif field != "n":
                header.append(f"property {types[field]} {field}\n")
        body.append(table.astype(table.dtype.newbyteorder(order)).tobytes())
    path.write_bytes("".join(header).encode("ascii") + b"end_header\n" + b"".join(body))


def _vertex_table(V: np.ndarray) -> np.ndarray:
    """Vertices with properties around x, y, z: a normal before and a colour after."""
    table = np.zeros(len(V), dtype=[("nx", "f4"), ("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1")])
    table["x"], table["y"], table["z"] = V.T
    return table


def _face_table(F: np.ndarray, index_type: str = "u4") -> np.ndarray:
    """Faces of ``F.shape[1]`` corners with a flag and a quality after the list."""
    table = np.zeros(len(F), dtype=[("n", "u1"), ("i", index_type, (F.shape[1],)), ("flags", "i2"),
                                    ("quality", "f4")])
    table["n"], table["i"], table["flags"] = F.shape[1], F, 7
    return table


def _faces_in_blocks(ply: BinaryPly, block_faces: int) -> np.ndarray:
    blocks = list(ply.face_blocks(block_faces))
    assert [start for start, _ in blocks] == list(range(0, ply.n_faces, block_faces))
    assert all(faces.dtype == np.int64 and faces.flags.c_contiguous for _, faces in blocks)
    return np.concatenate([faces for _, faces in blocks])


# ----------------------------------------------------------------------------- reading


@pytest.mark.parametrize("colored", [False, True])
def test_reads_back_what_write_ply_wrote(tmp_path, colored):
    V, F = _mesh()
    labels = np.arange(len(F)) % 4
    path = tmp_path / "m.ply"
    write_ply(path, V, F, colors_of(labels) if colored else None, labels if colored else None)
    ply = BinaryPly.open(path)
    assert (ply.path, ply.n_vertices, ply.n_faces) == (path, len(V), len(F))
    vertices = ply.read_vertices()
    assert vertices.dtype == np.float64 and vertices.shape == (len(V), 3)
    np.testing.assert_array_equal(vertices, V)
    np.testing.assert_array_equal(_faces_in_blocks(ply, 7), F)
    np.testing.assert_array_equal(_faces_in_blocks(ply, 1 << 20), F)


def test_reads_float64_vertices_that_float32_cannot_hold(tmp_path):
    V, F = _mesh()
    V[0] = [1e300, -1e-300, 0.0]
    write_ply(tmp_path / "m.ply", V, F)
    np.testing.assert_array_equal(BinaryPly.open(tmp_path / "m.ply").read_vertices(), V)


@pytest.mark.parametrize("order", ["<", ">"])
@pytest.mark.parametrize("layout", ["camera vertex face", "vertex camera face", "face vertex", "vertex face camera"])
def test_extra_properties_elements_and_byte_orders(tmp_path, order, layout):
    V, F = _mesh(40, 33, seed=1)
    camera = np.ones(3, dtype=[("fov", "f4"), ("id", "i4")])
    tables = {"camera": camera, "vertex": _vertex_table(V), "face": _face_table(F, "i4")}
    path = tmp_path / "m.ply"
    _write_binary_ply(path, [(name, tables[name]) for name in layout.split()], order)
    ply = BinaryPly.open(path)
    assert (ply.n_vertices, ply.n_faces) == (len(V), len(F))
    np.testing.assert_array_equal(ply.read_vertices(), V)
    np.testing.assert_array_equal(_faces_in_blocks(ply, 7), F)
    np.testing.assert_array_equal(_faces_in_blocks(ply, 5), F)


def test_reads_integer_valued_float_indices(tmp_path):
    V, F = _mesh()
    _write_binary_ply(tmp_path / "m.ply", [("vertex", _vertex_table(V)), ("face", _face_table(F, "f4"))])
    np.testing.assert_array_equal(_faces_in_blocks(BinaryPly.open(tmp_path / "m.ply"), 7), F)


def test_faces_of_any_range(tmp_path):
    V, F = _mesh(n_faces=50)
    write_ply(tmp_path / "m.ply", V, F)
    ply = BinaryPly.open(tmp_path / "m.ply")
    for start, stop in [(0, 50), (0, 1), (49, 50), (13, 31), (20, 20), (50, 50), (3, 4)]:
        faces = ply.faces(start, stop)
        assert faces.dtype == np.int64 and faces.shape == (stop - start, 3)
        np.testing.assert_array_equal(faces, F[start:stop])
    for start, stop in [(-1, 3), (5, 4), (0, 51)]:
        with pytest.raises(ValueError):
            ply.faces(start, stop)
    with pytest.raises(ValueError):
        next(ply.face_blocks(0))


# ----------------------------------------------------------------------------- refused files


def _refused(path, message: str, read=lambda ply: None) -> None:
    """Opening ``path`` (then ``read``) raises a MeshError that starts with the path and contains ``message``."""
    with pytest.raises(MeshError) as caught:
        read(BinaryPly.open(path))
    assert str(caught.value).startswith(f"{path}: ") and message in str(caught.value)
    assert "\n" not in str(caught.value)


def _read_all(ply: BinaryPly) -> None:
    for _ in ply.face_blocks(4):
        pass


def test_refuses_ascii_ply(tmp_path):
    path = tmp_path / "a.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    _refused(path, "out-of-core reading needs binary PLY")


def test_refuses_files_that_are_not_meshes_of_fixed_size_records(tmp_path):
    V, F = _mesh()
    (tmp_path / "not.ply").write_bytes(b"OFF\n3 1 0\n")
    _refused(tmp_path / "not.ply", "not a PLY file")
    _write_binary_ply(tmp_path / "cloud.ply", [("vertex", _vertex_table(V))])
    _refused(tmp_path / "cloud.ply", "no faces")
    _write_binary_ply(tmp_path / "flat.ply", [("vertex", np.zeros(3, dtype=[("x", "f4"), ("y", "f4")])),
                                              ("face", _face_table(F[:1] % 3))])
    _refused(tmp_path / "flat.ply", "lack x, y, z")
    late_list = np.zeros(len(F), dtype=[("flags", "i2"), ("n", "u1"), ("i", "i4", (3,))])
    late_list["n"], late_list["i"] = 3, F
    _write_binary_ply(tmp_path / "late.ply", [("vertex", _vertex_table(V)), ("face", late_list)])
    _refused(tmp_path / "late.ply", "face lists must come first")


def test_refuses_a_face_that_is_not_a_triangle_naming_it(tmp_path):
    V, F = _mesh()
    triangles, quad = _face_table(F, "i4"), _face_table(np.append(F[9], 0)[None], "i4")
    path = tmp_path / "quad.ply"
    _write_binary_ply(path, [("vertex", _vertex_table(V)), ("face", triangles)])
    data, size = path.read_bytes(), triangles.itemsize
    start = len(data) - triangles.nbytes + 9 * size
    path.write_bytes(data[:start] + quad.tobytes() + data[start + size:])  # face 9 a quad
    _refused(path, "face 9 is not a triangle; out-of-core reading needs triangle faces", _read_all)
    np.testing.assert_array_equal(BinaryPly.open(path).faces(0, 9), F[:9])


def test_refuses_an_index_out_of_range_naming_the_face(tmp_path):
    V, F = _mesh()
    for face, index in [(13, len(V)), (2, -1)]:
        bad = F.copy()
        bad[face, 1] = index
        write_ply(tmp_path / "bad.ply", V, bad)
        _refused(tmp_path / "bad.ply", f"face indices out of range (face {face} uses vertex {index}, "
                                       f"but the mesh has {len(V)} vertices)", _read_all)
        np.testing.assert_array_equal(BinaryPly.open(tmp_path / "bad.ply").faces(face + 1, len(F)), F[face + 1:])


def test_refuses_a_non_integer_index_naming_the_face(tmp_path):
    V, F = _mesh()
    table = _face_table(F, "f4")
    table["i"][10, 2] = 1.5
    _write_binary_ply(tmp_path / "m.ply", [("vertex", _vertex_table(V)), ("face", table)])
    _refused(tmp_path / "m.ply", "face 10 has a vertex index that is not an integer (1.5)", _read_all)


def test_refuses_a_truncated_file(tmp_path):
    V, F = _mesh()
    path = tmp_path / "m.ply"
    write_ply(path, V, F)
    path.write_bytes(path.read_bytes()[:-1])
    _refused(path, "truncated file")


def test_refuses_non_finite_vertices_naming_the_first(tmp_path):
    V, F = _mesh()
    V[[4, 17]] = [np.nan, 0, 0], [0, np.inf, 0]
    write_ply(tmp_path / "m.ply", V, F)
    _refused(tmp_path / "m.ply", "2 vertices have NaN or infinite coordinates (the first is vertex 4)",
             BinaryPly.read_vertices)


def test_refuses_a_missing_file(tmp_path):
    _refused(tmp_path / "none.ply", "cannot read file")


# ----------------------------------------------------------------------------- writing


def _blocks(F: np.ndarray, labels: np.ndarray, cuts: list[int]):
    """Faces, colours and labels between consecutive ``cuts`` (repeated cuts make empty blocks)."""
    bounds = [0, *cuts, len(F)]
    return [(F[a:b], colors_of(labels[a:b]), labels[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]


@pytest.mark.parametrize("cuts", [[], [0], [1], [7, 14, 21], [10, 10, 10], [0, 25, 49, 50, 50]])
@pytest.mark.parametrize("tiny", [False, True])
def test_write_ply_stream_writes_the_bytes_of_write_ply(tmp_path, cuts, tiny):
    V, F = _mesh(n_faces=50)
    if tiny:
        V[3] = [1e-300, 2.0, 1e300]  # stored as double: float32 would make them 0 and infinity
    labels = np.arange(len(F)) * 7 % 30
    write_ply(tmp_path / "whole.ply", V, F, colors_of(labels), labels)
    write_ply_stream(tmp_path / "stream.ply", V, len(F), iter(_blocks(F, labels, cuts)))
    assert (tmp_path / "stream.ply").read_bytes() == (tmp_path / "whole.ply").read_bytes()


def test_per_block_colours_give_write_labelled_mesh_bytes(tmp_path):
    V, F = _mesh(n_faces=50)
    labels = np.arange(len(F)) % 23  # beyond the 20 palette colours
    write_labelled_mesh(tmp_path / "whole.ply", from_arrays(V, F), labels)
    write_ply_stream(tmp_path / "stream.ply", V, len(F), _blocks(F, labels, [16, 32, 48]))
    assert (tmp_path / "stream.ply").read_bytes() == (tmp_path / "whole.ply").read_bytes()


@pytest.mark.parametrize("n_faces", [49, 51])
def test_write_ply_stream_refuses_blocks_that_miss_the_face_count_and_leaves_no_file(tmp_path, n_faces):
    V, F = _mesh(n_faces=50)
    labels = np.zeros(len(F), dtype=np.int64)
    target = tmp_path / "out.ply"
    with pytest.raises(ParameterError, match=f"^{target}: the face blocks hold"):
        write_ply_stream(target, V, n_faces, _blocks(F, labels, [20]))
    assert list(tmp_path.iterdir()) == []
    target.write_text("old\n")
    with pytest.raises(ParameterError):
        write_ply_stream(target, V, n_faces, _blocks(F, labels, [20]))
    assert target.read_text() == "old\n" and list(tmp_path.iterdir()) == [target]


def test_write_ply_stream_leaves_no_file_when_the_blocks_fail(tmp_path):
    V, F = _mesh()

    def failing():
        yield F[:5], colors_of(np.zeros(5)), np.zeros(5)
        raise RuntimeError("the pipeline failed")

    with pytest.raises(RuntimeError):
        write_ply_stream(tmp_path / "out.ply", V, len(F), failing())
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("cuts", [[], [0, 0], [3, 3, 9], [1, 2, 3, 4]])
def test_write_seg_stream_writes_the_bytes_of_write_seg(tmp_path, cuts):
    labels = np.array([0, 5, 5, 12, -1, 3, 1234567890123, 0, 7, 7])
    write_seg(tmp_path / "whole.seg", labels)
    write_seg_stream(tmp_path / "stream.seg", np.split(labels, cuts))
    assert (tmp_path / "stream.seg").read_bytes() == (tmp_path / "whole.seg").read_bytes()


def test_write_seg_stream_of_no_blocks_is_an_empty_file(tmp_path):
    write_seg_stream(tmp_path / "empty.seg", [])
    assert (tmp_path / "empty.seg").read_bytes() == b""
