"""``multinmf batch``: segment a collection of meshes on a Dask cluster.

Every mesh is one Dask task (:func:`segment_task`): it loads the mesh, segments it with
:func:`multinmf.segment.segment_many` and writes ``OUT/<path relative to the input root>/<stem>``
``.ply``, ``.seg`` and ``.json`` atomically, returning a small status dict. Failures become a
``failed`` status with the error message, so one bad mesh never stops the others.

Without ``--scheduler`` an embedded :class:`distributed.LocalCluster` runs the tasks: one process
per worker, one thread per worker, every socket on 127.0.0.1. With ``--scheduler ADDRESS`` the tasks
go to an existing cluster (optionally over TLS); its workers must have multinmf installed and see
the inputs and ``--out`` at the same paths (a shared file system).

A rerun skips meshes whose outputs are complete: the per-mesh JSON is written last and records the
parameters, k, the multinmf version, the input's size and modification time, the face count and
the triangle count; the ``.seg`` must have one line per face and the PLY header the recorded
triangle count. Anything else (failed, partial, changed input, other parameters) is redone.
``OUT/manifest.json`` lists every mesh of the batch with its status.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import glob
import json
import os
import sys
import time
import unicodedata
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Sequence

from . import __version__
from .errors import MultinmfError, ParameterError

EXIT_OK, EXIT_FAILED = 0, 1
MANIFEST = "manifest.json"
OUTPUT_KINDS = ("ply", "seg", "json")


def _mesh_extensions() -> tuple[str, ...]:
    from .mesh import MESH_EXTENSIONS  # lazily: building the CLI parser must stay cheap

    return MESH_EXTENSIONS


# ----------------------------------------------------------------------------- argument parsing


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a non-negative finite number, got {text!r}")
    return value


def add_batch_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``batch`` subcommand to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    batch = subparsers.add_parser(
        "batch", help="segment every mesh of directories, files or globs (on Dask)",
        description="Segment many meshes, one Dask task per mesh. Outputs go to "
                    "OUT/<path relative to the input root>/<stem>.{ply,seg,json} plus OUT/manifest.json; "
                    "a rerun skips meshes whose outputs are complete.")
    batch.add_argument("inputs", nargs="+", metavar="INPUT",
                       help="mesh files, directories (searched recursively for off/ply/obj/stl/glb/gltf) or globs")
    batch.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created if missing)")
    batch.add_argument("-k", "--n-segments", dest="k", type=_positive_int, required=True,
                       help="number of segments")
    batch.add_argument("--workers", type=_positive_int, metavar="N",
                       help="worker processes of the local cluster (default: the CPU count)")
    add_scheduler_arguments(batch, "use an existing Dask scheduler, e.g. tcp://host:8786 or tls://host:8786")
    batch.add_argument("--method", default="nmf", choices=["nmf", "spectral"],
                       help="sparse NMF, or the spectral-clustering baseline")
    batch.add_argument("--resolution", default="multires", choices=["multires", "full"],
                       help="decimated proxy + refinement (default), or the dense method on every face")
    batch.add_argument("--solver", default="hals", choices=["hals", "anls"])
    batch.add_argument("--proxy-faces", type=_positive_int, default=3000, metavar="N",
                       help="faces of the decimated proxy (multires, default 3000)")
    batch.add_argument("--no-refine", dest="refine", action="store_false",
                       help="multires: keep the projected labels (no graph cut)")
    batch.add_argument("--smoothing", type=_non_negative, default=1.0, metavar="λ",
                       help="graph-cut boundary smoothness λ (default 1.0)")
    batch.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    batch.add_argument("--max-memory", default="4GiB", metavar="SIZE", help="memory budget per mesh (default 4GiB)")
    batch.add_argument("--quiet", action="store_true",
                       help="no progress or messages on stderr (failed meshes are still reported)")
    return batch


def add_scheduler_arguments(parser: argparse.ArgumentParser, help_text: str) -> None:
    """``--scheduler`` and its TLS options (shared by ``batch`` and ``segment``)."""
    parser.add_argument("--scheduler", metavar="ADDRESS", help=help_text)
    parser.add_argument("--tls-ca-file", type=Path, metavar="FILE", help="CA certificate (PEM) for --scheduler")
    parser.add_argument("--tls-cert", type=Path, metavar="FILE", help="client certificate (PEM)")
    parser.add_argument("--tls-key", type=Path, metavar="FILE",
                        help="client private key (PEM; not needed if --tls-cert holds it)")


def segment_params(args: argparse.Namespace) -> dict[str, Any]:
    """The :func:`segment_many` keywords of a parsed ``batch`` command line, validated."""
    from .segment import Params

    params = dict(method=args.method, resolution=args.resolution, solver=args.solver,
                  proxy_faces=args.proxy_faces, refine=args.refine, smoothing=args.smoothing,
                  seed=args.seed, max_memory=args.max_memory)
    Params(**params)  # raises ParameterError with a one-line message
    return params


# ----------------------------------------------------------------------------- inputs -> outputs


@dataclass(frozen=True)
class Item:
    """One mesh of the batch: where it is and where its outputs go."""

    source: Path            # absolute, normalised path of the mesh
    shown: str              # the path as the user would recognise it (for messages, manifest)
    relative: PurePosixPath  # output path without extension, relative to --out

    def outputs(self, out: Path) -> dict[str, Path]:
        base = out.joinpath(*self.relative.parts)
        return {kind: base.with_name(f"{base.name}.{kind}") for kind in OUTPUT_KINDS}


def _is_mesh_name(name: str) -> bool:
    return not name.startswith(".") and os.path.splitext(name)[1].lower() in _mesh_extensions()


def _abs(path: str | os.PathLike) -> Path:
    """Absolute, normalised path (``..`` resolved lexically; symlinks kept)."""
    return Path(os.path.abspath(os.fspath(path)))


def _walk(directory: Path, exclude: Path | None) -> list[Path]:
    found = []
    for root, dirs, files in os.walk(directory):
        root_path = Path(root)
        if exclude is not None:
            dirs[:] = [d for d in dirs if _abs(root_path / d) != exclude]
        dirs.sort()
        found.extend(root_path / f for f in sorted(files) if _is_mesh_name(f))
    return found


def _glob_root(pattern: str) -> Path:
    """The leading directories of ``pattern`` that hold no glob character."""
    parts = Path(pattern).parts
    fixed = []
    for part in parts[:-1]:
        if glob.has_magic(part):
            break
        fixed.append(part)
    return _abs(Path(*fixed)) if fixed else _abs(".")


def _safe_part(part: str) -> str:
    """One path component that cannot climb out of, or hide in, the output directory."""
    part = "".join("_" if unicodedata.category(ch) == "Cc" else ch for ch in part)
    part = part.replace("/", "_").replace("\0", "_")
    if part in ("", ".", ".."):
        return part.replace(".", "_") or "_"
    return part


def collect_inputs(inputs: Sequence[str | os.PathLike], out: Path | None = None) -> list[Item]:
    """Expand files, directories (recursively) and globs into the meshes of a batch.

    The input root is the deepest directory that contains every input (a directory input, the
    folder of a file input, the fixed leading folders of a glob). A mesh's outputs go to
    ``OUT/<its path relative to that root>/<stem>.*``: two files with the same name in different
    folders keep their folders. Meshes whose output stems still clash (``x.off`` and ``x.ply``, or
    names that differ only in case) get ``_<extension>`` and then a counter appended; the first
    (in sorted order) keeps the plain name. A directory walk or a glob that reaches into ``out``
    skips the files there (a rerun must not segment the outputs); ``out`` itself may not be an
    input directory.

    Raises
    ------
    ParameterError
        An input that does not exist, a glob that matches nothing, or no mesh at all.
    """
    exclude = None if out is None else _abs(out)
    sources: dict[Path, str] = {}  # absolute path -> the path as the user wrote it
    roots: list[Path] = []

    def discovered(path: Path, base: Path) -> None:
        # found under ``base`` by a walk or a glob: skip earlier outputs (files under --out),
        # unless the whole search lies inside --out
        absolute = _abs(path)
        if exclude is None or not absolute.is_relative_to(exclude) or base.is_relative_to(exclude):
            sources.setdefault(absolute, str(path))

    for raw in inputs:
        text = os.fspath(raw)
        path = Path(text)
        if path.is_dir():
            if exclude is not None and _abs(path) == exclude:
                raise ParameterError(f"{text}: --out must not be an input directory "
                                     "(its outputs would be inputs of the next run)")
            roots.append(_abs(path))
            for found in _walk(path, exclude):
                discovered(found, roots[-1])
        elif path.exists():
            roots.append(_abs(path).parent)
            sources.setdefault(_abs(path), text)
        elif glob.has_magic(text):
            matches = sorted(glob.glob(text, recursive=True))
            if not matches:
                raise ParameterError(f"{text}: no file matches this pattern")
            roots.append(_glob_root(text))
            for match in map(Path, matches):
                if match.is_dir():
                    for found in _walk(match, exclude):
                        discovered(found, roots[-1])
                elif _is_mesh_name(match.name):
                    discovered(match, roots[-1])
        else:
            raise ParameterError(f"{text}: no such file or directory")
    if not sources:
        raise ParameterError("no mesh files found in the inputs "
                             f"(looked for {', '.join(_mesh_extensions())})")
    root = Path(os.path.commonpath([str(r) for r in roots]))
    items, taken = [], {MANIFEST.rsplit(".", 1)[0].casefold()}  # OUT/manifest.json is reserved
    wanted = []
    for source, shown in sources.items():
        rel = source.relative_to(root) if source.is_relative_to(root) else Path(*source.parts[1:])
        folders = [_safe_part(p) for p in rel.parts[:-1]]
        stem = _safe_part(Path(rel.parts[-1]).stem)
        wanted.append((PurePosixPath(*folders, stem), source, shown))
    wanted.sort(key=lambda entry: (str(entry[0]), str(entry[1])))
    for base, source, shown in wanted:
        candidate, ext = base, source.suffix[1:].lower() or "mesh"
        if str(candidate).casefold() in taken:
            candidate = base.with_name(f"{base.name}_{ext}")
        counter = 2
        while str(candidate).casefold() in taken:
            candidate = base.with_name(f"{base.name}_{ext}_{counter}")
            counter += 1
        taken.add(str(candidate).casefold())
        items.append(Item(source, shown, candidate))
    return items


def check_outputs(items: Sequence[Item], out: Path) -> None:
    """Refuse outputs that would leave ``out`` (through symlinks) or overwrite an input."""
    real_out = out.resolve()
    inputs = {item.source.resolve() for item in items}
    for item in items:
        for path in item.outputs(out).values():
            real = path.resolve()
            if not real.is_relative_to(real_out):
                raise ParameterError(f"{path}: output would be written outside {out} (symlink?)")
            if real in inputs:
                raise ParameterError(f"{path}: output would overwrite an input mesh; choose another --out")


# ----------------------------------------------------------------------------- the task


def _input_stamp(path: str | os.PathLike) -> dict[str, int]:
    stat = os.stat(path)
    return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def _json_roundtrip(value: Any) -> Any:
    return json.loads(json.dumps(value))


def _error_message(source: str, err: BaseException) -> str:
    if isinstance(err, MultinmfError):
        return str(err)
    text = str(err).strip() or "(no message)"
    return f"{source}: {type(err).__name__}: {text}"


def segment_task(source: str, outputs: dict[str, str], k: int, params: dict[str, Any]) -> dict[str, Any]:
    """Segment one mesh and write its outputs; the unit of work of a batch (runs on a worker).

    Loads ``source``, runs ``segment_many(mesh, None, [k], **params)`` with BLAS capped to one
    thread, and writes ``outputs["ply"]``, ``outputs["seg"]`` and, last, ``outputs["json"]``
    (each atomically; an old JSON is removed first, so a crash never leaves a JSON beside
    outputs it does not describe). Never raises for a bad mesh.

    Returns
    -------
    dict
        ``status`` ("done" or "failed"), ``error`` (message or None), ``seconds`` (wall),
        ``cpu_seconds`` (of the worker process), ``n_regions``, ``n_faces``, ``worker`` (host:pid).
    """
    import socket

    from threadpoolctl import threadpool_limits

    from . import io
    from .mesh import load_mesh
    from .segment import segment_many

    start, start_cpu = time.perf_counter(), time.process_time()
    status: dict[str, Any] = {"status": "failed", "error": None, "seconds": None, "cpu_seconds": None,
                              "n_regions": None, "n_faces": None,
                              "worker": f"{socket.gethostname()}:{os.getpid()}"}
    paths = {kind: Path(p) for kind, p in outputs.items()}
    try:
        paths["json"].unlink(missing_ok=True)
        stamp = _input_stamp(source)
        with threadpool_limits(limits=1):
            mesh = load_mesh(source)
            load_seconds = time.perf_counter() - start
            result = segment_many(mesh, None, [k], **params, progress=False)[0]
            write_start = time.perf_counter()
            for path in paths.values():
                path.parent.mkdir(parents=True, exist_ok=True)
            io.write_labelled_ply(paths["ply"], mesh, result.labels)
            io.write_seg(paths["seg"], result.labels)
            seconds = time.perf_counter() - start
            summary = result.summary()
            summary["input"] = source
            summary["outputs"] = {kind: str(path) for kind, path in paths.items()}
            summary["timings"] = {"load": round(load_seconds, 4), **summary["timings"],
                                  "write": round(time.perf_counter() - write_start, 4)}
            summary["batch"] = {"version": __version__, "k": k, "params": _json_roundtrip(params),
                                "n_faces": int(mesh.n_source_faces), "n_triangles": int(mesh.n_faces),
                                "input": stamp, "seconds": round(seconds, 4)}
            io.write_json(paths["json"], summary)
        status.update(status="done", n_regions=int(result.n_regions), n_faces=int(mesh.n_source_faces))
    except Exception as err:  # one bad mesh must never stop the batch
        for kind in ("json", "seg", "ply"):
            try:
                paths[kind].unlink(missing_ok=True)
            except OSError:
                pass
        status["error"] = _error_message(source, err)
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


def _ply_face_count(path: Path) -> int | None:
    with open(path, "rb") as handle:
        header = handle.read(4096)
    if not header.startswith(b"ply\n") or b"end_header\n" not in header:
        return None
    for line in header.split(b"end_header\n", 1)[0].splitlines():
        words = line.split()
        if len(words) == 3 and words[:2] == [b"element", b"face"]:
            return int(words[2])
    return None


def completed_record(source: Path, outputs: dict[str, Path], k: int, params: dict[str, Any]) -> dict | None:
    """The JSON summary of a finished, valid earlier run of this mesh, or None to redo it.

    Valid means: the JSON parses and records this multinmf version, ``k`` and ``params``, and
    the input's current size and modification time; the ``.seg`` has one line per face and the
    PLY header the recorded triangle count. The mesh itself is not read.
    """
    try:
        summary = json.loads(outputs["json"].read_text())
        record = summary["batch"]
        if (record["version"] != __version__ or record["k"] != k
                or record["params"] != _json_roundtrip(params)
                or record["input"] != _input_stamp(source)):
            return None
        if _count_lines(outputs["seg"]) != record["n_faces"]:
            return None
        if _ply_face_count(outputs["ply"]) != record["n_triangles"]:
            return None
        return summary
    except (OSError, ValueError, KeyError, TypeError):
        return None


# ----------------------------------------------------------------------------- clusters


def start_local_cluster(n_workers: int):
    """The embedded default: ``n_workers`` processes, one thread each, listening on 127.0.0.1."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address="127.0.0.1:0")


