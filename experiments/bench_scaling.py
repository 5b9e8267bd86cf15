"""Speed benchmark: whole ``multinmf segment`` runs of this checkout against a baseline commit,
or against itself with other options.

Rows (``--rows``, default ``psb,psb42full,bunny1m,bunny4m,big10m``; ``--with-42m`` adds ``big42m``,
``--with-ooc`` the out-of-core rows ``horse2m_ooc,big10m_ooc,big42m,big42m_2gib,big42m_workers``):

- ``psb``: every shared PSB model (``$MULTINMF_DATA/psb``; ``--models`` for a subset) at k = its
  most common human segment count; the row's time is the median over models of the per-model
  medians;
- ``psb42full``: PSB model 42 decimated to 5,000 faces (:func:`multinmf.decimate.decimate`, made
  in the work folder), ``--resolution full -k 6``;
- ``bunny1m``, ``bunny4m``: ``stanford-bunny.obj`` subdivided 2 and 3 times
  (``trimesh.remesh.subdivide``: 1.1M and 4.4M faces), ``-k 8``;
- ``big10m``, ``big42m``: the bunny and the horse side by side, each subdivided 3 (10.65M faces)
  or 4 times (42.6M), made by ``$MULTINMF_DATA/../tools/make_big.py``, ``-k 8``; the baseline
  runs the 10.65M mesh with ``--max-memory 16GiB`` (its default budget refuses it), the new code
  with the default options; ``big42m`` runs the new code only (out of core, since 42.6M faces are
  over what fits in the default 4GiB);
- ``big42m_2gib``: the 42.6M mesh with ``--max-memory 2GiB``, new code only;
- rows that compare two option sets of this checkout (no baseline), the row's options against its
  second set:

  - ``horse2m_ooc``: ``horse.ply`` subdivided twice (1.55M faces), ``-k 8``, out of core
    (``--out-of-core --max-memory 2GiB --tile-faces 400000``) against in memory
    (``--max-memory 16GiB``);
  - ``big10m_ooc``: the 10.65M mesh, ``-k 8``, ``--max-memory 2GiB`` (out of core by itself)
    against in memory (``--max-memory 16GiB``);
  - ``big42m_workers``: the 42.6M mesh, ``-k 8``, ``--workers 2`` against ``--workers 1`` (each a
    local Dask cluster refining the tiles), both with the same tiles (:data:`SHARED_TILES`: about
    the default run's, in a 9 GiB budget), so that the labels must be identical.

  Their report gives both sets' times, peaks and tile counts (``out_of_core.tiles`` of the JSON),
  the ratio of the second set's wall and ``refine`` seconds to the first's, and the Rand index of
  the two label files.

Built meshes are kept in ``$MULTINMF_CACHE/bench`` (default ``~/.cache/multinmf/bench``).

The baseline (``--baseline REF``; default the commit recorded by the previous results file,
else ``HEAD``) is exported with ``git archive REF | tar -x`` into a temporary folder (the
checkout's git state is not touched) and run as ``PYTHONPATH=FOLDER python -m multinmf segment``;
the new code (and the second option set of a comparing row) runs the same way with
``PYTHONPATH=<repo>``, all from a scratch folder, each with its bytecode compiled first. Every
case runs ``--repeats`` times per version, the second version (baseline or second option set)
and new alternating (the second first on odd repeats, new first on even ones), so that both see
the same machine load. Per run: wall seconds (process start to exit), peak memory, the per-stage
seconds of the JSON summary and its tile count (out of core); per case: the Rand index of the two
``.seg`` files (agreement, 1 = same partition) and whether they are identical.

Peak memory is the largest sum of the resident sets of the run's whole process tree (the Dask
worker processes of ``--workers`` included), sampled every 50 ms (:func:`common.run_measured`), or
the kernel's peak (VmHWM) of its main process if higher. A cgroup's ``memory.peak`` would be exact,
but this machine's cgroup v2 hierarchy has no memory controller
(``/sys/fs/cgroup/unified/cgroup.controllers`` lists ``hugetlb`` only; memory is on the v1
hierarchy, owned by the session's runner), so the bench samples.

The report goes to ``experiments/results/scaling.md`` (written atomically at the end); finished
cases are kept in a checkpoint in the cache, so that ``--resume`` continues an interrupted run.

Usage::

    python experiments/bench_scaling.py [--rows psb,psb42full,...] [--with-42m] [--with-ooc]
        [--models 1,2] [--repeats 3] [--psb-repeats N] [--baseline REF | --no-baseline] [--timeout S]
        [--resume] [--output FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

#: Bump when the recipe of the horse test meshes (:func:`build_mesh`) changes.
RECIPE = "v1"
GIB = 1024**3
MIB = 1024**2
DEFAULT_ROWS = ("psb", "psb42full", "bunny1m", "bunny4m", "big10m")
#: The rows ``--with-ooc`` adds: out of core, against in memory or at another worker count.
OOC_ROWS = ("horse2m_ooc", "big10m_ooc", "big42m", "big42m_2gib", "big42m_workers")
#: Rows whose new-code wall times give the log-log slope of time against faces.
SLOPE_ROWS = ("bunny1m", "bunny4m", "big10m")
#: The out-of-core targets allow a peak this much over the ``--max-memory`` budget.
BUDGET_SLACK = 1.1
#: Names of the versions a row runs: this checkout, the baseline commit, this checkout with the
#: row's second option set (``Row.compare_options``); the report lists them in this order.
VERSIONS = ("new", "baseline", "compare")


@dataclass(frozen=True)
class Row:
    """One row of the benchmark: a mesh recipe, its k and its options.

    The row's second version is the baseline commit (``with_baseline``), or, when
    ``compare_options`` is set, this checkout run with ``compare_options`` instead of ``options``
    (``with_baseline`` is then unused); ``label`` and ``compare_label`` name the two option sets
    in the report.
    """

    name: str
    title: str
    k: int | None  #: None: each PSB model's most common human count
    options: tuple[str, ...] = ()
    baseline_options: tuple[str, ...] = ()
    with_baseline: bool = True
    compare_options: tuple[str, ...] | None = None
    label: str = "new"
    compare_label: str = "compared"

    @property
    def second(self) -> str | None:
        """Name of the row's second version: ``"compare"``, ``"baseline"`` or None (new only)."""
        if self.compare_options is not None:
            return "compare"
        return "baseline" if self.with_baseline else None

    def options_of(self, version: str) -> tuple[str, ...]:
        """The options of the runs of ``version`` (one of :data:`VERSIONS`)."""
        return {"new": self.options, "baseline": self.baseline_options, "compare": self.compare_options}[version]


