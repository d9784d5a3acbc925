"""OpenSfM / Mapillary projects: reconstruction.json, tracks.csv and features/*.features.npz.

OpenSfM stores image positions in normalised coordinates (origin at the image centre, the longer
side 1; docs/geometry.rst), so a COLMAP pixel is `n * max(w, h) + (w / 2, h / 2)`, and a shot's
pose maps the world into the camera as `R(rotation) @ X + translation` (axis-angle). Each
OpenSfM camera becomes the pycolmap camera with the same projection (`colmap_camera`); a
spherical shot is attacked through `CROP_YAWS` perspective crops at its pose.

HAHOG descriptors (OpenSfM's default) are VLFeat's SIFT: bins in VLFeat's order, the descriptor
frame at the keypoint's angle + 90°, stored as round(362 * sqrt(x)). `colmap_descriptors` turns
them into COLMAP's uint8 RootSIFT in its (UBC) order; bench/results/opensfm.md measures how well
the shipped decoder then reads them (as well as COLMAP's own SIFT on the same photos).

This module is imported by features.py (its store is one of `STORES`): it imports the map
builder and the SIFT settings where it needs them, not at the top.
"""

from __future__ import annotations

import functools
import json
import math
import re
import zipfile
import zlib
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import cv2
import numpy as np
import pycolmap

from .colmap_io import ImageArrays, PointArrays
from .errors import InputError
from .files import atomic_write
from .image_features import WholeImageDescriptors

if TYPE_CHECKING:
    from .features import SiftSettings
    from .readers import ReleaseEdits
    from .sfmmap import SfmMap
    from .source import MapSource

RECONSTRUCTION = "reconstruction.json"
TRACKS = "tracks.csv"
FEATURES = "features"
FEATURES_SUFFIX = ".features.npz"
CONFIG = "config.yaml"
MAX_JSON_BYTES = 1 << 30  # json.loads holds ~10x the file: a larger one is refused, not parsed
MAX_SIDE = 1 << 20  # pixels, as sfmmap.MAX_SIDE: a wider camera is corrupt
MAX_FEATURES = 1 << 22  # rows of one features array: more is a hostile header, not a photo
MAX_ARRAY_BYTES = 1 << 29  # bytes of one features array
TRACKS_HEADER = "OPENSFM_TRACKS_VERSION_v"
TRACKS_FIELDS = {0: 8, 1: 9, 2: 11}  # fields of a tracks.csv line in each text version
CROP_YAWS = (0, 90, 180, 270)  # degrees: the perspective crops of a spherical shot
PANORAMA = ("spherical", "equirectangular")
# The decoder reads converted HAHOG as well as COLMAP's own SIFT (bench/results/opensfm.md):
# the store offers the release setting its keypoint shapes.
HAHOG_RELEASE = True
_UBC = np.array([0, 7, 6, 5, 4, 3, 2, 1])  # VLFeat -> UBC orientation bins (COLMAP's sift.cc)


# ---------------------------------------------------------------- reconstruction.json


def _refuse_constant(name: str) -> float:
    """json's hook for NaN / Infinity literals: refused (a pose or point must be finite)."""
    raise ValueError(f"{name} is not a number JSON allows")


def _number(value: Any, where: str, path: Path) -> float:
    """A finite number (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(path, f"{where} is {type(value).__name__}, not a number")
    try:
        value = float(value)
    except OverflowError:  # an integer of hundreds of digits
        value = math.inf
    if not math.isfinite(value):
        raise InputError(path, f"{where} is not finite")
    return value


def _vector(value: Any, n: int, where: str, path: Path) -> np.ndarray:
    """A list of `n` finite numbers."""
    if not isinstance(value, list) or len(value) != n:
        raise InputError(path, f"{where} must be a list of {n} numbers")
    return np.array([_number(v, f"{where}[{i}]", path) for i, v in enumerate(value)])


def _object(value: Any, where: str, path: Path) -> dict:
    """A JSON object."""
    if not isinstance(value, dict):
        raise InputError(path, f"{where} is {type(value).__name__}, not an object")
    return value


@dataclass(frozen=True)
class Shot:
    """One registered image: its camera key and world-to-camera pose."""

    name: str
    camera: str
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)


@dataclass(frozen=True)
class Reconstruction:
    """One reconstruction of the file, checked: cameras (raw JSON), shots, points."""

    index: int  # position in the largest-first order
    cameras: dict[str, dict]
    shots: list[Shot]  # sorted by name
    point_keys: list[str]  # track ids, in file order
    xyz: np.ndarray  # (N, 3) float64
    rgb: np.ndarray  # (N, 3) uint8

    def summary(self) -> dict:
        """Counts for `info`."""
        kinds = Counter(
            self.cameras[s.camera].get("projection_type", "perspective") for s in self.shots
        )
        return {
            "index": self.index,
            "shots": len(self.shots),
            "points": len(self.point_keys),
            "projections": dict(kinds),
        }


def _rotation(value: Any, where: str, path: Path) -> np.ndarray:
    """The rotation matrix of an axis-angle vector."""
    return cv2.Rodrigues(_vector(value, 3, where, path))[0]


def _camera_object(key: str, value: Any, path: Path) -> dict:
    """A camera's JSON, its projection type known and its size sane."""
    cam = _object(value, f"camera '{key}'", path)
    kind = cam.get("projection_type", "perspective")
    if kind not in PROJECTIONS:
        raise InputError(
            path, f"camera '{key}' has projection_type {str(kind)!r}, which OpenSfM does not define"
        )
    for side in ("width", "height"):
        size = cam.get(side)
        if isinstance(size, bool) or not isinstance(size, int) or not 0 < size <= MAX_SIDE:
            raise InputError(path, f"camera '{key}' has {side} {size!r}")
    return cam


