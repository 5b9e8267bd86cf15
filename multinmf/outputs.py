"""Writing a segmentation's results: the set of output files, the JSON summary, soft memberships
and one mesh per segment.

Every writer is atomic (:func:`multinmf.fileio.atomic_open`). Labels and labelled meshes are
written by :mod:`multinmf.formats` (``.seg``; the mesh and its parts in the format of the labelled
mesh's extension: PLY, OBJ, OFF, VTP, VTK or GLB); :func:`write_outputs` writes a whole
:class:`OutputSet`, for ``segment`` and ``batch`` alike.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .colors import colors_of
from .errors import ParameterError
from .fileio import atomic_open, check_output_directory, make_directory, remove_on_commit, staged_outputs
from .formats import (OUTPUT_EXTENSIONS, label_width, labelled_faces, seg, segment_name, write_labelled_mesh,
                      write_mesh, written_by_multinmf)
from .formats.ply import BLOCK_RECORDS, write_ply_stream
from .mesh import Mesh
from .outofcore import FileMesh
from .render import caption_text, render_png


def part_name(stem: str, label: int, width: int = 2, suffix: str = ".ply") -> str:
    """File name of one segment's mesh: ``<stem>_segNN<suffix>`` (``NN``: ``label`` in ``width`` digits)."""
    return f"{stem}_{segment_name(label, width)}{suffix}"


def part_names(stem: str) -> re.Pattern[str]:
    """The names :func:`part_name` gives for ``stem``, whatever the label, width and output format."""
    suffixes = "|".join(re.escape(suffix) for suffix in OUTPUT_EXTENSIONS)
    return re.compile(re.escape(stem) + rf"_seg[0-9]+(?i:{suffixes})")


def write_segment_meshes(directory: str | os.PathLike, mesh: Mesh, labels: np.ndarray, stem: str,
                         suffix: str = ".ply") -> list[Path]:
    """One mesh per segment, ``DIR/<stem>_segNN<suffix>`` in the format of ``suffix``, each with only
    its own vertices.

    The parts appear together (with the other outputs of an enclosing
    :func:`multinmf.fileio.staged_outputs` block). Parts of an earlier run with the same stem
    (``<stem>_segNN`` in any output format, written by multinmf) are removed once the new ones are
    in place, so the directory holds exactly this segmentation's parts. A directory created here
    is removed again if writing fails or is interrupted.

    Parameters
    ----------
    labels : (n_source_faces,) int array
        Label per file face.
    suffix : str
        One of :data:`multinmf.formats.OUTPUT_EXTENSIONS`.
    """
    directory = Path(directory)
    triangle_labels, colors = labelled_faces(mesh, labels, directory)
    width = label_width(triangle_labels)
    written = []
    with staged_outputs():
        make_directory(directory)
        for label in np.unique(triangle_labels):
            inside = triangle_labels == label
            used, local = np.unique(mesh.faces[inside], return_inverse=True)
            path = directory / part_name(stem, int(label), width, suffix)
            write_mesh(path, mesh.vertices[used], local.reshape(-1, 3), colors[inside], triangle_labels[inside])
            written.append(path)
        remove_on_commit(_earlier_parts(directory, stem, written))
    return written


def _earlier_parts(directory: Path, stem: str, written: list[Path]) -> list[Path]:
    """Files of ``directory`` named as parts of ``stem``, written by multinmf, and not in ``written``."""
    names, keep = part_names(stem), set(written)
    return [path for path in directory.iterdir()
            if names.fullmatch(path.name) and path not in keep and written_by_multinmf(path)]


def check_split_dir(outputs: OutputSet, protected: list[str | os.PathLike]) -> None:
    """Refuse, before any work, a ``split_dir`` whose parts could not be written or could replace
    one of the ``protected`` files (the input, every output; see
    :func:`multinmf.fileio.check_output_directory`)."""
    mesh = Path(outputs.ply)
    check_output_directory(outputs.split_dir, part_names(mesh.stem), part_name(mesh.stem, 0, suffix=mesh.suffix),
                           protected)


