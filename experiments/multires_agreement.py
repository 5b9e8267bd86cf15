"""Does the multiresolution pipeline reproduce the full-resolution method?

On the PSB models small enough for the dense full-resolution method, k is the most common segment
count among the model's human segmentations (ties -> smaller), and the mesh is segmented with
``resolution="full"`` and ``resolution="multires"`` (default parameters otherwise).
Reported per model: the Rand index between the two label sets, each one's benchmark Rand index
error against the humans, and the seconds. Writes ``<out>/multires_agreement.md``
(``multires_agreement_<affinity>.md`` with ``--affinity``, to study one affinity kind).

Targets (checked and stated in the output): mean agreement >= 0.95, and the multires benchmark
RI error no worse than the full-resolution one by more than 0.01.

Usage::

    .venv/bin/python experiments/multires_agreement.py
    .venv/bin/python experiments/multires_agreement.py --models 341,243
    .venv/bin/python experiments/multires_agreement.py --affinity local --no-control
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from multinmf import segment  # noqa: E402
from multinmf.affinity import AFFINITIES  # noqa: E402
from multinmf.formats import load_mesh  # noqa: E402
from multinmf.metrics import compare  # noqa: E402
from multinmf.params import DEFAULTS  # noqa: E402

DEFAULT_MODELS = ("341", "243", "43", "241", "203", "42")
AGREEMENT_TARGET = 0.95
RI_TOLERANCE = 0.01


def run_model(model: common.Model, control: bool = True, affinity: str = DEFAULTS["affinity"]) -> dict:
    mesh = load_mesh(model.mesh_path)
    humans = common.human_labels(model, mesh, strict=False)
    k = common.mode_k(common.segment_counts(humans))
    row = {"id": model.id, "category": model.category, "faces": mesh.n_source_faces, "k": k,
           "humans": len(humans)}
    labels = {}
    for resolution in ("full", "multires"):
        clock = common.Stopwatch()
        result = segment(mesh, None, k, resolution=resolution, affinity=affinity)
        row[f"{resolution}_s"], row[f"{resolution}_cpu"] = clock(), clock.cpu()
        labels[resolution] = result.labels
        row[f"{resolution}_regions"] = result.n_regions
        scores = common.score_against_humans(mesh, humans, result.labels)
        row[f"{resolution}_ri"] = scores["ri"]
        row[f"{resolution}_cd"] = scores["cd"]
    row["agreement"] = 1.0 - compare(mesh.vertices, mesh.faces, labels["multires"], labels["full"])["ri"]
    row["control_agreement"] = row["control_ri"] = float("nan")
    if control:
        # Control: the multires pipeline with a proxy as large as the mesh (no decimation).
        # It isolates the effect of decimation from the rest of the pipeline (projection,
        # refinement, clean-up), which should then reproduce the full-resolution labels.
        result = segment(mesh, None, k, resolution="multires", proxy_faces=mesh.n_faces, affinity=affinity)
        row["control_agreement"] = 1.0 - compare(mesh.vertices, mesh.faces, result.labels,
                                                 labels["full"])["ri"]
        row["control_ri"] = common.score_against_humans(mesh, humans, result.labels)["ri"]
    return row


def report(rows: list[dict], elapsed: float, snapshot: "common.CodeSnapshot | None" = None,
           affinity: str = DEFAULTS["affinity"]) -> str:
    header = ["model", "category", "faces", "k", "regions full", "regions multires",
              "agreement (RI)", "RI err full", "RI err multires", "CD full", "CD multires",
              "s full", "s multires", "CPU s full", "CPU s multires",
              "control agreement", "control RI err"]
    keys = ["agreement", "full_ri", "multires_ri", "full_cd", "multires_cd", "full_s",
            "multires_s", "full_cpu", "multires_cpu", "control_agreement", "control_ri"]
    table = [[r["id"], r["category"], r["faces"], r["k"], r["full_regions"], r["multires_regions"],
              *(r[key] for key in keys)] for r in rows]
    means = {key: common.nanmean([r[key] for r in rows]) for key in keys}
    table.append(["**mean**", "", int(round(np.mean([r["faces"] for r in rows]))), "", "", "",
                  *(means[key] for key in keys)])

    agreement_ok = means["agreement"] >= AGREEMENT_TARGET
    delta = means["multires_ri"] - means["full_ri"]
    ri_ok = delta <= RI_TOLERANCE
    worst = min(rows, key=lambda r: r["agreement"])
    verdict = [
        f"* Mean agreement (Rand index between the multires and full label sets): "
        f"**{means['agreement']:.3f}** — target ≥ {AGREEMENT_TARGET:.2f}: "
        f"**{'met' if agreement_ok else 'NOT met'}**. Lowest: model {worst['id']} "
        f"({worst['category']}) at {worst['agreement']:.3f}; "
        f"{sum(r['agreement'] >= AGREEMENT_TARGET for r in rows)} of {len(rows)} models reach "
        f"{AGREEMENT_TARGET:.2f} individually.",
        f"* Mean benchmark RI error: full {means['full_ri']:.4f}, multires {means['multires_ri']:.4f} "
        f"(multires − full = {delta:+.4f}) — target ≤ +{RI_TOLERANCE:.2f}: "
        f"**{'met' if ri_ok else 'NOT met'}**.",
        f"* Mean seconds per model: full {means['full_s']:.1f} s, multires {means['multires_s']:.1f} s "
        f"(CPU {means['full_cpu']:.1f} s vs {means['multires_cpu']:.1f} s).",
    ]
    if not np.isnan(means["control_agreement"]):
        verdict.append(
            f"* Control (multires pipeline with `proxy_faces` = the mesh's face count, i.e. no "
            f"decimation): mean agreement with full {means['control_agreement']:.4f} (lowest "
            f"{min(r['control_agreement'] for r in rows):.4f}), RI err {means['control_ri']:.4f}. "
            + ("Projection, refinement and clean-up therefore reproduce the full-resolution "
               "result; the disagreement above comes from running the NMF on the decimated proxy, "
               "where it can settle on a different partition (better or worse against the humans)."
               if min(r["control_agreement"] for r in rows) >= AGREEMENT_TARGET else
               "Even without decimation the multires pipeline does not reproduce the "
               "full-resolution labels on every model, so part of the disagreement comes from "
               "projection, refinement or clean-up, not only from the decimated proxy."))
    text = [
        "# Multiresolution vs full-resolution segmentation on PSB\n",
        common.provenance(snapshot),
        f"Wall time of the whole run: {elapsed / 60:.1f} min (BLAS limited to 1 thread).\n",
        "## Setup\n",
        f"Models {', '.join(str(r['id']) for r in rows)} (small enough for the dense "
        "full-resolution method). k = the most common segment count among the model's human "
        f"segmentations (ties -> smaller). `segment(mesh, None, k, resolution=..., "
        f"affinity=\"{affinity}\", random_state={DEFAULTS['random_state']})` "
        f"with default parameters otherwise (multires: proxy of about {DEFAULTS['proxy_faces']} faces, "
        "graph-cut refinement). Agreement = 1 − `compare(V, F, multires, full)[\"ri\"]`, the Rand index "
        "between the two label sets (1 = identical partitions). RI err / CD: mean over the "
        "model's human segmentations of `compare(V, F, ours, human)`; lower is better. "
        "Seconds are wall time of `segment()` (CPU s: this process's CPU time; the machine is "
        "shared, so wall time includes waiting for other jobs).\n",
        "## Result\n",
        "\n".join(verdict) + "\n",
        common.markdown_table(header, table, digits=[0] * 6 + [4, 4, 4, 3, 3, 1, 1, 1, 1, 4, 4]),
    ]
    return "\n".join(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", help="comma-separated model ids "
                        f"(default: {','.join(map(str, DEFAULT_MODELS))})")
    parser.add_argument("--out", type=Path, default=common.RESULTS, help="results directory")
    parser.add_argument("--no-control", action="store_true",
                        help="skip the control run (multires without decimation)")
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1)")
    parser.add_argument("--affinity", default=DEFAULTS["affinity"], choices=AFFINITIES,
                        help=f"affinity of both runs (default: the pipeline's, {DEFAULTS['affinity']})")
    args = parser.parse_args(argv)

    models = common.load_models(common.parse_ids(args.models) or list(DEFAULT_MODELS))
    common.limit_threads(args.threads)
    snapshot = common.CodeSnapshot.take()
    clock = common.Stopwatch()
    rows = []
    for i, model in enumerate(models, 1):
        row = run_model(model, control=not args.no_control, affinity=args.affinity)
        rows.append(row)
        common.log(f"[{i}/{len(models)}] model {model.id} ({row['faces']} faces, k={row['k']}): "
                   f"agreement {row['agreement']:.3f}, RI err full {row['full_ri']:.3f} "
                   f"multires {row['multires_ri']:.3f}; control agreement "
                   f"{row['control_agreement']:.3f}; {row['full_s']:.1f} s + "
                   f"{row['multires_s']:.1f} s; elapsed {clock() / 60:.1f} min")
    name = "multires_agreement" + ("" if args.affinity == DEFAULTS["affinity"] else f"_{args.affinity}")
    common.write_markdown(args.out / f"{name}.md", report(rows, clock(), snapshot, args.affinity))
    return 0


if __name__ == "__main__":
    sys.exit(main())
