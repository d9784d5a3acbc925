"""COLMAP model files, parsed strictly into NumPy arrays before anything else sees them.

pycolmap's readers trust the counts in a file: a truncated cameras.bin reads as a 1x1 camera, a
name cut short makes images.bin allocate without bound. These readers check every count against
the bytes left, every name terminator and trailing bytes, and name the file and the record.
Iterating pycolmap's objects costs ~15 s per million points, so points3D and the observations in
images are parsed straight into arrays; pycolmap only builds the Camera objects.
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import pycolmap

from .errors import InputError
from .spill import chunks, frozen, release, spilled

_POINT_HEAD = 51  # uint64 id, 3 double xyz, 3 uint8 rgb, double error, uint64 track length
_U64 = struct.Struct("<Q")
_CAMERA_HEAD = struct.Struct("<IiQQ")  # camera_id, model_id, width, height
_IMAGE_HEAD = 64  # uint32 image_id, 4 double quaternion, 3 double translation, uint32 camera_id
_IMAGE_MIN = _IMAGE_HEAD + 1 + 8  # a record with an empty name and no points2D
_POINT2D = 24  # double x, double y, int64 point3D_id
_CHUNK_BYTES = 4 << 20  # streaming readers hold about this much of a file at a time
MODEL_FILES = ("cameras", "images", "points3D")


def _model_params() -> dict[int, tuple[pycolmap.CameraModelId, int]]:
    """COLMAP camera model id -> (model, number of parameters), from pycolmap itself."""
    out = {}
    for model in pycolmap.CameraModelId.__members__.values():
        if model != pycolmap.CameraModelId.INVALID:
            cam = pycolmap.Camera.create_from_model_id(1, model, 1.0, 1, 1)
            out[int(model)] = (model, len(cam.params))
    return out


_MODELS = _model_params()
_MODEL_BY_NAME = {model.name: model_id for model_id, (model, _) in _MODELS.items()}


@dataclass(frozen=True)
class PointArrays:
    """points3D as arrays; the track in CSR form (element range of point i: offsets[i:i+2])."""

    point3D_ids: np.ndarray  # (N,) int64
    xyz: np.ndarray  # (N, 3) float64
    rgb: np.ndarray  # (N, 3) uint8
    error: np.ndarray  # (N,) float64
    track_offsets: np.ndarray  # (N + 1,) int64
    track_image_ids: np.ndarray  # (E,) int64
    track_point2D_idxs: np.ndarray  # (E,) int64


class _PointSink:
    """Spilled arrays for `n` points and up to `e_max` track elements, filled in order, batch
    by batch, each batch's pages released once written (the binary and the text reader)."""

    def __init__(self, n: int, e_max: int):
        self.n, self.e_max, self.i, self.e = n, e_max, 0, 0
        self.ids, self.xyz = spilled(n, np.int64), spilled((n, 3), np.float64)
        self.rgb, self.error = spilled((n, 3), np.uint8), spilled(n, np.float64)
        self.offsets = spilled(n + 1, np.int64)
        self.image_ids, self.point2D_idxs = spilled(e_max, np.int64), spilled(e_max, np.int64)

    def fits(self, k: int, m: int) -> bool:
        """Whether k more points with m more track elements fit."""
        return self.i + k <= self.n and self.e + m <= self.e_max

    def put(self, ids, xyz, rgb, error, lengths: np.ndarray, elements: np.ndarray) -> None:
        """The next k points (lengths: their track lengths) and their (m, 2) track elements."""
        i, e, k, m = self.i, self.e, len(lengths), len(elements)
        self.ids[i : i + k], self.xyz[i : i + k] = ids, xyz
        self.rgb[i : i + k], self.error[i : i + k] = rgb, error
        np.cumsum(lengths, out=self.offsets[i + 1 : i + k + 1])
        self.offsets[i + 1 : i + k + 1] += e
        self.image_ids[e : e + m], self.point2D_idxs[e : e + m] = elements[:, 0], elements[:, 1]
        for a in (self.ids, self.xyz, self.rgb, self.error, self.offsets):
            release(a[i : i + k + 1])
        for a in (self.image_ids, self.point2D_idxs):
            release(a[e : e + m])
        self.i, self.e = i + k, e + m

    def arrays(self) -> PointArrays:
        """The points put so far, read-only."""
        return PointArrays(
            point3D_ids=frozen(self.ids),
            xyz=frozen(self.xyz),
            rgb=frozen(self.rgb),
            error=frozen(self.error),
            track_offsets=frozen(self.offsets),
            track_image_ids=frozen(self.image_ids[: self.e]),
            track_point2D_idxs=frozen(self.point2D_idxs[: self.e]),
        )


