"""Experiment 5: figures — NMF memberships and basis functions as heat maps, with and without
sparsity, and final segmentations coloured by label (the paper's Figs. 2, 4, 5 and 6).

For every model (default: the first Human, Octopus and Hand models), at k = the median human
segment count clipped to [3, 8] (or ``--k``):

* ``figures/memberships_<id>.png`` — one panel per factor: row 1 the basis W (columns, each
  scaled to its maximum), row 2 the memberships H (normalised rows of H, one per factor) with
  λ = 0, row 3 with the default λ; the factors of the λ = 0 run are matched to the default run's
  (Hungarian on membership overlap) so a column shows one part. Heat maps are drawn on the
  proxy mesh the factorisation ran on; the last column shows a human segmentation (row 1) and the
  argmax labels projected to the full mesh (rows 2, 3).
* ``figures/segmentations.png`` — per model: a human segmentation, and the default pipeline's
  (``segment_many``: multires proxy, projection, boundary refinement) NMF and spectral results.

Rendering is off-screen (matplotlib Agg, ``mpl_toolkits.mplot3d``), flat-shaded with a
head-light, orthographic, one fixed view per model (longest extent vertical, shortest extent in
depth; the rendering helpers are in ``common.py``).

Usage::

    python experiments/figures.py [--models 1,121,181] [--k 6] [--out DIR]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (Model, View, base_parser, draw, heat_rgb, human_labels, label_rgb,  # noqa: E402
                    limit_threads, load_models, log, matched_colors, panel_grid, prepare, project,
                    require_psb, save, select_models, title)

from multinmf import segment_many  # noqa: E402
from multinmf.formats import load_mesh  # noqa: E402
from multinmf.nmf import default_regularization  # noqa: E402
from multinmf.params import DEFAULTS  # noqa: E402

DEFAULT_CATEGORIES = ("Human", "Octopus", "Hand")


def default_k(counts: Sequence[int]) -> int:
    return int(np.clip(int(np.median(counts)), 3, 8))


def _align(reference: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Permutation p with other[p] best matching reference's rows (memberships overlap)."""
    from scipy.optimize import linear_sum_assignment

    similarity = reference @ other.T
    _, p = linear_sum_assignment(-similarity)
    return p


def memberships_figure(model, k: int | None, out, proxy_faces: int) -> dict[str, Any]:
    start = time.process_time()
    prep = prepare(model, proxy_faces)
    k = k or default_k(prep.counts)
    default = prep.solver.segment(k)  # the default λ, init and solver
    plain = prep.solver.segment(k, sparsity=0.0)
    H1, H0 = default.memberships.astype(float), plain.memberships.astype(float)
    order = np.argsort(-H1.sum(axis=1), kind="stable")  # biggest factor first
    H1, W1 = H1[order], default.basis.astype(float)[:, order]
    p = _align(H1, H0)
    H0 = H0[p]
    A, rs = prep.problem.affinity, prep.problem.row_scale
    lam0 = default_regularization(A.shape[0], A.shape[0], k,
                                  mean_row_sum=float(np.mean(rs * A.sum(axis=1, dtype=np.float64))))[0]
    near = {name: float(np.mean(H < 1e-3)) for name, H in (("default", H1), ("zero", H0))}

    pm, mesh = prep.proxy.mesh, prep.mesh
    pview = View(pm.vertices)
    view = View(mesh.vertices)  # same axes as pview up to decimation (same extents)
    fig, axes = panel_grid(3, k + 1)
    for r in range(k):
        w = W1[:, r] / max(W1[:, r].max(), 1e-300)
        draw(axes[0, r], pview, pm.vertices, pm.faces, heat_rgb(w, "magma"), f"W column {r + 1}")
        draw(axes[1, r], pview, pm.vertices, pm.faces, heat_rgb(H0[r]), f"λ = 0: h{r + 1}")
        draw(axes[2, r], pview, pm.vertices, pm.faces, heat_rgb(H1[r]), f"default λ: h{r + 1}")
    areas = mesh.face_areas
    human = next((h for h, c in zip(prep.humans, prep.counts) if c == k), prep.humans[0])
    human_colors = matched_colors(human, areas)
    draw(axes[0, k], view, mesh.vertices, mesh.faces, label_rgb(human_colors[human]),
         f"human ({len(np.unique(human))} segments)")
    for row, seg in ((2, default), (1, plain)):
        labels = project(prep, seg.labels)
        colors = matched_colors(labels, areas, human, human_colors)
        draw(axes[row, k], view, mesh.vertices, mesh.faces, label_rgb(colors[labels]),
             f"labels ({labels.max() + 1} regions)")
    title(fig, f"model {model.id} ({model.category}), k = {k}: basis W (default λ) and memberships H, "
                 f"λ = 0 ({100 * near['zero']:.0f}% of memberships < 1e-3) vs default λ = "
                 f"{lam0:.1e} ({100 * near['default']:.0f}% < 1e-3)", k + 1)
    save(fig, out / "figures" / f"memberships_{model.id}.png")
    return {"id": model.id, "k": k, "near_zero": near, "seconds": time.process_time() - start}


