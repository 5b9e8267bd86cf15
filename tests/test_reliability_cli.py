"""Command-line reliability (issue 20, causes 5-8 and 11, and the scheduler's connect timeout).

Bad input is one line and exit code 2, never an internal error; outputs never replace a device,
FIFO or socket; ``--split-dir`` never replaces the input and holds exactly one run's parts;
SIGTERM cleans up like Ctrl-C and stale temporary files of dead runs are removed; any valid
output name works. Every run here is tiny (a 300-face table, a 50-face proxy).
"""

from __future__ import annotations

import os
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from multinmf import datasets
from multinmf.cli import build_parser, main
from multinmf.errors import MultinmfError, ParameterError
from multinmf.formats.off import write_off
from multinmf.formats.ply import write_ply
from multinmf.validation import parse_bytes

FAST = ["-k", "3", "--proxy-faces", "50", "--quiet"]


@pytest.fixture(scope="module")
def table():
    return datasets.make("table", 300)


@pytest.fixture
def mesh(tmp_path, table) -> Path:
    path = tmp_path / "table.off"
    write_off(path, table.vertices, table.faces)
    return path


def run(capsys, *argv) -> tuple[int, list[str]]:
    """Exit code and stderr lines of ``multinmf *argv`` run in-process."""
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err.strip().splitlines()


def assert_one_line_error(code: int, lines: list[str], *named: str) -> None:
    assert code == 2, lines
    assert len(lines) == 1 and lines[0].startswith("multinmf: error: "), lines
    for text in named:
        assert text in lines[0], lines


def names(folder: Path) -> set[str]:
    """Every entry of ``folder``, hidden ones included."""
    return set(os.listdir(folder))


@pytest.fixture
def no_compute(monkeypatch):
    """Fail the test if the segmentation starts: a refusal must come before computing."""
    def refuse(*args, **kwargs):
        raise AssertionError("the computation started before the refusal")

    monkeypatch.setattr("multinmf.api.segment_many", refuse)


# ----------------------------------------------------------------------------- 5: bad input is exit 2, one line

@pytest.mark.parametrize("argv,named", [
    (["segment", "{mesh}", "-k", "3", "-o", "o.ply", "--proxy-faces", "abc"], "--proxy-faces"),
    (["segment", "{mesh}", "-o", "o.ply"], "-k"),
    (["segment", "{mesh}", "-k", "3", "-o", "o.ply", "--bogus", "1"], "unrecognized arguments: --bogus"),
    (["segment", "{mesh}", "-k", "3", "-o", "o.ply", "--method", "wrong"], "--method"),
    (["segment", "{mesh}", "-k", "3", "-o", "o.ply", "--connect-timeout", "0"], "--connect-timeout"),
    (["batch", "{mesh}", "--out", "out", "-k", "x"], "-k"),
    (["compare", "{mesh}"], "seg_a"),
    (["generate", "sphere-ish", "-o", "o.off"], "shape"),
    (["no-such-command"], "invalid choice"),
    ([], "command"),
])
def test_command_line_errors_are_one_line_with_a_pointer_to_help(capsys, mesh, monkeypatch, argv, named):
    monkeypatch.chdir(mesh.parent)
    argv = [a.format(mesh=mesh) for a in argv]
    code, lines = run(capsys, *argv)
    assert_one_line_error(code, lines, named)
    command = argv[0] if argv and argv[0] in ("segment", "batch", "compare", "generate") else None
    assert lines[0].endswith(f"(see 'multinmf {command} --help')" if command else "(see 'multinmf --help')")
    assert names(mesh.parent) == {mesh.name}


