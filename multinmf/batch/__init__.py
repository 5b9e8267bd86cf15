"""Batch segmentation: many meshes, one Dask task each, resumable.

Every mesh is one Dask task (:func:`segment_task`): it loads the mesh, segments it with
:func:`multinmf.api.segment_many` and writes ``OUT/<path relative to the input root>/<stem>``
``.ply``, ``.seg`` and ``.json`` atomically (``<stem>_k4.*`` … with several k), returning a small
status dict. Failures become a ``failed`` status with the error message, so one bad mesh never
stops the others.

Without a scheduler an embedded :class:`distributed.LocalCluster` runs the tasks
(:func:`multinmf.cluster.start_local_cluster`). With a scheduler address the tasks go to an
existing cluster (optionally over TLS); its workers must have multinmf installed and see the
inputs and the output directory at the same paths (a shared file system).

A rerun skips meshes whose outputs are complete: the per-mesh JSON is written last and records the
parameters, k, the multinmf version, the input's size and modification time, the face count and
the triangle count; the ``.seg`` must have one line per face and the PLY header the recorded
triangle count. Anything else (failed, partial, changed input, other parameters) is redone.
``OUT/manifest.json`` lists every mesh of the batch with its status.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Sequence

from .. import __version__, progress
from ..cluster import (CONNECT_TIMEOUT, calm_local_worker, connect_scheduler, dashboard_message, dask_quiet,
                       start_local_cluster)
from ..errors import MultinmfError, ParameterError, failure_message
from ..formats.ply import ply_face_count
from ..outputs import OutputSet
from .inputs import MANIFEST, OUTPUT_KINDS, Item, absolute, check_outputs, collect_inputs

__all__ = ["MANIFEST", "Item", "check_outputs", "collect_inputs", "completed_record", "run_batch", "segment_task"]

EXIT_OK, EXIT_FAILED = 0, 1


# ----------------------------------------------------------------------------- the task


def _input_stamp(path: str | os.PathLike) -> dict[str, int]:
    stat = os.stat(path)
    return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def _json_roundtrip(value: Any) -> Any:
    return json.loads(json.dumps(value))


def segment_task(source: str, outputs: list[OutputSet], ks: list[int | str], params: dict[str, Any],
                 max_faces: int | None = None) -> dict[str, Any]:
    """Segment one mesh and write its outputs; the unit of work of a batch (runs on a worker).

    Loads ``source`` under the face limit of ``segment`` (``max_faces``, else what the budget
    ``params["max_memory"]`` allows; :func:`multinmf.mesh.face_limit`), runs
    ``segment_many(mesh, None, ks, **params)`` with BLAS capped to one thread, and writes each
    k's ``ply``, ``seg`` and, last, ``json`` (each atomically; old JSONs are removed first, so a
    crash never leaves a JSON beside outputs it does not describe). Never raises for a bad mesh;
    its error names it.

    Returns
    -------
    dict
        ``status`` ("done" or "failed"), ``error`` (message or None), ``seconds`` (wall),
        ``cpu_seconds`` (of the worker process), ``n_regions`` (of the first k), ``n_faces``,
        ``worker`` (host:pid).
    """
    import socket

    from threadpoolctl import threadpool_limits

    from ..api import segment_many
    from ..formats import load_mesh
    from ..mesh import face_limit
    from ..outputs import write_outputs
    from ..params import make_params

    start, start_cpu = time.perf_counter(), time.process_time()
    status: dict[str, Any] = {"status": "failed", "error": None, "seconds": None, "cpu_seconds": None,
                              "n_regions": None, "n_faces": None,
                              "worker": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        for output in outputs:
            Path(output.json).unlink(missing_ok=True)
        stamp = _input_stamp(source)
        with threadpool_limits(limits=1):
            mesh = load_mesh(source, max_faces=face_limit(make_params(params).max_memory, max_faces))
            load_seconds = time.perf_counter() - start
            results = segment_many(mesh, None, ks, **params, progress=False)
            for output in outputs:
                Path(output.ply).parent.mkdir(parents=True, exist_ok=True)
            for k, result, output in zip(ks, results, outputs):
                record = {"version": __version__, "k": k, "params": _json_roundtrip(params),
                          "n_faces": int(mesh.n_source_faces), "n_triangles": int(mesh.n_faces),
                          "input": stamp, "seconds": round(time.perf_counter() - start, 4)}
                write_outputs(output, mesh, result, {"input": source, "batch": record}, load_seconds)
        status.update(status="done", n_regions=int(results[0].n_regions), n_faces=int(mesh.n_source_faces))
    except Exception as err:  # one bad mesh must never stop the batch
        for path in (path for output in outputs for path in output.files()):
            try:
                path.unlink(missing_ok=True)
            except OSError:
                pass
        status["error"] = failure_message(source, err)
    status["seconds"] = round(time.perf_counter() - start, 4)
    status["cpu_seconds"] = round(time.process_time() - start_cpu, 4)
    return status


# ----------------------------------------------------------------------------- resuming


def _count_lines(path: Path) -> int:
    count, last = 0, b"\n"
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            count += chunk.count(b"\n")
            last = chunk[-1:]
    return count + (last != b"\n")


def completed_record(source: Path, outputs: OutputSet, k: int | str, params: dict[str, Any]) -> dict | None:
    """The JSON summary of a finished, valid earlier run of this mesh, or None to redo it.

    Valid means: the JSON parses and records this multinmf version, ``k`` and ``params``, and
    the input's current size and modification time; the ``.seg`` has one line per face and the
    PLY header the recorded triangle count. The mesh itself is not read.
    """
    try:
        summary = json.loads(Path(outputs.json).read_text())
        record = summary["batch"]
        if (record["version"] != __version__ or record["k"] != k
                or record["params"] != _json_roundtrip(params)
                or record["input"] != _input_stamp(source)):
            return None
        if _count_lines(outputs.seg) != record["n_faces"]:
            return None
        if ply_face_count(outputs.ply) != record["n_triangles"]:
            return None
        return summary
    except (OSError, ValueError, KeyError, TypeError):
        return None


# ----------------------------------------------------------------------------- the run


def _connect(scheduler: str | None, security, workers: int | None, n_tasks: int, log: Callable[[str], None],
             connect_timeout: float = CONNECT_TIMEOUT):
    """(client, cluster or None, description dict) for the chosen engine."""
    from distributed import Client

    if scheduler is None:
        n_workers = min(workers or os.cpu_count() or 1, n_tasks)
        cluster = start_local_cluster(n_workers)
        client = Client(cluster)
        log(f"local Dask cluster: {n_workers} worker(s) x 1 thread, scheduler {cluster.scheduler_address}")
        log(dashboard_message(cluster))
        return client, cluster, {"scheduler": cluster.scheduler_address, "local": True,
                                 "workers": n_workers, "dashboard": cluster.dashboard_link}
    client = connect_scheduler(scheduler, security, log, connect_timeout)
    return client, None, {"scheduler": scheduler, "local": False, "workers": len(client.nthreads())}


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def _entry(item: Item, out: Path, ks: Sequence[int | str], status: str, **fields: Any) -> dict[str, Any]:
    def relative(outputs: OutputSet) -> dict[str, str]:
        return {kind: str(PurePosixPath(*Path(getattr(outputs, kind)).relative_to(out).parts))
                for kind in OUTPUT_KINDS}

    sets = item.outputs(out, ks)
    outputs = relative(sets[0]) if len(ks) == 1 else {f"k{k}": relative(o) for k, o in zip(ks, sets)}
    entry = {"input": item.shown, "outputs": outputs, "status": status, "error": None, "seconds": None,
             "cpu_seconds": None, "n_regions": None, "n_faces": None, "reused": False, "worker": None}
    entry.update(fields)
    return entry


def _write_manifest(out: Path, header: dict[str, Any], entries: list[dict[str, Any]],
                    timings: dict[str, float]) -> None:
    from ..outputs import write_json

    counts = {"total": len(entries)}
    for name in ("done", "failed", "pending"):
        counts[name] = sum(e["status"] == name for e in entries)
    counts["reused"] = sum(bool(e["reused"]) for e in entries)
    write_json(out / MANIFEST, {**header, "updated": _now(), "counts": counts,
                                "timings": {k: round(v, 3) for k, v in timings.items()},
                                "meshes": entries})


def _completed(item: Item, out: Path, ks: Sequence[int | str], params: dict[str, Any]) -> dict | None:
    """The first k's record when every k of ``item`` is complete, else None."""
    records = [completed_record(item.source, outputs, k, params) for k, outputs in zip(ks, item.outputs(out, ks))]
    return records[0] if all(r is not None for r in records) else None


