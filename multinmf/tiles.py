"""Spatial tiles of a mesh read from its file a block at a time, and the refinement of one tile.

A grid of cells, each at least a halo wide, covers the face centroids; a k-d split of the cells'
face counts makes the tiles (boxes of cells that hold, with their halos, at most a given number
of faces). A tile's
faces are its *core*; the faces of the cells next to its cells (in other tiles) are its *halo*,
so that every computation near the tile's border sees the surface around it. Records of the
core and halo faces are spooled to files per tile, then turned into one self-contained input
file per tile (its vertices, faces, global face ids and components), which a worker anywhere
can read: :func:`refine_tile` projects the proxy's labels, refines the boundaries, and stores
what the stitching of :mod:`multinmf.outofcore` needs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from .graph import dual_graph, shared_edge_lengths
from .labels import crease_patches, distance_from_creases
from .mesh import Mesh, weighted_blocks
from .multires import ProxyLocator
from .params import Params
from .progress import bar
from .refine import refine_boundaries

#: Cells of the tile grid at most (the grid's cells grow beyond the halo width to stay under it).
MAX_CELLS = 1 << 21
#: Halo records spooled at a time (about 75 bytes of temporaries each: 150 MB at the 42.6M-face
#: mesh's 2 GiB budget). There small tiles sit in wide halos, so a face goes to the halos of eight
#: or nine tiles on average (the tiles with their halos hold 9.5 times the mesh's faces), and the
#: records of a whole block of faces at once took up to 2.4 GB.
SPOOL_HALO_RECORDS = 1 << 21


@dataclass(frozen=True, eq=False)
class TileGrid:
    """Cells of side ``cell`` from ``origin``, ``dims`` of them per axis, and the tile of each cell;
    a tile's halo is the ``layers`` layers of cells around it."""

    origin: np.ndarray
    cell: float
    dims: np.ndarray
    tile_of_cell: np.ndarray
    n_tiles: int
    layers: int = 1

    @classmethod
    def covering(cls, low: np.ndarray, high: np.ndarray, halo: float, layers: int = 1) -> TileGrid:
        """A grid over the box ``[low, high]`` whose ``layers`` layers of cells are at least ``halo``
        wide (one tile for now)."""
        extent = np.maximum(np.asarray(high, float) - low, 0.0)
        cell = float(halo) / layers if halo > 0 else float(extent.max()) or 1.0
        dims = np.maximum(np.ceil(extent / cell).astype(np.int64), 1)
        while np.prod(dims) > MAX_CELLS:
            cell *= 1.25
            dims = np.maximum(np.ceil(extent / cell).astype(np.int64), 1)
        return cls(np.asarray(low, float), cell, dims, np.zeros(int(np.prod(dims)), np.int32), 1, layers)

    def largest_cell_with_halo(self, counts: np.ndarray) -> int:
        """The most faces a tile of one cell would hold with its halo: a grid whose cells hold more
        than a tile's faces needs finer cells (more ``layers``)."""
        table = _summed_area(counts, self.dims)
        ijk = np.stack(np.unravel_index(np.flatnonzero(counts), tuple(self.dims)), axis=1)
        low, high = np.maximum(ijk - self.layers, 0), np.minimum(ijk + self.layers + 1, self.dims)
        return int(_box_counts(table, low, high).max(initial=0))

    def cells_of(self, points: np.ndarray) -> np.ndarray:
        """(b,) int64 cell index of each point (clamped into the grid)."""
        ijk = np.floor((points - self.origin) / self.cell).astype(np.int64)
        np.clip(ijk, 0, self.dims - 1, out=ijk)
        return (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2]

    def split(self, counts: np.ndarray, max_faces: int) -> TileGrid:
        """Tiles by a k-d split of the cells' face ``counts``: a box is halved across its longest
        side while it and its halo (the cells around it) hold more than ``max_faces`` faces and
        it is more than one cell long. Halving the box, not its count, keeps tiles compact: at
        the 10.65M-face mesh's budget the tiles with their halos hold 1.96 times the mesh's
        faces (2.40 when halved at the median count)."""
        table = _summed_area(counts, self.dims)
        tile_of_cell = np.empty(tuple(self.dims), dtype=np.int32)
        boxes, n_tiles = [(np.zeros(3, np.int64), self.dims.copy())], 0
        while boxes:
            low, high = boxes.pop()
            with_halo = _box_count(table, np.maximum(low - self.layers, 0), np.minimum(high + self.layers, self.dims))
            axis = int(np.argmax(high - low))
            if with_halo <= max_faces or high[axis] - low[axis] < 2:
                tile_of_cell[low[0]:high[0], low[1]:high[1], low[2]:high[2]] = n_tiles
                n_tiles += 1
                continue
            cut = (low[axis] + high[axis]) // 2
            upper_low, lower_high = low.copy(), high.copy()
            upper_low[axis] = lower_high[axis] = cut
            boxes += [(upper_low, high), (low, lower_high)]
        return replace(self, tile_of_cell=tile_of_cell.ravel(), n_tiles=n_tiles)

    def halo_tiles(self, occupied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(indptr, tiles)``: for every cell, the other tiles that have a cell next to it (CSR),
        for the cells where ``occupied`` is true."""
        cells = np.flatnonzero(occupied)
        ijk = np.stack(np.unravel_index(cells, tuple(self.dims)), axis=1)
        own = self.tile_of_cell[cells]
        pairs = []
        steps = np.arange(-self.layers, self.layers + 1)
        offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
        for offset in offsets[np.any(offsets != 0, axis=1)]:
            other = ijk + offset
            inside = np.all((other >= 0) & (other < self.dims), axis=1)
            index = np.ravel_multi_index(tuple(other[inside].T), tuple(self.dims))
            tile = self.tile_of_cell[index]
            foreign = tile != own[inside]
            pairs.append(cells[inside][foreign] * np.int64(self.n_tiles) + tile[foreign])
        pairs = np.unique(np.concatenate(pairs))
        cell, tile = np.divmod(pairs, self.n_tiles)
        indptr = np.zeros(len(self.tile_of_cell) + 1, dtype=np.int64)
        np.cumsum(np.bincount(cell, minlength=len(self.tile_of_cell)), out=indptr[1:])
        return indptr, tile.astype(np.int32)


def _summed_area(counts: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """The summed-area table of the per-cell ``counts`` of a grid of ``dims`` cells."""
    table = np.zeros(tuple(dims + 1), dtype=np.int64)
    table[1:, 1:, 1:] = counts.reshape(tuple(dims)).cumsum(0).cumsum(1).cumsum(2)
    return table


def _box_count(table: np.ndarray, low: np.ndarray, high: np.ndarray) -> int:
    """Faces in the cells ``[low, high)`` from the summed-area ``table``."""
    return int(_box_counts(table, np.asarray(low)[None], np.asarray(high)[None])[0])


def _box_counts(table: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Faces in each box of cells ``[low[i], high[i])`` ((b, 3) arrays) from the summed-area ``table``."""
    (a, b, c), (x, y, z) = low.T, high.T
    return (table[x, y, z] - table[a, y, z] - table[x, b, z] - table[x, y, c]
            + table[a, b, z] + table[a, y, c] + table[x, b, c] - table[a, b, c])


def spool_record(n_vertices: int, n_faces: int) -> np.dtype:
    """The spool record of a face: its global id and its three (welded) vertices, 32-bit integers
    when they fit."""
    index = "<i4" if max(n_vertices, n_faces) < 2**31 else "<i8"
    return np.dtype([("id", index), ("v", index, (3,))])


def spool_tiles(grid: TileGrid, cell_of_face: np.ndarray, face_blocks: Iterable[tuple[int, np.ndarray]],
                record: np.dtype, directory: Path, max_halo_records: int = SPOOL_HALO_RECORDS) -> None:
    """Append every face's ``record`` to its tile's core file, and to the halo file of each tile
    next to its cell (``core_T.bin``, ``halo_T.bin`` in ``directory``), at most ``max_halo_records``
    halo records at a time (the files do not depend on it)."""
    occupied = np.zeros(len(grid.tile_of_cell), dtype=bool)
    occupied[cell_of_face] = True
    indptr, halo_tile = grid.halo_tiles(occupied)
    files = {}
    try:
        for start, faces in face_blocks:
            cells = cell_of_face[start:start + len(faces)]
            records = np.empty(len(faces), dtype=record)
            records["id"], records["v"] = np.arange(start, start + len(faces)), faces
            _append(files, directory, "core", grid.tile_of_cell[cells], records)
            n_halo = indptr[cells + 1] - indptr[cells]
            for block in weighted_blocks(n_halo, max_halo_records):
                face, tile = _halo_entries(cells[block], n_halo[block], indptr, halo_tile)
                _append(files, directory, "halo", tile, records[block][face])
    finally:
        for handle in files.values():
            handle.close()


def _halo_entries(cells: np.ndarray, n_halo: np.ndarray, indptr: np.ndarray,
                  halo_tile: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(face, tile)``: every face (index into ``cells``) repeated for each of the ``n_halo`` tiles
    whose halo holds its cell, from the CSR ``(indptr, halo_tile)`` of :meth:`TileGrid.halo_tiles`."""
    face = np.repeat(np.arange(len(cells)), n_halo)
    slot = np.arange(len(face)) - np.repeat(np.cumsum(n_halo) - n_halo - indptr[cells], n_halo)
    return face, halo_tile[slot]


def _append(files: dict, directory: Path, kind: str, tile: np.ndarray, records: np.ndarray) -> None:
    """Append ``records`` to the ``kind`` file of their ``tile``s."""
    order = np.argsort(tile, kind="stable")
    tiles, starts = np.unique(tile[order], return_index=True)
    for t, a, b in zip(tiles.tolist(), starts, np.r_[starts[1:], len(order)]):
        if (kind, t) not in files:
            files[kind, t] = open(directory / f"{kind}_{t}.bin", "ab")
        records[order[a:b]].tofile(files[kind, t])


def tile_inputs(vertices: np.ndarray, component: np.ndarray, n_tiles: int, record: np.dtype,
                directory: Path) -> Iterator[Path]:
    """Turn each tile's spooled records into its input file ``tile_T.npz``: ``vertices`` (float64,
    the tile's own), ``faces`` (local), ``ids`` (global face ids, the core first), ``n_core`` and
    ``component`` (of each face). Tiles without core faces are skipped; spools are removed."""
    used = np.zeros(len(vertices), dtype=bool)
    local = np.zeros(len(vertices), dtype=np.int32 if len(vertices) < 2**31 else np.int64)
    for t in range(n_tiles):
        core_path, halo_path = directory / f"core_{t}.bin", directory / f"halo_{t}.bin"
        if not core_path.exists():  # an empty box: the halo of its neighbours only
            halo_path.unlink(missing_ok=True)
            continue
        core = np.fromfile(core_path, dtype=record)
        halo = np.fromfile(halo_path, dtype=record) if halo_path.exists() else core[:0]
        records = np.concatenate([core, halo])
        del halo
        corners = records["v"]
        used[corners] = True  # the tile's vertices in order, without sorting its corners
        tile_vertices = np.flatnonzero(used)
        used[tile_vertices] = False
        local[tile_vertices] = np.arange(len(tile_vertices))
        path = directory / f"tile_{t}.npz"
        np.savez(path, vertices=np.asarray(vertices[tile_vertices], dtype=np.float64), faces=local[corners],
                 ids=records["id"], n_core=len(core), component=component[corners[:, 0]])
        core_path.unlink()
        halo_path.unlink(missing_ok=True)
        yield path


@dataclass(frozen=True, eq=False)
class TileJob:
    """What every tile's refinement shares: the proxy, its segmentation, and the parameters."""

    locator: ProxyLocator
    proxy_labels: np.ndarray
    memberships: np.ndarray
    edge_length: float
    k: int
    params: Params


def refine_tile(path: str | os.PathLike, job: TileJob) -> str:
    """Project, refine and prepare the stitching of one tile; returns the path of its result.

    The result file (``tile_T_kK.npz`` beside the input) holds, for the core faces, the refined
    ``labels``, ``areas`` and ``far`` (further than the crease reach from a crease); for every face
    of the tile its crease ``patch`` (local ids; ``far`` and ``patch`` only when creases are
    snapped to); and the tile's dual-graph ``pairs`` with their shared edge ``lengths``.
    """
    data = np.load(path)
    mesh = Mesh(data["vertices"], data["faces"], np.arange(len(data["faces"])), len(data["faces"]), str(path))
    graph = dual_graph(mesh)
    nearest = job.locator.nearest(mesh.face_centroids, data["component"])
    labels, memberships = job.proxy_labels[nearest], job.memberships[:, nearest]
    if job.params.refine and job.k > 1:
        labels, memberships, _ = refine_boundaries(mesh, graph, labels, memberships, job.edge_length, job.params)
    n_core = int(data["n_core"])
    patch, far = np.zeros(0, np.int32), np.zeros(0, bool)
    if job.params.snap_creases:
        reach = job.params.band_width * job.edge_length
        _, patch, smooth = crease_patches(mesh, graph)
        far = distance_from_creases(mesh, graph, smooth, reach)[:n_core] > reach
    result = Path(path).with_name(f"{Path(path).stem}_k{job.k}.npz")
    np.savez(result, labels=labels[:n_core].astype(np.int32), n_core=n_core, areas=mesh.face_areas[:n_core],
             far=far, patch=patch.astype(np.int32), pairs=graph.pairs.astype(np.int32),
             lengths=shared_edge_lengths(mesh, graph), ids=data["ids"])
    return str(result)


def map_tiles(map_function: Callable, paths: list[Path], job: TileJob, progress: bool = False) -> list[str]:
    """:func:`refine_tile` of every tile input through ``map_function`` (``map`` or a Dask engine),
    with a progress bar over the tiles."""
    results = map_function(_RefineTile(job), [str(p) for p in paths])
    return list(bar(results, total=len(paths), desc="tiles", enabled=progress, unit="tile"))


@dataclass(frozen=True)
class _RefineTile:
    """:func:`refine_tile` with its job bound, picklable for Dask workers."""

    job: TileJob

    def __call__(self, path: str) -> str:
        return refine_tile(path, self.job)
