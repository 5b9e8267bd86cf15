"""Atomic file writing: every output is complete or absent, and bad output paths are refused early.

A writer opens :func:`atomic_open`: it writes a temporary file in the target directory and
renames it over the target, so an error or Ctrl-C leaves either the complete old file or the
complete new one. :func:`staged_outputs` makes a whole set of outputs appear together or not at all
(and removes again the directories it created for them, :func:`make_directory`).

Temporary files are named ``.<name>.multinmf-<pid>-<token>.tmp``, the name shortened so that the
whole fits the file system's name limit; a process killed before it could clean up (``kill -9``)
leaves such files behind, and the first write of a later run into that directory removes those
whose process is gone.
"""

from __future__ import annotations

import os
import re
import secrets
import stat
from contextlib import contextmanager, suppress
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator

from .errors import MultinmfError, ParameterError

#: Temporary files of :func:`atomic_open`: ``.<name>.multinmf-<pid>-<token>.tmp``.
_TEMPORARY = re.compile(r"\.(?s:.*)\.multinmf-(\d{1,10})-[0-9a-f]{8}\.tmp")
#: Directories already searched for stale temporary files by this process.
_SWEPT: set[str] = set()


@dataclass
class _Stage:
    """What a :func:`staged_outputs` block does at its end."""

    renames: list[tuple[Path, Path]] = field(default_factory=list)  # (temporary file, target)
    directories: list[Path] = field(default_factory=list)  # created in the block, in creation order
    obsolete: list[Path] = field(default_factory=list)  # removed once every rename is done


_STAGED: ContextVar[_Stage | None] = ContextVar("multinmf_staged_outputs", default=None)


@contextmanager
def staged_outputs() -> Iterator[None]:
    """Defer every :func:`atomic_open` rename in the block to its end: all outputs or none.

    Each output is written completely to a temporary file beside its target; only when the block
    finishes without error are they renamed onto their targets, and then the files passed to
    :func:`remove_on_commit` are removed. An error or Ctrl-C inside the block removes the
    temporary files and the directories :func:`make_directory` created, and leaves every target as
    it was. A block inside another one joins it.
    """
    if _STAGED.get() is not None:
        yield
        return
    stage = _Stage()
    token = _STAGED.set(stage)
    try:
        yield
    except BaseException:
        _discard(stage.renames, stage.directories)
        raise
    finally:
        _STAGED.reset(token)
    _commit(stage)


def _commit(stage: _Stage) -> None:
    """Rename every temporary file onto its target, then remove the obsolete files; a failure or
    interrupt on the way removes the temporary files not yet renamed."""
    done = 0
    try:
        for tmp, path in stage.renames:
            os.replace(tmp, path)
            done += 1
    except BaseException as err:
        _discard(stage.renames[done:], stage.directories)
        if isinstance(err, OSError):
            raise MultinmfError(f"{stage.renames[done][1]}: cannot write file ({err.strerror or err})") from None
        raise
    for path in stage.obsolete:
        with suppress(OSError):  # the new files are in place; an old one that stays is no error
            path.unlink()


def _discard(renames: list[tuple[Path, Path]], directories: list[Path]) -> None:
    """Remove temporary files, then the created directories left empty (deepest first)."""
    for tmp, _ in renames:
        tmp.unlink(missing_ok=True)
    for directory in reversed(directories):
        with suppress(OSError):
            directory.rmdir()


def make_directory(directory: str | os.PathLike) -> None:
    """Create ``directory`` and its missing parents.

    Inside :func:`staged_outputs`, the directories created here are removed again if the block
    fails or is interrupted (when nothing else was put into them).

    Raises
    ------
    MultinmfError
        A component exists and is not a directory, or cannot be created.
    """
    directory, stage = Path(directory), _STAGED.get()
    try:
        missing = []
        for parent in (directory, *directory.parents):
            if parent.is_dir():
                break
            missing.append(parent)
        for path in reversed(missing):
            try:
                path.mkdir()
            except FileExistsError:
                continue  # made meanwhile by someone else: not ours to remove
            if stage is not None:
                stage.directories.append(path)
    except OSError as err:
        raise MultinmfError(f"{directory}: cannot create directory ({err.strerror or err})") from None


