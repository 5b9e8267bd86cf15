"""Choosing k by itself (``-k auto``): which rule lands in the humans' range, on held-out models?

For every model, the proxy is segmented for every k of 2..12 as the pipeline does
(:func:`multinmf.multires.factorize_proxy`, default parameters); each segmentation's regions give
features (:func:`multinmf.concavity.boundary_strengths`: the weakest boundary, the length-weighted
20 % quantile of the boundary strengths, and :func:`multinmf.concavity.cut_concavity`, their mean), and
its labels carried to the full mesh (nearest proxy face + region post-processing, no boundary
refinement) are scored against every human segmentation (Rand index error). A rule maps a
model's features to a k. Three families, each with one parameter:

* ``argmax``: the k maximising feature(k) * k ** p;
* ``largest``: the largest k whose feature is at least t;
* ``first drop``: the k before the first k whose feature falls under t;

plus the old eigengap of the proxy's normalised affinity, every constant k, and the oracle
(the best k of each model). The parameter of each family is chosen on the **choice half** (the
first model of each category in ``models.tsv``) to maximise ``in range - 2 * RI`` (``in range``:
the fraction of models whose region count lies within their human segment counts) averaged over
the value and the two grid values on either side (so a lucky spike does not win over a plateau),
and confirmed on the **held-out half** (the other models). A second table rotates that split over
three folds (fold j: the j-th model of each category), choosing on two folds and scoring the
third, so that every model is held out once and the choice rests on two thirds of the models.
Writes ``auto_k.md``.

The region counts and RI here are of the projected proxy labels; ``multinmf evaluate -k auto``
scores the whole pipeline (with refinement) and is what the README reports.

Usage::

    python experiments/auto_k.py [--models 1,21] [--cache DIR] [--jobs 2]
"""

from __future__ import annotations

import functools
import pickle
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from multinmf.api import SegmentationSolver  # noqa: E402
from multinmf.factorize import AUTO_K_MAX, AUTO_K_POWER  # noqa: E402
from multinmf.formats import load_mesh  # noqa: E402
from multinmf.concavity import boundary_strengths, cut_concavity  # noqa: E402
from multinmf.labels import finalize_labels, split_disconnected  # noqa: E402
from multinmf.metrics import rand_index_error  # noqa: E402
from multinmf.multires import factorize_proxy  # noqa: E402
from multinmf.progress import Timer  # noqa: E402
from multinmf.spectral import eigengap_k  # noqa: E402

KS = range(2, AUTO_K_MAX + 1)
FEATURES = ("weakest", "q20", "mean")
FAMILIES = {"argmax": np.round(np.arange(-0.5, 2.001, 0.05), 2),
            "largest": np.round(np.arange(0.5, 3.001, 0.05), 2),
            "first drop": np.round(np.arange(0.5, 3.001, 0.05), 2)}


def model_features(model: common.Model) -> dict[str, Any]:
    """Per k: the features, the projected labels' region count and RI error against the humans."""
    mesh = load_mesh(model.mesh_path)
    humans = common.human_labels(model, mesh, strict=False)
    solver = SegmentationSolver(mesh, progress=False)
    problems = solver.problems
    nearest = solver.proxy.nearest if solver.proxy.decimated else np.arange(mesh.n_faces)
    graph = solver.graph
    rows = {}
    for k in KS:
        _, problem, _, proxy_labels = factorize_proxy(problems, k, solver.params, Timer())
        regions = split_disconnected(proxy_labels, problem.graph)
        _, strength, length = boundary_strengths(regions, problem.mesh, problem.graph, solver.params.eta,
                                                 solver.params.angular)
        labels = mesh.to_source(finalize_labels(proxy_labels[nearest], mesh, graph))
        rows[k] = {"weakest": float(strength.min()) if len(strength) else 0.0,
                   "q20": _low_quantile(strength, length, 0.2),
                   "mean": cut_concavity(regions, problem.mesh, problem.graph, solver.params.eta, solver.params.angular),
                   "regions": int(labels.max()) + 1,
                   "ri": float(np.mean([rand_index_error(labels, h) for h in humans]))}
    counts = common.segment_counts(humans)
    eigengap = eigengap_k(problems[0].affinity, k_max=AUTO_K_MAX)
    return {"id": model.id, "category": model.category, "counts": counts, "k": rows, "eigengap": eigengap}


def _low_quantile(strength: np.ndarray, length: np.ndarray, q: float) -> float:
    """The strength under which a fraction ``q`` of the boundary length lies."""
    if not len(strength):
        return 0.0
    order = np.argsort(strength)
    share = np.cumsum(length[order]) / length.sum()
    return float(strength[order][min(np.searchsorted(share, q), len(order) - 1)])


def rule(family: str, feature: str, value: float) -> Callable[[dict], int]:
    """A model's features -> its k."""
    def pick(features: dict) -> int:
        f = {k: features["k"][k][feature] for k in KS}
        if family == "argmax":
            return max(KS, key=lambda k: f[k] * k ** value)
        if family == "largest":
            return max((k for k in KS if f[k] >= value), default=KS[0])
        k = KS[0]
        while k + 1 in f and f[k + 1] >= value:
            k += 1
        return k
    return pick


def outcome(models: list[dict], pick: Callable[[dict], int]) -> tuple[float, float]:
    """(fraction of models whose region count is in the human range, mean RI error); NaN for none."""
    if not models:
        return float("nan"), float("nan")
    hits, errors = [], []
    for features in models:
        row = features["k"][pick(features)]
        hits.append(min(features["counts"]) <= row["regions"] <= max(features["counts"]))
        errors.append(row["ri"])
    return float(np.mean(hits)), float(np.mean(errors))


def merit(result: tuple[float, float]) -> float:
    return result[0] - 2 * result[1]


