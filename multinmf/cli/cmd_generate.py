"""``multinmf generate``: write a synthetic mesh with its ground-truth parts."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ..datasets import DEFAULT_FACES, SHAPES
from .options import positive_int


def add_parser(commands: Any) -> argparse.ArgumentParser:
    gen = commands.add_parser("generate", help="write a synthetic mesh with its ground-truth parts")
    gen.add_argument("shape", choices=list(SHAPES))
    gen.add_argument("--faces", type=positive_int, default=DEFAULT_FACES,
                     help=f"face count (default {DEFAULT_FACES})")
    gen.add_argument("-o", "--output", type=Path, required=True,
                     help="mesh to write, without labels, in the format of its extension (.off, .ply, .obj, "
                          ".vtp, .vtk, .glb)")
    gen.add_argument("--seg", type=Path, help="write the true part of every face (.seg)")
    return gen


def run(args: argparse.Namespace) -> int:
    from ..datasets import make
    from ..fileio import check_output_paths
    from ..formats import check_output_format, write_mesh
    from ..formats.seg import write_seg

    check_output_paths([path for path in (args.output, args.seg) if path is not None])
    check_output_format(args.output)
    shape = make(args.shape, n_faces=args.faces)
    write_mesh(args.output, shape.vertices, shape.faces)
    if args.seg is not None:
        write_seg(args.seg, shape.labels)
    print(f"{args.output}: {args.shape} with {len(shape.faces)} faces, {shape.n_parts} parts", file=sys.stderr)
    return 0
