"""The gallery: pictures of the default pipeline's results on the shared real meshes and on one
PSB model per category, drawn by the package's renderer (:mod:`multinmf.render`).

Writes under ``experiments/results/gallery/`` (``--out``/gallery):

* ``mesh_<name>_k6.png`` — every mesh of ``$MULTINMF_DATA/meshes`` at k = 6;
* ``psb_<id>_<category>_k<k>.png`` — the first PSB model of each category at its most common
  human segment count;
* ``strip_<name>.png`` — k = 4, 5, 6, 7, 8 one above the other, for three meshes, and
  ``strip_<name>_nested.png`` the same with ``--hierarchical`` (the levels nest; a part keeps its
  colour as it splits);
* ``README.md`` — the index: k, regions, faces, seconds, and links to the pictures.

Usage::

    python experiments/gallery.py [--out DIR] [--strips horse,fandisk,homer]

Seconds are CPU seconds of the segmentation (single-threaded BLAS), rendering excluded.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (base_parser, data_root, first_of_each_category, header, human_labels,  # noqa: E402
                    limit_threads, log, markdown_table, mode_k, require_psb, segment_counts, write_markdown)

from multinmf import SegmentationSolver  # noqa: E402
from multinmf.formats import load_mesh  # noqa: E402
from multinmf.render import caption_text, render_image  # noqa: E402

GALLERY_K = 6
STRIP_KS = (4, 5, 6, 7, 8)
WIDTH = 1400


def save_png(path: Path, image: np.ndarray) -> Path:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path, optimize=True)
    return path


def picture(mesh, result, title: str) -> np.ndarray:
    caption = f"{title} · {caption_text(mesh, result.labels, result.n_segments).split(' · ', 1)[1]}"
    return render_image(mesh, result.labels, caption=caption, width=WIDTH)


def row(name: str, k: int, result, seconds: float, png: Path) -> list:
    return [name, k, result.n_regions, len(result.labels), round(seconds, 2), f"[{png.name}]({png.name})"]


def mesh_pictures(out: Path, strips: set[str]) -> list[list]:
    folder = data_root() / "meshes"
    if not folder.is_dir():
        sys.exit(f"skipped: meshes not found at {folder} (set MULTINMF_DATA to the directory that contains meshes/)")
    rows = []
    for path in sorted(folder.iterdir()):
        mesh = load_mesh(path)
        start = time.process_time()
        solver = SegmentationSolver(mesh)
        ks = STRIP_KS if path.stem in strips else (GALLERY_K,)
        results = dict(zip(ks, solver.segment_many(ks)))
        seconds = time.process_time() - start
        png = save_png(out / f"mesh_{path.stem}_k{GALLERY_K}.png", picture(mesh, results[GALLERY_K], path.name))
        rows.append(row(path.name, GALLERY_K, results[GALLERY_K], seconds / len(ks), png))
        if len(ks) > 1:
            strip = np.concatenate([picture(mesh, results[k], path.name) for k in ks])
            save_png(out / f"strip_{path.stem}.png", strip)
            nested = solver.segment_nested(ks).segmentations
            strip = np.concatenate([picture(mesh, result, f"{path.name}, nested") for result in nested])
            save_png(out / f"strip_{path.stem}_nested.png", strip)
        log(f"{path.name}: {results[GALLERY_K].n_regions} regions at k={GALLERY_K}")
    return rows


def psb_pictures(out: Path, psb: Path) -> list[list]:
    rows = []
    for model in first_of_each_category(require_psb(psb)):
        mesh = load_mesh(model.mesh_path)
        k = mode_k(segment_counts(human_labels(model, mesh)))
        start = time.process_time()
        result = SegmentationSolver(mesh).segment(k)
        seconds = time.process_time() - start
        name = f"PSB {model.id} ({model.category})"
        png = save_png(out / f"psb_{model.id}_{model.category.lower()}_k{k}.png", picture(mesh, result, name))
        rows.append(row(name, k, result, seconds, png))
        log(f"{name}: {result.n_regions} regions at k={k}")
    return rows


def main() -> None:
    parser = base_parser(__doc__.split("\n\n")[0], seeds=0, jobs=False)
    parser.add_argument("--strips", default="horse,fandisk,homer", help="meshes drawn at k = 4..8")
    args = parser.parse_args()
    limit_threads(1)
    out, strips = args.out / "gallery", set(args.strips.split(","))
    columns = ["mesh", "k", "regions", "faces", "seconds", "picture"]
    lines = header("Gallery: the default pipeline on the shared meshes and one PSB model per category",
                   [f"Meshes at k = {GALLERY_K}; PSB models at their most common human segment count; "
                    f"strips at k = {', '.join(map(str, STRIP_KS))}: "
                    + ", ".join(f"[{name}](strip_{name}.png)" for name in sorted(strips))
                    + "; nested (`--hierarchical`): "
                    + ", ".join(f"[{name}](strip_{name}_nested.png)" for name in sorted(strips)) + "."])
    lines += ["## Real meshes", "", markdown_table(columns, mesh_pictures(out, strips), digits=2)]
    lines += ["## PSB, one model per category", "", markdown_table(columns, psb_pictures(out, args.psb), digits=2)]
    write_markdown(out / "README.md", lines)


if __name__ == "__main__":
    main()
