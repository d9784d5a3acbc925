"""Writing outputs all or nothing: a reader never sees a half-written file or folder."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_path", "atomic_write", "replace_folder"]


def atomic_write(path: Path, data: bytes | str) -> Path:
    """Write `data` (text as UTF-8) to `path` through a temp file beside it, then rename."""
    path = Path(path)
    raw = data.encode("utf-8") if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(raw)
        os.replace(tmp, path)  # atomic on one file system: the old file or the new, never half
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temp path beside `path` (same suffix) for a writer that wants a file name (np.savez,
    torch.save), renamed over `path` once the writer returns; removed if it fails."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def replace_folder(new: Path, out: Path) -> None:
    """Move the finished folder `new` to `out`, replacing a folder there (same file system).

    The old folder is renamed aside first and removed only once `new` is in place, so `out`
    is at every moment either the old folder or the new one.
    """
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=".sfmaudit-old-", dir=out.parent))
        out.rename(old / out.name)
    new.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
