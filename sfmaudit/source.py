"""Resolve a MAP argument (folder, archive or http(s) URL) into local model paths.

Which format a folder holds is the map readers' call (readers.READERS, asked in order).
"""

from __future__ import annotations

import http.client
import lzma
import os
import re
import shutil
import stat
import tarfile
import tempfile
import urllib.error
import urllib.request
import zipfile
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from rich.console import Console
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TextColumn,
    TimeRemainingColumn,
    TransferSpeedColumn,
)

from sfmaudit.errors import InputError
from sfmaudit.readers import READERS

__all__ = ["Limits", "MapSource", "find_model", "find_model_dir", "open_source"]

CHUNK = 1 << 20
ARCHIVE_KINDS = ".zip, .tar, .tar.gz/.tgz, .tar.bz2 or .tar.xz"
# Decoder failures surface as any of these depending on codec and Python version.
_UNPACK_ERRORS = (
    OSError,
    EOFError,
    zlib.error,
    lzma.LZMAError,
    tarfile.TarError,
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    NotImplementedError,
    RuntimeError,
    ValueError,
)
_URL_RE = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
_DRIVE_RE = re.compile(r"^[A-Za-z]:")
# Archivers add these at the top level; they must not hide the single real top-level folder.
_JUNK_TOP = ("__MACOSX",)


@dataclass(frozen=True)
class Limits:
    """Caps that keep a hostile or huge input from exhausting disk, memory or time."""

    max_bytes: int = 4 << 30
    max_members: int = 200_000
    timeout_s: float = 60.0


@dataclass(frozen=True)
class MapSource:
    """Local paths of a resolved MAP; temporary ones live as long as the open_source context."""

    origin: str
    model_dir: Path
    model_format: str
    database: Path | None
    images_dir: Path | None
    reader: str = "colmap"  # the readers.READERS entry that found the model and loads it
    features: Path | None = None  # keypoints and descriptors elsewhere (hloc's features.h5)
    reconstruction: int = 0  # which of a file's reconstructions (OpenSfM's: 0 is the largest)

    def resolved(self) -> dict[str, str | None]:
        """Which model folder, database and photo folder the MAP resolved to, for people."""
        out = {
            "model": f"{self.model_dir} ({self.model_format})",
            "database": None if self.database is None else str(self.database),
            "images": None if self.images_dir is None else str(self.images_dir),
        }
        # Only where set: what COLMAP maps print stays as it was.
        return out | ({} if self.features is None else {"features": str(self.features)})


# ---------------------------------------------------------------- model discovery