def segmentations_figure(models, ks: dict[str, int], out) -> None:
    fig, axes = panel_grid(3, len(models))
    axes = axes.reshape(3, len(models))
    for j, model in enumerate(models):
        mesh = load_mesh(model.mesh_path)
        view = View(mesh.vertices)
        areas = mesh.face_areas
        humans = [h[mesh.face_origin] for h in human_labels(model, mesh)]
        k = ks[model.id]
        human = next((h for h in humans if len(np.unique(h)) == k), humans[0])
        human_colors = matched_colors(human, areas)
        draw(axes[0, j], view, mesh.vertices, mesh.faces, label_rgb(human_colors[human]),
             f"{model.id} human ({len(np.unique(human))})")
        for row, method in ((1, "nmf"), (2, "spectral")):
            log(f"segmentations: model {model.id} {method} k={k}")
            seg = segment_many(mesh, None, [k], method=method)[0]
            labels = seg.labels[mesh.face_origin]
            colors = matched_colors(labels, areas, human, human_colors)
            draw(axes[row, j], view, mesh.vertices, mesh.faces, label_rgb(colors[labels]),
                 f"{method} k={k} ({seg.n_regions} regions)")
    title(fig, "rows: human / NMF / spectral (default pipeline)", len(models))
    save(fig, out / "figures" / "segmentations.png")


def default_models(psb) -> list[Model]:
    """The first model of each of :data:`DEFAULT_CATEGORIES` (else the first three categories')."""
    models = load_models(psb=psb)
    chosen = [next(m for m in models if m.category == c) for c in DEFAULT_CATEGORIES
              if any(m.category == c for m in models)]
    return chosen or select_models(psb, None)[:3]


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser(__doc__.splitlines()[0], seeds=1, jobs=False,
                         models_help="comma-separated model ids (default: the first Human, Octopus "
                                     "and Hand models)")
    parser.add_argument("--k", type=int, default=None,
                        help="factors per model (default: median human count clipped to [3, 8])")
    args = parser.parse_args(argv)
    limit_threads(1)
    require_psb(args.psb)
    models = select_models(args.psb, args.models) if args.models else default_models(args.psb)
    log(f"figures: models {[m.id for m in models]} "
        f"(--seeds is unused: the figures use seed {DEFAULTS['random_state']})")
    ks = {}
    for model in models:
        log(f"memberships: model {model.id}")
        info = memberships_figure(model, args.k, args.out, args.proxy_faces)
        ks[model.id] = info["k"]
        log(f"model {model.id}: k={info['k']} near-zero λ=0 {info['near_zero']['zero']:.3f} "
            f"default {info['near_zero']['default']:.3f} ({info['seconds']:.0f} CPU s)")
    segmentations_figure(models, ks, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
