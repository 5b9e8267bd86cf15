"""From an affinity problem to soft memberships: sparse NMF or the spectral baseline, restarts,
the choice between candidate affinities, and the number of segments k."""

from __future__ import annotations

import numbers
from dataclasses import dataclass, replace
from typing import Any, Callable, Sequence

import numpy as np

from .affinity import AffinityProblem, degrees
from .errors import ParameterError
from .concavity import cut_concavity, weakest_boundary
from .labels import split_disconnected
from .nmf import normalize_memberships, sparse_nmf
from .params import Params
from .progress import progress_bar

#: ``n_segments="auto"``: the k of 2 .. AUTO_K_MAX whose segmentation scores highest on
#: (weakest boundary strength) x k ** AUTO_K_POWER (:func:`choose_k`). The power was chosen on one
#: benchmark model per category and confirmed on the other two, with the thickness term of the local
#: distance (0.7 without it; experiments/README.md, "-k auto").
AUTO_K = "auto"
AUTO_K_MAX = 12
AUTO_K_POWER = 0.8
#: NMF of a multires proxy, where ``tol`` is left to the solver: its labels only start the
#: boundary refinement at full resolution, so the iterations stop at a relative objective
#: decrease of 0.3 % (about 60 % of the solver's 1e-3 iterations; 1e-2 moved some models' labels)
#: and NNDSVD takes its SVD from a randomized range finder (the same singular vectors to four
#: digits from 6 block products instead of ARPACK's ~43 single-vector ones). Full resolution keeps
#: the solver's settings, and its iterations read only the blocks on and above the diagonal of the
#: affinity (``blocked``, :func:`multinmf.nmf.symmetric_matmul`: 0.65x the time of one sgemm at
#: 5000 faces, the same labels on PSB 42 and the synthetic shapes). The proxy keeps BLAS's products:
#: blocked (in square blocks then), its NMF took 0.63x the time on one thread, but with its two
#: candidates factorised at once in threads (:func:`multinmf.forks.thread_map`) whole runs took
#: 1.14x the wall time (PSB 1; probably the GIL, held by the loop over the 78 block pairs of a
#: 3000-face matrix).
PROXY_TOL = 3e-3
PROXY_SVD = "randomized"
#: Its iterations run on a rank-128 approximation of the affinity (:func:`multinmf.nmf.symmetric_low_rank`,
#: within 0.9-1.4 % of it in Frobenius norm on the 3000-face proxies of PSB 1, 62 and 302): three
#: passes over the matrix in all instead of two an iteration (a candidate of PSB 62 at k = 8 on one
#: thread: 0.26 s instead of 0.87 s), the benchmark's RI error within 0.001 (experiments/README.md).
PROXY_RANK = 128


@dataclass(frozen=True, eq=False)
class Factorization:
    """Soft memberships of one rank-k factorisation of an affinity problem.

    Attributes
    ----------
    memberships : (k, m) float32 array
        Columns sum to 1, entries strictly positive (``k + 1`` rows when several components
        share the rank and some get none: see :func:`factorize`).
    basis : (m, k) float32 array or None
        The NMF basis W (None for the spectral method).
    objective : (n_iter + 1,) float64 array
        NMF objective after initialisation and each iteration (empty for spectral); summed over
        the components factorised apart.
    n_iter : int
    component_ranks : tuple of int
        Factors per connected component (in component order) when the mesh has several, else empty.
    """

    memberships: np.ndarray
    basis: np.ndarray | None
    objective: np.ndarray
    n_iter: int
    component_ranks: tuple[int, ...] = ()


def check_k(k: Any, n_faces: int) -> int | str:
    """Validate a number of segments against a face count; ``"auto"`` passes through."""
    if k == AUTO_K:
        return k
    if isinstance(k, bool) or not isinstance(k, numbers.Integral):
        raise ParameterError(f"n_segments must be an integer or 'auto', got {k!r}")
    if k < 1:
        raise ParameterError(f"n_segments must be at least 1, got {k}")
    if k > n_faces:
        raise ParameterError(f"n_segments={k} exceeds the number of faces ({n_faces})")
    return int(k)


def restarts(params: Params) -> list[tuple[str, int]]:
    """``(init, seed)`` of the ``n_init`` NMF runs: ``params.init`` with seeds ``random_state,
    random_state + 1, ...``; NNDSVD is deterministic, so its extra runs start from random factors."""
    extra = "random" if params.init == "nndsvd" else params.init
    return [(params.init if i == 0 else extra, params.random_state + i) for i in range(params.n_init)]