def _shot(name: str, value: Any, cameras: dict, path: Path) -> Shot:
    """A checked shot."""
    obj = _object(value, f"shot '{name}'", path)
    camera = obj.get("camera")
    if not isinstance(camera, str) or camera not in cameras:
        raise InputError(path, f"shot '{name}' refers to camera {str(camera)!r}, which is absent")
    translation = obj.get("translation", [0.0, 0.0, 0.0])
    return Shot(
        name,
        camera,
        _rotation(obj.get("rotation"), f"shot '{name}' rotation", path),
        _vector(translation, 3, f"shot '{name}' translation", path),
    )


def _reconstruction(k: int, value: Any, path: Path) -> Reconstruction:
    """Reconstruction `k` of the file, checked (its index is fixed later)."""
    rec = _object(value, f"reconstruction {k}", path)
    cameras = {
        key: _camera_object(key, cam, path)
        for key, cam in _object(rec.get("cameras"), f"reconstruction {k} cameras", path).items()
    }
    shots_json = _object(rec.get("shots"), f"reconstruction {k} shots", path)
    shots = [_shot(name, shots_json[name], cameras, path) for name in sorted(shots_json)]
    points = _object(rec.get("points", {}), f"reconstruction {k} points", path)
    xyz = np.zeros((len(points), 3))
    rgb = np.zeros((len(points), 3), np.uint8)
    for i, (key, point) in enumerate(points.items()):
        where = f"point '{key}'"
        point = _object(point, where, path)
        xyz[i] = _vector(point.get("coordinates"), 3, f"{where} coordinates", path)
        colour = _vector(point.get("color", [0, 0, 0]), 3, f"{where} color", path)
        rgb[i] = np.clip(np.round(colour), 0, 255)
    return Reconstruction(k, cameras, shots, list(points), xyz, rgb)


@functools.lru_cache(maxsize=4)
def _parsed(path: str, mtime_ns: int, size: int) -> tuple[Reconstruction, ...]:
    """Every reconstruction of the file, largest first (cached: the store asks for sizes)."""
    file = Path(path)
    if size > MAX_JSON_BYTES:
        raise InputError(file, f"{size} bytes, over the {MAX_JSON_BYTES} byte limit")
    try:
        doc = json.loads(file.read_bytes(), parse_constant=_refuse_constant)
    except UnicodeDecodeError:
        raise InputError(file, "not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise InputError(file, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except ValueError as e:  # a NaN / Infinity literal
        raise InputError(file, str(e)) from None
    except RecursionError:
        raise InputError(file, "not valid JSON (nested too deeply)") from None
    if not isinstance(doc, list):
        raise InputError(file, f"holds a JSON {type(doc).__name__}, not a list of reconstructions")
    if not doc:
        raise InputError(file, "holds no reconstruction")
    found = [_reconstruction(k, rec, file) for k, rec in enumerate(doc)]
    # OpenSfM writes the largest first; sort anyway, so index 0 is always the largest.
    found.sort(key=lambda r: (-len(r.shots), -len(r.point_keys), r.index))
    return tuple(replace(r, index=i) for i, r in enumerate(found))


def read_reconstructions(path: Path) -> tuple[Reconstruction, ...]:
    """The checked reconstructions of reconstruction.json, the largest first."""
    try:
        stat = Path(path).stat()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    return _parsed(str(path), stat.st_mtime_ns, stat.st_size)


def _image_sizes(project: Path) -> dict[str, tuple[int, int]]:
    """Shot name -> its camera's (width, height), over every reconstruction of the project."""
    sizes: dict[str, tuple[int, int]] = {}
    for rec in read_reconstructions(project / RECONSTRUCTION):
        for shot in rec.shots:
            cam = rec.cameras[shot.camera]
            sizes.setdefault(shot.name, (cam["width"], cam["height"]))
    return sizes


# ---------------------------------------------------------------- cameras


def _param(cam: dict, name: str, key: str, path: Path, default: float | None = 0.0) -> float:
    """A camera parameter (OpenSfM's defaults where it has one)."""
    value = cam.get(name, default)
    if value is None:
        raise InputError(path, f"camera '{key}' has no {name}")
    return _number(value, f"camera '{key}' {name}", path)


def _focal_centre(cam: dict, key: str, path: Path) -> list[float]:
    """fx, fy, cx, cy in pixels of a camera with focal_x, focal_y, c_x, c_y."""
    w, h = cam["width"], cam["height"]
    s = max(w, h)
    fx = _param(cam, "focal_x", key, path, None)
    fy = _param(cam, "focal_y", key, path, None)
    cx, cy = _param(cam, "c_x", key, path), _param(cam, "c_y", key, path)
    return [fx * s, fy * s, w / 2 + cx * s, h / 2 + cy * s]


def colmap_camera(key: str, cam: dict, camera_id: int, path: Path) -> pycolmap.Camera | str:
    """The pycolmap camera projecting as OpenSfM's `cam` does, or why there is none.

    Pixels: OpenSfM's normalised u maps to `u * max(w, h) + w / 2` in COLMAP's convention (the
    first pixel's centre at 0.5), so focal lengths scale by max(w, h) and c_x shifts by w / 2.
    """
    kind = cam.get("projection_type", "perspective")
    w, h = cam["width"], cam["height"]
    s = max(w, h)
    p = functools.partial(_param, cam, key=key, path=path)
    if kind == "dual":  # a blend of perspective and fisheye: exact only at either end
        transition = p("transition", default=0.5)
        if transition not in (0.0, 1.0):
            return f"dual projection (transition {transition:g}) has no COLMAP model"
        kind = "perspective" if transition == 1.0 else "fisheye"
    if kind == "perspective":  # u = f d x/z, d = 1 + k1 r^2 + k2 r^4: COLMAP's RADIAL
        model, params = "RADIAL", [p("focal", default=None) * s, w / 2, h / 2, p("k1"), p("k2")]
    elif kind == "simple_radial":
        model, params = "OPENCV", [*_focal_centre(cam, key, path), p("k1"), 0.0, 0.0, 0.0]
    elif kind == "radial":
        model, params = "OPENCV", [*_focal_centre(cam, key, path), p("k1"), p("k2"), 0.0, 0.0]
    elif kind == "brown":  # radial k1 k2 k3, tangential p1 p2 as OpenCV's
        radial = [p("k1"), p("k2"), p("p1"), p("p2"), p("k3"), 0.0, 0.0, 0.0]
        model, params = "FULL_OPENCV", [*_focal_centre(cam, key, path), *radial]
    elif kind == "fisheye":  # theta = atan(r / z), d = 1 + k1 theta^2 + k2 theta^4
        model, params = "RADIAL_FISHEYE", [p("focal", default=None) * s, w / 2, h / 2]
        params += [p("k1"), p("k2")]
    elif kind == "fisheye_opencv":
        radial = [p("k1"), p("k2"), p("k3"), p("k4")]
        model, params = "OPENCV_FISHEYE", [*_focal_centre(cam, key, path), *radial]
    else:  # fisheye62 / fisheye624: COLMAP's thin-prism fisheye orders its terms differently
        return f"{kind} projection has no exact COLMAP model"
    return pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=camera_id)


