"""Atomic file writing: every output is complete or absent, and bad output paths are refused early.

A writer opens :func:`atomic_open`: it writes a temporary file in the target directory and
renames it over the target, so an error or Ctrl-C leaves either the complete old file or the
complete new one. :func:`staged_outputs` makes a whole set of outputs appear together or not at all.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import IO, Any, Iterator

from .errors import MultinmfError

#: Renames deferred by :func:`staged_outputs`: (temporary file, target) pairs.
_STAGED: ContextVar[list[tuple[str, Path]] | None] = ContextVar("multinmf_staged_outputs", default=None)


@contextmanager
def staged_outputs() -> Iterator[None]:
    """Defer every :func:`atomic_open` rename in the block to its end: all outputs or none.

    Each output is written completely to a temporary file beside its target; only when the block
    finishes without error are they renamed onto their targets. An error or Ctrl-C inside the
    block removes the temporary files and leaves every target as it was.
    """
    pending: list[tuple[str, Path]] = []
    token = _STAGED.set(pending)
    try:
        yield
    except BaseException:
        for tmp, _ in pending:
            Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        _STAGED.reset(token)
    for i, (tmp, path) in enumerate(pending):
        try:
            os.replace(tmp, path)
        except OSError as err:
            for rest, _ in pending[i:]:
                Path(rest).unlink(missing_ok=True)
            raise MultinmfError(f"{path}: cannot write file ({err.strerror or err})") from None


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; rename it onto ``path`` only on success.

    Raises
    ------
    MultinmfError
        The directory is missing or not writable, ``path`` is a directory, or writing fails
        (e.g. the disk is full); the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    directory = _directory_of(path)
    if not directory.is_dir():
        raise MultinmfError(f"{path}: output directory {directory} does not exist")
    if path.is_dir():
        raise MultinmfError(f"{path}: is a directory, cannot write a file there")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except OSError as err:
        raise MultinmfError(f"{path}: cannot write here ({err.strerror or err})") from None
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)
        staged = _STAGED.get()
        if staged is None:
            os.replace(tmp, path)
        else:
            for i, (earlier, target) in enumerate(staged):
                if target == path:  # written twice in one block: the last version wins
                    Path(earlier).unlink(missing_ok=True)
                    del staged[i]
                    break
            staged.append((tmp, path))
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise MultinmfError(f"{path}: cannot write file ({err.strerror or err})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _directory_of(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


def check_output_paths(paths: list[str | os.PathLike], source: str | os.PathLike | None = None) -> None:
    """Refuse, before any work, output paths that could not be written.

    Each path must be in an existing, writable directory (checked by creating and removing a
    temporary file there), must not be a directory, must not be the input ``source``, and no
    two outputs may be the same file.

    Raises
    ------
    MultinmfError
        Naming the path and the problem.
    """
    source_path = None if source is None else Path(source).resolve()
    seen: dict[Path, Path] = {}
    probed: set[Path] = set()
    for raw in paths:
        path = Path(raw)
        resolved = path.resolve()
        if source_path is not None and (resolved == source_path or _same_file(path, source_path)):
            raise MultinmfError(f"{path}: output would overwrite the input mesh")
        if resolved in seen:
            raise MultinmfError(f"{path}: given as two outputs (also {seen[resolved]})")
        seen[resolved] = path
        directory = _directory_of(path)
        if not directory.exists():
            raise MultinmfError(f"{path}: output directory {directory} does not exist")
        if not directory.is_dir():
            raise MultinmfError(f"{path}: {directory} is not a directory")
        if path.is_dir():
            raise MultinmfError(f"{path}: is a directory, cannot write a file there")
        if directory.resolve() not in probed:
            try:
                fd, tmp = tempfile.mkstemp(prefix=".multinmf-probe.", suffix=".tmp", dir=directory)
                os.close(fd)
                os.unlink(tmp)
            except OSError as err:
                raise MultinmfError(f"{path}: cannot write to {directory} ({err.strerror or err})") from None
            probed.add(directory.resolve())


def check_output_directory(directory: str | os.PathLike) -> None:
    """Refuse an output directory (``--split-dir``) that exists as a file or cannot be made."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise MultinmfError(f"{directory}: exists and is not a directory")
    parent = directory
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise MultinmfError(f"{directory}: cannot create or write into it ({parent} is not writable)")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False