def remove_on_commit(paths: list[Path]) -> None:
    """Remove ``paths`` once the enclosing :func:`staged_outputs` block has renamed every output
    (at once outside a block)."""
    stage = _STAGED.get()
    if stage is not None:
        stage.obsolete.extend(paths)
        return
    for path in paths:
        path.unlink(missing_ok=True)


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; rename it onto ``path`` only on success.

    Raises
    ------
    MultinmfError
        The directory is missing or not writable; ``path`` is a directory, a device, a FIFO or a
        socket, or its name is too long; or writing fails (e.g. the disk is full). The temporary
        file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    directory = _directory_of(path)
    if not directory.is_dir():
        raise MultinmfError(f"{path}: output directory {directory} does not exist")
    check_target(path)
    fd, tmp = _create_temporary(path)
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)
        stage = _STAGED.get()
        if stage is None:
            os.replace(tmp, path)
        else:
            for i, (earlier, target) in enumerate(stage.renames):
                if target == path:  # written twice in one block: the last version wins
                    earlier.unlink(missing_ok=True)
                    del stage.renames[i]
                    break
            stage.renames.append((tmp, path))
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise MultinmfError(f"{path}: cannot write file ({err.strerror or err})") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def check_target(path: str | os.PathLike) -> None:
    """Refuse an output file that could not be replaced by a regular file.

    Raises
    ------
    MultinmfError
        The name is longer than the file system allows, or ``path`` exists and is a directory, a
        device, a FIFO or a socket (writing there would replace the node; symbolic links are
        followed, so a link to ``/dev/null`` is refused too).
    """
    path = Path(path)
    name_max = _name_max(_directory_of(path))
    size = len(os.fsencode(path.name))
    if size > name_max:
        raise MultinmfError(f"{path}: file name is {size} bytes, longer than the {name_max} the file system allows")
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return
    except OSError as err:
        raise MultinmfError(f"{path}: cannot write here ({err.strerror or err})") from None
    if stat.S_ISDIR(mode):
        raise MultinmfError(f"{path}: is a directory, cannot write a file there")
    if not stat.S_ISREG(mode):
        raise MultinmfError(f"{path}: exists and is not a regular file ({_kind(mode)}); refusing to replace it")


def _kind(mode: int) -> str:
    kinds = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
             (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"))
    return next((name for test, name in kinds if test(mode)), "not a file")


def _name_max(directory: Path) -> int:
    """The longest file name (bytes) the file system of ``directory`` allows (255 if unknown)."""
    try:
        return os.pathconf(directory, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def _temporary_name(path: Path) -> str:
    """``.<name>.multinmf-<pid>-<token>.tmp``, ``<name>`` shortened to fit the name limit."""
    suffix = f".multinmf-{os.getpid()}-{secrets.token_hex(4)}.tmp"
    room = _name_max(_directory_of(path)) - 1 - len(suffix)
    return "." + os.fsdecode(os.fsencode(path.name)[:max(room, 0)]) + suffix


def _create_temporary(path: Path) -> tuple[int, Path]:
    """Create (exclusively) a temporary file for ``path`` in its directory: (descriptor, path).

    The first call for a directory first removes stale temporary files of dead processes.
    """
    directory = _directory_of(path)
    _sweep_stale_temporaries(directory)
    while True:
        tmp = directory / _temporary_name(path)
        try:
            return os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o600), tmp
        except FileExistsError:
            continue
        except OSError as err:
            raise MultinmfError(f"{path}: cannot write to {directory} ({err.strerror or err})") from None


def _sweep_stale_temporaries(directory: Path) -> None:
    """Remove the temporary files of :func:`atomic_open` whose process no longer runs (once per
    directory and process); nothing else."""
    key = os.path.realpath(directory)
    if key in _SWEPT:
        return
    _SWEPT.add(key)
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return
    for entry in entries:
        match = _TEMPORARY.fullmatch(entry.name)
        if match and not _alive(int(match.group(1))) and entry.is_file(follow_symlinks=False):
            with suppress(OSError):
                os.unlink(entry.path)


def _alive(pid: int) -> bool:
    """False only when no process ``pid`` exists (any doubt keeps the file)."""
    try:
        os.kill(pid, 0)  # signal 0: only checks that the process exists
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):  # e.g. another user's process
        pass
    return True


