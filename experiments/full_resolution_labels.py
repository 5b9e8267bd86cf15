"""Full-resolution labels of the synthetic shapes and of PSB model 42 at 5,000 faces, saved for a
bit-for-bit comparison between two versions of the code (issue 17: full resolution keeps its labels).

The cases: ``starfish``, ``table`` and ``hand`` at 1500, 3000 and 5000 faces, each at k = 3, 5,
its part count and 8, and PSB 42 decimated to 5,000 faces (the ``psb42full`` mesh of
``bench_scaling.py``) at k = 4, 6 and 8; every case with the default options at
``--resolution full`` (the adaptive choice between the two affinities, whose pick is saved too).
The version that runs is the one ``multinmf`` imports (``PYTHONPATH``).

Usage::

    PYTHONPATH=OLD python experiments/full_resolution_labels.py --out old.npz
    PYTHONPATH=NEW python experiments/full_resolution_labels.py --out new.npz
    python experiments/full_resolution_labels.py --compare old.npz new.npz
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

SHAPES = ("starfish", "table", "hand")
FACES = (1500, 3000, 5000)
PSB42_KS = (4, 6, 8)


def labels_of_cases() -> dict[str, np.ndarray]:
    """``{case: labels}`` and ``{case_affinity: chosen kind}`` of every case."""
    from bench_scaling import decimated_model

    from multinmf import SegmentationSolver, datasets

    found = {}
    for name in SHAPES:
        for n_faces in FACES:
            shape = datasets.make(name, n_faces)
            solver = SegmentationSolver(shape.vertices, shape.faces, resolution="full")
            for k in (3, 5, shape.n_parts, 8):
                result = solver.segment(k)
                found[f"{name}_{n_faces}_k{k}"] = result.labels
                found[f"{name}_{n_faces}_k{k}_affinity"] = np.array(result.info["chosen_affinity"])
    with tempfile.TemporaryDirectory() as folder:
        solver = SegmentationSolver(decimated_model(common.require_psb(), "42", 5000, Path(folder)),
                                    resolution="full")
        for k in PSB42_KS:
            found[f"psb42_5000_k{k}"] = solver.segment(k).labels
    return found


def differing(old: Path, new: Path) -> list[str]:
    """The cases whose saved arrays differ between the two files (or are in one only)."""
    a, b = np.load(old), np.load(new)
    return sorted(set(a.files) ^ set(b.files)) + [key for key in a.files if key in b.files
                                                   and not np.array_equal(a[key], b[key])]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--out", type=Path, help="save the labels of this version here (.npz)")
    group.add_argument("--compare", type=Path, nargs=2, metavar=("OLD", "NEW"))
    args = parser.parse_args()
    if args.out:
        found = labels_of_cases()
        np.savez(args.out, **found)
        common.log(f"{len(found)} arrays saved to {args.out}")
        return
    bad = differing(*args.compare)
    print(f"{len(np.load(args.compare[0]).files)} arrays; differing: {', '.join(bad) if bad else 'none'}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
