"""The C allocator of a training process: keep freed tensor memory instead of handing it back each update.

glibc's malloc serves a large request (above a threshold that adapts between 128 KiB and 32 MiB) with a
fresh `mmap` and returns it with `munmap` on free, and trims the top of its heap whenever more than twice
that threshold is free. A population's update allocates and frees a few dozen tensors of 0.1-1 MB each
(activations, their gradients, the TD targets: [P, batch, hidden] floats), and with the defaults much of
that memory went back to the kernel and came back as fresh pages, one fault per 4 KiB touched: ~256
faults an update at P = 38 against ~10 with both thresholds fixed (`mallopt`; tests/test_allocator.py). Measured on the delivery grid's first 38
children as one population (one core, same session, alternating): 9.2-9.4 -> 6.8 ms an update,
4,469-4,614 -> 5,640-5,695 member env steps/s; a lone run (P = 1) 703-712 -> 754-813. Nothing numerical
changes (the same operations on memory from another place). Peak memory is the same peak; the heap just
does not shrink below it until the process ends.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's largest: requests below it come from the heap
TRIM_THRESHOLD = 1024 * 1024 * 1024  # free memory at the heap's top kept up to this much

_done = False


def keep_freed_memory() -> bool:
    """Fix glibc's mmap and trim thresholds for this process (once; later calls do nothing). False where
    the C library is not glibc (macOS, musl): nothing is changed there."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # not glibc: musl's mallopt is a stub
        return False
    mallopt = libc.mallopt
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _done
