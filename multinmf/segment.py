"""The segmentation pipeline: a scikit-learn style estimator and its function twins.

``resolution="full"`` runs the paper's method on the mesh itself: dual graph -> local distances
-> all-pairs geodesic distances -> affinity -> Markov matrix ``S = D^-1 A`` (implicit) -> sparse
NMF ``S ~ W H`` (or the spectral baseline) -> argmax labels -> region post-processing.
``resolution="multires"`` (the default) runs the same method on a decimated proxy and carries the
result back to every face (see :mod:`multinmf.multires`).
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from . import __version__
from .affinity import (AFFINITIES, DEFAULT_MAX_MEMORY, AffinityProblem, Timer, parse_bytes,
                       prepare_affinities)
from .errors import ParameterError
from .graph import ANGULAR_TERMS
from .labels import argmax_labels, cut_concavity, finalize_labels, split_disconnected
from .mesh import Mesh, as_mesh
from .nmf import INITS, SOLVERS, sparse_nmf

METHODS = ("nmf", "spectral")
#: ``n_segments="auto"``: k from the largest eigengap of the normalised affinity.
AUTO_K = "auto"
AUTO_K_MAX = 12
RESOLUTIONS = ("multires", "full")


@dataclass(frozen=True)
class Params:
    """Every parameter of the pipeline, validated once (see :class:`NMFSegmenter`)."""

    method: str = "nmf"
    resolution: str = "multires"
    solver: str = "hals"
    affinity: str = "adaptive"
    sigma: float | None = None
    delta: float = 0.03
    eta: float = 0.15
    angular: str = "angle"
    area_weighted: bool = False
    sparsity: float | None = None
    mu: float | None = None
    init: str = "nndsvd"
    n_init: int = 1
    max_iter: int | None = None
    tol: float | None = None
    seed: int = 0
    split_regions: bool = True
    min_region_fraction: float = 0.005
    proxy_faces: int = 3000
    refine: bool = True
    patch_nmf: bool = False
    smoothing: float = 1.0
    band_width: float = 1.5
    patch_faces: int = 600
    max_memory: int | str = DEFAULT_MAX_MEMORY
    progress: bool = False

    def __post_init__(self) -> None:
        _check_choice("method", self.method, METHODS)
        _check_choice("resolution", self.resolution, RESOLUTIONS)
        _check_choice("solver", self.solver, SOLVERS)
        _check_choice("affinity", self.affinity, AFFINITIES)
        _check_choice("angular", self.angular, ANGULAR_TERMS)
        _check_choice("init", self.init, INITS)
        for name in ("delta", "eta", "min_region_fraction", "smoothing", "band_width"):
            _check_non_negative(name, getattr(self, name))
        for name in ("sparsity", "mu", "tol"):
            if getattr(self, name) is not None:
                _check_non_negative(name, getattr(self, name))
        if self.delta > 1:
            raise ParameterError(f"delta must lie in [0, 1], got {self.delta}")
        if self.sigma is not None and not (_is_real(self.sigma) and 0 < self.sigma < np.inf):
            raise ParameterError(f"sigma must be a positive number, got {self.sigma!r}")
        if self.max_iter is not None:
            _check_integer("max_iter", self.max_iter, 1)
        _check_integer("seed", self.seed, 0)
        _check_integer("n_init", self.n_init, 1)
        _check_integer("proxy_faces", self.proxy_faces, 50)
        _check_integer("patch_faces", self.patch_faces, 50)
        parse_bytes(self.max_memory)

    def affinity_options(self) -> dict[str, Any]:
        return dict(affinity=self.affinity, sigma=self.sigma, delta=self.delta, eta=self.eta,
                    angular=self.angular, area_weighted=self.area_weighted)

    def to_json(self) -> dict[str, Any]:
        return {key: value for key, value in dataclasses.asdict(self).items() if key != "progress"}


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


def restarts(params: Params) -> list[tuple[str, int]]:
    """``(init, seed)`` of the ``n_init`` NMF runs: ``params.init`` with seeds ``seed, seed+1, ...``;
    NNDSVD is deterministic, so its extra runs start from random factors instead."""
    extra = "random" if params.init == "nndsvd" else params.init
    return [(params.init if i == 0 else extra, params.seed + i) for i in range(params.n_init)]


def factorize(problem: AffinityProblem, k: int, params: Params) -> Factorization:
    """Rank-``k`` soft memberships of ``problem`` by sparse NMF or the spectral baseline."""
    if params.method == "spectral":
        from .spectral import spectral_segmentation

        result = spectral_segmentation(problem.affinity, k, seed=params.seed)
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


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Result of segmenting one mesh with one ``k``.

    Attributes
    ----------
    labels : (n_source_faces,) int64 array
        Region of every face of the input (file faces, in file order), 0 = largest region.
    memberships : (k, n_source_faces) float32 array
        Soft memberships (normalised columns of H); each column sums to 1.
    basis : (n, k) float32 array or None
        The NMF basis W of the factorised matrix (the proxy's, at ``multires``).
    objective : (n_iter + 1,) float64 array
        NMF objective after initialisation and after every iteration.
    n_iter : int
    n_segments : int
        The requested k.
    n_regions : int
        Number of connected regions after post-processing.
    timings : dict of str to float
        Seconds per stage.
    params : dict
        Parameters that produced this result (with the seed), for the JSON summary.
    info : dict
        Facts about the run, e.g. the proxy size and the refinement band at ``multires``.
    """

    labels: np.ndarray
    memberships: np.ndarray
    basis: np.ndarray | None
    objective: np.ndarray
    n_iter: int
    n_segments: int
    n_regions: int
    timings: dict[str, float]
    params: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def region_sizes(self) -> list[int]:
        """Number of faces in each region, by region id."""
        return np.bincount(self.labels, minlength=self.n_regions).tolist()

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable description (what ``--json`` writes)."""
        return {
            "version": __version__,
            "k": self.n_segments,
            "n_faces": int(len(self.labels)),
            "n_regions": self.n_regions,
            "region_sizes": self.region_sizes(),
            "objective": float(self.objective[-1]) if len(self.objective) else None,
            "n_iter": self.n_iter,
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "params": self.params,
            **self.info,
        }


def segment_many(mesh_or_vertices: Any, F: Any = None, n_segments: Sequence[int] = (5,), *,
                 map_patches: Callable = map, **params: Any) -> list[Segmentation]:
    """Segment one mesh for several k, computing distances and affinity only once.

    Parameters
    ----------
    mesh_or_vertices : Mesh, trimesh.Trimesh, path, or (n, 3) float array
    F : (m, 3) int array, optional
        Faces, when vertices are given as an array.
    n_segments : sequence of int or "auto"
        The values of k (``"auto"``: the largest eigengap of the normalised affinity, k ≤ 12).
    map_patches : callable, default ``map``
        Multires only: how the refinement's independent patch problems are solved, e.g.
        :class:`multinmf.batch.ClusterMap` to run them on a Dask cluster (same labels).
    **params
        Any parameter of :class:`NMFSegmenter`.

    Returns
    -------
    list of Segmentation
        One per value of ``n_segments``, in order.
    """
    options = _make_params(params)
    mesh = as_mesh(mesh_or_vertices, F)
    ks = [check_k(k, mesh.n_faces) for k in n_segments]
    if options.resolution == "multires":
        from .multires import segment_multires

        return segment_multires(mesh, ks, options, map_patches=map_patches)
    problems = prepare_affinities(mesh, **options.affinity_options(), max_memory=options.max_memory,
                                  progress=options.progress)
    return [_segment_full(problems, k, options) for k in ks]


def segment_problem(problem: AffinityProblem | Sequence[AffinityProblem], n_segments: int,
                    **params: Any) -> Segmentation:
    """Segment a mesh whose affinity is already prepared (full resolution).

    Sweeps over k, seeds or NMF options reuse the distances this way.

    Parameters
    ----------
    problem : AffinityProblem or sequence of AffinityProblem
        From :func:`multinmf.affinity.prepare_affinity`, or the candidates of
        :func:`multinmf.affinity.prepare_affinities` (the best is kept, see
        :func:`best_factorization`).
    n_segments : int
    **params
        Parameters of :class:`NMFSegmenter` that act after the affinity (method, solver, sparsity,
        mu, init, max_iter, tol, seed, split_regions, min_region_fraction).
    """
    options = _make_params({**params, "resolution": "full"})
    problems = [problem] if isinstance(problem, AffinityProblem) else list(problem)
    return _segment_full(problems, check_k(n_segments, problems[0].mesh.n_faces), options)


def resolve_k(problem: AffinityProblem, k: int | str) -> int:
    """``k`` itself, or for ``"auto"`` the eigengap estimate on the problem's affinity."""
    if k != AUTO_K:
        return int(k)
    from .spectral import eigengap_k

    return eigengap_k(problem.affinity, k_max=min(AUTO_K_MAX, problem.mesh.n_faces - 1))


