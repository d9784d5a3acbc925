"""The tour's camera path: the registered cameras in capture order, smoothed, or an orbit.

A path is a list of `View`s, one per video frame. Along the cameras, the keyframes are
registered cameras (evenly spread over the capture order when the frame count cannot visit all
of them) and land exactly on frames, so those frames keep their photo and can be scored; the
frames between them are virtual: positions on a cubic spline through the keyframes' centres,
rotations slerped between theirs. An orbit circles the densest points at the cameras' distance.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from .errors import InputError
from .sfmmap import MapImage, SfmMap
from .viewpoints import (
    View,
    _main_camera,
    camera_centres,
    dense_targets,
    look_at,
    registered_view,
)

PATHS = ("cameras", "orbit")
BETWEEN = 4  # frames per step from one keyframe to the next (three of them virtual)
MAX_FRAMES = 240  # the default cap: 40 s at 6 fps, whatever the number of cameras
ORBIT_FRAMES = 60
_EXIF_READ = 1 << 17  # bytes of a photo read for its EXIF block (it sits in the first segments)


# ---------------------------------------------------------------- capture order


def capture_order(sfm: SfmMap) -> tuple[list[MapImage], str]:
    """The posed, attackable images in the order they were taken, and how that was decided.

    By EXIF DateTimeOriginal (then SubSecTimeOriginal) when every photo carries it, else by
    name with numbers compared as numbers (view_2 before view_10).
    """
    images = [
        im for im in sfm.images.values() if im.cam_from_world is not None and im.problem is None
    ]
    by_name = sorted(images, key=lambda im: (_natural(im.name), im.image_id))
    photos = [sfm.photo_path(im) for im in by_name]
    if not by_name or any(p is None for p in photos):
        return by_name, "name"
    times = [exif_time(p) for p in photos]
    if any(t is None for t in times):
        return by_name, "name"
    order = sorted(range(len(by_name)), key=lambda i: times[i])  # stable: ties keep name order
    return [by_name[i] for i in order], "EXIF DateTimeOriginal"


def _natural(name: str) -> tuple:
    """Sort key comparing runs of digits as numbers."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


def exif_time(path: Path) -> str | None:
    """'YYYY:MM:DD HH:MM:SS[.sub]' of a JPEG's EXIF DateTimeOriginal, None when it has none."""
    try:
        with open(path, "rb") as f:
            data = f.read(_EXIF_READ)
    except OSError:
        return None
    tiff = _exif_block(data)
    if tiff is None:
        return None
    try:
        return _date_original(tiff)
    except (struct.error, IndexError, ValueError):
        return None  # a truncated or malformed block says nothing about the time


def _exif_block(data: bytes) -> bytes | None:
    """The TIFF structure inside a JPEG's APP1 'Exif' segment."""
    if data[:2] != b"\xff\xd8":
        return None
    at = 2
    while at + 4 <= len(data) and data[at] == 0xFF:
        marker, length = data[at + 1], struct.unpack(">H", data[at + 2 : at + 4])[0]
        if marker == 0xE1 and data[at + 4 : at + 10] == b"Exif\x00\x00":
            return data[at + 10 : at + 2 + length]
        if marker in (0xDA, 0xD9):  # image data starts: no EXIF before it
            return None
        at += 2 + length
    return None


def _date_original(tiff: bytes) -> str | None:
    """DateTimeOriginal (0x9003) and SubSecTimeOriginal (0x9291) of the Exif IFD."""
    order = {b"II": "<", b"MM": ">"}.get(tiff[:2])
    if order is None:
        return None
    ifd0 = _ifd(tiff, order, struct.unpack(order + "I", tiff[4:8])[0])
    if 0x8769 not in ifd0:
        return None
    exif = _ifd(tiff, order, ifd0[0x8769][2])
    if 0x9003 not in exif:
        return None
    when = _ascii(tiff, order, exif[0x9003])
    if not re.fullmatch(r"\d{4}:\d\d:\d\d \d\d:\d\d:\d\d", when):
        return None
    sub = _ascii(tiff, order, exif[0x9291]) if 0x9291 in exif else ""
    return f"{when}.{sub}" if sub.isdigit() else when


def _ifd(tiff: bytes, order: str, offset: int) -> dict[int, tuple[int, int, int]]:
    """An IFD's entries: tag -> (type, count, value or offset)."""
    (count,) = struct.unpack(order + "H", tiff[offset : offset + 2])
    entries = {}
    for i in range(count):
        at = offset + 2 + 12 * i
        tag, kind, n, value = struct.unpack(order + "HHII", tiff[at : at + 12])
        entries[tag] = (kind, n, value)
    return entries


def _ascii(tiff: bytes, order: str, entry: tuple[int, int, int]) -> str:
    """An ASCII entry's text (stored inline when it fits in four bytes)."""
    _, n, value = entry
    raw = struct.pack(order + "I", value)[:n] if n <= 4 else tiff[value : value + n]
    return raw.split(b"\x00")[0].decode("ascii", "replace").strip()


# ---------------------------------------------------------------- along the cameras


def camera_path(
    sfm: SfmMap, frames: int | None, between: int = BETWEEN, frame: str = "full"
) -> tuple[list[View], str]:
    """One view per frame along the registered cameras in capture order; and a note."""
    images, order = capture_order(sfm)
    if not images:
        raise InputError(
            Path(sfm.source.origin) if sfm.source else Path("MAP"),
            "no registered camera to follow (the poses are stripped?): use --path orbit",
        )
    count = frames or min((len(images) - 1) * between + 1, MAX_FRAMES)
    keys = keyframes(len(images), count, between)
    chosen = [images[i] for i in keys]
    at = key_frames(len(chosen), count)
    views = _interpolate(sfm, chosen, at, count, frame)
    note = (
        f"{count} frames along {len(chosen)} of {len(images)} registered cameras in {order} order"
    )
    return views, note