def _keypoint_arrays(counts: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets (CSR) of images with `counts` points2D, and spilled xy and point3D_id arrays."""
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(np.asarray(counts, np.int64), out=offsets[1:])
    return offsets, spilled((int(offsets[-1]), 2), np.float32), spilled(int(offsets[-1]), np.int64)


def _put_keypoints(xy: np.ndarray, ids: np.ndarray, lo: int, hi: int, rows_xy, rows_ids) -> None:
    """One image's points2D into rows lo:hi, their pages released once written."""
    xy[lo:hi], ids[lo:hi] = rows_xy, rows_ids
    release(xy[lo:hi])
    release(ids[lo:hi])


@dataclass(frozen=True)
class ImageArrays:
    """images as arrays; observations in CSR form (points2D of image k: offsets[k:k+2])."""

    image_ids: np.ndarray  # (M,) int64
    camera_ids: np.ndarray  # (M,) int64
    quaternions: np.ndarray  # (M, 4) float64, w x y z as stored (not normalised)
    translations: np.ndarray  # (M, 3) float64
    names: list[bytes]  # as stored: neither decoded nor checked
    points2D_offsets: np.ndarray  # (M + 1,) int64
    points2D_xy: np.ndarray  # (P, 2) float32, keypoint positions in pixels
    points2D_point3D_ids: np.ndarray  # (P,) int64, -1 where the keypoint has no 3D point

    def __len__(self) -> int:
        """Number of images."""
        return len(self.image_ids)


@dataclass(frozen=True)
class ColmapModel:
    """Cameras and images of one model, read and cross-checked; points3D is read on its own."""

    model_dir: Path
    fmt: str  # "bin" or "txt"
    cameras: dict[int, pycolmap.Camera]
    images: ImageArrays

    def path(self, name: str) -> Path:
        """The file of `name` ("cameras", "images", "points3D") in this model."""
        return self.model_dir / f"{name}.{self.fmt}"


def _open(path: Path) -> BinaryIO:
    """`path` opened for binary reading, an OSError as an InputError."""
    try:
        return open(path, "rb")
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror or e})") from None


def _read(path: Path) -> bytes:
    """The bytes of `path`, an OSError as an InputError."""
    with _open(path) as f:
        return f.read()


def _count(data: bytes, path: Path, what: str, min_record: int, size: int | None = None) -> int:
    """The record count at the head of a binary file (of `size` bytes, default all of `data`),
    refused when the file cannot hold it."""
    if len(data) < 8:
        raise InputError(path, f"truncated: no {what} count")
    (n,) = _U64.unpack_from(data, 0)
    room = ((len(data) if size is None else size) - 8) // min_record
    if n > room:
        raise InputError(path, f"truncated or corrupt: header says {n} {what}s, room for {room}")
    return n


def _end(path: Path, off: int, size: int, what: str) -> None:
    """Refuse bytes left after the last record."""
    if off != size:
        raise InputError(path, f"{size - off} trailing bytes after the last {what}")