BIG4 = "make_big.py 4 (bunny + horse, subdivided 4 times)"
BIG3 = "make_big.py 3 (bunny + horse, subdivided 3 times)"
#: The second option set of the out-of-core rows: in memory, within a budget the mesh fits.
AGAINST_IN_MEMORY = {"compare_options": ("--max-memory", "16GiB"), "label": "out of core",
                     "compare_label": "in memory"}
#: Tiles of the workers row for both worker counts, so the same labels: about those of the default
#: run in one process (10.47M faces with their halos), within a budget that holds two at once
#: (9 GiB: 11.7M each). (At the default budget 2 workers get tiles of 4.69M faces, mostly halo.)
SHARED_TILES = ("--max-memory", "9GiB", "--tile-faces", "10400000")
ROWS = {row.name: row for row in (
    Row("psb", "shared PSB models", None),
    Row("psb42full", "PSB 42 decimated to 5,000 faces", 6, ("--resolution", "full"), ("--resolution", "full")),
    Row("bunny1m", "stanford-bunny.obj subdivided twice", 8),
    Row("bunny4m", "stanford-bunny.obj subdivided 3 times", 8),
    Row("big10m", BIG3, 8, (), ("--max-memory", "16GiB")),
    Row("big42m", BIG4, 8, with_baseline=False),
    Row("horse2m_ooc", "horse.ply subdivided twice", 8,
        ("--out-of-core", "--max-memory", "2GiB", "--tile-faces", "400000"), **AGAINST_IN_MEMORY),
    Row("big10m_ooc", BIG3, 8, ("--max-memory", "2GiB"), **AGAINST_IN_MEMORY),
    Row("big42m_2gib", BIG4, 8, ("--max-memory", "2GiB"), with_baseline=False),
    Row("big42m_workers", BIG4, 8, ("--workers", "2", *SHARED_TILES), compare_options=("--workers", "1", *SHARED_TILES),
        label="2 workers", compare_label="1 worker"),
)}


@dataclass(frozen=True)
class Case:
    """One mesh of a row, run at one k."""

    row: Row
    id: str
    mesh: Path
    k: int
    category: str = ""


@dataclass(frozen=True)
class Version:
    """A version of the package: the folder put on ``PYTHONPATH``."""

    name: str  #: one of :data:`VERSIONS`
    source: Path

    def env(self) -> dict[str, str]:
        return {**os.environ, "PYTHONPATH": str(self.source)}

    def prepare(self, scratch: Path) -> None:
        """Compile the package's bytecode, as an installed package has it (Python may not be
        allowed to write it: ``PYTHONDONTWRITEBYTECODE``), then exit unless ``python -m multinmf``
        from ``scratch`` imports the package of ``source``."""
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(self.source / "multinmf")], check=True)
        out = subprocess.run([sys.executable, "-c", "import multinmf; print(multinmf.__file__)"],
                             env=self.env(), cwd=scratch, capture_output=True, text=True)
        found = out.stdout.strip()
        if out.returncode != 0 or not Path(found).resolve().is_relative_to(self.source.resolve()):
            sys.exit(f"bench_scaling: the {self.name} code imports {found or out.stderr.strip()}, "
                     f"not the package of {self.source}")


# ---------------------------------------------------------------------------------------------
# Test meshes
# ---------------------------------------------------------------------------------------------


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
    """``source`` subdivided, then decimated to exactly ``n_faces`` faces (``large_meshes.py``'s
    horse; double coordinates, since float32 would merge the near-coincident vertices quadric
    decimation leaves on the planes of a subdivided mesh). Built on first use, then cached."""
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


