"""The result of segmenting one mesh with one k, per face of the input."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from . import __version__
from .factorize import Factorization
from .mesh import Mesh
from .params import Params


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Result of segmenting one mesh with one ``k``.

    Attributes
    ----------
    labels : (n_source_faces,) int64 array
        Region of every face of the input (file faces, in file order), 0 = largest region.
    memberships : (k, n_source_faces) float32 array or None
        Soft memberships (normalised columns of H); each column sums to 1. None for a mesh
        segmented out of core (:mod:`multinmf.outofcore`).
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
        Facts about the run, e.g. the proxy size and the refinement band at ``multires``, and
        ``fewer_regions`` or ``more_regions``, the reason, when the region count is not
        ``n_segments``, and ``component_ranks``, the factors given to each connected component.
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


def make_segmentation(mesh: Mesh, labels: np.ndarray, factors: Factorization, k: int,
                      timings: dict[str, float], params: Params,
                      memberships: np.ndarray | None = None, info: dict | None = None) -> Segmentation:
    """Assemble a :class:`Segmentation` with per-source-face labels and memberships.

    Parameters
    ----------
    mesh : Mesh
    labels : (m,) int array
        Final region per triangle of ``mesh``.
    factors : Factorization
    k : int
    timings : dict
    params : Params
    memberships : (k, m) float32 array, optional
        Memberships per triangle (default ``factors.memberships``).
    info : dict, optional
    """
    memberships = factors.memberships if memberships is None else memberships
    return labelled_segmentation(mesh.to_source(labels), factors, k, timings, params,
                                 np.ascontiguousarray(mesh.to_source(memberships.T).T), info)


def labelled_segmentation(labels: np.ndarray, factors: Factorization, k: int, timings: dict[str, float],
                          params: Params, memberships: np.ndarray | None = None,
                          info: dict | None = None) -> Segmentation:
    """:func:`make_segmentation` of labels already per file face (``memberships`` None out of
    core, where k floats per face would not fit)."""
    n_regions = int(labels.max()) + 1
    shortfall = fewer_regions_reason(n_regions, k, factors.memberships, params.min_region_fraction)
    info = {**(info or {}), **({"fewer_regions": shortfall} if shortfall else {})}
    if factors.component_ranks:
        info["component_ranks"] = list(factors.component_ranks)
    if n_regions > k:
        info["more_regions"] = more_regions_reason(n_regions, k, factors.component_ranks)
    return Segmentation(
        labels=labels,
        memberships=memberships,
        basis=factors.basis,
        objective=np.asarray(factors.objective, dtype=np.float64),
        n_iter=int(factors.n_iter),
        n_segments=k,
        n_regions=n_regions,
        timings=timings,
        params={**params.to_json(), "k": k},
        info=info,
    )


def nested_segmentation(result: Segmentation, labels: np.ndarray) -> Segmentation:
    """``result`` with the ``labels`` (per file face) of its level in a nesting, without memberships;
    its ``info`` gives the region count of its own run (``flat_regions``) and says why the count
    is not k."""
    n_regions = int(labels.max()) + 1
    k = result.n_segments
    info = {name: value for name, value in result.info.items() if name not in ("fewer_regions", "more_regions")}
    info["flat_regions"] = result.n_regions
    if n_regions < k:
        info["fewer_regions"] = (result.info["fewer_regions"] if n_regions == result.n_regions else
                                 f"it nests in the segmentation of a larger k, which has only {n_regions} regions")
    if n_regions > k:
        info["more_regions"] = result.info.get("more_regions") or (
            "it nests in the segmentation of a larger k, whose regions do not merge into fewer "
            "(separate connected components)")
    return replace(result, labels=labels, memberships=None, n_regions=n_regions, info=info)


def fewer_regions_reason(n_regions: int, k: int, memberships: np.ndarray, min_region_fraction: float) -> str | None:
    """Why a segmentation into ``k`` parts has only ``n_regions`` regions; None when it has k or more.

    Parameters
    ----------
    n_regions, k : int
    memberships : (k, p) array
        The factorisation's memberships, on the faces it factorised (the proxy's, at multires).
    min_region_fraction : float
        The fraction of the area below which regions were merged into their neighbours.
    """
    if n_regions >= k:
        return None
    winning = len(np.unique(np.argmax(memberships, axis=0))) if memberships.size else 0
    if winning < k:
        return (f"{k - winning} of the {k} factors is the largest membership of no face: the shape "
                f"offers fewer parts than k at this scale")
    return (f"every factor won faces, but {k - n_regions} parts were merged into their neighbours: too small "
            f"(under {min_region_fraction:.1%} of the area, --min-region-fraction), too thin to keep, or "
            f"inside crease patches mostly covered by other parts (--no-snap-creases)")


def more_regions_reason(n_regions: int, k: int, component_ranks: tuple[int, ...]) -> str:
    """Why a segmentation into ``k`` parts has ``n_regions > k`` regions."""
    unranked = sum(rank == 0 for rank in component_ranks)
    if unranked:
        return (f"{unranked} connected components too small for a factor of their own (the rank is "
                f"shared by area) are regions of their own")
    return "a factor's region came out in several pieces too large to merge"
