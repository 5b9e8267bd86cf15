"""The segmentation pipeline: a scikit-learn style estimator and its function twin.

Full resolution, stage by stage: dual graph -> local distances -> all-pairs geodesic distances
-> affinity -> Markov matrix ``S = D^-1 A`` (implicit) -> sparse NMF ``S ~ W H`` -> argmax
labels -> region post-processing.
"""

from __future__ import annotations

import inspect
import re
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np

from . import __version__
from .affinity import AFFINITIES, affinity_inplace, degrees
from .errors import MemoryBudgetError, ParameterError
from .graph import DualGraph, dual_graph, full_distance_bytes, geodesic_distances, local_distances
from .labels import argmax_labels, finalize_labels
from .mesh import Mesh, as_mesh
from .nmf import SOLVERS, sparse_nmf

METHODS = ("nmf",)
RESOLUTIONS = ("full",)
DEFAULT_MAX_MEMORY = 4 << 30

_UNITS = {"": 1, "b": 1, "k": 1 << 10, "kb": 1000, "kib": 1 << 10, "m": 1 << 20, "mb": 1000**2,
          "mib": 1 << 20, "g": 1 << 30, "gb": 1000**3, "gib": 1 << 30, "t": 1 << 40, "tib": 1 << 40}


def parse_bytes(size: int | str) -> int:
    """Parse a memory size such as ``4GiB``, ``512MiB``, ``800KiB`` or a plain byte count."""
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        value = int(size)
    else:
        match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(size))
        unit = match.group(2).lower() if match else None
        if match is None or unit not in _UNITS:
            raise ParameterError(f"cannot read memory size {size!r} (use e.g. 4GiB, 512MiB)")
        value = int(float(match.group(1)) * _UNITS[unit])
    if value <= 0:
        raise ParameterError(f"memory size must be positive, got {size!r}")
    return value