def decimated_model(psb: Path, model_id: str, n_faces: int, folder: Path) -> Path:
    """PSB model ``model_id`` decimated to about ``n_faces`` faces, as a PLY in ``folder``."""
    from multinmf.decimate import decimate
    from multinmf.formats import load_mesh, write_mesh

    mesh = load_mesh(psb / "off" / f"{model_id}.off")
    path = folder / f"psb{model_id}_{n_faces}.ply"
    write_mesh(path, *decimate(mesh.vertices, mesh.faces, n_faces))
    return path


def subdivided(source: Path, times: int, cache: Path) -> Path:
    """``source`` subdivided ``times`` times (4 faces per face each time, as ``make_big.py``
    loads and subdivides it), a float32 binary PLY in ``cache``, built on first use."""
    import trimesh

    from multinmf.formats import write_mesh

    path = cache / f"{source.stem}_subdivided{times}.ply"
    if not path.exists():
        stopwatch = common.Stopwatch()
        mesh = trimesh.load(source, process=False, force="mesh")
        V, F = mesh.vertices, mesh.faces
        for _ in range(times):
            V, F = trimesh.remesh.subdivide(V, F)
        write_mesh(path, V, F)
        common.log(f"built {path} ({len(F):,} faces) in {stopwatch():.0f} s")
    return path


def make_big(times: int, cache: Path) -> Path:
    """The bunny and the horse each subdivided ``times`` times, by the shared ``make_big.py``."""
    path = cache / f"make_big_{times}.ply"
    if not path.exists():
        tool = common.data_root().parent / "tools" / "make_big.py"
        if not tool.is_file():
            sys.exit(f"bench_scaling: {tool} not found (it makes the big meshes; set MULTINMF_DATA)")
        stopwatch, tmp = common.Stopwatch(), path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            subprocess.run([sys.executable, str(tool), str(common.data_root() / "meshes"), str(times),
                            str(tmp)], check=True, stdout=subprocess.DEVNULL)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        common.log(f"built {path} in {stopwatch():.0f} s")
    return path


def psb_cases(models: str | None) -> list[Case]:
    """The PSB models (``--models`` ids or all), each at its most common human segment count."""
    row, cases = ROWS["psb"], []
    for model in common.load_models(common.parse_ids(models)):
        counts = common.segment_counts([common.read_seg(path) for path in model.seg_paths])
        cases.append(Case(row, f"psb:{model.id}", model.mesh_path.resolve(), common.mode_k(counts),
                          model.category))
    return cases


def cases_of(row: Row, args: argparse.Namespace, cache: Path, work: Path) -> list[Case]:
    if row.name == "psb":
        return psb_cases(args.models)
    meshes = common.data_root() / "meshes"
    mesh = {"psb42full": lambda: decimated_model(common.require_psb(), "42", 5000, work),
            "bunny1m": lambda: subdivided(meshes / "stanford-bunny.obj", 2, cache),
            "bunny4m": lambda: subdivided(meshes / "stanford-bunny.obj", 3, cache),
            "horse2m_ooc": lambda: subdivided(meshes / "horse.ply", 2, cache),
            "big10m": lambda: make_big(3, cache),
            "big10m_ooc": lambda: make_big(3, cache),
            "big42m": lambda: make_big(4, cache),
            "big42m_2gib": lambda: make_big(4, cache),
            "big42m_workers": lambda: make_big(4, cache)}[row.name]()
    return [Case(row, row.name, mesh.resolve(), row.k)]  # the runs start in a scratch folder


# ---------------------------------------------------------------------------------------------
# Runs
# ---------------------------------------------------------------------------------------------


