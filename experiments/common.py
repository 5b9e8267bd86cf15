"""Shared helpers of the experiment scripts (the only helper module of ``experiments/``).

The Princeton Segmentation Benchmark (PSB) subset lives at ``$MULTINMF_DATA/psb`` (default
``<repo>/../shared/data/psb``)::

    models.tsv          id, category (, human_segmentations)
    off/N.off           the mesh of model N
    seg/N/N_j.seg       human segmentation j of model N (one integer label per file face)

A benchmark model is the package's :class:`multinmf.evaluate.Model` (found by
:func:`multinmf.evaluate.discover`); everything here only reads the data, and experiments write
under ``experiments/results/``. Sections: paths and models; human segmentations and scores; the
shared proxy + affinity of the proxy experiments (:func:`prepare`, :func:`project`,
:func:`score`); parallel runs; reports (provenance, tables, atomic writes, checkpoints);
rendering (matplotlib, imported on first use).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import functools
import importlib.util
import os
import re
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"
if importlib.util.find_spec("multinmf") is None:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

from multinmf import SegmentationSolver  # noqa: E402
from multinmf.errors import MultinmfError  # noqa: E402
from multinmf.evaluate import HEADERS, METRICS, Model, discover, human_table, mean_scores, mode_k  # noqa: E402,F401
from multinmf.formats import load_mesh  # noqa: E402
from multinmf.formats.seg import read_seg  # noqa: E402
from multinmf.graph import DualGraph  # noqa: E402
from multinmf.labels import finalize_labels  # noqa: E402
from multinmf.mesh import Mesh  # noqa: E402
from multinmf.metrics import compare, cut_discrepancy, rand_index_error  # noqa: E402
from multinmf.multires import Proxy  # noqa: E402
from multinmf.params import DEFAULTS  # noqa: E402

# ---------------------------------------------------------------------------------------------
# Paths and models
# ---------------------------------------------------------------------------------------------


def data_root() -> Path:
    """Root of the shared data (``$MULTINMF_DATA`` or ``<repo>/../shared/data``)."""
    return Path(os.environ.get("MULTINMF_DATA", REPO.parent / "shared" / "data"))


def psb_root() -> Path:
    """Directory of the PSB subset."""
    return data_root() / "psb"


def cache_dir() -> Path:
    """``$MULTINMF_CACHE`` (default ``~/.cache/multinmf``): human scores, built test meshes."""
    return Path(os.environ.get("MULTINMF_CACHE", Path.home() / ".cache" / "multinmf"))


def require_psb(psb: Path | None = None) -> Path:
    """``psb`` (default :func:`psb_root`), or exit with a clear message when the data is absent."""
    root = Path(psb) if psb is not None else psb_root()
    if not (root / "models.tsv").is_file() or not (root / "off").is_dir() or not (root / "seg").is_dir():
        sys.exit(f"skipped: PSB data not found at {root} (expected models.tsv, off/, seg/; "
                 "set MULTINMF_DATA to the directory that contains psb/, or pass --psb)")
    return root


def parse_ids(text: str | None) -> list[str] | None:
    """``"1,2,41"`` -> ``["1", "2", "41"]`` (model ids as in ``models.tsv``); None stays None."""
    if not text:
        return None
    return [part for part in re.split(r"[,\s]+", text.strip()) if part]


def load_models(ids: Iterable[str] | None = None, psb: Path | None = None) -> list[Model]:
    """Models of ``models.tsv`` (in file order, or in the order of ``ids``); exits on unknown ids."""
    root = require_psb(psb)
    try:
        return discover(root, None if ids is None else [str(i) for i in ids])
    except MultinmfError as err:
        sys.exit(str(err))


def first_of_each_category(psb: Path | None = None) -> list[Model]:
    """The first model of each category, in ``models.tsv`` order."""
    chosen: dict[str, Model] = {}
    for model in load_models(psb=psb):
        chosen.setdefault(model.category, model)
    return list(chosen.values())


def select_models(psb: Path, models: str | None, first_n: int | None = None) -> list[Model]:
    """``--models`` ids, or the first model of each category (optionally only the first n)."""
    if models:
        return load_models(parse_ids(models), psb)
    chosen = first_of_each_category(psb)
    return chosen[:first_n] if first_n else chosen


def cli_command() -> list[str]:
    """The ``multinmf`` command of this interpreter's environment."""
    script = Path(sys.executable).with_name("multinmf")
    return [str(script)] if script.exists() else [sys.executable, "-m", "multinmf"]


