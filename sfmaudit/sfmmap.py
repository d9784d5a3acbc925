"""SfmMap: what an attacker holds — points (xyz, colour, track, one descriptor), cameras, poses."""

from __future__ import annotations

import tempfile
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np
import pycolmap

from .colmap_io import ColmapModel, PointArrays, check_tracks
from .consistency import ORDER, KeypointCheck, check_notes, check_store
from .errors import InputError, shorten
from .features import FeatureStore, as_store, source_store
from .keypoints import ArrayKeypoints, OwnDescriptors, StoreKeypoints, store_keypoints
from .spill import chunks, frozen, read_into, release, spilled, write_at

if TYPE_CHECKING:
    from .source import MapSource


MAX_NAME_BYTES = 255  # longer names are no file name on common file systems
MAX_SIDE = 1 << 20  # pixels: a wider or taller camera is corrupt, not a panorama
WINDOW = 1 << 16  # descriptor rows read onto the heap at a time (8 MiB)


@dataclass(frozen=True)
class MapImage:
    """A registered image: its pose and name; `cam_from_world` is None once poses are stripped.

    `problem` says why the image cannot be attacked (its camera cannot project, its pose or name
    is unusable); such an image stays in the map, but has no photo and must not be scanned.
    `points2D_xy` / `points2D_point3D_ids` are its keypoints (views into the model's arrays).
    """

    image_id: int
    name: str
    camera_id: int
    cam_from_world: np.ndarray | None  # (3, 4) float64
    problem: str | None = None
    points2D_xy: np.ndarray | None = None  # (K, 2) float32, pixels
    points2D_point3D_ids: np.ndarray | None = None  # (K,) int64, -1: no 3D point


@dataclass(frozen=True)
class SfmMap:
    """Points with their attributes; a missing attribute (stripped or never there) is None."""

    point3D_ids: np.ndarray  # (N,) int64
    xyz: np.ndarray  # (N, 3) float64
    rgb: np.ndarray | None  # (N, 3) uint8
    track_offsets: np.ndarray  # (N + 1,) int64, CSR into the two arrays below
    track_image_ids: np.ndarray  # (E,) int64
    track_point2D_idxs: np.ndarray  # (E,) int64
    descriptors: np.ndarray | None  # (N, 128) uint8, one per point, from one track element
    cameras: dict[int, pycolmap.Camera]
    images: dict[int, MapImage]
    source: MapSource | None = None
    notes: tuple[str, ...] = field(default=())
    mean_reprojection_error: float | None = None  # pixels, over the points as loaded
    # Each image's keypoint shapes and descriptors (the feature store's), None when not shipped.
    keypoints: StoreKeypoints | ArrayKeypoints | None = None
    # Loaded to describe (`info`): the database's descriptors were checked, not read.
    descriptors_unread: bool = False
    # Whether each image's stored keypoints are the model's (consistency.py), by image id.
    keypoint_checks: Mapping[int, KeypointCheck] = field(default_factory=dict)
    # Each image's own observations' descriptors (kept when shapes are stripped), or None.
    own_descriptors: OwnDescriptors | None = None

    @property
    def num_points(self) -> int:
        """Number of 3D points."""
        return len(self.point3D_ids)

    @property
    def track_lengths(self) -> np.ndarray:
        """Observations per point."""
        return np.diff(self.track_offsets)

    @cached_property
    def element_point(self) -> np.ndarray:
        """Point index of every track element (computed once per map: re-identification and
        localisation ask for it at every camera)."""
        offsets = self.track_offsets
        out = spilled(int(offsets[-1]), np.int64)
        for part in chunks(self.num_points):
            lo, hi = offsets[part.start], offsets[part.stop]
            lengths = np.diff(offsets[part.start : part.stop + 1])
            out[lo:hi] = np.repeat(np.arange(part.start, part.stop), lengths)
            release(out[lo:hi])
        return frozen(out)

    def observations(self, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(point indices, keypoint indices, descriptors) of image `image_id`'s observations,
        each descriptor the observation's own where the map ships it (computed on this very
        image), else its point's; None for a map without descriptors."""
        elements = np.flatnonzero(np.asarray(self.track_image_ids) == image_id)
        points = np.asarray(self.element_point)[elements]
        idx = np.asarray(self.track_point2D_idxs)[elements]
        if self.descriptors is None:
            return points, idx, None
        descriptors = np.array(self.descriptors[points])
        own = None if self.own_descriptors is None else self.own_descriptors.read(image_id, idx)
        if own is not None:
            shipped = own.any(1)  # a zeroed row is one the release did not ship
            descriptors[shipped] = own[shipped]
        return points, idx, descriptors

    @property
    def attributes(self) -> tuple[str, ...]:
        """Point attributes present, in channel order: z always, D (SIFT), C (colour)."""
        if self.descriptors_unread:  # attacking it would leave out the descriptors it has
            raise RuntimeError("this map was loaded without its descriptors: describe only")
        return ("z",) + ("D",) * (self.descriptors is not None) + ("C",) * (self.rgb is not None)

    @cached_property
    def _photo_root(self) -> Path | None:
        """The photo folder, resolved once (a map's images ask for it one by one)."""
        if self.source is None or self.source.images_dir is None:
            return None
        return Path(self.source.images_dir).resolve()

    def photo_path(self, image: MapImage) -> Path | None:
        """The source photo of `image`, if the map came with one and the image is usable."""
        root = self._photo_root
        if image.problem is not None or root is None:
            return None
        path = (root / image.name).resolve()
        # Image names come from the (untrusted) model: never follow one out of the photo folder.
        return path if root in path.parents and path.is_file() else None


