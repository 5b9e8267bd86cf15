"""Experiment 3: hierarchy — one model segmented at k = 2 ... 12 on one shared affinity.

The model's proxy and affinity are computed once (``common.prepare``, as in
``nmf_vs_spectral.py``); sparse NMF with the default settings (default λ, init and solver) is run
for every k and seed (0 .. N-1), its labels projected to the full mesh (nearest proxy face +
region post-processing). Writes ``hierarchy.png`` (one panel per k, plus a human segmentation;
colours follow the largest-overlap region of the previous k so that a part keeps its colour as it
splits) and ``hierarchy.md`` (k, regions, RI against all humans and against the humans with k
segments).

Usage::

    python experiments/hierarchy.py [--models 1] [--ks 2-12] [--seeds 1] [--out DIR]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (View, base_parser, draw, fmt, header, human_rows, label_rgb, limit_threads,  # noqa: E402
                    log, matched_colors, mean_of, panel_grid, prepare, project, save, select_models,
                    title, write_markdown)

from multinmf.metrics import rand_index_error  # noqa: E402


def parse_ks(text: str) -> list[int]:
    ks: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = part.split("-")
            ks += range(int(lo), int(hi) + 1)
        else:
            ks.append(int(part))
    return ks


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser(__doc__.splitlines()[0], seeds=1, jobs=False,
                         models_help="the model id (default: the first model of models.tsv)")
    parser.add_argument("--ks", default="2-12", help="values of k, e.g. 2-12 or 3,5,8")
    args = parser.parse_args(argv)
    limit_threads(1)
    ks = parse_ks(args.ks)
    model = select_models(args.psb, args.models)[0]
    seeds = list(range(args.seeds))
    log(f"hierarchy: model {model.id} ({model.category}), k = {ks}, seeds {seeds}")
    prep = prepare(model, args.proxy_faces)
    mesh, areas = prep.mesh, prep.mesh.face_areas
    rows, panels = [], []
    for k in ks:
        per_seed, labels0 = [], None
        for seed in seeds:
            start = time.process_time()
            labels = project(prep, prep.solver.segment(k, random_state=seed).labels)
            seconds = time.process_time() - start
            same = [h for h, c in zip(prep.humans, prep.counts) if c == k]
            per_seed.append({"regions": int(labels.max()) + 1, "seconds": seconds,
                             "ri_all": mean_of(rand_index_error(labels, h) for h in prep.humans),
                             "ri_k": mean_of(rand_index_error(labels, h) for h in same),
                             "n_k": len(same)})
            labels0 = labels if labels0 is None else labels0
        row = {key: mean_of(r[key] for r in per_seed) for key in per_seed[0]}
        rows.append({"k": k, **row})
        panels.append(labels0)
        log(f"k={k}: {row['regions']:.0f} regions, RI vs all humans {fmt(row['ri_all'])}")

    # the figure: one panel per k (the first seed) and a human segmentation, 4 columns
    human = prep.humans[int(np.argmin([abs(c - ks[-1]) for c in prep.counts]))]
    n_panels = len(ks) + 1
    cols = 4
    fig, axes = panel_grid(-(-n_panels // cols), cols)
    view = View(mesh.vertices)
    previous, previous_colors = None, None
    for ax, k, labels in zip(axes.flat, ks, panels):
        colors = matched_colors(labels, areas, previous, previous_colors)
        draw(ax, view, mesh.vertices, mesh.faces, label_rgb(colors[labels]),
             f"k = {k} ({labels.max() + 1} regions)")
        previous, previous_colors = labels, colors
    human_colors = matched_colors(human, areas, previous, previous_colors)
    draw(axes.flat[len(ks)], view, mesh.vertices, mesh.faces, label_rgb(human_colors[human]),
         f"a human ({len(np.unique(human))} segments)")
    for ax in list(axes.flat)[n_panels:]:
        ax.set_axis_off()
    title(fig, f"model {model.id} ({model.category}): sparse NMF at k = {ks[0]}…{ks[-1]} "
          f"on one affinity (default settings, seed {seeds[0]})", cols)
    save(fig, args.out / "hierarchy.png")

    human = human_rows([model])[model.id]
    lines = header(f"Hierarchy: model {model.id} ({model.category}) at k = {ks[0]}…{ks[-1]}", [
        f"One proxy ({prep.proxy.mesh.n_faces} of {mesh.n_faces} faces) and one Gaussian affinity "
        f"({prep.seconds:.1f} CPU s), then sparse NMF with the default settings for every k "
        f"(seeds {', '.join(map(str, seeds))}), labels projected to the full mesh (nearest proxy "
        "face + region post-processing). *regions* = connected regions after post-processing; RI is "
        "the Rand index *error* against every human segmentation of the model (mean) and against "
        "those with exactly k segments (*n* of them); seconds are CPU seconds per k. Figure: "
        "`hierarchy.png`.",
        f"The model's human segment counts: {', '.join(map(str, sorted(prep.counts)))}; human "
        f"leave-one-out RI {fmt(human['ri'])}."])
    lines += ["| k | regions | RI vs all humans | RI vs humans with k segments | n | seconds |",
              "|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['k']} | {fmt(r['regions'], 1 if len(seeds) > 1 else 0)} | {fmt(r['ri_all'])} | "
                     f"{fmt(r['ri_k'])} | {r['n_k']:.0f} | {fmt(r['seconds'], 2)} |")
    lines += ["", "![hierarchy](hierarchy.png)"]
    write_markdown(args.out / "hierarchy.md", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
