"""``multinmf render``: a PNG of a mesh from several sides, coloured by a segmentation if given."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from ..errors import MultinmfError, ParameterError
from .options import add_up_option, check_picture_path, positive_int


def add_parser(commands: Any) -> argparse.ArgumentParser:
    from ..render import MAX_WIDTH, MIN_WIDTH

    ren = commands.add_parser("render", help="draw a mesh (and its segmentation) from four sides into a PNG")
    ren.add_argument("mesh", type=Path, help="mesh file (OFF, PLY, OBJ, STL, GLB)")
    ren.add_argument("seg", type=Path, nargs="?", help="labels, one per face of the mesh (.seg); "
                                                      "one colour per region")
    ren.add_argument("-o", "--output", type=Path, required=True, help="PNG to write")
    add_up_option(ren)
    ren.add_argument("--caption", help="caption text (default: file name, region count and face count; "
                                       "'' for none)")
    ren.add_argument("--width", type=positive_int, default=1600,
                     help=f"picture width in pixels, {MIN_WIDTH} to {MAX_WIDTH} (default: 1600)")
    ren.add_argument("--max-faces", type=positive_int,
                     help="refuse meshes with more faces, checked from the file header "
                          "(default: what segment's default --max-memory allows)")
    ren.add_argument("--quiet", action="store_true", help="no messages on stderr")
    return ren


def run(args: argparse.Namespace) -> int:
    from ..fileio import check_output_paths
    from ..formats import load_mesh
    from ..formats.seg import read_seg
    from ..mesh import face_limit
    from ..params import DEFAULTS
    from ..render import MAX_WIDTH, MIN_WIDTH, render_png, triangle_labels

    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    check_picture_path(args.output)
    if not MIN_WIDTH <= args.width <= MAX_WIDTH:
        raise ParameterError(f"--width must be from {MIN_WIDTH} to {MAX_WIDTH} pixels, got {args.width}")
    check_output_paths([args.output], args.mesh)
    if args.seg is not None:
        check_output_paths([args.output], args.seg)
    start = time.perf_counter()
    mesh = load_mesh(args.mesh, max_faces=face_limit(DEFAULTS["max_memory"], args.max_faces))
    labels = None if args.seg is None else read_seg(args.seg)
    if labels is not None:
        try:
            triangle_labels(mesh, labels)
        except MultinmfError as err:  # name the segmentation, not the mesh
            raise MultinmfError(f"{args.seg}: {str(err).removeprefix(f'{mesh.name}: ')} (mesh {args.mesh})") from None
    render_png(args.output, mesh, labels, up=args.up, caption=args.caption, width=args.width)
    log(f"{args.mesh}: {mesh.n_source_faces} faces -> {args.output} in {time.perf_counter() - start:.2f} s")
    return 0