def find_model(root: Path) -> tuple[str, Path, str]:
    """The reader that finds a model under root, the model's folder and its format."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "not a folder")
    try:
        for reader in READERS.values():
            found = reader.detect(root)
            if found is not None:
                return reader.name, *found
    except OSError as e:
        raise InputError(root, f"cannot read folder: {e.strerror or e}") from e
    raise InputError(
        root,
        "not a COLMAP model: no cameras.bin/cameras.txt, images.bin/images.txt "
        "or points3D.bin/points3D.txt found in ., sparse/ or sparse/0/ "
        "(nor an OpenSfM reconstruction.json)",
    )


def find_model_dir(root: Path) -> tuple[Path, str]:
    """Folder holding the model under root (COLMAP's: ., sparse/ or sparse/N/) and its format."""
    return find_model(root)[1:]


def _given(path: Path | str | None, want_dir: bool) -> Path | None:
    """Validate an explicitly given database file or images folder."""
    if path is None:
        return None
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or directory")
    if want_dir and not path.is_dir():
        raise InputError(path, "not a folder")
    if not want_dir and not path.is_file():
        raise InputError(path, "not a file")
    return path


def _discover(model_dir: Path, top: Path, name: str, want_dir: bool) -> Path | None:
    """`name` beside the model or in a folder above it, up to `top` (a project holds sparse/0)."""
    folder = model_dir
    while True:
        found = folder / name
        if found.is_dir() if want_dir else found.is_file():
            return found
        if folder == top or folder.parent == folder:
            return None
        folder = folder.parent


def _project_top(root: Path, model_dir: Path) -> Path:
    """How far up to look for database.db and images/: the project of a `.../sparse/N` model."""
    top = root
    # Pointing at sparse/0 or sparse/ is what COLMAP and hloc users do: look up to the project.
    for _ in range(2):
        if top.name == "sparse" or top.name.isdigit():
            top = top.parent
    return top if top in model_dir.parents or top == model_dir else root


# Where a reader's features live outside database.db, found as database.db is: OpenSfM's
# features/ folder; hloc's features.h5 beside a COLMAP model (read in place of the database's).
_FEATURES = {"opensfm": ("features", True)}


def _source_at(
    origin: str,
    root: Path,
    model: tuple[str, Path, str],
    database: Path | None,
    images: Path | None,
    top: Path | None = None,
) -> MapSource:
    """MapSource for a model found under root (reader, folder, format), discovering
    database.db and images/ near it."""
    reader, folder, fmt = model
    top = top or _project_top(root.absolute(), folder.absolute())
    model_dir = folder.absolute()
    name, is_dir = _FEATURES.get(reader, ("features.h5", False))
    # A --database given by hand is what the user wants read, not a features.h5 nearby.
    features = None if database and reader not in _FEATURES else name
    return MapSource(
        origin=origin,
        model_dir=folder,
        model_format=fmt,
        database=database or _discover(model_dir, top, "database.db", want_dir=False),
        images_dir=images or _discover(model_dir, top, "images", want_dir=True),
        reader=reader,
        features=features and _discover(model_dir, top, features, want_dir=is_dir),
    )


# ---------------------------------------------------------------- member-name safety


def _name_problem(name: str) -> str | None:
    """Why an archive member name (or link target) is unsafe to write, or None if it is safe."""
    if not name or "\x00" in name:
        return "empty or malformed name"
    if "\\" in name:
        return "backslash in name"
    if name.startswith("/"):
        return "absolute path"
    if _DRIVE_RE.match(name):
        return "drive letter in path"
    if ".." in PurePosixPath(name).parts:
        return "'..' in path"
    return None


def _parts(name: str) -> tuple[str, ...]:
    """Normalised components of a safe member name ('./a//b/' -> ('a', 'b'))."""
    return tuple(p for p in name.split("/") if p not in ("", "."))


def _refuse(origin: str, member: str, problem: str) -> InputError:
    """Error naming the archive and the offending member."""
    return InputError(origin, f"refusing unsafe archive member {member!r}: {problem}")


# ---------------------------------------------------------------- tar


def _tar_member_problem(m: tarfile.TarInfo) -> str | None:
    """Why a tar member's type is not allowed, or None."""
    if m.isreg():
        # Sparse members expand beyond their stored data; COLMAP files are never sparse.
        return "sparse file" if m.issparse() else None
    if m.isdir() or m.issym() or m.islnk():
        return None
    if m.ischr() or m.isblk():
        return "device file"
    if m.isfifo():
        return "fifo"
    return f"unsupported member type {m.type!r}"


def _symlink_problem(link: tuple[str, ...], target: str, links: set[tuple[str, ...]]) -> str | None:
    """Why a symlink target escapes the extraction folder, or None (resolved inside the archive)."""
    if target.startswith("/") or _DRIVE_RE.match(target) or "\\" in target:
        return f"link target {target!r} is absolute"
    comps = [c for c in target.split("/") if c not in ("", ".")]
    stack = list(link[:-1])
    for i, comp in enumerate(comps):
        if comp == "..":
            if not stack:
                return f"link target {target!r} points outside the archive"
            stack.pop()
            continue
        stack.append(comp)
        # Resolving further through another link could escape in ways a lexical check misses.
        if tuple(stack) in links and i < len(comps) - 1:
            return f"link target {target!r} goes through another link"
    return None


def _check_tar_links(members: list[tarfile.TarInfo], origin: str) -> None:
    """Refuse duplicates, members under links, and links that leave the extraction folder."""
    links = {_parts(m.name) for m in members if m.issym() or m.islnk()}
    seen: dict[tuple[str, ...], tarfile.TarInfo] = {}
    for m in members:
        path = _parts(m.name)
        if not path and not m.isdir():
            raise _refuse(origin, m.name, "not a folder but names the archive root")
        if any(path[:i] in links for i in range(1, len(path))):
            raise _refuse(origin, m.name, "path goes through a link")
        if path in seen and not (m.isdir() and seen[path].isdir()):
            raise _refuse(origin, m.name, "duplicate member")
        if m.issym():
            problem = _symlink_problem(path, m.linkname, links)
            if problem:
                raise _refuse(origin, m.name, problem)
        if m.islnk():
            problem = _name_problem(m.linkname)
            target = seen.get(_parts(m.linkname)) if problem is None else None
            if target is None or not target.isreg():
                raise _refuse(
                    origin,
                    m.name,
                    f"hard link to {m.linkname!r}, which is not an "
                    "earlier regular file in the archive",
                )
        seen[path] = m


def _checked_tar_members(tf: tarfile.TarFile, origin: str, limits: Limits) -> list[tarfile.TarInfo]:
    """All members of tf after safety checks; stops reading as soon as a limit is crossed."""
    members: list[tarfile.TarInfo] = []
    total = 0
    for m in tf:
        if len(members) >= limits.max_members:
            raise InputError(origin, f"archive has more than {limits.max_members} members")
        problem = _name_problem(m.name) or _tar_member_problem(m)
        if problem:
            raise _refuse(origin, m.name, problem)
        total += m.size if m.isreg() else 0
        if total > limits.max_bytes:
            raise InputError(origin, f"archive unpacks to more than {limits.max_bytes} bytes")
        members.append(m)
    _check_tar_links(members, origin)
    return members


def _unpack_tar(archive: Path, dest: Path, origin: str, limits: Limits) -> None:
    """Check every tar member, then extract with the stdlib 'data' filter as a second guard."""
    try:
        with tarfile.open(archive, "r:*") as tf:
            members = _checked_tar_members(tf, origin, limits)
            tf.extractall(dest, members=members, filter="data")
    except _UNPACK_ERRORS as e:
        raise InputError(origin, f"cannot unpack tar archive: {e}") from e


# ---------------------------------------------------------------- zip


def _zip_member_problem(info: zipfile.ZipInfo) -> str | None:
    """Why a zip entry is not allowed (links, devices, encryption), or None."""
    mode = info.external_attr >> 16
    if stat.S_ISLNK(mode):
        return "symbolic link"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device file"
    if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
        return "fifo or socket"
    if info.flag_bits & 0x1:
        return "encrypted"
    return None


def _checked_zip_members(
    infos: list[zipfile.ZipInfo], origin: str, limits: Limits
) -> list[zipfile.ZipInfo]:
    """Zip entries after name, type, duplicate, count and declared-size checks."""
    if len(infos) > limits.max_members:
        raise InputError(origin, f"archive has more than {limits.max_members} members")
    seen: dict[tuple[str, ...], bool] = {}
    for info in infos:
        problem = _name_problem(info.filename) or _zip_member_problem(info)
        path = _parts(info.filename)
        if problem is None and path in seen and not (info.is_dir() and seen[path]):
            problem = "duplicate member"
        if problem is None and not path and not info.is_dir():
            problem = "not a folder but names the archive root"
        if problem:
            raise _refuse(origin, info.filename, problem)
        seen[path] = info.is_dir()
    if sum(i.file_size for i in infos) > limits.max_bytes:
        raise InputError(origin, f"archive unpacks to more than {limits.max_bytes} bytes")
    return infos


def _write_zip_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, dest: Path, origin: str) -> None:
    """Write one checked entry, never following links and never beyond its declared size."""
    target = dest.joinpath(*_parts(info.filename))
    if info.is_dir():
        target.mkdir(parents=True, exist_ok=True)
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
    written = 0
    with os.fdopen(fd, "wb") as out, zf.open(info) as src:
        while chunk := src.read(CHUNK):
            written += len(chunk)
            # The declared size was checked against the limit; a member must not outgrow it.
            if written > info.file_size:
                raise _refuse(
                    origin,
                    info.filename,
                    f"decompresses to more than its declared {info.file_size} bytes",
                )
            out.write(chunk)