# ---------------------------------------------------------------------------------------------
# Human segmentations and scores
# ---------------------------------------------------------------------------------------------


def human_labels(model: Model, mesh: Mesh, strict: bool = True) -> list[np.ndarray]:
    """The model's human label arrays, one label per file face (in file face order).

    A file whose length does not match the mesh raises ``ValueError`` (``strict``), or is left
    out with a warning.
    """
    humans = []
    for path in model.seg_paths:
        labels = read_seg(path)
        if len(labels) != mesh.n_source_faces:
            if strict:
                raise ValueError(f"{path}: {len(labels)} labels for {mesh.n_source_faces} faces")
            log(f"warning: {path} has {len(labels)} labels for {mesh.n_source_faces} faces; ignored")
            continue
        humans.append(labels)
    return humans


def segment_counts(humans: Sequence[np.ndarray]) -> list[int]:
    """Number of distinct labels of each human segmentation."""
    return [int(len(np.unique(h))) for h in humans]


def score_against_humans(mesh: Mesh, humans: Sequence[np.ndarray], labels: np.ndarray) -> dict[str, float]:
    """Mean of every metric of ``labels`` (evaluated, A) against each human segmentation (B).

    Labels are per file face (:func:`human_labels`); ``cd`` is averaged over the humans for
    which it is defined; the result also holds ``n_humans``.
    """
    if mesh.n_source_faces != mesh.n_faces:
        raise ValueError(f"{mesh.name}: not a triangle mesh; labels are per file face")
    scores: dict[str, list[float]] = {name: [] for name in METRICS}
    for human in humans:
        result = compare(mesh.vertices, mesh.faces, labels, human)
        for name in METRICS:
            if result[name] is not None:
                scores[name].append(float(result[name]))
    out = {name: float(np.mean(values)) if values else float("nan") for name, values in scores.items()}
    out["n_humans"] = len(humans)
    return out


def rand_agreement(a: np.ndarray, b: np.ndarray) -> float:
    """Rand index (agreement, 1 - the benchmark's RI error) of two labellings."""
    return 1.0 - rand_index_error(a, b)


def human_rows(models: list[Model], jobs: int = 1) -> dict[str, dict[str, float | None]]:
    """Human leave-one-out scores per model, from the cache shared with ``multinmf evaluate``."""
    cache = cache_dir()
    log(f"human rows of {len(models)} models (cached in {cache})")
    parts = run_parallel(_human_one, [(model, cache) for model in models], jobs)
    return {model.id: part for model, part in zip(models, parts)}


def _human_one(item: tuple[Model, Path]) -> dict[str, float | None]:
    model, cache = item
    try:
        return human_table([model], cache)[model.id]
    except Exception as err:  # the model's row says it failed; its human row is empty
        log(f"human row of model {model.id}: FAILED ({err})")
        return {m: None for m in METRICS}


