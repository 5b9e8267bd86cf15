"""Settings of the whole process, made only when the command line runs as the program (``main()``
without arguments), never when it is called from Python (e.g. by the tests): they would outlast
the call. An environment variable that sets one of them is the user's choice and is left alone."""

from __future__ import annotations

import os

import numpy as np

from ..forks import keep_freed_memory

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
    """Keep freed memory for the next arrays (:func:`multinmf.forks.keep_freed_memory`), unless
    ``MALLOC_MMAP_MAX_`` or ``MALLOC_TRIM_THRESHOLD_`` is set."""
    if _owned and not {"MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_"} & os.environ.keys():
        keep_freed_memory()