def _unpack_zip(archive: Path, dest: Path, origin: str, limits: Limits) -> None:
    """Check every zip entry up front, then write them one by one."""
    try:
        with zipfile.ZipFile(archive) as zf:
            infos = _checked_zip_members(zf.infolist(), origin, limits)
            for info in infos:
                try:
                    _write_zip_member(zf, info, dest, origin)
                except _UNPACK_ERRORS as e:
                    raise InputError(origin, f"cannot unpack member {info.filename!r}: {e}") from e
    except _UNPACK_ERRORS as e:
        raise InputError(origin, f"cannot unpack zip archive: {e}") from e


# ---------------------------------------------------------------- archives


def _archive_kind(path: Path, origin: str) -> str:
    """'zip' or 'tar', judged by content rather than extension."""
    try:
        with path.open("rb") as f:
            head = f.read(4)
        # A tar may end with an embedded zip, so trust is_zipfile first only for a zip header.
        if head.startswith(b"PK") and zipfile.is_zipfile(path):
            return "zip"
        if tarfile.is_tarfile(path):
            return "tar"
        if zipfile.is_zipfile(path):
            return "zip"
    except OSError as e:
        raise InputError(origin, f"cannot read: {e.strerror or e}") from e
    raise InputError(origin, f"not a folder or a supported archive ({ARCHIVE_KINDS})")