def crop_camera(cam: dict, camera_id: int) -> pycolmap.Camera:
    """The PINHOLE camera of a spherical camera's 90° crops: a quarter of its width square."""
    side = max(cam["width"] // len(CROP_YAWS), 2)
    f = side / 2 / math.tan(math.radians(45))
    return pycolmap.Camera(
        model="PINHOLE", width=side, height=side, params=[f, f, side / 2, side / 2],
        camera_id=camera_id,
    )  # fmt: skip


def _crop_rotation(yaw: int) -> np.ndarray:
    """Crop camera from panorama camera: the crop looks along yaw (about the camera's y axis)."""
    a = math.radians(yaw)
    return np.array([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])


def crop_name(shot: str, yaw: int) -> str:
    """The image name of one perspective crop of a spherical shot."""
    return f"{shot}#yaw{yaw:03d}"


def panorama_bearings(uv: np.ndarray) -> np.ndarray:
    """Unit rays (camera frame) of OpenSfM's normalised equirectangular coordinates."""
    lon, lat = 2 * np.pi * uv[:, 0], -2 * np.pi * uv[:, 1]
    return np.column_stack([np.cos(lat) * np.sin(lon), -np.sin(lat), np.cos(lat) * np.cos(lon)])


# ---------------------------------------------------------------- tracks.csv


@dataclass(frozen=True)
class Tracks:
    """The observations of one reconstruction's points, one row each."""

    version: int
    shot: np.ndarray  # (E,) int64, index into the reconstruction's shots
    point: np.ndarray  # (E,) int64, index into its points
    feature: np.ndarray  # (E,) int64, feature index in the shot's features file
    xy: np.ndarray  # (E, 2) float64, normalised
    rows: int  # lines read, of every track and image


def read_tracks(path: Path, rec: Reconstruction) -> Tracks:
    """The observations of `rec`'s points in tracks.csv (text versions 0 to 2)."""
    shots = {s.name: i for i, s in enumerate(rec.shots)}
    points = {k: i for i, k in enumerate(rec.point_keys)}
    out: list[tuple[int, int, int, float, float]] = []
    seen: set[tuple[int, int]] = set()
    try:
        with open(path, encoding="utf-8", newline="") as f:
            first = f.readline()
            version, fields = _tracks_version(first, path)
            lines = f if first.startswith(TRACKS_HEADER) else _chain(first, f)
            rows = 0
            for n, line in enumerate(lines, start=2 if first.startswith(TRACKS_HEADER) else 1):
                if not line.strip():
                    continue
                rows += 1
                parts = line.rstrip("\r\n").split("\t")
                if len(parts) != fields:
                    raise InputError(
                        path, f"line {n} has {len(parts)} fields, v{version} has {fields}"
                    )
                shot, point = shots.get(parts[0]), points.get(parts[1])
                if shot is None or point is None or (shot, point) in seen:
                    continue  # another reconstruction's, or untriangulated (OpenSfM keeps one)
                seen.add((shot, point))
                out.append((shot, point, *_observation(parts, n, path)))
    except UnicodeDecodeError:
        raise InputError(path, "not UTF-8 text") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    table = np.array(out, np.float64).reshape(-1, 5)
    return Tracks(
        version,
        table[:, 0].astype(np.int64),
        table[:, 1].astype(np.int64),
        table[:, 2].astype(np.int64),
        table[:, 3:5],
        rows,
    )


def _chain(first: str, rest):
    """`first` then the lines of `rest` (a version 0 file has no header)."""
    yield first
    yield from rest


def _tracks_version(first: str, path: Path) -> tuple[int, int]:
    """The text version of tracks.csv from its first line, and its fields per line."""
    if not first.startswith(TRACKS_HEADER):
        return 0, TRACKS_FIELDS[0]
    tail = first[len(TRACKS_HEADER) :].strip()
    version = int(tail) if tail.isdigit() else -1
    if version not in TRACKS_FIELDS:
        shown = first.strip()[:40]
        raise InputError(path, f"header {shown!r}: only the text versions v0 to v2 are read")
    return version, TRACKS_FIELDS[version]


def _observation(parts: list[str], n: int, path: Path) -> tuple[int, float, float]:
    """Feature index and normalised x, y of one tracks.csv line."""
    try:
        feature, x, y = int(parts[2]), float(parts[3]), float(parts[4])
    except ValueError:
        raise InputError(path, f"line {n}: feature id, x and y must be numbers") from None
    if feature < 0 or feature >= MAX_FEATURES or not (math.isfinite(x) and math.isfinite(y)):
        raise InputError(path, f"line {n}: feature {feature} at ({x}, {y})")
    return feature, x, y


# ---------------------------------------------------------------- features/*.features.npz


_HEADERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}