def test_help_still_prints_the_usage_and_exits_0(capsys):
    assert main(["segment", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: multinmf segment") and "--connect-timeout SECONDS" in out


@pytest.mark.parametrize("text,expected", [
    ("4GB", 4 * 1000**3), ("4TB", 4 * 1000**4), ("800kB", 800_000), ("2MB", 2_000_000),
    ("4GiB", 4 << 30), ("4TiB", 4 << 40), ("800KiB", 800 << 10), ("1.5GiB", 3 << 29), ("4g", 4 << 30),
    ("1024TiB", 1 << 50), (str(1 << 60), 1 << 60),
])
def test_memory_sizes_take_decimal_and_binary_units_alike(text, expected):
    assert parse_bytes(text) == expected


@pytest.mark.parametrize("text,problem", [
    ("9" * 400, "more than 1 EiB"), ("1" + "0" * 400 + "TB", "more than 1 EiB"), ("2000000TB", "more than 1 EiB"),
    ("5PiB", "cannot read memory size"), ("4 GBs", "cannot read memory size"), ("0.1", "must be positive"),
])
def test_absurd_memory_sizes_are_one_line_errors(capsys, tmp_path, mesh, no_compute, text, problem):
    with pytest.raises(ParameterError, match=problem):
        parse_bytes(text)
    code, lines = run(capsys, "segment", mesh, "-o", tmp_path / "o.ply", *FAST, "--max-memory", text)
    assert_one_line_error(code, lines, problem)
    assert len(lines[0]) < 200, "the message quotes the size shortened"
    assert names(tmp_path) == {mesh.name}


def test_a_terabyte_budget_is_accepted_like_a_gigabyte_one(capsys, tmp_path, mesh):
    for unit in ("GB", "TB"):
        code, lines = run(capsys, "segment", mesh, "-o", tmp_path / f"o{unit}.ply", *FAST, "--max-memory", f"4{unit}")
        assert code == 0, lines
    assert (tmp_path / "oGB.ply").read_bytes() == (tmp_path / "oTB.ply").read_bytes()


def test_a_seed_above_32_bits_is_refused_in_one_line(capsys, tmp_path, mesh, no_compute):
    code, lines = run(capsys, "segment", mesh, "-o", tmp_path / "o.ply", *FAST, "--method", "spectral",
                      "--seed", str(2**32))
    assert_one_line_error(code, lines, "--seed must be at most 4294967295")
    assert names(tmp_path) == {mesh.name}


@pytest.mark.parametrize("content", [b"\xff\xfe0\n1\n", "0\n1\n".encode("utf-16"), b"0\n\x80\n"],
                         ids=["latin-garbage", "utf-16", "stray-byte"])
def test_a_non_text_seg_file_is_refused_by_compare(capsys, tmp_path, mesh, table, content):
    good, bad = tmp_path / "good.seg", tmp_path / "bad.seg"
    good.write_text("\n".join(map(str, table.labels)) + "\n")
    bad.write_bytes(content)
    for order in ((bad, good), (good, bad)):
        code, lines = run(capsys, "compare", mesh, *order)
        assert_one_line_error(code, lines, f"{bad}: not a segmentation file")


# ----------------------------------------------------------------------------- 6: outputs never replace a node

def _fifo(path: Path) -> None:
    os.mkfifo(path)


def _char_device(path: Path) -> None:
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))  # the numbers of /dev/null
    except (PermissionError, OSError) as err:
        pytest.skip(f"cannot make a character device here ({err})")


def _socket(path: Path) -> None:
    server = socket.socket(socket.AF_UNIX)
    try:
        server.bind(str(path))
    except OSError as err:
        pytest.skip(f"cannot bind a Unix socket at {path} ({err})")
    finally:
        server.close()


@pytest.mark.parametrize("make,is_kind", [(_fifo, stat.S_ISFIFO), (_char_device, stat.S_ISCHR),
                                          (_socket, stat.S_ISSOCK)], ids=["fifo", "char-device", "socket"])
@pytest.mark.parametrize("flag", ["-o", "--seg", "--json"])
def test_an_output_that_is_a_device_fifo_or_socket_is_refused_before_computing(capsys, tmp_path, mesh, no_compute,
                                                                               make, is_kind, flag):
    node = tmp_path / "node"
    make(node)
    outputs = {"-o": tmp_path / "o.ply", "--seg": tmp_path / "o.seg", "--json": tmp_path / "o.json", flag: node}
    argv = [item for pair in outputs.items() for item in pair]
    code, lines = run(capsys, "segment", mesh, *FAST, *argv)
    assert_one_line_error(code, lines, f"{node}: exists and is not a regular file")
    assert is_kind(os.lstat(node).st_mode), "the node was replaced"
    assert names(tmp_path) == {mesh.name, node.name}


def test_a_symlink_to_a_device_and_other_commands_are_refused_too(capsys, tmp_path, mesh):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    (tmp_path / "link.ply").symlink_to(fifo)
    for argv in (["segment", mesh, *FAST, "-o", tmp_path / "link.ply"],
                 ["generate", "table", "--faces", "300", "-o", fifo],
                 ["generate", "table", "--faces", "300", "-o", tmp_path / "t.off", "--seg", fifo],
                 ["compare", mesh, tmp_path / "a.seg", tmp_path / "b.seg", "--json", fifo]):
        code, lines = run(capsys, *argv)
        assert_one_line_error(code, lines, "is not a regular file (a FIFO)")
        assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert names(tmp_path) == {mesh.name, "fifo", "link.ply"}


