"""``multinmf segment``: segment one mesh for one or several k and write the results."""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from ..errors import MultinmfError, ParameterError
from ..factorize import AUTO_K, AUTO_K_MAX
from ..mesh import BYTES_PER_FACE, default_max_faces
from ..validation import parse_bytes
from ..outputs import OutputSet
from .options import (add_pipeline_options, add_scheduler_arguments, add_up_option, check_page_path,
                      check_picture_path, cluster_security, k_values, pipeline_params, positive_int)
from .process import reuse_freed_memory


def add_parser(commands: Any) -> argparse.ArgumentParser:
    seg = commands.add_parser("segment", help="segment a mesh into k parts")
    seg.add_argument("input", type=Path, help="mesh file (OFF, PLY, OBJ, STL, GLB)")
    seg.add_argument("-k", "--n-segments", dest="k", type=k_values, required=True,
                     help="number of segments, a list such as 4,6,8 or a range such as 2..12 (one output "
                          "set per k), or auto")
    nesting = seg.add_mutually_exclusive_group()
    nesting.add_argument("--hierarchical", action="store_true",
                         help="segmentations that nest: every region at a larger k lies inside one region at "
                              "a smaller k (with -k auto: every k from 2 to the chosen one); one output set per "
                              "k and OUT_tree.json (each region's parent, each split's strength)")
    nesting.add_argument("--flat", action="store_true",
                         help="segment each k on its own (the default)")
    seg.add_argument("-o", "--output", type=Path, required=True,
                     help="coloured, labelled mesh to write, in the format of its extension: .ply (face "
                          "property 'label'), .obj ('g segNN' groups), .off (colours only), .vtp or .vtk "
                          "(cell array 'label'), .glb (vertex attribute '_LABEL'); --split-dir parts take "
                          "the same format")
    seg.add_argument("--seg", type=Path, help="write labels, one per input face (.seg)")
    seg.add_argument("--json", help="write a JSON summary ('-' for stdout)")
    seg.add_argument("--memberships", type=Path, help="write soft memberships (k x faces float32 .npy)")
    seg.add_argument("--split-dir", type=Path, help="write one mesh per segment into this directory")
    seg.add_argument("--png", type=Path, help="draw the segmentation from four sides into this PNG "
                                              "(one per k, named like -o)")
    seg.add_argument("--html", type=Path, help="write a self-contained page to explore the segmentation "
                                               "in a browser (one page for every k)")
    add_up_option(seg)
    seg.add_argument("--threads", type=positive_int,
                     help="cores to use: BLAS threads, and the processes and threads that share the distances "
                          "and the candidate affinities (default all)")
    seg.add_argument("--max-faces", type=positive_int,
                     help="refuse meshes with more faces, checked from the file header before the mesh "
                          "is read (default: none; a binary PLY mesh over --max-memory / "
                          f"{BYTES_PER_FACE} bytes, the peak memory per face measured for whole multires runs "
                          f"(about {default_max_faces(parse_bytes('4GiB')) / 1e6:.1f} million faces at 4GiB), "
                          "is segmented out of core, in tiles, within --max-memory)")
    seg.add_argument("--workers", type=positive_int, metavar="N",
                     help="refine on a local Dask cluster of N worker processes: the tiles out of core, "
                          "the refinement's patches in memory (same labels)")
    seg.add_argument("--out-of-core", action="store_true",
                     help="segment a binary PLY mesh out of core, in tiles, even when it fits in memory "
                          "(the default only for meshes over what fits)")
    seg.add_argument("--tile-faces", type=positive_int, metavar="N",
                     help="out of core: at most N faces per tile (default: as many as --max-memory allows)")
    seg.add_argument("--tile-dir", type=Path, metavar="DIR",
                     help="out of core: the directory in which the tiles' files go, removed at the end "
                          "(default: the system's temporary directory; with --scheduler, one every worker "
                          "sees, e.g. on a shared filesystem)")
    add_scheduler_arguments(seg, "multires: solve the refinement's patches on this Dask scheduler "
                                 "(e.g. tcp://host:8786; same labels as the local run)")
    add_pipeline_options(seg)
    return seg


