"""Batch segmentation of the 57 PSB models with 1 and with 2 Dask workers: wall time and speed-up.

Runs ``multinmf batch '$MULTINMF_DATA/psb/off/*.off' --out TMP -k 5 --workers N --quiet``
in-process (parsed and run by :mod:`multinmf.cli.cmd_batch`, which calls
:func:`multinmf.batch.run_batch`) for each worker count, every time into a
fresh temporary output directory (the shared data is only read), and compares the labels of every
run with those of the first. Writes ``experiments/results/batch.md``.

The package is first copied to a temporary directory and the benchmark re-runs itself on that
copy (``PYTHONPATH``, inherited by the Dask workers), so that edits made to the working tree while
it runs cannot mix code versions between runs; ``--no-snapshot`` uses the working tree directly.

    python experiments/batch_benchmark.py [--workers 1,2] [--repeats 1] [--k 5] [--no-snapshot]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from multinmf.params import DEFAULTS  # noqa: E402

SNAPSHOT_ENV = "MULTINMF_BENCH_SNAPSHOT"


def package_dir() -> Path:
    import multinmf

    return Path(multinmf.__file__).resolve().parent


def code_digest(directory: Path) -> str:
    """sha256 (12 hex digits) of the package's Python sources (subpackages included)."""
    digest = hashlib.sha256()
    for name, path in common.package_files(directory):
        digest.update(name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]


def cpu_ticks() -> dict[str, int] | None:
    """Machine-wide CPU time (clock ticks) from /proc/stat: busy, idle, and stolen by the hypervisor."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return {"busy": user + nice + system + irq + softirq, "idle": idle + iowait, "steal": steal}


def cpu_share(before: dict | None, after: dict | None) -> dict[str, float] | None:
    """Fractions of the machine's CPU time that were busy, idle and stolen between two readings."""
    if before is None or after is None:
        return None
    delta = {key: after[key] - before[key] for key in before}
    total = sum(delta.values()) or 1
    return {key: value / total for key, value in delta.items()}


def batch_args(pattern: str, out: Path, k: int, workers: int) -> list[str]:
    return ["batch", pattern, "--out", str(out), "-k", str(k), "--workers", str(workers), "--quiet"]


def run_once(pattern: str, k: int, workers: int) -> dict:
    """One batch into a temporary directory: timings, counts and the labels of every mesh."""
    from multinmf.batch import MANIFEST
    from multinmf.cli import cmd_batch
    from multinmf.formats.seg import read_seg

    parser = argparse.ArgumentParser(prog="multinmf")
    cmd_batch.add_parser(parser.add_subparsers(dest="command", required=True))
    with tempfile.TemporaryDirectory(prefix="multinmf-batch-") as tmp:
        out = Path(tmp) / "out"
        load_before, ticks_before = os.getloadavg()[0], cpu_ticks()
        start = time.perf_counter()
        code = cmd_batch.run(parser.parse_args(batch_args(pattern, out, k, workers)))
        wall = time.perf_counter() - start
        share = cpu_share(ticks_before, cpu_ticks())
        manifest = json.loads((out / MANIFEST).read_text())
        labels = {Path(e["input"]).stem: read_seg(out / e["outputs"]["seg"]).tolist()
                  for e in manifest["meshes"] if e["status"] == "done"}
    failed = [e for e in manifest["meshes"] if e["status"] != "done"]
    return {"workers": workers, "code": code, "wall": wall, "timings": manifest["timings"],
            "done": manifest["counts"]["done"], "failed": failed, "labels": labels,
            "task_seconds": sum(e["seconds"] or 0.0 for e in manifest["meshes"]),
            "task_cpu": sum(e["cpu_seconds"] or 0.0 for e in manifest["meshes"]),
            "load": (load_before, os.getloadavg()[0]), "cpu_share": share,
            "code_digest": code_digest(package_dir())}


def median(values) -> float:
    values = sorted(values)
    mid = len(values) // 2
    return values[mid] if len(values) % 2 else 0.5 * (values[mid - 1] + values[mid])