def _directory_of(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


def check_suffix(path: str | os.PathLike, suffixes: tuple[str, ...], kind: str) -> None:
    """Refuse, before any work, an output ``path`` not ending in one of ``suffixes`` (any case);
    ``kind`` names the file in the message, e.g. ``"a picture (.png)"``."""
    if not os.fspath(path).lower().endswith(suffixes):
        raise ParameterError(f"{path}: the output must be {kind}")


def check_output_paths(paths: list[str | os.PathLike], source: str | os.PathLike | None = None) -> None:
    """Refuse, before any work, output paths that could not be written.

    Each path must be in an existing, writable directory that takes its temporary name (checked
    by creating and removing that temporary file), must pass :func:`check_target` (name length,
    not a directory, device, FIFO or socket), must not be the input ``source``, and no two
    outputs may be the same file.

    Raises
    ------
    MultinmfError
        Naming the path and the problem.
    """
    source_path = None if source is None else Path(source).resolve()
    seen: dict[Path, Path] = {}
    for raw in paths:
        path = Path(raw)
        resolved = path.resolve()
        if source_path is not None and (resolved == source_path or _same_file(path, source_path)):
            raise MultinmfError(f"{path}: output would overwrite the input mesh")
        if resolved in seen:
            raise MultinmfError(f"{path}: given as two outputs (also {seen[resolved]})")
        seen[resolved] = path
        try:
            _check_writable(path)
        except OSError as err:  # e.g. a directory component longer than the file system allows
            raise MultinmfError(f"{path}: cannot write here ({err.strerror or err})") from None


def _check_writable(path: Path) -> None:
    directory = _directory_of(path)
    if not directory.exists():
        raise MultinmfError(f"{path}: output directory {directory} does not exist")
    if not directory.is_dir():
        raise MultinmfError(f"{path}: {directory} is not a directory")
    check_target(path)
    fd, tmp = _create_temporary(path)
    os.close(fd)
    tmp.unlink()


def check_output_directory(directory: str | os.PathLike, names: re.Pattern[str], shortest: str,
                           protected: list[str | os.PathLike]) -> None:
    """Refuse an output directory (``--split-dir``) before any work.

    Parameters
    ----------
    directory : path-like
        Created when missing; it must not exist as a file, and its nearest existing ancestor must be
        writable.
    names : re.Pattern
        The names of the files written into ``directory`` (earlier files of that name may be
        replaced or removed).
    shortest : str
        The shortest of those names; refused when longer than the file system allows.
    protected : list of path-like
        Files that must survive (the input, the other outputs): refused when one of them lies in
        ``directory`` and its name matches ``names``.

    Raises
    ------
    MultinmfError
        Naming the directory or the endangered file.
    """
    directory = Path(directory)
    try:
        if directory.exists() and not directory.is_dir():
            raise MultinmfError(f"{directory}: exists and is not a directory")
        parent = next(p for p in (directory, *directory.parents) if p.exists())
    except OSError as err:
        raise MultinmfError(f"{directory}: cannot use this directory ({err.strerror or err})") from None
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise MultinmfError(f"{directory}: cannot create or write into it ({parent} is not writable)")
    size, name_max = len(os.fsencode(shortest)), _name_max(parent)
    if size > name_max:
        raise MultinmfError(f"{directory}: file names such as {shortest} are {size} bytes, longer than the "
                            f"{name_max} the file system allows")
    real = os.path.realpath(directory)
    for raw in protected:
        path = Path(raw)
        if names.fullmatch(path.name) and os.path.realpath(_directory_of(path)) == real:
            raise MultinmfError(f"{path}: a file written into {directory} could replace it; "
                                "choose another directory or output name")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False