def _has_colour(rgb: np.ndarray) -> bool:
    """COLMAP always writes a colour; one shared value everywhere means it carries none."""
    for part in chunks(len(rgb)):
        if (rgb[part] != rgb[0]).any():
            return True
        release(rgb[part])
    return False


def _mean(values: np.ndarray) -> float:
    """Mean of a (spilled) array, chunk by chunk (NaN if empty)."""
    total = 0.0
    for part in chunks(len(values)):
        total += float(values[part].sum())
        release(values[part])
    return total / len(values) if len(values) else float("nan")


def choose_track_elements(offsets: np.ndarray, seed: int) -> np.ndarray:
    """One element index per point, uniform over its track and fixed by `seed`."""
    rng = np.random.default_rng(seed)
    out = spilled(len(offsets) - 1, np.int64)
    for part in chunks(len(out)):  # the generator's stream is the same drawn in chunks
        lo = offsets[part.start : part.stop + 1]
        lengths = np.diff(lo)
        u = rng.random(len(lengths))
        out[part] = lo[:-1] + np.minimum((u * lengths).astype(np.int64), np.maximum(lengths - 1, 0))
        release(out[part])
    return out


def camera_problem(camera: pycolmap.Camera) -> str | None:
    """Why `camera` cannot project a point into an image (None: it can)."""
    width, height = int(camera.width), int(camera.height)
    if width == 0 or height == 0 or max(width, height) > MAX_SIDE:
        return f"camera {camera.camera_id} is {width}x{height} pixels"
    params = np.asarray(camera.params, np.float64)
    if not np.isfinite(params).all():
        return f"camera {camera.camera_id} has non-finite parameters"
    focal = params[list(camera.focal_length_idxs())]
    if (focal <= 0).any():
        return f"camera {camera.camera_id} has focal length {focal.min():g}"
    return None


def _name(raw: bytes) -> tuple[str, str | None]:
    """An image name as text (undecodable bytes replaced), and why it is unusable, if it is."""
    try:
        name = raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("utf-8", errors="replace"), "name is not valid UTF-8"
    parts = name.replace("\\", "/").split("/")
    if not name:
        problem = "empty name"
    elif len(raw) > MAX_NAME_BYTES:
        problem = f"name of {len(raw)} bytes"
    elif "\0" in name:
        problem = "name holds a NUL byte"
    elif name.startswith(("/", "\\")) or ".." in parts or name[1:3] in (":/", ":\\"):
        problem = "name leaves the photo folder"
    else:
        problem = None
    return name, problem


