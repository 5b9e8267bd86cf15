"""Experiment 1: sparse NMF vs the spectral baseline on the same distances and the same k.

For every model: one proxy (``multinmf.multires.build_proxy``, as the default pipeline) and one
affinity (``prepare_affinity`` of the proxy) are shared by both methods; each method is run once
per distinct human segment count (the benchmark's k protocol), its proxy labels are projected to
the full mesh (``labels[proxy.nearest]``, then the pipeline's region post-processing at full
resolution; no boundary refinement, so that the two methods differ only in the factorisation),
and every human segmentation is compared with the run of its own count. Scores are averaged over
humans, then seeds, then models (per category and overall), beside the benchmark's Human row
(leave-one-out, cached as by ``multinmf evaluate``).

This module also holds the helpers the other experiment scripts (``sparsity.py``,
``hierarchy.py``, ``solvers.py``, ``figures.py``) import.

Usage::

    python experiments/nmf_vs_spectral.py [--models 1,21] [--seeds 1] [--jobs 2] [--out DIR]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import shlex
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

from multinmf.affinity import AffinityProblem, prepare_affinity  # noqa: E402
from multinmf.evaluate import Model, discover, human_table, mean_scores  # noqa: E402
from multinmf.graph import DualGraph, dual_graph  # noqa: E402
from multinmf.io import read_seg  # noqa: E402
from multinmf.labels import finalize_labels  # noqa: E402
from multinmf.mesh import Mesh, load_mesh  # noqa: E402
from multinmf.metrics import compare, cut_discrepancy, rand_index_error  # noqa: E402,F401
from multinmf.multires import Proxy, build_proxy  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
#: The pipeline's defaults (``Params.proxy_faces``, ``Params.min_region_fraction``).
PROXY_FACES = 3000
MIN_REGION_FRACTION = 0.005
TABLE_METRICS = ("cd", "hd", "ri", "gce", "lce")
HEADERS = {"cd": "CD", "hd": "HD", "rm": "Rm", "rf": "Rf", "ri": "RI", "gce": "GCE", "lce": "LCE"}


# ---------------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------------


def log(message: str) -> None:
    """Progress line on stderr."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def psb_root() -> Path:
    """``$MULTINMF_DATA/psb`` (default ``<repo>/../shared/data/psb``)."""
    return Path(os.environ.get("MULTINMF_DATA", REPO.parent / "shared" / "data")) / "psb"


def base_parser(description: str, seeds: int, models_help: str | None = None,
                jobs: bool = True) -> argparse.ArgumentParser:
    """The options every experiment shares."""
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--psb", type=Path, default=psb_root(),
                        help="benchmark folder (models.tsv, off/, seg/); default $MULTINMF_DATA/psb")
    parser.add_argument("--models", default=None,
                        help=models_help or "comma-separated model ids (default: the first model of "
                                            "each category, in models.tsv order)")
    parser.add_argument("--seeds", type=int, default=seeds, help="number of seeds (0 .. N-1)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    parser.add_argument("--proxy-faces", type=int, default=PROXY_FACES,
                        help="face count of the decimated proxy (the pipeline's default)")
    if jobs:
        parser.add_argument("--jobs", type=int, default=2,
                            help="worker processes (one model each, single-threaded BLAS)")
    return parser


def select_models(psb: Path, models: str | None, first_n: int | None = None) -> list[Model]:
    """``--models`` ids, or the first model of each category (optionally only the first n)."""
    if not (psb / "models.tsv").is_file():
        sys.exit(f"PSB data not found at {psb} (expected models.tsv, off/, seg/; set MULTINMF_DATA "
                 "to the folder that contains psb/ or pass --psb)")
    if models:
        return discover(psb, [m.strip() for m in models.split(",") if m.strip()])
    seen, chosen = set(), []
    for model in discover(psb):
        if model.category not in seen:
            seen.add(model.category)
            chosen.append(model)
    return chosen[:first_n] if first_n else chosen


@dataclass(eq=False)
class Prepared:
    """A model's full mesh, proxy and shared proxy affinity, and its humans (per triangle)."""

    model: Model
    mesh: Mesh
    graph: DualGraph
    proxy: Proxy
    problem: AffinityProblem
    humans: list[np.ndarray]
    counts: list[int]
    seconds: float  #: CPU seconds of loading, proxy and affinity

    @property
    def ks(self) -> list[int]:
        """The distinct human segment counts (the runs of the k protocol)."""
        return sorted(set(self.counts))

    @property
    def mode_k(self) -> int:
        """The most frequent human segment count (the smaller one on ties)."""
        counts = Counter(self.counts)
        return min(counts, key=lambda k: (-counts[k], k))