def _walk_points(
    data: bytes, base: int, size: int, path: Path, i: int, n: int
) -> tuple[list[int], int]:
    """Track lengths of the whole point records in `data` (at file offset `base`) from point
    `i`, and the bytes they fill; the record left over is checked against the file's `size`."""
    lengths: list[int] = []
    off, have, head = 0, len(data), _POINT_HEAD
    unpack, append = _U64.unpack_from, lengths.append
    while i < n and off + head <= have:  # the hot loop: records are variable, it is sequential
        length = unpack(data, off + 43)[0]
        end = off + head + 8 * length
        if end > have:
            break
        append(length)
        off = end
        i += 1
    if i < n:  # `data` holds no further whole record: is the file too short for it?
        if base + off + head > size:
            raise InputError(path, f"truncated in point {i + 1} of {n}")
        if off + head <= have and unpack(data, off + 43)[0] > (size - base - off - head) // 8:
            raise InputError(path, f"truncated in the track of point {i + 1} of {n}")
    return lengths, off


def _parse_points(data: bytes, used: int, lengths: np.ndarray) -> tuple[np.ndarray, ...]:
    """Heads (k, 51) and track elements (E, 2) of the k records filling data[:used]."""
    buf = np.frombuffer(data, np.uint8, used)
    k = len(lengths)
    # A byte mask, not index arrays: an int64 index per byte would cost 8x the bytes in memory.
    runs = np.empty(2 * k, np.int64)
    runs[0::2], runs[1::2] = _POINT_HEAD, 8 * lengths
    in_head = np.repeat(np.arange(2 * k) % 2 == 0, runs)
    head = buf[in_head].reshape(k, _POINT_HEAD)
    elements = buf[~in_head].view("<u4").reshape(-1, 2)
    return head, elements


