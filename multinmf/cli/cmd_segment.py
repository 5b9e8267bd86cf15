"""``multinmf segment``: segment one mesh for one or several k and write the results."""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path
from typing import Any

from ..errors import MultinmfError, ParameterError
from ..mesh import BYTES_PER_FACE, default_max_faces
from ..validation import parse_bytes
from ..outputs import OutputSet
from .options import (add_pipeline_options, add_scheduler_arguments, add_up_option, check_page_path,
                      check_picture_path, cluster_security, k_values, pipeline_params, positive_int)


def add_parser(commands: Any) -> argparse.ArgumentParser:
    seg = commands.add_parser("segment", help="segment a mesh into k parts")
    seg.add_argument("input", type=Path, help="mesh file (OFF, PLY, OBJ, STL, GLB)")
    seg.add_argument("-k", "--n-segments", dest="k", type=k_values, required=True,
                     help="number of segments, a list such as 4,6,8 (one output set per k), or auto")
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
    seg.add_argument("--threads", type=positive_int, help="cap BLAS threads")
    seg.add_argument("--max-faces", type=positive_int,
                     help="refuse meshes with more faces, checked from the file header before the mesh "
                          f"is read (default: --max-memory / {BYTES_PER_FACE} bytes, the peak memory per face "
                          "measured for whole multires runs; about "
                          f"{default_max_faces(parse_bytes('4GiB')) / 1e6:.1f} million faces at 4GiB)")
    add_scheduler_arguments(seg, "multires: solve the refinement's patches on this Dask scheduler "
                                 "(e.g. tcp://host:8786; same labels as the local run)")
    add_pipeline_options(seg)
    return seg


def _output_sets(args: argparse.Namespace) -> list[OutputSet]:
    outputs = OutputSet(args.output, args.seg, args.json, args.memberships, args.split_dir, args.png)
    return [outputs] if len(args.k) == 1 else [outputs.for_k(k) for k in args.k]


def _check_outputs(args: argparse.Namespace, output_sets: list[OutputSet]) -> None:
    from ..fileio import check_output_paths
    from ..formats import check_output_format
    from ..outputs import check_split_dir

    if args.png is not None:
        check_picture_path(args.png)
    if args.html is not None:
        check_page_path(args.html)
    files = [path for outputs in output_sets for path in outputs.files()]
    files += [args.html] if args.html is not None else []
    check_output_paths(files, args.input)
    check_output_format(args.output)
    for outputs in output_sets:
        if outputs.split_dir is not None:
            check_split_dir(outputs, [args.input, *files])


def run(args: argparse.Namespace) -> int:
    from threadpoolctl import threadpool_limits

    from .. import api
    from ..affinity import check_memory
    from ..cluster import ClusterMap, connect_scheduler
    from ..fileio import staged_outputs
    from ..formats import declared_face_count, load_mesh
    from ..mesh import face_limit
    from ..outputs import write_outputs
    from ..viewer import write_viewer

    output_sets = _output_sets(args)
    _check_outputs(args, output_sets)
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    client = None
    try:
        params = pipeline_params(args)  # refuse bad parameters before reading the mesh
        security = cluster_security(args)
        if args.scheduler is not None and args.resolution == "full":
            raise ParameterError("--scheduler runs the multires refinement's patches; "
                                 "--resolution full has none")
        max_faces = face_limit(args.max_memory, args.max_faces)
        if args.resolution == "full":  # the dense matrix is the binding limit: refuse from the header
            declared = declared_face_count(args.input)
            if declared is not None:
                check_memory(declared, args.max_memory, copies=2 if args.affinity == "adaptive" else 1)
        start = time.perf_counter()
        mesh = load_mesh(args.input, max_faces=max_faces)
        load_seconds = time.perf_counter() - start
        log(f"{args.input}: {mesh.n_source_faces} faces ({mesh.n_faces} triangles)")
        map_patches = map
        if args.scheduler is not None:
            client = connect_scheduler(args.scheduler, security, log, args.connect_timeout)
            map_patches = ClusterMap(client)
        with threadpool_limits(limits=args.threads):
            results = api.segment_many(mesh, None, args.k, map_patches=map_patches, **params)
    except MultinmfError as err:  # every message names the input file
        if str(args.input) in str(err) or (args.scheduler and str(err).startswith(args.scheduler)):
            raise
        raise type(err)(f"{args.input}: {err}") from None
    finally:
        if client is not None:
            client.close()
    run_info = {"input": str(args.input), "input_sha256": _sha256(args.input),
                "threads": args.threads, "max_faces": max_faces}
    with staged_outputs():  # every output file appears, or none does
        for result, outputs in zip(results, output_sets):
            write_outputs(outputs, mesh, result, run_info, load_seconds, args.up)
            log(f"k={result.n_segments}: {result.n_regions} regions -> {outputs.ply}")
            if "fewer_regions" in result.info:
                log(f"warning: k={result.n_segments} gave fewer regions: {result.info['fewer_regions']}")
        if args.html is not None:
            write_viewer(args.html, mesh, [(f"k = {result.n_segments}", result.labels) for result in results])
            log(f"explore -> {args.html}")
    log(f"done in {time.perf_counter() - start:.2f} s")
    return 0


def _sha256(path: Path) -> str:
    """Hex SHA-256 of a file, recorded in the JSON summary so a result can be matched to its input."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()
