"""The command line, run in-process (``main``) and once as ``python -m multinmf``."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from multinmf.cli import main
from multinmf import load_mesh
from multinmf.formats.seg import read_seg

from conftest import shared_file


@pytest.fixture(scope="module")
def starfish(tmp_path_factory):
    folder = tmp_path_factory.mktemp("starfish")
    mesh, truth = folder / "starfish.off", folder / "truth.seg"
    assert main(["generate", "starfish", "--faces", "2000", "-o", str(mesh), "--seg", str(truth)]) == 0
    return mesh, truth


def test_segment_writes_every_output(starfish, tmp_path, capsys):
    mesh, truth = starfish
    out = tmp_path / "out.ply"
    args = ["segment", str(mesh), "-k", "6", "-o", str(out), "--seg", str(tmp_path / "out.seg"),
            "--json", str(tmp_path / "out.json"), "--memberships", str(tmp_path / "h.npy"),
            "--split-dir", str(tmp_path / "parts"), "--quiet"]
    assert main(args) == 0
    assert capsys.readouterr().err == ""
    labels = read_seg(tmp_path / "out.seg")
    assert len(labels) == 2000 and labels.min() == 0
    summary = json.loads((tmp_path / "out.json").read_text())
    assert summary["k"] == 6 and summary["params"]["random_state"] == 0 and summary["version"]
    assert summary["params"]["affinity"] == "adaptive" and summary["chosen_affinity"] in ("gaussian", "local")
    assert summary["params"]["angular"] == "angle"
    assert sum(summary["region_sizes"]) == 2000 and {"load", "nmf", "write"} <= set(summary["timings"])
    memberships = np.load(tmp_path / "h.npy")
    assert memberships.shape == (6, 2000) and memberships.dtype == np.float32
    assert len(list((tmp_path / "parts").iterdir())) == summary["n_regions"]
    assert load_mesh(out).n_faces == 2000
    assert main(["compare", str(mesh), str(tmp_path / "out.seg"), str(truth), "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["ri"] <= 0.05


def test_k_list_writes_one_output_set_per_k(starfish, tmp_path):
    mesh, _ = starfish
    assert main(["segment", str(mesh), "-k", "3,5", "-o", str(tmp_path / "o.ply"),
                 "--seg", str(tmp_path / "o.seg"), "--quiet"]) == 0
    for k in (3, 5):
        assert (tmp_path / f"o_k{k}.ply").exists() and len(read_seg(tmp_path / f"o_k{k}.seg")) == 2000


def test_pictures_and_page_for_every_k(starfish, tmp_path, capsys):
    from PIL import Image

    mesh, _ = starfish
    assert main(["segment", str(mesh), "-k", "3,5", "-o", str(tmp_path / "o.obj"), "--png", str(tmp_path / "o.png"),
                 "--html", str(tmp_path / "o.html"), "--up", "z"]) == 0
    for k in (3, 5):
        assert Image.open(tmp_path / f"o_k{k}.png").size[0] >= 800
        assert (tmp_path / f"o_k{k}.obj").read_text().startswith("# written by multinmf")
    page = (tmp_path / "o.html").read_text()
    assert "k = 3" in page and "k = 5" in page
    assert "explore -> " in capsys.readouterr().err


@pytest.mark.parametrize("option, name", [("--png", "o.jpg"), ("--html", "o.txt"), ("-o", "o.stl")])
def test_unknown_output_kinds_are_refused_before_any_work(starfish, tmp_path, capsys, option, name):
    mesh, _ = starfish
    args = {"-o": str(tmp_path / "o.ply"), option: str(tmp_path / name)}
    assert main(["segment", str(mesh), "-k", "3", *[x for pair in args.items() for x in pair]]) == 2
    assert name in capsys.readouterr().err and list(tmp_path.iterdir()) == []


def test_json_to_stdout(starfish, tmp_path, capsys):
    mesh, _ = starfish
    assert main(["segment", str(mesh), "-k", "2", "-o", str(tmp_path / "o.ply"), "--json", "-", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["k"] == 2


def test_memory_budget_refusal_exits_cleanly(starfish, tmp_path, capsys):
    mesh, _ = starfish
    out = tmp_path / "o.ply"
    code = main(["segment", str(mesh), "-k", "4", "-o", str(out), "--resolution", "full", "--max-memory", "1MiB"])
    err = capsys.readouterr().err
    assert code == 2 and "2000 faces need about" in err and "Traceback" not in err
    assert not out.exists()


def test_module_entry_point_reports_errors_without_traceback(tmp_path):
    missing = tmp_path / "missing.off"
    run = subprocess.run([sys.executable, "-m", "multinmf", "segment", str(missing), "-k", "3", "-o",
                          str(tmp_path / "o.ply")], capture_output=True, text=True)
    assert run.returncode == 2
    assert str(missing) in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "o.ply").exists()


def test_the_program_freezes_its_objects_so_that_the_exit_skips_tracing_them(monkeypatch, capsys):
    import gc

    assert main(["--version"]) == 0 and gc.get_freeze_count() == 0, "a call with arguments freezes nothing"
    monkeypatch.setattr(sys, "argv", ["multinmf", "--version"])
    try:
        assert main() == 0 and gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


@pytest.mark.parametrize("preset, expected", [(None, "0 False"), ("1", "1 True")])
def test_the_program_turns_numpys_huge_page_advice_off_unless_the_user_chose(preset, expected):
    # in a child: the switch is process-wide; _set_madvise_hugepage returns the setting it replaces
    probe = ("import sys, os; from multinmf.cli import main; sys.argv = ['multinmf', '--version']; main(); "
             "import numpy; core = getattr(numpy, '_core', None) or numpy.core; "
             "print(os.environ.get('NUMPY_MADVISE_HUGEPAGE'), core.multiarray._set_madvise_hugepage(True))")
    env = {key: value for key, value in os.environ.items() if key != "NUMPY_MADVISE_HUGEPAGE"}
    if preset is not None:
        env["NUMPY_MADVISE_HUGEPAGE"] = preset
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split("\n")[-2] == expected


class _Mallopt:
    """Stands in for glibc: records the ``mallopt`` and ``malloc_trim`` calls."""

    def __init__(self):
        self.calls = []

    def mallopt(self, parameter, value):
        self.calls.append((parameter, value))

    def malloc_trim(self, pad):
        self.calls.append(("trim", pad))


@pytest.fixture
def mallopt(monkeypatch):
    from multinmf import forks
    from multinmf.cli import process

    fake = _Mallopt()
    monkeypatch.setattr(forks, "_glibc", lambda: fake)
    monkeypatch.setattr(forks, "_keeping", None)  # restored after the test
    monkeypatch.setattr(process, "_owned", True)  # as if run as the program
    for name in ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_"):
        monkeypatch.delenv(name, raising=False)
    return fake


KEEP = [(-4, 0), (-1, 2**31 - 1)]  # M_MMAP_MAX = 0, M_TRIM_THRESHOLD = INT_MAX


def test_a_run_keeps_freed_memory_and_out_of_core_gives_it_back_before_its_maps(tmp_path, mallopt, monkeypatch):
    from multinmf import distances

    mesh = tmp_path / "starfish.ply"  # out of core reads binary PLY
    assert main(["generate", "starfish", "--faces", "2000", "-o", str(mesh)]) == 0
    out = ["-k", "3", "-o", str(tmp_path / "o.ply"), "--quiet"]
    assert main(["segment", str(mesh), *out]) == 0
    assert mallopt.calls[:2] == KEEP
    mallopt.calls.clear()
    monkeypatch.setattr(distances, "start_child", lambda *args: None)  # no forks: only the out-of-core trims
    assert main(["segment", str(mesh), *out, "--out-of-core"]) == 0
    assert mallopt.calls == [*KEEP, ("trim", 0), ("trim", 0)], "after spilling, and after the tiles"


_MMAPPED_AFTER_RUN = """
import ctypes, sys
import numpy as np
from multinmf.cli import main
sys.argv = ["multinmf", "segment", sys.argv[1], "-k", "3", "-o", sys.argv[2], "--quiet"]
assert main() == 0
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = type("mallinfo2", (ctypes.Structure,), {"_fields_": [(f, ctypes.c_size_t) for f in (
    "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]})
before = libc.mallinfo2().hblkhd
big = np.ones(1 << 23)  # 64 MiB: mapped on its own by default
print(libc.mallinfo2().hblkhd - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc: Linux only")
def test_the_program_keeps_large_arrays_in_the_heap(starfish, tmp_path):
    import ctypes

    if not hasattr(ctypes.CDLL(None), "mallinfo2"):
        pytest.skip("needs glibc 2.33 or later (mallinfo2)")
    env = {key: value for key, value in os.environ.items() if not key.startswith("MALLOC_")}
    run = subprocess.run([sys.executable, "-c", _MMAPPED_AFTER_RUN, str(starfish[0]), str(tmp_path / "o.ply")],
                         capture_output=True, text=True, env=env)
    assert run.returncode == 0, run.stderr
    assert int(run.stdout.split()[-1]) == 0, "a 64 MiB array was mapped apart from the heap"


def test_malloc_is_left_alone_when_called_from_python_or_set_by_the_user(starfish, tmp_path, mallopt, monkeypatch):
    from multinmf.cli import process

    out = ["-k", "3", "-o", str(tmp_path / "o.ply"), "--quiet"]
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "1000000")
    assert main(["segment", str(starfish[0]), *out]) == 0
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_")
    monkeypatch.setattr(process, "_owned", False)  # main(argv) from Python never takes the process over
    assert main(["segment", str(starfish[0]), *out]) == 0
    assert mallopt.calls == []


def test_mixed_triangles_and_quads_get_one_label_per_file_face(tmp_path):
    # a 6 x 4 strip: quads on the left half, pairs of triangles on the right
    xs, ys = np.meshgrid(np.arange(7.0), np.arange(5.0), indexing="ij")
    V = np.stack([xs.ravel(), ys.ravel(), 0.1 * np.sin(xs.ravel())], axis=1)
    idx = np.arange(len(V)).reshape(7, 5)
    faces = []
    for i in range(6):
        for j in range(4):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            faces += [[a, b, c, d]] if i < 3 else [[a, b, c], [a, c, d]]
    text = ["OFF", f"{len(V)} {len(faces)} 0"] + [" ".join(map(str, v)) for v in V]
    text += [f"{len(f)} " + " ".join(map(str, f)) for f in faces]
    path = tmp_path / "mixed.off"
    path.write_text("\n".join(text) + "\n")
    assert main(["segment", str(path), "-k", "2", "-o", str(tmp_path / "m.ply"), "--seg",
                 str(tmp_path / "m.seg"), "--quiet"]) == 0
    labels = read_seg(tmp_path / "m.seg")
    assert len(labels) == len(faces) == 12 + 24


@pytest.mark.parametrize("model, faces", [("341", None), ("243", None), ("43", None)])
def test_benchmark_models_segment_with_aligned_labels(model, faces, tmp_path):
    path = shared_file(f"psb/off/{model}.off")
    n_faces = load_mesh(path).n_source_faces
    out = tmp_path / "out"
    assert main(["segment", str(path), "-k", "5", "-o", f"{out}.ply", "--seg", f"{out}.seg",
                 "--json", f"{out}.json", "--quiet"]) == 0
    assert len((tmp_path / "out.seg").read_text().split()) == n_faces
    assert json.loads((tmp_path / "out.json").read_text())["n_faces"] == n_faces


def test_teapot_with_four_components_segments(tmp_path):
    path = shared_file("meshes/teapot.obj")
    assert main(["segment", str(path), "-k", "4", "-o", str(tmp_path / "t.ply"), "--seg",
                 str(tmp_path / "t.seg"), "--quiet"]) == 0
    assert len(read_seg(tmp_path / "t.seg")) == load_mesh(path).n_source_faces


@pytest.mark.parametrize("name, min_regions", [("stanford-bunny.obj", 6), ("ogre.obj", 6)])
def test_real_meshes_give_connected_regions_without_fragments(name, min_regions, tmp_path):
    """The bunny (holes) and the ogre (44 components): every region connected, and every region
    under the minimum area (0.5 %) is a whole component of the mesh, not a stray fragment."""
    from multinmf.graph import dual_graph
    from multinmf.labels import pieces_per_label

    path = shared_file(f"meshes/{name}")
    assert main(["segment", str(path), "-k", "6", "-o", str(tmp_path / "m.ply"), "--seg",
                 str(tmp_path / "m.seg"), "--quiet"]) == 0
    mesh = load_mesh(path)
    labels = read_seg(tmp_path / "m.seg")[mesh.face_origin]
    graph = dual_graph(mesh)
    pieces = pieces_per_label(labels, graph)
    assert np.all(pieces == 1) and len(pieces) >= min_regions
    _, component = graph.components()
    area = np.bincount(labels, weights=mesh.face_areas)
    for region in np.flatnonzero(area < 0.005 * area.sum()):
        members = labels == region
        owner = np.unique(component[members])
        assert len(owner) == 1 and np.all(members[component == owner[0]]), f"region {region} is a fragment"


SUBCOMMAND_ARGS = {"segment": ["m.off", "-k", "3", "-o", "o.ply"], "batch": ["meshes/", "--out", "o", "-k", "3"],
                   "evaluate": ["--psb", "psb"]}


def _expected_flag(name: str, default) -> str:
    special = {"n_segments": "-k", "random_state": "--seed", "progress": "--quiet"}
    if name in special:
        return special[name]
    dashed = name.replace("_", "-")
    return f"--no-{dashed}" if default is True else f"--{dashed}"


@pytest.mark.parametrize("command", sorted(SUBCOMMAND_ARGS))
def test_every_estimator_parameter_is_a_flag_with_the_same_default(command):
    from multinmf import NMFSegmenter
    from multinmf.cli import build_parser
    from multinmf.cli.options import pipeline_params

    parser = build_parser()
    [subparsers] = [a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction)]
    flags = {option for action in subparsers.choices[command]._actions for option in action.option_strings}
    params = NMFSegmenter().get_params()
    assert {_expected_flag(name, default) for name, default in params.items()} <= flags
    parsed = pipeline_params(parser.parse_args([command, *SUBCOMMAND_ARGS[command]]))
    assert parsed == {**{k: v for k, v in params.items() if k != "n_segments"}, "progress": True}


def test_k_lists_and_auto_are_accepted_by_segment_and_batch():
    from multinmf.cli import build_parser

    parser = build_parser()
    for command in ("segment", "batch"):
        argv = [a for a in SUBCOMMAND_ARGS[command] if a != "3"]
        k_at = argv.index("-k") + 1
        for text, ks in (("4,6,8", [4, 6, 8]), ("auto", ["auto"]), ("2..5", [2, 3, 4, 5]),
                         ("2..3,6,8..9", [2, 3, 6, 8, 9]), ("7..7", [7])):
            assert parser.parse_args([command, *argv[:k_at], text, *argv[k_at:]]).k == ks
    assert parser.parse_args(["evaluate", "--psb", "p", "-k", "auto"]).k == "auto"
    assert parser.parse_args(["evaluate", "--psb", "p", "-k", "mode", "--hierarchical"]).hierarchical


def _stderr_of(args: list[str], terminal: bool) -> str:
    """What ``multinmf ARGS`` writes to stderr, with stderr a terminal (a pseudo-terminal) or a pipe."""
    import fcntl
    import os
    import pty
    import struct
    import termios

    command = [sys.executable, "-m", "multinmf", *args]
    if not terminal:
        return subprocess.run(command, stderr=subprocess.PIPE, text=True, check=True).stderr
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # 24 x 100 characters
    process = subprocess.Popen(command, stderr=follower, stdout=subprocess.DEVNULL)
    os.close(follower)
    chunks = []
    while True:
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(leader)
    assert process.wait() == 0
    return b"".join(chunks).decode(errors="replace")


def test_progress_bars_only_on_a_terminal(starfish, tmp_path):
    mesh, _ = starfish
    args = ["segment", str(mesh), "-k", "4", "-o", str(tmp_path / "o.ply")]
    assert "NMF k=4" in _stderr_of(args, terminal=True)
    piped = _stderr_of(args, terminal=False)
    assert "k=4: 4 regions" in piped and "NMF k=" not in piped and "\r" not in piped