def _segment_full(problems: list[AffinityProblem], k: int | str, params: Params) -> Segmentation:
    timer = Timer()
    with timer.stage("choose_k"):
        k = resolve_k(problems[0], k)

    def final_labels(problem: AffinityProblem, factors: Factorization) -> np.ndarray:
        return finalize_labels(argmax_labels(factors.memberships), problem.mesh, problem.graph,
                               split=params.split_regions, min_region_fraction=params.min_region_fraction)

    with timer.stage(params.method):
        problem, factors, labels = best_factorization(problems, k, params, final_labels)
    return make_segmentation(problem.mesh, labels, factors, k, {**problem.timings, **timer.seconds},
                             params, info={"chosen_affinity": problem.kind})


def make_segmentation(mesh: Mesh, labels: np.ndarray, factors: Factorization, k: int,
                      timings: dict[str, float], params: Params,
                      memberships: np.ndarray | None = None, info: dict | None = None) -> Segmentation:
    """Assemble a :class:`Segmentation` with per-source-face labels and memberships."""
    memberships = factors.memberships if memberships is None else memberships
    return Segmentation(
        labels=mesh.to_source(labels),
        memberships=np.ascontiguousarray(mesh.to_source(memberships.T).T),
        basis=factors.basis,
        objective=np.asarray(factors.objective, dtype=np.float64),
        n_iter=int(factors.n_iter),
        n_segments=k,
        n_regions=int(labels.max()) + 1,
        timings=timings,
        params={**params.to_json(), "k": k},
        info=info or {},
    )