def dashboard_message(cluster) -> str:
    """Where the dashboard of a local cluster is, or why there is none (bokeh missing)."""
    try:
        import distributed.dashboard.core  # noqa: F401  (imports bokeh, checks its version)
    except ImportError as err:
        return f"dashboard: not available ({err}; install bokeh to get it)"
    return f"dashboard: {cluster.dashboard_link}"


def cluster_security(args: argparse.Namespace):
    """Dask ``Security`` from the TLS options of a parsed command line, or None without them."""
    tls = {"--tls-ca-file": args.tls_ca_file, "--tls-cert": args.tls_cert, "--tls-key": args.tls_key}
    given = {name: path for name, path in tls.items() if path is not None}
    if not given:
        return None
    if args.scheduler is None:
        raise ParameterError(f"{', '.join(given)}: TLS options need --scheduler (the local cluster is loopback only)")
    if not args.scheduler.startswith("tls://"):
        raise ParameterError(f"{args.scheduler}: TLS options need a tls:// scheduler address")
    for name in ("--tls-ca-file", "--tls-cert"):
        if tls[name] is None:
            raise ParameterError(f"{name} is required with TLS (CA, client certificate, optional key)")
    for name, path in given.items():
        if not path.is_file():
            raise ParameterError(f"{path}: {name} file not found")
    from distributed.security import Security

    return Security(tls_ca_file=str(args.tls_ca_file), tls_client_cert=str(args.tls_cert),
                    tls_client_key=None if args.tls_key is None else str(args.tls_key),
                    require_encryption=True)


