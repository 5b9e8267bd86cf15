"""Independent work shared out among the cores, each on one BLAS thread: in forked processes
(Linux) the rows of the all-pairs distances (:mod:`multinmf.distances`) and the factorisations of
the candidate affinities at full resolution (:func:`fork_map`); in threads the candidate
affinities themselves, the proxy's factorisations of them, and the per-face passes and sorts of
large meshes (:func:`thread_map`), whose work is NumPy element-wise passes, sorts and BLAS
products, which release the GIL.

A process that keeps freed memory for its next arrays (:func:`keep_freed_memory`) gives it back
before each fork (:func:`give_back_freed_memory`): a forked child's resident set counts the
parent's resident pages again."""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator, Sequence

from threadpoolctl import threadpool_info, threadpool_limits

#: glibc's ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_INT_MAX = 2**31 - 1
#: The C library that keeps freed memory (:func:`keep_freed_memory`), None until then.
_keeping: ctypes.CDLL | None = None


def fork_allowed() -> bool:
    """Whether work may go to forked processes: on Linux only (fork is unsafe with macOS system
    libraries, absent on Windows), on the main thread (other threads may hold locks that a forked
    child would never see released) and outside daemon processes (Dask workers)."""
    return (sys.platform.startswith("linux") and threading.current_thread() is threading.main_thread()
            and not multiprocessing.current_process().daemon)


def usable_cpus() -> int:
    """The processors this process may run on, and no more than the BLAS threads allowed now
    (``threadpool_limits``, the command line's ``--threads``): a user who caps the threads caps the
    processes and threads the work is shared among too."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    blas = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
    return max(1, min([cpus, *blas]))


def start_child(target: Callable[..., None], *args: Any) -> multiprocessing.process.BaseProcess | None:
    """A started forked daemon process running ``target(*args)``, or None when fork fails (short of
    memory or of processes)."""
    give_back_freed_memory()
    child = multiprocessing.get_context("fork").Process(target=target, args=args)
    child.daemon = True
    try:
        child.start()
    except OSError:
        return None
    return child


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep the memory of freed arrays for the next ones (as
    ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=2147483647`` would); False where the C library is
    not glibc.

    By default every array over 32 MB gets fresh pages from the kernel and gives them back when
    freed, and a fresh page costs a page fault: on this project's test machine, touching new
    memory ran at 1.5 GB/s against 16 GB/s for memory already touched, and the passes over a large
    mesh make arrays of that size by the dozen. Kept in the heap instead, whole runs took 0.72x the
    time at 10.65M faces and 0.74x at 4.4M, with the same labels. For the command line's runs only
    (a process-wide setting); a run out of core gives the memory back (:func:`give_back_freed_memory`)
    where its budget needs it.
    """
    global _keeping
    libc = _glibc()
    if libc is None:
        return False
    libc.mallopt(_M_MMAP_MAX, 0)
    libc.mallopt(_M_TRIM_THRESHOLD, _INT_MAX)
    _keeping = libc
    return True


def give_back_freed_memory() -> None:
    """Give the freed memory kept (:func:`keep_freed_memory`) back to the system: before a fork, and
    where a run out of core has spilled arrays to files or finished its tiles."""
    if _keeping is not None:
        _keeping.malloc_trim(0)


def _glibc() -> ctypes.CDLL | None:
    """The process's C library if it is glibc (which has ``gnu_get_libc_version``), else None."""
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 (an AttributeError elsewhere: musl, macOS)
    except (OSError, AttributeError):
        return None
    return libc


def fork_map(function: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    """``[function(item) for item in items]``, the items computed at once, one per usable CPU.

    The first item is computed in this process and each other in a forked child, which sends its
    result back pickled; every process runs BLAS on one thread. An item whose child could not be
    started, or died, is computed here afterwards (so an exception ``function`` raises is raised
    here). Where forking is not allowed (:func:`fork_allowed`) or one CPU is usable, the items are
    computed in turn as usual.
    """
    items = list(items)
    if len(items) < 2 or not fork_allowed() or usable_cpus() < 2:
        return [function(item) for item in items]
    children, receivers = [], []
    for item in items[1:]:
        receiver, sender = multiprocessing.get_context("fork").Pipe(duplex=False)
        children.append(start_child(_child_result, function, item, sender))
        sender.close()  # the child's copy is the only one: its end (or death) ends the pipe
        receivers.append(receiver)
    results: list[Any] = []
    with reaped(children):
        with threadpool_limits(limits=1, user_api="blas"):
            results.append(function(items[0]))
        for child, item, receiver in zip(children, items[1:], receivers):
            results.append(_received(child, receiver, function, item))
    return results


def thread_map(function: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    """``[function(item) for item in items]``, the items computed at once in threads, one per usable
    CPU, with BLAS on one thread each.

    For work that releases the GIL (NumPy's element-wise passes, BLAS): a 3000-face proxy's
    products gain little from a second BLAS thread, and a thread shares the process's memory, where
    a forked child would count every page it maps once more in the resident sets of the run's
    processes. Exceptions propagate as from the list comprehension (the first item's first).
    """
    items = list(items)
    workers = min(len(items), usable_cpus())
    if workers < 2:
        return [function(item) for item in items]
    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(workers) as pool:
        return list(pool.map(function, items))


@contextlib.contextmanager
def reaped(children: Sequence[multiprocessing.process.BaseProcess | None]) -> Iterator[None]:
    """Join the started ``children`` (None: not started) at the end of the block, and kill them
    first if it is interrupted (they hold nothing but their share of the work)."""
    try:
        yield
    except BaseException:
        for child in filter(None, children):
            child.kill()
        raise
    finally:
        for child in filter(None, children):
            child.join()


def _received(child: multiprocessing.process.BaseProcess | None, receiver: Any,
              function: Callable[[Any], Any], item: Any) -> Any:
    """The result ``child`` sends for ``item``, or ``function(item)`` computed here if it sends none."""
    with receiver:
        if child is not None:
            try:
                return receiver.recv()
            except EOFError:  # the child died or failed
                pass
    return function(item)


def _child_result(function: Callable[[Any], Any], item: Any, sender: Any) -> None:
    """``function(item)`` on one BLAS thread in a forked child, sent through ``sender``; nothing is
    sent if it raises (the parent computes the item again and raises the error itself)."""
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            result = function(item)
        sender.send(result)
    except (Exception, KeyboardInterrupt):  # Ctrl-C reaches the whole process group: the parent reports it
        raise SystemExit(1) from None
    finally:
        sender.close()
