"""One k per model (issue 16): do other candidate segmentations, or another way to choose among them, pay?

For every model, at its most common human segment count k, each of the pipeline's two candidate
affinities of the proxy (:func:`multinmf.affinity.prepare_affinities`, ``adaptive``) gives these
candidate proxy segmentations (argmax labels with small fragments absorbed, as the pipeline's
:func:`multinmf.multires.factorize_proxy`):

* ``base``: the pipeline's NMF (NNDSVD start);
* ``seed1``, ``seed2``: NMF from random starts with seeds 1 and 2 (consensus / selection over seeds);
* ``bisect``: recursive rank-2 splitting: start from one region, rank-2 NMF of every region's
  principal block of the affinity, split the region whose new boundary is strongest on the minima
  rule (length-weighted mean of :func:`multinmf.concavity.cut_bend_density` along it), until k;
* ``sweep``: the same recursion, but each region's split is the level set of its rank-2
  membership ratio ``h0 / (h0 + h1)`` (40 area quantiles from 3 % to 97 %) whose cut is most
  concave: a part-size-aware split (a knob can be cut off a large body).

A last lever starts from the pipeline's choice (``base`` by score) and swaps: merge the two regions
of the weakest boundary (:func:`multinmf.concavity.boundary_strengths`), split the region with the
strongest ``bisect`` split, and keep the swap while the weakest boundary grows more than ``t``-fold
(at most :data:`MAX_SWAPS` swaps), for every ``t`` of :data:`SWAP_GAINS`.

A rule picks one candidate per model: the highest :func:`multinmf.factorize.segmentation_score`
(the pipeline's rule between the two affinities), the highest normalised association of the labels
under their own affinity (``na``: mean over regions of within-region affinity over degree), or the
medoid (least summed Rand-index error to the other candidates). The chosen proxy labels are carried
to the full mesh (nearest proxy face + region post-processing, no boundary refinement) and scored
against every human segmentation (RI error, CD). "Choice half" = the first model of each category
in ``models.tsv``, "held-out half" = the others. Writes ``one_k_levers.md``.

Usage::

    python experiments/one_k_levers.py [--models 1,21] [--cache DIR]
"""

from __future__ import annotations

import itertools
import pickle
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from multinmf.affinity import AffinityProblem, degrees  # noqa: E402
from multinmf.api import SegmentationSolver  # noqa: E402
from multinmf.concavity import boundary_strengths, cut_bend_density  # noqa: E402
from multinmf.factorize import PROXY_SVD, PROXY_TOL, factorize, segmentation_score  # noqa: E402
from multinmf.formats import load_mesh  # noqa: E402
from multinmf.labels import absorb_fragments, argmax_labels, finalize_labels, split_disconnected  # noqa: E402
from multinmf.metrics import cut_discrepancy, rand_index_error  # noqa: E402
from multinmf.nmf import sparse_nmf  # noqa: E402
from multinmf.params import Params  # noqa: E402

CANDIDATES = ("base", "seed1", "seed2", "bisect", "sweep")
#: The merge-split swap: the most swaps, and the gains of the weakest boundary that keep a swap.
MAX_SWAPS = 4
SWAP_GAINS = (1.5, 2.0, 2.5, 3.5)
#: Sweep thresholds: area quantiles of a region's membership ratio.
SWEEP_QUANTILES = np.linspace(0.03, 0.97, 40)
#: Rules: name -> (candidates, how one is picked).
RULES = {
    "today: base, by segmentation_score": (("base",), "score"),
    "base + seeds, by score": (("base", "seed1", "seed2"), "score"),
    "base + bisect, by score": (("base", "bisect"), "score"),
    "base + sweep, by score": (("base", "sweep"), "score"),
    "base + bisect + sweep + seeds, by score": (CANDIDATES, "score"),
    "base, by normalised association": (("base",), "na"),
    "base + bisect, by normalised association": (("base", "bisect"), "na"),
    "base + seeds, medoid": (("base", "seed1", "seed2"), "medoid"),
    "all five, medoid": (CANDIDATES, "medoid"),
}


