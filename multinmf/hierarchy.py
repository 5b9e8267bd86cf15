"""Nested segmentations: every region at k + 1 parts lies inside one region at k.

Rank-k factorisations for different k need not nest: the horse at k = 7 cuts its torso into
slabs that do not refine its k = 6 parts. Here the finest segmentation asked for is kept as it
is, and each coarser level merges regions of the level below it, two adjacent regions at a time,
the pair whose merging agrees best with that level's own flat segmentation (the Rand index
counted by area). Each level is then as close as nesting allows to what the flat run gives at
its k, and the cuts of every level are cuts of the finest one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .graph import DualGraph
from .concavity import cut_bend_density, region_boundaries
from .labels import number_by_area
from .mesh import Mesh, dense_ids


@dataclass(frozen=True, eq=False)
class Level:
    """One level of a :class:`Hierarchy`.

    Attributes
    ----------
    k : int
        The number of segments asked for at this level.
    labels : (m,) int64 array
        Region of every face. The coarsest level is numbered by decreasing area; at a finer
        level, the largest child of each region keeps its id and the other children take the
        next ids, by decreasing area (so a part keeps its colour as it splits).
    parent : (r,) int64 array
        For each region, the region of the next coarser level that holds it (empty at the
        coarsest level).
    split_strength : (p,) float64 array
        For each region of the next coarser level, the strength of the cuts that split it at
        this level (the mean bend density along them over the surface's, as in
        :func:`multinmf.concavity.cut_concavity`: higher = deeper concave creases); NaN where the
        region is not split (empty at the coarsest level).
    """

    k: int
    labels: np.ndarray
    parent: np.ndarray
    split_strength: np.ndarray

    @property
    def n_regions(self) -> int:
        return int(self.labels.max()) + 1 if len(self.labels) else 0


@dataclass(frozen=True, eq=False)
class Hierarchy:
    """Nested segmentations of one mesh, coarsest level first."""

    levels: tuple[Level, ...]

    def tree(self) -> dict:
        """JSON-serialisable description: per level, its k, regions, each region's parent and the
        strength of each split."""
        return {"levels": [{"k": level.k, "n_regions": level.n_regions, "parent": level.parent.tolist(),
                            "splits": [{"region": int(p), "children": np.flatnonzero(level.parent == p).tolist(),
                                        "strength": round(float(s), 4)}
                                       for p, s in enumerate(level.split_strength) if np.isfinite(s)]}
                           for level in self.levels]}


def nest(flat: Mapping[int, np.ndarray], mesh: Mesh, graph: DualGraph, eta: float, angular: str) -> Hierarchy:
    """Nested segmentations from flat segmentations at several k.

    Parameters
    ----------
    flat : mapping of int to (m,) int array
        Labels of the flat segmentation at each k (connected regions, e.g. final labels).
    mesh, graph : Mesh, DualGraph
    eta, angular
        The bend of the split strengths, as in :func:`multinmf.concavity.cut_concavity`.

    Returns
    -------
    Hierarchy
        One level per k. The finest level's regions are those of its flat segmentation; a coarser
        level has as many regions as its flat segmentation (or the regions of the level below
        it, if that has fewer; or one per connected component, if fewer cannot be reached).
    """
    ks = sorted(flat)
    areas = mesh.face_areas
    i, j = graph.pairs.T
    nested = {ks[-1]: number_by_area(np.asarray(flat[ks[-1]]), areas)}
    for finer, k in zip(ks[::-1], ks[-2::-1]):
        nested[k] = number_by_area(_merge_towards(nested[finer], np.asarray(flat[k]), areas, graph), areas)
    for coarser, k in zip(ks, ks[1:]):
        nested[k] = _keep_parent_ids(nested[k], nested[coarser], areas)
    strength = _pair_strength(nested[ks[-1]], mesh, graph, eta, angular)
    levels = [Level(ks[0], nested[ks[0]], np.zeros(0, np.int64), np.zeros(0))]
    levels += [_level(k, nested[k], nested[coarser], strength, i, j) for coarser, k in zip(ks, ks[1:])]
    return Hierarchy(tuple(levels))


def _keep_parent_ids(fine: np.ndarray, coarse: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """Renumber the regions of ``fine`` (nested in ``coarse``) so that the largest child of each
    region keeps its id, and the other children take the next ids by decreasing area: a part
    keeps its id, and its colour, as it splits."""
    fine, n = dense_ids(fine)
    area = np.bincount(fine, weights=areas, minlength=n)
    parent = np.zeros(n, np.int64)
    parent[fine] = coarse
    by_area = np.lexsort((np.arange(n), -area))
    first = np.zeros(n, bool)
    first[by_area[np.unique(parent[by_area], return_index=True)[1]]] = True
    new_id = np.empty(n, np.int64)
    new_id[first] = parent[first]
    others = by_area[~first[by_area]]
    new_id[others] = int(coarse.max()) + 1 + np.arange(len(others))
    return new_id[fine]


def _merge_towards(regions: np.ndarray, target: np.ndarray, areas: np.ndarray, graph: DualGraph) -> np.ndarray:
    """Merge adjacent regions, one pair at a time, towards the labels ``target``, until there
    are no more regions than ``target`` has, or no adjacent pair is left.

    Merging regions ``a`` and ``b`` puts ``A_a A_b`` area pairs together; ``Σ_t C_at C_bt`` of
    them are together in ``target`` too (``C``: the area of each region in each target label).
    The pair with the largest ``2 Σ_t C_at C_bt - A_a A_b`` (the Rand index's gain) merges first.
    """
    regions, n = dense_ids(regions)
    target, n_target = dense_ids(target)
    overlap = _overlap_rows(regions, target, areas, n)  # sparse: a mesh may have thousands of regions
    area = np.bincount(regions, weights=areas, minlength=n)
    adjacent = set(map(tuple, region_boundaries(regions, graph)[1].tolist()))
    parent = np.arange(n)
    alive = n
    while alive > n_target and adjacent:
        a, b = max(adjacent, key=lambda p: (_gain(overlap, area, *p), -p[0], -p[1]))
        for label, shared in overlap[b].items():
            overlap[a][label] = overlap[a].get(label, 0.0) + shared
        area[a] += area[b]
        parent[parent == b] = a
        adjacent = {(min(x, y), max(x, y)) for x, y in ((a if p == b else p, a if q == b else q)
                                                       for p, q in adjacent) if x != y}
        alive -= 1
    return parent[regions]


def _overlap_rows(regions: np.ndarray, target: np.ndarray, areas: np.ndarray, n: int) -> list[dict[int, float]]:
    """For each region, the area it shares with each target label it meets."""
    width = int(target.max()) + 1
    keys, inverse = np.unique(regions * np.int64(width) + target, return_inverse=True)
    shared = np.bincount(inverse.ravel(), weights=areas)
    rows: list[dict[int, float]] = [{} for _ in range(n)]
    for key, value in zip(keys.tolist(), shared.tolist()):
        rows[key // width][key % width] = value
    return rows


def _gain(overlap: list[dict[int, float]], area: np.ndarray, a: int, b: int) -> float:
    together = sum(value * overlap[b].get(label, 0.0) for label, value in overlap[a].items())
    return 2.0 * together - float(area[a] * area[b])


def _pair_strength(labels: np.ndarray, mesh: Mesh, graph: DualGraph, eta: float, angular: str):
    """(density, length) of every dual pair: the bend density of the finest cuts (0 elsewhere)
    and the cut length each pair stands for."""
    labels = np.asarray(labels)
    i, j = graph.pairs.T
    cut = labels[i] != labels[j]
    density, length = np.zeros(len(cut)), np.zeros(len(cut))
    density[cut], length[cut] = cut_bend_density(cut, mesh, graph, eta, angular)
    return density, length


def _level(k: int, fine: np.ndarray, coarse: np.ndarray, pairs_strength, i: np.ndarray, j: np.ndarray) -> Level:
    """The level ``fine`` under the coarser ``coarse``: parents and split strengths."""
    n_fine = int(fine.max()) + 1
    parent = np.zeros(n_fine, np.int64)
    parent[fine] = coarse
    density, length = pairs_strength
    split = (fine[i] != fine[j]) & (coarse[i] == coarse[j])
    n_coarse = int(coarse.max()) + 1
    bend = np.bincount(coarse[i][split], weights=(density * length)[split], minlength=n_coarse)
    total = np.bincount(coarse[i][split], weights=length[split], minlength=n_coarse)
    with np.errstate(invalid="ignore", divide="ignore"):
        strength = np.where(np.bincount(parent, minlength=n_coarse) > 1, bend / total, np.nan)
    return Level(k, fine, parent, strength)