def write_json(path: str | os.PathLike, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON; ``-`` writes to stdout."""
    text = json.dumps(_finite(data), indent=2, default=_json_default, allow_nan=False) + "\n"
    if str(path) == "-":
        sys.stdout.write(text)
        return
    with atomic_open(path) as handle:
        handle.write(text)


def _finite(value: Any) -> Any:
    """``value`` with NaN and infinite floats replaced by None (strict JSON has neither)."""
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(item) for item in value]
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        return _finite(value.tolist())
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot serialise {type(value).__name__}")


def write_memberships(path: str | os.PathLike, memberships: np.ndarray) -> None:
    """Save the (k, m) soft memberships as a float32 ``.npy`` file."""
    with atomic_open(path, "wb") as handle:
        np.save(handle, np.asarray(memberships, dtype=np.float32), allow_pickle=False)


@dataclass(frozen=True)
class OutputSet:
    """The files one segmentation is written to; None for a file not asked for.

    Attributes
    ----------
    ply : Path
        The labelled, coloured mesh, in the format of its extension (any of
        :data:`multinmf.formats.OUTPUT_EXTENSIONS`, not only PLY; ``--split-dir`` parts take it too).
    seg : Path, optional
        One label per input face.
    json : Path or "-", optional
        The summary (``"-"``: standard output).
    memberships : Path, optional
        The (k, faces) float32 soft memberships (``.npy``).
    split_dir : Path, optional
        A directory for one mesh per region.
    png : Path, optional
        A picture: several views, one colour per region (:func:`multinmf.render.render_png`).
    """

    ply: Path
    seg: Path | None = None
    json: Path | str | None = None
    memberships: Path | None = None
    split_dir: Path | None = None
    png: Path | None = None

    def for_k(self, k: int) -> "OutputSet":
        """The set for one k of several: ``OUT_k4.ply``, ``OUT_k4.seg``, ..., ``SPLIT_DIR/k4``."""
        def with_k(path: Path | str | None) -> Path | str | None:
            if path is None or path == "-":
                return path
            path = Path(path)
            return path.with_name(f"{path.stem}_k{k}{path.suffix}")

        return OutputSet(with_k(self.ply), with_k(self.seg), with_k(self.json), with_k(self.memberships),
                         None if self.split_dir is None else Path(self.split_dir) / f"k{k}", with_k(self.png))

    def files(self) -> list[Path]:
        """Every output file (not standard output, not the split directory)."""
        return [Path(p) for p in (self.ply, self.seg, self.json, self.memberships, self.png) if p not in (None, "-")]

    def describe(self) -> dict[str, str]:
        """The outputs by kind, for JSON summaries."""
        return {kind: str(path) for kind, path in dataclasses.asdict(self).items() if path is not None}


def write_outputs(outputs: OutputSet, mesh: Mesh, result: Any, extra: dict[str, Any],
                  load_seconds: float, up: str | None = None) -> dict[str, Any]:
    """Write one segmentation's files, the JSON summary last, and return that summary.

    Parameters
    ----------
    outputs : OutputSet
    mesh : Mesh
        The segmented mesh.
    result : Segmentation
    extra : dict
        Entries added to :meth:`Segmentation.summary` (e.g. the input's path).
    load_seconds : float
        Seconds spent loading the mesh, reported first among the timings.
    up : {"x", "y", "z"}, optional
        The up axis of ``outputs.png`` (guessed when None).

    Returns
    -------
    dict
        The summary (also written to ``outputs.json`` when given).
    """
    start = time.perf_counter()
    write_labelled_mesh(outputs.ply, mesh, result.labels)
    if outputs.seg is not None:
        seg.write_seg(outputs.seg, result.labels)
    if outputs.memberships is not None:
        write_memberships(outputs.memberships, result.memberships)
    if outputs.png is not None:
        render_png(outputs.png, mesh, result.labels, up=up,
                   caption=caption_text(mesh, result.labels, result.n_segments))
    if outputs.split_dir is not None:
        write_segment_meshes(outputs.split_dir, mesh, result.labels, Path(outputs.ply).stem, Path(outputs.ply).suffix)
    return _summary(outputs, result, extra, load_seconds, start)


def write_streamed_outputs(outputs: OutputSet, mesh: FileMesh, result: Any, extra: dict[str, Any],
                           load_seconds: float) -> dict[str, Any]:
    """:func:`write_outputs` of a mesh segmented out of core: the labelled PLY and the ``.seg``
    written a block of faces at a time, the faces read again from the mesh's file.

    Parameters
    ----------
    outputs : OutputSet
        Its ``ply`` a PLY path; no memberships, picture or parts (:func:`check_streamed_outputs`).
    mesh : FileMesh
    result : Segmentation
        One label per face of the file.
    extra, load_seconds
        As for :func:`write_outputs`.
    """
    start = time.perf_counter()
    labels = result.labels
    vertices = np.ldexp(mesh.vertices, -mesh.exponent) if mesh.exponent else mesh.vertices
    blocks = ((faces, colors_of(labels[first:first + len(faces)]), labels[first:first + len(faces)])
              for first, faces in mesh.blocks(welded=False))
    write_ply_stream(outputs.ply, vertices, mesh.n_faces, blocks)
    if outputs.seg is not None:
        seg.write_seg_stream(outputs.seg, (labels[first:first + BLOCK_RECORDS]
                                           for first in range(0, len(labels), BLOCK_RECORDS)))
    return _summary(outputs, result, extra, load_seconds, start)


def check_streamed_outputs(outputs: OutputSet, html: Path | None) -> None:
    """Refuse the outputs a mesh segmented out of core does not get: a non-PLY mesh, memberships,
    pictures, parts and pages (each would hold the whole mesh in memory)."""
    if Path(outputs.ply).suffix.lower() != ".ply":
        raise ParameterError(f"{outputs.ply}: out of core, the labelled mesh is written as .ply only")
    given = [flag for flag, value in (("--memberships", outputs.memberships), ("--png", outputs.png),
                                      ("--split-dir", outputs.split_dir), ("--html", html)) if value is not None]
    if given:
        raise ParameterError(f"{', '.join(given)}: not available out of core (each would hold the whole "
                             "mesh in memory)")


def write_tree(path: str | os.PathLike, hierarchy: Any, output_sets: list[OutputSet], extra: dict[str, Any]) -> None:
    """Write the tree of nested segmentations (:meth:`multinmf.hierarchy.Hierarchy.tree`) as JSON,
    each level with the outputs written for it."""
    tree = hierarchy.tree()
    for level, outputs in zip(tree["levels"], output_sets):
        level["outputs"] = outputs.describe()
    write_json(path, {"version": __version__, **extra, **tree})


def _summary(outputs: OutputSet, result: Any, extra: dict[str, Any], load_seconds: float,
             start: float) -> dict[str, Any]:
    """The JSON summary of written ``outputs`` (written too when ``outputs.json`` is given);
    ``start`` is when the writing began."""
    summary = {**result.summary(), **extra, "outputs": outputs.describe()}
    summary["timings"] = {"load": round(load_seconds, 4), **summary["timings"],
                          "write": round(time.perf_counter() - start, 4)}
    if outputs.json is not None:
        write_json(outputs.json, summary)
    return summary