def run_case_once(version: Version, case: Case, folder: Path, timeout: float) -> tuple[dict, Path | None]:
    """One ``multinmf segment`` run: the measured record, and the ``.seg`` it wrote (None on failure)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {suffix: folder / f"out.{suffix}" for suffix in ("ply", "seg", "json")}
    for path in out.values():
        path.unlink(missing_ok=True)
    command = [sys.executable, "-m", "multinmf", "segment", str(case.mesh), "-k", str(case.k),
               "-o", str(out["ply"]), "--seg", str(out["seg"]), "--json", str(out["json"]), "--quiet",
               *case.row.options_of(version.name)]
    run = common.run_measured(command, env=version.env(), cwd=folder, timeout=timeout)
    record = {"wall": run.wall, "cpu": run.cpu, "peak": run.peak, "tree_peak": run.tree_peak,
              "max_rss": run.max_rss}
    if run.returncode != 0:
        lines = run.stderr.strip().splitlines() or [f"exit {run.returncode}"]
        return {**record, "error": f"exit {run.returncode}: {lines[-1]}"}, None
    summary = json.loads(out["json"].read_text())
    record.update(timings=summary.get("timings", {}), faces=summary.get("n_faces"),
                  regions=summary.get("n_regions"), band_faces=summary.get("band_faces"),
                  tiles=summary.get("out_of_core", {}).get("tiles"),
                  seg=hashlib.sha1(out["seg"].read_bytes()).hexdigest())
    return record, out["seg"]


def measure_case(case: Case, versions: list[Version], repeats: int, work: Path, timeout: float) -> dict:
    """Every repeat of ``case`` for every version (alternating), with the labels' agreement.

    ``versions`` is ``[new]`` or ``[second, new]`` (the second version runs first on odd repeats).
    """
    runs: dict[str, list[dict]] = {v.name: [] for v in versions}
    kept: dict[str, Path] = {}
    for repeat in range(repeats):
        for version in versions if repeat % 2 == 0 else versions[::-1]:
            record, seg = run_case_once(version, case, work / version.name, timeout)
            runs[version.name].append(record)
            if seg is not None and version.name not in kept:
                kept[version.name] = seg.replace(work / f"{version.name}.seg")
            state = record.get("error") or f"{record['wall']:.2f} s, {record['peak'] / MIB:.0f} MiB"
            common.log(f"{case.id} k={case.k} repeat {repeat + 1}/{repeats} {version.name}: {state}")
    result = {"id": case.id, "row": case.row.name, "category": case.category, "k": case.k,
              "mesh": str(case.mesh), "runs": runs, "rand": None, "identical": None,
              "unrepeatable": [name for name, rs in runs.items() if len({r["seg"] for r in rs if "seg" in r}) > 1]}
    if len(kept) == 2:
        old, new = (common.read_seg(kept[version.name]) for version in versions)
        result["identical"] = bool(np.array_equal(old, new))
        result["rand"] = common.rand_agreement(old, new) if len(old) == len(new) else None
    for path in kept.values():
        path.unlink()
    return result


@dataclass
class Summary:
    """Medians of one version over a case's runs, or over a row's cases (of the case medians)."""

    wall: float | None = None
    walls: list[float] = field(default_factory=list)
    peak: float | None = None  #: median peak, bytes
    worst_peak: float | None = None  #: largest peak of any run, bytes
    stages: dict[str, float] = field(default_factory=dict)
    faces: list[int] = field(default_factory=list)
    tiles: list[int] = field(default_factory=list)  #: out of core: tiles of each case (JSON ``out_of_core``)
    errors: list[str] = field(default_factory=list)


def summarise_case(runs: list[dict]) -> Summary:
    good = [r for r in runs if "error" not in r]
    errors = [r["error"] for r in runs if "error" in r]
    if not good or errors:
        return Summary(errors=errors or ["no run"])
    names = list(dict.fromkeys(name for r in good for name in r["timings"]))
    return Summary(statistics.median(r["wall"] for r in good), [r["wall"] for r in good],
                   statistics.median(r["peak"] for r in good), max(r["peak"] for r in good),
                   {n: statistics.median(r["timings"].get(n, 0.0) for r in good) for n in names},
                   [good[0]["faces"]], [good[0]["tiles"]] if good[0].get("tiles") is not None else [])


def summarise_row(cases: list[Summary]) -> Summary:
    """The median over cases of their medians (the worst peak is the worst of any run)."""
    good = [c for c in cases if not c.errors]
    errors = [e for c in cases for e in c.errors]
    if not good:
        return Summary(errors=errors or ["no case"])
    names = list(dict.fromkeys(name for c in good for name in c.stages))
    return Summary(statistics.median(c.wall for c in good), [w for c in good for w in c.walls],
                   statistics.median(c.peak for c in good), max(c.worst_peak for c in good),
                   {n: statistics.median(c.stages.get(n, 0.0) for c in good) for n in names},
                   [f for c in good for f in c.faces], [t for c in good for t in c.tiles], errors)


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


def recorded_commit(path: Path) -> str | None:
    """The measured code's commit written by a previous run into ``path``, if any."""
    if not path.is_file():
        return None
    found = re.search(r"next run's default baseline\): `([0-9a-f]{40})`", path.read_text())
    return found.group(1) if found else None


def slope(faces: list[int], seconds: list[float]) -> float:
    """Least-squares slope of log(seconds) against log(faces)."""
    return float(np.polyfit(np.log(faces), np.log(seconds), 1)[0])