def prepare(model: Model, proxy_faces: int = PROXY_FACES) -> Prepared:
    """Load a model, build its proxy as the pipeline does and the proxy's Gaussian affinity."""
    start = time.process_time()
    mesh = load_mesh(model.mesh_path)
    graph = dual_graph(mesh)
    proxy = build_proxy(mesh, graph, proxy_faces, MIN_REGION_FRACTION)
    problem = prepare_affinity(proxy.mesh, affinity="gaussian")
    humans = []
    for path in model.seg_paths:
        labels = read_seg(path)
        if len(labels) != mesh.n_source_faces:
            raise ValueError(f"{path}: {len(labels)} labels for {mesh.n_source_faces} faces")
        humans.append(labels[mesh.face_origin])
    if not humans:
        raise ValueError(f"{model.mesh_path}: no human segmentations")
    counts = [len(np.unique(h)) for h in humans]
    return Prepared(model, mesh, graph, proxy, problem, humans, counts, time.process_time() - start)


def project(prep: Prepared, proxy_labels: np.ndarray, finalize: bool = True) -> np.ndarray:
    """Proxy labels -> labels of every triangle of the full mesh (nearest proxy face).

    With ``finalize`` the pipeline's region post-processing (split disconnected labels, merge
    regions under 0.5 % of the area) is applied at full resolution.
    """
    labels = np.asarray(proxy_labels)[prep.proxy.nearest]
    if finalize:
        labels = finalize_labels(labels, prep.mesh, prep.graph, split=True,
                                 min_region_fraction=MIN_REGION_FRACTION)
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


def rand_agreement(a: np.ndarray, b: np.ndarray) -> float:
    """Rand index (agreement, 1 - the benchmark's RI error) of two labellings."""
    return 1.0 - rand_index_error(a, b)


def human_rows(models: list[Model], jobs: int = 1) -> dict[str, dict[str, float | None]]:
    """Human leave-one-out scores per model, from the cache shared with ``multinmf evaluate``."""
    cache = Path(os.environ.get("MULTINMF_CACHE", Path.home() / ".cache" / "multinmf"))
    log(f"human rows of {len(models)} models (cached in {cache})")
    parts = run_parallel(_human_one, [(model, cache) for model in models], jobs)
    return {model.id: part for model, part in zip(models, parts)}


def _human_one(item: tuple[Model, Path]) -> dict[str, float | None]:
    model, cache = item
    try:
        return human_table([model], cache)[model.id]
    except Exception as err:  # the model's row says it failed; its human row is empty
        log(f"human row of model {model.id}: FAILED ({err})")
        return {m: None for m in ("cd", "hd", "rm", "rf", "ri", "gce", "lce")}


def _init_worker() -> None:
    threadpool_limits(1)


def run_parallel(fn: Callable[[Any], Any], items: Sequence[Any], jobs: int) -> list[Any]:
    """``[fn(item) for item in items]``, in order, over ``jobs`` single-threaded processes."""
    if jobs <= 1 or len(items) <= 1:
        return [fn(item) for item in items]
    import multiprocessing as mp

    with mp.get_context("fork").Pool(min(jobs, len(items)), initializer=_init_worker) as pool:
        return list(pool.imap(fn, items))


def fmt(value: float | None, digits: int = 3) -> str:
    return "–" if value is None or (isinstance(value, float) and not np.isfinite(value)) \
        else f"{value:.{digits}f}"


def mean_of(values: Iterable[float | None]) -> float | None:
    kept = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(kept)) if kept else None


def header(title: str, notes: Sequence[str] = ()) -> list[str]:
    """Title, the command that produced the file and the date."""
    command = " ".join(shlex.quote(a) for a in [Path(sys.executable).name, *sys.argv])
    lines = [f"# {title}", "", f"Produced by `{command}` on "
             f"{_dt.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')} "
             f"(single-threaded BLAS per process; `seconds` are CPU seconds of that process, `time.process_time`, which on an idle core equal wall-clock and stay meaningful on a loaded machine).", ""]
    for note in notes:
        lines += [note, ""]
    return lines


def write_text(path: Path, lines: Sequence[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines).rstrip() + "\n")
    tmp.replace(path)
    log(f"wrote {path}")


def categories(items: Sequence[Any]) -> list[str]:
    """Categories of models (or of result rows with a ``category`` key), in order of appearance."""
    return list(dict.fromkeys(m["category"] if isinstance(m, dict) else m.category for m in items))


# ---------------------------------------------------------------------------------------------
# The experiment
# ---------------------------------------------------------------------------------------------

METHODS = ("nmf", "spectral")


def run_model(item: tuple) -> dict[str, Any]:
    """One model's runs; a failure is reported in the table, not fatal."""
    try:
        return _run_model(item)
    except Exception as err:
        model = item[0]
        log(f"model {model.id}: FAILED ({type(err).__name__}: {err})")
        return {"id": model.id, "category": model.category, "error": f"{type(err).__name__}: {err}"}


