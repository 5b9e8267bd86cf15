"""``multinmf batch``: segment every mesh of directories, files or globs, one Dask task per mesh."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..mesh import BYTES_PER_FACE
from .options import (add_pipeline_options, add_scheduler_arguments, cluster_security, k_values, pipeline_params,
                      positive_int)


def add_parser(commands: Any) -> argparse.ArgumentParser:
    batch = commands.add_parser(
        "batch", help="segment every mesh of directories, files or globs (on Dask)",
        description="Segment many meshes, one Dask task per mesh. Outputs go to "
                    "OUT/<path relative to the input root>/<stem>.{ply,seg,json} (<stem>_k4.* ... for "
                    "several k) plus OUT/manifest.json; a rerun skips meshes whose outputs are complete.")
    batch.add_argument("inputs", nargs="+", metavar="INPUT",
                       help="mesh files, directories (searched recursively for off/ply/obj/stl/glb/gltf) or globs")
    batch.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created if missing)")
    batch.add_argument("-k", "--n-segments", dest="k", type=k_values, required=True,
                       help="number of segments, a list such as 4,6,8 (one output set per k), or auto")
    batch.add_argument("--workers", type=positive_int, metavar="N",
                       help="worker processes of the local cluster (default: the CPU count)")
    batch.add_argument("--max-faces", type=positive_int, metavar="N",
                       help="refuse meshes with more faces, as segment does (default: --max-memory / "
                            f"{BYTES_PER_FACE} bytes); each refused mesh is a failed one")
    add_scheduler_arguments(batch, "use an existing Dask scheduler, e.g. tcp://host:8786 or tls://host:8786")
    add_pipeline_options(batch)
    return batch


def run(args: argparse.Namespace) -> int:
    """Run ``multinmf batch``: 0 when every mesh is done, 1 when any failed."""
    from ..batch import run_batch

    params = pipeline_params(args)
    del params["progress"]  # the batch shows one bar over the meshes
    security = cluster_security(args)
    return run_batch(args.inputs, args.out, args.k, params, workers=args.workers, scheduler=args.scheduler,
                     security=security, quiet=args.quiet, max_faces=args.max_faces,
                     connect_timeout=args.connect_timeout)