def targets(rows: dict[str, dict[str, Summary]], results: list[dict]) -> list[list[str]]:
    """``[target, new, second version, PASS/FAIL/not run]`` of issue 17's targets, and of the 42M
    (issue 18) and out-of-core rows when they ran (new: the row's options; second version: the
    baseline, or the row's second option set)."""
    def cell(summary: Summary | None, what: str) -> str:
        if summary is None:
            return "–"
        if summary.wall is None:
            return f"failed: {summary.errors[0]}"
        failed = f" ({len(summary.errors)} failed)" if summary.errors else ""
        return (f"{summary.wall:.2f} s{failed}" if what == "wall" else f"{summary.worst_peak / MIB:.0f} MiB")

    def measured(summary: Summary | None) -> str:
        """Wall median and worst peak, or why there are none."""
        if summary is None or summary.wall is None:
            return cell(summary, "wall")
        return f"{cell(summary, 'wall')}, {cell(summary, 'peak')}"

    def check(name: str, text: str, seconds: float | None, memory: float | None = None) -> list[str]:
        new, old = rows.get(name, {}).get("new"), rows.get(name, {}).get("baseline")
        if new is None:
            return [text, "–", "–", "not run"]
        ok = (not new.errors and (seconds is None or new.wall <= seconds)
              and (memory is None or new.worst_peak <= memory))
        if memory is None:
            return [text, cell(new, "wall"), cell(old, "wall"), "PASS" if ok else "FAIL"]
        return [text, measured(new), measured(old), "PASS" if ok else "FAIL"]

    def out_of_core_check(name: str, text: str, min_rand: float, memory: float) -> list[str]:
        """The row's options (out of core: the JSON has tiles) against its second set (in memory):
        Rand index of the labels at least ``min_rand``, out-of-core peak at most ``memory``."""
        first, second = rows[name]["new"], rows[name]["compare"]
        rands = [r["rand"] for r in results if r["row"] == name]
        rand = min(rands) if rands and None not in rands else None
        ok = (not first.errors and bool(first.tiles) and first.worst_peak <= memory
              and rand is not None and rand >= min_rand)
        return [text, f"{measured(first)}, {tiles_text(first)} tiles, Rand index {common.fmt(rand, 4)}",
                measured(second), "PASS" if ok else "FAIL"]

    def refine_speedup_check(name: str, text: str, minimum: float) -> list[str]:
        """The second option set's ``refine`` seconds over the row options' at least ``minimum``,
        with the same labels."""
        first, second = rows[name]["new"], rows[name]["compare"]
        refine, whole = (stage_ratio(first, second, stage) for stage in ("refine", "wall"))
        identical = labels_identical(name)

        def seconds(summary: Summary) -> str:
            if summary.wall is None:
                return cell(summary, "wall")
            return f"refine {stage_cell(summary, 'refine')} s, whole run {measured(summary)}"

        return [text, f"{seconds(first)}; ratio refine {common.fmt(refine, 2)}, whole run {common.fmt(whole, 2)}, "
                      + identical_text(identical),
                seconds(second), "PASS" if refine is not None and refine >= minimum and identical else "FAIL"]

    def labels_identical(name: str) -> bool | None:
        """Whether the row's two versions wrote the same labels in every case (None: not compared)."""
        same = [r["identical"] for r in results if r["row"] == name]
        return None if not same or None in same else all(same)

    def identical_text(identical: bool | None) -> str:
        return {True: "identical", False: "labels differ", None: "not compared"}[identical]

    table = [check("psb", "PSB models: median of the per-model medians <= 2.0 s", 2.0)]
    full = check("psb42full", "PSB 42 at 5,000 faces, `--resolution full -k 6`: <= 5 s, labels identical", 5.0)
    if full[3] != "not run":
        same = labels_identical("psb42full")
        full[1] += ", " + identical_text(same)
        full[3] = "PASS" if full[3] == "PASS" and same else "FAIL"
    table.append(full)
    table.append(check("bunny1m", "1.1M faces: <= 6 s, peak <= 1 GiB", 6.0, GIB))
    table.append(check("big10m", "10.65M faces with the default options: <= 60 s, peak <= 4 GiB", 60.0, 4 * GIB))
    sized = [rows[n]["new"] for n in SLOPE_ROWS if n in rows and not rows[n]["new"].errors]
    ends = [rows.get(n, {}).get("new") for n in (SLOPE_ROWS[0], SLOPE_ROWS[-1])]
    if all(s is not None and not s.errors for s in ends):
        fit = slope([s.faces[0] for s in sized], [s.wall for s in sized])
        olds = [rows[n].get("baseline") for n in SLOPE_ROWS if n in rows]
        old_fit = (slope([s.faces[0] for s in olds], [s.wall for s in olds])
                   if all(s is not None and not s.errors for s in olds) and len(olds) >= 2 else None)
        table.append(["log-log slope of wall time, 1.1M to 10.65M faces <= 1.05", f"{fit:.3f}",
                      common.fmt(old_fit), "PASS" if fit <= 1.05 else "FAIL"])
    else:
        table.append(["log-log slope of wall time, 1.1M to 10.65M faces <= 1.05", "–", "–", "not run"])
    optional = {
        "big42m": lambda: check("big42m", "42.6M faces (issue 18), default options: <= 600 s, "
                                          "peak <= 4 GiB", 600.0, 4 * GIB),
        "horse2m_ooc": lambda: out_of_core_check(
            "horse2m_ooc", "1.55M faces out of core (2GiB, 400,000-face tiles) against in memory: "
                           "Rand index >= 0.99, peak <= 2 GiB × 1.1", 0.99, 2 * GIB * BUDGET_SLACK),
        "big10m_ooc": lambda: out_of_core_check(
            "big10m_ooc", "10.65M faces out of core (`--max-memory 2GiB`) against in memory: "
                          "Rand index >= 0.99, peak <= 2 GiB × 1.1", 0.99, 2 * GIB * BUDGET_SLACK),
        "big42m_2gib": lambda: check("big42m_2gib", "42.6M faces, `--max-memory 2GiB`: peak <= 2 GiB × 1.1",
                                     None, 2 * GIB * BUDGET_SLACK),
        "big42m_workers": lambda: refine_speedup_check(
            "big42m_workers", "42.6M faces, `--workers 2` against `--workers 1`: refine seconds "
                              "1 worker / 2 workers >= 1.6, labels identical", 1.6),
    }
    table += [make() for name, make in optional.items() if name in rows]
    return table