def _top_folder(dest: Path) -> Path | None:
    """The single top-level folder of an unpacked archive, if that is all it holds."""
    entries = [e for e in dest.iterdir() if e.name not in _JUNK_TOP and not e.name.startswith(".")]
    if len(entries) == 1 and entries[0].is_dir() and not entries[0].is_symlink():
        return entries[0]
    return None


def _relabel(err: InputError, dest: Path, origin: str) -> InputError:
    """Re-point an error about an unpacked path at the archive the user named."""
    try:
        rel = Path(err.path).relative_to(dest).as_posix()
    except ValueError:
        return err
    if rel == ".":
        return InputError(origin, err.problem)
    return InputError(origin, f"{rel} (in archive): {err.problem}")


def _model_in_archive(dest: Path, origin: str) -> tuple[Path, tuple[str, Path, str]]:
    """Archive root and model found at the unpacked root or in its single top-level folder."""
    try:
        return dest, find_model(dest)
    except InputError as first:
        top = _top_folder(dest)
        # A partial model at the root is reported as is; only "no model at all" looks deeper.
        if top is None or Path(first.path) != dest:
            raise _relabel(first, dest, origin) from None
        try:
            return top, find_model(top)
        except InputError as e:
            raise _relabel(first if Path(e.path) == top else e, dest, origin) from None


def _from_archive(
    origin: str,
    archive: Path,
    dest: Path,
    limits: Limits,
    database: Path | None,
    images: Path | None,
) -> MapSource:
    """Unpack archive into dest (a fresh folder) and locate the model in it."""
    kind = _archive_kind(archive, origin)
    dest.mkdir()
    (_unpack_zip if kind == "zip" else _unpack_tar)(archive, dest, origin, limits)
    root, model = _model_in_archive(dest, origin)
    # Inside an archive, never look above the folder it unpacked into.
    return _source_at(origin, root, model, database, images, top=root.absolute())


# ---------------------------------------------------------------- download


@contextmanager
def _progress_bar(enabled: bool, total: int | None, label: str) -> Iterator[Callable[[int], None]]:
    """Transient download bar on stderr; yields a function that advances it by n bytes."""
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        DownloadColumn(),
        TransferSpeedColumn(),
        TimeRemainingColumn(),
    )
    console = Console(stderr=True)
    # Off a terminal a live bar only adds blank lines to logs, so it stays off there.
    off = not (enabled and console.is_terminal)
    with Progress(*columns, console=console, transient=True, disable=off) as bar:
        task = bar.add_task(label, total=total)
        yield lambda n: bar.advance(task, n)


