"""Experiment 2: the sparsity sweep — benchmark scores and label consistency across seeds vs λ.

For every model: the shared proxy and affinity (``common.prepare``, as in ``nmf_vs_spectral.py``);
k is the most frequent human segment count; sparse NMF with *random* initialisation is run for
λ = 0, 0.1, 1, 10 and 100 times the default λ (``multinmf.nmf.default_regularization``; μ stays at its default)
and for every seed. Reported per λ: the benchmark RI and CD against the humans of that count, the
consistency of the labels across seeds (mean pairwise Rand index between the runs' full-resolution
labels, 1 = identical partitions) and the fraction of near-zero memberships (normalised columns of
H, entries < 1e-3).

Usage::

    python experiments/sparsity.py [--models 1,21] [--seeds 3] [--factors 0,0.1,1,10,100] [--jobs 2]
"""

from __future__ import annotations

import itertools
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (Model, base_parser, categories, failure_row, fmt, header, human_rows,  # noqa: E402
                    limit_threads, log, mean_of, prepare, project, rand_agreement, run_parallel, score,
                    select_models, write_markdown)

from multinmf.nmf import default_regularization  # noqa: E402

FACTORS = (0.0, 0.1, 1.0, 10.0, 100.0)
NEAR_ZERO = 1e-3


@failure_row
def run_model(item: tuple[Model, list[int], list[float], int]) -> dict[str, Any]:
    model, seeds, factors, proxy_faces = item
    prep = prepare(model, proxy_faces)
    k = prep.mode_k
    A, rs = prep.problem.affinity, prep.problem.row_scale
    n = A.shape[0]
    mean_row_sum = float(np.mean(rs * A.sum(axis=1, dtype=np.float64)))
    lam0, mu0 = default_regularization(n, n, k, mean_row_sum=mean_row_sum)
    out: dict[str, Any] = {"id": model.id, "category": model.category, "k": k,
                           "faces": prep.mesh.n_faces, "lambda0": lam0, "mu0": mu0, "sweep": []}
    for factor in factors:
        labels, rows = [], []
        for seed in seeds:
            start = time.process_time()
            seg = prep.solver.segment(k, sparsity=factor * lam0, init="random", random_state=seed)
            full = project(prep, seg.labels)
            seconds = time.process_time() - start
            labels.append(full)
            rows.append({**score(prep, {k: full}, metrics=("ri", "cd"), only_k=k),
                         "near_zero": float(np.mean(seg.memberships < NEAR_ZERO)),
                         "n_iter": seg.n_iter, "seconds": seconds, "regions": int(full.max()) + 1})
        pairs = [rand_agreement(a, b) for a, b in itertools.combinations(labels, 2)]
        out["sweep"].append({"factor": factor,
                             **{key: mean_of(r[key] for r in rows) for key in rows[0]},
                             "consistency": mean_of(pairs)})
        s = out["sweep"][-1]
        log(f"model {model.id} k={k} λ={factor:g}×: RI {fmt(s['ri'])} CD {fmt(s['cd'])} "
            f"consistency {fmt(s['consistency'])} near-zero {fmt(s['near_zero'])}")
    return out


def report(rows: list[dict[str, Any]], human: dict[str, dict], seeds: list[int],
           factors: Sequence[float]) -> list[str]:
    done = [r for r in rows if "error" not in r]
    lines = header("Sparsity sweep: scores and label consistency vs λ", [
        "Per model: the shared proxy + Gaussian affinity, k = the most frequent human segment count, "
        f"sparse NMF (HALS) from a random start for seeds {', '.join(map(str, seeds))}, with "
        "λ = factor × the default λ₀ of `default_regularization` (μ stays at its default, so the "
        "dimensionless strength ρ ∝ √(λμ) grows as √factor). Labels are projected to the full mesh "
        "(nearest proxy face + region post-processing). RI (Rand index *error*) and CD are against "
        "the humans with that many segments, mean over seeds; *consistency* is the mean pairwise "
        "Rand index (agreement, 1 = identical) between the seeds' labels; *near-zero* is the fraction "
        f"of normalised memberships (columns of H summing to 1) below {NEAR_ZERO:g}; seconds are CPU "
        "seconds per run (factorisation + labels + projection)."])
    lines += ["| λ / λ₀ | models | RI | CD | consistency | near-zero | regions | iterations | seconds |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for i, factor in enumerate(factors):
        sweep = [r["sweep"][i] for r in done]
        cells = [mean_of(s[key] for s in sweep) for key in
                 ("ri", "cd", "consistency", "near_zero", "regions", "n_iter", "seconds")]
        lines.append(f"| {factor:g} | {len(sweep)} | " + " | ".join(fmt(c) for c in cells[:4])
                     + f" | {fmt(cells[4], 1)} | {fmt(cells[5], 0)} | {fmt(cells[6], 2)} |")
    if done:
        hm = [human[r["id"]]["ri"] for r in done]
        hc = [human[r["id"]]["cd"] for r in done]
        lines.append(f"| Human | {len(done)} | {fmt(mean_of(hm))} | {fmt(mean_of(hc))} | | | | | |")
        lines += ["", "(The Human row is the leave-one-out score over all of a model's humans.)"]
    lines += ["", "## Consistency per category (mean pairwise Rand index across seeds)", "",
              "| category | " + " | ".join(f"λ = {f:g}×" for f in factors) + " |",
              "|---|" + "---:|" * len(factors)]
    for category in categories(done):
        group = [r for r in done if r["category"] == category]
        lines.append(f"| {category} | " + " | ".join(
            fmt(mean_of(r["sweep"][i]["consistency"] for r in group)) for i in range(len(factors))) + " |")
    lines += ["", "## Per model (RI / consistency / near-zero)", "",
              "| id | category | k | λ₀ | " + " | ".join(f"λ = {f:g}×" for f in factors) + " |",
              "|---:|---|---:|---:|" + "---|" * len(factors)]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['id']} | {r['category']} | failed: {r['error']} |" + " |" * (len(factors) + 1))
            continue
        lines.append(f"| {r['id']} | {r['category']} | {r['k']} | {r['lambda0']:.2e} | " + " | ".join(
            f"{fmt(s['ri'])} / {fmt(s['consistency'])} / {fmt(s['near_zero'])}" for s in r["sweep"]) + " |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser(__doc__.splitlines()[0], seeds=3)
    parser.add_argument("--factors", default=",".join(f"{f:g}" for f in FACTORS),
                        help="λ as multiples of the default λ₀")
    args = parser.parse_args(argv)
    limit_threads(1)
    if args.seeds < 2:
        parser.error("--seeds must be at least 2 (consistency compares seeds)")
    factors = [float(f) for f in args.factors.split(",")]
    models = select_models(args.psb, args.models)
    seeds = list(range(args.seeds))
    log(f"sparsity: {len(models)} models, seeds {seeds}, factors {factors}, {args.jobs} jobs")
    rows = run_parallel(run_model, [(m, seeds, factors, args.proxy_faces) for m in models], args.jobs)
    human = human_rows(models, args.jobs)
    write_markdown(args.out / "sparsity.md", report(rows, human, seeds, factors))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
