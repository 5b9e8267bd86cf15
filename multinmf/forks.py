"""Independent work shared out among the cores, each on one BLAS thread: in forked processes
(Linux) the rows of the all-pairs distances (:mod:`multinmf.distances`) and the factorisations of
the candidate affinities at full resolution (:func:`fork_map`); in threads the candidate
affinities themselves, the proxy's factorisations of them, and the per-face passes and sorts of
large meshes (:func:`thread_map`), whose work is NumPy element-wise passes, sorts and BLAS
products, which release the GIL."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator, Sequence

from threadpoolctl import threadpool_info, threadpool_limits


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
    child = multiprocessing.get_context("fork").Process(target=target, args=args)
    child.daemon = True
    try:
        child.start()
    except OSError:
        return None
    return child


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
