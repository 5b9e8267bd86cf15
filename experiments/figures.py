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
depth). This module also holds the rendering helpers ``hierarchy.py`` imports.

Usage::

    python experiments/figures.py [--models 1,121,181] [--k 6] [--out DIR]
"""

from __future__ import annotations

import sys
import time
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from nmf_vs_spectral import base_parser, discover, log, prepare, project, select_models  # noqa: E402

from multinmf.io import label_colors  # noqa: E402
from multinmf.nmf import default_regularization  # noqa: E402

ELEV, AZIM = 20.0, 125.0  #: the fixed camera (degrees): an oblique view from the -depth side
PANEL = (2.0, 2.4)  #: inches per panel
DPI = 80
ZOOM = 1.3  #: mplot3d leaves a wide margin around the box; fill the panel instead
DEFAULT_CATEGORIES = ("Human", "Octopus", "Hand")


# ---------------------------------------------------------------------------------------------
# Rendering helpers
# ---------------------------------------------------------------------------------------------


class View:
    """A fixed orthographic view of one mesh: axis permutation, camera, head-light."""

    def __init__(self, vertices: np.ndarray, elev: float = ELEV, azim: float = AZIM) -> None:
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        extent = hi - lo
        order = np.argsort(extent)  # shortest, middle, longest
        depth, horizontal, vertical = order[0], order[1], order[2]
        R = np.zeros((3, 3))
        R[0, horizontal] = R[1, depth] = R[2, vertical] = 1.0  # plot x, y (depth), z (up)
        if np.linalg.det(R) < 0:  # a permutation may mirror the shape: flip the depth axis
            R[1] *= -1
        self.R, self.center = R, (lo + hi) / 2
        self.elev, self.azim = elev, azim
        e, a = np.radians(elev), np.radians(azim)
        self.light = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        self.light = self.light + np.array([0.0, 0.0, 0.35])  # a little from above
        self.light /= np.linalg.norm(self.light)

    def transform(self, vertices: np.ndarray) -> np.ndarray:
        return (vertices - self.center) @ self.R.T


def draw(ax, view: View, vertices: np.ndarray, faces: np.ndarray, rgb: np.ndarray,
         title: str | None = None) -> None:
    """Draw a triangle mesh on a 3-D axis with per-face colours (``rgb`` (m, 3) in [0, 1])."""
    P = view.transform(vertices)
    tri = P[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    shade = 0.35 + 0.65 * np.abs(normal @ view.light)
    colors = np.clip(rgb * shade[:, None], 0, 1)
    collection = Poly3DCollection(tri, facecolors=colors, edgecolors="none", linewidths=0,
                                  antialiased=False)
    ax.add_collection3d(collection)
    lo, hi = P.min(axis=0), P.max(axis=0)
    pad = 0.02 * (hi - lo).max()
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_zlim(lo[2] - pad, hi[2] + pad)
    ax.set_box_aspect(hi - lo + 2 * pad, zoom=ZOOM)
    ax.set_proj_type("ortho")
    ax.view_init(elev=view.elev, azim=view.azim)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=8, pad=0)


def panel_grid(rows: int, cols: int) -> tuple[Any, np.ndarray]:
    """A figure of rows x cols 3-D axes, tightly packed."""
    fig = plt.figure(figsize=(PANEL[0] * cols, PANEL[1] * rows), dpi=DPI)
    axes = np.empty((rows, cols), dtype=object)
    for i in range(rows):
        for j in range(cols):
            axes[i, j] = fig.add_subplot(rows, cols, i * cols + j + 1, projection="3d")
    fig.subplots_adjust(left=0, right=1, bottom=0, top=1 - 0.5 / (PANEL[1] * rows), wspace=0,
                        hspace=0.06)
    return fig, axes


def title(fig, text: str, cols: int) -> None:
    """A figure title wrapped to the figure's width."""
    import textwrap

    fig.suptitle("\n".join(textwrap.wrap(text, width=max(30, int(cols * PANEL[0] * 13)))), fontsize=8)