def _connect(args: argparse.Namespace, security, n_tasks: int, log: Callable[[str], None]):
    """(client, cluster or None, description dict) for the chosen engine."""
    from distributed import Client

    if args.scheduler is None:
        n_workers = min(args.workers or os.cpu_count() or 1, n_tasks)
        cluster = start_local_cluster(n_workers)
        client = Client(cluster)
        log(f"local Dask cluster: {n_workers} worker(s) x 1 thread, scheduler {cluster.scheduler_address}")
        log(dashboard_message(cluster))
        return client, cluster, {"scheduler": cluster.scheduler_address, "local": True,
                                 "workers": n_workers, "dashboard": cluster.dashboard_link}
    client = connect_scheduler(args.scheduler, security, log)
    return client, None, {"scheduler": args.scheduler, "local": False, "workers": len(client.nthreads())}


def connect_scheduler(address: str, security, log: Callable[[str], None]):
    """A ``distributed.Client`` of the scheduler at ``address``; one-line error if unreachable."""
    try:
        from distributed import Client
    except ImportError:
        raise MultinmfError("--scheduler needs Dask: pip install 'dask[distributed]'") from None
    try:
        client = Client(address, security=security) if security else Client(address)
    except (OSError, TimeoutError, ValueError) as err:
        raise MultinmfError(f"{address}: cannot connect to the Dask scheduler ({err})") from None
    workers = client.nthreads()  # worker address -> threads
    log(f"Dask scheduler {address}: {len(workers)} worker(s), {sum(workers.values())} thread(s)"
        + ("" if workers else "; waiting for workers"))
    return client