def _npz_array(path: Path, zf: zipfile.ZipFile, key: str) -> np.ndarray | None:
    """One array of a .npz, its header checked before any data is read (None: absent)."""
    member = f"{key}.npy"
    if member not in zf.namelist():
        return None
    with zf.open(member) as f:
        try:
            header = _HEADERS.get(np.lib.format.read_magic(f))
            if header is None:
                raise ValueError("unknown .npy version")
            shape, fortran, dtype = header(f)
        except ValueError as e:
            raise InputError(path, f"{key}: not a NumPy array ({e})") from None
        if dtype.hasobject:
            raise InputError(path, f"{key} holds Python objects, which are never unpickled")
        count = math.prod(shape)
        if (
            len(shape) > 2
            or (shape and shape[0] > MAX_FEATURES)
            or count * dtype.itemsize > MAX_ARRAY_BYTES
        ):
            raise InputError(path, f"{key} has shape {shape}")
        data = f.read(count * dtype.itemsize)
        if len(data) != count * dtype.itemsize:
            raise InputError(path, f"{key} is truncated")
    out = np.frombuffer(data, dtype).reshape(shape[::-1] if fortran else shape)
    return out.T if fortran else out


def read_features(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray | None]:
    """The arrays `keys` of an OpenSfM features file (checked, never unpickled)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return {key: _npz_array(path, zf, key) for key in keys}
    except (
        zipfile.BadZipFile,
        OSError,
        EOFError,
        zlib.error,
        NotImplementedError,
        RuntimeError,
    ) as e:
        raise InputError(path, f"not a readable .npz ({e})") from None


def _points(path: Path, arrays: dict) -> np.ndarray:
    """A features file's (N, 4) normalised x, y, size and angle (degrees)."""
    points = arrays.get("points")
    if points is None or points.ndim != 2 or points.shape[1] < 2 or points.dtype.kind not in "fiu":
        shape = None if points is None else points.shape
        raise InputError(path, f"points has shape {shape}, want (N, 4)")
    out = np.zeros((len(points), 4))
    out[:, : min(points.shape[1], 4)] = points[:, :4]
    if not np.isfinite(out).all():
        raise InputError(path, "points holds a value that is not finite")
    return out


def descriptor_kind(desc: np.ndarray | None) -> str | None:
    """How an OpenSfM descriptor array stores SIFT ("root362", "plain512", "root", "plain"),
    or None when it is not SIFT-like (not 128 non-negative values per row)."""
    if desc is None or desc.ndim != 2 or desc.shape[1] != 128 or desc.dtype.kind not in "fiu":
        return None
    d = desc.astype(np.float64)
    if (d < 0).any() or not np.isfinite(d).all():
        return None
    d = d[d.any(1)]  # a release zeroes the rows it does not ship
    if not len(d):
        return None
    # HAHOG writes round(362 sqrt(x)) of unit-L2 SIFT x (feature_root) or round(512 x):
    # the sum of x^2 tells which, whatever the image.
    tests = {
        "root362": ((d / 362) ** 4).sum(1),
        "plain512": ((d / 512) ** 2).sum(1),
        "root": (d**4).sum(1),
        "plain": (d**2).sum(1),
    }
    for kind, sums in tests.items():
        if abs(np.median(sums) - 1) < 0.05:
            return kind
    return None


def colmap_descriptors(desc: np.ndarray, kind: str) -> np.ndarray:
    """COLMAP's uint8 descriptors (RootSIFT, round(512 r), UBC bin order) of HAHOG rows."""
    d = desc.astype(np.float64)
    linear = d**2 if kind.startswith("root") else d  # back to the SIFT histogram x
    root = np.sqrt(linear / np.maximum(linear.sum(1, keepdims=True), 1e-12))
    out = np.empty((len(d), 128), np.uint8)
    u8 = np.clip(np.round(512 * root), 0, 255).astype(np.uint8)
    out.reshape(-1, 16, 8)[:, :, _UBC] = u8.reshape(-1, 16, 8)  # VLFeat -> UBC, as COLMAP
    return out


@functools.lru_cache(maxsize=2)  # a spherical shot's crops ask for its file in a row
def _converted(path: str, mtime_ns: int) -> np.ndarray | None:
    """COLMAP uint8 descriptors of a features file, None if they are not SIFT-like."""
    desc = read_features(Path(path), ("descriptors",))["descriptors"]
    kind = descriptor_kind(desc)
    return None if kind is None else colmap_descriptors(desc, kind)


def _feature_type(project: Path) -> str:
    """config.yaml's feature_type, HAHOG (OpenSfM's default) when unsaid (no YAML parser:
    one `key: value` line is all this needs)."""
    try:
        text = (project / CONFIG).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return "HAHOG"
    found = re.search(r"^\s*feature_type\s*:\s*['\"]?(\w+)", text, re.M)
    return found[1].upper() if found else "HAHOG"


