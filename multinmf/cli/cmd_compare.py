"""``multinmf compare``: the benchmark metrics of two segmentations of one mesh."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_parser(commands: Any) -> argparse.ArgumentParser:
    cmp_ = commands.add_parser("compare", help="benchmark metrics of two segmentations of a mesh")
    cmp_.add_argument("mesh", type=Path)
    cmp_.add_argument("seg_a", type=Path, help="evaluated segmentation (.seg)")
    cmp_.add_argument("seg_b", type=Path, help="reference segmentation (.seg)")
    cmp_.add_argument("--json", help="also write the metrics as JSON ('-' for stdout only)")
    return cmp_


def run(args: argparse.Namespace) -> int:
    from ..fileio import check_output_paths
    from ..formats import load_mesh
    from ..formats.seg import read_seg_of
    from ..metrics import compare
    from ..outputs import write_json

    if args.json not in (None, "-"):
        check_output_paths([args.json], args.mesh)
    mesh = load_mesh(args.mesh)
    labels_a, labels_b = read_seg_of(args.seg_a, mesh), read_seg_of(args.seg_b, mesh)
    if mesh.n_source_faces != mesh.n_faces:
        labels_a, labels_b = labels_a[mesh.face_origin], labels_b[mesh.face_origin]
    scores = compare(mesh.vertices, mesh.faces, labels_a, labels_b)
    if args.json != "-":
        for name, value in scores.items():
            print(f"{name:10s} {'undefined' if value is None else f'{value:.6f}'}")
    if args.json is not None:
        write_json(args.json, scores)
    return 0
