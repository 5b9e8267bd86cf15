"""The Princeton Segmentation Benchmark protocol.

For a model, a segmentation is compared with every human segmentation of that model and the
scores are averaged; the dataset score is the unweighted mean over models and a category score the
mean over its models. A method that takes k is run once per distinct segment count among the
model's human segmentations, and each human segmentation is compared with the run of its own
count (the runs of one model share their distances and affinity). The "Human" row scores every
human segmentation against the other humans of the same model (leave-one-out).
"""

from __future__ import annotations

import csv
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .errors import MultinmfError, ParameterError, failure_message
from .fileio import atomic_open
from .formats import load_mesh
from .formats.seg import read_seg_of
from .mesh import Mesh
from .metrics import compare

#: Metrics reported, in table order (benchmark names).
METRICS = ("cd", "hd", "rm", "rf", "ri", "gce", "lce")
HEADERS = {"cd": "CD", "hd": "HD", "rm": "Rm", "rf": "Rf", "ri": "RI", "gce": "GCE", "lce": "LCE"}


@dataclass(frozen=True)
class Model:
    """One benchmark model: its mesh file and its human segmentations."""

    id: str
    category: str
    mesh_path: Path
    seg_paths: tuple[Path, ...]


def discover(psb: Path, models: Sequence[str] | None = None) -> list[Model]:
    """Models of a benchmark folder (``models.tsv``, ``off/N.off``, ``seg/N/N_j.seg``).

    Parameters
    ----------
    psb : Path
        The benchmark folder.
    models : sequence of str, optional
        Model ids to keep (default all, in ``models.tsv`` order).
    """
    table = psb / "models.tsv"
    if not table.is_file():
        raise MultinmfError(f"{table}: benchmark model list not found (expected models.tsv in --psb)")
    with open(table, newline="") as handle:
        rows = [row for row in csv.reader(handle, delimiter="\t") if row and not row[0].startswith("#")]
    if rows and not rows[0][0].isdigit():
        rows = rows[1:]
    found = [Model(row[0], row[1] if len(row) > 1 else "", psb / "off" / f"{row[0]}.off",
                   tuple(sorted((psb / "seg" / row[0]).glob(f"{row[0]}_*.seg"), key=_seg_number)))
             for row in rows]
    if models is not None:
        known = {model.id: model for model in found}
        missing = [m for m in models if m not in known]
        if missing:
            raise ParameterError(f"{table}: unknown model id(s) {', '.join(missing)}")
        found = [known[m] for m in models]
    return found


def _seg_number(path: Path) -> int:
    return int(path.stem.rsplit("_", 1)[1]) if path.stem.rsplit("_", 1)[1].isdigit() else 0


def mean_scores(scores: list[dict[str, float | None]]) -> dict[str, float | None]:
    """Mean of each metric over ``scores``, ignoring undefined (None) values."""
    out = {}
    for key in METRICS:
        values = [s[key] for s in scores if s.get(key) is not None]
        out[key] = float(np.mean(values)) if values else None
    return out


def human_scores(model: Model, mesh: Mesh) -> dict[str, float | None]:
    """Leave-one-out score of the model's human segmentations against each other."""
    humans = [read_seg_of(path, mesh)[mesh.face_origin] for path in model.seg_paths]
    pairs = [compare(mesh.vertices, mesh.faces, a, b)
             for i, a in enumerate(humans) for j, b in enumerate(humans) if i != j]
    return mean_scores(pairs)


def _source_labels(mesh: Mesh, labels: np.ndarray, path: Path) -> np.ndarray:
    if len(labels) != mesh.n_source_faces:
        raise MultinmfError(f"{path}: {len(labels)} labels for {mesh.n_source_faces} faces")
    return labels[mesh.face_origin]


SegmentFn = Callable[[Mesh, list[int]], dict[int, np.ndarray]]