def cam_from_world(quaternions: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """(M, 3, 4) world-to-camera matrices from COLMAP's (w, x, y, z) quaternions, normalised."""
    norm = np.linalg.norm(quaternions, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        w, x, y, z = (quaternions / norm).T
    rot = np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    ).transpose(2, 0, 1)
    return np.concatenate([rot, translations[:, :, None]], axis=2)


def _images(model: ColmapModel) -> dict[int, MapImage]:
    """The model's images with their poses, keypoints and, where unusable, the reason."""
    arrays = model.images
    poses = cam_from_world(arrays.quaternions, arrays.translations)
    posed = np.isfinite(poses).all(axis=(1, 2))  # a zero quaternion normalises to NaN
    camera_problems = {i: camera_problem(c) for i, c in model.cameras.items()}
    offsets, camera_ids = arrays.points2D_offsets, arrays.camera_ids.tolist()
    seen: dict[str, int] = {}
    out = {}
    for k, image_id in enumerate(arrays.image_ids.tolist()):
        camera_id = camera_ids[k]
        name, problem = _name(arrays.names[k])
        problem = problem or camera_problems[camera_id]
        problem = problem or (None if posed[k] else "pose is not finite")
        if problem is None and name in seen:
            problem = f"same name as image {seen[name]}"
        seen.setdefault(name, image_id)
        out[image_id] = MapImage(
            image_id,
            name,
            camera_id,
            poses[k] if posed[k] else None,
            problem,
            arrays.points2D_xy[offsets[k] : offsets[k + 1]],
            arrays.points2D_point3D_ids[offsets[k] : offsets[k + 1]],
        )
    return out


def _descriptors(
    features: FeatureStore | Path,
    points: PointArrays,
    names: dict[int, str],
    seed: int,
    unusable: frozenset[int] = frozenset(),
    gather: bool = True,
    misordered: frozenset[int] = frozenset(),
) -> tuple[np.ndarray | None, str | None]:
    """One SIFT descriptor per point from the feature store (or the database file `features`),
    or None with a note saying why; without `gather`, only checked against the model (an empty
    (0, 128) array when present).

    An image in `unusable` (a bad name, say) that the database lacks costs only its own
    observations: points take their descriptor from another element of their track; so does
    an image in `misordered`, whose database rows are not its observations' keypoints.
    """
    store = as_store(features)
    path = store.path
    by_name = store.image_ids()
    missing = {i for i, n in names.items() if n not in by_name}
    for image_id in sorted(missing - unusable):
        raise InputError(path, f"image '{names[image_id]}' of the model is not in the database")
    to_db = {i: by_name[n] for i, n in names.items() if i not in missing}
    counts = store.descriptor_counts(set(to_db.values()))  # checks every blob's size
    if not counts:
        return None, f"database {path.name} holds no SIFT descriptors"
    avoid = missing | set(misordered)
    chosen = _avoid(points, choose_track_elements(points.track_offsets, seed), avoid)
    image_of, kp_of = _chosen_keypoints(points, chosen)
    tops = _image_tops(path, image_of, kp_of, np.asarray(sorted(names), np.int64))
    for image_id in missing:  # seen by no other image: no descriptor to give (zeros)
        tops.pop(image_id, None)
    for image_id, (_, top) in tops.items():
        count = counts.get(to_db[image_id])
        if count is None:
            raise InputError(path, f"no descriptors for image '{names[image_id]}'")
        if top >= count:
            raise InputError(
                path,
                f"image '{names[image_id]}' has {count} descriptors, the model "
                f"references keypoint {top}",
            )
    if not gather:
        return np.zeros((0, 128), np.uint8), None
    grouped, spans = _group_by_image(image_of, {i: n for i, (n, _) in tops.items()})
    # Each image's chosen descriptors, in `grouped` order, into a scratch file (plain reads and
    # writes, not a mapping: a mapped read pulls its 64 KiB neighbourhood in with it).
    with tempfile.TemporaryFile(prefix="sfmaudit-descriptors-") as scratch:
        by_db = {to_db[i]: span for i, span in spans.items()}
        for db_id, table in store.iter_descriptors(sorted(by_db)):
            lo, hi = by_db[db_id]
            write_at(scratch, np.ascontiguousarray(table[kp_of[grouped[lo:hi]]]).data, lo * 128)
        release(kp_of)
        out = _in_point_order(scratch, grouped, spans, len(chosen))
    return out, None


def _in_point_order(
    scratch: BinaryIO, grouped: np.ndarray, spans: dict[int, tuple[int, int]], n: int
) -> np.ndarray:
    """The (n, 128) descriptors of the file `scratch` (rows in `grouped` order) by point,
    a window at a time: an image's points in a window are one run of the file (`grouped`
    keeps point order within an image), so each byte is read once and written once."""
    out = spilled((n, 128), np.uint8)
    parts = list(chunks(n, WINDOW))
    edges = [p.start for p in parts] + [n]
    runs: list[list[tuple[int, int]]] = [[] for _ in parts]  # per window: runs of the file
    for lo, hi in spans.values():
        cut = lo + np.searchsorted(grouped[lo:hi], edges)
        for w in np.flatnonzero(np.diff(cut)).tolist():
            runs[w].append((int(cut[w]), int(cut[w + 1])))
    for part, here in zip(parts, runs, strict=True):
        rows = np.empty((part.stop - part.start, 128), np.uint8)  # the window's, run by run
        view, at = memoryview(rows).cast("B"), 0
        for a, b in here:
            read_into(scratch, view[at * 128 : (at + b - a) * 128], a * 128)
            at += b - a
        if here:  # within the window's pages: each is faulted in once
            where = np.concatenate([grouped[a:b] for a, b in here])
            out[where] = rows[:at]
        release(out[part])
        release(grouped)
    return frozen(out)


def _chosen_keypoints(points: PointArrays, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image id and keypoint index of each point's chosen track element (-1: empty track)."""
    image_of, kp_of = spilled(len(chosen), np.int64), spilled(len(chosen), np.int64)
    last = max(len(points.track_image_ids) - 1, 0)
    for part in chunks(len(chosen)):
        has = np.diff(points.track_offsets[part.start : part.stop + 1]) > 0
        e = np.minimum(chosen[part], last)
        if len(points.track_image_ids):
            image_of[part] = np.where(has, points.track_image_ids[e], -1)
            kp_of[part] = np.where(has, points.track_point2D_idxs[e], -1)
        else:
            image_of[part] = kp_of[part] = -1
        for a in (image_of[part], kp_of[part], chosen[part]):
            release(a)
        release(points.track_image_ids)  # read at random: any page may have been touched
        release(points.track_point2D_idxs)
    return image_of, kp_of


def _runs(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stable order of `ids`, and the start and value of each run of equal ids in that order."""
    # Small non-negative ids (dense image indices) sort by radix in 16 bits: 5x faster.
    small = len(ids) and ids.min() >= 0 and ids.max() < 1 << 15
    order = np.argsort(ids.astype(np.int16) if small else ids, kind="stable")
    ordered = ids[order]
    starts = np.flatnonzero(np.diff(ordered, prepend=ordered[:1] - 1)) if len(ids) else order
    return order, starts, ordered[starts]


def spans(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The indices of the ranges [start, start + length), concatenated (CSR rows' elements)."""
    firsts = np.cumsum(lengths) - lengths
    return np.arange(int(lengths.sum())) + np.repeat(starts - firsts, lengths)


def dense_index(ids: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position of each of `values` in the sorted `ids`, and whether it is there at all."""
    if not len(ids):
        return np.zeros(len(values), np.int64), np.zeros(len(values), bool)
    dense = np.minimum(np.searchsorted(ids, values), len(ids) - 1)
    return dense, ids[dense] == values


def _image_tops(
    path: Path, image_of: np.ndarray, kp_of: np.ndarray, known: np.ndarray
) -> dict[int, tuple[int, int]]:
    """image_id -> (points whose chosen element it holds, largest keypoint index), by id;
    `known`: the model's image ids, sorted."""
    counts = np.zeros(len(known), np.int64)
    tops = np.full(len(known), -1, np.int64)
    for part in chunks(len(image_of)):
        ids = image_of[part]
        valid = ids >= 0
        dense, found = dense_index(known, ids[valid])
        if not found.all():
            image_id = int(ids[valid][~found][0])
            raise InputError(path, f"a track refers to image_id {image_id}, absent from the model")
        counts += np.bincount(dense, minlength=len(known))
        np.maximum.at(tops, dense, kp_of[part][valid])
        release(ids)
        release(kp_of[part])
    return {int(known[k]): (int(counts[k]), int(tops[k])) for k in np.flatnonzero(counts)}


def _group_by_image(
    image_of: np.ndarray, counts: dict[int, int]
) -> tuple[np.ndarray, dict[int, tuple[int, int]]]:
    """Point rows grouped by the image of their chosen element (a counting sort, chunk by
    chunk), and each image's span in that array; images not in `counts` are left out."""
    ids = np.asarray(sorted(counts), np.int64)
    sizes = np.asarray([counts[i] for i in ids.tolist()], np.int64)
    begin = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    cursor = begin[:-1].copy()
    grouped = spilled(int(begin[-1]), np.int64)
    for part in chunks(len(image_of)):
        chunk = image_of[part]
        dense, inside = dense_index(ids, chunk)  # ids are >= 0: an empty track (-1) is out
        rows = np.flatnonzero(inside)
        order, starts, values = _runs(dense[rows])
        if len(values):
            sizes_here = np.diff(np.append(starts, len(order)))
            rank = np.arange(len(order)) - np.repeat(starts, sizes_here)
            grouped[cursor[np.repeat(values, sizes_here)] + rank] = part.start + rows[order]
            cursor[values] += sizes_here
        release(grouped)
        release(chunk)
    spans = {int(i): (int(begin[k]), int(begin[k + 1])) for k, i in enumerate(ids.tolist())}
    return frozen(grouped), spans


def _avoid(points: PointArrays, chosen: np.ndarray, images: set[int]) -> np.ndarray:
    """`chosen` track elements, with those in `images` moved to the track's first other one."""
    if not images:
        return chosen
    bad = np.isin(points.track_image_ids, list(images))
    for point in np.flatnonzero(bad[chosen]):  # rare: only tracks through an unusable image
        lo, hi = points.track_offsets[point], points.track_offsets[point + 1]
        others = np.flatnonzero(~bad[lo:hi])
        if len(others):
            chosen[point] = lo + others[0]
    return chosen


def load_map(source: MapSource, seed: int = 0, *, read_descriptors: bool = True) -> SfmMap:
    """Read, read-only, the map `source` resolved to, with the reader that found it.

    `read_descriptors=False` (`info`): the descriptors are checked against the model but not
    read (a third of the load); such a map can be described, not attacked.
    """
    from .readers import reader_of  # the readers build on this module

    return reader_of(source).load(source, seed, read_descriptors)


def build_map(
    source: MapSource,
    model: ColmapModel,
    points: PointArrays,
    seed: int = 0,
    *,
    read_descriptors: bool = True,
) -> SfmMap:
    """The SfmMap of a reader's parsed model: checked, with its features store's descriptors
    and keypoint shapes (`model.path` names the files in errors)."""
    if points.point3D_ids.size == 0:
        raise InputError(model.path("points3D"), "empty model: no points")
    if len(model.images) == 0:
        raise InputError(model.path("images"), "no registered images")
    check_tracks(model.path("points3D"), points, model.images)
    images = _images(model)
    notes = []
    descriptors = keypoints = own = None
    checks: dict[int, KeypointCheck] = {}
    store = source_store(source)
    if store is None:
        notes.append("no database.db: the map has no descriptors")
    else:
        names = {i: im.name for i, im in images.items()}
        unusable = frozenset(i for i, im in images.items() if im.problem)
        usable = {i: im for i, im in images.items() if i not in unusable}
        ids = store.image_ids()
        # Checked first: an image whose rows are in another order must not lend points its
        # descriptors (looked up by keypoint index, they would be other keypoints').
        checks = check_store(store, {i: im for i, im in usable.items() if im.name in ids}, ids)
        misordered = frozenset(
            i for i, c in checks.items() if not c.usable and (c.reason or "").startswith(ORDER)
        )
        descriptors, note = _descriptors(
            store, points, names, seed, unusable, gather=read_descriptors, misordered=misordered
        )
        notes += [note] if note else []
        if descriptors is None:
            checks = {}
        else:
            notes += check_notes(checks, images)
            keypoints = store_keypoints(store, {i: im.name for i, im in usable.items()}, checks)
            aligned = {i: ids[im.name] for i, im in usable.items() if im.name in ids}
            own = OwnDescriptors(store, {i: d for i, d in aligned.items() if i not in misordered})
    rgb = points.rgb if _has_colour(points.rgb) else None
    if rgb is None:
        notes.append("all points share one colour: the map carries no colour")
    return SfmMap(
        point3D_ids=points.point3D_ids,
        xyz=points.xyz,
        rgb=rgb,
        track_offsets=points.track_offsets,
        track_image_ids=points.track_image_ids,
        track_point2D_idxs=points.track_point2D_idxs,
        descriptors=descriptors if read_descriptors else None,
        cameras=model.cameras,
        images=images,
        source=source,
        notes=tuple(notes),
        mean_reprojection_error=_mean(points.error),
        keypoints=keypoints,
        descriptors_unread=descriptors is not None and not read_descriptors,
        keypoint_checks=checks,
        own_descriptors=own if read_descriptors else None,
    )


def _unusable_note(sfm: SfmMap) -> list[str]:
    """One note on the images that cannot be attacked, naming the first."""
    bad = [im for _, im in sorted(sfm.images.items()) if im.problem is not None]
    if not bad:
        return []
    first = bad[0]
    return [
        f"{len(bad)} of {len(sfm.images)} images cannot be attacked (first: image "
        f"{first.image_id} '{shorten(first.name, 40)}': {first.problem})"
    ]


def _length_histogram(offsets: np.ndarray) -> np.ndarray:
    """Number of points of each track length, chunk by chunk."""
    out = np.zeros(1, np.int64)
    for part in chunks(len(offsets) - 1):
        counts = np.bincount(np.diff(offsets[part.start : part.stop + 1]))
        if len(counts) > len(out):
            out = np.concatenate([out, np.zeros(len(counts) - len(out), np.int64)])
        out[: len(counts)] += counts
    return out


def _length_stats(histogram: np.ndarray) -> dict:
    """Mean, median, min and max track length from their histogram (zeros without points)."""
    n = int(histogram.sum())
    if n == 0:
        return {"mean": 0.0, "median": 0.0, "min": 0, "max": 0}
    lengths = np.arange(len(histogram))
    below = np.cumsum(histogram)
    middle = [int(np.searchsorted(below, k, side="right")) for k in ((n - 1) // 2, n // 2)]
    present = np.flatnonzero(histogram)
    return {
        "mean": float((lengths * histogram).sum() / n),
        "median": float(sum(middle) / 2),
        "min": int(present[0]),
        "max": int(present[-1]),
    }


def map_facts(sfm: SfmMap) -> dict:
    """Plain facts about a map, for `info` and for reports."""
    histogram = _length_histogram(sfm.track_offsets)
    observations = int(sfm.track_offsets[-1] - sfm.track_offsets[0])
    models = Counter(f"{c.model.name} {c.width}x{c.height}" for c in sfm.cameras.values())
    photos = sum(sfm.photo_path(im) is not None for im in sfm.images.values())
    error = sfm.mean_reprojection_error
    facts = {
        "source": sfm.source.origin if sfm.source else None,
        "model_format": sfm.source.model_format if sfm.source else None,
        "points3D": sfm.num_points,
        "registered_images": len(sfm.images),
        "unusable_images": sum(im.problem is not None for im in sfm.images.values()),
        "cameras": len(sfm.cameras),
        "camera_models": dict(models),
        "attributes": {
            "color": sfm.rgb is not None,
            "descriptors": sfm.descriptors is not None or sfm.descriptors_unread,
            "keypoint_shapes": sfm.keypoints is not None,
            "photos": photos,
        },
        "track_length": _length_stats(histogram),
        "observations": observations,
        "mean_observations_per_image": float(observations / max(len(sfm.images), 1)),
        "mean_reprojection_error": None if error is None or not np.isfinite(error) else error,
        "notes": list(sfm.notes) + _unusable_note(sfm),
    }
    # What a reader or a features file says of itself (`facts()`: format, reconstructions,
    # tracks; the store's under "features"), its "notes" added to the map's.
    from .readers import reader_of  # the readers build on this module

    source = sfm.source
    describe = source is not None and getattr(reader_of(source), "facts", None)
    store = source_store(source) if getattr(source, "features", None) else None
    extra = [describe(sfm) if describe else {}]
    extra += [{"features": store.facts()}] if hasattr(store, "facts") else []
    for more in extra:
        notes = more.pop("notes", []) + more.get("features", {}).pop("notes", [])
        facts |= more
        facts["notes"] += notes
    return facts
