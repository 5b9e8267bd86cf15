"""Does boundary refinement help on the Princeton Segmentation Benchmark?

For every model, k is the most common segment count among its human segmentations (ties ->
smaller). The default multiresolution pipeline is run three times per model:

* ``plain``      -- ``refine=False``: proxy labels carried to the full mesh by nearest proxy face;
* ``graphcut``   -- ``refine=True`` (the default): graph cut in a band around the projected cuts;
* ``patch_nmf``  -- ``refine=True, patch_nmf=True``: patch-local NMF in the band, then the cut.

Each segmentation is scored against every human segmentation of its model (mean over humans),
then averaged over the models of a category and over all models. Writes
``<out>/refinement.md`` and the per-model numbers to ``<out>/refinement.tsv``.

Usage::

    .venv/bin/python experiments/refinement.py              # all 57 models, ~15-20 min
    .venv/bin/python experiments/refinement.py --models 1,341
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from multinmf import segment  # noqa: E402
from multinmf.formats import load_mesh  # noqa: E402
from multinmf.params import DEFAULTS  # noqa: E402

#: Overrides of the default pipeline (whose ``refine`` is on, ``patch_nmf`` off).
VARIANTS = {
    "plain": dict(refine=False),
    "graphcut": dict(),
    "patch_nmf": dict(patch_nmf=True),
}
LABELS = {
    "plain": "plain projection",
    "graphcut": "graph cut (default)",
    "patch_nmf": "patch NMF + graph cut",
}


def run_model(model: common.Model) -> dict:
    mesh = load_mesh(model.mesh_path)
    humans = common.human_labels(model, mesh, strict=False)
    k = common.mode_k(common.segment_counts(humans))
    row = {"id": model.id, "category": model.category, "faces": mesh.n_source_faces, "k": k,
           "humans": len(humans)}
    for name, options in VARIANTS.items():
        clock = common.Stopwatch()
        result = segment(mesh, None, k, **options)
        seconds, cpu = clock(), clock.cpu()
        scores = common.score_against_humans(mesh, humans, result.labels)
        row[f"{name}_cd"] = scores["cd"]
        row[f"{name}_ri"] = scores["ri"]
        row[f"{name}_regions"] = result.n_regions
        row[f"{name}_s"] = seconds
        row[f"{name}_cpu"] = cpu
    return row


def mean(rows: list[dict], key: str) -> float:
    return common.nanmean(r[key] for r in rows)


def report(rows: list[dict], elapsed: float, snapshot: "common.CodeSnapshot | None" = None,
           resumed: int = 0) -> str:
    names = list(VARIANTS)
    header = ["category", "models"]
    for name in names:
        header += [f"CD {name}", f"RI err {name}"]
    categories = list(dict.fromkeys(r["category"] for r in rows))
    table = []
    for cat in categories:
        group = [r for r in rows if r["category"] == cat]
        line = [cat, len(group)]
        for name in names:
            line += [mean(group, f"{name}_cd"), mean(group, f"{name}_ri")]
        table.append(line)
    overall = ["**all**", len(rows)]
    for name in names:
        overall += [mean(rows, f"{name}_cd"), mean(rows, f"{name}_ri")]
    table.append(overall)

    summary_rows = []
    for name in names:
        summary_rows.append([LABELS[name], mean(rows, f"{name}_cd"), mean(rows, f"{name}_ri"),
                             sum(r[f"{name}_s"] for r in rows), mean(rows, f"{name}_s"),
                             mean(rows, f"{name}_cpu"),
                             sum(r[f"{name}_ri"] < r["plain_ri"] - 1e-12 for r in rows) if name != "plain" else None,
                             sum(r[f"{name}_ri"] > r["plain_ri"] + 1e-12 for r in rows) if name != "plain" else None])

    per_model = []
    for r in rows:
        line = [r["id"], r["category"], r["faces"], r["k"], r["humans"]]
        for name in names:
            line += [r[f"{name}_cd"], r[f"{name}_ri"], r[f"{name}_s"]]
        per_model.append(line)
    per_header = ["model", "category", "faces", "k", "humans"]
    for name in names:
        per_header += [f"CD {name}", f"RI err {name}", f"s {name}"]

    plain_ri, gc_ri, pn_ri = (mean(rows, f"{n}_ri") for n in names)
    plain_cd, gc_cd, pn_cd = (mean(rows, f"{n}_cd") for n in names)
    text = [
        "# Boundary refinement on the Princeton Segmentation Benchmark\n",
        common.provenance(snapshot),
        f"Wall time of the run: {elapsed / 60:.1f} min (BLAS limited to 1 thread); "
        f"sum over models and variants of `segment()` time: "
        f"{sum(r[f'{n}_s'] for r in rows for n in names) / 60:.1f} min wall, "
        f"{sum(r[f'{n}_cpu'] for r in rows for n in names) / 60:.1f} min CPU."
        + (f" {resumed} of {len(rows)} models were taken from the checkpoint of an interrupted "
           "run of the same code and settings (`--resume`); the wall time covers only the rest."
           if resumed else "") + "\n",
        "## Setup\n",
        f"{len(rows)} models. k = the most common segment count among each model's human "
        "segmentations (ties -> smaller). Default multiresolution parameters (proxy of about "
        f"{DEFAULTS['proxy_faces']} faces), seed {DEFAULTS['random_state']}; three variants, each a "
        "complete run of the pipeline:\n",
        "* **plain** — `refine=False`: every face takes the label of its nearest proxy face;",
        "* **graphcut** — `refine=True` (default): graph cut in a band around the projected cuts;",
        "* **patch_nmf** — `refine=True, patch_nmf=True`: patch-local NMF memberships in the band, "
        "then the graph cut.\n",
        "Scores: `multinmf.metrics.compare(V, F, ours, human)` against every human segmentation, "
        "averaged over the humans of a model, then over models (equal weight per model). "
        "CD = cut discrepancy, RI err = Rand index error (1 − RI); lower is better for both.\n",
        "## Overall\n",
        common.markdown_table(
            ["variant", "CD", "RI err", "total s", "s / model", "CPU s / model", "models RI better than plain",
             "models RI worse than plain"], summary_rows, digits=[0, 4, 4, 1, 2, 2, 0, 0]),
        f"Graph cut vs plain: ΔCD = {gc_cd - plain_cd:+.4f}, ΔRI err = {gc_ri - plain_ri:+.4f}. "
        f"Patch NMF vs plain: ΔCD = {pn_cd - plain_cd:+.4f}, ΔRI err = {pn_ri - plain_ri:+.4f}. "
        "(Negative = better than plain.) Seconds are the wall time of `segment()` per model "
        "(CPU s: this process's CPU time, robust to other jobs on the shared 2-core machine), "
        "excluding scoring; every variant recomputes the proxy distances and the NMF, so the "
        "difference between variants is the cost of the refinement.\n",
        "## Per category\n",
        "Mean over the category's models.\n",
        common.markdown_table(header, table, digits=4),
        "## Per model\n",
        common.markdown_table(per_header, per_model, digits=[0] * 5 + [3, 3, 1] * 3),
    ]
    return "\n".join(text)


def write_tsv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]), delimiter="\t")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", help="comma-separated model ids (default: all of models.tsv)")
    parser.add_argument("--out", type=Path, default=common.RESULTS, help="results directory")
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1)")
    parser.add_argument("--resume", action="store_true",
                        help="reuse the models of an interrupted run (same code and settings) "
                        "from <out>/refinement.partial.jsonl")
    args = parser.parse_args(argv)

    models = common.load_models(common.parse_ids(args.models))
    common.limit_threads(args.threads)
    snapshot = common.CodeSnapshot.take()
    checkpoint = common.Checkpoint(args.out / "refinement.partial.jsonl", snapshot.fingerprint,
                                   key=f"seed={DEFAULTS['random_state']};variants={sorted(VARIANTS.items())}")
    done = checkpoint.load() if args.resume else {}
    if not args.resume:
        checkpoint.reset()
    clock = common.Stopwatch()
    rows, resumed = [], 0
    for i, model in enumerate(models, 1):
        if model.id in done:
            row, resumed = done[model.id], resumed + 1
            common.log(f"[{i}/{len(models)}] model {model.id}: from checkpoint")
        else:
            row = run_model(model)
            checkpoint.add(row)
        rows.append(row)
        common.log(f"[{i}/{len(models)}] model {model.id} ({model.category}, {row['faces']} faces, "
                   f"k={row['k']}): RI err plain {row['plain_ri']:.3f} graphcut {row['graphcut_ri']:.3f} "
                   f"patch {row['patch_nmf_ri']:.3f}; "
                   f"{row['plain_s'] + row['graphcut_s'] + row['patch_nmf_s']:.1f} s; "
                   f"elapsed {clock() / 60:.1f} min")
    write_tsv(args.out / "refinement.tsv", rows)
    common.write_markdown(args.out / "refinement.md", report(rows, clock(), snapshot, resumed))
    checkpoint.remove()
    return 0


if __name__ == "__main__":
    sys.exit(main())
