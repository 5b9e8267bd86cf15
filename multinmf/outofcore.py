"""Out-of-core segmentation: a mesh larger than the memory budget, read from its binary PLY file a
block of faces at a time and refined in spatial tiles.

The passes:

1. **vertices**: read whole (the file's float type), rescaled and welded as in memory;
2. **components**: one pass over the faces, a union-find over their vertices;
3. **proxy**: passes over the faces for the component areas and
   :func:`multinmf.decimate.decimate_part_blocks` (the same proxy as the whole mesh in memory
   gives), which is segmented as in memory (:func:`multinmf.multires.factorize_proxy`);
4. **tiles**: a pass giving every face its cell of :class:`multinmf.tiles.TileGrid`, a k-d split
   of the cells' face counts into tiles sized from the budget, and a pass spooling each face's
   record to its tile and to the halos of the tiles next to it;
5. **refine**: every tile on its own (:func:`multinmf.tiles.refine_tile`, in turn or on Dask):
   projection, boundary refinement, crease patches;
6. **stitch**: crease patches and regions joined across tiles through the faces they share (a
   union-find over the tiles' local ids), then crease snapping, region splitting and merging and
   numbering as :func:`multinmf.labels.snap_to_creases` and :func:`multinmf.labels.finalize_labels`
   do in memory;
7. **outputs**: written by streaming (:func:`multinmf.outputs.write_streamed_outputs`).

The main process takes up to :data:`PASS_BYTES_PER_VERTEX` bytes per vertex in passes 1 to 4,
and :data:`STITCH_BYTES_PER_FACE` per face in pass 6; a tile's refinement takes about
:data:`TILE_BYTES_PER_FACE` per face of the tile, halo included, and the tiles are sized for the
budget less the main process's fixed part (its per-vertex arrays are spilled to files meanwhile).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .affinity import AffinityProblem
from .decimate import decimate_part_blocks
from .errors import MemoryBudgetError
from .factorize import Factorization
from .forks import give_back_freed_memory
from .formats.ply import BinaryPly
from .labels import MAX_PATCH_FRACTION, merge_region_graph, number_by_area
from .mesh import Mesh, block_geometry, blocks, dense_ids, lowest_index_at_position, scale_exponent
from .multires import ProxyLocator, component_targets, factorize_proxy, mean_edge_length, proxy_problems
from .params import Params
from .progress import Timer, progress_bar
from .result import Segmentation, labelled_segmentation
from .tiles import TileGrid, TileJob, map_tiles, spool_record, spool_tiles, tile_inputs
from .validation import format_bytes

#: The tile grid's cells, and so the halos, are the refinement band (``band_width`` proxy edges)
#: plus this many proxy edges wide: at 0.5, 0.09 % of the faces of the 1.1M-face bunny differ from
#: its labels in memory (5 tiles, 1.57 times the faces with the halos); at 2.5, 0.07 % (2.34 times).
HALO_MARGIN = 0.5
#: A halo is one layer of cells as wide as itself, or, where a cell with its halo would hold more
#: faces than a tile may, up to this many layers of narrower cells.
MAX_HALO_LAYERS = 4
#: Peak memory of :func:`multinmf.tiles.refine_tile` per face of a tile, core and halo, k = 8:
#: 289 to 364 bytes on six of the largest tiles of the 42.6M-face mesh at 2 GiB (4.0M to 4.1M
#: faces, 0 to 21 % of them core), 250 to 313 on the three largest of the 10.65M-face mesh at
#: 4 GiB (2.8M to 3.0M, mostly core); the rest is what a process keeps from tile to tile ...
TILE_BYTES_PER_FACE = 380
#: ... the main process's peak per vertex in the passes over the whole mesh: 38 bytes over the
#: interpreter at the 42.6M-face mesh in reading, welding, components and proxy; in the tile pass
#: it holds 20 (float32 coordinates, weld map and component; a float64 file whose values are not
#: float32 holds 12 more; memory-mapped from files while the tiles are refined and stitched,
#: :func:`spilled`) and 4 a face, and writes the tiles' inputs (about 100 bytes a tile face) ...
PASS_BYTES_PER_VERTEX = 40
#: ... and per face once the tiles are refined (labels and piece ids, when stitching) ...
STITCH_BYTES_PER_FACE = 12
#: ... and besides: the interpreter, the libraries, the proxy and its dense matrices ...
FIXED_BYTES = 300 << 20
#: ... and each Dask worker process of a local cluster before its tile.
WORKER_BYTES = 200 << 20
#: The smallest tile, halo included, worth refining on its own.
MIN_TILE_FACES = 100_000


def memory_floor(n_vertices: int, n_faces: int, n_workers: int = 1) -> int:
    """Bytes below which a budget is refused for a mesh of these counts: the largest of the main
    process in the passes over the mesh, while ``n_workers`` tiles of :data:`MIN_TILE_FACES` faces
    are refined, and while the tiles are stitched."""
    passes = FIXED_BYTES + PASS_BYTES_PER_VERTEX * n_vertices
    refining = _refining(n_workers) + n_workers * TILE_BYTES_PER_FACE * MIN_TILE_FACES
    return max(passes, refining, FIXED_BYTES + STITCH_BYTES_PER_FACE * n_faces)


def tile_faces(budget: int, n_vertices: int, n_faces: int, n_workers: int = 1) -> int:
    """Faces per tile, halo included, that keep a run within ``budget`` bytes with ``n_workers``
    tiles refined at once (the main process's per-vertex arrays are spilled to files then)."""
    floor = memory_floor(n_vertices, n_faces, n_workers)
    if budget < floor:
        raise MemoryBudgetError(f"a {format_bytes(budget)} budget is below the "
                                f"{format_bytes(floor, round_up=True)} needed out of core for {n_faces} faces and "
                                f"{n_vertices} vertices"
                                + (f" with {n_workers} workers" if n_workers > 1 else ""))
    return (budget - _refining(n_workers)) // (n_workers * TILE_BYTES_PER_FACE)


def tile_budget(n_tile_faces: int, n_workers: int = 1) -> int:
    """The budget whose tiles (:func:`tile_faces`) hold ``n_tile_faces`` faces."""
    return _refining(n_workers) + n_workers * TILE_BYTES_PER_FACE * n_tile_faces


def _refining(n_workers: int) -> int:
    """Bytes of a run besides its tiles while they are refined: the main process, and the
    workers' when there are several."""
    return FIXED_BYTES + (n_workers * WORKER_BYTES if n_workers > 1 else 0)


@dataclass(frozen=True, eq=False)
class FileMesh:
    """A binary PLY mesh with its vertices in memory (rescaled and welded as :class:`Mesh` does)
    and its faces read from the file in blocks."""

    source: BinaryPly
    vertices: np.ndarray
    exponent: int
    weld: np.ndarray | None

    @classmethod
    def read(cls, source: BinaryPly) -> FileMesh:
        """Read the vertices of ``source``; its faces stay in the file."""
        vertices = source.read_vertices()
        exponent = scale_exponent(vertices)
        if exponent:
            np.ldexp(vertices, exponent, out=vertices)
        single = vertices.astype(np.float32)
        if all(np.array_equal(single[b], vertices[b]) for b in blocks(len(vertices))):  # no float64 copy
            vertices = single  # a float32 file: half the memory, the same values
        del single
        weld = lowest_index_at_position(vertices)
        if weld is not None and len(vertices) < 2**31:
            weld = weld.astype(np.int32)
        return cls(source, vertices, exponent, weld)

    @property
    def n_faces(self) -> int:
        return self.source.n_faces

    def blocks(self, welded: bool = True) -> Iterator[tuple[int, np.ndarray]]:
        """``(start, faces)`` blocks of the file's triangles, welded (for connectivity) or as stored."""
        for start, faces in self.source.face_blocks():
            yield start, (self.weld[faces] if welded and self.weld is not None else faces)


def vertex_components(n_vertices: int, blocks: Iterator[tuple[int, np.ndarray]]) -> np.ndarray:
    """(n,) int32 (int64 past 2**31 vertices) connected component of every vertex, the faces joining
    their corners (two parts touching at a vertex are one component here, unlike the dual graph's)."""
    index_type = np.int32 if n_vertices < 2**31 else np.int64
    parent = np.arange(n_vertices, dtype=index_type)
    seen, index = np.zeros(n_vertices, dtype=bool), np.zeros(n_vertices, dtype=index_type)
    for _, faces in blocks:
        corners = faces.ravel()
        roots = _find(parent, corners)
        parent[corners] = roots
        roots = roots.reshape(-1, 3)
        a, b = np.r_[roots[:, 0], roots[:, 1]], np.r_[roots[:, 1], roots[:, 2]]
        differ = a != b
        if not differ.any():
            continue
        a, b = a[differ], b[differ]
        seen[a] = seen[b] = True
        nodes = np.flatnonzero(seen)  # sorted, without the sort np.unique would make
        seen[nodes] = False
        index[nodes] = np.arange(len(nodes))
        _, component = _components(len(nodes), index[a], index[b])
        first = np.unique(component, return_index=True)[1]  # the lowest node of each component
        parent[nodes] = nodes[first][component]
    roots = _find(parent, np.arange(n_vertices, dtype=index_type))
    del parent, seen, index
    return dense_ids(roots)[0].astype(index_type)


def _find(parent: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """The root of every node of the union-find forest ``parent``."""
    roots = parent[nodes]
    while True:
        above = parent[roots]
        if np.array_equal(above, roots):
            return roots
        roots = above


def _components(n: int, a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of ``n`` nodes joined by the edges ``(a, b)``."""
    graph = sp.coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(n, n))
    return connected_components(graph, directed=False)


@dataclass
class OutOfCoreRun:
    """The k-independent work of an out-of-core run: the mesh, its components, the proxy and its
    problems, the largest tile the budget allows with ``n_workers`` refined at once, and the
    largest asked for (``requested_tile_faces``, None for the budget's)."""

    mesh: FileMesh
    component: np.ndarray
    locator: ProxyLocator
    proxy: Mesh
    edge_length: float
    total_area: float
    box: tuple[np.ndarray, np.ndarray]
    problems: list
    max_tile_faces: int
    n_workers: int
    requested_tile_faces: int | None
    timer: Timer


def prepare(path: str | Path, params: Params, budget: int, n_workers: int = 1,
            max_tile_faces: int | None = None) -> OutOfCoreRun:
    """Passes 1 to 3 (see the module's docstring): the mesh's vertices and components, the proxy and
    its problems; tiles will hold at most ``max_tile_faces`` faces (at most :func:`tile_faces`)."""
    timer = Timer()
    source = BinaryPly.open(path)
    max_tile = tile_faces(budget, source.n_vertices, source.n_faces, n_workers)  # before reading the mesh
    with timer.stage("load"):
        mesh = FileMesh.read(source)
    with timer.stage("components"):
        component = vertex_components(len(mesh.vertices), _progress(mesh, "components", params))
    with timer.stage("proxy"):
        area, low, high = _component_areas(mesh, component)
        targets = component_targets(area, params.proxy_faces, params.min_region_fraction)
        face_blocks = lambda: ((faces, component[faces[:, 0]]) for _, faces in mesh.blocks())  # noqa: E731
        pieces = decimate_part_blocks(mesh.vertices, face_blocks, targets)
        locator = ProxyLocator.of_pieces(pieces, np.flatnonzero(targets))
        proxy = Mesh(locator.vertices, locator.faces, np.arange(len(locator.faces)), len(locator.faces),
                     f"{path} (proxy)")
    with timer.stage("proxy_affinity"):
        problems = proxy_problems(proxy, params)
    return OutOfCoreRun(mesh, component, locator, proxy, mean_edge_length(proxy), float(area.sum()), (low, high),
                        problems, max_tile, n_workers, max_tile_faces, timer)


@dataclass(frozen=True, eq=False)
class ProxySegmentation:
    """The factorisation of the proxy for one k, and its labels."""

    k: int
    problem: AffinityProblem
    factors: Factorization
    labels: np.ndarray
    timer: Timer


@contextmanager
def spilled(run: OutOfCoreRun, directory: Path) -> Iterator[None]:
    """Within the block, the run's per-vertex arrays (vertices, weld map, components) are
    memory-mapped from files in ``directory`` instead of held: the refinement and the stitching
    do not read them, so their pages are not resident then (406 MiB at the 42.6M-face mesh),
    and the outputs read the vertices back from the file. They are read into memory again after it."""
    held = {"vertices": run.mesh.vertices, "weld": run.mesh.weld, "component": run.component}
    paths = {name: directory / f"{name}.npy" for name, values in held.items() if values is not None}
    for name, path in paths.items():
        np.save(path, held[name])
    del held
    _replace_per_vertex(run, {name: np.load(path, mmap_mode="r") for name, path in paths.items()})
    give_back_freed_memory()  # the arrays' pages, if kept, would be resident beside their maps
    try:
        yield
    finally:
        _replace_per_vertex(run, {})  # the maps closed first: their pages and the copies are not resident together
        _replace_per_vertex(run, {name: np.load(path) for name, path in paths.items()})


def _replace_per_vertex(run: OutOfCoreRun, arrays: dict[str, np.ndarray]) -> None:
    """Give ``run`` these ``vertices``, ``weld`` and ``component`` arrays (None when missing)."""
    run.mesh = replace(run.mesh, vertices=arrays.get("vertices"), weld=arrays.get("weld"))
    run.component = arrays.get("component")


def factorize(run: OutOfCoreRun, k: int | str, params: Params) -> ProxySegmentation:
    """Choose k (``"auto"``) and factorise the proxy, as in memory."""
    timer = Timer()
    k, problem, factors, proxy_labels = factorize_proxy(run.problems, k, params, timer)
    return ProxySegmentation(k, problem, factors, proxy_labels, timer)


def build_tiles(run: OutOfCoreRun, params: Params, directory: Path) -> list[Path]:
    """Pass 4: the tile inputs in ``directory`` (which every worker must see)."""
    mesh = run.mesh
    limit = min(run.max_tile_faces, run.requested_tile_faces or run.max_tile_faces)
    cell_of_face = np.empty(mesh.n_faces, dtype=np.int32)  # a grid has at most tiles.MAX_CELLS cells
    for layers in range(1, MAX_HALO_LAYERS + 1):
        grid = TileGrid.covering(*run.box, (params.band_width + HALO_MARGIN) * run.edge_length, layers)
        for start, faces in mesh.blocks():
            cell_of_face[start:start + len(faces)] = grid.cells_of(block_geometry(mesh.vertices, faces)[1])
        counts = np.bincount(cell_of_face, minlength=len(grid.tile_of_cell))
        largest = grid.largest_cell_with_halo(counts)
        if largest <= limit:
            break
    if largest > run.max_tile_faces:  # a tile holds at least a cell and its halo, whatever the budget allows
        raise MemoryBudgetError(f"the densest part of the mesh needs tiles of {largest} faces with their halos, "
                                f"more than the budget's {run.max_tile_faces}: it needs at least "
                                f"{format_bytes(tile_budget(largest, run.n_workers), round_up=True)}")
    grid = grid.split(counts, limit)
    record = spool_record(len(mesh.vertices), mesh.n_faces)
    spool_tiles(grid, cell_of_face, _progress(mesh, "tiles", params), record, directory)
    del cell_of_face
    return list(tile_inputs(mesh.vertices, run.component, grid.n_tiles, record, directory))


def _progress(mesh: FileMesh, desc: str, params: Params) -> Iterator[tuple[int, np.ndarray]]:
    """:meth:`FileMesh.blocks` with a progress bar in faces."""
    with progress_bar(mesh.n_faces, desc, params.progress, unit="face") as progress:
        for start, faces in mesh.blocks():
            yield start, faces
            progress.update(len(faces))


def _component_areas(mesh: FileMesh, component: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(area, low, high)``: the area of every component, and the box of the face centroids."""
    area = np.zeros(int(component.max(initial=-1)) + 1)
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    for _, faces in mesh.blocks():
        cross, centroids = block_geometry(mesh.vertices, faces)
        area += np.bincount(component[faces[:, 0]], weights=0.5 * np.linalg.norm(cross, axis=1),
                            minlength=len(area))
        low, high = np.minimum(low, centroids.min(axis=0)), np.maximum(high, centroids.max(axis=0))
    return area, low, high


def segment_tiles(run: OutOfCoreRun, segmentation: ProxySegmentation, tiles: list[Path], params: Params,
                  map_function: Callable = map, tiles_seconds: float = 0.0) -> Segmentation:
    """Passes 5 and 6 for one k: the :class:`Segmentation` of every face (without memberships).

    ``map_function`` refines the tiles (``map``, or :class:`multinmf.cluster.ClusterMap` on Dask:
    the same labels).
    """
    timer, k, problem = segmentation.timer, segmentation.k, segmentation.problem
    job = TileJob(run.locator, segmentation.labels, segmentation.factors.memberships, run.edge_length, k,
                  replace(params, affinity=problem.kind))
    with timer.stage("refine"):
        results = map_tiles(map_function, tiles, job, params.progress)
    give_back_freed_memory()  # the stitching reads the tiles' labels through maps
    with timer.stage("labels"):
        labels = stitch(results, run.mesh.n_faces, k, params, run.total_area)
    timings = {**run.timer.seconds, **{f"proxy_{n}": s for n, s in run.problems[0].timings.items()},
               "tiles": tiles_seconds, **timer.seconds}
    info = {"proxy_faces": run.proxy.n_faces, "proxy_edge_length": run.edge_length,
            "chosen_affinity": problem.kind, "out_of_core": {"tiles": len(tiles)}}
    return labelled_segmentation(labels, segmentation.factors, k, timings, params, info=info)


def stitch(results: list[str], n_faces: int, k: int, params: Params, total_area: float) -> np.ndarray:
    """The final labels from the tiles' results: crease snapping, then regions split, merged and
    numbered as :func:`multinmf.labels.finalize_labels` does in memory. Per face only the labels
    and the pieces' ids are held; per tile arrays are read (and written) one tile at a time."""
    tiles = [_TileResult(path) for path in results]
    labels = np.empty(n_faces, dtype=np.int32)
    for tile in tiles:
        labels[tile.read("ids")[:tile.n_core]] = tile.read("labels")
    if params.snap_creases:
        labels = _snap(tiles, labels, k, total_area)
    if params.split_regions:
        for tile in tiles:
            tile.write("pieces", _label_pieces(tile, labels))
        region, n_regions, to_global = _join(tiles, "pieces", n_faces)
        del labels
    else:
        region, n_regions = labels, k
    area = np.zeros(n_regions)
    rows, cols, lengths = [], [], []
    for t, tile in enumerate(tiles):
        local = to_global[t][tile.read("pieces")] if params.split_regions else region[tile.read("ids")]
        area += np.bincount(local[:tile.n_core], weights=tile.read("areas"), minlength=n_regions)
        i, j = tile.read("pairs").T
        cut = np.flatnonzero(local[i] != local[j])
        i, j = i[cut], j[cut]
        shared = 0.5 * ((i < tile.n_core).astype(np.float64) + (j < tile.n_core))  # each tile sees a border edge
        boundary = sp.csr_matrix((shared * tile.read("lengths")[cut], (local[i], local[j])),
                                 shape=(n_regions, n_regions)).tocoo()  # summed per tile: few entries
        rows.append(boundary.row), cols.append(boundary.col), lengths.append(boundary.data)
    parent = np.arange(n_regions)
    if params.min_region_fraction > 0:
        boundary = sp.coo_matrix((np.concatenate(lengths), (np.concatenate(rows), np.concatenate(cols))),
                                 shape=(n_regions, n_regions))
        parent = merge_region_graph(area, boundary, params.min_region_fraction * total_area)
    number = number_by_area(parent, area).astype(np.int32)
    return number.take(region)


class _TileResult:
    """The result file of one tile (:func:`multinmf.tiles.refine_tile`), read array by array, and
    the arrays the stitching adds beside it."""

    def __init__(self, path: str) -> None:
        self.path = Path(path)
        self.n_core = int(self.read("n_core"))

    def read(self, name: str) -> np.ndarray:
        with np.load(self.path) as data:  # opened per read: no file stays open per tile
            if name in data.files:
                return data[name]
        return np.load(self._extra(name))

    def write(self, name: str, values: np.ndarray) -> None:
        np.save(self._extra(name), values)

    def _extra(self, name: str) -> Path:
        return self.path.with_name(f"{self.path.stem}_{name}.npy")


def _join(tiles: list[_TileResult], name: str, n_faces: int) -> tuple[np.ndarray, int, list[np.ndarray]]:
    """Pieces numbered in each tile (the tile array ``name``: the piece of every face of the tile,
    core and halo) joined across tiles through the faces that are core in one tile and halo in
    another: ``(piece, n_pieces, to_global)``, the global piece of every face, their count, and per
    tile the global piece of each of its local ones."""
    counts = [int(tile.read(name).max(initial=-1)) + 1 for tile in tiles]
    offsets = np.cumsum([0] + counts)
    index_type = np.int32 if offsets[-1] < 2**31 else np.int64
    node = np.empty(n_faces, dtype=index_type)
    for tile, offset in zip(tiles, offsets):
        node[tile.read("ids")[:tile.n_core]] = offset + tile.read(name)[:tile.n_core]
    joins = []
    for tile, offset in zip(tiles, offsets):  # few distinct joins per tile: each kept once
        halo_piece = (offset + tile.read(name)[tile.n_core:]).astype(np.int64)
        joins.append(np.unique(halo_piece * int(offsets[-1]) + node[tile.read("ids")[tile.n_core:]]))
    a, b = np.divmod(np.concatenate(joins), int(offsets[-1]))
    n_pieces, root = _components(int(offsets[-1]), a, b)
    root = root.astype(index_type)
    np.take(root, node, out=node)
    return node, n_pieces, [root[offset:end] for offset, end in zip(offsets[:-1], offsets[1:])]


def _label_pieces(tile: _TileResult, labels: np.ndarray) -> np.ndarray:
    """The connected pieces of equal labels of a tile's faces (local ids)."""
    tile_labels = labels[tile.read("ids")]
    i, j = tile.read("pairs").T
    same = tile_labels[i] == tile_labels[j]
    return _components(len(tile_labels), i[same], j[same])[1].astype(np.int32)


def _snap(tiles: list[_TileResult], labels: np.ndarray, k: int, total_area: float) -> np.ndarray:
    """:func:`multinmf.labels.snap_to_creases` over the tiles: crease patches joined across
    tiles, their label votes and reach summed, slivers moved to their patch's majority label."""
    patch, n_patches, to_global = _join(tiles, "patch", len(labels))
    votes = np.zeros(n_patches * k)
    reaches_far = np.zeros(n_patches * k, dtype=bool)
    for tile, tile_to_global in zip(tiles, to_global):
        piece = tile_to_global[tile.read("patch")[:tile.n_core]].astype(np.int64) * k + tile.read("labels")
        votes += np.bincount(piece, weights=tile.read("areas"), minlength=len(votes))
        reaches_far[piece[tile.read("far")]] = True
    area = votes.reshape(n_patches, k).sum(axis=1)
    if n_patches < 2 or area.max() > MAX_PATCH_FRACTION * total_area:
        return labels
    majority = np.argmax(votes.reshape(n_patches, k), axis=1).astype(np.int32)
    snapped = np.empty_like(labels)
    for block in blocks(len(labels)):
        piece, label = patch[block].astype(np.int64), labels[block]
        sliver = ~reaches_far[piece * k + label] & (label != majority[piece])
        snapped[block] = np.where(sliver, majority[piece], label)
    n_labels = np.count_nonzero(np.bincount(labels, minlength=k))
    return labels if np.count_nonzero(np.bincount(snapped, minlength=k)) < n_labels - 1 else snapped
