"""Allocator settings for scans: big temporaries reuse heap pages instead of faulting new ones.

A camera's attacks allocate and free many arrays of a few to a hundred MB (the paste's
pixel-keypoint pairs, feature maps, images). glibc serves each from fresh mmap'd or trimmed
pages, and the kernel zero-fills every page on first touch: on the 1M-point survey map the
paste spent a third of its CPU time in page faults (`bench/results/scale.md`). Keeping a
256 MB pad at the heap's top and trimming only above 1 GB lets freed pages be reused.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3  # glibc's malloc.h
SETTINGS = ((M_MMAP_THRESHOLD, 256 << 20), (M_TRIM_THRESHOLD, 1 << 30), (M_TOP_PAD, 256 << 20))
_DONE: list[bool] = []


def tune_malloc() -> bool:
    """Apply SETTINGS once per process where glibc's mallopt exists; whether they are in force."""
    if not _DONE:
        _DONE.append(_apply())
    return _DONE[0]


def _apply() -> bool:
    """mallopt each setting; False off glibc (macOS, musl) or when one is refused."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in SETTINGS)