# ----------------------------------------------------------------------------- 7: --split-dir

def test_a_part_may_not_replace_the_input_mesh(capsys, tmp_path, table, monkeypatch, no_compute):
    source = tmp_path / "x_seg00.ply"
    write_ply(source, table.vertices, table.faces, table.labels[:, None].repeat(3, 1), table.labels)
    before = source.read_bytes()
    monkeypatch.chdir(tmp_path)
    for split_dir in (".", str(tmp_path)):
        code, lines = run(capsys, "segment", source.name, *FAST, "-o", "x.ply", "--split-dir", split_dir)
        assert_one_line_error(code, lines, "x_seg00.ply: a file written into", "could replace it")
    other = tmp_path / "table.off"
    write_off(other, table.vertices, table.faces)
    code, lines = run(capsys, "segment", other.name, *FAST, "-o", "x.ply", "--seg", "x_seg7.ply", "--split-dir", ".")
    assert_one_line_error(code, lines, "x_seg7.ply: a file written into")  # an output named as a part
    assert source.read_bytes() == before and names(tmp_path) == {source.name, other.name}


def test_the_parts_of_an_earlier_run_are_replaced_not_kept(capsys, tmp_path, mesh, table):
    import json

    parts = tmp_path / "parts"
    counts = []
    for k in ("6", "2"):
        code, lines = run(capsys, "segment", mesh, "-k", k, "--proxy-faces", "50", "--quiet", "-o",
                          tmp_path / "o.ply", "--json", tmp_path / "o.json", "--split-dir", parts)
        assert code == 0, lines
        counts.append(json.loads((tmp_path / "o.json").read_text())["n_regions"])
        if k == "6":  # files beside the parts that are not this stem's multinmf parts
            (parts / "o_seg77.ply").write_text("a user's own file\n")
            write_ply(parts / "other_seg00.ply", table.vertices, table.faces,
                      table.labels[:, None].repeat(3, 1), table.labels)
            (parts / "notes.txt").write_text("keep me\n")
    assert counts[0] > counts[1]
    ours = {f"o_seg{label:02d}.ply" for label in range(counts[1])}
    assert names(parts) == ours | {"o_seg77.ply", "other_seg00.ply", "notes.txt"}


@pytest.mark.parametrize("failure,code", [(KeyboardInterrupt, 130), (MultinmfError("disk full"), 2)],
                         ids=["ctrl-c", "error"])
def test_a_directory_made_for_the_parts_is_removed_when_writing_fails(capsys, tmp_path, mesh, monkeypatch,
                                                                      failure, code):
    from multinmf import outputs

    calls = []
    real_write_mesh = outputs.write_mesh

    def fail_on_the_second_part(path, *args):
        calls.append(path)
        if len(calls) == 2:
            raise failure
        real_write_mesh(path, *args)

    monkeypatch.setattr(outputs, "write_mesh", fail_on_the_second_part)
    result, _ = run(capsys, "segment", mesh, *FAST, "-o", tmp_path / "o.ply", "--split-dir", tmp_path / "new" / "sub")
    assert result == code and len(calls) == 2
    assert names(tmp_path) == {mesh.name}, "a part, a temporary file or the new directory was left"


# ----------------------------------------------------------------------------- 8: SIGTERM and stale temporary files

def test_sigterm_while_writing_cleans_up_like_ctrl_c(capsys, tmp_path, mesh, monkeypatch):
    from multinmf import outputs

    seen = []

    def terminated_while_writing(path, data):
        seen.extend(names(tmp_path))  # the PLY and .seg are written, in temporary files
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises before this ends

    monkeypatch.setattr(outputs, "write_json", terminated_while_writing)
    handler = signal.getsignal(signal.SIGTERM)
    start = time.perf_counter()
    code, lines = run(capsys, "segment", mesh, *FAST, "-o", tmp_path / "o.ply", "--seg", tmp_path / "o.seg",
                      "--json", tmp_path / "o.json")
    assert code == 143 and lines == ["multinmf: terminated"] and time.perf_counter() - start < 4
    temporaries = [name for name in seen if name.endswith(".tmp")]
    assert len(temporaries) == 2 and all(f".multinmf-{os.getpid()}-" in name for name in temporaries)
    assert names(tmp_path) == {mesh.name}
    assert signal.getsignal(signal.SIGTERM) == handler, "the previous SIGTERM handler is restored"