def save(fig, path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, pil_kwargs={"optimize": True})
    plt.close(fig)
    log(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB)")


def label_rgb(color_index: np.ndarray) -> np.ndarray:
    """Per-face colour indices -> (m, 3) floats from ``multinmf.io.label_colors``."""
    palette = label_colors(int(color_index.max()) + 1).astype(float) / 255
    return palette[color_index]


def heat_rgb(values: np.ndarray, cmap: str = "viridis") -> np.ndarray:
    """Values in [0, 1] -> (m, 3) floats."""
    return plt.get_cmap(cmap)(np.clip(values, 0, 1))[:, :3]


def matched_colors(labels: np.ndarray, areas: np.ndarray, reference: np.ndarray | None = None,
                   reference_colors: np.ndarray | None = None) -> np.ndarray:
    """Colour index per label value, reusing the colour of the most-overlapping reference region.

    Regions are taken by decreasing area; each takes its best-overlapping reference region's
    colour unless an earlier (larger) region took it, else the smallest unused colour. Returns
    an array ``c`` such that ``c[labels]`` colours the faces.
    """
    n = int(labels.max()) + 1
    colors = np.full(n, -1, dtype=np.int64)
    order = np.argsort(-np.bincount(labels, weights=areas, minlength=n), kind="stable")
    used: set[int] = set()
    if reference is not None:
        m = int(reference.max()) + 1
        overlap = np.zeros((n, m))
        np.add.at(overlap, (labels, reference), areas)
        for region in order:
            best = int(reference_colors[np.argmax(overlap[region])])
            if overlap[region].max() > 0 and best not in used:
                colors[region] = best
                used.add(best)
    free = (c for c in range(10 * n + 100) if c not in used)
    for region in order:
        if colors[region] < 0:
            colors[region] = next(free)
    return colors


# ---------------------------------------------------------------------------------------------
# The figures
# ---------------------------------------------------------------------------------------------


def default_k(counts: Sequence[int]) -> int:
    return int(np.clip(int(np.median(counts)), 3, 8))


def _align(reference: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Permutation p with other[p] best matching reference's rows (memberships overlap)."""
    from scipy.optimize import linear_sum_assignment

    similarity = reference @ other.T
    _, p = linear_sum_assignment(-similarity)
    return p


def memberships_figure(model, k: int | None, out, proxy_faces: int) -> dict[str, Any]:
    from multinmf.segment import segment_problem

    start = time.process_time()
    prep = prepare(model, proxy_faces)
    k = k or default_k(prep.counts)
    default = segment_problem(prep.problem, k)  # default λ, NNDSVD, HALS
    plain = segment_problem(prep.problem, k, sparsity=0.0)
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
    from multinmf.io import read_seg
    from multinmf.mesh import load_mesh
    from multinmf.segment import segment_many

    fig, axes = panel_grid(3, len(models))
    axes = axes.reshape(3, len(models))
    for j, model in enumerate(models):
        mesh = load_mesh(model.mesh_path)
        view = View(mesh.vertices)
        areas = mesh.face_areas
        humans = [read_seg(p)[mesh.face_origin] for p in model.seg_paths]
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


def default_models(psb) -> list:
    chosen = []
    for category in DEFAULT_CATEGORIES:
        found = [m for m in discover(psb) if m.category == category]
        if found:
            chosen.append(found[0])
    return chosen or select_models(psb, None)[:3]


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser(__doc__.splitlines()[0], seeds=1, jobs=False,
                         models_help="comma-separated model ids (default: the first Human, Octopus "
                                     "and Hand models)")
    parser.add_argument("--k", type=int, default=None,
                        help="factors per model (default: median human count clipped to [3, 8])")
    args = parser.parse_args(argv)
    threadpool_limits(1)
    if not (args.psb / "models.tsv").is_file():
        sys.exit(f"PSB data not found at {args.psb}")
    models = select_models(args.psb, args.models) if args.models else default_models(args.psb)
    log(f"figures: models {[m.id for m in models]} (--seeds is unused: the figures use seed 0)")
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
