"""The public API: a solver that keeps a mesh's k-independent work and the function twins
:func:`segment` and :func:`segment_many` (the scikit-learn estimator is in :mod:`multinmf.estimator`).

``resolution="full"`` runs the paper's method on the mesh itself: dual graph -> local distances
-> all-pairs geodesic distances -> affinity -> Markov matrix ``S = D^-1 A`` (implicit) -> sparse
NMF ``S ~ W H`` (or the spectral baseline) -> argmax labels -> region post-processing.
``resolution="multires"`` (the default) runs the same method on a decimated proxy and carries the
result back to every face (see :mod:`multinmf.multires`).

Every keyword parameter is declared once, in :class:`multinmf.params.Params`; the signatures and
docstrings here are derived from it.
"""

from __future__ import annotations

import inspect
import re
import textwrap
from functools import cached_property
from typing import Any, Callable, Sequence

import numpy as np

from .affinity import PROXY_ADVICE, AffinityProblem, prepare_affinities
from .errors import ParameterError
from .factorize import AUTO_K, Factorization, best_factorization, check_k, resolve_k
from .formats import as_mesh
from .graph import dual_graph
from .labels import argmax_labels, finalize_labels
from .multires import build_proxy, segment_with_proxy
from .params import PREPARE, keyword_parameters, make_params, numpydoc_parameters, specs
from .progress import Timer
from .result import Segmentation, make_segmentation

__all__ = ["SegmentationSolver", "segment", "segment_many", "with_pipeline_keywords"]


def with_pipeline_keywords(function: Callable) -> Callable:
    """Give ``function`` (which takes ``**params``) the explicit keyword signature of every pipeline
    parameter, and fill the ``{parameters}`` line of its docstring with their documentation."""
    signature = inspect.signature(function)
    fixed = [p for p in signature.parameters.values() if p.kind is not p.VAR_KEYWORD]
    function.__signature__ = signature.replace(parameters=[*fixed, *keyword_parameters()])
    if function.__doc__:
        function.__doc__ = document_parameters(function.__doc__)
    return function


def document_parameters(doc: str) -> str:
    """``doc`` with its ``{parameters}`` line replaced by the numpydoc of every pipeline parameter."""
    line = re.search(r"^([ \t]*)\{parameters\}$", doc, re.MULTILINE)
    return doc[:line.start()] + textwrap.indent(numpydoc_parameters(), line.group(1)) + doc[line.end():]


