"""Scale robustness: the shared real meshes and the 1M-face horse through the real CLI.

Every mesh of ``$MULTINMF_DATA/meshes`` (the bunny with holes, the ogre with 44 components, the
teapot, …) and the 1M-face horse of the scaling benchmark (built and cached as by
``bench_scaling.py``) is segmented with ``multinmf segment MESH -k 6 -o … --seg … --json …``
(default multires pipeline) in a child process. Reported per mesh: faces, connected components,
exit code, seconds, the region count, how many regions are not connected (must be 0) and how many
regions are smaller than the pipeline's minimum region area (``min_region_fraction`` of the
surface) without being a whole connected component of the mesh (an unintended fragment; must be
0). Written to
``experiments/results/large_meshes.md``.

Usage::

    python experiments/large_meshes.py [--k 6] [--horse-faces 1000000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_scaling  # noqa: E402
import common  # noqa: E402

from multinmf.formats import MESH_EXTENSIONS, load_mesh  # noqa: E402
from multinmf.formats.seg import read_seg  # noqa: E402
from multinmf.graph import dual_graph  # noqa: E402
from multinmf.labels import pieces_per_label  # noqa: E402
from multinmf.params import DEFAULTS  # noqa: E402

MIN_REGION_FRACTION = DEFAULTS["min_region_fraction"]


def check_regions(mesh_path: Path, seg_path: Path) -> dict:
    """Region count, disconnected regions and unintended small fragments of a written .seg."""
    mesh = load_mesh(mesh_path)
    labels = read_seg(seg_path)[mesh.face_origin]
    graph = dual_graph(mesh)
    n_components, component = graph.components()
    pieces = pieces_per_label(labels, graph)
    area = np.bincount(labels, weights=mesh.face_areas)
    small = np.flatnonzero((area > 0) & (area < MIN_REGION_FRACTION * mesh.face_areas.sum()))
    # a small region is intended when it is a whole connected component of the mesh
    whole = [len(np.unique(component[labels == r])) == 1
             and np.all(labels[component == component[labels == r][0]] == r) for r in small]
    return {"faces": mesh.n_source_faces, "components": n_components,
            "regions": int(np.count_nonzero(pieces)), "disconnected": int(np.sum(pieces > 1)),
            "small": len(small), "fragments": int(len(small) - sum(whole))}


def segment(mesh_path: Path, k: int, workdir: Path) -> dict:
    out = {ext: workdir / f"{mesh_path.stem}.{ext}" for ext in ("ply", "seg", "json")}
    command = [*common.cli_command(), "segment", str(mesh_path), "-k", str(k), "-o", str(out["ply"]),
               "--seg", str(out["seg"]), "--json", str(out["json"]), "--quiet"]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    row = {"mesh": mesh_path.name, "exit": done.returncode, "seconds": time.perf_counter() - start,
           "error": done.stderr.strip().splitlines()[-1] if done.returncode else ""}
    if done.returncode == 0:
        row.update(check_regions(mesh_path, out["seg"]))
        row["json_regions"] = json.loads(out["json"].read_text())["n_regions"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", type=int, default=6)
    parser.add_argument("--horse-faces", type=int, default=1_000_000)
    parser.add_argument("--out", type=Path, default=common.RESULTS / "large_meshes.md")
    args = parser.parse_args(argv)

    meshes_dir = common.data_root() / "meshes"
    if not meshes_dir.is_dir():
        sys.exit(f"skipped: meshes not found at {meshes_dir} (set MULTINMF_DATA)")
    meshes = sorted(p for p in meshes_dir.iterdir() if p.suffix.lower() in MESH_EXTENSIONS)
    meshes.append(bench_scaling.build_mesh(meshes_dir / "horse.ply", args.horse_faces, common.cache_dir()))
    rows = []
    with tempfile.TemporaryDirectory(prefix="multinmf-large-") as tmp:
        for path in meshes:
            rows.append(segment(path, args.k, Path(tmp)))
            r = rows[-1]
            common.log(f"{r['mesh']}: exit {r['exit']}, {r['seconds']:.1f} s, "
                       f"{r.get('regions', '-')} regions, {r.get('disconnected', '-')} disconnected, "
                       f"{r.get('fragments', '-')} fragments")
    table = [[r["mesh"], r.get("faces"), r.get("components"), r["exit"], r["seconds"], r.get("regions"),
              r.get("disconnected"), r.get("small"), r.get("fragments")] for r in rows]
    ok = all(r["exit"] == 0 and r["disconnected"] == 0 and r["fragments"] == 0 for r in rows)
    text = "\n".join([
        "# Scale robustness on real meshes", "", common.provenance(),
        f"`multinmf segment MESH -k {args.k} -o OUT.ply --seg OUT.seg --json OUT.json --quiet` "
        "(default multires pipeline) in a child process; regions checked on the written .seg with "
        f"the mesh's dual graph. *small*: regions under {100 * MIN_REGION_FRACTION:g} % of the surface "
        "(the pipeline's minimum region area); *fragments*: small regions that are not a whole "
        "connected component of the mesh (unintended; a small separate component is its own region "
        "by design).", "",
        common.markdown_table(["mesh", "faces", "components", "exit", "seconds", "regions",
                               "disconnected regions", "small regions", "fragments"], table,
                              digits=[0, 0, 0, 0, 1, 0, 0, 0, 0]),
        f"Every mesh segmented, every region connected, no unintended fragment: **{'yes' if ok else 'NO'}**.",
        ""] + [f"- {r['mesh']}: {r['error']}" for r in rows if r["exit"]])
    common.write_markdown(args.out, text + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