def proxy_labels(problem: AffinityProblem, memberships: np.ndarray, params: Params) -> np.ndarray:
    """Argmax labels with small fragments absorbed, as the pipeline's proxy labels."""
    return absorb_fragments(argmax_labels(memberships), problem.mesh, problem.graph, params.min_region_fraction)


def split_strength(labels: np.ndarray, faces: np.ndarray, side: np.ndarray, problem: AffinityProblem,
                   params: Params, density: np.ndarray, length: np.ndarray):
    """``(strength, faces moved)`` of splitting region ``labels[faces]`` into ``side`` / not, after
    small fragments are absorbed; None when nothing is left to split."""
    cand = labels.copy()
    cand[faces[side]] = labels.max() + 1
    cand = absorb_fragments(cand, problem.mesh, problem.graph, params.min_region_fraction)
    moved = faces[cand[faces] != labels[faces[0]]]
    if len(moved) in (0, len(faces)):
        return None
    inside = np.zeros(len(labels), bool)
    inside[faces] = True
    new = np.zeros(len(labels), bool)
    new[moved] = True
    i, j = problem.graph.pairs.T
    cut = inside[i] & inside[j] & (new[i] != new[j])
    if not cut.any():
        return None
    return float(np.dot(density[cut], length[cut]) / length[cut].sum()), moved


def best_split(labels: np.ndarray, faces: np.ndarray, problem: AffinityProblem, params: Params,
               density: np.ndarray, length: np.ndarray, sweep: bool):
    """The strongest rank-2 split of one region (see the module docstring)."""
    block = problem.affinity[np.ix_(faces, faces)]
    H = sparse_nmf(block, 2, row_scale=1.0 / degrees(block), symmetric=True, tol=PROXY_TOL, svd=PROXY_SVD,
                   seed=params.random_state).memberships
    if not sweep:
        return split_strength(labels, faces, H[1] > H[0], problem, params, density, length)
    ratio = H[0] / H.sum(axis=0)
    order = np.argsort(ratio)
    share = np.cumsum(problem.mesh.face_areas[faces][order])
    thresholds = np.unique(ratio[order][np.searchsorted(share / share[-1], SWEEP_QUANTILES)])
    splits = [split_strength(labels, faces, ratio >= t, problem, params, density, length) for t in thresholds]
    return max((s for s in splits if s is not None), key=lambda s: s[0], default=None)


def recursive_split(problem: AffinityProblem, k: int, params: Params, sweep: bool) -> np.ndarray:
    """(p,) labels of k regions by recursive rank-2 splitting (``bisect`` / ``sweep``)."""
    everywhere = np.ones(len(problem.graph.pairs), bool)
    density, length = cut_bend_density(everywhere, problem.mesh, problem.graph, params.eta, params.angular)
    labels = np.zeros(problem.mesh.n_faces, np.int64)
    splits: dict[int, Any] = {}
    while labels.max() + 1 < k:
        for r in range(labels.max() + 1):
            if r not in splits:
                faces = np.flatnonzero(labels == r)
                splits[r] = (best_split(labels, faces, problem, params, density, length, sweep)
                             if len(faces) >= 8 else None)
        options = [(s[0], r) for r, s in splits.items() if s is not None]
        if not options:
            break
        r = max(options)[1]
        labels[splits.pop(r)[1]] = labels.max() + 1
    return labels


def weakest_pair(labels: np.ndarray, problem: AffinityProblem, params: Params) -> tuple[float, int, int]:
    """``(strength, a, b)``: the weakest boundary between two regions and their labels."""
    regions = split_disconnected(labels, problem.graph)
    pairs, strength, _ = boundary_strengths(regions, problem.mesh, problem.graph, params.eta, params.angular)
    w = int(np.argmin(strength))
    first = np.unique(regions, return_index=True)[1]
    return float(strength[w]), int(labels[first[pairs[w, 0]]]), int(labels[first[pairs[w, 1]]])