class SegmentationSolver:
    """Segment one mesh for any number of segments, computing the k-independent work once.

    The dual graph, the proxy (``multires``) and the candidate affinities (all-pairs distances)
    are kept, so each :meth:`segment` call only factorises and refines. Parameters that act after
    the affinity (method, solver, sparsity, seed, refinement, ...) may be changed per call.

    Parameters
    ----------
    mesh : Mesh, trimesh.Trimesh, path, or (n, 3) float array
    F : (m, 3) int array, optional
        Faces, when vertices are given as an array.
    map_patches : callable, default ``map``
        Multires only: how the refinement's independent problems are solved, e.g.
        :class:`multinmf.cluster.ClusterMap` to run them on a Dask cluster (same labels).
    {parameters}

    Examples
    --------
    >>> from multinmf import SegmentationSolver, datasets
    >>> shape = datasets.make("table", 1500)
    >>> solver = SegmentationSolver(shape.vertices, shape.faces)
    >>> [solver.segment(k).n_regions for k in (3, 5)]
    [3, 5]
    """

    def __init__(self, mesh: Any, F: Any = None, *, map_patches: Callable = map, **params: Any) -> None:
        self.params = make_params(params)
        self.mesh = as_mesh(mesh, F).normalized  # extreme scales: an exact power-of-two copy; labels carry over
        self.map_patches = map_patches
        self._timer = Timer()
        self.graph = self.proxy = None
        if self.params.resolution == "multires":
            with self._timer.stage("graph"):
                self.graph = dual_graph(self.mesh)
            with self._timer.stage("proxy"):
                self.proxy = build_proxy(self.mesh, self.graph, self.params.proxy_faces,
                                         self.params.min_region_fraction)

    @cached_property
    def problems(self) -> list[AffinityProblem]:
        """The candidate affinity problems of the mesh (of its proxy at ``multires``)."""
        if self.proxy is None:
            return prepare_affinities(self.mesh, **self.params.affinity_options())
        # the proxy's distances are equal up to float32 rounding with fewer Dijkstra sources
        return prepare_affinities(self.proxy.mesh, **self.params.affinity_options(), advice=PROXY_ADVICE,
                                  exact_distances=False)

    def check_k(self, n_segments: Any) -> int | str:
        """Validate a number of segments against the mesh (and the proxy); ``"auto"`` passes."""
        k = check_k(n_segments, self.mesh.n_faces)
        if self.proxy is not None and k != AUTO_K and k > self.proxy.mesh.n_faces:
            n_proxy = self.proxy.mesh.n_faces
            if n_proxy < self.params.proxy_faces:  # the mesh itself simplifies to fewer faces
                raise ParameterError(f"n_segments={k} exceeds the {n_proxy} distinct faces the mesh "
                                     f"simplifies to (repeated or degenerate faces)")
            raise ParameterError(f"n_segments={k} exceeds the {n_proxy} faces of the proxy; raise --proxy-faces")
        return k

    def segment(self, n_segments: int | str = 5, **params: Any) -> Segmentation:
        """Segment the mesh into ``n_segments`` parts (``"auto"``: the largest eigengap, k ≤ 12).

        ``params`` override the solver's parameters that act after the affinity.
        """
        options = self._options(params)
        k = self.check_k(n_segments)
        if self.proxy is None:
            return self._segment_full(k, options)
        shared = {**self._timer.seconds, **{f"proxy_{name}": s for name, s in self.problems[0].timings.items()}}
        return segment_with_proxy(self.mesh, self.graph, self.proxy, self.problems, k, options, shared,
                                  self.map_patches)

    def segment_many(self, n_segments: Sequence[int | str]) -> list[Segmentation]:
        """One :class:`Segmentation` per value of ``n_segments``, every k checked first."""
        ks = [self.check_k(k) for k in n_segments]
        return [self.segment(k) for k in ks]

    def _options(self, params: dict[str, Any]):
        options = make_params(params, base=self.params)
        fixed = [name for name in params if specs()[name].stage == PREPARE
                 and getattr(options, name) != getattr(self.params, name)]
        if fixed:
            raise ParameterError(f"{', '.join(fixed)} shape the solver's precompute; make a new "
                                 f"SegmentationSolver to change them")
        return options

    def _segment_full(self, k: int | str, params) -> Segmentation:
        timer = Timer()
        with timer.stage("choose_k"):
            k = resolve_k(self.problems[0], k)

        def final_labels(problem: AffinityProblem, factors: Factorization) -> np.ndarray:
            return finalize_labels(argmax_labels(factors.memberships), problem.mesh, problem.graph,
                                   split=params.split_regions, min_region_fraction=params.min_region_fraction)

        with timer.stage(params.method):
            problem, factors, labels = best_factorization(self.problems, k, params, final_labels)
        return make_segmentation(problem.mesh, labels, factors, k, {**problem.timings, **timer.seconds},
                                 params, info={"chosen_affinity": problem.kind})


with_pipeline_keywords(SegmentationSolver.__init__)
SegmentationSolver.__doc__ = document_parameters(SegmentationSolver.__doc__)


@with_pipeline_keywords
def segment_many(mesh: Any, F: Any = None, n_segments: Sequence[int | str] = (5,), *,
                 map_patches: Callable = map, **params: Any) -> list[Segmentation]:
    """Segment one mesh for several k, computing distances and affinity only once.

    Parameters
    ----------
    mesh : Mesh, trimesh.Trimesh, path, or (n, 3) float array
    F : (m, 3) int array, optional
        Faces, when vertices are given as an array.
    n_segments : sequence of int or "auto"
        The values of k (``"auto"``: the largest eigengap of the normalised affinity, k ≤ 12).
    map_patches : callable, default ``map``
        Multires only: how the refinement's independent problems are solved (see
        :class:`SegmentationSolver`).
    {parameters}

    Returns
    -------
    list of Segmentation
        One per value of ``n_segments``, in order.
    """
    make_params(params)  # refuse bad parameters before reading the mesh
    mesh = as_mesh(mesh, F)
    ks = [check_k(k, mesh.n_faces) for k in n_segments]
    return SegmentationSolver(mesh, map_patches=map_patches, **params).segment_many(ks)


@with_pipeline_keywords
def segment(mesh: Any, F: Any = None, n_segments: int | str = 5, *, map_patches: Callable = map,
            **params: Any) -> Segmentation:
    """Function twin of :class:`NMFSegmenter`: segment a mesh and return a :class:`Segmentation`.

    Parameters
    ----------
    mesh : Mesh, trimesh.Trimesh, path, or (n, 3) float array
    F : (m, 3) int array, optional
        Faces, when vertices are given as an array.
    n_segments : int or "auto", default 5
        Rank k of the factorisation (the number of parts sought).
    map_patches : callable, default ``map``
        Multires only: how the refinement's independent problems are solved.
    {parameters}

    Returns
    -------
    Segmentation
    """
    return segment_many(mesh, F, [n_segments], map_patches=map_patches, **params)[0]
