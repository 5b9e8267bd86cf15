"""Dask engines: the loopback-only local cluster, connecting to a scheduler, and a ``map`` that
runs the refinement's independent problems on a cluster (used by ``segment --scheduler``).

Everything here imports ``distributed`` lazily, so the rest of multinmf works without it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
from typing import Any, Callable, Iterator

from .errors import MultinmfError


def start_local_cluster(n_workers: int):
    """The embedded default: ``n_workers`` processes, one thread each, listening on 127.0.0.1."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address="127.0.0.1:0")


def dashboard_message(cluster) -> str:
    """Where the dashboard of a local cluster is, or why there is none (bokeh missing)."""
    try:
        import distributed.dashboard.core  # noqa: F401  (imports bokeh, checks its version)
    except ImportError as err:
        return f"dashboard: not available ({err}; install bokeh to get it)"
    return f"dashboard: {cluster.dashboard_link}"


#: Seconds to wait for a scheduler before giving up (``--connect-timeout``).
CONNECT_TIMEOUT = 5.0


def connect_scheduler(address: str, security, log: Callable[[str], None], timeout: float = CONNECT_TIMEOUT):
    """A ``distributed.Client`` of the scheduler at ``address``; one-line error if it does not
    answer within ``timeout`` seconds."""
    try:
        from distributed import Client
    except ImportError:
        raise MultinmfError("--scheduler needs Dask: pip install 'dask[distributed]'") from None
    try:
        client = Client(address, security=security, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as err:
        raise MultinmfError(f"{address}: cannot connect to the Dask scheduler ({err})") from None
    workers = client.nthreads()  # worker address -> threads
    log(f"Dask scheduler {address}: {len(workers)} worker(s), {sum(workers.values())} thread(s)"
        + ("" if workers else "; waiting for workers"))
    return client


class ClusterMap:
    """``map(function, problems)`` on a Dask cluster, for the refinement's patch problems.

    The problems are sent in about ``chunks_per_thread`` chunks per worker thread (one patch is
    often a few milliseconds of work, less than a task's overhead; None sends one task per
    problem, for problems of seconds such as tiles) and the results come back in order, so the
    labels are those of the built-in ``map``.
    """

    def __init__(self, client, chunks_per_thread: int | None = 4) -> None:
        self.client, self.chunks_per_thread = client, chunks_per_thread

    def __call__(self, function: Callable, problems) -> Any:
        problems = list(problems)
        if not problems:
            return
        threads = max(1, sum(self.client.nthreads().values()))
        n_chunks = len(problems) if self.chunks_per_thread is None else min(len(problems),
                                                                              self.chunks_per_thread * threads)
        bounds = [len(problems) * i // n_chunks for i in range(n_chunks + 1)]
        futures = [self.client.submit(_solve_chunk, function, problems[a:b], pure=False)
                   for a, b in zip(bounds[:-1], bounds[1:])]
        for future in futures:
            yield from future.result()


def _solve_chunk(function: Callable, problems: list) -> list:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):  # one thread per worker, as for batch tasks
        return [function(problem) for problem in problems]


def _dask_loggers() -> list[logging.Logger]:
    """The ``distributed`` logger and those below it that exist in this process."""
    names = [name for name in logging.root.manager.loggerDict if name.startswith("distributed.")]
    return [logging.getLogger(name) for name in ("distributed", *names)]


def _silence(loggers: list[logging.Logger]) -> None:
    for logger in loggers:
        logger.setLevel(logging.CRITICAL)


@contextlib.contextmanager
def dask_quiet(quiet: bool) -> Iterator[None]:
    """Under ``quiet``, no Dask chatter on stderr (a Ctrl-C or a cluster's shutdown prints
    warnings and errors that say nothing about the meshes; their failures are reported apart).

    The ``distributed`` loggers of this process report nothing, and the processes started
    meanwhile (the local cluster's workers, multiprocessing's resource tracker, which warns of
    the semaphores of workers killed mid-task) ignore Python warnings. Everything is restored
    on exit.
    """
    if not quiet:
        yield
        return
    loggers = _dask_loggers()
    levels = [logger.level for logger in loggers]
    warnings_option = os.environ.get("PYTHONWARNINGS")
    _silence(loggers)
    os.environ["PYTHONWARNINGS"] = "ignore"
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)
        if warnings_option is None:
            del os.environ["PYTHONWARNINGS"]
        else:
            os.environ["PYTHONWARNINGS"] = warnings_option


def calm_local_worker(quiet: bool) -> None:
    """Run in every worker of the local cluster: Ctrl-C is left to the client, which shuts the
    cluster down (a worker interrupted itself prints tracebacks), and under ``quiet`` its Dask
    loggers report nothing."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if quiet:
        _silence(_dask_loggers())
