"""The meshes of a batch and where their outputs go.

Files, directories (searched recursively, never through directory symlinks) and globs expand
into :class:`Item` s, one per mesh by real path; each names its outputs
``OUT/<path relative to the input root>/<stem>.{ply,seg,json}`` (``<stem>_k4.*`` ... for several
k), never outside ``OUT``, never onto a directory or the manifest.
"""

from __future__ import annotations

import fnmatch
import glob
import itertools
import os
import unicodedata
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Callable, Iterator, Sequence

from ..errors import ParameterError
from ..formats import MESH_EXTENSIONS
from ..outputs import OutputSet

MANIFEST = "manifest.json"
#: The output files of a mesh: ``<stem>.<kind>`` (``<stem>_k4.<kind>`` ... for several k).
OUTPUT_KINDS = ("ply", "seg", "json")


@dataclass(frozen=True)
class Item:
    """One mesh of the batch: where it is and where its outputs go."""

    source: Path            # absolute, normalised path of the mesh
    shown: str              # the path as the user would recognise it (for messages, manifest)
    relative: PurePosixPath  # output path without extension, relative to --out

    def outputs(self, out: Path, ks: Sequence[int | str]) -> list[OutputSet]:
        """One output set per k: ``<stem>.ply|seg|json``, or ``<stem>_k4.*`` … for several k."""
        base = out.joinpath(*self.relative.parts)
        single = OutputSet(*(base.with_name(f"{base.name}.{kind}") for kind in OUTPUT_KINDS))
        return [single] if len(ks) == 1 else [single.for_k(k) for k in ks]


def _is_mesh_name(name: str) -> bool:
    return not name.startswith(".") and os.path.splitext(name)[1].lower() in MESH_EXTENSIONS


def absolute(path: str | os.PathLike) -> Path:
    """Absolute, normalised path (``..`` resolved lexically; symlinks kept)."""
    return Path(os.path.abspath(os.fspath(path)))


def _entries(directory: Path) -> list[os.DirEntry]:
    """The entries of ``directory`` in name order; none when it cannot be listed."""
    try:
        with os.scandir(directory) as entries:
            return sorted(entries, key=lambda entry: entry.name)
    except OSError:
        return []


def _is_dir(entry: os.DirEntry, follow_symlinks: bool = True) -> bool:
    try:
        return entry.is_dir(follow_symlinks=follow_symlinks)
    except OSError:
        return False


def _is_dir_link(entry: os.DirEntry) -> bool:
    return _is_dir(entry) and not _is_dir(entry, follow_symlinks=False)


def _folders(top: Path, skip: Callable[[Path], bool]) -> Iterator[tuple[Path, list[os.DirEntry]]]:
    """``top`` and every folder below it (depth first, in name order), each with its entries.

    Directory symlinks below ``top`` are never entered (``top`` itself may be one), so a link
    loop or a link out of the tree adds nothing and the search always ends; ``skip(folder)``
    prunes a folder and everything below it.
    """
    stack = [top]
    while stack:
        folder = stack.pop()
        entries = _entries(folder)
        yield folder, entries
        below = [folder / entry.name for entry in entries if _is_dir(entry, follow_symlinks=False)]
        stack.extend(reversed([path for path in below if not skip(path)]))


def _walk(directory: Path, exclude: Path | None) -> list[Path]:
    """The files with mesh names under ``directory`` (not under ``exclude``; see :func:`_folders`)."""
    found = []
    for folder, entries in _folders(directory, lambda path: exclude is not None and absolute(path) == exclude):
        found.extend(folder / entry.name for entry in entries if _is_mesh_name(entry.name) and not _is_dir(entry))
    return found


def _is_hidden(path: Path) -> bool:
    return path.name.startswith(".")