class ClusterMap:
    """``map(function, problems)`` on a Dask cluster, for the refinement's patch problems.

    The problems are sent in about ``chunks_per_thread`` chunks per worker thread (one patch is
    often a few milliseconds of work, less than a task's overhead) and the results come back in
    order, so the labels are those of the built-in ``map``.
    """

    def __init__(self, client, chunks_per_thread: int = 4) -> None:
        self.client, self.chunks_per_thread = client, chunks_per_thread

    def __call__(self, function: Callable, problems) -> Any:
        problems = list(problems)
        if not problems:
            return
        threads = max(1, sum(self.client.nthreads().values()))
        n_chunks = min(len(problems), self.chunks_per_thread * threads)
        bounds = [len(problems) * i // n_chunks for i in range(n_chunks + 1)]
        futures = [self.client.submit(_solve_chunk, function, problems[a:b], pure=False)
                   for a, b in zip(bounds[:-1], bounds[1:])]
        for future in futures:
            yield from future.result()


def _solve_chunk(function: Callable, problems: list) -> list:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):  # one thread per worker, as for batch tasks
        return [function(problem) for problem in problems]


# ----------------------------------------------------------------------------- the command


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def _entry(item: Item, out: Path, status: str, **fields: Any) -> dict[str, Any]:
    outputs = {kind: str(PurePosixPath(*path.relative_to(out).parts)) for kind, path in item.outputs(out).items()}
    entry = {"input": item.shown, "outputs": outputs, "status": status, "error": None, "seconds": None,
             "cpu_seconds": None, "n_regions": None, "n_faces": None, "reused": False, "worker": None}
    entry.update(fields)
    return entry


