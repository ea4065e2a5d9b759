"""The two support sides' phases planned at once, each in its own process where the machine has the cores.

A plan's excitation phases are IPOPT solves of a few seconds each, single-threaded; the phases of one support
side do not need the other side's as they are being found (:func:`poecal.planning.schedule.planned` gives each
side what both had when the round or the refinement pass began), so the two sides run as two processes. The result is the same
as running them one after the other in this process (the work of a side depends only on its inputs and its
own random stream), which is what happens with one worker, on one core, or where forking is not safe.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import threading
import traceback
from typing import Callable, TypeVar

from ..errors import PoecalError, SolveError, option

__all__ = ["available_workers", "can_fork", "by_key"]

T = TypeVar("T")


def available_workers() -> int:
    """The cores this process may run on (its CPU affinity where the platform tells it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # (not on every platform)
        return max(1, os.cpu_count() or 1)


def can_fork() -> bool:
    """Whether this process may fork workers that inherit its state: a platform with ``fork``, one thread (a
    fork copies the memory of locks other threads hold, which the child then waits on for ever) and not itself
    a daemonic worker (which may not have children)."""
    return ("fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1
            and not multiprocessing.current_process().daemon)


def by_key(work: Callable[[str, Callable[[str], None]], T], keys: tuple[str, ...], workers: int,
           say: Callable[[str], None]) -> dict[str, T]:
    """``{key: work(key, say)}`` for each of ``keys``: with ``workers`` >= 2 and :func:`can_fork`, each key in a
    forked process whose progress lines reach ``say`` here as they come; else one after the other. A worker's
    :class:`~poecal.errors.PoecalError` is raised here as it is (its one-line message); any other error with
    the worker's traceback in the message; a worker that dies without a result (killed) is a
    :class:`~poecal.errors.SolveError` naming it."""
    if workers < 2 or len(keys) < 2 or not can_fork():
        return {k: work(k, say) for k in keys}
    ctx = multiprocessing.get_context("fork")
    running = {}
    try:
        for k in keys:
            recv, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_serve, args=(send, work, k), name=f"poecal-plan-{k}", daemon=True)
            proc.start()
            send.close()  # (the parent's copy: EOF once the child has gone)
            running[recv] = (k, proc)
        out: dict[str, T] = {}
        waiting = dict(running)
        while waiting:
            for conn in multiprocessing.connection.wait(list(waiting)):
                k, proc = waiting[conn]
                try:
                    kind, payload = conn.recv()
                except EOFError:
                    proc.join(5)
                    raise SolveError(f"the planner's worker for the {k} side ended without a result (exit code "
                                     f"{proc.exitcode}: killed, or out of memory?); plan again, or in one process "
                                     f"with {option('workers', 1)}") from None
                if kind == "say":
                    say(payload)
                elif kind == "done":
                    out[k] = payload
                    del waiting[conn]
                elif isinstance(payload, BaseException):
                    raise payload
                else:
                    raise RuntimeError(f"the planner's worker for the {k} side failed:\n{payload}")
        return out
    finally:
        for conn, (_k, proc) in running.items():
            if proc.is_alive():
                proc.terminate()
            proc.join()
            conn.close()


def _serve(conn, work: Callable, key: str) -> None:
    """A forked worker: ``work(key, say)``, its progress lines, then its result or its error, down ``conn``."""
    try:
        result = work(key, lambda m: conn.send(("say", m)))
        conn.send(("done", result))
    except PoecalError as e:
        conn.send(("error", e))
    except BaseException:  # (anything else: its traceback, as text, for the parent to show)
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()
