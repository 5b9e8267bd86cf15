"""Shared helpers of the Princeton Segmentation Benchmark (PSB) experiments.

The benchmark subset lives at ``$MULTINMF_DATA/psb`` (default ``<repo>/../shared/data/psb``)::

    models.tsv          id, category (, human_segmentations)
    off/N.off           the mesh of model N
    seg/N/N_j.seg       human segmentation j of model N (one integer label per file face)

Everything here only reads the data; experiments write under ``experiments/results/``.
"""

from __future__ import annotations

import csv
import datetime as _dt
import os
import re
import shlex
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"

#: Metrics averaged by :func:`score_against_humans` (keys of :func:`multinmf.metrics.compare`).
METRICS = ("cd", "hd", "rm", "rf", "ri", "gce", "lce")


def data_root() -> Path:
    """Root of the shared data (``$MULTINMF_DATA`` or ``<repo>/../shared/data``)."""
    return Path(os.environ.get("MULTINMF_DATA", REPO.parent / "shared" / "data"))


def psb_root() -> Path:
    """Directory of the PSB subset."""
    return data_root() / "psb"


def require_psb() -> Path:
    """Return :func:`psb_root`, or exit with a clear message when the data is absent."""
    root = psb_root()
    if not (root / "models.tsv").is_file() or not (root / "off").is_dir() or not (root / "seg").is_dir():
        sys.exit(f"skipped: PSB data not found at {root} (expected models.tsv, off/, seg/; "
                 "set MULTINMF_DATA to the directory that contains psb/)")
    return root


@dataclass
class Model:
    """One benchmark model and its human segmentations (loaded lazily)."""

    id: int
    category: str
    off: Path
    seg_paths: list[Path]
    _mesh: object = field(default=None, repr=False)
    _humans: list | None = field(default=None, repr=False)

    @property
    def mesh(self):
        if self._mesh is None:
            from multinmf.mesh import load_mesh

            self._mesh = load_mesh(self.off)
        return self._mesh

    @property
    def n_faces(self) -> int:
        return self.mesh.n_source_faces

    @property
    def humans(self) -> list[np.ndarray]:
        """Human label arrays (file face order), those whose length matches the mesh."""
        if self._humans is None:
            from multinmf.io import read_seg

            humans = []
            for path in self.seg_paths:
                labels = read_seg(path)
                if len(labels) != self.n_faces:
                    print(f"warning: {path} has {len(labels)} labels for {self.n_faces} faces; "
                          "ignored", file=sys.stderr)
                    continue
                humans.append(labels)
            self._humans = humans
        return self._humans

    def human_segment_counts(self) -> list[int]:
        """Number of distinct labels of each human segmentation."""
        return [int(len(np.unique(h))) for h in self.humans]

    def common_k(self) -> int:
        """Most common segment count among the human segmentations (ties -> the smaller)."""
        counts = Counter(self.human_segment_counts())
        if not counts:
            raise ValueError(f"model {self.id} has no usable human segmentation")
        best = max(counts.values())
        return min(k for k, c in counts.items() if c == best)

    def release(self) -> None:
        """Drop the cached mesh and labels (keeps memory flat over a long run)."""
        self._mesh = None
        self._humans = None


def _seg_index(path: Path) -> int:
    match = re.search(r"_(\d+)$", path.stem)
    return int(match.group(1)) if match else 0


def list_models(ids: Iterable[int] | None = None) -> list[Model]:
    """Models of ``models.tsv`` (in file order, or in the order of ``ids``) with their files."""
    root = require_psb()
    with open(root / "models.tsv", newline="") as handle:
        rows = list(csv.DictReader(handle, delimiter="\t"))
    by_id = {}
    for row in rows:
        mid = int(row["id"])
        segs = sorted((root / "seg" / str(mid)).glob(f"{mid}_*.seg"), key=_seg_index)
        by_id[mid] = Model(mid, row["category"], root / "off" / f"{mid}.off", segs)
    if ids is None:
        return list(by_id.values())
    missing = [i for i in ids if i not in by_id]
    if missing:
        sys.exit(f"unknown model id(s): {', '.join(map(str, missing))}")
    return [by_id[i] for i in ids]