def _content_length(resp: http.client.HTTPResponse) -> int | None:
    """Declared body size, or None when absent or malformed."""
    value = resp.headers.get("Content-Length")
    return int(value) if value and value.strip().isdigit() else None


def _stream(
    resp: http.client.HTTPResponse, out: BinaryIO, url: str, limits: Limits, progress: bool
) -> None:
    """Copy the response body to out in chunks, enforcing the size cap and completeness."""
    total = _content_length(resp)
    if total is not None and total > limits.max_bytes:
        raise InputError(url, f"download is {total} bytes, over the {limits.max_bytes} byte limit")
    got = 0
    with _progress_bar(progress, total, "downloading") as advance:
        while True:
            try:
                chunk = resp.read(CHUNK)
            except http.client.IncompleteRead as e:
                got += len(e.partial)
                break
            if not chunk:
                break
            got += len(chunk)
            if got > limits.max_bytes:
                raise InputError(url, f"download exceeds the {limits.max_bytes} byte limit")
            out.write(chunk)
            advance(len(chunk))
    if total is not None and got < total:
        raise InputError(url, f"download truncated: got {got} of {total} bytes")


def _download(url: str, dest: Path, limits: Limits, progress: bool) -> None:
    """Fetch url into dest; every network failure becomes an InputError naming the URL."""
    request = urllib.request.Request(url, headers={"User-Agent": "sfmaudit"})
    try:
        with (
            urllib.request.urlopen(request, timeout=limits.timeout_s) as resp,
            dest.open("xb") as out,
        ):
            _stream(resp, out, url, limits, progress)
    except urllib.error.HTTPError as e:
        raise InputError(url, f"download failed: HTTP {e.code} {e.reason}") from e
    except urllib.error.URLError as e:
        raise InputError(url, f"download failed: {e.reason}") from e
    except TimeoutError as e:
        raise InputError(url, f"download timed out after {limits.timeout_s:g} s") from e
    except (OSError, http.client.HTTPException, ValueError) as e:
        raise InputError(url, f"download failed: {e}") from e


# ---------------------------------------------------------------- entry point


@contextmanager
def _scratch() -> Iterator[Path]:
    """Private temp folder, removed on exit even after an error."""
    path = Path(tempfile.mkdtemp(prefix="sfmaudit-"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _is_file(path: Path) -> bool:
    """Whether path is an existing regular file; raise InputError if it does not exist."""
    try:
        if not path.exists():
            raise InputError(path, "no such file or directory")
        return path.is_file()
    except OSError as e:
        raise InputError(path, f"cannot access: {e.strerror or e}") from e


@contextmanager
def open_source(
    spec: str | Path,
    database: Path | None = None,
    images: Path | None = None,
    *,
    limits: Limits = Limits(),
    progress: bool = True,
    reconstruction: int = 0,
) -> Iterator[MapSource]:
    """Resolve a MAP (folder, archive or http(s) URL); temp files are removed on exit.

    `reconstruction`: which of a file's reconstructions to read (0: the largest).
    """
    if reconstruction:
        with open_source(spec, database, images, limits=limits, progress=progress) as found:
            yield replace(found, reconstruction=reconstruction)
        return
    origin = str(spec)
    database = _given(database, want_dir=False)
    images = _given(images, want_dir=True)
    if isinstance(spec, str) and _URL_RE.match(spec):
        if not spec.lower().startswith(("http://", "https://")):
            raise InputError(spec, "unsupported URL scheme (use http:// or https://)")
        with _scratch() as tmp:
            _download(spec, tmp / "download", limits, progress)
            yield _from_archive(
                origin, tmp / "download", tmp / "unpacked", limits, database, images
            )
        return
    path = Path(spec)
    if not _is_file(path):
        if not path.is_dir():
            raise InputError(path, f"not a folder or a supported archive ({ARCHIVE_KINDS})")
        root = path
        yield _source_at(origin, root, find_model(root), database, images)
        return
    with _scratch() as tmp:
        yield _from_archive(origin, path, tmp / "unpacked", limits, database, images)