def run_cells(summary: Summary | None) -> list[str]:
    """Wall median (runs), median peak in MiB."""
    if summary is None:
        return ["–", "–"]
    if summary.wall is None:
        return [f"failed: {summary.errors[0]}", "–"]
    runs = ", ".join(f"{w:.2f}" for w in summary.walls) if len(summary.walls) <= 5 else f"{len(summary.walls)} runs"
    failed = f"; {len(summary.errors)} failed: {summary.errors[0]}" if summary.errors else ""
    return [f"{summary.wall:.2f} ({runs}{failed})", f"{summary.peak / MIB:.0f}"]


def stage_cell(summary: Summary, stage: str) -> str:
    """Median seconds of one stage (``wall``: of the whole process)."""
    if summary.wall is None:
        return "–"
    return f"{summary.wall if stage == 'wall' else summary.stages.get(stage, 0.0):.2f}"


def faces_of(*summaries: Summary | None) -> list[int]:
    """Face counts of the first summary that has them."""
    return next((s.faces for s in summaries if s is not None and s.faces), [])


def faces_text(faces: list[int]) -> str:
    """One face count, or the range of several."""
    return f"{faces[0]:,}" if len(faces) == 1 else f"{min(faces):,}–{max(faces):,}" if faces else "–"


def tiles_text(summary: Summary | None) -> str:
    """The out-of-core tile counts of a summary's cases (``–``: in memory, or failed)."""
    if summary is None or not summary.tiles:
        return "–"
    return ", ".join(str(n) for n in dict.fromkeys(summary.tiles))


def stage_ratio(first: Summary | None, second: Summary | None, stage: str) -> float | None:
    """``second``'s median seconds of ``stage`` (``wall``: of the whole process) over ``first``'s."""
    if first is None or second is None or first.errors or second.errors:
        return None
    a, b = (s.wall if stage == "wall" else s.stages.get(stage) for s in (first, second))
    return b / a if a and b is not None else None


def ratio(old: Summary | None, new: Summary | None) -> str:
    """``old``'s wall median over ``new``'s (``–`` when either failed or is missing)."""
    return common.fmt(stage_ratio(new, old, "wall"), 2)


def agreement(results: list[dict]) -> tuple[str, str]:
    """Rand index (the lowest, if several cases) and how many label files were identical."""
    rands = [r["rand"] for r in results if r["rand"] is not None]
    same = [r["identical"] for r in results if r["identical"] is not None]
    if not same:
        return "–", "–"
    low = f"{min(rands):.4f}" if rands else "–"
    return (low if len(results) == 1 else f"min {low}, median {statistics.median(rands):.4f}",
            f"{sum(same)}/{len(same)}")


def baseline_table(by_row: dict[str, list[dict]], rows: dict[str, dict[str, Summary]]) -> list[list]:
    """The table of the rows run against the baseline, or by the new code alone."""
    table = []
    for name, items in by_row.items():
        row, new, old = ROWS[name], rows[name].get("new"), rows[name].get("baseline")
        ks = sorted({r["k"] for r in items})
        options = " ".join(row.options) + (f" (baseline: {' '.join(row.baseline_options) or 'defaults'})"
                                           if row.second == "baseline" and row.baseline_options != row.options
                                           else "")
        title = f"{row.title} ({len(items)})" if name == "psb" else row.title
        k_text = str(ks[0]) if len(ks) == 1 else f"{ks[0]}–{ks[-1]}"
        table.append([name, title, faces_text(faces_of(new, old)), k_text, options or "–", *run_cells(new),
                      tiles_text(new), *run_cells(old), ratio(old, new), *agreement(items)])
    return table


def comparison_table(by_row: dict[str, list[dict]], rows: dict[str, dict[str, Summary]]) -> list[list]:
    """The table of the rows that compare two option sets of this checkout."""
    table = []
    for name, items in by_row.items():
        row, first, second = ROWS[name], rows[name]["new"], rows[name]["compare"]
        table.append([name, row.title, faces_text(faces_of(first, second)), row.k,
                      f"{row.label}: {' '.join(row.options) or 'defaults'}", *run_cells(first), tiles_text(first),
                      f"{row.compare_label}: {' '.join(row.compare_options) or 'defaults'}", *run_cells(second),
                      tiles_text(second), common.fmt(stage_ratio(first, second, "wall"), 2),
                      common.fmt(stage_ratio(first, second, "refine"), 2), *agreement(items)])
    return table


def stage_table(rows: dict[str, dict[str, Summary]]) -> str:
    """Median seconds of every JSON stage (and the whole process's wall), one column per row."""
    names = list(dict.fromkeys(n for versions in rows.values() for s in versions.values() for n in s.stages))
    stage_rows = []
    for stage in names + ["wall"]:
        stage_rows.append([stage, *(" / ".join(stage_cell(s, stage) for s in versions.values())
                                    for versions in rows.values())])
    columns = [name if ROWS[name].second != "compare" else
               f"{name} ({ROWS[name].label} / {ROWS[name].compare_label})" for name in rows]
    return common.markdown_table(["stage", *columns], stage_rows)