def read_points3D_bin(path: Path) -> PointArrays:
    """Parse points3D.bin chunk by chunk into spilled arrays, raising InputError on truncation
    or trailing bytes; memory beyond the arrays is one chunk, whatever the map's size."""
    with _open(path) as f:
        size = os.fstat(f.fileno()).st_size
        n = _count(f.read(8), path, "point", _POINT_HEAD, size)
        sink = _PointSink(n, (size - 8 - _POINT_HEAD * n) // 8)
        base, data = 8, b""
        while sink.i < n:
            lengths, used = _walk_points(data, base, size, path, sink.i, n)
            if not lengths:  # the next record is longer than what is buffered: read on
                need = _POINT_HEAD + 8 * _next_length(data)
                data += f.read(max(_CHUNK_BYTES, need - len(data)))
                continue
            lens = np.asarray(lengths, np.int64)
            head, elements = _parse_points(data, used, lens)
            k = len(lens)
            sink.put(
                head[:, 0:8].copy().view("<u8").ravel(),
                head[:, 8:32].copy().view("<f8").reshape(k, 3),
                head[:, 32:35],
                head[:, 35:43].copy().view("<f8").ravel(),
                lens,
                elements,
            )
            base, data = base + used, data[used:]
            if sink.i < n and len(data) < _CHUNK_BYTES:
                data += f.read(_CHUNK_BYTES)
        _end(path, base, size, "point")
    return sink.arrays()


def _next_length(data: bytes) -> int:
    """Track length of the record at the start of `data` (0 if its head is not all there)."""
    return _U64.unpack_from(data, 43)[0] if len(data) >= _POINT_HEAD else 0


_INT64 = 1 << 63
_CHANGED = "changed while it was being read"  # between a text reader's two passes
_TEXT_BATCH = 1 << 15  # points3D.txt lines parsed at once


def _point_fields(parts: list[bytes]) -> tuple[int, list[float], list[int], float, list[int]]:
    """id, xyz, rgb, error and flattened track (image_id, point2D_idx pairs) of one line."""
    if len(parts) < 8 or (len(parts) - 8) % 2:
        raise ValueError("wrong number of fields")
    ints = [int(parts[0]), *(int(v) for v in parts[4:7]), *(int(v) for v in parts[8:])]
    if any(not -_INT64 <= v < _INT64 for v in ints):
        raise ValueError("an integer field out of range")
    xyz = [float(v) for v in parts[1:4]]
    return ints[0], xyz, ints[1:4], float(parts[7]), ints[4:]


def _point_lines(path: Path, batch: list[tuple[int, bytes]]) -> tuple[np.ndarray, ...]:
    """ids, xyz, rgb, error, track lengths and (E, 2) track elements of a batch of lines."""
    parts = [line.split() for _, line in batch]
    lengths = np.fromiter(map(len, parts), np.int64, len(parts))
    try:  # NumPy converts a batch at once; a failure is found and named line by line
        if (lengths < 8).any() or ((lengths - 8) % 2).any():
            raise ValueError
        tokens = np.array([t for p in parts for t in p])
        runs = np.empty(2 * len(parts), np.int64)
        runs[0::2], runs[1::2] = 8, lengths - 8
        in_head = np.repeat(np.arange(len(runs)) % 2 == 0, runs)
        head, track = tokens[in_head].reshape(-1, 8), tokens[~in_head].reshape(-1, 2)
        ids, rgb = head[:, 0].astype(np.int64), head[:, 4:7].astype(np.int64)
        xyz, error = head[:, 1:4].astype(np.float64), head[:, 7].astype(np.float64)
        track = track.astype(np.int64)
    except (ValueError, OverflowError):
        fields = []
        for (lineno, _), p in zip(batch, parts, strict=True):
            try:
                fields.append(_point_fields(p))
            except (ValueError, OverflowError) as e:
                raise InputError(path, f"line {lineno}: {e}") from None
        ids = np.array([f[0] for f in fields], np.int64)
        xyz = np.array([f[1] for f in fields], np.float64).reshape(-1, 3)
        rgb = np.array([f[2] for f in fields], np.int64).reshape(-1, 3)
        error = np.array([f[3] for f in fields], np.float64)
        track = np.array([v for f in fields for v in f[4]], np.int64).reshape(-1, 2)
    return ids, xyz, rgb, error, (lengths - 8) // 2, track


def _batches(path: Path) -> Iterator[list[tuple[int, bytes]]]:
    """The record lines of a text file, _TEXT_BATCH at a time."""
    batch: list[tuple[int, bytes]] = []
    for record in _records(_text_lines(path)):
        batch.append(record)
        if len(batch) == _TEXT_BATCH:
            yield batch
            batch = []
    if batch:
        yield batch


def read_points3D_txt(path: Path) -> PointArrays:
    """Parse points3D.txt, raising InputError naming the bad line.

    Two passes: the points and track elements are counted, then parsed a batch of lines at
    a time into spilled arrays, so memory beyond the arrays is one batch.
    """
    n = e_max = 0
    for lineno, line in _records(_text_lines(path)):
        fields = len(line.split())
        if fields < 8 or (fields - 8) % 2:
            raise InputError(path, f"line {lineno}: wrong number of fields")
        n, e_max = n + 1, e_max + (fields - 8) // 2
    sink = _PointSink(n, e_max)
    for batch in _batches(path):
        ids, xyz, rgb, error, lengths, elements = _point_lines(path, batch)
        if not sink.fits(len(lengths), len(elements)):
            raise InputError(path, _CHANGED)
        sink.put(ids, xyz, np.clip(rgb, 0, 255), error, lengths, elements)
    if (sink.i, sink.e) != (n, e_max):
        raise InputError(path, _CHANGED)
    return sink.arrays()


def read_points3D(model_dir: Path, fmt: str) -> PointArrays:
    """Points of the model in `model_dir`, validated: finite coordinates, unique ids."""
    path = model_dir / f"points3D.{fmt}"
    try:
        points = read_points3D_bin(path) if fmt == "bin" else read_points3D_txt(path)
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror})") from None
    bad, first, increasing, last = 0, None, True, None
    for part in chunks(len(points.point3D_ids)):
        ids, xyz = points.point3D_ids[part], points.xyz[part]
        wrong = ~np.isfinite(xyz).all(axis=1)
        if wrong.any():
            bad += int(wrong.sum())
            first = ids[wrong][0] if first is None else first
        # COLMAP writes ids in increasing order: then no sort is needed to rule out duplicates.
        steps = np.diff(ids, prepend=ids[:1] - 1 if last is None else last)
        increasing = increasing and bool((steps > 0).all())
        last = ids[-1:]
        release(ids)
        release(xyz)
    if bad:
        raise InputError(
            path, f"{bad} points have non-finite coordinates (first: point3D_id {first})"
        )
    if not increasing and len(np.unique(points.point3D_ids)) != len(points.point3D_ids):
        raise InputError(path, "duplicate point3D_id")
    return points


