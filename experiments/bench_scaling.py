"""Scaling benchmark of the multiresolution pipeline: the real CLI on 100k to 2M faces.

Test meshes are made from ``horse.ply`` of the shared data (``$MULTINMF_DATA``, default
``<repo>/../shared/data``; the benchmark is skipped with a message when it is absent): the horse
is subdivided (``trimesh.remesh.subdivide``) until it has at least the wanted face count, then
decimated to exactly that count with fast-simplification. Each mesh is built once and kept as a
binary PLY in ``$MULTINMF_CACHE`` (default ``~/.cache/multinmf``), outside the repository.

Coordinates are stored as doubles: quadric decimation of a subdivided (piecewise planar) mesh
puts many vertices within ~1e-13 of each other, on the intersections of the original planes,
and float32 rounding would merge them into thousands of degenerate faces and single-face
components, which is not the mesh under test.

Every run is ``multinmf segment MESH -k 6 -o out.ply --seg out.seg --json out.json --quiet`` in
a child process. The parent measures the wall time (process start to exit) and reads the
child's own peak RSS from ``os.wait4`` (the kernel's rusage of that one child, so every run's
peak is its own); per-stage times come from the JSON summary. Each size is run ``--repeats``
times (default 3) and medians are reported, with the least-squares slope of log(wall time)
against log(faces) from 250k to 2M faces. The results go to
``experiments/results/scaling.md`` with pass/fail against the targets.

Usage::

    python experiments/bench_scaling.py [--sizes 100000,250000,...] [--repeats 3] [--output FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

SIZES = (100_000, 250_000, 500_000, 1_000_000, 2_000_000)
SLOPE_FROM = 250_000
K = 6
#: Targets of the issue: 1M faces end to end, its peak memory, and the scaling slope.
TARGET_FACES = 1_000_000
TARGET_SECONDS = 15.0
TARGET_RSS_BYTES = 2 * 1024**3
TARGET_SLOPE = 1.15
#: Bump when the recipe of the test meshes changes, so that stale cached files are not reused.
RECIPE = "v1"
#: Stages of the JSON summary, in pipeline order.
STAGES = ("load", "graph", "proxy", "proxy_graph", "proxy_distances", "proxy_affinity", "nmf",
          "projection", "refine", "labels", "write")


def write_binary_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary little-endian PLY with double coordinates, written atomically."""
    header = (f"ply\nformat binary_little_endian 1.0\ncomment multinmf scaling benchmark {RECIPE}\n"
              f"element vertex {len(vertices)}\nproperty double x\nproperty double y\nproperty double z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    table = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    table["n"], table["v"] = 3, faces
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            handle.write(header.encode("ascii"))
            handle.write(np.asarray(vertices, dtype="<f8").tobytes())
            handle.write(table.tobytes())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def mesh_file(source: Path, n_faces: int, cache: Path) -> Path:
    return cache / f"{source.stem}_{n_faces}_{RECIPE}.ply"


def build_mesh(source: Path, n_faces: int, cache: Path) -> Path:
    """The test mesh of ``n_faces`` faces (built on first use, then read from the cache)."""
    import fast_simplification
    import trimesh

    from multinmf.formats import load_mesh

    cache.mkdir(parents=True, exist_ok=True)
    path = mesh_file(source, n_faces, cache)
    if path.exists():
        return path
    mesh = load_mesh(source)
    V, F = mesh.vertices, mesh.faces
    while len(F) < n_faces:
        V, F = trimesh.remesh.subdivide(V, F)
    if len(F) > n_faces:
        V, F = fast_simplification.simplify(V, F.astype(np.int32), target_count=n_faces)
    write_binary_ply(path, V, F)
    return path


def run_once(mesh_path: Path, workdir: Path) -> dict:
    """One end-to-end CLI run: wall seconds, the child's peak RSS and the JSON summary."""
    out = {name: workdir / f"out.{name}" for name in ("ply", "seg", "json")}
    for path in out.values():
        path.unlink(missing_ok=True)
    command = common.cli_command() + ["segment", str(mesh_path), "-k", str(K), "-o", str(out["ply"]),
                                      "--seg", str(out["seg"]), "--json", str(out["json"]), "--quiet"]
    start = time.perf_counter()
    child = subprocess.Popen(command, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - start
    child.returncode = os.waitstatus_to_exitcode(status)
    stderr = child.stderr.read().decode(errors="replace")
    child.stderr.close()
    if child.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({child.returncode}):\n{stderr}")
    summary = json.loads(out["json"].read_text())
    rss = usage.ru_maxrss * (1 if sys.platform == "darwin" else 1024)  # Linux reports KiB
    return {"wall": wall, "rss": rss, "cpu": usage.ru_utime + usage.ru_stime, "summary": summary}


def slope(faces: list[int], seconds: list[float]) -> float:
    """Least-squares slope of log(seconds) against log(faces)."""
    return float(np.polyfit(np.log(faces), np.log(seconds), 1)[0])


def report(rows: list[dict], repeats: int, load_before: tuple, load_after: tuple) -> tuple[str, dict]:
    medians = {}
    for row in rows:
        runs = row["runs"]
        stage = {name: statistics.median(r["summary"]["timings"].get(name, 0.0) for r in runs) for name in STAGES}
        medians[row["faces"]] = {
            "wall": statistics.median(r["wall"] for r in runs),
            "cpu": statistics.median(r["cpu"] for r in runs),
            "rss": statistics.median(r["rss"] for r in runs),
            "max_rss": max(r["rss"] for r in runs),
            "walls": [r["wall"] for r in runs],
            "stages": stage,
            "other": statistics.median(r["wall"] - sum(r["summary"]["timings"].values()) for r in runs),
            "proxy_faces": runs[0]["summary"].get("proxy_faces"),
            "band_faces": runs[0]["summary"].get("band_faces"),
            "n_regions": runs[0]["summary"].get("n_regions"),
        }
    sized = [f for f in medians if f >= SLOPE_FROM]
    fit = slope(sized, [medians[f]["wall"] for f in sized]) if len(sized) >= 2 else float("nan")
    target = medians.get(TARGET_FACES)
    checks = []
    if target is not None:
        checks.append((f"{TARGET_FACES:,} faces end to end <= {TARGET_SECONDS:g} s wall (median)",
                       f"{target['wall']:.2f} s", target["wall"] <= TARGET_SECONDS))
        checks.append((f"{TARGET_FACES:,} faces peak RSS <= {TARGET_RSS_BYTES / 1024**3:g} GiB (worst run)",
                       f"{target['max_rss'] / 1024**2:.0f} MiB", target["max_rss"] <= TARGET_RSS_BYTES))
    if np.isfinite(fit):
        checks.append((f"log-log slope of wall time, {min(sized):,} to {max(sized):,} faces <= {TARGET_SLOPE}",
                       f"{fit:.3f}", fit <= TARGET_SLOPE))

    lines = ["# Scaling of the multiresolution pipeline", "",
             f"Generated by `experiments/bench_scaling.py` on {time.strftime('%Y-%m-%d %H:%M')}: "
             f"`multinmf segment MESH -k {K} -o out.ply --seg out.seg --json out.json --quiet`, "
             f"each size run {repeats} times in a fresh process; medians. Meshes: `horse.ply` "
             f"subdivided, then decimated to the exact face count (binary PLY, double coordinates).",
             "",
             f"Machine: {platform.platform()}, Python {platform.python_version()}, "
             f"{os.cpu_count()} CPUs; load average {load_before[0]:.2f} before, {load_after[0]:.2f} after "
             "(other work on the machine inflates wall times; CPU time is the user+system time of the run).",
             "", "## Targets", "", "| target | measured | result |", "| --- | --- | --- |"]
    lines += [f"| {what} | {value} | {'PASS' if ok else 'FAIL'} |" for what, value, ok in checks]
    lines += ["", "## End to end", "",
              "| faces | wall median (s) | wall runs (s) | CPU (s) | peak RSS median (MiB) | proxy faces | band faces | regions |",
              "| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: |"]
    for faces, m in medians.items():
        runs = ", ".join(f"{w:.2f}" for w in m["walls"])
        lines.append(f"| {faces:,} | {m['wall']:.2f} | {runs} | {m['cpu']:.2f} | {m['rss'] / 1024**2:.0f} | "
                     f"{m['proxy_faces']} | {m['band_faces']} | {m['n_regions']} |")
    lines += ["", "## Stages (median seconds, from the JSON summary)", "",
              "`other` is the wall time outside the timed stages: interpreter start, imports, JSON.", "",
              "| stage | " + " | ".join(f"{f:,}" for f in medians) + " |",
              "| --- | " + " | ".join("---:" for _ in medians) + " |"]
    for name in STAGES + ("other",):
        values = [m["stages"][name] if name != "other" else m["other"] for m in medians.values()]
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
    lines.append("")
    return "\n".join(lines), {"slope": fit, "checks": checks, "medians": medians}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)), help="face counts, comma separated")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--output", type=Path, default=common.RESULTS / "scaling.md")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]

    source = common.data_root() / "meshes" / "horse.ply"
    if not source.exists():
        print(f"bench_scaling: skipped: {source} not found (set MULTINMF_DATA to the folder holding "
              "meshes/horse.ply)", file=sys.stderr)
        return 0
    cache = common.cache_dir()
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="multinmf-bench-") as tmp:
        for faces in sizes:
            start = time.perf_counter()
            cached = mesh_file(source, faces, cache).exists()
            mesh_path = build_mesh(source, faces, cache)
            if not cached:
                print(f"built {mesh_path} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
            runs = []
            for repeat in range(args.repeats):
                run = run_once(mesh_path, Path(tmp))
                runs.append(run)
                print(f"{faces:>9,} faces  run {repeat + 1}/{args.repeats}: {run['wall']:6.2f} s wall, "
                      f"{run['rss'] / 1024**2:6.0f} MiB peak", file=sys.stderr)
            rows.append({"faces": int(runs[0]["summary"]["n_faces"]), "runs": runs})
    text, result = report(rows, args.repeats, load_before, os.getloadavg())
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text)

    for faces, m in result["medians"].items():
        print(f"{faces:>9,} faces: {m['wall']:6.2f} s wall (median of {args.repeats}), "
              f"{m['rss'] / 1024**2:6.0f} MiB peak RSS")
    print(f"slope (log-log, >= {SLOPE_FROM:,} faces): {result['slope']:.3f}")
    for what, value, ok in result["checks"]:
        print(f"{'PASS' if ok else 'FAIL'}: {what}: {value}")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
