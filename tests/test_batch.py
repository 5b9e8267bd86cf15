"""``multinmf batch`` on real Dask clusters (LocalCluster, a separately started one, TLS)."""

from __future__ import annotations

import argparse
import contextlib
import io as _io
import json
import os
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import psutil
import pytest

from multinmf import datasets
from multinmf.batch import MANIFEST, collect_inputs, completed_record
from multinmf.cli import cmd_batch
from multinmf.cluster import start_local_cluster
from multinmf.formats.off import write_off
from multinmf.formats.seg import read_seg
from multinmf.outputs import OutputSet
from multinmf.errors import ParameterError

K = 4
SPACE, UNICODE = "with space/my hand.off", "ünïcødé ☃/étoile ★.off"
GOOD = {"meshes/a/table.off": "table", "meshes/b/table.off": "starfish",
        f"meshes/{SPACE}": "hand", f"meshes/{UNICODE}": "starfish", "x.off": "table"}


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="multinmf")
    cmd_batch.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["batch", *argv])


def batch(argv: list[str], cwd: Path | None = None) -> tuple[int, str]:
    """Run ``multinmf batch ARGV`` in-process; (exit code, stderr)."""
    err = _io.StringIO()
    old = Path.cwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stderr(err):
            code = cmd_batch.run(parse(argv))
    finally:
        os.chdir(old)
    return code, err.getvalue()


def manifest(out: Path) -> dict:
    return json.loads((out / MANIFEST).read_text())


def by_input(data: dict) -> dict[str, dict]:
    return {Path(entry["input"]).as_posix(): entry for entry in data["meshes"]}


def write_mesh(path: Path, shape: str, n_faces: int = 1000) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    s = datasets.make(shape, n_faces)
    write_off(path, s.vertices, s.faces)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    """``meshes/`` (same base names in two folders, a space, unicode, a corrupt file), ``x.off``
    beside it (reached as ``../x.off`` from ``work/``) and a README that is not a mesh."""
    root = tmp_path_factory.mktemp("corpus")
    for relative, shape in GOOD.items():
        write_mesh(root / relative, shape)
    (root / "meshes" / "corrupt.off").write_text("OFF\n10 5 0\n0 0 0\n")
    (root / "meshes" / "README.txt").write_text("not a mesh\n")
    (root / "work").mkdir()
    return root


@pytest.fixture(scope="module")
def first_run(corpus):
    """The local-cluster batch (2 workers): ``meshes`` and ``../x.off`` from ``work/``."""
    out = corpus / "work" / "out"
    code, err = batch(["../meshes", "../x.off", "--out", "out", "-k", str(K), "--workers", "2"],
                      cwd=corpus / "work")
    return out, code, err, manifest(out)


def seg_files(out: Path) -> dict[str, np.ndarray]:
    return {p.relative_to(out).as_posix(): read_seg(p) for p in sorted(out.rglob("*.seg"))}


def test_batch_done_failed_manifest(first_run):
    out, code, err, data = first_run
    assert code == 1
    assert data["counts"] == {"total": 6, "done": 5, "failed": 1, "pending": 0, "reused": 0}
    assert data["k"] == K and data["params"]["random_state"] == 0
    entries = by_input(data)
    bad = entries["../meshes/corrupt.off"]
    assert bad["status"] == "failed" and "corrupt.off" in bad["error"] and "truncated" in bad["error"]
    assert bad["error"] in err  # reported on stderr too
    for entry in data["meshes"]:
        if entry is bad:
            continue
        assert entry["status"] == "done" and entry["error"] is None and entry["seconds"] > 0
        labels = read_seg(out / entry["outputs"]["seg"])
        assert entry["n_faces"] == len(labels) and entry["n_regions"] == labels.max() + 1
        summary = json.loads((out / entry["outputs"]["json"]).read_text())
        assert summary["k"] == K and summary["batch"]["n_faces"] == len(labels)
        assert (out / entry["outputs"]["ply"]).read_bytes().startswith(b"ply\n")
    assert not any((out / bad["outputs"][kind]).exists() for kind in ("ply", "seg", "json"))
    # the embedded cluster listened on loopback; progress and the dashboard note went to stderr
    assert data["cluster"]["local"] and data["cluster"]["scheduler"].startswith("tcp://127.0.0.1:")
    assert data["cluster"]["dashboard"].startswith("http://127.0.0.1:")
    assert "dashboard" in err and "5 done, 1 failed" in err and "\r" not in err  # no progress bar on a pipe