# ---------------------------------------------------------------------------------------------
# The proxy experiments: one proxy and one Gaussian affinity per model, shared by every run
# ---------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Prepared:
    """A model's full mesh, its proxy, the proxy's Gaussian affinity and its humans (per triangle).

    ``solver`` is a full-resolution :class:`multinmf.SegmentationSolver` of the proxy mesh with
    the Gaussian affinity: ``solver.segment(k, **overrides)`` factorises the shared affinity
    ``problem`` and returns proxy labels (with the region post-processing on the proxy).
    """

    model: Model
    mesh: Mesh
    graph: DualGraph
    proxy: Proxy
    solver: SegmentationSolver
    humans: list[np.ndarray]
    counts: list[int]
    seconds: float  #: CPU seconds of loading, proxy and affinity

    @property
    def problem(self):
        """The proxy's :class:`multinmf.affinity.AffinityProblem`."""
        return self.solver.problems[0]

    @property
    def ks(self) -> list[int]:
        """The distinct human segment counts (the runs of the k protocol)."""
        return sorted(set(self.counts))

    @property
    def mode_k(self) -> int:
        """The most frequent human segment count (the smaller one on ties)."""
        return mode_k(self.counts)


def prepare(model: Model, proxy_faces: int = DEFAULTS["proxy_faces"]) -> Prepared:
    """Load a model, build its proxy as the pipeline does and the proxy's Gaussian affinity."""
    start = time.process_time()
    mesh = load_mesh(model.mesh_path)
    pipeline = SegmentationSolver(mesh, affinity="gaussian", proxy_faces=proxy_faces)  # graph + proxy
    solver = SegmentationSolver(pipeline.proxy.mesh, resolution="full", affinity="gaussian")
    solver.problems  # the proxy's distances and affinity, computed now (timed)
    humans = [labels[mesh.face_origin] for labels in human_labels(model, mesh)]
    if not humans:
        raise ValueError(f"{model.mesh_path}: no human segmentations")
    return Prepared(model, mesh, pipeline.graph, pipeline.proxy, solver, humans, segment_counts(humans),
                    time.process_time() - start)


def project(prep: Prepared, proxy_labels: np.ndarray, finalize: bool = True) -> np.ndarray:
    """Proxy labels -> labels of every triangle of the full mesh (nearest proxy face).

    With ``finalize`` the pipeline's region post-processing (split disconnected labels, merge
    regions under the pipeline's ``min_region_fraction`` of the area) is applied at full
    resolution.
    """
    labels = np.asarray(proxy_labels)[prep.proxy.nearest]
    if finalize:
        labels = finalize_labels(labels, prep.mesh, prep.graph, split=DEFAULTS["split_regions"],
                                 min_region_fraction=DEFAULTS["min_region_fraction"])
    return labels


def score(prep: Prepared, runs: dict[int, np.ndarray], metrics: Sequence[str] | None = None,
          only_k: int | None = None) -> dict[str, float | None]:
    """The benchmark protocol: each human vs the run of its own count, mean over humans.

    Parameters
    ----------
    runs : dict
        k -> full-resolution triangle labels.
    metrics : sequence of str, optional
        Compute only these (``"ri"`` and/or ``"cd"``, cheap), instead of every metric.
    only_k : int, optional
        Score only the humans with this many segments.
    """
    V, F = prep.mesh.vertices, prep.mesh.faces
    scores = []
    for human, count in zip(prep.humans, prep.counts):
        if only_k is not None and count != only_k:
            continue
        labels = runs[count] if count in runs else runs[min(runs, key=lambda k: abs(k - count))]
        if metrics is None:
            scores.append(compare(V, F, labels, human))
        else:
            row: dict[str, float | None] = {}
            if "ri" in metrics:
                row["ri"] = rand_index_error(labels, human)
            if "cd" in metrics:
                row["cd"] = cut_discrepancy(V, F, labels, human)
            scores.append(row)
    return mean_scores(scores)


def base_parser(description: str, seeds: int, models_help: str | None = None,
                jobs: bool = True) -> argparse.ArgumentParser:
    """The options the proxy experiments share."""
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--psb", type=Path, default=psb_root(),
                        help="benchmark folder (models.tsv, off/, seg/); default $MULTINMF_DATA/psb")
    parser.add_argument("--models", default=None,
                        help=models_help or "comma-separated model ids (default: the first model of "
                                            "each category, in models.tsv order)")
    parser.add_argument("--seeds", type=int, default=seeds, help="number of seeds (0 .. N-1)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    parser.add_argument("--proxy-faces", type=int, default=DEFAULTS["proxy_faces"],
                        help="face count of the decimated proxy (the pipeline's default)")
    if jobs:
        parser.add_argument("--jobs", type=int, default=2,
                            help="worker processes (one model each, single-threaded BLAS)")
    return parser