def best_value(family: str, feature: str, models: list[dict], reach: int = 2) -> float:
    """The grid value of ``family`` whose merit on ``models``, averaged with ``reach`` grid values
    either side, is highest."""
    values = FAMILIES[family]
    merits = np.array([merit(outcome(models, rule(family, feature, v))) for v in values])
    smoothed = [merits[max(0, n - reach):n + reach + 1].mean() for n in range(len(values))]
    return float(values[int(np.argmax(smoothed))])


def folds(models: list[dict], n_folds: int = 3) -> list[list[dict]]:
    """Fold j: the j-th model of each category (in ``models.tsv`` order); fold 0 is the choice half."""
    seen: dict[str, int] = {}
    split: list[list[dict]] = [[] for _ in range(n_folds)]
    for features in models:
        position = seen.get(features["category"], 0)
        seen[features["category"]] = position + 1
        split[position % n_folds].append(features)
    return split


def three_fold_rows(models: list[dict]) -> list[list]:
    """Per family and feature: the values chosen with each fold held out, and the held-out folds'
    outcomes pooled over all models (every model scored once, by a rule not chosen on it)."""
    split = folds(models)
    rows = []
    for family in FAMILIES:
        for feature in FEATURES:
            chosen, hits, errors = [], [], []
            for held in range(len(split)):
                rest = [m for fold, group in enumerate(split) if fold != held for m in group]
                value = best_value(family, feature, rest)
                chosen.append(f"{value:g}")
                in_range, error = outcome(split[held], rule(family, feature, value))
                hits.append(in_range * len(split[held]))
                errors.append(error * len(split[held]))
            rows.append([f"{family} {feature}", ", ".join(chosen), sum(hits) / len(models), sum(errors) / len(models)])
    return rows


def report(models: list[dict]) -> str:
    choice, *rest = folds(models)
    held = [m for group in rest for m in group]

    def row(name: str, pick: Callable[[dict], int]) -> list:
        results = [outcome(group, pick) for group in (choice, held, models)]
        return [name, *[v for r in results for v in r]]

    rows = []
    for family in FAMILIES:
        for feature in FEATURES:
            best = best_value(family, feature, choice)
            rows.append(row(f"{family} {feature} ({'p' if family == 'argmax' else 't'} = {best:g})",
                            rule(family, feature, best)))
    rows.append(row("eigengap (the old -k auto)", lambda m: m["eigengap"]))
    rows.append(row(f"**default: argmax weakest (p = {AUTO_K_POWER:g})**", rule("argmax", "weakest", AUTO_K_POWER)))
    rows += [row(f"constant k = {k}", lambda m, k=k: k) for k in KS]
    rows.append(row("oracle (each model's best k)", lambda m: min(KS, key=lambda k: m["k"][k]["ri"])))
    header = ["rule", "choice: in range", "choice: RI", "held out: in range", "held out: RI", "all: in range", "all: RI"]

    default = rule("argmax", "weakest", AUTO_K_POWER)
    per_category = []
    for category in dict.fromkeys(m["category"] for m in models):
        group = [m for m in models if m["category"] == category]
        per_category.append([category, ", ".join(str(m["k"][default(m)]["regions"]) for m in group),
                             ", ".join(f"{min(m['counts'])}-{max(m['counts'])}" for m in group),
                             ", ".join(str(m["eigengap"]) for m in group), outcome(group, default)[1]])
    return "\n".join([
        "# Choosing k: rules on held-out models\n",
        common.provenance(),
        f"{len(models)} models: choice half {len(choice)} (the first model of each category), held-out half "
        f"{len(held)}. Region counts and RI error of the projected proxy labels (no refinement), against every "
        "human segmentation. Each family's parameter maximises `in range - 2 RI` on the choice half, averaged "
        "over the value and two grid values either side.\n",
        common.markdown_table(header, rows, digits=[0, 2, 3, 2, 3, 2, 3]),
        "\n## Three folds\n",
        "Fold j holds the j-th model of each category. Each family's parameter is chosen as above on two "
        "folds and scored on the third; the values chosen with fold 0, 1 and 2 held out, and the three "
        "held-out folds' outcomes pooled (every model scored once, by a rule chosen without it).\n",
        common.markdown_table(["rule", "chosen (fold 0, 1, 2 held out)", "held out: in range", "held out: RI"],
                              three_fold_rows(models), digits=[0, 0, 2, 3]),
        "\n## The default rule per category\n",
        common.markdown_table(["category", "regions (auto)", "human counts", "eigengap k", "RI"], per_category,
                              digits=[0, 0, 0, 0, 3]),
    ]) + "\n"


def cached_features(model: common.Model, cache: Path, fingerprint: str) -> dict:
    """:func:`model_features`, kept in ``cache`` under the package's code fingerprint."""
    path = cache / f"{model.id}_{fingerprint}.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes())
    features = model_features(model)
    path.write_bytes(pickle.dumps(features))
    common.log(f"model {model.id} ({model.category}) done")
    return features


def main() -> None:
    parser = common.base_parser(__doc__.splitlines()[0], seeds=1, jobs=True,
                                models_help="comma-separated model ids (default: all)")
    parser.add_argument("--cache", type=Path, default=common.cache_dir() / "auto_k",
                        help="per-model features are kept here, keyed by the package's code")
    args = parser.parse_args()
    models = common.load_models(common.parse_ids(args.models), args.psb)
    args.cache.mkdir(parents=True, exist_ok=True)
    cached = functools.partial(cached_features, cache=args.cache, fingerprint=common.CodeSnapshot.take().fingerprint)
    with common.limit_threads(1):
        features = common.run_parallel(cached, models, args.jobs)
    common.write_markdown(args.out / "auto_k.md", report(features))


if __name__ == "__main__":
    main()