def test_sigterm_to_the_command_exits_143_without_leftovers(tmp_path):
    big = tmp_path / "big.off"
    shape = datasets.make("table", 4000)
    write_off(big, shape.vertices, shape.faces)
    process = subprocess.Popen([sys.executable, "-m", "multinmf", "segment", str(big), "-k", "4", "-o",
                                str(tmp_path / "o.ply"), "--seg", str(tmp_path / "o.seg")],
                               stderr=subprocess.PIPE, text=True)
    try:
        first = process.stderr.readline()  # "big.off: 4000 faces ...": loaded, now segmenting
        assert "4000 faces" in first
        process.send_signal(signal.SIGTERM)
        _, rest = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 143, rest
    assert rest.strip().splitlines()[-1] == "multinmf: terminated"
    assert names(tmp_path) == {big.name}


def test_stale_temporary_files_of_dead_runs_are_removed_and_nothing_else(capsys, tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    alive = subprocess.Popen(["sleep", "30"])
    try:
        stale = {f".o.off.multinmf-{dead.pid}-0123abcd.tmp", f".x.multinmf-{dead.pid}-89abcdef.tmp"}
        kept = {f".o.off.multinmf-{alive.pid}-0123abcd.tmp",  # its run is still writing
                f"o.off.multinmf-{dead.pid}-0123abcd.tmp",     # not hidden: not ours
                f".o.off.multinmf-{dead.pid}-0123.tmp",        # another token: not ours
                ".o.off.tmp", "notes.txt"}
        for name in stale | kept:
            (tmp_path / name).write_text("x" * 1000)
        (tmp_path / f".d.multinmf-{dead.pid}-0123abcd.tmp").mkdir()  # a directory: not ours
        kept.add(f".d.multinmf-{dead.pid}-0123abcd.tmp")
        code, lines = run(capsys, "generate", "table", "--faces", "300", "-o", tmp_path / "o.off")
        assert code == 0, lines
        assert names(tmp_path) == kept | {"o.off"}
    finally:
        alive.kill()
        alive.wait()


# ----------------------------------------------------------------------------- 11: long names

@pytest.mark.parametrize("name", ["a" * 245 + ".ply", "é" * 122 + "a.ply", "ü" * 127 + ".ply"],
                         ids=["249-bytes", "249-bytes-utf8", "258-bytes-utf8"])
def test_any_valid_output_name_works_and_a_too_long_one_is_refused_first(capsys, tmp_path, mesh, name, monkeypatch):
    size = len(name.encode())
    if size > 255:
        monkeypatch.setattr("multinmf.api.segment_many", lambda *a, **k: pytest.fail("computed before refusing"))
    code, lines = run(capsys, "segment", mesh, *FAST, "-o", tmp_path / name)
    if size > 255:
        assert_one_line_error(code, lines, f"file name is {size} bytes, longer than the 255")
        assert names(tmp_path) == {mesh.name}
    else:
        assert code == 0, lines
        assert names(tmp_path) == {mesh.name, name}, "the output is missing or a temporary file was left"


def test_a_part_name_too_long_is_refused_before_computing(capsys, tmp_path, mesh, no_compute):
    output = tmp_path / ("a" * 246 + ".ply")  # valid, but its parts would be named a...a_seg00.ply: 256 bytes
    code, lines = run(capsys, "segment", mesh, *FAST, "-o", output, "--split-dir", tmp_path / "parts")
    assert_one_line_error(code, lines, "parts", "are 256 bytes, longer than the 255")
    assert names(tmp_path) == {mesh.name}


# ----------------------------------------------------------------------------- --connect-timeout

def test_an_unreachable_scheduler_is_refused_within_the_connect_timeout(capsys, tmp_path, mesh):
    pytest.importorskip("distributed")
    with socket.socket() as probe:  # a port where nothing listens
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    for command in (["segment", str(mesh), "-o", "o.ply", "-k", "3"], ["batch", str(mesh), "--out", "o", "-k", "3"]):
        assert build_parser().parse_args(command).connect_timeout == 5
    start = time.perf_counter()
    code, lines = run(capsys, "segment", mesh, *FAST, "-o", tmp_path / "o.ply", "--scheduler",
                      f"tcp://127.0.0.1:{port}", "--connect-timeout", "0.5")
    assert time.perf_counter() - start < 10
    assert_one_line_error(code, lines, f"tcp://127.0.0.1:{port}: cannot connect to the Dask scheduler", "0.5 s")
    assert names(tmp_path) == {mesh.name}