# ---------------------------------------------------------------------------------------------
# Parallel runs
# ---------------------------------------------------------------------------------------------


def limit_threads(n: int = 1):
    """Limit BLAS/OpenMP threads for the whole process (the machine is shared)."""
    from threadpoolctl import threadpool_limits

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(n))
    return threadpool_limits(n)


def _init_worker() -> None:
    limit_threads(1)


def iter_parallel(fn: Callable[[Any], Any], items: Sequence[Any], jobs: int) -> Iterator[Any]:
    """``fn(item)`` for every item, yielded in order, over ``jobs`` single-threaded processes."""
    if jobs <= 1 or len(items) <= 1:
        yield from map(fn, items)
        return
    import multiprocessing as mp

    with mp.get_context("fork").Pool(min(jobs, len(items)), initializer=_init_worker) as pool:
        yield from pool.imap(fn, items)


def run_parallel(fn: Callable[[Any], Any], items: Sequence[Any], jobs: int) -> list[Any]:
    """``[fn(item) for item in items]``, in order, over ``jobs`` single-threaded processes."""
    return list(iter_parallel(fn, items, jobs))


def failure_row(fn: Callable[[tuple], dict[str, Any]]) -> Callable[[tuple], dict[str, Any]]:
    """Decorate a per-model run ``fn((model, ...))`` so that a failure becomes a row with an
    ``error`` (reported in the table, not fatal)."""
    @functools.wraps(fn)
    def run(item: tuple) -> dict[str, Any]:
        try:
            return fn(item)
        except Exception as err:
            model = item[0]
            log(f"model {model.id}: FAILED ({type(err).__name__}: {err})")
            return {"id": model.id, "category": model.category, "error": f"{type(err).__name__}: {err}"}

    return run


# ---------------------------------------------------------------------------------------------
# Whole-process measurement: wall time and the peak memory of a process tree
# ---------------------------------------------------------------------------------------------

#: Seconds between two samples of the resident sets of a measured process tree.
SAMPLE_SECONDS = 0.05
PAGE_BYTES = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


@dataclass
class ProcessRun:
    """One finished child process and what it cost.

    ``tree_peak`` is the largest sum of the resident sets (``/proc/PID/statm`` resident pages,
    the same figure as ``VmRSS``: anonymous, file-mapped and shared pages) of the process and
    all its descendants, sampled every :data:`SAMPLE_SECONDS`; pages shared by several
    processes of the tree count once per process. ``max_rss`` is the kernel's peak resident set
    of the main process (``VmHWM``, read with the samples; not ``wait4``'s ``ru_maxrss``, which
    counts the pages the child shared with this process between its fork and its exec).
    """

    returncode: int
    wall: float  #: seconds, start to exit
    cpu: float  #: user + system seconds of the process and its reaped descendants
    tree_peak: int  #: bytes
    max_rss: int  #: bytes
    stderr: str

    @property
    def peak(self) -> int:
        """Peak memory of the tree in bytes: the sampled sum, or the exact single-process peak
        when a short spike fell between two samples."""
        return max(self.tree_peak, self.max_rss)


def _children_by_parent() -> dict[int, list[int]]:
    """Child pids of every process (``/proc/PID/stat``; this kernel has no ``task/*/children``)."""
    children: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as handle:
                text = handle.read()
        except OSError:  # exited between the listing and the read
            continue
        parent = int(text[text.rindex(b")") + 2:].split(maxsplit=2)[1])  # comm may hold spaces
        children.setdefault(parent, []).append(int(entry.name))
    return children