def _output_sets(args: argparse.Namespace, ks: list[int | str] | None = None) -> list[OutputSet]:
    """The output sets of ``ks`` (default ``-k``'s values): the given names for one flat k, else
    one set per k named ``OUT_k4.ply``, ...; with --hierarchical and auto, every k it may choose."""
    outputs = OutputSet(args.output, args.seg, args.json, args.memberships, args.split_dir, args.png)
    ks = args.k if ks is None else ks
    if args.hierarchical and ks == [AUTO_K]:
        ks = list(range(2, AUTO_K_MAX + 1))
    return [outputs] if len(ks) == 1 and not args.hierarchical else [outputs.for_k(k) for k in ks]


def _tree_path(args: argparse.Namespace) -> Path:
    """``OUT_tree.json`` beside ``-o OUT.ply``: the tree of a hierarchical run."""
    return args.output.with_name(f"{args.output.stem}_tree.json")


def _check_outputs(args: argparse.Namespace, output_sets: list[OutputSet]) -> None:
    from ..fileio import check_output_paths
    from ..formats import check_output_format
    from ..outputs import check_split_dir

    if args.png is not None:
        check_picture_path(args.png)
    if args.html is not None:
        check_page_path(args.html)
    if args.hierarchical and args.memberships is not None:
        raise ParameterError("--memberships: a hierarchical run's merged regions have no memberships of their own; "
                             "leave out --hierarchical or --memberships")
    files = [path for outputs in output_sets for path in outputs.files()]
    files += [args.html] if args.html is not None else []
    files += [_tree_path(args)] if args.hierarchical else []
    check_output_paths(files, args.input)
    check_output_format(args.output)
    for outputs in output_sets:
        if outputs.split_dir is not None:
            check_split_dir(outputs, [args.input, *files])


def run(args: argparse.Namespace) -> int:
    from threadpoolctl import threadpool_limits

    from .. import api
    from ..affinity import check_memory
    from ..fileio import staged_outputs
    from ..formats import declared_face_count, load_mesh
    from ..mesh import face_limit
    from ..outputs import write_outputs, write_tree
    from ..viewer import write_viewer

    output_sets = _output_sets(args)
    _check_outputs(args, output_sets)
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    with _naming_the_input(args):
        params = pipeline_params(args)  # refuse bad parameters before reading the mesh
        security = cluster_security(args)
        if (args.scheduler is not None or args.workers is not None) and args.resolution == "full":
            raise ParameterError("--scheduler and --workers run the multires refinement; --resolution full has none")
        max_faces = face_limit(args.max_memory, args.max_faces)
        declared = declared_face_count(args.input)
        if args.resolution == "full" and declared is not None:  # the dense matrix binds: refuse from the header
            check_memory(declared, args.max_memory, copies=2 if args.affinity == "adaptive" else 1)
        over = args.max_faces is None and declared is not None and declared > max_faces and _binary_ply(args.input)
        reuse_freed_memory()
        if args.resolution == "multires" and (args.out_of_core or over):
            return _run_out_of_core(args, output_sets, params, security, log)
        if args.out_of_core or args.tile_faces is not None or args.tile_dir is not None:
            raise ParameterError("--out-of-core, --tile-faces and --tile-dir need --resolution multires")
        start = time.perf_counter()
        mesh = load_mesh(args.input, max_faces=max_faces)
        load_seconds = time.perf_counter() - start
        log(f"{args.input}: {mesh.n_source_faces} faces ({mesh.n_faces} triangles)")
        with _engine(args, security, log) as map_patches, threadpool_limits(limits=args.threads):
            if args.hierarchical:
                nested = api.segment_nested(mesh, None, args.k, map_patches=map_patches, **params)
                results = nested.segmentations
                output_sets = _output_sets(args, [result.n_segments for result in results])
            else:
                results = api.segment_many(mesh, None, args.k, map_patches=map_patches, **params)
    run_info = {"input": str(args.input), "input_sha256": _sha256(args.input),
                "threads": args.threads, "max_faces": max_faces}
    with staged_outputs():  # every output file appears, or none does
        for result, outputs in zip(results, output_sets):
            write_outputs(outputs, mesh, result, run_info, load_seconds, args.up)
            _report(result, outputs, log)
        if args.hierarchical:
            write_tree(_tree_path(args), nested.hierarchy, output_sets, run_info)
            log(f"tree of {len(results)} nested levels -> {_tree_path(args)}")
        if args.html is not None:
            write_viewer(args.html, mesh, [(f"k = {result.n_segments}", result.labels) for result in results])
            log(f"explore -> {args.html}")
    log(f"done in {time.perf_counter() - start:.2f} s")
    return 0