@dataclass(frozen=True)
class OpenSfmFeatures(WholeImageDescriptors):
    """An OpenSfM project's features/ folder: one .features.npz per image, read on demand.

    Store ids: 8 * (k + 1) for the k-th shot with a features file, plus 1 to 4 for the
    perspective crops of a spherical shot, which share its descriptors but have no shapes.
    """

    path: Path
    name: ClassVar[str] = "opensfm"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """Whether `path` is a folder holding .features.npz files."""
        try:
            return path.is_dir() and any(path.glob(f"*{FEATURES_SUFFIX}"))
        except OSError:
            return False

    @functools.cached_property
    def _files(self) -> dict[int, tuple[str, tuple[int, int]]]:
        """Store id -> (image name, camera size) of every features file of a known shot."""
        sizes = _image_sizes(self.path.parent)
        names = sorted(
            p.name[: -len(FEATURES_SUFFIX)] for p in self.path.glob(f"*{FEATURES_SUFFIX}")
        )
        known = [n for n in names if n in sizes]
        return {8 * (k + 1): (n, sizes[n]) for k, n in enumerate(known)}

    def _file(self, store_id: int) -> Path:
        """The features file of a store id (a crop's is its panorama's)."""
        return self.path / f"{self._files[store_id - store_id % 8][0]}{FEATURES_SUFFIX}"

    def image_ids(self) -> dict[str, int]:
        """Image name -> store id, with the crop names of every shot."""
        out = {}
        for store_id, (name, _) in self._files.items():
            out[name] = store_id
            out |= {crop_name(name, yaw): store_id + 1 + k for k, yaw in enumerate(CROP_YAWS)}
        return out

    def _arrays(self, store_id: int, keys: tuple[str, ...]) -> dict:
        """Arrays of one image's file."""
        return read_features(self._file(store_id), keys)

    @functools.cached_property
    def feature_type(self) -> str:
        """The project's feature type (config.yaml; OpenSfM's default: HAHOG)."""
        return _feature_type(self.path.parent)

    def _descriptors(self, store_id: int) -> np.ndarray | None:
        """COLMAP uint8 descriptors of one image, None if it has no SIFT-like ones.

        Only HAHOG's are read: OpenCV's SIFT (feature_type SIFT) orders its bins its own way,
        not measured against COLMAP's, and AKAZE, SURF and ORB are not SIFT.
        """
        if self.feature_type != "HAHOG":
            return None
        path = self._file(store_id)
        try:
            mtime = path.stat().st_mtime_ns
        except OSError as e:
            raise InputError(path, f"cannot read: {e.strerror or e}") from None
        return _converted(str(path), mtime)

    def descriptor_counts(self, ids: set[int] | None = None) -> dict[int, int]:
        """Store id -> number of SIFT-like descriptors (each file's read and checked)."""
        wanted = self.image_ids().values() if ids is None else ids
        counts = {}
        for store_id in sorted(wanted):
            desc = self._descriptors(store_id)
            if desc is not None:
                counts[store_id] = len(desc)
        return counts

    def image_descriptors(self, store_id: int) -> np.ndarray | None:
        """A shot's SIFT-like descriptors, converted (None for a type the attacks cannot read)."""
        return self._descriptors(store_id)

    def too_few(self, store_id: int) -> InputError:
        """The error for a shot with fewer descriptors than the tracks use."""
        return InputError(self._file(store_id), "fewer descriptors than the tracks use")

    def keypoint_counts(self) -> dict[int, int]:
        """Store id -> number of features (the shots' files only)."""
        return {i: len(self._keypoints(i)) for i in self._files}

    def _keypoints(self, store_id: int) -> np.ndarray:
        """COLMAP (N, 4) keypoints of a shot: pixels, scale in pixels, orientation in radians.

        HAHOG's descriptor is taken at the frame's angle + 90° (VLFeat's covdet convention):
        that is the orientation COLMAP's convention and the decoder expect.
        """
        name, (w, h) = self._files[store_id - store_id % 8]
        pts = _points(self._file(store_id), self._arrays(store_id, ("points",)))
        s = max(w, h)
        angle = np.deg2rad(pts[:, 3]) + np.pi / 2
        out = np.column_stack([pts[:, 0] * s + w / 2, pts[:, 1] * s + h / 2, pts[:, 2] * s, angle])
        return out.astype(np.float32)

    def keypoints(self, ids: set[int]) -> dict[int, np.ndarray]:
        """Store id -> COLMAP keypoints (4 columns; crops have none)."""
        return {i: self._keypoints(i) for i in ids if i % 8 == 0 and i in self._files}

    def image_features(self, image_id: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """One shot's keypoints and descriptors; a crop has no keypoint frame to paste through."""
        if image_id % 8 or image_id not in self._files:
            return None, None
        return self._keypoints(image_id), self._descriptors(image_id)

    def has_shapes(self) -> bool:
        """Whether the features carry a size and angle the decoder was measured to read."""
        if not HAHOG_RELEASE or not self._files:
            return False
        first = next(iter(self._files))
        pts = self._keypoints(first)
        return bool(len(pts) and (pts[:, 2] > 0).any() and self._descriptors(first) is not None)

    def extraction_settings(self, sample: int = 8) -> SiftSettings:
        """COLMAP's defaults: HAHOG's scales say nothing about COLMAP's SIFT options."""
        from .features import SiftSettings

        return SiftSettings()

    def facts(self) -> dict:
        """What `info` says about the features."""
        if not self._files:
            return {"folder": str(self.path), "files": 0}
        first = next(iter(self._files))
        arrays = self._arrays(first, ("points", "descriptors"))
        desc = arrays["descriptors"]
        kind = self.feature_type
        form = descriptor_kind(desc) if kind == "HAHOG" else None
        shown = "no descriptors" if desc is None else f"{desc.shape[1]}-d {desc.dtype}"
        read = "read as COLMAP's RootSIFT" if form else "present, unread by the shipped attacks"
        read = read if desc is not None else "stripped"
        shapes = "sizes and angles: the release setting" if self.has_shapes() else "no shapes"
        note = f"{FEATURES}/: {len(self._files)} shots' files, {kind} {shown} ({read}); {shapes}"
        return {
            "folder": str(self.path),
            "files": len(self._files),
            "feature_type": kind,
            "descriptors": shown,
            "descriptor_form": form,
            "keypoint_shapes": self.has_shapes(),
            "notes": [note],
        }


# ---------------------------------------------------------------- the map


@dataclass(frozen=True)
class OpenSfmModel:
    """What `sfmmap.build_map` reads of a model: cameras, images, and the file errors name."""

    model_dir: Path
    cameras: dict[int, pycolmap.Camera]
    images: ImageArrays
    fmt: str = "json"

    def path(self, name: str) -> Path:
        """Every part of the model lives in reconstruction.json."""
        return self.model_dir / RECONSTRUCTION


@dataclass(frozen=True)
class _Image:
    """One image of the map: a shot, or a perspective crop of a spherical shot."""

    name: str
    camera_id: int
    rotation: np.ndarray  # (3, 3) world to camera
    translation: np.ndarray  # (3,)
    xy: np.ndarray  # (K, 2) COLMAP pixels of the shot's features (NaN: not in this image)
    shot: int  # index of its shot


def _projection(cam: dict) -> str:
    """An OpenSfM camera's projection type (perspective when unsaid, as OpenSfM reads it)."""
    return cam.get("projection_type", "perspective")


def _groups(ids: np.ndarray, n: int) -> list[np.ndarray]:
    """Row indices of each value 0..n-1 of `ids` (one sort, not a pass per value)."""
    order = np.argsort(ids, kind="stable")
    bounds = np.searchsorted(ids[order], np.arange(n + 1))
    return [order[bounds[k] : bounds[k + 1]] for k in range(n)]


def _shot_features(project: Path, store, store_id, shot: Shot, tracks: Tracks, mine):
    """Normalised positions of a shot's features: its features file's, else (no file) its
    observations' (rows `mine` of the tracks) by feature index (NaN where none)."""
    top = int(tracks.feature[mine].max()) if len(mine) else -1
    if store_id is None:
        norm = np.full((top + 1, 2), np.nan)
        norm[tracks.feature[mine]] = tracks.xy[mine]
        return norm
    norm = _points(store._file(store_id), store._arrays(store_id, ("points",)))[:, :2]
    if top >= len(norm):
        raise InputError(
            project / TRACKS,
            f"shot '{shot.name}' observes feature {top}; its features file has {len(norm)}",
        )
    return norm


def _to_pixels(norm: np.ndarray, cam: dict) -> np.ndarray:
    """COLMAP pixels of normalised image coordinates."""
    w, h = cam["width"], cam["height"]
    return norm * max(w, h) + [w / 2, h / 2]


class OpenSfmReader:
    """An OpenSfM project: reconstruction.json, with tracks.csv and features/ beside it."""

    name = "opensfm"
    formats = ("json",)

    def detect(self, folder: Path) -> tuple[Path, str] | None:
        """The folder itself, when it holds reconstruction.json."""
        return (folder, "json") if (folder / RECONSTRUCTION).is_file() else None

    def reconstruction(self, source: MapSource) -> Reconstruction:
        """The reconstruction the source names (`MapSource.reconstruction`; the largest)."""
        path = Path(source.model_dir) / RECONSTRUCTION
        recs = read_reconstructions(path)
        index = getattr(source, "reconstruction", 0) or 0
        if not 0 <= index < len(recs):
            raise InputError(path, f"has {len(recs)} reconstructions, no reconstruction {index}")
        return recs[index]

    def load(self, source: MapSource, seed: int = 0, read_descriptors: bool = True) -> SfmMap:
        """The reconstruction as COLMAP arrays, checked and given its features by build_map."""
        from .sfmmap import build_map  # sfmmap imports features.py, which imports this module

        project = Path(source.model_dir)
        rec = self.reconstruction(source)
        tracks = _read_tracks(project, rec)
        store = OpenSfmFeatures(Path(source.features)) if source.features is not None else None
        cameras, reasons = _cameras(rec, project / RECONSTRUCTION)
        images, notes = _images(project, rec, tracks, store, cameras, reasons)
        model, points = _arrays(project, rec, tracks, cameras, images)
        sfm = build_map(source, model, points, seed, read_descriptors=read_descriptors)
        return replace(sfm, notes=tuple(notes) + sfm.notes) if notes else sfm

    def write_release(
        self, source: MapSource, stripped: SfmMap, edits: ReleaseEdits, folder: Path
    ) -> None:
        """The audited reconstruction, its tracks and features, without what was stripped."""
        project = Path(source.model_dir)
        rec = self.reconstruction(source)
        kept = {rec.point_keys[i - 1] for i in edits.point3D_ids.tolist()}
        raw = _raw_reconstruction(json.loads((project / RECONSTRUCTION).read_bytes()), rec)
        raw["points"] = {k: v for k, v in raw["points"].items() if k in kept}
        if edits.drop_color:
            for point in raw["points"].values():
                point["color"] = [0, 0, 0]
        atomic_write(folder / RECONSTRUCTION, json.dumps([raw]))
        observed = _write_tracks(project, rec, kept, edits, folder)
        if source.features is not None:
            _write_features(Path(source.features), rec, observed, edits, folder / FEATURES)

    def model_bytes(self, folder: Path) -> int:
        """Bytes of reconstruction.json, tracks.csv and features/: what a release ships."""
        files = [folder / RECONSTRUCTION, folder / TRACKS]
        files += sorted((folder / FEATURES).glob(f"*{FEATURES_SUFFIX}"))
        return sum(f.stat().st_size for f in files if f.is_file())

    def facts(self, sfm: SfmMap) -> dict:
        """Format, the reconstructions in the file and the tracks found, for `info`."""
        project = Path(sfm.source.model_dir)
        recs = read_reconstructions(project / RECONSTRUCTION)
        chosen = self.reconstruction(sfm.source).index
        listed = [r.summary() | {"loaded": r.index == chosen} for r in recs]
        rows = "; ".join(
            f"#{r['index']}: {r['shots']} shots ({', '.join(r['projections']) or 'none'}), "
            f"{r['points']:,} points"
            for r in listed
        )
        notes = [f"{RECONSTRUCTION}: {len(recs)} reconstruction(s) ({rows}); #{chosen} loaded"]
        if len(recs) > 1:
            notes.append("only the loaded reconstruction is audited (the largest by default)")
        facts = {"format": "OpenSfM reconstruction.json", "reconstructions": listed}
        if (project / TRACKS).is_file():
            tracks = read_tracks(project / TRACKS, recs[chosen])
            facts["tracks"] = {
                "file": str(project / TRACKS),
                "version": tracks.version,
                "lines": tracks.rows,
                "observations": len(tracks.point),
            }
            notes.append(
                f"{TRACKS} v{tracks.version}: {tracks.rows:,} lines, {len(tracks.point):,} "
                "observations of the loaded reconstruction's points"
            )
        return facts | {"notes": notes}


def _read_tracks(project: Path, rec: Reconstruction) -> Tracks:
    """The observations of the reconstruction's points (none without tracks.csv)."""
    if (project / TRACKS).is_file():
        return read_tracks(project / TRACKS, rec)
    empty = np.zeros(0, np.int64)
    return Tracks(-1, empty, empty, empty, np.zeros((0, 2)), 0)


def _cameras(rec: Reconstruction, path: Path) -> tuple[dict[int, pycolmap.Camera], dict]:
    """pycolmap cameras by id (camera k of the file is id k + 1), and why any has none."""
    cameras, reasons = {}, {}
    for camera_id, (key, cam) in enumerate(rec.cameras.items(), start=1):
        if _projection(cam) in PANORAMA:
            cameras[camera_id] = crop_camera(cam, camera_id)
            continue
        made = colmap_camera(key, cam, camera_id, path)
        if isinstance(made, str):
            reasons[key] = made
        else:
            cameras[camera_id] = made
    return cameras, reasons


def _images(project, rec, tracks, store, cameras, reasons) -> tuple[list[_Image], list[str]]:
    """The map's images (a spherical shot's crops in its place) and what the notes say."""
    ids = {key: k for k, key in enumerate(rec.cameras, start=1)}
    store_ids = store.image_ids() if store is not None else {}
    by_shot = _groups(tracks.shot, len(rec.shots))
    images: list[_Image] = []
    skipped: Counter = Counter()
    spherical = 0
    for k, shot in enumerate(rec.shots):
        if shot.camera in reasons:
            skipped[shot.camera] += 1
            continue
        cam, camera_id = rec.cameras[shot.camera], ids[shot.camera]
        norm = _shot_features(project, store, store_ids.get(shot.name), shot, tracks, by_shot[k])
        if _projection(cam) in PANORAMA:
            images += _crops(shot, k, camera_id, cameras[camera_id], norm)
            spherical += 1
        else:
            xy = _to_pixels(norm, cam)
            images.append(_Image(shot.name, camera_id, shot.rotation, shot.translation, xy, k))
    notes = [f"{n} shots of camera '{c}' not attacked: {reasons[c]}" for c, n in skipped.items()]
    if spherical:
        notes.append(
            f"{spherical} spherical shots attacked through {len(CROP_YAWS)} perspective crops "
            "each (PINHOLE, 90°, named SHOT#yawNNN); the crops have no photo to score against"
        )
    if tracks.version < 0:
        notes.append("no tracks.csv: the points have no observations, so no descriptors")
    return images, notes


def _elements(images: list[_Image], tracks: Tracks) -> tuple[np.ndarray, ...]:
    """(image index, feature, point) of every observation an image holds, in point order."""
    parts = []
    by_shot = _groups(tracks.shot, max((im.shot for im in images), default=-1) + 1)
    for i, im in enumerate(images):
        mine = by_shot[im.shot]
        features = tracks.feature[mine]
        held = np.isfinite(im.xy[features]).all(1) if len(features) else np.zeros(0, bool)
        parts.append(np.stack([np.full(held.sum(), i), features[held], tracks.point[mine][held]]))
    table = np.concatenate(parts, axis=1) if parts else np.zeros((3, 0), np.int64)
    table = table[:, np.lexsort((table[0], table[2]))].astype(np.int64)
    return table[0], table[1], table[2]


def _arrays(project, rec, tracks, cameras, images) -> tuple[OpenSfmModel, PointArrays]:
    """The model and PointArrays `build_map` checks, of the images and points."""
    image_of, kp_of, point_of = _elements(images, tracks)
    n = len(rec.point_keys)
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(point_of, minlength=n), out=offsets[1:])
    p_offsets = np.zeros(len(images) + 1, np.int64)
    np.cumsum([len(im.xy) for im in images], out=p_offsets[1:])
    point3D = np.full(int(p_offsets[-1]), -1, np.int64)
    point3D[p_offsets[image_of] + kp_of] = point_of + 1
    xy = [im.xy for im in images]
    arrays = ImageArrays(
        image_ids=np.arange(1, len(images) + 1, dtype=np.int64),
        camera_ids=np.array([im.camera_id for im in images], np.int64),
        quaternions=np.array([_quaternion(im.rotation) for im in images]).reshape(-1, 4),
        translations=np.array([im.translation for im in images]).reshape(-1, 3),
        names=[im.name.encode("utf-8") for im in images],
        points2D_offsets=p_offsets,
        points2D_xy=np.concatenate(xy).astype(np.float32) if xy else np.zeros((0, 2), np.float32),
        points2D_point3D_ids=point3D,
    )
    points = PointArrays(
        point3D_ids=np.arange(1, n + 1, dtype=np.int64),
        xyz=rec.xyz,
        rgb=rec.rgb,
        error=_errors(rec, images, cameras, image_of, kp_of, point_of),
        track_offsets=offsets,
        track_image_ids=image_of + 1,
        track_point2D_idxs=kp_of,
    )
    return OpenSfmModel(project, cameras, arrays), points