def _run_model(item: tuple[Model, list[int], int]) -> dict[str, Any]:
    """Both methods on one model, every seed, the k protocol; scores and seconds."""
    from multinmf.segment import segment_problem

    model, seeds, proxy_faces = item
    prep = prepare(model, proxy_faces)
    out: dict[str, Any] = {"id": model.id, "category": model.category, "faces": prep.mesh.n_faces,
                           "proxy_faces": prep.proxy.mesh.n_faces, "ks": prep.ks,
                           "prep_seconds": prep.seconds}
    for method in METHODS:
        per_seed, seconds = [], []
        for seed in seeds:
            start = time.process_time()
            runs = {k: project(prep, segment_problem(prep.problem, k, method=method, seed=seed).labels)
                    for k in prep.ks}
            seconds.append(time.process_time() - start)
            per_seed.append(score(prep, runs))
        out[method] = mean_scores(per_seed)
        out[f"{method}_seconds"] = float(np.mean(seconds))
    log(f"model {model.id} ({model.category}, {prep.mesh.n_faces} faces, k {prep.ks}): "
        f"RI nmf {fmt(out['nmf']['ri'])} spectral {fmt(out['spectral']['ri'])}")
    return out


def report(rows: list[dict[str, Any]], human: dict[str, dict], seeds: list[int],
           proxy_faces: int = PROXY_FACES) -> list[str]:
    done = [r for r in rows if "error" not in r]
    lines = header("NMF vs spectral on the same distances and the same k", [
        "Each model: one decimated proxy (as the default pipeline, "
        f"{proxy_faces} faces) and one Gaussian affinity shared by both methods; one run per "
        "distinct human segment count (the benchmark's k protocol); proxy labels projected to the "
        "full mesh by nearest proxy face, then the pipeline's region post-processing (no boundary "
        "refinement). Every human segmentation is compared with the run of its own count; scores "
        f"are means over humans, seeds ({', '.join(map(str, seeds))}) and models. All metrics are "
        "errors (lower is better); RI is the Rand index *error*. NMF: default sparsity, NNDSVD "
        "init, HALS; spectral: Liu & Zhang (normalised affinity, top-k eigenvectors, k-means). "
        "`seconds` = mean per model of one seed's runs (factorisation + labels + projection over "
        "all k), excluding the shared proxy + affinity (`prep`)."])
    head = "| category | method | models | " + " | ".join(HEADERS[m] for m in TABLE_METRICS) + " | seconds |"
    lines += [head, "|---|---|---:|" + "---:|" * (len(TABLE_METRICS) + 1)]
    groups = [("**all**", done)] + [(c, [r for r in done if r["category"] == c])
                                    for c in categories(done)]
    for name, group in groups:
        if not group:
            continue
        for method in METHODS:
            means = mean_scores([r[method] for r in group])
            sec = mean_of(r[f"{method}_seconds"] for r in group)
            lines.append(f"| {name} | {method} | {len(group)} | "
                         + " | ".join(fmt(means[m]) for m in TABLE_METRICS) + f" | {fmt(sec, 1)} |")
        hm = mean_scores([human[r["id"]] for r in group])
        prep_sec = mean_of(r["prep_seconds"] for r in group)
        lines.append(f"| {name} | Human | {len(group)} | " + " | ".join(fmt(hm[m]) for m in TABLE_METRICS)
                     + f" | prep {fmt(prep_sec, 1)} |")
    if done:
        wins = {m: sum(r["nmf"][m] is not None and r["spectral"][m] is not None
                       and r["nmf"][m] < r["spectral"][m] for r in done) for m in TABLE_METRICS}
        lines += ["", "Models where NMF has the lower error: " + ", ".join(
            f"{HEADERS[m]} {wins[m]}/{len(done)}" for m in TABLE_METRICS) + "."]
    lines += ["", "## Per model", "",
              "| id | category | faces | proxy | k runs | CD nmf | CD spectral | RI nmf | RI spectral "
              "| human RI | s nmf | s spectral | s prep |",
              "|---:|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['id']} | {r['category']} | failed: {r['error']} |" + " |" * 10)
            continue
        lines.append(f"| {r['id']} | {r['category']} | {r['faces']} | {r['proxy_faces']} | "
                     f"{','.join(map(str, r['ks']))} | {fmt(r['nmf']['cd'])} | {fmt(r['spectral']['cd'])} | "
                     f"{fmt(r['nmf']['ri'])} | {fmt(r['spectral']['ri'])} | {fmt(human[r['id']]['ri'])} | "
                     f"{fmt(r['nmf_seconds'], 1)} | {fmt(r['spectral_seconds'], 1)} | {fmt(r['prep_seconds'], 1)} |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser(__doc__.splitlines()[0], seeds=1)
    args = parser.parse_args(argv)
    threadpool_limits(1)
    models = select_models(args.psb, args.models)
    seeds = list(range(args.seeds))
    log(f"nmf_vs_spectral: {len(models)} models, seeds {seeds}, {args.jobs} jobs")
    rows = run_parallel(run_model, [(m, seeds, args.proxy_faces) for m in models], args.jobs)
    human = human_rows(models, args.jobs)
    write_text(args.out / "nmf_vs_spectral.md", report(rows, human, seeds, args.proxy_faces))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