def factorize(problem: AffinityProblem, k: int, params: Params) -> Factorization:
    """Rank-``k`` soft memberships of ``problem`` by sparse NMF or the spectral baseline.

    A mesh of several connected components shares the rank among them (:func:`allot_rank`):
    each component with a share of ``r >= 2`` is factorised alone with rank ``r``, a component
    with ``r = 1`` is one factor, and the components whose share rounds to zero share one
    further factor (so up to ``k + 1`` rows; they become regions of their own once regions are
    split). Small detached pieces (eyes, buttons) then never take factors from the body.
    """
    n_components, component = problem.graph.components()
    if n_components == 1:
        return _factorize_block(problem.affinity, problem.row_scale, k, params)
    areas = np.bincount(component, weights=problem.mesh.face_areas, minlength=n_components)
    ranks = allot_rank(areas, np.bincount(component, minlength=n_components), k)
    n_rows = int(ranks.sum()) + int((ranks == 0).any())
    m = len(component)
    H, W = np.zeros((n_rows, m), np.float32), np.zeros((m, n_rows), np.float32)
    objectives, n_iter, row = [], 0, 0
    for c in np.flatnonzero(ranks):
        faces = np.flatnonzero(component == c)
        if ranks[c] == 1:
            H[row, faces] = W[faces, row] = 1.0
        else:
            block = problem.affinity[np.ix_(faces, faces)]
            part = _factorize_block(block, 1.0 / degrees(block), int(ranks[c]), params)
            H[row:row + ranks[c], faces] = part.memberships
            if part.basis is not None:
                W[faces, row:row + ranks[c]] = part.basis
            objectives.append(part.objective)
            n_iter = max(n_iter, part.n_iter)
        row += ranks[c]
    if row < n_rows:
        leftover = ranks[component] == 0
        H[row, leftover] = W[leftover, row] = 1.0
    return Factorization(normalize_memberships(H), None if params.method == "spectral" else W,
                         _summed_objective(objectives), n_iter, tuple(int(r) for r in ranks))


def allot_rank(areas: np.ndarray, n_faces: np.ndarray, k: int) -> np.ndarray:
    """Share ``k`` factors among components in proportion to their areas (largest remainder).

    Parameters
    ----------
    areas : (c,) float array
        Surface area of each component.
    n_faces : (c,) int array
        Faces of each component: no component gets more factors than faces.
    k : int

    Returns
    -------
    (c,) int64 array
        Factors per component, summing to ``min(k, n_faces.sum())``; 0 for the components whose
        share rounds to nothing.
    """
    areas = np.asarray(areas, dtype=np.float64)
    share = k * areas / max(float(areas.sum()), np.finfo(float).tiny)
    ranks = np.minimum(np.floor(share).astype(np.int64), n_faces)
    left = min(k, int(np.sum(n_faces))) - int(ranks.sum())
    for c in np.argsort(ranks - share, kind="stable"):  # largest remainders first
        if left == 0:
            break
        if ranks[c] < n_faces[c]:
            ranks[c] += 1
            left -= 1
    while left > 0:  # components at their face count: the rest go where the area per factor is largest
        room = ranks < n_faces
        c = int(np.argmax(np.where(room, areas / (ranks + 1), -np.inf)))
        ranks[c] += 1
        left -= 1
    return ranks


def _summed_objective(objectives: list[np.ndarray]) -> np.ndarray:
    """The sum of per-component objective traces, each held at its last value once it stopped."""
    if not objectives:
        return np.zeros(0)
    length = max(len(trace) for trace in objectives)
    return np.sum([np.pad(trace, (0, length - len(trace)), mode="edge") for trace in objectives], axis=0)


def _factorize_block(affinity: np.ndarray, row_scale: np.ndarray, k: int, params: Params) -> Factorization:
    """Rank-``k`` memberships of one affinity matrix (one connected component or the whole mesh)."""
    if params.method == "spectral":
        from .spectral import spectral_segmentation

        result = spectral_segmentation(affinity, k, seed=params.random_state)
        return Factorization(result.memberships, None, np.zeros(0), 0)
    options = {name: getattr(params, name) for name in ("sparsity", "mu", "max_iter", "tol")
               if getattr(params, name) is not None}
    if params.resolution == "multires":  # the proxy's NMF (the refinement's patches call sparse_nmf)
        options = {"tol": PROXY_TOL, "svd": PROXY_SVD, "approximation_rank": PROXY_RANK, **options}
    else:
        options = {"blocked": True, **options}
    runs = restarts(params)
    total = None if params.max_iter is None else params.max_iter * len(runs)
    with progress_bar(total, f"NMF k={k}", params.progress, unit="it") as bar:
        result = min((sparse_nmf(affinity, k, row_scale=row_scale, symmetric=True, solver=params.solver,
                                 init=init, seed=seed, on_iteration=bar.update, **options)
                      for init, seed in runs), key=lambda r: r.objective[-1])
    return Factorization(result.memberships, result.W.astype(np.float32), result.objective, result.n_iter)


#: A solver's factorisations already made: ``(k, params) -> (problem, factors, labels)``.
Memo = dict[tuple[int, Params], tuple[AffinityProblem, "Factorization", np.ndarray]]


