"""Per-stage seconds of the full-resolution method (the paper's Table 1), hals vs anls.

For synthetic starfish meshes of about 2k, 5k and 10k faces: dual graph + local distances,
all-pairs geodesic distances, affinity, and NMF with each solver on the same matrix (the NMF stage
includes the argmax labels and their clean-up).
Each size is run ``--repeats`` times; the table shows medians (the machine is shared and noisy).

    python experiments/timing_table.py [--sizes 2000,5000,10000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from multinmf import SegmentationSolver, datasets  # noqa: E402
from multinmf.metrics import compare  # noqa: E402


def time_once(shape) -> dict[str, float]:
    """Seconds per stage of one full-resolution run, plus the anls NMF on the same matrix."""
    segmenter = SegmentationSolver(shape.vertices, shape.faces, resolution="full", affinity="gaussian")
    row = dict(segmenter.problems[0].timings)
    for solver in ("hals", "anls"):
        start = time.perf_counter()
        result = segmenter.segment(shape.n_parts, solver=solver)
        row[f"{solver}_total"] = time.perf_counter() - start
        row[f"{solver}_nmf"] = result.timings["nmf"]
        row[f"{solver}_iter"] = result.n_iter
        row[f"{solver}_objective"] = float(result.objective[-1])
        row[f"{solver}_ri"] = compare(shape.vertices, shape.faces, result.labels, shape.labels)["ri"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="2000,5000,10000")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=common.RESULTS / "timing.md")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    rows = []
    for n in sizes:
        shape = datasets.make("starfish", n)
        runs = []
        for repeat in range(args.repeats):
            runs.append(time_once(shape))
            print(f"{n} faces, run {repeat + 1}: {runs[-1]}", file=sys.stderr)
        rows.append((len(shape.faces), {key: statistics.median(run[key] for run in runs) for key in runs[0]}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(render(rows, args))
    print(args.out.read_text())
    return 0


def render(rows, args) -> str:
    lines = [
        "# Full-resolution timing (seconds, median of %d runs)" % args.repeats,
        "",
        f"Made by `python experiments/timing_table.py --sizes {args.sizes} --repeats {args.repeats}` "
        f"on {datetime.date.today()} (2-core shared machine, default parameters, synthetic starfish, k = 6).",
        "",
        "| faces | graph + local distances | geodesic distances | affinity | NMF + labels hals (iter) | "
        "**total hals** | NMF anls (iter) | total anls | objective hals / anls | RI error hals / anls |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for faces, r in rows:
        prep = r["graph"] + r["distances"] + r["affinity"]
        lines.append(
            f"| {faces} | {r['graph']:.2f} | {r['distances']:.2f} | {r['affinity']:.2f} | "
            f"{r['hals_nmf']:.2f} ({r['hals_iter']:.0f}) | "
            f"**{prep + r['hals_total']:.2f}** | {r['anls_nmf']:.2f} ({r['anls_iter']:.0f}) | "
            f"{prep + r['anls_total']:.2f} | {r['hals_objective']:.5f} / {r['anls_objective']:.5f} | "
            f"{r['hals_ri']:.3f} / {r['anls_ri']:.3f} |"
        )
    lines += ["", "The paper's Matlab implementation took 53 s at 5k faces, 40 s of it in NMF.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
