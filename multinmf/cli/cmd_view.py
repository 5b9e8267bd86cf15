"""``multinmf view``: a self-contained HTML page to look at segmentations of a mesh in a browser."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MultinmfError
from .options import check_page_path


def add_parser(commands: Any) -> argparse.ArgumentParser:
    view = commands.add_parser("view", help="write an HTML page showing a mesh's segmentations (works offline)")
    view.add_argument("mesh", type=Path, help="mesh file (OFF, PLY, OBJ, STL, GLB)")
    view.add_argument("segs", nargs="*", type=Path, metavar="SEG",
                      help="segmentations (.seg, one label per face), one page slider position each; "
                           "default: the face labels of a PLY written by 'multinmf segment'")
    view.add_argument("-o", "--output", type=Path, required=True, help="the HTML page to write")
    view.add_argument("--title", help="page title (default: the mesh's file name)")
    view.add_argument("--quiet", action="store_true", help="no messages on stderr")
    return view


def run(args: argparse.Namespace) -> int:
    from ..fileio import check_output_paths
    from ..formats import load_mesh
    from ..viewer import write_viewer

    check_page_path(args.output)
    check_output_paths([args.output], args.mesh)
    mesh = load_mesh(args.mesh)
    labelings = [_seg_labeling(path, mesh) for path in args.segs] or [_ply_labeling(args.mesh)]
    write_viewer(args.output, mesh, labelings, title=args.title)
    if not args.quiet:
        print(f"wrote {args.output} ({args.output.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
    return 0


def _seg_labeling(path: Path, mesh: Any) -> tuple[str, np.ndarray]:
    """``("k = <regions> (<file name>)", labels)`` of a ``.seg`` file, checked against the mesh."""
    from ..formats.seg import read_seg_of

    labels = read_seg_of(path, mesh)
    return f"k = {len(np.unique(labels))} ({path.name})", labels


def _ply_labeling(path: Path) -> tuple[str, np.ndarray]:
    """``("k = <regions>", labels)`` from the ``label`` of each face of a PLY file."""
    from ..formats.ply import read_face_labels

    labels = read_face_labels(path) if path.suffix.lower() == ".ply" else None
    if labels is None:
        raise MultinmfError(f"{path}: no face labels in the mesh file; give .seg files, "
                            "or a PLY written by 'multinmf segment'")
    return f"k = {len(np.unique(labels))}", labels
