"""Arrays backed by unlinked temp files: a map's bulk lives in the page cache, not the heap.

A million-point map holds ~300 MB of arrays (tracks, keypoints, one descriptor per point). Kept
on the heap they grow the process with the map; mapped from a file they are clean pages the
kernel can drop and re-read, so the scan's own memory stays what one camera needs. The file is
unlinked as soon as it is mapped: nothing is left behind, whatever way the process ends, and
forked workers share the pages. Readers fill them chunk by chunk and `release` the pages
written, so filling never holds more than a chunk either.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import mmap
import os
import tempfile
from collections.abc import Iterator
from typing import BinaryIO

import numpy as np

MIN_BYTES = 1 << 20  # smaller arrays stay on the heap: a mapping per tiny array costs more
CHUNK = 1 << 16  # elements per pass of the chunked loops over a map's arrays


def _fixed_mmap_threshold(limit: int = 1 << 20) -> None:
    """glibc raises its mmap threshold after each large free, so chunk buffers would come from
    the heap and stay there; a fixed threshold gives every freed chunk back to the system."""
    with contextlib.suppress(OSError, AttributeError):  # not glibc: its own policy holds
        ctypes.CDLL("libc.so.6").mallopt(-3, limit)  # M_MMAP_THRESHOLD


_fixed_mmap_threshold()


def chunks(n: int, size: int = CHUNK) -> Iterator[slice]:
    """Consecutive slices covering range(n), `size` long (the last shorter)."""
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))


def spilled(shape: tuple[int, ...] | int, dtype: np.dtype | type) -> np.ndarray:
    """A zeroed, writable array of `shape` in an unlinked temp file ($TMPDIR), or on the heap
    (small arrays; systems without shared file mappings that outlive their file's name)."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes < MIN_BYTES or not hasattr(mmap, "MAP_SHARED"):  # Windows: no unlinked mapping
        return np.zeros(shape, dtype)
    fd, path = tempfile.mkstemp(prefix="sfmaudit-spill-")
    try:
        os.unlink(path)
        os.ftruncate(fd, nbytes)
        _reserve(fd, nbytes, os.path.dirname(path))
        buf = mmap.mmap(fd, nbytes, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
    finally:
        os.close(fd)
    if hasattr(mmap, "MADV_RANDOM"):
        # No fault-around: a read of one row would map its 64 KiB neighbourhood, and random
        # reads over an array would hold most of it.
        buf.madvise(mmap.MADV_RANDOM)
    return np.frombuffer(buf, dtype).reshape(shape)


def _reserve(fd: int, nbytes: int, folder: str) -> None:
    """Allocate the file's blocks now: a write through the mapping into a full disk would
    kill the process (SIGBUS); this raises an OSError, which the CLI reports in one line."""
    if not hasattr(os, "posix_fallocate"):
        return
    try:
        os.posix_fallocate(fd, 0, nbytes)
    except OSError as e:
        if e.errno in (errno.EINVAL, errno.EOPNOTSUPP):  # the file system cannot: go on
            return
        raise OSError(
            e.errno,
            f"no room for {nbytes >> 20} MiB of the map's arrays ({e.strerror}); "
            "point TMPDIR at a disk with room",
            folder,
        ) from None


def _mapping(a: np.ndarray) -> mmap.mmap | None:
    """The mmap under `a`, if it is (a view of) a spilled array."""
    base = a
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):
        base = base.obj
    return base if isinstance(base, mmap.mmap) else None


def release(a: np.ndarray) -> None:
    """Drop the resident pages of spilled `a` (written data stays in the file); else no-op."""
    buf = _mapping(a)
    if buf is None or not hasattr(mmap, "MADV_DONTNEED") or a.size == 0:
        return
    start = a.__array_interface__["data"][0] - np.frombuffer(buf, np.uint8).ctypes.data
    page = mmap.PAGESIZE
    lo = start // page * page
    hi = min(len(buf), start + a.nbytes)
    buf.madvise(mmap.MADV_DONTNEED, lo, hi - lo)


def frozen(a: np.ndarray) -> np.ndarray:
    """`a`, read-only from here on (a map is frozen once read)."""
    a.flags.writeable = False
    return a


def write_at(f: BinaryIO, data: memoryview | bytes, offset: int) -> None:
    """Write `data` at `offset` of the open file `f` (pwrite where the system has it)."""
    if hasattr(os, "pwrite"):
        os.pwrite(f.fileno(), data, offset)
    else:
        f.seek(offset)
        f.write(data)


def read_into(f: BinaryIO, view: memoryview, offset: int) -> None:
    """Fill `view` from `offset` of the open file `f`; OSError if the file ends first."""
    if hasattr(os, "preadv"):
        got = os.preadv(f.fileno(), [view], offset)
    else:
        f.seek(offset)
        got = f.readinto(view)
    if got != len(view):
        raise OSError(f"short read from a scratch file at byte {offset}")