def swaps(problem: AffinityProblem, labels: np.ndarray, params: Params) -> list[tuple[np.ndarray, float]]:
    """The merge-split swaps from ``labels`` while the weakest boundary grows: ``(labels, gain)``."""
    every = np.ones(len(problem.graph.pairs), bool)
    density, length = cut_bend_density(every, problem.mesh, problem.graph, params.eta, params.angular)
    labels = np.unique(labels, return_inverse=True)[1]
    out: list[tuple[np.ndarray, float]] = []
    for _ in range(MAX_SWAPS):
        weakest, a, b = weakest_pair(labels, problem, params)
        merged = np.unique(np.where(labels == b, a, labels), return_inverse=True)[1]
        splits = [best_split(merged, faces, problem, params, density, length, sweep=False)
                  for faces in (np.flatnonzero(merged == r) for r in range(merged.max() + 1)) if len(faces) >= 8]
        best = max((s for s in splits if s is not None), key=lambda s: s[0], default=None)
        if best is None:
            break
        swapped = merged.copy()
        swapped[best[1]] = merged.max() + 1
        gain = weakest_pair(swapped, problem, params)[0] / weakest
        if gain <= 1:
            break
        out.append((swapped, gain))
        labels = swapped
    return out


def normalized_association(labels: np.ndarray, problem: AffinityProblem) -> float:
    """Mean over regions of (affinity within the region) / (its faces' degrees)."""
    _, dense = np.unique(labels, return_inverse=True)
    X = np.eye(int(dense.max()) + 1, dtype=np.float32)[dense]
    AX = problem.affinity @ X
    return float(np.mean((X * AX).sum(axis=0) / AX.sum(axis=0)))


def candidates(problem: AffinityProblem, k: int, params: Params) -> list[dict[str, Any]]:
    """Every candidate of one affinity: its proxy labels, features and seconds."""
    def nmf(run_params: Params) -> np.ndarray:
        return proxy_labels(problem, factorize(problem, k, run_params).memberships, params)

    makers = {
        "base": lambda: nmf(params),
        "seed1": lambda: nmf(replace(params, init="random", random_state=1)),
        "seed2": lambda: nmf(replace(params, init="random", random_state=2)),
        "bisect": lambda: recursive_split(problem, k, params, sweep=False),
        "sweep": lambda: recursive_split(problem, k, params, sweep=True),
    }
    out = []
    for name, make in makers.items():
        start = time.perf_counter()
        labels = make()
        seconds = time.perf_counter() - start
        out.append({"name": name, "labels": labels, "seconds": seconds,
                    "score": segmentation_score(labels, problem, k, params.eta, params.angular),
                    "na": normalized_association(labels, problem)})
    return out


def medoid(group: list[dict[str, Any]]) -> dict[str, Any]:
    """The candidate with the least summed Rand-index error to the others."""
    D = np.zeros((len(group), len(group)))
    for a, b in itertools.combinations(range(len(group)), 2):
        D[a, b] = D[b, a] = rand_index_error(group[a]["labels"], group[b]["labels"])
    return group[int(np.argmin(D.sum(axis=1)))]


def model_rows(model: common.Model) -> dict[str, Any]:
    """Per rule: RI error and CD of its choice; per candidate: mean seconds (both affinities)."""
    mesh = load_mesh(model.mesh_path)
    humans = common.human_labels(model, mesh, strict=False)
    k = common.mode_k(common.segment_counts(humans))
    solver = SegmentationSolver(mesh, progress=False)
    nearest = solver.proxy.nearest if solver.proxy.decimated else np.arange(mesh.n_faces)
    cands = [dict(c, problem=n) for n, problem in enumerate(solver.problems)
             for c in candidates(problem, k, solver.params)]
    chosen = {}
    for rule, (names, key) in RULES.items():
        group = [c for c in cands if c["name"] in names]
        chosen[rule] = (medoid(group) if key == "medoid" else max(group, key=lambda c: c[key]))["labels"]
    today = max(range(len(cands)), key=lambda n: cands[n]["score"] if cands[n]["name"] == "base" else -np.inf)
    start = time.perf_counter()
    steps = swaps(solver.problems[cands[today]["problem"]], cands[today]["labels"], solver.params)
    seconds = {name: sum(c["seconds"] for c in cands if c["name"] == name) for name in CANDIDATES}
    seconds["swap"] = time.perf_counter() - start
    for t in SWAP_GAINS:
        kept = [labels for labels, gain in itertools.takewhile(lambda step: step[1] > t, steps)]
        chosen[swap_rule(t)] = kept[-1] if kept else cands[today]["labels"]
    rows = {}
    for rule, proxy in chosen.items():
        labels = mesh.to_source(finalize_labels(proxy[nearest], mesh, solver.graph))
        cds = [cut_discrepancy(mesh.vertices, mesh.faces, labels, h) for h in humans]
        rows[rule] = (float(np.mean([rand_index_error(labels, h) for h in humans])),
                      float(np.mean([c for c in cds if c is not None])))
    return {"id": model.id, "category": model.category, "k": k, "rules": rows, "seconds": seconds}