def report(results: list[dict], setup: dict) -> str:
    by_row: dict[str, list[dict]] = {}
    for result in results:
        by_row.setdefault(result["row"], []).append(result)
    cases = {r["id"]: {v: summarise_case(runs) for v, runs in r["runs"].items()} for r in results}
    rows = {name: {v: summarise_row([cases[r["id"]][v] for r in items]) for v in VERSIONS
                   if v in items[0]["runs"]} for name, items in by_row.items()}
    compared = {name: items for name, items in by_row.items() if ROWS[name].second == "compare"}
    against_baseline = {name: items for name, items in by_row.items() if name not in compared}
    load_before, load_after = setup["load_before"], setup["load_after"]
    lines = ["# Speed benchmark: whole `multinmf segment` runs, this checkout against a baseline", "",
             common.provenance(setup["snapshot"]).rstrip(), "",
             f"Commit of the measured code (the next run's default baseline): `{setup['head']}`.", "",
             (f"Baseline: git `{setup['baseline']}` (`--baseline {setup['baseline_ref']}`), exported with "
              "`git archive` and run as `PYTHONPATH=EXPORT python -m multinmf segment …`; the new code runs "
              "as `PYTHONPATH=<repo> python -m multinmf segment …`." if setup["baseline"] else
              "Baseline: none (`--no-baseline`)."), ""]
    if compared:
        lines += [f"The rows {', '.join(f'`{name}`' for name in compared)} compare two option sets of this "
                  "checkout instead (both run as the new code; see \"Option sets compared\").", ""]
    lines += [f"Each case ran {setup['repeats']} time(s) per version (each PSB model {setup['psb_repeats']}), "
              "old and new alternating; times are "
              "wall seconds of the whole process (interpreter start to exit), medians. Command: "
              "`multinmf segment MESH -k K -o out.ply --seg out.seg --json out.json --quiet [options]`. "
              "Peak memory: the largest sum of the resident sets (VmRSS) of the run's process tree (Dask "
              "workers included), sampled every 50 ms (this machine's cgroup v2 has no memory controller, "
              "so no `memory.peak`), or the kernel's peak (VmHWM) of its main process if higher; the "
              "targets use the worst run. Tiles: `out_of_core.tiles` of the JSON summary (– in memory).", "",
              f"Machine: {platform.platform()}, Python {platform.python_version()}, {os.cpu_count()} CPUs; "
              f"load average (1, 5, 15 min) {' '.join(f'{x:.2f}' for x in load_before)} before, "
              f"{' '.join(f'{x:.2f}' for x in load_after)} after; {setup['elapsed'] / 60:.1f} min in all.", "",
              "## Targets", ""]
    lines.append(common.markdown_table(["target", "new (row options)", "baseline (or second option set)", "result"],
                                       targets(rows, results)))
    if against_baseline:
        lines += ["## Rows", "",
                  "`baseline/new` is the ratio of the wall medians; the Rand index compares the two "
                  "versions' `.seg` files (1 = the same partition).", ""]
        lines.append(common.markdown_table(
            ["row", "mesh", "faces", "k", "options", "new wall s (runs)", "new peak MiB", "new tiles",
             "baseline wall s (runs)", "baseline peak MiB", "baseline/new", "Rand index", "identical"],
            baseline_table(against_baseline, rows)))
    if compared:
        lines += ["## Option sets compared", "",
                  "This checkout with the row's options (first) and with its second option set; the ratios "
                  "are the second set's median seconds over the first's, of the whole process (`wall`) and "
                  "of the `refine` stage (out of core: refining the tiles); the Rand index compares the two "
                  "sets' `.seg` files.", ""]
        lines.append(common.markdown_table(
            ["row", "mesh", "faces", "k", "first", "wall s (runs)", "peak MiB", "tiles", "second",
             "wall s (runs)", "peak MiB", "tiles", "second/first wall", "second/first refine", "Rand index",
             "identical"], comparison_table(compared, rows)))
    unrepeatable = [f"{r['id']} ({', '.join(r['unrepeatable'])})" for r in results if r["unrepeatable"]]
    lines += [f"Labels that differed between the repeats of a case: {', '.join(unrepeatable)}." if unrepeatable
              else "Each version wrote the same labels in every repeat of a case.", ""]
    lines += ["## Stages (median seconds from the JSON summary: new / baseline, or first / second option set)",
              "", "Some stages time parts of others (e.g. `choose_k`), so they need not add up to the "
              "whole process's `wall`.", ""]
    lines.append(stage_table(rows))
    psb = by_row.get("psb", [])
    if psb:
        lines += ["## PSB models", ""]
        model_rows = []
        for r in psb:
            new, old = cases[r["id"]].get("new"), cases[r["id"]].get("baseline")
            faces = faces_of(new, old)
            model_rows.append([r["id"].split(":")[1], r["category"], faces[0] if faces else None, r["k"],
                               *run_cells(new), *run_cells(old), ratio(old, new),
                               common.fmt(r["rand"], 4),
                               "–" if r["identical"] is None else "yes" if r["identical"] else "no"])
        lines.append(common.markdown_table(["model", "category", "faces", "k", "new wall s (runs)", "new peak MiB",
                                            "baseline wall s (runs)", "baseline peak MiB", "baseline/new",
                                            "Rand index", "identical"], model_rows))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------


