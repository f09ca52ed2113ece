"""glibc malloc settings for training: tensors from a heap that keeps the memory it frees.

A training step allocates and frees its activations and gradients (a Stage 1 batch's largest
maps are 16 MB each). Under glibc's defaults the heap hands freed memory back to the kernel
once more than its trim threshold is free at the top, and chunks above its mmap threshold
are mapped afresh each time, so each step touches new pages: a page fault and a zeroed page
per 4 KiB. `keep_freed_memory` serves allocations up to 32 MB from the heap and keeps up to
1 GiB of freed memory mapped for the next step. Where the memory lies changes no arithmetic:
the trainer's numbers are the same bit for bit (measured and tested: docs/benchmarks.md,
"Page faults"). Off glibc, or with TAP_MALLOC=glibc, nothing is changed.
"""

from __future__ import annotations

import ctypes
import os
import platform

VARIABLE = "TAP_MALLOC"  # "glibc": leave glibc's own settings
# mallopt's parameters (malloc.h) and the values set
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
SETTINGS = {
    M_MMAP_THRESHOLD: 32 << 20,  # glibc's largest mmap threshold on 64-bit (HEAP_MAX_SIZE / 2)
    M_TRIM_THRESHOLD: 1 << 30,  # free memory kept at the heap's top before it is trimmed
    M_TOP_PAD: 64 << 20,  # grow the heap in steps of at least this
}

_applied: bool | None = None  # what the first call found, for the process


def keep_freed_memory() -> bool:
    """Apply SETTINGS once per process; True where they hold (glibc, and TAP_MALLOC is not
    "glibc"). Later calls return what the first one found."""
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def _apply() -> bool:
    if os.environ.get(VARIABLE, "").strip().lower() == "glibc":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in SETTINGS.items())