def swap_rule(t: float) -> str:
    return f"today's choice, then merge-split swaps while the weakest boundary grows > {t:g}x"


def report(results: list[dict[str, Any]], choice_ids: set[str]) -> str:
    halves = {"choice": [r for r in results if r["id"] in choice_ids],
              "held out": [r for r in results if r["id"] not in choice_ids], "all": results}
    costs = {**{rule: names for rule, (names, _) in RULES.items()},
             **{swap_rule(t): ("base", "swap") for t in SWAP_GAINS}}
    table = []
    for rule, names in costs.items():
        row: list[Any] = [rule]
        for group in halves.values():
            row += [np.mean([r["rules"][rule][0] for r in group]), np.mean([r["rules"][rule][1] for r in group])]
        row.append(np.mean([sum(r["seconds"][n] for n in names) for r in results]))
        table.append(row)
    header = ["rule", "choice RI", "choice CD", "held-out RI", "held-out CD", "all RI", "all CD", "s / model"]
    today, swapped = next(iter(RULES)), swap_rule(SWAP_GAINS[1])
    changed = [[r["id"], r["category"], r["k"], "choice" if r["id"] in choice_ids else "held out", *r["rules"][today],
                *r["rules"][swapped]] for r in results if r["rules"][swapped] != r["rules"][today]]
    return "\n".join([
        "# One k per model: candidate segmentations and how to choose among them\n",
        common.provenance(),
        f"{len(results)} models at their most common human count: choice half {len(halves['choice'])}, held-out "
        f"half {len(halves['held out'])}. Projected proxy labels (no refinement) against every human "
        "segmentation. Seconds: the candidates' factorisations over both affinities, one BLAS thread.\n",
        common.markdown_table(header, table, digits=[0, 4, 4, 4, 4, 4, 4, 2]),
        f"\n## The models the swap changes (gain > {SWAP_GAINS[1]:g}x)\n",
        common.markdown_table(["model", "category", "k", "half", "RI today", "CD today", "RI swap", "CD swap"], changed,
                              digits=[0, 0, 0, 0, 3, 3, 3, 3]),
    ]) + "\n"


def main() -> None:
    parser = common.base_parser(__doc__.splitlines()[0], seeds=1, jobs=False,
                                models_help="comma-separated model ids (default: all)")
    parser.add_argument("--cache", type=Path, default=common.cache_dir() / "one_k_levers",
                        help="per-model results are kept here, keyed by the package's code")
    args = parser.parse_args()
    models = common.load_models(common.parse_ids(args.models), args.psb)
    choice_ids = {m.id for m in common.first_of_each_category(args.psb)}
    args.cache.mkdir(parents=True, exist_ok=True)
    fingerprint = common.CodeSnapshot.take().fingerprint
    results = []
    with common.limit_threads(1):
        for model in models:
            path = args.cache / f"{model.id}_{fingerprint}.pkl"
            if not path.is_file():
                path.write_bytes(pickle.dumps(model_rows(model)))
                common.log(f"model {model.id} ({model.category}) done")
            results.append(pickle.loads(path.read_bytes()))
    common.write_markdown(args.out / "one_k_levers.md", report(results, choice_ids))


if __name__ == "__main__":
    main()
