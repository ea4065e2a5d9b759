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

__all__ = ["mapped", "stack_poses", "unstack"]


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