def tree_rss(root: int) -> int:
    """Sum of the resident sets of process ``root`` and all its descendants, in bytes."""
    children = _children_by_parent()
    total, stack = 0, [root]
    while stack:
        pid = stack.pop()
        stack.extend(children.get(pid, ()))
        try:
            with open(f"/proc/{pid}/statm", "rb") as handle:
                total += int(handle.read().split()[1]) * PAGE_BYTES
        except (OSError, IndexError):
            continue
    return total


def run_measured(command: Sequence[str], env: dict[str, str] | None = None, cwd: Path | None = None,
                 timeout: float | None = None) -> ProcessRun:
    """Run ``command`` to its end, sampling its process tree's memory; stdout is discarded.

    The child starts a session of its own, so that a run past ``timeout`` seconds, or one whose
    wait is interrupted, is killed with every process it started (and nothing else).
    """
    import signal
    import subprocess
    import tempfile
    import threading

    with tempfile.TemporaryFile() as errors:
        start = time.perf_counter()
        child = subprocess.Popen(list(command), env=env, cwd=cwd, stdin=subprocess.DEVNULL,
                                 stdout=subprocess.DEVNULL, stderr=errors, start_new_session=True)
        done, peak, high_water = threading.Event(), [0], [0]

        def sample() -> None:
            while not done.is_set():
                peak[0] = max(peak[0], tree_rss(child.pid))
                high_water[0] = max(high_water[0], _high_water(child.pid))
                done.wait(SAMPLE_SECONDS)

        def kill() -> None:
            try:
                os.killpg(child.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        timer = threading.Timer(timeout, kill) if timeout else None
        if timer:
            timer.start()
        try:
            _, status, usage = os.wait4(child.pid, 0)
        except BaseException:  # interrupted (Ctrl-C, SIGTERM): the child's session is not ours to leave
            kill()
            os.waitpid(child.pid, 0)
            raise
        wall = time.perf_counter() - start
        done.set()
        if timer:
            timer.cancel()
        sampler.join()
        child.returncode = os.waitstatus_to_exitcode(status)
        errors.seek(0)
        text = errors.read().decode(errors="replace")
    if timer and child.returncode == -signal.SIGKILL and wall >= timeout:
        text += f"\nkilled after the timeout of {timeout:g} s"
    return ProcessRun(child.returncode, wall, usage.ru_utime + usage.ru_stime, peak[0], high_water[0], text)


def _high_water(pid: int) -> int:
    """Peak resident set of process ``pid`` so far (``VmHWM``), in bytes; 0 once it has exited."""
    try:
        with open(f"/proc/{pid}/status", "rb") as handle:
            for line in handle:
                if line.startswith(b"VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


# ---------------------------------------------------------------------------------------------
# Reports
# ---------------------------------------------------------------------------------------------


def log(message: str) -> None:
    """Progress line on stderr."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


class Stopwatch:
    """Wall seconds since creation when called; ``.cpu()`` gives this process's CPU seconds."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.start_cpu = time.process_time()

    def __call__(self) -> float:
        return time.perf_counter() - self.start

    def cpu(self) -> float:
        return time.process_time() - self.start_cpu


def command_line() -> str:
    """The command that is running, relative to the repository when possible."""
    script = Path(sys.argv[0]).resolve()
    try:
        script_text = str(script.relative_to(REPO))
    except ValueError:
        script_text = str(script)
    return " ".join(["python", shlex.quote(script_text), *map(shlex.quote, sys.argv[1:])])


def _now() -> str:
    return _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")


def git(*args: str) -> str | None:
    """Output of ``git ARGS`` in the repository (None when git fails); read-only commands only."""
    import subprocess

    try:  # --no-optional-locks: never take the index lock (others may be using the checkout)
        out = subprocess.run(["git", "--no-optional-locks", *args], cwd=REPO, capture_output=True,
                             text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.rstrip("\n") if out.returncode == 0 else None


def package_files(directory: Path) -> list[tuple[str, Path]]:
    """``(relative posix name, path)`` of every Python source of a package tree, sorted."""
    return sorted((path.relative_to(directory).as_posix(), path) for path in directory.rglob("*.py")
                  if "__pycache__" not in path.parts)


def _package_digests() -> dict[str, str]:
    import hashlib

    return {name: hashlib.sha1(path.read_bytes()).hexdigest()
            for name, path in package_files(REPO / "multinmf")}


@dataclass
class CodeSnapshot:
    """The package source a run used: git commit, uncommitted package files, file digests.

    Take it right after importing the pipeline (Python keeps the modules it loaded, so later
    edits of the files do not affect a running experiment); :meth:`describe` then also lists
    files that changed on disk during the run.
    """

    commit: str | None
    dirty: list[str]
    digests: dict[str, str]

    #: The pipeline's modules, imported by :meth:`take` so that the run keeps the loaded versions.
    MODULES = ("multinmf.api", "multinmf.factorize", "multinmf.multires", "multinmf.refine",
               "multinmf.graphcut", "multinmf.nmf", "multinmf.metrics", "multinmf.spectral",
               "multinmf.formats")

    @classmethod
    def take(cls) -> "CodeSnapshot":
        import importlib

        for name in cls.MODULES:
            try:
                importlib.import_module(name)
            except ImportError:
                pass
        status = git("status", "--porcelain", "--", "multinmf") or ""
        dirty = sorted(line[3:] for line in status.splitlines() if line.strip())
        commit = git("rev-parse", "--short", "HEAD")
        return cls(commit.strip() if commit else None, dirty, _package_digests())

    @property
    def fingerprint(self) -> str:
        """Short hash of the package source (equal fingerprints = identical ``multinmf/**.py``)."""
        import hashlib

        text = "".join(f"{name}:{digest};" for name, digest in sorted(self.digests.items()))
        return hashlib.sha1(text.encode()).hexdigest()[:12]

    def describe(self) -> str:
        text = f"Code: git {self.commit or 'unknown'}, package fingerprint `{self.fingerprint}`"
        text += (f" plus uncommitted changes to {', '.join(f'`{d}`' for d in self.dirty)}."
                 if self.dirty else " (no uncommitted package changes).")
        now = _package_digests()
        changed = sorted(n for n in set(now) | set(self.digests) if now.get(n) != self.digests.get(n))
        if changed:
            text += (f" Package files edited on disk during the run (the run used the versions "
                     f"loaded at its start): {', '.join(f'`{c}`' for c in changed)}.")
        return text


def provenance(snapshot: CodeSnapshot | None = None) -> str:
    """Markdown lines with the command, the date, the package version, the data path and,
    given a :class:`CodeSnapshot`, the code state."""
    import multinmf

    text = (f"Produced by `{command_line()}` on {_now()} (multinmf {multinmf.__version__}, "
            f"data `{psb_root()}`).\n")
    if snapshot is not None:
        text += "\n" + snapshot.describe() + "\n"
    return text


def header(title: str, notes: Sequence[str] = ()) -> list[str]:
    """Title, the command that produced the file and the date (the proxy experiments' reports)."""
    command = " ".join(shlex.quote(a) for a in [Path(sys.executable).name, *sys.argv])
    lines = [f"# {title}", "",
             f"Produced by `{command}` on {_now()} (single-threaded BLAS per process; `seconds` are CPU "
             "seconds of that process, `time.process_time`, which on an idle core equal wall-clock and "
             "stay meaningful on a loaded machine).", ""]
    for note in notes:
        lines += [note, ""]
    return lines


def fmt(value, digits: int = 3) -> str:
    """A table cell: None and non-finite numbers as "–", ints as such, floats with ``digits``."""
    if value is None:
        return "–"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            return "–"
        return f"{value:.{digits}f}"
    return str(value)


def mean_of(values: Iterable[float | None]) -> float | None:
    """Mean of the finite values (None and NaN left out); None when there are none."""
    kept = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(kept)) if kept else None


def nanmean(values: Iterable[float]) -> float:
    """Mean of the values that are not NaN; NaN when there are none."""
    kept = [v for v in values if not np.isnan(v)]
    return float(np.mean(kept)) if kept else float("nan")


def categories(items: Sequence[Any]) -> list[str]:
    """Categories of models (or of result rows with a ``category`` key), in order of appearance."""
    return list(dict.fromkeys(m["category"] if isinstance(m, dict) else m.category for m in items))


def markdown_table(header: Sequence[str], rows: Sequence[Sequence], digits: int | Sequence[int] = 3,
                   align: Sequence[str] | None = None) -> str:
    """A GitHub markdown table; floats get ``digits`` decimals (one int, or one per column)."""
    align = align or ["---" if i == 0 else "---:" for i in range(len(header))]
    per_column = [digits] * len(header) if isinstance(digits, int) else list(digits)
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    for row in rows:
        lines.append("| " + " | ".join(fmt(v, d) for v, d in zip(row, per_column)) + " |")
    return "\n".join(lines) + "\n"


def write_markdown(path: Path, text: str | Sequence[str]) -> Path:
    """Write ``text`` (or lines, joined and ended by one newline) to ``path`` atomically,
    creating the directory, and log it."""
    if not isinstance(text, str):
        text = "\n".join(text).rstrip() + "\n"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    log(f"wrote {path}")
    return path


class Checkpoint:
    """Per-model results appended to a JSON-lines file as they are computed, so that an
    interrupted run can resume (``--resume``): rows are reused only if they were computed with
    the same package code (fingerprint) and the same experiment settings (``key``)."""

    def __init__(self, path: Path, fingerprint: str, key: str) -> None:
        self.path, self.fingerprint, self.key = Path(path), fingerprint, key

    def load(self) -> dict[str, dict]:
        """Rows by model id."""
        import json

        rows: dict[str, dict] = {}
        if not self.path.is_file():
            return rows
        for line in self.path.read_text().splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue  # a line cut short by the interruption
            if entry.get("fingerprint") == self.fingerprint and entry.get("key") == self.key:
                rows[str(entry["row"]["id"])] = entry["row"]
        return rows

    def reset(self) -> None:
        self.path.unlink(missing_ok=True)

    def add(self, row: dict) -> None:
        import json

        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as handle:
            handle.write(json.dumps({"fingerprint": self.fingerprint, "key": self.key,
                                     "row": row}) + "\n")
            handle.flush()
            os.fsync(handle.fileno())

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------
# Rendering (figures.py, hierarchy.py): off-screen matplotlib, imported on first use
# ---------------------------------------------------------------------------------------------

ELEV, AZIM = 20.0, 125.0  #: the fixed camera (degrees): an oblique view from the -depth side
PANEL = (2.0, 2.4)  #: inches per panel
DPI = 80
ZOOM = 1.3  #: mplot3d leaves a wide margin around the box; fill the panel instead


def pyplot():
    """``matplotlib.pyplot`` on the off-screen Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


class View:
    """A fixed orthographic view of one mesh: axis permutation, camera, head-light.

    Longest extent vertical, shortest extent in depth.
    """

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
    """Draw a triangle mesh on a 3-D axis with per-face colours (``rgb`` (m, 3) in [0, 1]),
    flat-shaded with the view's head-light."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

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
    plt = pyplot()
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


def save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, pil_kwargs={"optimize": True})
    pyplot().close(fig)
    log(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB)")


def label_rgb(color_index: np.ndarray) -> np.ndarray:
    """Per-face colour indices -> (m, 3) floats from ``multinmf.colors.label_colors``."""
    from multinmf.colors import label_colors

    palette = label_colors(int(color_index.max()) + 1).astype(float) / 255
    return palette[color_index]


def heat_rgb(values: np.ndarray, cmap: str = "viridis") -> np.ndarray:
    """Values in [0, 1] -> (m, 3) floats."""
    return pyplot().get_cmap(cmap)(np.clip(values, 0, 1))[:, :3]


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