def _crops(shot: Shot, k: int, camera_id: int, camera: pycolmap.Camera, norm: np.ndarray):
    """The perspective crops of a spherical shot, each holding the features it sees."""
    valid = np.isfinite(norm).all(1)
    rays = panorama_bearings(np.where(valid[:, None], norm, 0.0))
    out = []
    for yaw in CROP_YAWS:
        turn = _crop_rotation(yaw)
        cam = rays @ turn.T
        ahead = valid & (cam[:, 2] > 1e-9)
        uv = np.full((len(cam), 2), np.nan)
        if ahead.any():
            uv[ahead] = np.asarray(camera.img_from_cam(cam[ahead]), np.float64)
        inside = ahead & (uv >= 0).all(1) & (uv < [camera.width, camera.height]).all(1)
        uv[~inside] = np.nan
        rotation, translation = turn @ shot.rotation, turn @ shot.translation
        out.append(_Image(crop_name(shot.name, yaw), camera_id, rotation, translation, uv, k))
    return out


def _quaternion(rotation: np.ndarray) -> np.ndarray:
    """COLMAP's (w, x, y, z) quaternion of a rotation matrix."""
    x, y, z, w = pycolmap.Rotation3d(rotation).quat
    return np.array([w, x, y, z])


def _errors(rec, images, cameras, image_of, kp_of, point_of) -> np.ndarray:
    """Each point's mean reprojection error (pixels) over its observations; a point without
    any gets the mean of the others, so the map's mean is over observed points."""
    err = np.zeros(len(image_of))
    for im, rows in zip(images, _groups(image_of, len(images)), strict=True):
        if len(rows):
            cam = rec.xyz[point_of[rows]] @ im.rotation.T + im.translation
            uv = np.asarray(cameras[im.camera_id].img_from_cam(cam), np.float64)
            err[rows] = np.linalg.norm(uv - im.xy[kp_of[rows]], axis=1)
    n = len(rec.point_keys)
    count = np.bincount(point_of, minlength=n)
    seen = count > 0
    out = np.bincount(point_of, err, n) / np.maximum(count, 1)
    out[~seen] = out[seen].mean() if seen.any() else 0.0
    return np.where(np.isfinite(out), out, 0.0)