def format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    raise AssertionError  # unreachable


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Result of segmenting one mesh with one ``k``.

    Attributes
    ----------
    labels : (n_source_faces,) int64 array
        Region of every face of the input (file faces, in file order), 0 = largest region.
    memberships : (k, n_source_faces) float32 array
        Soft memberships (normalised columns of H); each column sums to 1.
    basis : (n_triangles, k) float32 array
        The NMF basis W.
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
    """

    labels: np.ndarray
    memberships: np.ndarray
    basis: np.ndarray
    objective: np.ndarray
    n_iter: int
    n_segments: int
    n_regions: int
    timings: dict[str, float]
    params: dict[str, Any] = field(default_factory=dict)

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
            "objective": float(self.objective[-1]),
            "n_iter": self.n_iter,
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "params": self.params,
        }


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


@dataclass(eq=False)
class AffinityProblem:
    """The k-independent part of the full-resolution method, computed once per mesh.

    Attributes
    ----------
    mesh : Mesh
    graph : DualGraph
    affinity : (m, m) float32 array
        Symmetric affinity A.
    row_scale : (m,) float64 array
        ``1 / (A 1)``: the Markov matrix is ``S = diag(row_scale) A``.
    timings : dict
    """

    mesh: Mesh
    graph: DualGraph
    affinity: np.ndarray
    row_scale: np.ndarray
    timings: dict[str, float]


def check_memory(n_faces: int, max_memory: int | str = DEFAULT_MAX_MEMORY) -> None:
    """Refuse the full-resolution method when its estimated memory exceeds the budget."""
    budget = parse_bytes(max_memory)
    needed = full_distance_bytes(n_faces)
    if needed > budget:
        raise MemoryBudgetError(
            f"{n_faces} faces need about {format_bytes(needed)} at full resolution "
            f"(dense {n_faces}x{n_faces} float32 affinity), over the {format_bytes(budget)} budget; "
            f"raise --max-memory or use the multiresolution method (--resolution multires)"
        )


def prepare_affinity(
    mesh: Mesh,
    *,
    affinity: str = "reciprocal",
    delta: float = 0.03,
    eta: float = 0.15,
    sigma: float | None = None,
    max_memory: int | str = DEFAULT_MAX_MEMORY,
    progress: bool = False,
) -> AffinityProblem:
    """Dual graph, distances and affinity of ``mesh`` (everything that does not depend on k).

    Raises
    ------
    MemoryBudgetError
        The dense (m, m) matrix would not fit in ``max_memory``.
    """
    _check_unit_interval("delta", delta)
    _check_non_negative("eta", eta)
    if affinity not in AFFINITIES:
        raise ParameterError(f"affinity must be one of {AFFINITIES}, got {affinity!r}")
    check_memory(mesh.n_faces, max_memory)
    timer = _Timer()
    with timer.stage("graph"):
        graph = dual_graph(mesh)
        weights = local_distances(mesh, graph, delta=delta, eta=eta)
    with timer.stage("distances"), _progress_bar(mesh.n_faces, "distances", progress) as bar:
        G = geodesic_distances(graph, weights, progress=bar.update)
    with timer.stage("affinity"):
        A = affinity_inplace(G, affinity, sigma)
        row_scale = 1.0 / degrees(A)
    return AffinityProblem(mesh, graph, A, row_scale, timer.seconds)


@contextmanager
def _progress_bar(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    bar = tqdm(total=total, desc=desc, unit="rows", disable=not enabled, leave=False)
    try:
        yield bar
    finally:
        bar.close()


def segment_problem(
    problem: AffinityProblem,
    n_segments: int,
    *,
    solver: str = "hals",
    sparsity: float | None = None,
    mu: float | None = None,
    init: str = "nndsvd",
    max_iter: int | None = None,
    tol: float | None = None,
    seed: int = 0,
    split_regions: bool = True,
    min_region_fraction: float = 0.005,
) -> Segmentation:
    """Factorise a prepared problem with rank ``n_segments`` and post-process the labels."""
    k = _check_k(n_segments, problem.mesh.n_faces)
    _check_non_negative("min_region_fraction", min_region_fraction)
    timer = _Timer()
    nmf_options = {name: value for name, value in
                   dict(sparsity=sparsity, mu=mu, max_iter=max_iter, tol=tol).items() if value is not None}
    with timer.stage("nmf"):
        result = sparse_nmf(problem.affinity, k, row_scale=problem.row_scale, symmetric=True,
                            solver=solver, init=init, seed=seed, **nmf_options)
    with timer.stage("labels"):
        labels = argmax_labels(result.memberships)
        labels = finalize_labels(labels, problem.mesh, problem.graph, split=split_regions,
                                 min_region_fraction=min_region_fraction)
    mesh = problem.mesh
    return Segmentation(
        labels=mesh.to_source(labels),
        memberships=np.ascontiguousarray(mesh.to_source(result.memberships.T).T),
        basis=result.W.astype(np.float32),
        objective=np.asarray(result.objective, dtype=np.float64),
        n_iter=int(result.n_iter),
        n_segments=k,
        n_regions=int(labels.max()) + 1,
        timings={**problem.timings, **timer.seconds},
        params={"solver": solver, "sparsity": sparsity, "mu": mu, "init": init, "seed": seed,
                "split_regions": split_regions, "min_region_fraction": min_region_fraction},
    )


def _check_k(k: Any, n_faces: int) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise ParameterError(f"n_segments must be an integer, got {k!r}")
    if k < 1:
        raise ParameterError(f"n_segments must be at least 1, got {k}")
    if k > n_faces:
        raise ParameterError(f"n_segments={k} exceeds the number of faces ({n_faces})")
    return int(k)


def _check_non_negative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float, np.floating)) and np.isfinite(value) and value >= 0):
        raise ParameterError(f"{name} must be a non-negative number, got {value!r}")


def _check_unit_interval(name: str, value: float) -> None:
    _check_non_negative(name, value)
    if value > 1:
        raise ParameterError(f"{name} must lie in [0, 1], got {value}")


class NMFSegmenter:
    """Segment a triangle mesh into parts with sparse NMF of its face-affinity Markov matrix.

    Parameters
    ----------
    n_segments : int, default 5
        Rank k of the factorisation (the number of parts sought).
    method : {"nmf"}, default "nmf"
    resolution : {"full"}, default "full"
        Where the method runs; ``full`` builds a dense (m, m) matrix and is bounded by
        ``max_memory``.
    solver : {"hals", "anls"}, default "hals"
        ``hals`` is the fast hierarchical ALS; ``anls`` the paper's alternating NNLS.
    affinity : {"reciprocal", "gaussian"}, default "reciprocal"
    delta : float, default 0.03
        Weight of the geodesic term in the local distance (the rest is angular).
    eta : float, default 0.15
        Angular weight of convex edges (concave edges weigh 1).
    sparsity : float, optional
        L1 penalty λ on the memberships H (default: the solver's default).
    mu : float, optional
        Frobenius penalty μ on the basis W (default: the solver's default).
    init : {"nndsvd", "random"}, default "nndsvd"
    max_iter, tol : optional
        NMF stopping rule (defaults: the solver's).
    seed : int, default 0
        Seed of every random choice; equal seeds give equal labels.
    split_regions : bool, default True
        Split labels into connected regions.
    min_region_fraction : float, default 0.005
        Merge regions smaller than this fraction of the surface area into a neighbour.
    max_memory : int or str, default "4GiB"
        Budget for the full-resolution method.
    progress : bool, default False
        Show progress bars on stderr.

    Attributes
    ----------
    labels_ : (n_faces,) int64 array
        Region per input face, 0 = largest.
    memberships_ : (k, n_faces) float32 array
        Soft memberships H, columns summing to 1.
    basis_ : (n_faces, k) float32 array
        The NMF basis W.
    objective_ : (n_iter_ + 1,) float64 array
    n_iter_ : int
    n_regions_ : int
    timings_ : dict of str to float
        Seconds per stage.
    segmentation_ : Segmentation
    """

    def __init__(
        self,
        n_segments: int = 5,
        *,
        method: str = "nmf",
        resolution: str = "full",
        solver: str = "hals",
        affinity: str = "reciprocal",
        delta: float = 0.03,
        eta: float = 0.15,
        sparsity: float | None = None,
        mu: float | None = None,
        init: str = "nndsvd",
        max_iter: int | None = None,
        tol: float | None = None,
        seed: int = 0,
        split_regions: bool = True,
        min_region_fraction: float = 0.005,
        max_memory: int | str = DEFAULT_MAX_MEMORY,
        progress: bool = False,
    ) -> None:
        self.n_segments = n_segments
        self.method = method
        self.resolution = resolution
        self.solver = solver
        self.affinity = affinity
        self.delta = delta
        self.eta = eta
        self.sparsity = sparsity
        self.mu = mu
        self.init = init
        self.max_iter = max_iter
        self.tol = tol
        self.seed = seed
        self.split_regions = split_regions
        self.min_region_fraction = min_region_fraction
        self.max_memory = max_memory
        self.progress = progress

    def get_params(self) -> dict[str, Any]:
        """Constructor parameters by name (as in scikit-learn)."""
        names = inspect.signature(type(self).__init__).parameters
        return {name: getattr(self, name) for name in names if name != "self"}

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
        return self.fit(mesh, F).labels_


_PREPARE_KEYS = ("affinity", "delta", "eta", "max_memory", "progress")


def segment_many(mesh_or_vertices: Any, F: Any = None, n_segments: Sequence[int] = (5,),
                 **params: Any) -> list[Segmentation]:
    """Segment one mesh for several k, computing distances and affinity only once.

    Parameters are those of :class:`NMFSegmenter`.

    Returns
    -------
    list of Segmentation
        One per value of ``n_segments``, in order.
    """
    method = params.pop("method", "nmf")
    resolution = params.pop("resolution", "full")
    if method not in METHODS:
        raise ParameterError(f"method must be one of {METHODS}, got {method!r}")
    if resolution not in RESOLUTIONS:
        raise ParameterError(f"resolution must be one of {RESOLUTIONS}, got {resolution!r}")
    if params.get("solver", "hals") not in SOLVERS:
        raise ParameterError(f"solver must be one of {SOLVERS}, got {params['solver']!r}")
    mesh = as_mesh(mesh_or_vertices, F)
    ks = [_check_k(k, mesh.n_faces) for k in n_segments]
    prepare_params = {key: params.pop(key) for key in _PREPARE_KEYS if key in params}
    problem = prepare_affinity(mesh, **prepare_params)
    results = []
    for k in ks:
        result = segment_problem(problem, k, **params)
        shared = {"method": method, "resolution": resolution, "delta": prepare_params.get("delta", 0.03),
                  "eta": prepare_params.get("eta", 0.15),
                  "affinity": prepare_params.get("affinity", "reciprocal")}
        results.append(Segmentation(**{**vars(result), "params": {**shared, **result.params}}))
    return results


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