def export_baseline(ref: str, folder: Path) -> str:
    """Export commit ``ref`` of the repository into ``folder`` (``git archive | tar -x``); its sha."""
    sha = common.git("rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}")
    if not sha:
        sys.exit(f"bench_scaling: --baseline {ref}: not a commit of {common.REPO}")
    folder.mkdir(parents=True)
    archive = subprocess.Popen(["git", "archive", sha], cwd=common.REPO, stdout=subprocess.PIPE)
    untar = subprocess.run(["tar", "-x", "-C", str(folder)], stdin=archive.stdout)
    archive.stdout.close()
    if archive.wait() != 0 or untar.returncode != 0:
        sys.exit(f"bench_scaling: cannot export {ref} ({sha}) with git archive")
    return sha


def versions_of(row: Row, versions: dict[str, Version]) -> list[Version]:
    """The versions ``row`` runs: ``[second, new]``, or ``[new]`` when it has no second version or
    its baseline is not run (``--no-baseline``)."""
    second = versions.get(row.second) if row.second is not None else None
    return [versions["new"]] if second is None else [second, versions["new"]]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", default=",".join(DEFAULT_ROWS),
                        help=f"rows, comma separated, of {', '.join(ROWS)} (default {','.join(DEFAULT_ROWS)}; "
                             "the rows ending in _ooc and big42m_workers compare two option sets of this "
                             "checkout, not the baseline)")
    parser.add_argument("--with-42m", action="store_true", help="add the 42.6M-face row (new code only)")
    parser.add_argument("--with-ooc", action="store_true",
                        help=f"add the out-of-core rows {', '.join(OOC_ROWS)} (new code only: out of core "
                             "against in memory, 2 Dask workers against 1, or alone; the 42.6M rows take "
                             "minutes per run)")
    parser.add_argument("--models", default=None, help="PSB model ids of the psb row (default all)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per case and version (default 3)")
    parser.add_argument("--psb-repeats", type=int, default=None,
                        help="runs per PSB model and version (default --repeats; the row's median is over "
                             "the models anyway)")
    base = parser.add_mutually_exclusive_group()
    base.add_argument("--baseline", default=None,
                      help="git ref of the baseline (default the commit recorded in --output, else HEAD)")
    base.add_argument("--no-baseline", action="store_true",
                      help="run no baseline (the rows that compare option sets still run both)")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds before a run is killed")
    parser.add_argument("--resume", action="store_true",
                        help="reuse the cases a previous, interrupted run with the same settings finished")
    parser.add_argument("--output", type=Path, default=common.RESULTS / "scaling.md")
    args = parser.parse_args(argv)
    added = (["big42m"] if args.with_42m else []) + (list(OOC_ROWS) if args.with_ooc else [])
    args.rows = list(dict.fromkeys(common.parse_ids(args.rows) + added))
    unknown = [r for r in args.rows if r not in ROWS]
    args.psb_repeats = args.repeats if args.psb_repeats is None else args.psb_repeats
    if unknown or min(args.repeats, args.psb_repeats) < 1:
        parser.error(f"unknown rows {', '.join(unknown)}" if unknown else "--repeats must be at least 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))  # clean up the work folder
    snapshot = common.CodeSnapshot.take()
    cache = common.cache_dir() / "bench"
    cache.mkdir(parents=True, exist_ok=True)
    load_before, stopwatch = os.getloadavg(), common.Stopwatch()
    with tempfile.TemporaryDirectory(prefix="multinmf-bench-") as tmp:
        work = Path(tmp)
        versions = {name: Version(name, common.REPO) for name in ("new", "compare")}
        baseline, ref = None, None
        if not args.no_baseline:
            ref = args.baseline or recorded_commit(args.output) or "HEAD"
            baseline = export_baseline(ref, work / "baseline")
            versions["baseline"] = Version("baseline", work / "baseline")
            common.log(f"baseline {ref} = {baseline[:12]} exported to {work / 'baseline'}")
        for version in versions.values():
            version.prepare(work)
        cases = [case for name in args.rows for case in cases_of(ROWS[name], args, cache, work)]
        output_key = hashlib.sha1(str(args.output.resolve()).encode()).hexdigest()[:10]
        checkpoint = common.Checkpoint(cache / f"checkpoint-{output_key}.jsonl", snapshot.fingerprint,
                                       json.dumps([baseline, args.repeats, args.psb_repeats, args.timeout]))
        done = checkpoint.load() if args.resume else {}
        if not args.resume:
            checkpoint.reset()
        results = []
        for number, case in enumerate(cases, 1):
            result = done.get(case.id)
            if result is None:
                common.log(f"case {number}/{len(cases)}: {case.id} ({case.mesh.name}, k={case.k})")
                repeats = args.psb_repeats if case.row.name == "psb" else args.repeats
                result = measure_case(case, versions_of(case.row, versions), repeats, work, args.timeout)
                checkpoint.add(result)
            results.append(result)
    setup = {"snapshot": snapshot, "head": common.git("rev-parse", "HEAD"), "baseline": baseline,
             "baseline_ref": ref, "repeats": args.repeats, "psb_repeats": args.psb_repeats, "load_before": load_before,
             "load_after": os.getloadavg(), "elapsed": stopwatch()}
    common.write_markdown(args.output, report(results, setup))
    checkpoint.remove()
    return 0


if __name__ == "__main__":
    sys.exit(main())