# ---------------------------------------------------------------- the release


def _raw_reconstruction(doc: list, rec: Reconstruction) -> dict:
    """The file's own JSON object of `rec` (every field it holds, written back as is)."""
    for raw in doc:
        shots, points = raw.get("shots", {}), raw.get("points", {})
        if sorted(shots) == [s.name for s in rec.shots] and list(points) == rec.point_keys:
            return raw
    raise InputError(RECONSTRUCTION, "changed while the release was being written")


def _write_tracks(project: Path, rec, kept: set[str], edits, folder: Path) -> dict[str, set]:
    """tracks.csv of the kept points only (colour, and scale, zeroed where stripped); returns
    the features each shot's kept observations use."""
    observed: dict[str, set[int]] = {s.name: set() for s in rec.shots}
    if not (project / TRACKS).is_file():
        return observed
    lines = (project / TRACKS).read_text(encoding="utf-8").splitlines()
    header = lines[:1] if lines and lines[0].startswith(TRACKS_HEADER) else []
    colour = slice(6, 9) if header and not header[0].endswith("v0") else slice(5, 8)
    out = list(header)
    for line in lines[len(header) :]:
        parts = line.split("\t")
        if len(parts) < 8 or parts[0] not in observed or parts[1] not in kept:
            continue
        observed[parts[0]].add(int(parts[2]))
        if edits.drop_color:
            parts[colour] = ["0", "0", "0"]
        if edits.drop_shapes and colour.start == 6:
            parts[5] = "0"  # the feature's size
        out.append("\t".join(parts))
    atomic_write(folder / TRACKS, "\n".join(out) + "\n")
    return observed


