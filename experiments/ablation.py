"""Ablation of the quality levers: one change at a time against the default pipeline.

Every variant is the default pipeline (``multinmf.segment_many`` with default parameters,
multires) with one parameter changed, scored with the benchmark protocol of ``multinmf evaluate``
(``multinmf.evaluate.evaluate_model``: one run per distinct human segment count, every human
segmentation compared with the run of its own count). The spectral baseline is run through the
same proxy, projection and refinement. Models: the first of each category (19) by default, so a
run stays near 20 minutes on 2 cores; the final numbers of the chosen defaults come from
``make evaluate`` on all 57 models.

Usage::

    python experiments/ablation.py [--models 1,21,...] [--variants default,n_init=3] [--jobs 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from multinmf.evaluate import discover, evaluate_model, mean_scores, segmenter  # noqa: E402
from multinmf.params import DEFAULTS  # noqa: E402

#: name -> (what changes, parameters given to the pipeline)
VARIANTS: dict[str, tuple[str, dict]] = {
    "default": (f"the default pipeline ({DEFAULTS['affinity']} affinity)", {}),
    "gaussian": ("one Gaussian width σ = ½ mean distance only (no adaptive choice)", {"affinity": "gaussian"}),
    "local": ("a Gaussian width per face only, σ_i = ½ mean distance from face i", {"affinity": "local"}),
    "reciprocal": ("reciprocal affinity 1/d (the paper's) instead of Gaussian", {"affinity": "reciprocal"}),
    "delta=0.1": (f"geodesic weight δ {DEFAULTS['delta']:g} → 0.1", {"delta": 0.1}),
    "cosine": ("the paper's angular term 1 − cos θ instead of the dihedral angle θ", {"angular": "cosine"}),
    "eta=1": (f"no concavity weighting: convex weight η {DEFAULTS['eta']:g} → 1", {"eta": 1.0}),
    "area": ("area-weighted affinity a_i K_ij a_j", {"area_weighted": True}),
    "sparsity=0": ("no L1 sparsity on H (λ = 0)", {"sparsity": 0.0}),
    "init=kmeans": ("k-means++ seeded k-means initialisation", {"init": "kmeans"}),
    "n_init=3": (f"3 NMF runs ({DEFAULTS['init'].upper()} + 2 random), lowest objective kept", {"n_init": 3}),
    "no-refine": ("plain projection, no graph cut", {"refine": False}),
    "patch-nmf": ("patch-local NMF before the graph cut", {"patch_nmf": True}),
    "smoothing=3": (f"graph-cut λ {DEFAULTS['smoothing']:g} → 3", {"smoothing": 3.0}),
    "proxy=5000": (f"proxy of 5000 faces (default {DEFAULTS['proxy_faces']})", {"proxy_faces": 5000}),
    "spectral": (f"spectral clustering instead of NMF (same {DEFAULTS['affinity']} affinity, proxy and "
                 "refinement)", {"method": "spectral"}),
}


def run_one(task: tuple[str, str, Path]) -> dict:
    """Score one variant on one model (runs in a worker process, BLAS on one thread)."""
    variant, model_id, psb = task
    with common.limit_threads(1):
        [model] = discover(psb, [model_id])
        row = evaluate_model(model, segmenter("protocol", **VARIANTS[variant][1]))
    return {"variant": variant, **row}


def report(rows: list[dict], names: list[str], models: list[str], human: dict, snapshot, wall: float,
           jobs: int) -> str:
    base = {r["id"]: r for r in rows if r["variant"] == "default"}
    table = []
    for name in names:
        group = [r for r in rows if r["variant"] == name]
        means = mean_scores(group)
        better = worse = None
        if base and name != "default":
            delta = [r["ri"] - base[r["id"]]["ri"] for r in group if r["id"] in base]
            better, worse = sum(d < -1e-4 for d in delta), sum(d > 1e-4 for d in delta)
        table.append([name, VARIANTS[name][0], means["ri"], means["cd"], means["gce"],
                      float(np.mean([r["seconds"] for r in group])), better, worse])
    human_means = mean_scores([human[m] for m in models])
    table.append(["Human", "human segmentations against each other (leave-one-out)", human_means["ri"],
                  human_means["cd"], human_means["gce"], None, None, None])
    return "\n".join([
        "# Ablation of the quality levers",
        "",
        common.provenance(snapshot),
        f"{len(models)} models (the first of each category: {', '.join(models)}); benchmark k protocol; "
        f"seed {DEFAULTS['random_state']}; one change per row against the default pipeline "
        f"({DEFAULTS['resolution']}). Wall time of the run "
        f"{wall / 60:.1f} min. Seconds: mean `segment_many` wall time per model (all its k), BLAS "
        f"on one thread, {jobs} model(s) at a time on the 2-core machine.",
        "",
        common.markdown_table(["variant", "change", "RI err", "CD", "GCE", "s / model",
                               "models RI better", "models RI worse"], table,
                              digits=[0, 0, 4, 4, 4, 2, 0, 0]),
        "Lower is better for every score. *better / worse*: models whose RI error moved by more than "
        "1e-4 against the default.",
        "",
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", help="comma-separated model ids (default: first of each category)")
    parser.add_argument("--variants", help=f"comma-separated variants (default all: {', '.join(VARIANTS)})")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--out", type=Path, default=common.RESULTS / "ablation.md")
    args = parser.parse_args(argv)

    psb = common.require_psb()
    models = common.parse_ids(args.models) or [m.id for m in common.first_of_each_category(psb)]
    names = args.variants.split(",") if args.variants else list(VARIANTS)
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants: {', '.join(unknown)}")
    snapshot = common.CodeSnapshot.take()
    clock = common.Stopwatch()
    tasks = [(name, model, psb) for name in names for model in models]
    rows = []
    for i, row in enumerate(common.iter_parallel(run_one, tasks, args.jobs), 1):
        rows.append(row)
        common.log(f"[{i}/{len(tasks)}] {row['variant']} model {row['id']}: RI {common.fmt(row['ri'])} "
                   f"CD {common.fmt(row['cd'])} ({row['seconds']:.1f} s)")
    human = common.human_rows(common.load_models(models, psb))
    common.write_markdown(args.out, report(rows, names, models, human, snapshot, clock(), args.jobs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