def _camera(path: Path, where: str, cameras: dict, head: tuple, params: np.ndarray) -> None:
    """Add one parsed camera to `cameras`, refusing a duplicate id."""
    camera_id, model_id, width, height = head
    if camera_id in cameras:
        raise InputError(path, f"{where}: duplicate camera_id {camera_id}")
    model = _MODELS[model_id][0]
    cameras[camera_id] = pycolmap.Camera(
        camera_id=camera_id, model=model, width=width, height=height, params=params
    )


def read_cameras_bin(path: Path) -> dict[int, pycolmap.Camera]:
    """Parse cameras.bin: every record checked against the bytes left, before it is read."""
    data = _read(path)
    n = _count(data, path, "camera", _CAMERA_HEAD.size)
    cameras: dict[int, pycolmap.Camera] = {}
    off, size = 8, len(data)
    for i in range(n):
        where = f"camera {i + 1} of {n}"
        if off + _CAMERA_HEAD.size > size:
            raise InputError(path, f"truncated in {where}")
        head = _CAMERA_HEAD.unpack_from(data, off)
        if head[1] not in _MODELS:
            raise InputError(path, f"{where}: unknown camera model id {head[1]}")
        num_params = _MODELS[head[1]][1]
        off += _CAMERA_HEAD.size
        if off + 8 * num_params > size:
            raise InputError(path, f"truncated in {where} (parameters)")
        params = np.frombuffer(data, "<f8", num_params, off).astype(np.float64)
        _camera(path, where, cameras, head, params)
        off += 8 * num_params
    _end(path, off, size, "camera")
    return cameras


def _walk_images(
    f: BinaryIO, path: Path, n: int, size: int
) -> tuple[list[bytes], list[bytes], list[int], list[int]]:
    """Heads, names, points2D file offsets and counts of the n images in images.bin (open as
    `f`, of `size` bytes), seeking past the points2D."""
    heads, names, at, counts = [], [], [], []
    off = 8
    for i in range(n):  # names have variable length: only this walk is sequential
        where = f"image {i + 1} of {n}"
        if off + _IMAGE_HEAD > size:
            raise InputError(path, f"truncated in {where} (pose)")
        f.seek(off)
        record = f.read(_IMAGE_HEAD + 256)
        end = record.find(b"\0", _IMAGE_HEAD)
        while end < 0:  # a long name: read on
            more = f.read(1 << 16)
            if not more:
                break
            record += more
            end = record.find(b"\0", len(record) - len(more))
        if end < 0:
            raise InputError(path, f"truncated in {where} (name: no terminator)")
        end += off
        if end + 9 > size:
            raise InputError(path, f"truncated in {where} (points2D count)")
        f.seek(end + 1)
        (count,) = _U64.unpack(f.read(8))
        if count > (size - end - 9) // _POINT2D:
            raise InputError(path, f"truncated in {where} (points2D: {count} declared)")
        heads.append(record[:_IMAGE_HEAD])
        names.append(record[_IMAGE_HEAD : end - off])
        at.append(end + 9)
        counts.append(count)
        off = end + 9 + _POINT2D * count
    _end(path, off, size, "image")
    return heads, names, at, counts