def _split_glob(pattern: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The leading components of ``pattern`` that hold no glob character, and the others."""
    parts = Path(pattern).parts
    fixed = next((i for i, part in enumerate(parts) if glob.has_magic(part)), len(parts))
    return parts[:fixed], parts[fixed:]


def _glob_root(pattern: str) -> Path:
    """The leading directories of ``pattern`` that hold no glob character."""
    return absolute(Path(*_split_glob(pattern)[0]))


def _glob(pattern: str) -> list[Path]:
    """The paths ``glob.glob(pattern, recursive=True)`` matches, except directory symlinks.

    A directory symlink met by a wildcard is neither matched nor entered (``glob`` follows them,
    and a link loop makes it run until memory is exhausted); components written without
    wildcards are followed as written.
    """
    fixed, rest = _split_glob(pattern)
    matches = [Path(*fixed)]
    for index, part in enumerate(rest):
        last = index == len(rest) - 1
        matches = [match for base in matches for match in _match(base, part, last)]
    return sorted(set(matches))


def _match(base: Path, part: str, last: bool) -> list[Path]:
    """The paths ``base/part`` matches, ``part`` being one component of a glob (see :func:`_glob`)."""
    if part == "**":  # zero or more folders (not hidden ones, as for glob); last, the whole tree
        return [base] if last else [folder for folder, _ in _folders(base, _is_hidden)]
    if not glob.has_magic(part):
        path = base / part
        return [path] if (os.path.lexists(path) if last else path.is_dir()) else []
    return [base / entry.name for entry in _entries(base)
            if fnmatch.fnmatch(entry.name, part) and (part.startswith(".") or not entry.name.startswith("."))
            and not _is_dir_link(entry) and (last or _is_dir(entry))]


def _safe_part(part: str) -> str:
    """One path component that cannot climb out of, or hide in, the output directory."""
    part = "".join("_" if unicodedata.category(ch) == "Cc" else ch for ch in part)
    part = part.replace("/", "_").replace("\0", "_")
    if part in ("", ".", ".."):
        return part.replace(".", "_") or "_"
    return part


def _folder_part(part: str) -> str:
    """One folder of the output tree: safe, and never named like an output file, so that no
    output file (nor ``manifest.json``) can be a folder: ``a.ply/`` becomes ``a_ply/``."""
    part = _safe_part(part)
    stem, extension = os.path.splitext(part)
    return f"{stem}_{extension[1:]}" if extension[1:].casefold() in OUTPUT_KINDS else part


def collect_inputs(inputs: Sequence[str | os.PathLike], out: Path | None = None,
                   ks: Sequence[int | str] = ("auto",)) -> list[Item]:
    """Expand files, directories (recursively) and globs into the meshes of a batch.

    Directory walks and wildcards never enter a directory symlink (one named as an input, or in
    a glob without wildcards, is followed), and a mesh reached twice (through a file symlink,
    or two inputs) is segmented once: under the first path found. The input root is the deepest
    directory that contains every input (a directory input, the folder of a file input, the
    fixed leading folders of a glob). A mesh's outputs go to ``OUT/<its path relative to that
    root>/<stem>.*``: two files with the same name in different folders keep their folders; a
    folder named like an output file gets its dot replaced (``a.ply/`` → ``a_ply/``). Meshes
    whose output stems still clash (``x.off`` and ``x.ply``, or names that differ only in case),
    or whose outputs (for ``ks``) would land on something in ``out`` that is not a regular file
    (a directory, say), get ``_<extension>`` and then a counter appended; the first (in sorted
    order) keeps the plain name. A directory walk or a glob that reaches into ``out`` skips the
    files there (a rerun must not segment the outputs); ``out`` itself may not be an input
    directory.

    Raises
    ------
    ParameterError
        An input that does not exist, a glob that matches nothing, or no mesh at all.
    """
    exclude = None if out is None else absolute(out)
    sources: dict[Path, str] = {}  # absolute path -> the path as the user wrote it
    real_paths: set[str] = set()
    roots: list[Path] = []

    def add(path: Path, shown: str) -> None:
        real = os.path.realpath(path)
        if real not in real_paths:
            real_paths.add(real)
            sources[absolute(path)] = shown

    def discovered(path: Path, base: Path) -> None:
        # found under ``base`` by a walk or a glob: skip earlier outputs (files under --out),
        # unless the whole search lies inside --out
        if exclude is None or not absolute(path).is_relative_to(exclude) or base.is_relative_to(exclude):
            add(path, str(path))

    for raw in inputs:
        text = os.fspath(raw)
        path = Path(text)
        if path.is_dir():
            if exclude is not None and absolute(path) == exclude:
                raise ParameterError(f"{text}: --out must not be an input directory "
                                     "(its outputs would be inputs of the next run)")
            roots.append(absolute(path))
            for found in _walk(path, exclude):
                discovered(found, roots[-1])
        elif path.exists():
            roots.append(absolute(path).parent)
            add(path, text)
        elif glob.has_magic(text):
            matches = _glob(text)
            if not matches:
                raise ParameterError(f"{text}: no file matches this pattern")
            roots.append(_glob_root(text))
            for match in matches:
                if match.is_dir():
                    for found in _walk(match, exclude):
                        discovered(found, roots[-1])
                elif _is_mesh_name(match.name):
                    discovered(match, roots[-1])
        else:
            raise ParameterError(f"{text}: no such file or directory")
    if not sources:
        raise ParameterError("no mesh files found in the inputs "
                             f"(looked for {', '.join(MESH_EXTENSIONS)})")
    root = Path(os.path.commonpath([str(r) for r in roots]))
    wanted = []
    for source, shown in sources.items():
        rel = source.relative_to(root) if source.is_relative_to(root) else Path(*source.parts[1:])
        folders = [_folder_part(p) for p in rel.parts[:-1]]
        stem = _safe_part(Path(rel.parts[-1]).stem)
        wanted.append((PurePosixPath(*folders, stem), source, shown))
    wanted.sort(key=lambda entry: (str(entry[0]), str(entry[1])))

    def blocked(item: Item) -> bool:  # an output path that exists and is not a regular file
        return out is not None and any(os.path.lexists(path) and not path.is_file()
                                       for outputs in item.outputs(out, ks) for path in outputs.files())

    return _name_items(wanted, blocked)


def _name_items(wanted: list[tuple[PurePosixPath, Path, str]], blocked: Callable[[Item], bool]) -> list[Item]:
    """One :class:`Item` per ``(output path, source, shown)``, in order, each under the first of
    ``path``, ``path_<extension>``, ``path_<extension>_2`` ... that no earlier item took (ignoring
    case), that is not ``OUT/manifest.*`` and that is not ``blocked``."""
    items, taken = [], {MANIFEST.rsplit(".", 1)[0].casefold()}  # OUT/manifest.json is reserved
    for base, source, shown in wanted:
        extension = source.suffix[1:].lower() or "mesh"
        names = itertools.chain([base, base.with_name(f"{base.name}_{extension}")],
                                (base.with_name(f"{base.name}_{extension}_{n}") for n in itertools.count(2)))
        item = next(item for item in (Item(source, shown, name) for name in names)
                    if str(item.relative).casefold() not in taken and not blocked(item))
        taken.add(str(item.relative).casefold())
        items.append(item)
    return items


def check_outputs(items: Sequence[Item], out: Path, ks: Sequence[int | str]) -> None:
    """Refuse outputs that would leave ``out`` (through symlinks), overwrite an input, or go into
    a folder of ``out`` that exists as something else (a file, say)."""
    real_out = out.resolve()
    inputs = {item.source.resolve() for item in items}
    for item in items:
        for path in (path for outputs in item.outputs(out, ks) for path in outputs.files()):
            real = path.resolve()
            if not real.is_relative_to(real_out):
                raise ParameterError(f"{path}: output would be written outside {out} (symlink?)")
            if real in inputs:
                raise ParameterError(f"{path}: output would overwrite an input mesh; choose another --out")
            for folder in real.parents:
                if not folder.is_relative_to(real_out):
                    break
                if os.path.lexists(folder) and not folder.is_dir():
                    raise ParameterError(f"{folder}: exists and is not a directory, but outputs go into it; "
                                         "move it away or choose another --out")
