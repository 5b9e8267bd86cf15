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
import os
import re
import tempfile
import textwrap
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from .affinity import AffinityProblem, prepare_affinities
from .errors import ParameterError
from .factorize import AUTO_K, Factorization, Memo, check_k, factorize_for_k
from .forks import fork_map
from .formats import as_mesh
from .graph import dual_graph
from .hierarchy import Hierarchy, nest
from .labels import argmax_labels, finalize_labels
from .multires import build_proxy, proxy_problems, segment_with_proxy
from .outofcore import FileMesh, build_tiles, factorize, prepare, segment_tiles, spilled
from .params import PREPARE, keyword_parameters, make_params, numpydoc_parameters, specs
from .progress import Timer
from .result import Segmentation, make_segmentation, nested_segmentation
from .validation import parse_bytes

__all__ = ["NestedSegmentations", "OutOfCoreSolver", "SegmentationSolver", "segment", "segment_many",
           "segment_nested", "segment_out_of_core", "with_pipeline_keywords"]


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


@dataclass(frozen=True, eq=False)
class NestedSegmentations:
    """Segmentations of one mesh that nest, and their tree.

    Attributes
    ----------
    segmentations : list of Segmentation
        One per k, by increasing k; their ``memberships`` are None (the factors of a level's own
        run do not describe its merged regions).
    hierarchy : Hierarchy
        The levels' regions, parents and split strengths (:meth:`Hierarchy.tree` for JSON).
    """

    segmentations: list[Segmentation]
    hierarchy: Hierarchy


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
        self._factorizations: Memo = {}  # each k factorised once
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
        return proxy_problems(self.proxy.mesh, self.params)

    def check_k(self, n_segments: Any) -> int | str:
        """Validate a number of segments against the mesh (and the proxy); ``"auto"`` passes."""
        k = check_k(n_segments, self.mesh.n_faces)
        return k if self.proxy is None else _check_proxy_k(k, self.proxy.mesh.n_faces, self.params.proxy_faces)

    def segment(self, n_segments: int | str = 5, **params: Any) -> Segmentation:
        """Segment the mesh into ``n_segments`` parts (``"auto"``: the k ≤ 12 of
        :func:`multinmf.factorize.choose_k`).

        ``params`` override the solver's parameters that act after the affinity.
        """
        options = self._options(params)
        k = self.check_k(n_segments)
        if self.proxy is None:
            return self._segment_full(k, options)
        shared = {**self._timer.seconds, **{f"proxy_{name}": s for name, s in self.problems[0].timings.items()}}
        return segment_with_proxy(self.mesh, self.graph, self.proxy, self.problems, k, options, shared,
                                  self.map_patches, self._factorizations)

    def segment_many(self, n_segments: Sequence[int | str]) -> list[Segmentation]:
        """One :class:`Segmentation` per value of ``n_segments``, every k checked first."""
        ks = [self.check_k(k) for k in n_segments]
        return [self.segment(k) for k in ks]

    def segment_nested(self, n_segments: Sequence[int | str]) -> NestedSegmentations:
        """Segmentations that nest: every region at a larger k lies inside one region at a smaller k.

        The largest k is segmented as by :meth:`segment`; each smaller k merges regions of the
        next larger one (see :mod:`multinmf.hierarchy`). ``["auto"]`` chooses k as :meth:`segment`
        does and nests every k from 2 up to it.
        """
        ks = [self.check_k(k) for k in n_segments]
        if AUTO_K in ks:
            if len(ks) > 1:
                raise ParameterError("n_segments: 'auto' nests every k from 2 to the k it chooses; give it alone")
            chosen = self.segment(AUTO_K)
            flat = [*self.segment_many(range(2, chosen.n_segments)), chosen]
        else:
            flat = self.segment_many(sorted(set(ks)))
        mesh = self.mesh
        graph = self.graph if self.graph is not None else self.problems[0].graph
        hierarchy = nest({result.n_segments: result.labels[mesh.face_origin] for result in flat}, mesh, graph,
                         self.params.eta, self.params.angular)
        return NestedSegmentations([nested_segmentation(result, mesh.to_source(level.labels))
                                    for result, level in zip(flat, hierarchy.levels)], hierarchy)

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

        def final_labels(problem: AffinityProblem, factors: Factorization) -> np.ndarray:
            return finalize_labels(argmax_labels(factors.memberships), problem.mesh, problem.graph,
                                   split=params.split_regions, min_region_fraction=params.min_region_fraction)

        with timer.stage("choose_k" if k == AUTO_K else params.method):
            k, problem, factors, labels = factorize_for_k(self.problems, k, params, final_labels,
                                                          self._factorizations, fork_map)
        return make_segmentation(problem.mesh, labels, factors, k, {**problem.timings, **timer.seconds},
                                 params, info={"chosen_affinity": problem.kind})


