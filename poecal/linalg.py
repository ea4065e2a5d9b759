"""Dense linear algebra that does not fail where LAPACK's fast path does.

numpy's SVD uses LAPACK's divide-and-conquer ``gesdd``, which on rare finite matrices stops with "SVD did not
converge" (seen on a 96 x 74 square-root information matrix of a walk). :func:`svd` then tries the transpose
and, last, the QR-iteration driver ``gesvd``, which converges where ``gesdd`` does not.

>>> import numpy as np
>>> s = svd(np.diag([3.0, 1.0]), compute_uv=False)
>>> s.tolist()
[3.0, 1.0]
"""

from __future__ import annotations

import numpy as np

__all__ = ["svd"]


def svd(M, full_matrices: bool = False, compute_uv: bool = True):
    """``numpy.linalg.svd(M, full_matrices, compute_uv)``, with the fallbacks of the module docstring."""
    M = np.asarray(M, float)
    try:
        return np.linalg.svd(M, full_matrices=full_matrices, compute_uv=compute_uv)
    except np.linalg.LinAlgError:
        pass
    try:
        out = np.linalg.svd(M.T, full_matrices=full_matrices, compute_uv=compute_uv)
        if not compute_uv:
            return out
        U, s, Vt = out
        return Vt.T, s, U.T
    except np.linalg.LinAlgError:
        import scipy.linalg  # only on this rare path

        return scipy.linalg.svd(M, full_matrices=full_matrices, compute_uv=compute_uv, lapack_driver="gesvd")