def segment(mesh_or_vertices: Any, F: Any = None, n_segments: int = 5, **params: Any) -> Segmentation:
    """Function twin of :class:`NMFSegmenter`: segment a mesh and return a :class:`Segmentation`.

    Parameters
    ----------
    mesh_or_vertices : Mesh, trimesh.Trimesh, path, or (n, 3) float array
    F : (m, 3) int array, optional
        Faces, when vertices are given as an array.
    n_segments : int
    **params
        Any parameter of :class:`NMFSegmenter`.
    """
    return segment_many(mesh_or_vertices, F, [n_segments], **params)[0]


class NMFSegmenter:
    """Segment a triangle mesh into parts with sparse NMF of its face-affinity Markov matrix.

    Parameters
    ----------
    n_segments : int or "auto", default 5
        Rank k of the factorisation (the number of parts sought); ``"auto"`` picks k ≤ 12 from
        the largest eigengap of the normalised affinity.
    method : {"nmf", "spectral"}, default "nmf"
        ``spectral`` is the Liu & Zhang baseline on the same affinity.
    resolution : {"multires", "full"}, default "multires"
        ``multires`` segments a decimated proxy and refines boundaries at full resolution;
        ``full`` builds a dense (m, m) matrix of the whole mesh and is bounded by ``max_memory``.
    solver : {"hals", "anls"}, default "hals"
        ``hals`` is the fast hierarchical ALS; ``anls`` the paper's alternating NNLS.
    affinity : {"adaptive", "gaussian", "local", "reciprocal"}, default "adaptive"
        ``gaussian``: ``exp(-G^2 / 2 sigma^2)``; ``local``: a Gaussian with one width per face
        (``sigma_i`` = half the mean distance from face i); ``adaptive``: both, keeping the
        segmentation whose cuts follow concave creases best (:func:`best_factorization`);
        ``reciprocal``: the paper's ``1 / G``.
    sigma : float, optional
        Width of the single-width Gaussian in distance units (default half the mean distance);
        ignored by ``local``.
    delta : float, default 0.03
        Weight of the geodesic term in the local distance (the rest is angular).
    eta : float, default 0.15
        Angular weight of convex edges (concave edges weigh 1).
    angular : {"angle", "cosine"}, default "angle"
        Angular term of the local distance: the dihedral angle θ between face normals, which
        sums to the same bend at any face count, or the paper's ``1 - cos θ``, which fades as a
        curved surface is refined (see :mod:`multinmf.graph`).
    area_weighted : bool, default False
        Weight the affinity by face areas (``a_i K_ij a_j``), so that uneven triangles do not
        bias the factorisation.
    sparsity : float, optional
        L1 penalty λ on the memberships H (default: scaled to the matrix, see
        :func:`multinmf.nmf.default_regularization`).
    mu : float, optional
        Frobenius penalty μ on the basis W (default: scaled likewise).
    init : {"nndsvd", "random", "kmeans"}, default "nndsvd"
        NMF starting point (``"kmeans"``: k-means++ seeded k-means of the rows of S).
    n_init : int, default 1
        NMF runs; the one with the lowest objective is kept (see :func:`restarts`).
    max_iter, tol : optional
        NMF stopping rule (defaults: the solver's).
    seed : int, default 0
        Seed of every random choice; equal seeds give equal labels.
    split_regions : bool, default True
        Split labels into connected regions.
    min_region_fraction : float, default 0.005
        Merge regions smaller than this fraction of the surface area into a neighbour.
    proxy_faces : int, default 3000
        Face count of the decimated proxy (``multires``).
    refine : bool, default True
        Refine projected boundaries near the proxy's cuts by a graph cut (``multires``).
    patch_nmf : bool, default False
        Also re-estimate the band's memberships by patch-local NMF before the graph cut (measured
        to move boundaries away from the ground truth on the synthetic shapes; see the README).
    smoothing : float, default 1.0
        Graph-cut boundary smoothness λ (0 keeps the memberships' argmax).
    band_width : float, default 1.5
        Half-width of the refinement band around boundaries, in proxy edge lengths.
    patch_faces : int, default 600
        Largest patch problem of the refinement, in faces.
    max_memory : int or str, default "4GiB"
        Budget for the dense matrix of the full-resolution method.
    progress : bool, default False
        Show progress bars on stderr.

    Attributes
    ----------
    labels_ : (n_faces,) int64 array
        Region per input face, 0 = largest.
    memberships_ : (k, n_faces) float32 array
        Soft memberships H, columns summing to 1.
    basis_ : (n, k) float32 array or None
        The NMF basis W.
    objective_ : (n_iter_ + 1,) float64 array
    n_iter_ : int
    n_regions_ : int
    timings_ : dict of str to float
        Seconds per stage.
    segmentation_ : Segmentation
    """

    def __init__(self, n_segments: int = 5, *, method: str = "nmf", resolution: str = "multires",
                 solver: str = "hals", affinity: str = "adaptive", sigma: float | None = None,
                 delta: float = 0.03, eta: float = 0.15, angular: str = "angle", area_weighted: bool = False,
                 sparsity: float | None = None,
                 mu: float | None = None, init: str = "nndsvd", n_init: int = 1, max_iter: int | None = None,
                 tol: float | None = None, seed: int = 0, split_regions: bool = True,
                 min_region_fraction: float = 0.005, proxy_faces: int = 3000, refine: bool = True,
                 patch_nmf: bool = False,
                 smoothing: float = 1.0, band_width: float = 1.5, patch_faces: int = 600,
                 max_memory: int | str = DEFAULT_MAX_MEMORY, progress: bool = False) -> None:
        self.n_segments = n_segments
        self.method = method
        self.resolution = resolution
        self.solver = solver
        self.affinity = affinity
        self.sigma = sigma
        self.delta = delta
        self.eta = eta
        self.angular = angular
        self.area_weighted = area_weighted
        self.sparsity = sparsity
        self.mu = mu
        self.init = init
        self.n_init = n_init
        self.max_iter = max_iter
        self.tol = tol
        self.seed = seed
        self.split_regions = split_regions
        self.min_region_fraction = min_region_fraction
        self.proxy_faces = proxy_faces
        self.refine = refine
        self.patch_nmf = patch_nmf
        self.smoothing = smoothing
        self.band_width = band_width
        self.patch_faces = patch_faces
        self.max_memory = max_memory
        self.progress = progress

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Constructor parameters by name (as in scikit-learn)."""
        return {name: getattr(self, name) for name in _init_names(type(self))}

    def set_params(self, **params: Any) -> "NMFSegmenter":
        """Set constructor parameters by name (as in scikit-learn)."""
        for name, value in params.items():
            if name not in _init_names(type(self)):
                raise ParameterError(f"unknown parameter {name!r}")
            setattr(self, name, value)
        return self

    def fit(self, mesh: Any, F: Any = None) -> "NMFSegmenter":
        """Segment ``mesh`` (a Mesh, trimesh.Trimesh, file path, or vertices with ``F``)."""
        params = self.get_params()
        k = params.pop("n_segments")
        result = segment_many(mesh, F, [k], **params)[0]
        self.segmentation_ = result
        self.labels_ = result.labels
        self.memberships_ = result.memberships
        self.basis_ = result.basis
        self.objective_ = result.objective
        self.n_iter_ = result.n_iter
        self.n_regions_ = result.n_regions
        self.timings_ = result.timings
        return self

    def fit_predict(self, mesh: Any, F: Any = None) -> np.ndarray:
        """Segment ``mesh`` and return ``labels_``."""
        return self.fit(mesh, F).labels_


def _init_names(cls: type) -> list[str]:
    import inspect

    return [name for name in inspect.signature(cls.__init__).parameters if name != "self"]


def _make_params(params: dict[str, Any]) -> Params:
    known = {f.name for f in dataclasses.fields(Params)}
    unknown = sorted(set(params) - known)
    if unknown:
        raise ParameterError(f"unknown parameter(s): {', '.join(unknown)}")
    return Params(**params)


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


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _check_non_negative(name: str, value: Any) -> None:
    if not (_is_real(value) and np.isfinite(value) and value >= 0):
        raise ParameterError(f"{name} must be a non-negative number, got {value!r}")


def _check_integer(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ParameterError(f"{name} must be an integer >= {low}, got {value!r}")


def _check_choice(name: str, value: Any, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ParameterError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