def snapshot_and_rerun(argv: list[str]) -> int:
    """Copy the package to a temporary directory and run this script again on the copy."""
    source = package_dir()
    with tempfile.TemporaryDirectory(prefix="multinmf-snapshot-") as tmp:
        shutil.copytree(source, Path(tmp) / "multinmf", ignore=shutil.ignore_patterns("__pycache__"))
        env = {**os.environ, SNAPSHOT_ENV: f"{source} @ {code_digest(Path(tmp) / 'multinmf')}",
               "PYTHONPATH": os.pathsep.join([tmp, *filter(None, [os.environ.get("PYTHONPATH")])])}
        return subprocess.call([sys.executable, str(Path(__file__).resolve()), *argv], env=env)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="1,2", help="worker counts to compare (default 1,2)")
    parser.add_argument("--repeats", type=int, default=1, help="runs per worker count (median reported)")
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--out", type=Path, default=common.RESULTS / "batch.md")
    parser.add_argument("--no-snapshot", action="store_true", help="run the working tree's package directly")
    args = parser.parse_args(argv)
    root = common.require_psb()
    if not args.no_snapshot and SNAPSHOT_ENV not in os.environ:
        return snapshot_and_rerun(argv)
    pattern = str(root / "off" / "*.off")
    n_models = len(list((root / "off").glob("*.off")))
    counts = [int(w) for w in args.workers.split(",")]

    order: list[dict] = []
    for repeat in range(args.repeats):
        for workers in counts:  # interleaved, so that load changes hit every worker count
            common.log(f"run {repeat + 1}/{args.repeats}: {workers} worker(s) ...")
            result = run_once(pattern, args.k, workers)
            order.append(result)
            share = result["cpu_share"] or {}
            common.log(f"  {result['wall']:.1f} s wall, {result['task_cpu']:.1f} s task CPU, "
                       f"{result['done']} done, {len(result['failed'])} failed, "
                       f"load {result['load'][0]:.1f} -> {result['load'][1]:.1f}, "
                       f"steal {100 * share.get('steal', float('nan')):.0f} %")
    runs = {w: [r for r in order if r["workers"] == w] for w in counts}

    reference = order[0]["labels"]
    for r in order:
        r["same"] = sorted(name for name, labels in reference.items() if r["labels"].get(name) == labels)
        r["differ"] = sorted(set(reference) - set(r["same"]), key=lambda name: (len(name), name))
    base = counts[0]
    base_wall = median(r["wall"] for r in runs[base])
    base_run = median(r["timings"]["run"] for r in runs[base])
    rows = []
    for workers in counts:
        rs = runs[workers]
        wall, run = median(r["wall"] for r in rs), median(r["timings"]["run"] for r in rs)
        rows.append([workers, len(rs), wall, median(r["timings"]["cluster_start"] for r in rs), run,
                     median(r["task_cpu"] for r in rs), median(r["task_cpu"] / r["timings"]["run"] for r in rs),
                     base_wall / wall, base_run / run])
    def pct(r: dict, key: str):
        return None if r["cpu_share"] is None else 100 * r["cpu_share"][key]

    per_run = [[i + 1, r["workers"], r["done"], len(r["failed"]), r["wall"], r["timings"]["run"],
                r["task_seconds"], r["task_cpu"], f"{r['load'][0]:.1f} → {r['load'][1]:.1f}",
                pct(r, "busy"), pct(r, "steal"), pct(r, "idle"),
                f"{len(r['same'])}/{len(reference)}"] for i, r in enumerate(order)]
    failures = sorted({e["input"] + ": " + (e["error"] or e["status"]) for r in order for e in r["failed"]})
    digests = sorted({r["code_digest"] for r in order})
    snapshot = os.environ.get(SNAPSHOT_ENV)

    command = f"multinmf batch '$MULTINMF_DATA/psb/off/*.off' --out OUT -k {args.k} --workers N --quiet"
    text = [
        "# Batch segmentation: 1 vs 2 Dask workers",
        "",
        common.provenance(),
        f"Every run is `{command}` (in-process, through `multinmf.batch.run_batch`) into a fresh "
        f"temporary directory: {n_models} PSB models (3.3k–50k faces), k = {args.k}, default "
        f"parameters ({DEFAULTS['resolution']}, proxy {DEFAULTS['proxy_faces']} faces, graph-cut "
        f"refinement, seed {DEFAULTS['random_state']}), a `LocalCluster` "
        "of N processes with one thread each (BLAS capped to one thread in every task), tasks "
        f"submitted largest file first. {args.repeats} run(s) per worker count, interleaved. "
        + (f"Code: a snapshot of `{snapshot}` (package sources sha256 prefix), so every run used "
           "the same code." if snapshot else
           f"Code: the working tree (sources sha256 prefix {', '.join(digests)}).")
        + (" **The package sources changed between runs; the label comparison is not meaningful.**"
           if len(digests) > 1 else ""),
        "",
        "## Summary (medians over the runs of each worker count)",
        "",
        common.markdown_table(
            ["workers", "runs", "wall s", "cluster start s", "segmenting s", "Σ task CPU s",
             "task CPU / segmenting s", "speed-up (wall)", "speed-up (segmenting)"],
            rows, digits=[0, 0, 1, 1, 1, 1, 2, 2, 2]),
        "`wall` is the whole command (scan, cluster start, all tasks, shutdown); `segmenting` is "
        "from the first submission to the last result; `Σ task CPU s` adds the CPU seconds of the "
        "worker processes over all tasks (load, segment, write): the work itself, the same for "
        "every worker count; `task CPU / segmenting s` is the number of cores the batch actually "
        f"got (at most N). Speed-ups are relative to {base} worker(s).",
        "",
        "## Every run",
        "",
        common.markdown_table(
            ["run", "workers", "done", "failed", "wall s", "segmenting s", "Σ task wall s",
             "Σ task CPU s", "load average before → after", "busy %", "stolen %", "idle %",
             "labels equal to run 1"],
            per_run, digits=[0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 0]),
        f"The machine is a VM with {os.cpu_count()} virtual cores, shared with other jobs. `busy`, "
        "`stolen` and `idle` split the machine's CPU time during the run (all processes, from "
        "`/proc/stat`): `stolen` is time the hypervisor gave to other guests while a virtual core "
        "wanted to run; a load average above the core count means other processes of this machine "
        "competed for the cores. Both stretch wall times whatever the worker count.",
        "",
    ]
    differing = [r for r in order if r["differ"]]
    if differing:
        text += ["Models whose labels differ from run 1: "
                 + "; ".join(f"run {order.index(r) + 1}: {', '.join(r['differ'])}" for r in differing), ""]
    if failures:
        text += ["Failed meshes:", "", *[f"- {line}" for line in failures], ""]
    common.write_markdown(args.out, "\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
