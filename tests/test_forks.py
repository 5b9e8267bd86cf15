"""fork_map and thread_map: independent items computed at once (forked processes, threads), with the fallbacks."""

import os
import subprocess
import sys
import threading

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from multinmf import forks
from multinmf.forks import fork_map, thread_map, usable_cpus

PARENT = os.getpid()
needs_two_cpus = pytest.mark.skipif(usable_cpus() < 2 or not forks.fork_allowed(), reason="one CPU or no fork")


def where_and_what(item):
    """The process, its BLAS threads and a result of ``item``."""
    blas = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
    return os.getpid(), blas, np.arange(item) * 2.0


@needs_two_cpus
def test_items_after_the_first_run_in_children_on_one_blas_thread():
    results = fork_map(where_and_what, [3, 4])
    (first, first_blas, a), (second, second_blas, b) = results
    assert first == PARENT and second != PARENT
    assert set(first_blas + second_blas) <= {1}
    assert np.array_equal(a, np.arange(3) * 2.0) and np.array_equal(b, np.arange(4) * 2.0)


def die_in_a_child(item):
    if os.getpid() != PARENT:
        os._exit(3)
    return os.getpid(), item


@needs_two_cpus
def test_an_item_whose_child_died_or_never_started_is_computed_here(monkeypatch):
    assert fork_map(die_in_a_child, [1, 2]) == [(PARENT, 1), (PARENT, 2)]
    monkeypatch.setattr(forks, "start_child", lambda *args: None)
    assert fork_map(where_and_what, [1, 2])[1][0] == PARENT


def fail_on_two(item):
    if item == 2:
        raise ValueError("two")
    return item


def test_an_error_of_an_item_is_raised_here():
    with pytest.raises(ValueError, match="two"):
        fork_map(fail_on_two, [1, 2])


def test_off_the_main_thread_the_items_run_in_turn_here():
    seen = []
    thread = threading.Thread(target=lambda: seen.extend(fork_map(where_and_what, [1, 2])))
    thread.start()
    thread.join()
    assert [pid for pid, _, _ in seen] == [PARENT, PARENT]


def in_which_thread(item):
    """The thread, its BLAS threads and a result of ``item``."""
    blas = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
    return threading.get_ident(), blas, np.arange(item) * 2.0


@pytest.mark.skipif(usable_cpus() < 2, reason="one CPU")
def test_thread_map_runs_the_items_in_threads_on_one_blas_thread_in_order():
    blas_before = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
    results = thread_map(in_which_thread, [3, 4, 5])
    assert [len(result) for _, _, result in results] == [3, 4, 5]
    assert all(np.array_equal(result, np.arange(n) * 2.0) for (_, _, result), n in zip(results, [3, 4, 5]))
    assert threading.get_ident() not in {thread for thread, _, _ in results}
    assert {threads for _, blas, _ in results for threads in blas} <= {1}
    assert [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"] == blas_before


def test_thread_map_raises_an_items_error_and_computes_one_item_here():
    with pytest.raises(ValueError, match="two"):
        thread_map(fail_on_two, [1, 2])
    assert thread_map(in_which_thread, [2])[0][0] == threading.get_ident()


def test_capped_blas_threads_cap_the_processes_and_threads():
    with threadpool_limits(limits=1, user_api="blas"):
        assert usable_cpus() == 1
        assert thread_map(in_which_thread, [1, 2])[1][0] == threading.get_ident()
        assert fork_map(where_and_what, [1, 2])[1][0] == PARENT


_KEEP_THEN_FORK = """
import numpy as np
from multinmf import forks

def resident_mib():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 >> 20

assert forks.keep_freed_memory()
big = np.ones(1 << 25)  # 256 MiB, touched
del big
kept = resident_mib()
child = forks.start_child(int)
child.join()
print(kept, resident_mib())
"""


@pytest.mark.skipif(not forks.fork_allowed() or forks._glibc() is None, reason="glibc and fork: Linux")
def test_freed_memory_is_kept_and_given_back_before_a_fork():
    # in a child: the setting is process-wide
    run = subprocess.run([sys.executable, "-c", _KEEP_THEN_FORK], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    kept, after_fork = map(int, run.stdout.split())
    assert kept - after_fork > 200, "the 256 MiB freed are kept, then given back before the fork"