def _check_proxy_k(k: int | str, n_proxy: int, proxy_faces: int) -> int | str:
    """Refuse a k over the ``n_proxy`` faces of a proxy sought with ``proxy_faces``."""
    if k == AUTO_K or k <= n_proxy:
        return k
    if n_proxy < proxy_faces:  # the mesh itself simplifies to fewer faces
        raise ParameterError(f"n_segments={k} exceeds the {n_proxy} distinct faces the mesh "
                             f"simplifies to (repeated or degenerate faces)")
    raise ParameterError(f"n_segments={k} exceeds the {n_proxy} faces of the proxy; raise --proxy-faces")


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
        The values of k (``"auto"``: the k ≤ 12 of :func:`multinmf.factorize.choose_k`).
    map_patches : callable, default ``map``
        Multires only: how the refinement's independent problems are solved (see
        :class:`SegmentationSolver`).
    {parameters}

    Returns
    -------
    list of Segmentation
        One per value of ``n_segments``, in order.
    """
    solver, ks = _checked_solver(mesh, F, n_segments, map_patches, params)
    return solver.segment_many(ks)


def _checked_solver(mesh: Any, F: Any, n_segments: Sequence[int | str], map_patches: Callable,
                    params: dict[str, Any]) -> tuple[SegmentationSolver, list[int | str]]:
    """The solver of the function twins, every parameter and k checked before the graph and proxy
    are built (bad parameters before the mesh is even read)."""
    make_params(params)
    mesh = as_mesh(mesh, F)
    ks = [check_k(k, mesh.n_faces) for k in n_segments]
    return SegmentationSolver(mesh, map_patches=map_patches, **params), ks


@with_pipeline_keywords
def segment_nested(mesh: Any, F: Any = None, n_segments: Sequence[int | str] = (2, 3, 4, 5, 6), *,
                   map_patches: Callable = map, **params: Any) -> NestedSegmentations:
    """Function twin of :meth:`SegmentationSolver.segment_nested`: segmentations for several k
    that nest (every region at a larger k inside one region at a smaller k).

    Parameters
    ----------
    mesh : Mesh, trimesh.Trimesh, path, or (n, 3) float array
    F : (m, 3) int array, optional
        Faces, when vertices are given as an array.
    n_segments : sequence of int, or ["auto"]
        The values of k (``["auto"]``: every k from 2 to the one chosen as by :func:`segment`).
    map_patches : callable, default ``map``
        Multires only: how the refinement's independent problems are solved.
    {parameters}

    Returns
    -------
    NestedSegmentations
    """
    solver, ks = _checked_solver(mesh, F, n_segments, map_patches, params)
    return solver.segment_nested(ks)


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


class OutOfCoreSolver:
    """Segment a binary PLY mesh larger than memory for any number of segments, within the
    ``max_memory`` budget, in tiles (see :mod:`multinmf.outofcore`).

    The faces are read from the file a block at a time; the proxy is the one the whole mesh in
    memory would give, and the boundaries are refined tile by tile. The proxy and its problems
    are made once; each :meth:`segments` call cuts the mesh into tiles once for all its values
    of k, factorises the proxy, refines and stitches the tiles for each k, and removes the tiles'
    files.

    Parameters
    ----------
    path : str or path-like
        A binary PLY file of triangles.
    tile_dir : path-like, optional
        The directory in which the tiles' files go, in a directory of their own (every Dask worker
        must see it: a shared filesystem); default the system's temporary directory.
    workers : int, default 1
        How many tiles ``map_tiles`` refines at once: the tiles are sized so that all of them fit
        in the budget together.
    tile_faces : int, optional
        At most this many faces per tile (default: as many as the budget allows).
    map_tiles : callable, default ``map``
        ``map``-like engine for the tiles, e.g. :class:`multinmf.cluster.ClusterMap` (same labels).
    {parameters}

    Raises
    ------
    MemoryBudgetError
        ``max_memory`` is below :func:`multinmf.outofcore.memory_floor` for the file's counts
        (checked from its header, before the mesh is read).
    """

    def __init__(self, path: str | os.PathLike, *, tile_dir: str | os.PathLike | None = None, workers: int = 1,
                 tile_faces: int | None = None, map_tiles: Callable = map, **params: Any) -> None:
        self.params = make_params(params)
        self.tile_dir, self.map_tiles = tile_dir, map_tiles
        self.run = prepare(path, self.params, parse_bytes(self.params.max_memory), workers, tile_faces)

    @property
    def mesh(self) -> FileMesh:
        """The mesh (its vertices in memory, or memory-mapped while the tiles are refined)."""
        return self.run.mesh

    def check_k(self, n_segments: Any) -> int | str:
        """Validate a number of segments against the mesh and its proxy; ``"auto"`` passes."""
        k = check_k(n_segments, self.mesh.n_faces)
        return _check_proxy_k(k, self.run.proxy.n_faces, self.params.proxy_faces)

    def segment(self, n_segments: int | str = 5) -> Segmentation:
        """The :class:`Segmentation` into ``n_segments`` parts, without memberships."""
        return next(self.segments([n_segments]))

    def segments(self, n_segments: Sequence[int | str]) -> Iterator[Segmentation]:
        """One :class:`Segmentation` per value of ``n_segments``, in turn (every k checked first):
        the mesh is cut into tiles once for all of them; the tiles' files are removed at the end."""
        ks = [self.check_k(k) for k in n_segments]
        with tempfile.TemporaryDirectory(prefix="multinmf-tiles-", dir=self.tile_dir) as directory:
            start = time.perf_counter()
            tiles = build_tiles(self.run, self.params, Path(directory))
            seconds = time.perf_counter() - start
            with spilled(self.run, Path(directory)):
                for k in ks:
                    yield segment_tiles(self.run, factorize(self.run, k, self.params), tiles, self.params,
                                        self.map_tiles, seconds)


with_pipeline_keywords(OutOfCoreSolver.__init__)
OutOfCoreSolver.__doc__ = document_parameters(OutOfCoreSolver.__doc__)


@with_pipeline_keywords
def segment_out_of_core(path: str | os.PathLike, n_segments: Sequence[int | str] = (5,), *,
                        tile_dir: str | os.PathLike | None = None, workers: int = 1, tile_faces: int | None = None,
                        map_tiles: Callable = map, **params: Any) -> list[Segmentation]:
    """Function twin of :class:`OutOfCoreSolver`: one :class:`Segmentation` (without memberships)
    per value of ``n_segments``, every k checked before the tiles are refined.

    Parameters
    ----------
    path : str or path-like
        A binary PLY file of triangles.
    n_segments : sequence of int or "auto"
    tile_dir, workers, tile_faces, map_tiles
        See :class:`OutOfCoreSolver`.
    {parameters}

    Returns
    -------
    list of Segmentation
    """
    solver = OutOfCoreSolver(path, tile_dir=tile_dir, workers=workers, tile_faces=tile_faces, map_tiles=map_tiles,
                             **params)
    return list(solver.segments(n_segments))