def test_hostile_names_stay_inside_out(first_run, corpus):
    out, *_ = first_run
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    stems = ["meshes/a/table", "meshes/b/table", f"meshes/{SPACE[:-4]}", f"meshes/{UNICODE[:-4]}", "x"]
    assert files == sorted([MANIFEST] + [f"{s}.{ext}" for s in stems for ext in ("ply", "seg", "json")])
    for path in out.rglob("*"):
        assert path.resolve().is_relative_to(out.resolve())
    # nothing was written beside the inputs
    assert sorted(p.name for p in corpus.iterdir()) == ["meshes", "work", "x.off"]
    assert all(p.name.startswith("out") for p in (corpus / "work").iterdir())  # out, out_rerun, ...
    # same base name in two folders: two different results
    a, b = read_seg(out / "meshes/a/table.seg"), read_seg(out / "meshes/b/table.seg")
    assert len(a) != len(b) or not np.array_equal(a, b)


def test_collect_inputs_names(tmp_path, monkeypatch):
    for name in ("d/x.off", "d/x.ply", "d/X.obj", "d/manifest.off", "d/sub/deep.stl", "d/.hidden.off",
                 "d/notes.txt", "d/out/old.ply", "g/one.off", "g/two.off"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    monkeypatch.chdir(tmp_path / "d")
    items = collect_inputs([".", "../g/*.off"], out=Path("out"))
    names = {item.shown: item.relative.as_posix() for item in items}
    assert names == {"X.obj": "d/X", "x.off": "d/x_off", "x.ply": "d/x_ply", "manifest.off": "d/manifest",
                     "sub/deep.stl": "d/sub/deep", "../g/one.off": "g/one", "../g/two.off": "g/two"}
    # earlier outputs under --out are not inputs, for globs as for directories
    assert [i.shown for i in collect_inputs(["**/*.ply"], out=Path("out"))] == ["x.ply"]
    # a lone file: the output is OUT/<stem>; OUT/manifest.json is never a mesh's output
    assert [i.relative.as_posix() for i in collect_inputs(["manifest.off"])] == ["manifest_off"]
    assert [i.relative.as_posix() for i in collect_inputs(["../g/one.off"])] == ["one"]
    # '.', '..' and control characters never become path components of an output
    for name in ("..off", "...off", "new\nline.off"):
        (tmp_path / "d" / name).write_text("")
    assert [i.relative.as_posix() for i in collect_inputs(["..off", "...off", "new\nline.off"])] == \
        ["_", "__", "new_line"]
    with pytest.raises(ParameterError, match="no such file"):
        collect_inputs(["missing.off"])
    with pytest.raises(ParameterError, match="no file matches"):
        collect_inputs(["*.nothing"])
    with pytest.raises(ParameterError, match="no mesh files"):
        collect_inputs(["*.txt"])
    with pytest.raises(ParameterError, match="must not be an input directory"):
        collect_inputs(["."], out=Path("."))


@pytest.mark.parametrize("argv, message", [
    (["--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], "--workers"),
    (["--tls-ca-file", "ca.pem"], "need --scheduler"),
    (["--scheduler", "tcp://127.0.0.1:1", "--tls-ca-file", "ca.pem", "--tls-cert", "c.pem"], "tls://"),
    (["--scheduler", "tls://127.0.0.1:1", "--tls-ca-file", "missing.pem", "--tls-cert", "c.pem"], "not found"),
])
def test_usage_errors(corpus, tmp_path, argv, message):
    with pytest.raises(ParameterError, match=message):
        cmd_batch.run(parse([str(corpus / "x.off"), "--out", str(tmp_path / "out"), "-k", "3", *argv]))
    assert not (tmp_path / "out").exists()


def test_out_of_range_option_is_refused_before_any_work(corpus, tmp_path, capsys):
    from multinmf.cli import main

    assert main(["batch", str(corpus / "x.off"), "--out", str(tmp_path / "out"), "-k", "3",
                 "--proxy-faces", "10"]) == 2
    assert "--proxy-faces must be at least 50" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_completed_record_checks(first_run, corpus):
    out, *_ = first_run
    source = corpus / "meshes/a/table.off"
    outputs = OutputSet(*(out / f"meshes/a/table.{kind}" for kind in ("ply", "seg", "json")))
    params = first_run[3]["params"]
    assert completed_record(source, outputs, K, params) is not None
    assert completed_record(source, outputs, K + 1, params) is None
    assert completed_record(source, outputs, K, {**params, "random_state": 1}) is None
    assert completed_record(source, replace(outputs, seg=out / "nowhere.seg"), K, params) is None
    assert completed_record(corpus / "x.off", outputs, K, params) is None  # another (or a changed) input


@pytest.fixture(scope="module")
def own_cluster():
    """A LocalCluster started apart from the batch, as ``multinmf batch`` itself would start it."""
    from distributed import Client

    cluster = start_local_cluster(2)
    client = Client(cluster)
    yield cluster, client
    client.close()
    cluster.close()


def test_a_k_list_gives_one_output_set_per_k_and_resumes(corpus, tmp_path, own_cluster):
    cluster, _ = own_cluster
    out = tmp_path / "out"
    argv = [str(corpus / "x.off"), "--out", str(out), "-k", "3,4", "--scheduler", cluster.scheduler_address]
    code, err = batch(argv)
    assert code == 0, err
    [entry] = manifest(out)["meshes"]
    assert sorted(entry["outputs"]) == ["k3", "k4"] and manifest(out)["k"] == [3, 4]
    for k in (3, 4):
        summary = json.loads((out / entry["outputs"][f"k{k}"]["json"]).read_text())
        assert summary["k"] == k and len(read_seg(out / f"x_k{k}.seg")) == summary["n_faces"]
    code, err = batch(argv)
    assert code == 0 and manifest(out)["counts"]["reused"] == 1


def test_rerun_skips_done_and_redoes_partial_and_failed(first_run, corpus, tmp_path, own_cluster):
    # resuming does not depend on the engine: reuse the warm cluster (a LocalCluster as batch starts it)
    out, *_ = first_run
    engine = ["--scheduler", own_cluster[0].scheduler_address]
    copy = corpus / "work" / "out_rerun"
    shutil.copytree(out, copy)
    before = {p: p.stat().st_mtime_ns for p in copy.rglob("*") if p.is_file() and p.name != MANIFEST}
    partial = copy / "meshes/b/table.seg"
    partial.write_text("\n".join(partial.read_text().splitlines()[:100]) + "\n")  # a cut-off write
    before[partial] = partial.stat().st_mtime_ns
    code, err = batch(["../meshes", "../x.off", "--out", "out_rerun", "-k", str(K), *engine], cwd=corpus / "work")
    assert code == 1
    entries = by_input(manifest(copy))
    assert manifest(copy)["counts"] == {"total": 6, "done": 5, "failed": 1, "pending": 0, "reused": 4}
    assert entries["../meshes/corrupt.off"]["status"] == "failed"
    assert entries["../meshes/b/table.off"]["status"] == "done" and not entries["../meshes/b/table.off"]["reused"]
    redone = {p for p in before if p.stat().st_mtime_ns != before[p]}
    assert redone == {copy / f"meshes/b/table.{ext}" for ext in ("ply", "seg", "json")}
    assert np.array_equal(read_seg(partial), read_seg(out / "meshes/b/table.seg"))
    # a third run only retries the corrupt mesh; with it gone there is nothing left to do
    (corpus / "meshes/corrupt.off").rename(tmp_path / "corrupt.off")
    try:
        code, err = batch(["../meshes", "../x.off", "--out", "out_rerun", "-k", str(K), *engine],
                          cwd=corpus / "work")
    finally:
        (tmp_path / "corrupt.off").rename(corpus / "meshes/corrupt.off")
    assert code == 0 and "nothing to do" in err
    assert manifest(copy)["counts"] == {"total": 5, "done": 5, "failed": 0, "pending": 0, "reused": 5}


def test_local_cluster_listens_on_loopback_only(own_cluster):
    cluster, client = own_cluster
    info = client.scheduler_info()
    assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    assert info["address"] == cluster.scheduler_address and len(info["workers"]) == 2
    assert all(address.startswith("tcp://127.0.0.1:") for address in info["workers"])
    assert all(w["nthreads"] == 1 for w in info["workers"].values())
    assert cluster.dashboard_link.startswith("http://127.0.0.1:")
    me = psutil.Process()
    listening = [c.laddr.ip for p in [me, *me.children(recursive=True)]
                 for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
    assert len(listening) >= 4 and set(listening) == {"127.0.0.1"}  # scheduler, http, 2 workers, nannies


def test_external_scheduler_gives_identical_labels(first_run, corpus, own_cluster):
    out, *_ = first_run
    cluster, _ = own_cluster
    code, err = batch(["../meshes", "../x.off", "--out", "out_remote", "-k", str(K),
                       "--scheduler", cluster.scheduler_address, "--quiet"], cwd=corpus / "work")
    remote = corpus / "work" / "out_remote"
    assert code == 1
    assert err.strip().startswith("failed:") and len(err.strip().splitlines()) == 1  # quiet: failures only
    data = manifest(remote)
    assert data["cluster"] == {"scheduler": cluster.scheduler_address, "local": False, "workers": 2}
    assert data["counts"]["done"] == 5 and data["counts"]["reused"] == 0
    local_labels, remote_labels = seg_files(out), seg_files(remote)
    assert local_labels.keys() == remote_labels.keys() and len(local_labels) == 5
    for name in local_labels:
        assert np.array_equal(local_labels[name], remote_labels[name]), name


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make test certificates")
def test_tls_scheduler(first_run, corpus, tmp_path):
    from distributed import LocalCluster
    from distributed.security import Security

    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
             "-days", "1", "-subj", "/CN=multinmf-test-ca", cwd=tmp_path)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "node.key", "-out", "node.csr",
             "-subj", "/CN=multinmf-test", cwd=tmp_path)
    _openssl("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "node.pem", "-days", "1", cwd=tmp_path)
    ca, cert, key = (str(tmp_path / name) for name in ("ca.pem", "node.pem", "node.key"))
    security = Security(tls_ca_file=ca, tls_scheduler_cert=cert, tls_scheduler_key=key,
                        tls_worker_cert=cert, tls_worker_key=key, tls_client_cert=cert, tls_client_key=key,
                        require_encryption=True)
    out = tmp_path / "out"
    # an in-process worker (processes=False) keeps this test fast; the batch still goes through TLS
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tls://",
                      host="127.0.0.1", security=security, dashboard_address="127.0.0.1:0") as cluster:
        assert cluster.scheduler_address.startswith("tls://127.0.0.1:")
        code, err = batch([str(corpus / "x.off"), "--out", str(out), "-k", str(K), "--scheduler",
                           cluster.scheduler_address, "--tls-ca-file", ca, "--tls-cert", cert, "--tls-key", key])
    assert code == 0, err
    assert np.array_equal(read_seg(out / "x.seg"), read_seg(first_run[0] / "x.seg"))


def test_segment_patches_on_scheduler_give_identical_labels(own_cluster, tmp_path):
    """``segment --scheduler``: the refinement's patch NMF and graph-cut parts run on the cluster."""
    from distributed import get_task_stream

    from multinmf.cli import main

    cluster, client = own_cluster
    mesh = tmp_path / "starfish.off"
    write_mesh(mesh, "starfish", 6000)
    common = ["segment", str(mesh), "-k", "6", "--proxy-faces", "800", "--patch-nmf", "--quiet"]
    assert main([*common, "-o", str(tmp_path / "local.ply"), "--seg", str(tmp_path / "local.seg")]) == 0
    with get_task_stream(client) as stream:  # records every task the cluster runs meanwhile
        assert main([*common, "-o", str(tmp_path / "remote.ply"), "--seg", str(tmp_path / "remote.seg"),
                     "--scheduler", cluster.scheduler_address]) == 0
    local, remote = read_seg(tmp_path / "local.seg"), read_seg(tmp_path / "remote.seg")
    assert len(np.unique(local)) >= 6 and np.array_equal(local, remote)
    ran = {task["key"].split("-")[0] for task in stream.data}
    assert ran == {"_solve_chunk"}  # the patches ran on the cluster's workers


def test_segment_scheduler_errors(tmp_path, capsys):
    from multinmf.cli import main

    mesh = tmp_path / "table.off"
    write_mesh(mesh, "table", 500)
    out = tmp_path / "out.ply"
    assert main(["segment", str(mesh), "-k", "3", "-o", str(out), "--scheduler", "tcp://127.0.0.1:1",
                 "--resolution", "full"]) == 2
    assert "--resolution full" in capsys.readouterr().err and not out.exists()
    assert main(["segment", str(mesh), "-k", "3", "-o", str(out), "--tls-ca-file", "ca.pem"]) == 2
    assert "need --scheduler" in capsys.readouterr().err and not out.exists()
