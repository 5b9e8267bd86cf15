"""Experiment 1: sparse NMF vs the spectral baseline on the same distances and the same k.

For every model: one proxy (built as by the default pipeline, ``SegmentationSolver(...).proxy``)
and one Gaussian affinity of the proxy (:func:`common.prepare`) are shared by both methods; each
method is run once per distinct human segment count (the benchmark's k protocol), its proxy
labels are projected to the full mesh (``labels[proxy.nearest]``, then the pipeline's region
post-processing at full resolution; no boundary refinement, so that the two methods differ only
in the factorisation), and every human segmentation is compared with the run of its own count.
Scores are averaged over humans, then seeds, then models (per category and overall), beside the
benchmark's Human row (leave-one-out, cached as by ``multinmf evaluate``).

Usage::

    python experiments/nmf_vs_spectral.py [--models 1,21] [--seeds 1] [--jobs 2] [--out DIR]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (HEADERS, Model, base_parser, categories, failure_row, fmt, header,  # noqa: E402
                    human_rows, limit_threads, log, mean_of, mean_scores, prepare, project,
                    run_parallel, score, select_models, write_markdown)

from multinmf.params import DEFAULTS  # noqa: E402

TABLE_METRICS = ("cd", "hd", "ri", "gce", "lce")
METHODS = ("nmf", "spectral")


@failure_row
def run_model(item: tuple[Model, list[int], int]) -> dict[str, Any]:
    """Both methods on one model, every seed, the k protocol; scores and seconds."""
    model, seeds, proxy_faces = item
    prep = prepare(model, proxy_faces)
    out: dict[str, Any] = {"id": model.id, "category": model.category, "faces": prep.mesh.n_faces,
                           "proxy_faces": prep.proxy.mesh.n_faces, "ks": prep.ks,
                           "prep_seconds": prep.seconds}
    for method in METHODS:
        per_seed, seconds = [], []
        for seed in seeds:
            start = time.process_time()
            runs = {k: project(prep, prep.solver.segment(k, method=method, random_state=seed).labels)
                    for k in prep.ks}
            seconds.append(time.process_time() - start)
            per_seed.append(score(prep, runs))
        out[method] = mean_scores(per_seed)
        out[f"{method}_seconds"] = float(np.mean(seconds))
    log(f"model {model.id} ({model.category}, {prep.mesh.n_faces} faces, k {prep.ks}): "
        f"RI nmf {fmt(out['nmf']['ri'])} spectral {fmt(out['spectral']['ri'])}")
    return out


def report(rows: list[dict[str, Any]], human: dict[str, dict], seeds: list[int],
           proxy_faces: int = DEFAULTS["proxy_faces"]) -> list[str]:
    done = [r for r in rows if "error" not in r]
    lines = header("NMF vs spectral on the same distances and the same k", [
        "Each model: one decimated proxy (as the default pipeline, "
        f"{proxy_faces} faces) and one Gaussian affinity shared by both methods; one run per "
        "distinct human segment count (the benchmark's k protocol); proxy labels projected to the "
        "full mesh by nearest proxy face, then the pipeline's region post-processing (no boundary "
        "refinement). Every human segmentation is compared with the run of its own count; scores "
        f"are means over humans, seeds ({', '.join(map(str, seeds))}) and models. All metrics are "
        "errors (lower is better); RI is the Rand index *error*. NMF: default sparsity, "
        f"{DEFAULTS['init'].upper()} init, {DEFAULTS['solver'].upper()}; spectral: Liu & Zhang "
        "(normalised affinity, top-k eigenvectors, k-means). "
        "`seconds` = mean per model of one seed's runs (factorisation + labels + projection over "
        "all k), excluding the shared proxy + affinity (`prep`)."])
    head = "| category | method | models | " + " | ".join(HEADERS[m] for m in TABLE_METRICS) + " | seconds |"
    lines += [head, "|---|---|---:|" + "---:|" * (len(TABLE_METRICS) + 1)]
    groups = [("**all**", done)] + [(c, [r for r in done if r["category"] == c])
                                    for c in categories(done)]
    for name, group in groups:
        if not group:
            continue
        for method in METHODS:
            means = mean_scores([r[method] for r in group])
            sec = mean_of(r[f"{method}_seconds"] for r in group)
            lines.append(f"| {name} | {method} | {len(group)} | "
                         + " | ".join(fmt(means[m]) for m in TABLE_METRICS) + f" | {fmt(sec, 1)} |")
        hm = mean_scores([human[r["id"]] for r in group])
        prep_sec = mean_of(r["prep_seconds"] for r in group)
        lines.append(f"| {name} | Human | {len(group)} | " + " | ".join(fmt(hm[m]) for m in TABLE_METRICS)
                     + f" | prep {fmt(prep_sec, 1)} |")
    if done:
        wins = {m: sum(r["nmf"][m] is not None and r["spectral"][m] is not None
                       and r["nmf"][m] < r["spectral"][m] for r in done) for m in TABLE_METRICS}
        lines += ["", "Models where NMF has the lower error: " + ", ".join(
            f"{HEADERS[m]} {wins[m]}/{len(done)}" for m in TABLE_METRICS) + "."]
    lines += ["", "## Per model", "",
              "| id | category | faces | proxy | k runs | CD nmf | CD spectral | RI nmf | RI spectral "
              "| human RI | s nmf | s spectral | s prep |",
              "|---:|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['id']} | {r['category']} | failed: {r['error']} |" + " |" * 10)
            continue
        lines.append(f"| {r['id']} | {r['category']} | {r['faces']} | {r['proxy_faces']} | "
                     f"{','.join(map(str, r['ks']))} | {fmt(r['nmf']['cd'])} | {fmt(r['spectral']['cd'])} | "
                     f"{fmt(r['nmf']['ri'])} | {fmt(r['spectral']['ri'])} | {fmt(human[r['id']]['ri'])} | "
                     f"{fmt(r['nmf_seconds'], 1)} | {fmt(r['spectral_seconds'], 1)} | {fmt(r['prep_seconds'], 1)} |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser(__doc__.splitlines()[0], seeds=1)
    args = parser.parse_args(argv)
    limit_threads(1)
    models = select_models(args.psb, args.models)
    seeds = list(range(args.seeds))
    log(f"nmf_vs_spectral: {len(models)} models, seeds {seeds}, {args.jobs} jobs")
    rows = run_parallel(run_model, [(m, seeds, args.proxy_faces) for m in models], args.jobs)
    human = human_rows(models, args.jobs)
    write_markdown(args.out / "nmf_vs_spectral.md", report(rows, human, seeds, args.proxy_faces))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