def _run_out_of_core(args: argparse.Namespace, output_sets: list[OutputSet], params: dict[str, Any], security,
                     log) -> int:
    """Segment a mesh over what fits in ``--max-memory`` out of core, writing its outputs by streaming."""
    from threadpoolctl import threadpool_limits

    from .. import api
    from ..fileio import staged_outputs
    from ..formats.ply import BinaryPly
    from ..outputs import check_streamed_outputs, write_streamed_outputs

    if args.hierarchical:
        raise ParameterError("--hierarchical needs the mesh in memory; out of core (over --max-memory or "
                             "--out-of-core) segments each k on its own")
    for outputs in output_sets:
        check_streamed_outputs(outputs, args.html)
    source = BinaryPly.open(args.input)  # out of core reads binary PLY only: say so before anything
    why = "--out-of-core" if args.out_of_core else f"over what fits in memory within --max-memory {args.max_memory}"
    log(f"{args.input}: {source.n_faces} faces, {why}: segmenting out of core, in tiles")
    start = time.perf_counter()
    run_info = {"input": str(args.input), "input_sha256": _sha256(args.input), "threads": args.threads}
    with (_engine(args, security, log, one_task_per_problem=True) as map_tiles,
          threadpool_limits(limits=args.threads), staged_outputs()):
        solver = api.OutOfCoreSolver(args.input, tile_dir=args.tile_dir, workers=_engine_threads(map_tiles),
                                     tile_faces=args.tile_faces, map_tiles=map_tiles, **params)
        load_seconds = solver.run.timer.seconds["load"]
        for result, outputs in zip(solver.segments(args.k), output_sets):
            extra = {**run_info, "out_of_core": {**result.info["out_of_core"], "max_memory": args.max_memory}}
            write_streamed_outputs(outputs, solver.mesh, result, extra, load_seconds)
            _report(result, outputs, log)
    log(f"done in {time.perf_counter() - start:.2f} s")
    return 0


def _binary_ply(path: Path) -> bool:
    """Whether ``path`` is a binary PLY file out of core can read (others are refused as too large
    by :func:`multinmf.formats.load_mesh`, which says why)."""
    from ..errors import MeshError
    from ..formats.ply import BinaryPly

    try:
        BinaryPly.open(path)
    except MeshError:
        return False
    return True


def _report(result: Any, outputs: OutputSet, log) -> None:
    log(f"k={result.n_segments}: {result.n_regions} regions -> {outputs.ply}")
    if "fewer_regions" in result.info:
        log(f"warning: k={result.n_segments} gave fewer regions: {result.info['fewer_regions']}")


def _engine_threads(map_function: Callable) -> int:
    """How many problems ``map_function`` solves at once (for sizing the tiles): its cluster's
    worker threads, or 1 for the built-in ``map``."""
    client = getattr(map_function, "client", None)
    return max(1, sum(client.nthreads().values())) if client is not None else 1


@contextlib.contextmanager
def _engine(args: argparse.Namespace, security, log, one_task_per_problem: bool = False) -> Iterator[Callable]:
    """The ``map`` of the refinement: the built-in one, a local Dask cluster's (``--workers``) or
    a scheduler's (``--scheduler``)."""
    from ..cluster import ClusterMap, connect_scheduler, dask_quiet, start_local_cluster

    if args.scheduler is None and args.workers is None:
        yield map
        return
    chunks = {"chunks_per_thread": None} if one_task_per_problem else {}
    with contextlib.ExitStack() as stack:
        stack.enter_context(dask_quiet(args.quiet))
        if args.scheduler is not None:
            client = connect_scheduler(args.scheduler, security, log, args.connect_timeout)
        else:
            from distributed import Client

            cluster = stack.enter_context(start_local_cluster(args.workers))
            client = Client(cluster)
            log(f"local Dask cluster: {args.workers} worker(s) x 1 thread")
        stack.callback(client.close)
        yield ClusterMap(client, **chunks)


@contextlib.contextmanager
def _naming_the_input(args: argparse.Namespace) -> Iterator[None]:
    """Every message of a failure names the input file (or the scheduler it is about)."""
    try:
        yield
    except MultinmfError as err:
        if str(args.input) in str(err) or (args.scheduler and str(err).startswith(args.scheduler)):
            raise
        raise type(err)(f"{args.input}: {err}") from None


def _sha256(path: Path) -> str:
    """Hex SHA-256 of a file, recorded in the JSON summary so a result can be matched to its input."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()