#: How ``evaluate`` chooses k: ``protocol``, one run per distinct human segment count, each human
#: segmentation scored against the run of its count; ``mode``, one run at the most common human
#: count (as a user who knows the part count would run it); ``auto``, the method chooses. With
#: one run, every human segmentation is scored against it.
K_MODES = ("protocol", "mode", "auto")


def mode_k(counts: Sequence[int]) -> int:
    """The most frequent of the human segment ``counts`` (the smaller one on ties)."""
    if not len(counts):
        raise ValueError("no human segment counts")
    values, tally = np.unique(np.asarray(counts), return_counts=True)
    return int(values[np.argmax(tally)])


def evaluate_model(model: Model, run: SegmentFn, k_mode: str = "protocol") -> dict[str, Any]:
    """Run a method on a model with the values of k of ``k_mode`` (:data:`K_MODES`) and score it.

    Parameters
    ----------
    model : Model
    run : callable
        ``run(mesh, ks) -> {k: labels}``, labels per file face. For ``-k auto`` it ignores
        ``ks`` and returns one entry, which is scored against every human segmentation.
    k_mode : str
        One of :data:`K_MODES`.

    Returns
    -------
    dict
        ``id``, ``category``, ``faces``, ``k`` (the values run), ``regions`` (the regions of each
        result, counted in its labels), ``human_k`` (the range of the human segment counts,
        ``"min-max"``), the metrics, ``seconds``.
    """
    mesh = load_mesh(model.mesh_path)
    humans = [read_seg_of(path, mesh) for path in model.seg_paths]  # all checked before the run
    if not humans:
        raise MultinmfError(f"{model.mesh_path}: no human segmentations found")
    truths = [human[mesh.face_origin] for human in humans]
    counts = [len(np.unique(h)) for h in humans]
    start = time.perf_counter()
    results = run(mesh, [mode_k(counts)] if k_mode == "mode" else sorted(set(counts)))
    seconds = time.perf_counter() - start
    scores = []
    for truth, path, count in zip(truths, model.seg_paths, counts):
        labels = results[count] if count in results else next(iter(results.values()))
        scores.append(compare(mesh.vertices, mesh.faces, _source_labels(mesh, labels, path), truth))
    return {"id": model.id, "category": model.category, "faces": mesh.n_source_faces,
            "k": ",".join(str(k) for k in results),
            "regions": ",".join(str(len(np.unique(labels))) for labels in results.values()),
            "human_k": f"{min(counts)}-{max(counts)}",
            **mean_scores(scores), "seconds": seconds}


def segmenter(k_mode: str, hierarchical: bool = False, **params: Any) -> SegmentFn:
    """The ``run`` function of :func:`evaluate_model` for the pipeline with ``params``; with
    ``hierarchical``, the segmentations of the values of k nest (:func:`multinmf.api.segment_nested`;
    for ``auto`` the chosen level is the flat run's, so it changes nothing)."""
    from .api import segment, segment_many, segment_nested

    def run(mesh: Mesh, ks: list[int]) -> dict[int, np.ndarray]:
        if k_mode == "auto":
            result = segment(mesh, None, "auto", **params)
            return {result.n_segments: result.labels}
        results = (segment_nested(mesh, None, ks, **params).segmentations if hierarchical
                   else segment_many(mesh, None, ks, **params))
        return {r.n_segments: r.labels for r in results}

    return run