def read_images_bin(path: Path) -> ImageArrays:
    """Parse images.bin: counts, name terminators and size checked before anything is read;
    keypoints go image by image into spilled arrays."""
    with _open(path) as f:
        size = os.fstat(f.fileno()).st_size
        n = _count(f.read(8), path, "image", _IMAGE_MIN, size)
        heads, names, at, counts = _walk_images(f, path, n, size)
        offsets, xy, point3D_ids = _keypoint_arrays(counts)
        for k, (start, count) in enumerate(zip(at, counts, strict=True)):
            f.seek(start)
            rows = np.frombuffer(f.read(_POINT2D * count), "<f8").reshape(count, 3)
            lo, hi = offsets[k], offsets[k + 1]
            _put_keypoints(xy, point3D_ids, lo, hi, rows[:, :2], rows.view("<i8")[:, 2])
    head = np.frombuffer(b"".join(heads), np.uint8).reshape(n, _IMAGE_HEAD)
    poses = head[:, 4:60].copy().view("<f8")
    return ImageArrays(
        image_ids=head[:, 0:4].copy().view("<u4").ravel().astype(np.int64),
        camera_ids=head[:, 60:64].copy().view("<u4").ravel().astype(np.int64),
        quaternions=poses[:, :4],
        translations=poses[:, 4:],
        names=names,
        points2D_offsets=offsets,
        points2D_xy=frozen(xy),
        points2D_point3D_ids=frozen(point3D_ids),
    )


def _text_lines(path: Path) -> Iterator[tuple[int, bytes]]:
    """(line number, line) of a text model file, streamed and undecoded: names need not be
    UTF-8, and a map's file is never held whole."""
    with _open(path) as f:
        try:
            for lineno, line in enumerate(f, 1):
                yield lineno, line.rstrip(b"\r\n")
        except OSError as e:
            raise InputError(path, f"cannot read ({e.strerror or e})") from None


def _records(lines: Iterator[tuple[int, bytes]]) -> Iterator[tuple[int, bytes]]:
    """The lines that hold records: neither blank nor comments."""
    return ((n, line) for n, line in lines if line.strip() and not line.startswith(b"#"))


def _declared(path: Path, what: str) -> int | None:
    """The count COLMAP writes in its header comment ('# Number of cameras: 3'), if any."""
    pattern = re.compile(rb"#\s*Number of " + what.encode() + rb"s:\s*(\d+)")
    for _, line in _text_lines(path):
        if not line.startswith(b"#"):
            return None
        found = pattern.match(line)
        if found:
            return int(found.group(1))
    return None


def _check_declared(path: Path, found: int, what: str) -> None:
    """A text file holding other than the records its header comment announces was cut."""
    declared = _declared(path, what)
    if declared is not None and declared != found:
        raise InputError(path, f"truncated: the header says {declared} {what}s, found {found}")


def _uint(token: bytes, what: str, bits: int = 32) -> int:
    """A non-negative integer field that fits COLMAP's type."""
    value = int(token)
    if not 0 <= value < 1 << bits:
        raise ValueError(f"{what} {value} out of range")
    return value


