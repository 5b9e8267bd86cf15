"""Reliability of ``batch`` and ``evaluate`` (issue 20, causes 9 and 10, and ``batch --quiet``).

Symlink loops, duplicate inputs and output names are checked on :func:`collect_inputs` (no
cluster); the face limit on :func:`segment_task` (no cluster); one small Dask run is
interrupted.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from multinmf import datasets
from multinmf.batch import MANIFEST, check_outputs, collect_inputs, segment_task
from multinmf.cli import main
from multinmf.formats.off import write_off
from multinmf.formats.seg import write_seg
from multinmf.mesh import default_max_faces, face_limit
from multinmf.validation import parse_bytes


def write_mesh(path: Path, n_faces: int = 300, shape: str = "table") -> datasets.SyntheticMesh:
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = datasets.make(shape, n_faces)
    write_off(path, mesh.vertices, mesh.faces)
    return mesh


@contextlib.contextmanager
def deadline(seconds: int):
    """Fail (instead of hanging) when the block runs longer than ``seconds``."""
    def expired(signum, frame):
        raise TimeoutError(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def relatives(items) -> dict[str, str]:
    return {item.shown: item.relative.as_posix() for item in items}


# ----------------------------------------------------------------------------- cause 9: the tree


def test_symlink_loops_end_and_each_mesh_is_segmented_once(tmp_path, monkeypatch):
    write_mesh(tmp_path / "tree" / "a.off")
    write_mesh(tmp_path / "tree" / "sub" / "b.off")
    write_mesh(tmp_path / "elsewhere" / "c.off")
    os.symlink("..", tmp_path / "tree" / "sub" / "loop")            # around the tree
    os.symlink("../../elsewhere", tmp_path / "tree" / "sub" / "out_link")  # out of the tree
    os.symlink("loop", tmp_path / "tree" / "sub" / "chain")
    os.symlink("a.off", tmp_path / "tree" / "alias.off")             # the same mesh again
    os.symlink("sub", tmp_path / "tree" / "folder_link.off")         # a directory named like a mesh
    monkeypatch.chdir(tmp_path)
    with deadline(20):  # glob.glob(recursive=True) ran for 600 s here
        for inputs in (["tree"], ["tree/**/*.off"], ["tree/**"], ["tree/*/*.off", "tree/*.off"],
                       ["tree", "tree/a.off", "./tree/alias.off", "tree/**/*.off"],
                       ["tree/sub/loop"]):  # a directory symlink named as an input is followed, once
            items = collect_inputs(inputs, Path("results"))
            assert sorted(item.relative.as_posix() for item in items) == ["a", "sub/b"], inputs
    assert relatives(collect_inputs(["tree/**/*.off"])) == {"tree/a.off": "a", "tree/sub/b.off": "sub/b"}


def test_output_names_never_collide_with_folders_existing_directories_or_the_manifest(tmp_path, monkeypatch):
    for name in ("d/a.off", "d/a.ply/inside.off", "d/manifest.json/m.off", "d/x.off", "d/y.off"):
        write_mesh(tmp_path / name)
    out = tmp_path / "out"
    (out / "y.seg").mkdir(parents=True)     # a directory where an output file would go
    (out / "x_k5.json").mkdir()
    monkeypatch.chdir(tmp_path / "d")
    for ks in ([4], [4, 5]):
        items = collect_inputs(["."], out, ks)
        names = relatives(items)
        assert names["a.off"] == "a" and names["a.ply/inside.off"] == "a_ply/inside"
        assert names["manifest.json/m.off"] == "manifest_json/m"
        assert (names["y.off"], names["x.off"]) == (("y_off", "x") if ks == [4] else ("y", "x_off"))
        files = [path for item in items for outputs in item.outputs(out, ks) for path in outputs.files()]
        assert len(set(files)) == len(files) and out / MANIFEST not in files
        folders = {folder for path in files for folder in path.relative_to(out).parents}
        assert not folders & {path.relative_to(out) for path in files}  # no file is also a folder
        assert all(not path.exists() or path.is_file() for path in files)
        check_outputs(items, out, ks)
    # the file beside the folder of the same output name and a mesh in that folder both succeed
    items = collect_inputs(["."], out, [4])
    a, inside = (next(item for item in items if item.shown == shown) for shown in ("a.off", "a.ply/inside.off"))
    for item in (a, inside):
        status = segment_task(str(item.source), item.outputs(out, [4]), [4], {})
        assert status["status"] == "done", status["error"]
    assert (out / "a.ply").is_file() and (out / "a_ply" / "inside.ply").is_file()
    # a folder of the outputs that exists as a file is refused before any work
    (out / "a_ply").rename(out / "moved")
    (out / "a_ply").write_text("")
    with pytest.raises(ValueError, match="is not a directory"):
        check_outputs(items, out, [4])


def test_batch_applies_the_face_limit_of_segment(tmp_path):
    mesh = tmp_path / "m.off"
    write_mesh(mesh)  # 300 faces
    # the one rule of segment and batch: --max-faces, else the budget / BYTES_PER_FACE
    assert face_limit("60MiB") == default_max_faces(parse_bytes("60MiB")) < 200_000
    assert face_limit("60MiB", 7) == 7
    outputs = collect_inputs([mesh])[0].outputs(tmp_path / "o", [3])
    for params, max_faces in (({"max_memory": "100KiB"}, None), ({}, 100)):
        status = segment_task(str(mesh), outputs, [3], params, max_faces)
        assert status["status"] == "failed"
        assert status["error"].startswith(f"{mesh}:") and "--max-faces" in status["error"]
        assert not any(path.exists() for path in outputs[0].files())
    # a budget the mesh passes but the dense proxy does not: the failure names the mesh
    status = segment_task(str(mesh), outputs, [3], {"max_memory": "1MiB"})
    assert status["status"] == "failed" and status["error"].startswith(f"{mesh}:")
    assert "budget" in status["error"]


# ----------------------------------------------------------------------------- cause 10: evaluate


@pytest.fixture()
def bad_psb(tmp_path):
    """Three models: a good one, a truncated mesh, a human segmentation one label short."""
    root = tmp_path / "psb"
    rows = ["id\tcategory"]
    for model_id in ("1", "2", "3"):
        shape = write_mesh(root / "off" / f"{model_id}.off")
        seg = root / "seg" / model_id
        seg.mkdir(parents=True)
        write_seg(seg / f"{model_id}_0.seg", shape.labels)
        write_seg(seg / f"{model_id}_1.seg", np.where(shape.labels == shape.labels.max(), 0, shape.labels))
        rows.append(f"{model_id}\tTable")
    (root / "models.tsv").write_text("\n".join(rows) + "\n")
    text = (root / "off" / "2.off").read_text()
    (root / "off" / "2.off").write_text(text[: len(text) // 2])
    labels = (root / "seg" / "3" / "3_1.seg").read_text().splitlines()
    (root / "seg" / "3" / "3_1.seg").write_text("\n".join(labels[:-1]) + "\n")
    return root


def test_one_bad_model_is_a_failed_row_and_the_tables_are_written(bad_psb, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MULTINMF_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "ev"
    assert main(["evaluate", "--psb", str(bad_psb), "--out", str(out), "--quiet"]) == 1
    rows = [line.split("\t") for line in (out / "per_model.tsv").read_text().splitlines()]
    assert [row[0] for row in rows[1:]] == ["1", "2", "3"] and all(len(row) == len(rows[0]) for row in rows)
    errors = {row[0]: row[-1] for row in rows[1:]}
    assert errors["1"] == "" and rows[1][3] == "4,5"
    assert "2.off" in errors["2"] and "3_1.seg" in errors["3"] and "labels for" in errors["3"]
    summary = (out / "summary.md").read_text()
    assert "1 of 3 models segmented" in summary and "Failed models:" in summary
    assert f"- 3: {errors['3']}" in summary
    # --out naming an existing file: one line, exit 2, before any model is run
    capsys.readouterr()
    (tmp_path / "file").write_text("")
    assert main(["evaluate", "--psb", str(bad_psb), "--out", str(tmp_path / "file"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out exists and is not a directory" in err


# ----------------------------------------------------------------------------- batch --quiet and Ctrl-C


def _as_from_a_terminal() -> None:
    """In the child: SIGINT unblocked and at its default, as a shell starts a command (the test
    runner's own signal state, e.g. a mask left by a library thread, must not leak into it)."""
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_batch_quiet_ctrl_c_prints_only_failures_and_the_interruption(tmp_path):
    good = write_mesh(tmp_path / "meshes" / "m0.off", 20000)  # a few seconds each
    for index in range(1, 4):  # enough work left to interrupt, even when the failure is reported late
        write_off(tmp_path / "meshes" / f"m{index}.off", good.vertices, good.faces)
    # the largest file (so the first task): corrupt, so it fails at once and must still be reported
    (tmp_path / "meshes" / "corrupt.off").write_text("OFF\n10 5 0\n0 0 0\n" + "1 " * 2_000_000)
    out = tmp_path / "out"
    command = [sys.executable, "-m", "multinmf", "batch", "meshes", "--out", "out", "-k", "4",
               "--workers", "1", "--quiet"]
    process = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               start_new_session=True, text=True, preexec_fn=_as_from_a_terminal)
    try:
        with deadline(120):
            first = process.stderr.readline()  # the failure, while the good meshes are still running
            time.sleep(0.5)
            os.killpg(process.pid, signal.SIGINT)  # as Ctrl-C does: the whole process group
            _, err = process.communicate()
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    lines = [first.rstrip("\n"), *err.splitlines()]
    assert process.returncode == 130, lines
    assert lines[0].startswith("failed: ") and "corrupt.off" in lines[0], lines
    assert lines[1:] == ["multinmf: interrupted"], lines  # no Dask warnings, tracebacks or Python warnings
    entries = json.loads((out / MANIFEST).read_text())["meshes"]
    assert [entry["status"] for entry in entries if entry["input"].endswith("corrupt.off")] == ["failed"]
    assert any(entry["status"] == "pending" for entry in entries)
