"""VTK files: XML PolyData (``.vtp``, raw appended binary) and legacy ``.vtk`` (binary unstructured
grid of triangles) writers.

Both store, when given, two cell arrays: ``label`` (int32, the active scalars, as ParaView and
pyvista expect) and ``colors`` (RGB uint8, shown as colours by ParaView with "Map Scalars" off).
The legacy file is an UNSTRUCTURED_GRID rather than POLYDATA so that meshio reads it too (VTK,
ParaView and pyvista read both). The multinmf marker is an XML comment before the root element of
a ``.vtp`` and the title line of a ``.vtk``.
"""

from __future__ import annotations

import os

import numpy as np

from ..fileio import atomic_open
from ._writing import MARKER, fits_float32

#: How every ``.vtp`` written by :func:`write_vtp` begins.
VTP_SIGNATURE = f'<?xml version="1.0"?>\n<!-- {MARKER} -->\n'.encode("ascii")
#: How every legacy ``.vtk`` written by :func:`write_vtk` begins (the title is the second line).
VTK_SIGNATURE = f"# vtk DataFile Version 3.0\n{MARKER}\nBINARY\n".encode("ascii")


def write_vtp(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
              labels: np.ndarray | None = None) -> None:
    """VTK XML PolyData of a triangle mesh, every array in one raw appended block (little-endian).

    Parameters
    ----------
    path : str or path-like
        Written atomically (:func:`multinmf.fileio.atomic_open`).
    vertices : (n, 3) float array
        Stored as Float32, or Float64 where float32 would turn coordinates into infinities or zeros.
    faces : (m, 3) int array
    colors : (m, 3) uint8 array, optional
        The ``colors`` cell array.
    labels : (m,) int array, optional
        The ``label`` cell array (the active cell scalars).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    points = vertices.astype("<f4" if fits_float32(vertices) else "<f8")
    cell_arrays = _cell_arrays(colors, labels)
    arrays = [("Points", points, 3), ("connectivity", faces.astype("<i8"), 1),
              ("offsets", 3 * np.arange(1, len(faces) + 1, dtype="<i8"), 1)]
    arrays += [(name, data, components) for name, data, components in cell_arrays]
    blocks, tags, offset = [], {}, 0
    for name, data, components in arrays:
        payload = np.ascontiguousarray(data).tobytes()
        tags[name] = (f'<DataArray type="{_VTK_TYPES[data.dtype.str[1:]]}" Name="{name}" '
                      f'NumberOfComponents="{components}" format="appended" offset="{offset}"/>')
        blocks += [np.array([len(payload)], dtype="<u8").tobytes(), payload]
        offset += 8 + len(payload)
    scalars = ' Scalars="label"' if labels is not None else ""
    cell_data = "".join(f"\n        {tags[name]}" for name, _, _ in cell_arrays)
    header = (
        f'{VTP_SIGNATURE.decode("ascii")}'
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
        '  <PolyData>\n'
        f'    <Piece NumberOfPoints="{len(points)}" NumberOfVerts="0" NumberOfLines="0" '
        f'NumberOfStrips="0" NumberOfPolys="{len(faces)}">\n'
        f'      <Points>\n        {tags["Points"]}\n      </Points>\n'
        f'      <CellData{scalars}>{cell_data}\n      </CellData>\n'
        f'      <Polys>\n        {tags["connectivity"]}\n        {tags["offsets"]}\n      </Polys>\n'
        '    </Piece>\n  </PolyData>\n  <AppendedData encoding="raw">\n   _'
    )
    with atomic_open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        for block in blocks:
            handle.write(block)
        handle.write(b"\n  </AppendedData>\n</VTKFile>\n")


def write_vtk(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
              labels: np.ndarray | None = None) -> None:
    """Legacy VTK (version 3.0, binary, big-endian) UNSTRUCTURED_GRID of triangles (cell type 5).

    Parameters
    ----------
    path : str or path-like
        Written atomically (:func:`multinmf.fileio.atomic_open`).
    vertices : (n, 3) float array
        Stored as float, or double where float32 would turn coordinates into infinities or zeros.
    faces : (m, 3) int array
        Stored as int32 ``3 a b c`` cell records.
    colors : (m, 3) uint8 array, optional
        The ``colors`` COLOR_SCALARS of the cells.
    labels : (m,) int array, optional
        The ``label`` SCALARS (int) of the cells.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    kind, dtype = ("float", ">f4") if fits_float32(vertices) else ("double", ">f8")
    cells = np.column_stack([np.full(len(faces), 3), faces]).astype(">i4")
    sections = [f"DATASET UNSTRUCTURED_GRID\nPOINTS {len(vertices)} {kind}\n".encode("ascii"),
                vertices.astype(dtype).tobytes(),
                f"\nCELLS {len(faces)} {cells.size}\n".encode("ascii"), cells.tobytes(),
                f"\nCELL_TYPES {len(faces)}\n".encode("ascii"), np.full(len(faces), _VTK_TRIANGLE, ">i4").tobytes()]
    if colors is not None or labels is not None:
        sections.append(f"\nCELL_DATA {len(faces)}".encode("ascii"))
    if labels is not None:
        sections += [b"\nSCALARS label int 1\nLOOKUP_TABLE default\n", np.asarray(labels).astype(">i4").tobytes()]
    if colors is not None:
        sections += [b"\nCOLOR_SCALARS colors 3\n", np.asarray(colors, dtype=np.uint8).tobytes()]
    with atomic_open(path, "wb") as handle:
        handle.write(VTK_SIGNATURE)
        for section in sections:
            handle.write(section)
        handle.write(b"\n")


#: VTK's cell type of a triangle.
_VTK_TRIANGLE = 5
#: VTK XML type names of the numpy types written.
_VTK_TYPES = {"f4": "Float32", "f8": "Float64", "i4": "Int32", "i8": "Int64", "u1": "UInt8"}


def _cell_arrays(colors: np.ndarray | None, labels: np.ndarray | None) -> list[tuple[str, np.ndarray, int]]:
    """``(name, data, components)`` of the cell arrays given: ``label`` first, then ``colors``."""
    arrays = []
    if labels is not None:
        arrays.append(("label", np.asarray(labels).astype("<i4"), 1))
    if colors is not None:
        arrays.append(("colors", np.asarray(colors, dtype=np.uint8).reshape(-1, 3), 3))
    return arrays