def _write_manifest(out: Path, header: dict[str, Any], entries: list[dict[str, Any]],
                    timings: dict[str, float]) -> None:
    from . import io

    counts = {"total": len(entries)}
    for name in ("done", "failed", "pending"):
        counts[name] = sum(e["status"] == name for e in entries)
    counts["reused"] = sum(bool(e["reused"]) for e in entries)
    io.write_json(out / MANIFEST, {**header, "updated": _now(), "counts": counts,
                                   "timings": {k: round(v, 3) for k, v in timings.items()},
                                   "meshes": entries})


def run_batch(args: argparse.Namespace) -> int:
    """Run ``multinmf batch``: 0 when every mesh is done, 1 when any failed.

    Raises
    ------
    ParameterError
        Bad inputs or options (the CLI prints one line and exits 2).
    """
    started = time.perf_counter()
    quiet = getattr(args, "quiet", False)
    log = (lambda msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    if args.scheduler is not None and args.workers is not None:
        raise ParameterError("--workers sizes the local cluster; with --scheduler the cluster has its own workers")
    security = cluster_security(args)
    params = segment_params(args)
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise MultinmfError("multinmf batch needs Dask: pip install 'dask[distributed]'") from None
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ParameterError(f"{out}: --out exists and is not a directory")
    items = collect_inputs(args.inputs, out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ParameterError(f"{out}: cannot create the output directory ({err.strerror or err})") from None
    out = _abs(out)
    check_outputs(items, out)

    header = {"multinmf": __version__, "command": "batch", "k": args.k, "params": params,
              "out": str(out), "started": _now(), "cluster": None}
    entries: list[dict[str, Any]] = []
    todo: list[int] = []
    for index, item in enumerate(items):
        record = completed_record(item.source, item.outputs(out), args.k, params)
        if record is None:
            entries.append(_entry(item, out, "pending"))
            todo.append(index)
        else:
            entries.append(_entry(item, out, "done", reused=True, seconds=record["batch"]["seconds"],
                                  n_regions=record["n_regions"], n_faces=record["batch"]["n_faces"]))
    timings = {"scan": time.perf_counter() - started}
    log(f"{len(items)} mesh(es): {len(items) - len(todo)} already done, {len(todo)} to segment (k={args.k})")
    if not todo:
        timings["total"] = time.perf_counter() - started
        _write_manifest(out, header, entries, timings)
        log(f"nothing to do; manifest {out / MANIFEST}")
        return EXIT_OK

    from tqdm import tqdm

    cluster_start = time.perf_counter()
    client, cluster, header["cluster"] = _connect(args, security, len(todo), log)
    timings["cluster_start"] = time.perf_counter() - cluster_start
    bar = tqdm(total=len(items), initial=len(items) - len(todo), desc="meshes", unit="mesh",
               file=sys.stderr, disable=quiet, dynamic_ncols=True)
    run_start = time.perf_counter()
    try:
        _write_manifest(out, header, entries, timings)
        _run_tasks(client, items, todo, entries, out, args.k, params, bar,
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


def _run_tasks(client, items: list[Item], todo: list[int], entries: list[dict], out: Path, k: int,
               params: dict[str, Any], bar, save: Callable[[], None]) -> None:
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
        outputs = {kind: str(path) for kind, path in item.outputs(out).items()}
        future = client.submit(segment_task, str(item.source), outputs, k, params, pure=False,
                               priority=len(todo) - len(futures))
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
        entries[index] = _entry(item, out, result["status"], **fields)
        if result["status"] != "done":
            bar.write(f"failed: {result['error']}", file=sys.stderr)
        bar.update(1)
        if time.monotonic() - last_save > 2.0:
            save()
            last_save = time.monotonic()
