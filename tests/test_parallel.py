"""The planner's two-process runner (:mod:`poecal.planning.parallel`) and the allocator setting it plans under
(:mod:`poecal.memory`): results, progress and errors as one process would give them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import pytest

from poecal.errors import InputError, SolveError
from poecal.planning import parallel


def test_each_key_runs_in_its_own_process_with_its_progress_and_result():
    said = []

    def work(key, say):
        say(f"{key} started")
        say(f"{key} halfway")
        return key * 2, os.getpid()

    out = parallel.by_key(work, ("left", "right"), 2, said.append)
    assert {k: v[0] for k, v in out.items()} == {"left": "leftleft", "right": "rightright"}
    pids = {v[1] for v in out.values()}
    assert len(pids) == 2 and os.getpid() not in pids  # two forked workers
    for k in ("left", "right"):  # each worker's lines, in its own order
        mine = [m for m in said if m.startswith(k)]
        assert mine == [f"{k} started", f"{k} halfway"]
    serial = parallel.by_key(work, ("left", "right"), 1, [].append)
    assert {v[1] for v in serial.values()} == {os.getpid()}  # one worker: here, one after the other


def test_a_worker_error_is_raised_here_as_its_one_line_and_a_killed_worker_is_named():
    def bad_input(key, say):
        if key == "right":
            raise InputError("robot.urdf: joint 'knee' has no <limit effort>; give it")
        return 1

    with pytest.raises(InputError, match=r"^robot.urdf: joint 'knee' has no <limit effort>; give it$"):
        parallel.by_key(bad_input, ("left", "right"), 2, [].append)

    def bug(key, say):
        return 1 / 0

    with pytest.raises(RuntimeError, match="worker for the (left|right) side failed:(.|\n)*ZeroDivisionError"):
        parallel.by_key(bug, ("left", "right"), 2, [].append)

    def killed(key, say):
        if key == "left":
            os.kill(os.getpid(), signal.SIGKILL)
        return 1

    with pytest.raises(SolveError, match=r"worker for the left side ended without a result \(exit code -9"):
        parallel.by_key(killed, ("left", "right"), 2, [].append)


def test_a_process_with_other_threads_runs_the_keys_itself():
    """A fork copies the locks other threads hold; with a thread running, the work stays in this process."""
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert not parallel.can_fork()
        out = parallel.by_key(lambda k, say: os.getpid(), ("left", "right"), 2, [].append)
        assert set(out.values()) == {os.getpid()}
    finally:
        stop.set()
        t.join()
    assert parallel.can_fork() == ("fork" in __import__("multiprocessing").get_all_start_methods())


def test_the_heap_top_kept_stops_the_page_faults_of_memory_freed_and_asked_for_again():
    """Two 24 MiB blocks allocated, written and freed, ten times: glibc returns the heap's top to the kernel at
    each free and faults every page in again (about 12 000 a round); with :func:`poecal.memory.keep_heap_top`
    the pages stay (the first round's only). Each in a fresh interpreter: the setting is for the process."""
    code = r"""
import ctypes, resource, sys
from poecal import memory
if sys.argv[1] == "keep":
    assert memory.keep_heap_top()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
n = 24 * 2 ** 20
faults = []
for _ in range(10):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a, b = libc.malloc(n), libc.malloc(n)
    ctypes.memset(a, 1, n)
    ctypes.memset(b, 1, n)
    libc.free(b)
    libc.free(a)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(sum(faults[2:]))
"""
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's allocator only")
    faults = {}
    for mode in ("default", "keep"):
        r = subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True, check=True)
        faults[mode] = int(r.stdout)
    pages = 8 * 2 * 24 * 2 ** 20 // 4096  # eight rounds of both blocks
    assert faults["default"] > 0.5 * pages
    assert faults["keep"] < 0.02 * pages
