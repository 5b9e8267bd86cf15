"""From an affinity problem to soft memberships: sparse NMF or the spectral baseline, restarts,
the choice between candidate affinities, and the number of segments k."""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from .affinity import AffinityProblem
from .errors import ParameterError
from .labels import cut_concavity, split_disconnected
from .nmf import sparse_nmf
from .params import Params

#: ``n_segments="auto"``: k from the largest eigengap of the normalised affinity.
AUTO_K = "auto"
AUTO_K_MAX = 12


@dataclass(frozen=True, eq=False)
class Factorization:
    """Soft memberships of one rank-k factorisation of an affinity problem.

    Attributes
    ----------
    memberships : (k, m) float32 array
        Columns sum to 1, entries strictly positive.
    basis : (m, k) float32 array or None
        The NMF basis W (None for the spectral method).
    objective : (n_iter + 1,) float64 array
        NMF objective after initialisation and each iteration (empty for spectral).
    n_iter : int
    """

    memberships: np.ndarray
    basis: np.ndarray | None
    objective: np.ndarray
    n_iter: int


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


def resolve_k(problem: AffinityProblem, k: int | str) -> int:
    """``k`` itself, or for ``"auto"`` the eigengap estimate on the problem's affinity."""
    if k != AUTO_K:
        return int(k)
    from .spectral import eigengap_k

    return eigengap_k(problem.affinity, k_max=min(AUTO_K_MAX, problem.mesh.n_faces - 1))


def restarts(params: Params) -> list[tuple[str, int]]:
    """``(init, seed)`` of the ``n_init`` NMF runs: ``params.init`` with seeds ``random_state,
    random_state + 1, ...``; NNDSVD is deterministic, so its extra runs start from random factors."""
    extra = "random" if params.init == "nndsvd" else params.init
    return [(params.init if i == 0 else extra, params.random_state + i) for i in range(params.n_init)]


def factorize(problem: AffinityProblem, k: int, params: Params) -> Factorization:
    """Rank-``k`` soft memberships of ``problem`` by sparse NMF or the spectral baseline."""
    if params.method == "spectral":
        from .spectral import spectral_segmentation

        result = spectral_segmentation(problem.affinity, k, seed=params.random_state)
        return Factorization(result.memberships, None, np.zeros(0), 0)
    options = {name: getattr(params, name) for name in ("sparsity", "mu", "max_iter", "tol")
               if getattr(params, name) is not None}
    result = min((sparse_nmf(problem.affinity, k, row_scale=problem.row_scale, symmetric=True,
                             solver=params.solver, init=init, seed=seed, **options)
                  for init, seed in restarts(params)), key=lambda r: r.objective[-1])
    return Factorization(result.memberships, result.W.astype(np.float32), result.objective, result.n_iter)


def best_factorization(problems: Sequence[AffinityProblem], k: int, params: Params,
                       labels_of: Callable[[AffinityProblem, Factorization], np.ndarray],
                       ) -> tuple[AffinityProblem, Factorization, np.ndarray]:
    """Factorise every candidate affinity of a mesh and keep the best.

    With several candidates (``affinity="adaptive"``), the best has the highest
    :func:`segmentation_score`: neither Gaussian width suits every shape, and a width that does
    not suit a shape shows as cuts across smooth surface or as parts that never appear.

    Parameters
    ----------
    problems : sequence of AffinityProblem
        Candidates on the same mesh (from :func:`multinmf.affinity.prepare_affinities`).
    k : int
    params : Params
    labels_of : callable
        ``labels_of(problem, factors) -> (m,) int array``: the labels that are scored.

    Returns
    -------
    (problem, factors, labels) of the chosen candidate
    """
    best = None
    for problem in problems:
        factors = factorize(problem, k, params)
        labels = labels_of(problem, factors)
        score = (segmentation_score(labels, problem, k, params.eta, params.angular)
                 if len(problems) > 1 else 0.0)
        if best is None or score > best[0]:
            best = (score, problem, factors, labels)
    return best[1], best[2], best[3]


def segmentation_score(labels: np.ndarray, problem: AffinityProblem, k: int, eta: float,
                       angular: str = "angle") -> float:
    """Unsupervised quality of labels on ``problem.mesh``: how well the cuts follow concave creases
    (:func:`multinmf.labels.cut_concavity`, the minima rule), times ``min(1, regions / k)`` so
    that a segmentation with fewer connected regions than the k parts asked for (a factor that
    took the whole shape) loses in proportion."""
    n_regions = int(split_disconnected(labels, problem.graph).max()) + 1 if len(labels) else 0
    return cut_concavity(labels, problem.mesh, problem.graph, eta, angular) * min(1.0, n_regions / k)
