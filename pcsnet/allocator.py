"""The C allocator's settings for one large run in a process of its own (the CLI).

NumPy asks the C allocator for every array; glibc's malloc serves blocks above its mmap
threshold (at most 32 MB) with fresh mappings and unmaps them on free, so each large
temporary of a run over millions of points pays the kernel's page faults again (a 240 MB
array of 10M points: about 0.3 s on the development machine). :func:`keep_freed_memory`
makes malloc serve every block from its heap and keep freed memory for the next one. The
arithmetic is untouched (the same outputs to the bit); the process keeps the memory of its
peak until it exits, which suits a command that runs one job and ends, not a server.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_MAX = -4
TRIM_THRESHOLD = 2**31 - 1  # the largest the int parameter takes: freed memory stays


def keep_freed_memory() -> bool:
    """Set glibc's malloc to serve large blocks from its heap (no mmap) and to keep freed
    memory (trim threshold 2 GiB). Returns whether both settings took; False, changing
    nothing, where the C library is not glibc (no ``mallopt``) or not Linux."""
    if not sys.platform.startswith("linux"):
        return False
    try:  # glibc's soname; without a library search (no ldconfig run at start-up)
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt(M_MMAP_MAX, 0) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