def _camera_fields(parts: list[bytes]) -> tuple[tuple, np.ndarray]:
    """(camera_id, model_id, width, height) and the parameters of one cameras.txt line."""
    if len(parts) < 4:
        raise ValueError("want CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
    model = parts[1].decode("ascii", "replace")
    model_id = _MODEL_BY_NAME.get(model, int(model) if model.isdigit() else -1)
    if model_id not in _MODELS:
        raise ValueError(f"unknown camera model {model[:40]!r}")
    width, height = _uint(parts[2], "width", 64), _uint(parts[3], "height", 64)
    params = np.array([float(v) for v in parts[4:]], np.float64)
    if len(params) != _MODELS[model_id][1]:
        raise ValueError(f"{model} takes {_MODELS[model_id][1]} parameters, got {len(params)}")
    return (_uint(parts[0], "camera_id"), model_id, width, height), params


def read_cameras_txt(path: Path) -> dict[int, pycolmap.Camera]:
    """Parse cameras.txt, raising InputError naming the bad line."""
    cameras: dict[int, pycolmap.Camera] = {}
    for lineno, line in _records(_text_lines(path)):
        try:
            head, params = _camera_fields(line.split())
        except (ValueError, OverflowError) as e:
            raise InputError(path, f"line {lineno}: {e}") from None
        _camera(path, f"line {lineno}", cameras, head, params)
    _check_declared(path, len(cameras), "camera")
    return cameras


def _image_fields(line: bytes) -> tuple[tuple[int, int], list[float], bytes]:
    """(image_id, camera_id), qw qx qy qz tx ty tz and the name of one images.txt pose line."""
    parts = line.split(maxsplit=9)
    if len(parts) < 10:
        raise ValueError("want IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
    pose = [float(v) for v in parts[1:8]]
    ids = (_uint(parts[0], "image_id"), _uint(parts[8], "camera_id"))
    return ids, pose, parts[9].rstrip()


def _points2D_fields(line: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) positions and (K,) point3D_ids of one images.txt POINTS2D line."""
    values = np.array(line.split(), dtype=np.bytes_)
    if len(values) % 3:
        raise ValueError(f"POINTS2D holds {len(values)} values, not (X, Y, POINT3D_ID) triples")
    values = values.reshape(-1, 3)
    return values[:, :2].astype(np.float64).astype(np.float32), values[:, 2].astype(np.int64)


def _image_records(path: Path) -> Iterator[tuple]:
    """(pose line number, pose line, points line number, points line) of each image."""
    pending = None
    for lineno, line in _text_lines(path):
        if pending is not None:  # the POINTS2D line follows, even when it is empty
            yield *pending, lineno, line
            pending = None
        elif line.strip() and not line.startswith(b"#"):
            pending = (lineno, line)
    if pending is not None:
        raise InputError(path, f"line {pending[0]}: truncated: the image has no POINTS2D line")


def read_images_txt(path: Path) -> ImageArrays:
    """Parse images.txt (two lines per image), raising InputError naming the bad line.

    Two passes: poses and keypoint counts, then the keypoints into spilled arrays, so memory
    beyond the arrays is one image's line whatever the file's size.
    """
    ids, poses, names, counts = [], [], [], []
    for lineno, line, points_lineno, points_line in _image_records(path):
        try:
            image_ids, pose, name = _image_fields(line)
        except (ValueError, OverflowError) as e:
            raise InputError(path, f"line {lineno}: {e}") from None
        values = len(points_line.split())
        if values % 3:
            raise InputError(
                path,
                f"line {points_lineno}: POINTS2D holds {values} values, not (X, Y, POINT3D_ID) "
                "triples",
            )
        ids.append(image_ids)
        poses.append(pose)
        names.append(name)
        counts.append(values // 3)
    _check_declared(path, len(ids), "image")
    offsets, xy, point3D_ids = _keypoint_arrays(counts)
    k = 0
    for _, _, points_lineno, points_line in _image_records(path):
        try:
            positions, pids = _points2D_fields(points_line)
        except (ValueError, OverflowError) as e:
            raise InputError(path, f"line {points_lineno}: {e}") from None
        if k == len(ids) or len(pids) != counts[k]:
            raise InputError(path, _CHANGED)
        _put_keypoints(xy, point3D_ids, offsets[k], offsets[k + 1], positions, pids)
        k += 1
    if k != len(ids):
        raise InputError(path, _CHANGED)
    pose_array = np.asarray(poses, np.float64).reshape(-1, 7)
    id_array = np.asarray(ids, np.int64).reshape(-1, 2)
    return ImageArrays(
        image_ids=id_array[:, 0],
        camera_ids=id_array[:, 1],
        quaternions=pose_array[:, :4],
        translations=pose_array[:, 4:],
        names=names,
        points2D_offsets=offsets,
        points2D_xy=frozen(xy),
        points2D_point3D_ids=frozen(point3D_ids),
    )


def _check_images(path: Path, images: ImageArrays, cameras: dict[int, pycolmap.Camera]) -> None:
    """Unique image ids, each image's camera present."""
    ids, first = np.unique(images.image_ids, return_index=True)
    if len(ids) != len(images):
        dup = np.setdiff1d(np.arange(len(images)), first)[0]
        raise InputError(path, f"duplicate image_id {images.image_ids[dup]} (image {dup + 1})")
    missing = ~np.isin(images.camera_ids, np.fromiter(cameras, np.int64, len(cameras)))
    if missing.any():
        k = int(np.flatnonzero(missing)[0])
        raise InputError(
            path,
            f"image {k + 1} of {len(images)} (image_id {images.image_ids[k]}) refers to "
            f"camera_id {images.camera_ids[k]}, absent from cameras.{path.suffix[1:]}",
        )


def _keypoint_counts(images: ImageArrays, image_ids: np.ndarray) -> np.ndarray:
    """Number of points2D of each image in `image_ids`; -1 for an id that is not an image."""
    counts = np.diff(images.points2D_offsets)
    if len(images) == 0:
        return np.full(len(image_ids), -1, np.int64)
    top = int(images.image_ids.max())
    if top < 4 * len(images) + 1024:  # ids are nearly dense (as COLMAP writes them): a table
        table = np.full(top + 2, -1, np.int64)
        table[images.image_ids] = counts
        return table[np.clip(image_ids, -1, top + 1)]
    order = np.argsort(images.image_ids)
    pos = np.minimum(np.searchsorted(images.image_ids[order], image_ids), len(order) - 1)
    return np.where(images.image_ids[order][pos] == image_ids, counts[order][pos], -1)


def check_tracks(path: Path, points: PointArrays, images: ImageArrays) -> None:
    """Every track element must name an image of the model and one of that image's keypoints."""
    for part in chunks(len(points.track_image_ids)):
        image_ids, idxs = points.track_image_ids[part], points.track_point2D_idxs[part]
        counts = _keypoint_counts(images, image_ids)
        unknown = counts < 0
        if unknown.any():
            image_id = image_ids[unknown][0]
            raise InputError(path, f"a track refers to image_id {image_id}, absent from the images")
        beyond = idxs >= counts
        if beyond.any():
            e = int(np.flatnonzero(beyond)[0])
            raise InputError(
                path,
                f"a track refers to keypoint {idxs[e]} of image_id {image_ids[e]}, which has "
                f"{counts[e]}",
            )
        release(image_ids)
        release(idxs)


def check_present(model_dir: Path, fmt: str) -> None:
    """All three model files must be there."""
    for name in MODEL_FILES:
        if not (model_dir / f"{name}.{fmt}").is_file():
            raise InputError(model_dir / f"{name}.{fmt}", "missing")


def read_model(model_dir: Path, fmt: str) -> ColmapModel:
    """Cameras and images of the model in `model_dir`, structurally validated (one read each)."""
    check_present(model_dir, fmt)
    cameras_path, images_path = model_dir / f"cameras.{fmt}", model_dir / f"images.{fmt}"
    binary = fmt == "bin"
    cameras = (read_cameras_bin if binary else read_cameras_txt)(cameras_path)
    images = (read_images_bin if binary else read_images_txt)(images_path)
    _check_images(images_path, images, cameras)
    return ColmapModel(model_dir, fmt, cameras, images)


def read_reconstruction(model_dir: Path, fmt: str) -> pycolmap.Reconstruction:
    """pycolmap's reading of the model, only once the strict readers have passed every file."""
    model = read_model(model_dir, fmt)
    check_tracks(model.path("points3D"), read_points3D(model_dir, fmt), model.images)
    try:
        rec = pycolmap.Reconstruction()
        (rec.read_binary if fmt == "bin" else rec.read_text)(str(model_dir))
    except (RuntimeError, ValueError, IndexError, TypeError) as e:
        reason = str(e).split("]", 1)[-1].strip() or type(e).__name__
        raise InputError(model_dir, f"corrupt COLMAP model ({reason})") from None
    return rec
