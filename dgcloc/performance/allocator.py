"""The glibc allocator setting that the matcher's CPU speed depends on, for programs to opt in to.

A forward at N = M = 1024 allocates and frees hundreds of 1-8 MB activations. glibc returns such
blocks to the kernel (mmap/trim) and gets them back as fresh zero pages on the next forward:
~10-30k page faults per forward, 15-25 % of the run time on a 2-core machine. Keeping freed
memory in the heap removes that; the cost is that the process's RSS stays at its high-water mark.
That is a whole-process trade-off, so the library never makes it: the ``dgcloc`` command and the
benchmark call :func:`keep_freed_memory` themselves.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
KEEP_BYTES = 1 << 30


@functools.cache
def keep_freed_memory() -> bool:
    """Ask glibc to serve blocks up to 1 GiB from the heap and not to trim it below 1 GiB.

    Idempotent; returns False (and changes nothing) where glibc's ``mallopt`` is unavailable.
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, KEEP_BYTES) == 1
    return bool(ok and mallopt(_M_TRIM_THRESHOLD, KEEP_BYTES) == 1)