def _write_features(source: Path, rec, observed: dict, edits, out: Path) -> None:
    """Each shot's features file without the stripped descriptors, shapes and colours."""
    out.mkdir()
    for shot in rec.shots:
        path = source / f"{shot.name}{FEATURES_SUFFIX}"
        if not path.is_file():
            continue
        found = read_features(path, FEATURE_ARRAYS)
        arrays = {k: np.array(v) for k, v in found.items() if v is not None}
        if edits.drop_shapes and "points" in arrays:
            arrays["points"][:, 2:] = 0
        if edits.drop_color and "colors" in arrays:
            arrays["colors"][:] = 0
        if edits.drop_descriptors:
            arrays.pop("descriptors", None)
        elif edits.observed_only and "descriptors" in arrays:
            used = np.zeros(len(arrays["descriptors"]), bool)
            used[[i for i in observed.get(shot.name, ()) if i < len(used)]] = True
            arrays["descriptors"][~used] = 0  # a zero row is read as no descriptor
        np.savez_compressed(out / f"{shot.name}{FEATURES_SUFFIX}", **arrays)


FEATURE_ARRAYS = (
    "points",
    "descriptors",
    "colors",
    "segmentations",
    "instances",
    "OPENSFM_FEATURES_VERSION",
)
PROJECTIONS = (
    "perspective",
    "simple_radial",
    "radial",
    "brown",
    "fisheye",
    "fisheye_opencv",
    "fisheye62",
    "fisheye624",
    "dual",
    *PANORAMA,
)