def factorize_for_k(problems: Sequence[AffinityProblem], k: int | str, params: Params,
                    labels_of: Callable[[AffinityProblem, Factorization], np.ndarray], memo: Memo | None = None,
                    map_candidates: Callable = map) -> tuple[int, AffinityProblem, Factorization, np.ndarray]:
    """``(k, problem, factors, labels)``: :func:`best_factorization` at ``k``, or for ``"auto"``
    at the k :func:`choose_k` picks. ``memo`` keeps the factorisations made, so that a solver
    asked for several k (``-k auto --hierarchical``) factorises each k once; ``map_candidates``
    as in :func:`best_factorization`."""
    memo = {} if memo is None else memo
    if k == AUTO_K:
        return choose_k(problems, params, labels_of, memo, map_candidates=map_candidates)
    return (int(k), *_memoized(problems, int(k), params, labels_of, memo, map_candidates))


def choose_k(problems: Sequence[AffinityProblem], params: Params,
             labels_of: Callable[[AffinityProblem, Factorization], np.ndarray], memo: Memo | None = None,
             k_max: int = AUTO_K_MAX, map_candidates: Callable = map,
             ) -> tuple[int, AffinityProblem, Factorization, np.ndarray]:
    """Segment for every k of 2 .. ``k_max`` and keep the k whose weakest boundary, scaled by
    ``k ** AUTO_K_POWER``, is strongest.

    A part is worth cutting off where its boundary follows a concave crease (the minima rule):
    raising k adds parts until some boundary has to run across smooth surface, and the weakest
    boundary's strength (:func:`multinmf.concavity.weakest_boundary`) drops. The power of k trades
    that drop against the extra parts. Returns as :func:`factorize_for_k`.
    """
    memo = {} if memo is None else memo
    best = None
    for k in range(2, min(k_max, problems[0].mesh.n_faces) + 1):
        problem, factors, labels = _memoized(problems, k, params, labels_of, memo, map_candidates)
        score = weakest_boundary(split_disconnected(labels, problem.graph), problem.mesh, problem.graph,
                                 params.eta, params.angular) * k ** AUTO_K_POWER
        if best is None or score > best[0]:
            best = (score, k, problem, factors, labels)
    return best[1:]


def _memoized(problems, k, params, labels_of, memo: Memo, map_candidates: Callable):
    if (k, params) not in memo:
        memo[k, params] = best_factorization(problems, k, params, labels_of, map_candidates)
    return memo[k, params]


def best_factorization(problems: Sequence[AffinityProblem], k: int, params: Params,
                       labels_of: Callable[[AffinityProblem, Factorization], np.ndarray],
                       map_candidates: Callable = map,
                       ) -> tuple[AffinityProblem, Factorization, np.ndarray]:
    """Factorise every candidate affinity of a mesh and keep the best.

    With several candidates (``affinity="adaptive"``), the best has the highest
    :func:`segmentation_score` (the first of equal scores): neither Gaussian width suits every
    shape, and a width that does not suit a shape shows as cuts across smooth surface or as parts
    that never appear.

    Parameters
    ----------
    problems : sequence of AffinityProblem
        Candidates on the same mesh (from :func:`multinmf.affinity.prepare_affinities`).
    k : int
    params : Params
        A progress bar is shown for the first candidate only.
    labels_of : callable
        ``labels_of(problem, factors) -> (m,) int array``: the labels that are scored.
    map_candidates : callable, default ``map``
        ``map``-like engine for the candidates, e.g. :func:`multinmf.forks.fork_map` to factorise
        them at once.

    Returns
    -------
    (problem, factors, labels) of the chosen candidate
    """
    quiet = replace(params, progress=False)

    def candidate(index: int) -> tuple[float, Factorization, np.ndarray]:
        problem = problems[index]
        factors = factorize(problem, k, params if index == 0 else quiet)
        labels = labels_of(problem, factors)
        score = (segmentation_score(labels, problem, k, params.eta, params.angular)
                 if len(problems) > 1 else 0.0)
        return score, factors, labels

    results = list(map_candidates(candidate, range(len(problems))))
    best = max(range(len(problems)), key=lambda index: results[index][0])
    return problems[best], results[best][1], results[best][2]


def segmentation_score(labels: np.ndarray, problem: AffinityProblem, k: int, eta: float,
                       angular: str = "angle") -> float:
    """Unsupervised quality of labels on ``problem.mesh``: how well the cuts follow concave creases
    (:func:`multinmf.concavity.cut_concavity`, the minima rule), times ``min(1, regions / k)`` so
    that a segmentation with fewer connected regions than the k parts asked for (a factor that
    took the whole shape) loses in proportion."""
    n_regions = int(split_disconnected(labels, problem.graph).max()) + 1 if len(labels) else 0
    return cut_concavity(labels, problem.mesh, problem.graph, eta, angular) * min(1.0, n_regions / k)