def evaluate_models(models: Iterable[Model], run: SegmentFn, cache_dir: Path, k_mode: str = "protocol"
                    ) -> tuple[list[dict[str, Any]], dict[str, dict[str, float | None]]]:
    """Every model's row (:func:`evaluate_model`) and the human scores of those that succeeded.

    A model that fails in any way (its mesh or a human segmentation cannot be read or does not
    match, the segmentation or the human scores fail) gets a row with ``id``, ``category`` and
    ``error`` (one line naming the file) instead of scores; the others are still evaluated.

    Parameters
    ----------
    models : iterable of Model
    run : callable
        As for :func:`evaluate_model`.
    cache_dir : Path
        Where the human scores are cached (:func:`human_table`).
    k_mode : str
        As for :func:`evaluate_model`.
    """
    rows, human = [], {}
    for model in models:
        try:
            row = evaluate_model(model, run, k_mode)
            human[model.id] = human_table([model], cache_dir)[model.id]
        except Exception as err:  # one bad model must never stop the benchmark
            message = " ".join(failure_message(str(model.mesh_path), err).split())  # one line, no tabs
            row = {"id": model.id, "category": model.category, "error": message}
        rows.append(row)
    return rows, human


def human_table(models: list[Model], cache_dir: Path) -> dict[str, dict[str, float | None]]:
    """Human scores per model, cached by the content of the model's files."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    out = {}
    for model in models:
        digest = hashlib.sha256()
        for path in (model.mesh_path, *model.seg_paths):
            digest.update(path.read_bytes())
        cache = cache_dir / f"human_{model.id}_{digest.hexdigest()[:16]}.json"
        if cache.is_file():
            out[model.id] = json.loads(cache.read_text())
            continue
        out[model.id] = human_scores(model, load_mesh(model.mesh_path))
        with atomic_open(cache) as handle:
            json.dump(out[model.id], handle)
    return out


def summarise(rows: list[dict[str, Any]], human: dict[str, dict[str, float | None]], title: str,
              chosen_k: bool = False) -> str:
    """Markdown summary: overall and per-category means of the method and of the humans.

    With ``chosen_k`` (``-k auto``) it also counts the models whose region count lies within
    the range of their human segment counts.
    """
    done = [r for r in rows if "error" not in r]
    lines = [f"# {title}", "", f"{len(done)} of {len(rows)} models segmented.", "",
             "| category | models | " + " | ".join(HEADERS[m] for m in METRICS) + " | human RI | seconds |",
             "|---|---:|" + "---:|" * (len(METRICS) + 2)]
    groups = [("**all**", done)] + [(c, [r for r in done if r["category"] == c])
                                    for c in sorted({r["category"] for r in done})]
    for name, group in groups:
        if not group:
            continue
        means = mean_scores(group)
        human_ri = mean_scores([human[r["id"]] for r in group])["ri"]
        cells = " | ".join(_fmt(means[m]) for m in METRICS)
        seconds = sum(r["seconds"] for r in group)
        lines.append(f"| {name} | {len(group)} | {cells} | {_fmt(human_ri)} | {seconds:.1f} |")
    human_all = mean_scores([human[r["id"]] for r in done]) if done else {m: None for m in METRICS}
    lines.append("| Human (leave-one-out) | " + f"{len(done)} | " + " | ".join(_fmt(human_all[m]) for m in METRICS) + " | | |")
    if chosen_k and done:
        inside = sum(_k_in_range(r) for r in done)
        lines += ["", f"Regions within the range of the model's human segment counts: {inside} of "
                  f"{len(done)} models ({100 * inside / len(done):.0f} %)."]
    failed = [r for r in rows if "error" in r]
    if failed:
        lines += ["", "Failed models:", ""] + [f"- {r['id']}: {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


def _k_in_range(row: dict[str, Any]) -> bool:
    low, high = (int(v) for v in row["human_k"].split("-"))
    return low <= int(row["regions"]) <= high


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value:.3f}"


def write_per_model(path: Path, rows: list[dict[str, Any]]) -> None:
    columns = ["id", "category", "faces", "k", "regions", "human_k", *METRICS, "seconds", "error"]
    with atomic_open(path) as handle:
        handle.write("\t".join(columns) + "\n")
        for row in rows:
            cells = [row.get(c) for c in columns]
            handle.write("\t".join("" if c is None else (f"{c:.6f}" if isinstance(c, float) else str(c))
                                   for c in cells) + "\n")