def run_batch(inputs: Sequence[str], out: Path, ks: Sequence[int | str], params: dict[str, Any], *,
              workers: int | None = None, scheduler: str | None = None, security=None,
              quiet: bool = False, max_faces: int | None = None, connect_timeout: float = CONNECT_TIMEOUT) -> int:
    """Segment every mesh of ``inputs`` into ``out``: 0 when every mesh is done, 1 when any failed.

    Parameters
    ----------
    inputs : sequence of str
        Mesh files, directories (searched recursively) and globs (see :func:`collect_inputs`).
    out : Path
        Output directory (created if missing).
    ks : sequence of int or "auto"
        The values of k; several give one output set per k.
    params : dict
        Pipeline parameters (:class:`multinmf.params.Params` fields except ``progress``).
    workers : int, optional
        Processes of the local cluster (default: the CPU count).
    scheduler : str, optional
        Address of an existing Dask scheduler instead of the local cluster.
    security : distributed.security.Security, optional
        TLS settings for ``scheduler``.
    quiet : bool
        No progress, messages or Dask warnings on stderr; failed meshes are still reported.
    max_faces : int, optional
        Refuse meshes with more faces (default: what ``params["max_memory"]`` allows), as
        ``segment --max-faces`` does (:func:`multinmf.mesh.face_limit`).
    connect_timeout : float
        Seconds to wait for ``scheduler`` before giving up.

    Raises
    ------
    ParameterError
        Bad inputs or options (the CLI prints one line and exits 2).
    """
    started = time.perf_counter()
    log = (lambda msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    if scheduler is not None and workers is not None:
        raise ParameterError("--workers sizes the local cluster; with --scheduler the cluster has its own workers")
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise MultinmfError("multinmf batch needs Dask: pip install 'dask[distributed]'") from None
    if out.exists() and not out.is_dir():
        raise ParameterError(f"{out}: --out exists and is not a directory")
    items = collect_inputs(inputs, out, ks)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ParameterError(f"{out}: cannot create the output directory ({err.strerror or err})") from None
    out = absolute(out)
    check_outputs(items, out, ks)

    k_record = ks[0] if len(ks) == 1 else list(ks)
    header = {"multinmf": __version__, "command": "batch", "k": k_record, "params": params,
              "out": str(out), "started": _now(), "cluster": None}
    entries: list[dict[str, Any]] = []
    todo: list[int] = []
    for index, item in enumerate(items):
        record = _completed(item, out, ks, params)
        if record is None:
            entries.append(_entry(item, out, ks, "pending"))
            todo.append(index)
        else:
            entries.append(_entry(item, out, ks, "done", reused=True, seconds=record["batch"]["seconds"],
                                  n_regions=record["n_regions"], n_faces=record["batch"]["n_faces"]))
    timings = {"scan": time.perf_counter() - started}
    shown_k = ",".join(map(str, ks))
    log(f"{len(items)} mesh(es): {len(items) - len(todo)} already done, {len(todo)} to segment (k={shown_k})")
    if not todo:
        timings["total"] = time.perf_counter() - started
        _write_manifest(out, header, entries, timings)
        log(f"nothing to do; manifest {out / MANIFEST}")
        return EXIT_OK

    cluster_start = time.perf_counter()
    with dask_quiet(quiet):
        client, cluster, header["cluster"] = _connect(scheduler, security, workers, len(todo), log, connect_timeout)
        timings["cluster_start"] = time.perf_counter() - cluster_start
        bar = progress.bar(total=len(items), initial=len(items) - len(todo), desc="meshes", unit="mesh",
                           enabled=not quiet, leave=True, dynamic_ncols=True)
        run_start = time.perf_counter()
        try:
            if cluster is not None:
                client.run(calm_local_worker, quiet)
            _write_manifest(out, header, entries, timings)
            _run_tasks(client, items, todo, entries, out, ks, params, max_faces, bar,
                       lambda: _write_manifest(out, header, entries, timings))
        finally:
            bar.close()
            timings["run"] = time.perf_counter() - run_start
            try:
                client.close()
                if cluster is not None:
                    cluster.close()
            finally:
                timings["total"] = time.perf_counter() - started
                _write_manifest(out, header, entries, timings)
    failed = [e for e in entries if e["status"] != "done"]
    done = len(entries) - len(failed)
    log(f"{done} done, {len(failed)} failed in {timings['total']:.1f} s; manifest {out / MANIFEST}")
    return EXIT_FAILED if failed else EXIT_OK


def _run_tasks(client, items: list[Item], todo: list[int], entries: list[dict], out: Path,
               ks: Sequence[int | str], params: dict[str, Any], max_faces: int | None, bar,
               save: Callable[[], None]) -> None:
    """Submit one task per mesh (largest files first) and record each status as it arrives."""
    from distributed import as_completed

    def size(index: int) -> int:
        try:
            return items[index].source.stat().st_size
        except OSError:
            return 0  # gone since the scan: its task reports the error

    futures = {}
    for index in sorted(todo, key=lambda i: -size(i)):
        item = items[index]
        future = client.submit(segment_task, str(item.source), item.outputs(out, ks), list(ks), params, max_faces,
                               pure=False, priority=len(todo) - len(futures))
        futures[future] = index
    last_save = time.monotonic()
    for future, result in as_completed(futures, with_results=True, raise_errors=False):
        index = futures[future]
        item = items[index]
        if isinstance(result, BaseException):  # the worker died (KilledWorker), lost connection, ...
            reason = f"{type(result).__name__}: {str(result).strip() or '(no message)'}"
            result = {"status": "failed", "error": f"{item.shown}: task failed on the cluster ({reason})"}
        fields = {key: result.get(key) for key in ("error", "seconds", "cpu_seconds", "n_regions", "n_faces",
                                                   "worker")}
        entries[index] = _entry(item, out, ks, result["status"], **fields)
        if result["status"] != "done":
            bar.write(f"failed: {result['error']}", file=sys.stderr)
        bar.update(1)
        if time.monotonic() - last_save > 2.0:
            save()
            last_save = time.monotonic()
