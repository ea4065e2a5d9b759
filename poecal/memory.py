"""How this process's C allocator treats the memory IPOPT's linear solver frees and asks for again.

MUMPS, IPOPT's linear solver, allocates its factorisation workspace at every factorisation, fills it and frees it.
glibc's allocator gives the top of its heap back to the kernel once more than its trim threshold is free there,
so the next factorisation faults every page in again, each zeroed by the kernel: a TALOS 60 s plan took 9.9
million page faults and 28.7 of its 153 s in the kernel (``/usr/bin/time -v``). :func:`keep_heap_top` sets
``M_TOP_PAD``, what glibc keeps at the heap's top when it trims (and grows it by at once), to 256 MiB (128 MiB was
not enough), and ``M_MMAP_THRESHOLD``, the size from which a block is mapped on its own and unmapped when freed,
to the largest glibc takes, 32 MiB (setting the pad stops glibc raising that threshold itself, up to the same
32 MiB, as blocks of that size are freed). With the pad alone the same plan took 127 thousand faults, 0.6 s in the
kernel, 111 s in all, the same plan to the last digit; with both, a 30 s plan 2.8 million -> 89 thousand faults as
with the pad alone. The memory kept is memory the process had already touched (the peak grew 276 -> 308 MB).

>>> keep_heap_top()  # (False where the C library is not glibc: nothing changes)
True
"""

from __future__ import annotations

import ctypes
import sys

__all__ = ["M_TOP_PAD", "M_MMAP_THRESHOLD", "HEAP_TOP_PAD_BYTES", "MMAP_THRESHOLD_BYTES", "keep_heap_top"]

#: ``mallopt``'s parameter numbers (glibc's ``<malloc.h>``).
M_TOP_PAD, M_MMAP_THRESHOLD = -2, -3

#: The pad the planner asks for (see the module docstring).
HEAP_TOP_PAD_BYTES = 256 * 2 ** 20

#: The block size from which glibc maps a block on its own: its largest on 64-bit (``DEFAULT_MMAP_THRESHOLD_MAX``).
MMAP_THRESHOLD_BYTES = 32 * 2 ** 20


def keep_heap_top(pad_bytes: int = HEAP_TOP_PAD_BYTES) -> bool:
    """Ask glibc to keep ``pad_bytes`` free at its heap's top rather than return them to the kernel, and to take
    blocks up to :data:`MMAP_THRESHOLD_BYTES` from the heap (for the whole process, from now on); True where it
    took both, False where the C library is not glibc (nothing changes)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # (glibc's own symbol: musl's mallopt accepts and ignores the call)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    threshold = MMAP_THRESHOLD_BYTES if ctypes.sizeof(ctypes.c_void_p) == 8 else 512 * 2 ** 10
    return mallopt(M_MMAP_THRESHOLD, threshold) == 1 and mallopt(M_TOP_PAD, int(pad_bytes)) == 1