def keyframes(cameras: int, frames: int, between: int = BETWEEN) -> np.ndarray:
    """Indices of the cameras a path of `frames` frames stops at: all, or spread evenly."""
    wanted = max(2, (frames - 1) // max(1, between) + 1)
    count = min(cameras, wanted, frames)
    if count <= 1:
        return np.zeros(1, np.int64)
    return np.unique(np.round(np.linspace(0, cameras - 1, count)).astype(np.int64))


def key_frames(keys: int, frames: int) -> np.ndarray:
    """The frame each of `keys` keyframes lands on (the first at 0, the last at the end)."""
    if keys <= 1:
        return np.zeros(1, np.int64)
    return np.round(np.linspace(0, frames - 1, keys)).astype(np.int64)


def _interpolate(
    sfm: SfmMap, chosen: list[MapImage], at: np.ndarray, frames: int, frame: str
) -> list[View]:
    """The views of every frame: keyframes as themselves, the rest on the spline and slerp."""
    # Here, not at the top: `sfmaudit --help` must not pay for importing SciPy.
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, Slerp

    poses = [im.cam_from_world for im in chosen]
    # u: the path's parameter, keyframe k at u = k, uniform in the frames between two of them.
    u = np.interp(np.arange(frames), at, np.arange(len(chosen))) if len(chosen) > 1 else None
    if u is not None:
        centres = CubicSpline(np.arange(len(chosen)), camera_centres(poses), bc_type="natural")
        rotations = Slerp(np.arange(len(chosen)), Rotation.from_matrix([p[:, :3] for p in poses]))
    keyed = {int(f): k for k, f in enumerate(at)}
    views = []
    for j in range(frames):
        if j in keyed or u is None:
            im = chosen[keyed.get(j, 0)]
            views.append(registered_view(sfm, im, j, frame))
            continue
        near = chosen[int(round(u[j]))]
        rotation = rotations([u[j]]).as_matrix()[0]
        pose = np.hstack([rotation, (-rotation @ centres(u[j]))[:, None]])
        lo, hi = chosen[int(np.floor(u[j]))], chosen[min(int(np.floor(u[j])) + 1, len(chosen) - 1)]
        views.append(
            View(
                j,
                f"frame_{j:04d}",
                "virtual",
                sfm.cameras[near.camera_id],
                pose,
                note=f"between {lo.name} and {hi.name}: no photo",
                frame=frame,
            )
        )
    return views


# ---------------------------------------------------------------- orbit


def orbit_path(
    sfm: SfmMap, frames: int | None, seed: int, size: int, frame: str = "full"
) -> tuple[list[View], str]:
    """One view per frame on a circle around the densest points, looking at them."""
    if sfm.num_points == 0:
        where = Path(sfm.source.origin) if sfm.source else Path("MAP")
        raise InputError(where, "the map has no points to orbit")
    count = frames or ORBIT_FRAMES
    centre = dense_targets(sfm.xyz, 1, seed)[0][0]
    poses = [
        im.cam_from_world
        for im in sfm.images.values()
        if im.cam_from_world is not None and im.problem is None
    ]
    up, radius, height, start = _orbit_frame(sfm, centre, camera_centres(poses), poses)
    a, b = _plane(up, start)
    camera = _main_camera(sfm, size)
    views = []
    for j in range(count):
        angle = 2 * np.pi * j / count
        position = centre + height * up + radius * (np.cos(angle) * a + np.sin(angle) * b)
        views.append(
            View(
                j,
                f"orbit_{j:04d}",
                "virtual",
                camera,
                look_at(position, centre, up),
                note="orbit: no photo",
                frame=frame,
            )
        )
    note = f"{count} frames on an orbit of radius {radius:.3g} around the densest points"
    return views, note


def _orbit_frame(
    sfm: SfmMap, centre: np.ndarray, centres: np.ndarray, poses: list[np.ndarray]
) -> tuple[np.ndarray, float, float, np.ndarray]:
    """The scene's up, the orbit's radius and height over the centre, and where it starts."""
    if len(centres):
        # As for virtual viewpoints: the real cameras' image-up is the best guess at up, and
        # their distance and height are where the scene was meant to be seen from.
        up = np.mean([-p[1, :3] for p in poses], axis=0)
        up /= np.linalg.norm(up) or 1.0
        offsets = centres - centre
        heights = offsets @ up
        flat = offsets - heights[:, None] * up
        radius = float(np.median(np.linalg.norm(flat, axis=1)))
        return up, radius or 1.0, float(np.median(heights)), flat[0]
    sample = sfm.xyz[:: max(1, sfm.num_points // 50_000)]
    up = np.linalg.eigh(np.cov(sample.T))[1][:, 0]
    lo, hi = np.percentile(sfm.xyz, 1, axis=0), np.percentile(sfm.xyz, 99, axis=0)
    radius = float((hi - lo).max()) / 2 or 1.0
    return up, radius, 0.0, np.roll(up, 1)


def _plane(up: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit axes spanning the plane normal to `up`, the first towards `start`."""
    a = start - np.dot(start, up) * up
    if np.linalg.norm(a) < 1e-9:
        a = np.cross(up, np.roll(up, 1))
    a /= np.linalg.norm(a)
    return a, np.cross(up, a)
