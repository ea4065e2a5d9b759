"""CasADi functions evaluated over batches: one ``Function.map`` per function and batch size, cached, and the
layouts a mapped 4x4 input or output takes.

>>> import casadi as cs, numpy as np
>>> x = cs.SX.sym("x", 2)
>>> f = cs.Function("f", [x], [2 * x])
>>> np.asarray(mapped(f, 3)(np.arange(6.0).reshape(3, 2).T)).T
array([[ 0.,  2.],
       [ 4.,  6.],
       [ 8., 10.]])
"""

from __future__ import annotations

import functools

import casadi as cs
import numpy as np

__all__ = ["mapped", "stack_poses", "unstack", "buffered", "MAP_BLOCK", "run_mapped", "run_block"]


@functools.lru_cache(maxsize=256)
def mapped(f: cs.Function, n: int) -> cs.Function:
    """``f`` mapped over ``n`` columns (serial), built once per function and size."""
    return f.map(n)


def stack_poses(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) -> 4 x 4N, the layout of a mapped 4x4 input.

    >>> stack_poses(np.stack([np.eye(4), 2 * np.eye(4)])).shape
    (4, 8)
    """
    return np.asarray(T, float).transpose(1, 0, 2).reshape(4, -1)


def unstack(y, n: int, rows: int, cols: int) -> np.ndarray:
    """A mapped output ``rows x (cols n)`` -> (n, rows, cols)."""
    return np.asarray(y).reshape(rows, n, cols).transpose(1, 0, 2)


@functools.lru_cache(maxsize=256)
def buffered(f: cs.Function, n: int, shared: tuple[int, ...] = (3,)):
    """``f`` mapped over n items with a raw buffer: arguments and results are numpy memory, no DM copies
    (a DM -> numpy conversion costs ~120 ns per element, more than a kernel). Serial: a threaded map of an
    external kernel is far slower here. The ``shared`` inputs (a kernel's link factors, a chain's parameters)
    are the same for all items."""
    return f.map(f"{f.name()}_map", "serial", n, list(shared), []).buffer()


#: Items per mapped call: building CasADi's map costs in proportion to its size (0.29 s for 8192 items, 8 ms for
#: 256) and a block of a few hundred items evaluates fastest (it stays in cache); a last, partial block is
#: padded to a power of two, so a kernel has at most eight maps.
MAP_BLOCK = 512


def run_mapped(f: cs.Function, n: int, args, results, shared: tuple[int, ...] = (3,)) -> None:
    """Evaluate ``f`` over n items straight from and into numpy arrays (column-major layouts: an (N, k) C-order
    array is k x N column-major, so its rows are the items); its inputs ``shared`` are the same for all items,
    given once. In blocks of at most :data:`MAP_BLOCK` items."""
    shared = tuple(shared)
    per_item = [i for i in range(len(args)) if i not in shared]
    blocked = all(np.shape(args[i])[0] == n for i in per_item) and all(np.shape(r)[0] == n for r in results)
    if not blocked or n <= 1:
        run_block(f, n, args, results, shared)
        return
    for i in range(0, n, MAP_BLOCK):
        m = min(MAP_BLOCK, n - i)
        size = MAP_BLOCK if m == MAP_BLOCK else max(8, 1 << (m - 1).bit_length())
        if size == m:
            run_block(f, m, [a if k in shared else a[i:i + m] for k, a in enumerate(args)],
                      [r[i:i + m] for r in results], shared)
            continue
        pad = size - m  # repeat the last item: its results are computed and dropped
        block = [a if k in shared else np.concatenate([a[i:i + m], np.repeat(a[i + m - 1:i + m], pad, axis=0)])
                 for k, a in enumerate(args)]
        out = [np.empty((size,) + r.shape[1:]) for r in results]
        run_block(f, size, block, out, shared)
        for r, o in zip(results, out):
            r[i:i + m] = o[:m]


def run_block(f: cs.Function, n: int, args, results, shared: tuple[int, ...]) -> None:
    """One :func:`buffered` evaluation of ``n`` items (``args`` and ``results`` numpy memory in its layout)."""
    buf, run = buffered(f, n, shared)
    for i, a in enumerate(args):
        buf.set_arg(i, memoryview(a))
    for i, a in enumerate(results):
        buf.set_res(i, memoryview(a))
    run()