def parse_ids(text: str | None) -> list[int] | None:
    """``"1,2,41"`` -> ``[1, 2, 41]``; None stays None."""
    if not text:
        return None
    return [int(part) for part in re.split(r"[,\s]+", text.strip()) if part]


def score_against_humans(model: Model, labels: np.ndarray) -> dict[str, float]:
    """Mean of every metric of ``labels`` (evaluated, A) against each human segmentation (B).

    ``cd`` is averaged over the humans for which it is defined; the result also holds
    ``n_humans``.
    """
    from multinmf.metrics import compare

    mesh = model.mesh
    if mesh.n_source_faces != mesh.n_faces:
        raise ValueError(f"model {model.id}: not a triangle mesh; labels are per file face")
    scores: dict[str, list[float]] = {name: [] for name in METRICS}
    for human in model.humans:
        result = compare(mesh.vertices, mesh.faces, labels, human)
        for name in METRICS:
            if result[name] is not None:
                scores[name].append(float(result[name]))
    out = {name: float(np.mean(values)) if values else float("nan") for name, values in scores.items()}
    out["n_humans"] = len(model.humans)
    return out


def limit_threads(n: int = 1):
    """Limit BLAS/OpenMP threads for the whole process (the machine is shared)."""
    from threadpoolctl import threadpool_limits

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(n))
    return threadpool_limits(n)


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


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


def _git(*args: str) -> str | None:
    import subprocess

    try:
        out = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.rstrip("\n") if out.returncode == 0 else None


def _package_digests() -> dict[str, str]:
    import hashlib

    return {path.name: hashlib.sha1(path.read_bytes()).hexdigest()
            for path in sorted((REPO / "multinmf").glob("*.py"))}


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

    @classmethod
    def take(cls) -> "CodeSnapshot":
        import importlib

        for name in ("multinmf.segment", "multinmf.multires", "multinmf.refine",
                     "multinmf.graphcut", "multinmf.nmf", "multinmf.metrics", "multinmf.spectral"):
            try:
                importlib.import_module(name)
            except ImportError:
                pass
        status = _git("status", "--porcelain", "--", "multinmf") or ""
        dirty = sorted(line[3:] for line in status.splitlines() if line.strip())
        commit = _git("rev-parse", "--short", "HEAD")
        return cls(commit.strip() if commit else None, dirty, _package_digests())

    @property
    def fingerprint(self) -> str:
        """Short hash of the package source (equal fingerprints = identical ``multinmf/*.py``)."""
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

    now = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    text = (f"Produced by `{command_line()}` on {now} (multinmf {multinmf.__version__}, "
            f"data `{psb_root()}`).\n")
    if snapshot is not None:
        text += "\n" + snapshot.describe() + "\n"
    return text


def fmt(value, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if np.isnan(value):
            return "–"
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence], digits: int | Sequence[int] = 3,
                   align: Sequence[str] | None = None) -> str:
    """A GitHub markdown table; floats get ``digits`` decimals (one int, or one per column)."""
    align = align or ["---" if i == 0 else "---:" for i in range(len(header))]
    per_column = [digits] * len(header) if isinstance(digits, int) else list(digits)
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    for row in rows:
        lines.append("| " + " | ".join(fmt(v, d) for v, d in zip(row, per_column)) + " |")
    return "\n".join(lines) + "\n"


def write_markdown(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` (atomically), creating the directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


class Checkpoint:
    """Per-model results appended to a JSON-lines file as they are computed, so that an
    interrupted run can resume (``--resume``): rows are reused only if they were computed with
    the same package code (fingerprint) and the same experiment settings (``key``)."""

    def __init__(self, path: Path, fingerprint: str, key: str) -> None:
        self.path, self.fingerprint, self.key = Path(path), fingerprint, key

    def load(self) -> dict[int, dict]:
        import json

        rows: dict[int, dict] = {}
        if not self.path.is_file():
            return rows
        for line in self.path.read_text().splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue  # a line cut short by the interruption
            if entry.get("fingerprint") == self.fingerprint and entry.get("key") == self.key:
                rows[int(entry["row"]["id"])] = entry["row"]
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
