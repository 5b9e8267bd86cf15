"""Settings of the whole process, made only when the command line runs as the program (``main()``
without arguments), never when it is called from Python (e.g. by the tests): they would outlast
the call. An environment variable that sets one of them is the user's choice and is left alone."""

from __future__ import annotations

import ctypes
import os

import numpy as np

#: glibc's ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_INT_MAX = 2**31 - 1

_owned = False


def take_over() -> None:
    """Mark the process as the command line's own and turn NumPy's huge-page advice off
    (:func:`without_huge_page_advice`)."""
    global _owned
    _owned = True
    without_huge_page_advice()


def without_huge_page_advice() -> None:
    """Stop NumPy from asking the kernel for transparent huge pages for its large arrays, as
    ``NUMPY_MADVISE_HUGEPAGE=0`` does (unless that variable is set: then it is the user's choice),
    here and in the processes started from here (local Dask workers).

    Where the kernel compacts memory synchronously for such requests (``defrag`` = ``madvise``, the
    kernel's default), each new large array may wait for it: on this project's 2-core test machine,
    building the half-edges of the 10.65M-face mesh took 1.9 s with the advice and 0.5 s without,
    and whole runs took 0.82x (10.65M faces) and 0.90x (1.1M faces) the time, with the same labels.
    """
    if "NUMPY_MADVISE_HUGEPAGE" in os.environ:
        return
    os.environ["NUMPY_MADVISE_HUGEPAGE"] = "0"
    core = np._core if hasattr(np, "_core") else np.core  # NumPy 2 renamed numpy.core
    advise = getattr(core.multiarray, "_set_madvise_hugepage", None)
    if advise is not None:  # NumPy's switch for the running process (the variable is read at import)
        advise(False)


def reuse_freed_memory() -> None:
    """Have glibc's malloc keep the memory of freed arrays for the next ones (as
    ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=2147483647`` would), for a run held in memory.

    By default every array over 32 MB gets fresh pages from the kernel and gives them back when
    freed, and a fresh page costs a page fault: on this project's test machine, touching new
    memory ran at 1.5 GB/s against 16 GB/s for memory already touched. The passes of a large mesh
    make arrays of that size by the dozen. Kept in the heap instead, whole runs took 0.60x the time
    at 10.65M faces (peak memory 1.14x) and 0.75x at 4.4M (1.02x), with the same labels. Not for
    runs out of core: the memory their spilled arrays free must go back to the system.
    """
    if not _owned or {"MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_"} & os.environ.keys():
        return
    libc = _glibc()
    if libc is not None:
        libc.mallopt(_M_MMAP_MAX, 0)
        libc.mallopt(_M_TRIM_THRESHOLD, _INT_MAX)


def _glibc() -> ctypes.CDLL | None:
    """The process's C library if it is glibc (which has ``gnu_get_libc_version``), else None."""
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 (an AttributeError elsewhere: musl, macOS)
    except (OSError, AttributeError):
        return None
    return libc
