"""Localisation utility of a map variant: how well held-out photos still localise against it.

A map is released to localise cameras, so each stripped variant is also scored on what it still
does. A query is a registered image with a photo, treated as a photo the map has never seen:

1. Leave-one-out (`held_out_points`): the query's observations leave every track, points with
   fewer than two observations left are dropped, and each remaining point takes the descriptor
   of one of its remaining track elements (seeded). The query's own descriptors never reach the
   matcher. A subsampled variant only offers its own points.
2. The query's features (`QueryFeatureSource`): the keypoints and descriptors its database
   holds, where they pass the consistency check against the model (consistency.py; rescaled
   when the database is in pixels of another size). They are what that image contributed to
   the map, so no extraction and no guessed SIFT options stand between the map and its
   utility, and recall does not depend on how the photos were resized since. Otherwise SIFT
   on the photo exactly as COLMAP extracts it (`extract_query_features`: COLMAP's decoder,
   grey conversion, rescaling and uint8 RootSIFT bytes; bit-identical to the database's rows
   for the same options), with the map's options where the database reveals them
   (`sift_settings_from_database`), else COLMAP's defaults, then compared with the database's
   keypoints per image and scale range (a note says when they disagree). Extractions are
   cached per photo: N variants pay for one per query.
3. Mutual nearest neighbours with Lowe's ratio test (0.8, COLMAP's default), brute force on
   float32 unit vectors through BLAS (`match_descriptors`): exact and deterministic, 6-19x faster
   than OpenCV's brute force and 2-5x faster than faiss's exact search; FLANN only wins past
   ~40k points, and only approximately (bench/results/utility.md). No index could be shared between
   queries anyway: each sees its own held-out point set.
4. `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC at 12 px, hloc's and COLMAP's
   default, then refinement) with the camera's own intrinsics. A query counts as localised with
   at least MIN_INLIERS inliers; its pose is compared with the map's.

Recall thresholds (translation, rotation). With `scale` (metres per map unit) they are hloc's:
(0.25 m, 2°), (0.5 m, 5°), (5 m, 10°). Without it the map's units are arbitrary (SfM fixes no
gauge), so they are fractions of the scene extent, the median distance of the map's camera
centres to their centroid: (1 %, 2°), (2.5 %, 5°), (10 %, 10°). For a scene 25 m across that is
0.25 m, 0.63 m and 2.5 m, near hloc's fine and medium bins; in a 3 m room, 3 cm, 7.5 cm, 30 cm.
Recall is over every query tried; median errors are over the localised queries only. Every
query that misses the middle bin says why (`query_failure`): no features, too few keypoints,
matches or inliers, or a pose far from the map's despite its inliers, with the numbers.

Limits: the points keep the positions bundle adjustment gave them with the query's observations
(re-triangulating without it needs the mapper), so errors are a floor for a truly new photo.
Build the DescriptorSource once from the unstripped map and pass it to every variant.
"""

from __future__ import annotations

import functools
import time
from collections import Counter
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import pycolmap

from .consistency import SCALED
from .errors import InputError
from .features import FeatureStore, SiftSettings, as_store, source_store
from .keypoints import affine_frames, frame_scales, image_check
from .scores import check_photo_size, photo_size
from .sfmmap import SfmMap

RATIO = 0.8
RANSAC_MAX_ERROR_PX = 12.0
MIN_INLIERS = 12  # fewer is a guess, not a localisation (COLMAP's registration asks for 30)
METRIC_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))  # metres, degrees (hloc)
RELATIVE_THRESHOLDS = ((0.01, 2.0), (0.025, 5.0), (0.10, 10.0))  # fraction of extent, degrees
_MATCH_BLOCK_FLOATS = 1 << 23  # 32 MB similarity block, whatever the map's size
DEFAULT_SIFT = SiftSettings()  # COLMAP's extraction defaults
FAILURE_AT = 1  # the recall bin a failed query is judged by: the middle one, that compare ranks on
DISAGREE = 2.0  # an extraction this many times off the database's keypoint count or scale
STATS_SAMPLE = 8  # database images whose keypoint scales give its scale range


# ------------------------------------------------------------------ inputs


@dataclass(frozen=True, eq=False)
class Query:
    """A registered image used as a query: its camera, the map's pose for it and its photo."""

    image_id: int
    name: str
    camera: pycolmap.Camera
    cam_from_world: np.ndarray  # (3, 4) float64, the reference pose
    photo: Path | None  # None: its features come from the database only


def queries_from_map(
    sfm: SfmMap, count: int | None = None, seed: int = 0, held: Collection[int] = ()
) -> list[Query]:
    """Registered images with a pose and a photo or stored features (`held`, by image id):
    all, or a seeded sample of `count`."""
    found = []
    for image_id, image in sorted(sfm.images.items()):
        photo = sfm.photo_path(image)
        usable = photo is not None or (image_id in held and image.problem is None)
        if usable and image.cam_from_world is not None:
            camera = sfm.cameras[image.camera_id]
            found.append(Query(image_id, image.name, camera, image.cam_from_world, photo))
    if count is not None and count < len(found):
        pick = np.random.default_rng(seed).choice(len(found), count, replace=False)
        found = [found[i] for i in sorted(pick)]
    return found


class DescriptorSource(Protocol):
    """Descriptors of track elements, addressed by (model image_id, point2D_idx)."""

    def lookup(self, image_ids: np.ndarray, point2D_idxs: np.ndarray) -> np.ndarray:
        """(E, 128) uint8 descriptors of the E elements asked for."""
        ...


def _element_keys(image_ids: np.ndarray, point2D_idxs: np.ndarray) -> np.ndarray:
    """One int64 key per (image_id, point2D_idx)."""
    return (np.asarray(image_ids, np.int64) << 32) | np.asarray(point2D_idxs, np.int64)


@dataclass(frozen=True, eq=False)
class ArrayDescriptors:
    """A DescriptorSource held in memory, sorted by element key."""

    keys: np.ndarray  # (E,) int64, sorted
    descriptors: np.ndarray  # (E, 128) uint8, in key order

    @classmethod
    def from_elements(
        cls, image_ids: np.ndarray, point2D_idxs: np.ndarray, descriptors: np.ndarray
    ) -> ArrayDescriptors:
        """From aligned arrays, e.g. a TrainScene's track elements and `track_descriptors`."""
        keys = _element_keys(image_ids, point2D_idxs)
        order = np.argsort(keys, kind="stable")
        return cls(keys[order], np.ascontiguousarray(descriptors[order], np.uint8))

    def lookup(self, image_ids: np.ndarray, point2D_idxs: np.ndarray) -> np.ndarray:
        """(E, 128) uint8 descriptors of the elements asked for; ValueError if one is unknown."""
        keys = _element_keys(image_ids, point2D_idxs)
        at = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        if len(keys) and (not len(self.keys) or (self.keys[at] != keys).any()):
            raise ValueError("descriptor source lacks some track elements of the map")
        return self.descriptors[at]


def database_descriptors(
    sfm: SfmMap, database: FeatureStore | Path | None = None
) -> ArrayDescriptors | None:
    """Every track element's descriptor, read once from the map's feature store (read-only)."""
    store = as_store(database) if database else source_store(sfm.source)
    if store is None or sfm.descriptors is None:
        return None
    path = store.path
    by_name = store.image_ids()
    unique = np.unique(sfm.track_image_ids)
    to_db = np.zeros(len(unique), np.int64)
    for k, image_id in enumerate(unique.tolist()):
        image = sfm.images.get(image_id)
        if image is None:
            raise InputError(path, f"a track refers to image_id {image_id}, absent from the model")
        if image.name not in by_name:
            raise InputError(path, f"image '{image.name}' of the model is not in the database")
        to_db[k] = by_name[image.name]
    db_ids = to_db[np.searchsorted(unique, sfm.track_image_ids)]
    descs = store.element_descriptors(db_ids, sfm.track_point2D_idxs)
    return ArrayDescriptors.from_elements(sfm.track_image_ids, sfm.track_point2D_idxs, descs)


# ------------------------------------------------------------------ query features


def sift_settings_from_database(path: FeatureStore | Path, sample: int = 8) -> SiftSettings:
    """COLMAP defaults, corrected by what the stored keypoints of `sample` images reveal."""
    return as_store(path).extraction_settings(sample)


@dataclass(frozen=True, eq=False)
class QueryFeatures:
    """One query's SIFT: keypoints in the pixels of a `width` x `height` image (COLMAP
    convention), uint8 descriptors, and where they came from."""

    keypoints: np.ndarray  # (K, 2) float64
    descriptors: np.ndarray  # (K, 128) uint8
    width: int
    height: int
    seconds: float
    scales: np.ndarray | None = None  # (K,) keypoint scales in those pixels, where known
    origin: str = "extracted"  # or "database": the image's own stored features
    note: str | None = None  # how they were adjusted, or why the database's were not used


@functools.lru_cache(maxsize=4)
def _extractor(settings: SiftSettings, max_keypoints: int) -> pycolmap.FeatureExtractor:
    """One CPU SIFT extractor per setting, created quietly."""
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2  # COLMAP announces every extractor it creates
    try:
        return pycolmap.FeatureExtractor.create(
            settings.options(max_keypoints), pycolmap.Device.cpu
        )
    finally:
        pycolmap.logging.minloglevel = before


@functools.lru_cache(maxsize=256)  # ~0.6 MB per photo at 4096 keypoints
def _extract(
    photo: str, mtime_ns: int, settings: SiftSettings, max_keypoints: int
) -> QueryFeatures:
    """Uncached body of extract_query_features; the mtime invalidates an edited photo."""
    start = time.perf_counter()
    bitmap = pycolmap.Bitmap.read(photo, False)
    if bitmap is None:
        raise InputError(photo, "cannot read the photo")
    width, height = bitmap.width, bitmap.height
    limit = settings.options(max_keypoints).eff_max_image_size()
    if max(width, height) > limit:
        # COLMAP's reader: shrink to fit, extract, scale the keypoints back to the photo.
        shrink = max(width, height) / limit
        bitmap.rescale(round(width / shrink), round(height / shrink))
    keypoints, descriptors = _extractor(settings, max_keypoints).extract(bitmap)
    rows = np.array([(k.x, k.y, k.compute_scale()) for k in keypoints], np.float64).reshape(-1, 3)
    descs = np.ascontiguousarray(descriptors.data, np.uint8).reshape(-1, 128)
    if len(rows) > max_keypoints:
        # COLMAP caps whole octaves, so it can return more; keep the largest scales, as it means to.
        keep = np.sort(np.argsort(-rows[:, 2], kind="stable")[:max_keypoints])
        rows, descs = rows[keep], descs[keep]
    back = width / bitmap.width
    xy = rows[:, :2] * [back, height / bitmap.height]
    return QueryFeatures(xy, descs, width, height, time.perf_counter() - start, rows[:, 2] * back)


def extract_query_features(
    photo: Path, settings: SiftSettings = DEFAULT_SIFT, max_keypoints: int = 4096
) -> QueryFeatures:
    """SIFT of `photo` as COLMAP extracts it (at most `max_keypoints`), cached per photo."""
    try:
        mtime = Path(photo).stat().st_mtime_ns
        check_photo_size(photo, photo_size(photo))  # a decompression bomb is never decoded
    except OSError as e:
        raise InputError(photo, f"cannot read the photo ({e.strerror})") from None
    return _extract(str(photo), mtime, settings, max_keypoints)


@dataclass(frozen=True)
class StoreStats:
    """What the database's features look like, to judge an extraction by (model pixels)."""

    keypoints: float  # median keypoints per image
    scale_low: float  # 5th percentile of the keypoint scales (SIFT's first octave), 0: unknown


def store_stats(sfm: SfmMap, store: FeatureStore, db_ids: dict[int, int]) -> StoreStats | None:
    """Keypoints per image over the images `db_ids` (map id -> store id) and the smallest
    scales of the STATS_SAMPLE with the most, in model pixels (None: nothing to measure)."""
    counts = store.keypoint_counts()
    held = {i: counts.get(d, 0) for i, d in db_ids.items() if counts.get(d, 0)}
    if not held:
        return None
    sample = sorted(held, key=lambda i: -held[i])[:STATS_SAMPLE]
    rows = store.keypoints({db_ids[i] for i in sample})
    scales = []
    for image_id in sample:
        kp = rows.get(db_ids[image_id])
        if kp is not None and kp.shape[1] in (4, 6) and len(kp):
            check = image_check(sfm, image_id, kp, sfm.keypoint_checks)
            if check.usable:
                scales.append(frame_scales(affine_frames(kp)) * check.scale[0])
    low = float(np.quantile(np.concatenate(scales), 0.05)) if scales else 0.0
    return StoreStats(float(np.median(list(held.values()))), low)


def disagreement(
    feats: QueryFeatures, camera: pycolmap.Camera, stats: StoreStats | None, max_keypoints: int
) -> str | None:
    """Why an extraction does not look like the database's features, or None."""
    if stats is None:
        return None
    why = []
    expected = min(stats.keypoints, max_keypoints)
    if not expected / DISAGREE <= len(feats.keypoints) <= expected * DISAGREE:
        why.append(
            f"{len(feats.keypoints):,} keypoints against the database's {expected:,.0f} per image"
        )
    if feats.scales is not None and len(feats.scales) and stats.scale_low > 0:
        low = float(np.quantile(feats.scales, 0.05)) * camera.width / feats.width
        if not stats.scale_low / DISAGREE <= low <= stats.scale_low * DISAGREE:
            why.append(f"smallest scales {low:.2g} px against the database's {stats.scale_low:.2g}")
    if not why:
        return None
    return "extraction disagrees with the database (" + "; ".join(why) + "): other SIFT options?"


@dataclass(eq=False)
class QueryFeatureSource:
    """Where each query's features come from: the image's stored keypoints and descriptors
    where its database holds them and they are the model's, else SIFT on its photo.

    Made once from the unstripped map and shared by every variant: each variant localises the
    same query features.
    """

    sfm: SfmMap
    store: FeatureStore | None
    db_ids: dict[int, int]  # map image id -> store id of every image the store names
    sift: SiftSettings = DEFAULT_SIFT
    max_keypoints: int = 4096

    @classmethod
    def extracting(
        cls, sfm: SfmMap, sift: SiftSettings = DEFAULT_SIFT, max_keypoints: int = 4096
    ) -> QueryFeatureSource:
        """A source that extracts every query from its photo (no database features)."""
        return cls(sfm, None, {}, sift, max_keypoints)

    @classmethod
    def of_map(
        cls, sfm: SfmMap, sift: SiftSettings | None = None, max_keypoints: int = 4096
    ) -> QueryFeatureSource:
        """The map's feature store (if any) first, its photos for the rest; `sift`: the
        options of an extraction (default: those the store reveals)."""
        store = source_store(sfm.source)
        if store is None or sfm.descriptors is None:
            return cls.extracting(sfm, sift or DEFAULT_SIFT, max_keypoints)
        by_name = store.image_ids()
        ids = {i: by_name[im.name] for i, im in sfm.images.items() if im.name in by_name}
        return cls(sfm, store, ids, sift or store.extraction_settings(), max_keypoints)

    def held(self) -> set[int]:
        """Image ids whose stored features pass the consistency check (as far as loaded)."""
        checks = self.sfm.keypoint_checks
        return {i for i in self.db_ids if i not in checks or checks[i].usable}

    @functools.cached_property
    def stats(self) -> StoreStats | None:
        """The database's keypoint statistics, measured on first use (an extraction)."""
        return None if self.store is None else store_stats(self.sfm, self.store, self.db_ids)

    def features(self, query: Query) -> QueryFeatures:
        """The query's features; InputError says why it has none (no photo, a bad photo)."""
        refused = None
        if query.image_id in self.db_ids:
            found, refused = self._stored(query)
            if found is not None:
                return found
        if query.photo is None:
            raise InputError(query.name, refused or "no photo and no stored features")
        feats = extract_query_features(query.photo, self.sift, self.max_keypoints)
        notes = (refused, disagreement(feats, query.camera, self.stats, self.max_keypoints))
        note = "; ".join(n for n in notes if n) or None
        return QueryFeatures(
            _camera_keypoints(feats, query),
            feats.descriptors,
            query.camera.width,
            query.camera.height,
            feats.seconds,
            None if feats.scales is None else feats.scales * query.camera.width / feats.width,
            "extracted",
            note,
        )

    def _stored(self, query: Query) -> tuple[QueryFeatures | None, str | None]:
        """The image's stored features in its camera's pixels, or None and why not."""
        start = time.perf_counter()
        try:
            kp, desc = self.store.image_features(self.db_ids[query.image_id])
        except InputError as e:  # a table it lacks: the photo may still serve
            return None, f"database features unreadable: {e.problem}"
        if kp is None or desc is None or not len(kp) or len(kp) != len(desc):
            return None, "the database holds no features for it"
        check = image_check(self.sfm, query.image_id, kp, self.sfm.keypoint_checks)
        if not check.usable:
            return None, f"database features refused: {check.reason}"
        shipped = desc.any(1)  # rows a strip zeroed carry nothing to match
        kp = kp[shipped]
        sx, sy = check.scale
        scales = frame_scales(affine_frames(kp)) * sx if kp.shape[1] in (4, 6) else None
        note = (
            f"rescaled ×{sx:.3g} from originals of another size" if check.status == SCALED else None
        )
        return QueryFeatures(
            kp[:, :2].astype(np.float64) * [sx, sy],
            np.ascontiguousarray(desc[shipped]),
            query.camera.width,
            query.camera.height,
            time.perf_counter() - start,
            scales,
            "database",
            note,
        ), None


# ------------------------------------------------------------------ matching and pose


def held_out_points(
    sfm: SfmMap, image_id: int, rng: np.random.Generator, element_point: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points still seen twice without `image_id`, and (image_id, point2D_idx) of one other view."""
    if element_point is None:
        element_point = sfm.element_point
    others = np.flatnonzero(sfm.track_image_ids != image_id)
    counts = np.bincount(element_point[others], minlength=sfm.num_points)
    points = np.flatnonzero(counts >= 2)
    starts = np.cumsum(counts) - counts  # the kept elements of each point are contiguous
    u = rng.random(len(points))
    pick = starts[points] + np.minimum((u * counts[points]).astype(np.int64), counts[points] - 1)
    chosen = others[pick]
    return points, sfm.track_image_ids[chosen], sfm.track_point2D_idxs[chosen]


def _unit(descriptors: np.ndarray) -> np.ndarray:
    """float32 rows scaled to unit length."""
    out = descriptors.astype(np.float32)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-6)
    return out


def match_descriptors(query: np.ndarray, points: np.ndarray, ratio: float = RATIO) -> np.ndarray:
    """(M, 2) pairs (query row, point row): mutual nearest neighbours passing the ratio test."""
    if len(query) == 0 or len(points) == 0:
        return np.zeros((0, 2), np.int64)
    q, p = _unit(query), _unit(points)
    best = np.full(len(q), -np.inf, np.float32)
    second = np.full(len(q), -np.inf, np.float32)
    best_at = np.zeros(len(q), np.int64)
    rows = np.arange(len(q))
    step = max(1, _MATCH_BLOCK_FLOATS // len(q))
    for lo in range(0, len(p), step):
        sim = q @ p[lo : lo + step].T
        top = sim.argmax(1)
        top_sim = sim[rows, top]
        sim[rows, top] = -np.inf
        runner = sim.max(1) if sim.shape[1] > 1 else np.full(len(q), -np.inf, np.float32)
        # Merge this block's top two into the running top two.
        new_best = top_sim > best
        second = np.where(new_best, np.maximum(best, runner), np.maximum(second, top_sim))
        best_at = np.where(new_best, lo + top, best_at)
        best = np.where(new_best, top_sim, best)
    dist1 = np.sqrt(np.maximum(2 - 2 * best, 0))
    dist2 = np.sqrt(np.maximum(2 - 2 * second, 0))  # -inf similarity: no runner-up, always passes
    passed = np.flatnonzero(dist1 < ratio * dist2)
    # The mutual check only needs the points some query chose: a (K, <=K) product, not (K, N).
    chosen, slot = np.unique(best_at[passed], return_inverse=True)
    back = (q @ p[chosen].T).argmax(0) if len(chosen) else np.zeros(0, np.int64)
    keep = passed[back[slot] == passed]
    return np.stack([keep, best_at[keep]], 1)


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Rotation error (degrees) and camera-centre distance between two cam_from_world (3, 4)."""
    r_est, r_true = estimate[:, :3], truth[:, :3]
    cos = (np.trace(r_est @ r_true.T) - 1) / 2
    centre_est = -r_est.T @ estimate[:, 3]
    centre_true = -r_true.T @ truth[:, 3]
    angle = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return angle, float(np.linalg.norm(centre_est - centre_true))


def scene_extent(sfm: SfmMap) -> float:
    """Median distance of the map's camera centres to their centroid (map units)."""
    poses = [im.cam_from_world for im in sfm.images.values() if im.cam_from_world is not None]
    if not poses:
        return 0.0
    centres = np.array([-p[:, :3].T @ p[:, 3] for p in poses])
    return float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))


def metric_scale(sfm: SfmMap, true_cam_from_world: dict[str, np.ndarray]) -> float:
    """Metres per map unit: spread of the true camera centres over the map's, by image name."""
    est, ref = [], []
    for image in sfm.images.values():
        true = true_cam_from_world.get(image.name)
        if true is not None and image.cam_from_world is not None:
            est.append(-image.cam_from_world[:, :3].T @ image.cam_from_world[:, 3])
            ref.append(-true[:, :3].T @ true[:, 3])
    if len(est) < 2:
        raise ValueError("fewer than two images with a true pose: no scale")
    est, ref = np.array(est), np.array(ref)
    return float(np.linalg.norm(ref - ref.mean(0)) / np.linalg.norm(est - est.mean(0)))


def _estimate_pose(
    xy: np.ndarray, xyz: np.ndarray, camera: pycolmap.Camera, seed: int
) -> tuple[np.ndarray | None, int]:
    """cam_from_world (3, 4) and inlier count from 2D-3D matches, (None, 0) on failure."""
    if len(xy) < 4:
        return None, 0
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = RANSAC_MAX_ERROR_PX
    options.ransac.random_seed = seed
    result = pycolmap.estimate_and_refine_absolute_pose(xy, xyz, camera, options)
    if result is None:
        return None, 0
    return np.asarray(result["cam_from_world"].matrix(), np.float64), int(result["num_inliers"])


# ------------------------------------------------------------------ results


@dataclass(frozen=True)
class PoseThreshold:
    """A recall bin: translation (map units) and rotation below which a pose is correct."""

    translation: float
    rotation_deg: float
    label: str  # "0.25 m, 2°" or "1% of extent, 2°"


def thresholds(extent: float, scale: float | None) -> tuple[PoseThreshold, ...]:
    """hloc's metric bins with `scale` (metres per map unit), else fractions of `extent`."""
    if scale is not None:
        return tuple(
            PoseThreshold(m / scale, deg, f"{m:g} m, {deg:g}°") for m, deg in METRIC_THRESHOLDS
        )
    return tuple(
        PoseThreshold(f * extent, deg, f"{f:.1%} of extent, {deg:g}°".replace(".0%", "%"))
        for f, deg in RELATIVE_THRESHOLDS
    )


@dataclass(frozen=True)
class QueryResult:
    """One query against one variant; errors are None when it did not localise."""

    image_id: int
    name: str
    points: int  # matchable after leave-one-out
    keypoints: int
    matches: int
    inliers: int
    rotation_deg: float | None
    translation: float | None  # map units
    seconds: float  # leave-one-out, matching and pose; getting the features is counted apart
    features: str = "extracted"  # "database", "extracted" or "none"
    features_note: str | None = None  # how the features were adjusted, or why the database's
    problem: str | None = None  # why the query had no features at all

    @property
    def localised(self) -> bool:
        """Whether a pose with enough inliers came back."""
        return self.rotation_deg is not None


# A failure's kind -> how a variant's line says it when most queries fail that way.
FAILURES = {
    "variant": "the variant cannot localise",
    "features": "no features",
    "keypoints": "too few keypoints",
    "matches": "too few matches",
    "inliers": "too few inliers",
    "pose": "pose far from the stored one",
}


def _distance(value: float, scale: float | None, extent: float) -> str:
    """A map distance in metres (with a scale) or as a share of the scene extent."""
    if scale is not None:
        return f"{value * scale:.3g} m"
    return f"{value / extent:.1%} of extent" if extent > 0 else f"{value:.3g} units"


def query_failure(
    r: QueryResult, bin_: PoseThreshold, scale: float | None, extent: float
) -> tuple[str, str] | None:
    """(kind, why with the numbers) of a query outside `bin_`, None if it is within."""
    if r.problem is not None:
        return "features", r.problem
    extracted = f"; {r.features_note}" if r.features_note and r.features == "extracted" else ""
    if r.keypoints < MIN_INLIERS:
        return "keypoints", f"too few keypoints ({r.keypoints}){extracted}"
    if r.matches < MIN_INLIERS:
        return "matches", f"too few matches ({r.matches} of {r.keypoints:,} keypoints){extracted}"
    if not r.localised:
        return "inliers", (
            f"too few inliers ({r.inliers} of {r.matches} matches, {MIN_INLIERS} needed)"
        )
    if r.translation <= bin_.translation and r.rotation_deg <= bin_.rotation_deg:
        return None
    return "pose", (
        f"pose far from the stored one despite {r.inliers} inliers ({r.rotation_deg:.2g}°, "
        f"{_distance(r.translation, scale, extent)} off; within {bin_.label} counts)"
    )


def _failure_numbers(kind: str, failed: list[QueryResult], scale, extent) -> str:
    """The medians that say how far the queries failing one way fell short."""
    med = lambda values: float(np.median(values))  # noqa: E731
    if kind == "keypoints":
        return f"median {med([r.keypoints for r in failed]):.0f} keypoints"
    if kind == "matches":
        return (
            f"median {med([r.matches for r in failed]):.0f} matches of "
            f"{med([r.keypoints for r in failed]):,.0f} keypoints"
        )
    if kind == "inliers":
        return (
            f"median {med([r.inliers for r in failed]):.0f} inliers of "
            f"{med([r.matches for r in failed]):.0f} matches"
        )
    if kind == "pose":
        off = _distance(med([r.translation for r in failed]), scale, extent)
        return (
            f"median {med([r.rotation_deg for r in failed]):.2g}° and {off} off with "
            f"{med([r.inliers for r in failed]):.0f} inliers"
        )
    return failed[0].problem or ""


def _finite(x: float | None, digits: int = 6) -> float | None:
    """JSON-safe float to `digits` significant digits: None for missing, NaN or infinite."""
    return None if x is None or not np.isfinite(x) else float(f"{x:.{digits}g}")


def _median(values: list[float]) -> float | None:
    """Median, None when empty."""
    return float(np.median(values)) if values else None


@dataclass(frozen=True)
class Utility:
    """How well one map variant localises the queries, and what the variant keeps."""

    points: int
    observations: int
    descriptors: bool
    reason: str | None  # why the variant cannot localise at all, else None
    scale: float | None  # metres per map unit, if known
    extent: float  # map units
    thresholds: tuple[PoseThreshold, ...]
    results: tuple[QueryResult, ...]
    extract_seconds: float  # mean seconds to get a query's features (SIFT paid once, cached)

    @property
    def tried(self) -> int:
        """Queries tried."""
        return len(self.results)

    @property
    def localised(self) -> int:
        """Queries that got a pose."""
        return sum(r.localised for r in self.results)

    @property
    def recall(self) -> tuple[float, ...]:
        """Fraction of the tried queries within each threshold."""
        return tuple(
            sum(
                r.localised and r.translation <= t.translation and r.rotation_deg <= t.rotation_deg
                for r in self.results
            )
            / max(self.tried, 1)
            for t in self.thresholds
        )

    @property
    def failures(self) -> list[tuple[str, str] | None]:
        """Per query: (kind, why) outside the FAILURE_AT bin, None within it."""
        if self.reason is not None:
            return [("variant", self.reason)] * self.tried
        bin_ = self.thresholds[FAILURE_AT]
        return [query_failure(r, bin_, self.scale, self.extent) for r in self.results]

    @property
    def failure_kind(self) -> str | None:
        """The way most queries failed, if most did (None where the variant cannot localise
        at all: its own reason says why)."""
        kinds = Counter(f[0] for f in self.failures if f is not None)
        if self.reason is not None or not kinds:
            return None
        kind, count = kinds.most_common(1)[0]
        return kind if 2 * count > self.tried else None

    @property
    def failure_note(self) -> str | None:
        """'5 of 6 queries: too few matches (median 3 matches of 1,817 keypoints)' when most
        queries fail one way."""
        kind = self.failure_kind
        if kind is None:
            return None
        failed = [r for r, f in zip(self.results, self.failures, strict=True) if f and f[0] == kind]
        numbers = _failure_numbers(kind, failed, self.scale, self.extent)
        return f"{len(failed)} of {self.tried} queries: {FAILURES[kind]} ({numbers})"

    @property
    def median_rotation_deg(self) -> float | None:
        """Median rotation error of the localised queries."""
        return _median([r.rotation_deg for r in self.results if r.localised])

    @property
    def median_translation(self) -> float | None:
        """Median camera-centre error of the localised queries (map units)."""
        return _median([r.translation for r in self.results if r.localised])

    @property
    def median_translation_rel(self) -> float | None:
        """Median camera-centre error as a fraction of the scene extent."""
        med = self.median_translation
        return None if med is None or self.extent <= 0 else med / self.extent

    @property
    def seconds_per_query(self) -> float:
        """Mean seconds of leave-one-out, matching and pose per query."""
        return float(np.mean([r.seconds for r in self.results])) if self.results else 0.0

    def notes(self) -> list[str]:
        """Each distinct note on the queries' features, with how many queries it concerns."""
        found = Counter(r.features_note for r in self.results if r.features_note)
        return [f"{n} of {self.tried} queries: {text}" for text, n in sorted(found.items())]

    def to_dict(self) -> dict:
        """JSON-ready: no NaN or infinity, missing values are None."""
        scale = self.scale
        med = self.median_translation
        failures = self.failures
        return {
            "points": self.points,
            "observations": self.observations,
            "descriptors": self.descriptors,
            "reason": self.reason,
            "queries_tried": self.tried,
            "queries_localised": self.localised,
            "recall": [
                {
                    "label": t.label,
                    "translation": _finite(t.translation),
                    "translation_m": _finite(None if scale is None else t.translation * scale),
                    "translation_rel": _finite(
                        t.translation / self.extent if self.extent else None
                    ),
                    "rotation_deg": t.rotation_deg,
                    "recall": _finite(r),
                }
                for t, r in zip(self.thresholds, self.recall, strict=True)
            ],
            "median_rotation_deg": _finite(self.median_rotation_deg),
            "median_translation": _finite(med),
            "median_translation_m": _finite(None if med is None or scale is None else med * scale),
            "median_translation_rel": _finite(self.median_translation_rel),
            "seconds_per_query": _finite(self.seconds_per_query, 4),
            "extract_seconds_per_query": _finite(self.extract_seconds, 4),
            "scene_extent": _finite(self.extent),
            "scale": _finite(scale),
            "features": dict(sorted(Counter(r.features for r in self.results).items())),
            "failures": dict(sorted(Counter(f[0] for f in failures if f is not None).items())),
            "failure_note": self.failure_note,
            "failure_reason": None if self.failure_kind is None else FAILURES[self.failure_kind],
            "notes": self.notes(),
            "per_query": [
                {
                    "image_id": r.image_id,
                    "name": r.name,
                    "features": r.features,
                    "features_note": r.features_note,
                    "points": r.points,
                    "keypoints": r.keypoints,
                    "matches": r.matches,
                    "inliers": r.inliers,
                    "rotation_deg": _finite(r.rotation_deg),
                    "translation": _finite(r.translation),
                    "failure": None if f is None else {"kind": f[0], "why": f[1]},
                    "seconds": _finite(r.seconds, 4),
                }
                for r, f in zip(self.results, failures, strict=True)
            ],
        }


# ------------------------------------------------------------------ evaluation


def _camera_keypoints(feats: QueryFeatures, query: Query) -> np.ndarray:
    """Keypoints in the camera's pixels: a photo resized since mapping is scaled back."""
    cam = query.camera
    if (feats.width, feats.height) == (cam.width, cam.height):
        return feats.keypoints
    sx, sy = cam.width / feats.width, cam.height / feats.height
    if abs(sx / sy - 1) > 0.01:
        raise InputError(
            query.photo,
            f"photo is {feats.width}x{feats.height}, its camera {cam.width}x{cam.height}",
        )
    return feats.keypoints * [sx, sy]


def _localise(
    sfm: SfmMap,
    query: Query,
    feats: QueryFeatures,
    source: DescriptorSource,
    element_point: np.ndarray,
    seed: int,
) -> QueryResult:
    """Leave the query out of the map, match its features and compare the pose with the map's
    (`feats`: in the query camera's pixels)."""
    start = time.perf_counter()
    rng = np.random.default_rng([seed, query.image_id])  # independent of query order
    points, image_ids, point2D_idxs = held_out_points(sfm, query.image_id, rng, element_point)
    matches = match_descriptors(feats.descriptors, source.lookup(image_ids, point2D_idxs))
    xy = feats.keypoints[matches[:, 0]]
    pose, inliers = _estimate_pose(xy, sfm.xyz[points[matches[:, 1]]], query.camera, seed)
    rot = trans = None
    if pose is not None and inliers >= MIN_INLIERS:
        rot, trans = pose_errors(pose, query.cam_from_world)
    return QueryResult(
        query.image_id,
        query.name,
        len(points),
        len(feats.descriptors),
        len(matches),
        inliers,
        rot,
        trans,
        time.perf_counter() - start,
        feats.origin,
        feats.note,
    )


def _unusable(sfm: SfmMap, descriptors: DescriptorSource | None) -> str | None:
    """Why the variant cannot localise with SIFT at all, or None."""
    if sfm.descriptors is None:
        return "the variant has no SIFT descriptors: nothing to match a photo against"
    if descriptors is None:
        return "no descriptor source: the query's own descriptors could not be held out"
    return None


def evaluate_utility(
    sfm: SfmMap,
    queries: Sequence[Query],
    descriptors: DescriptorSource | None,
    *,
    scale: float | None,
    seed: int,
    sift: SiftSettings = DEFAULT_SIFT,
    max_keypoints: int = 4096,
    features: QueryFeatureSource | None = None,
) -> Utility:
    """Localise every query against `sfm` with itself held out; recall, errors and timings.

    `features`: where the queries' features come from (default: SIFT on each photo with
    `sift`, at most `max_keypoints`).
    """
    if scale is not None and not scale > 0:
        raise ValueError(f"scale must be positive metres per map unit, got {scale}")
    features = features or QueryFeatureSource.extracting(sfm, sift, max_keypoints)
    extent = scene_extent(sfm)
    reason = _unusable(sfm, descriptors)
    results = []
    extract = []
    element_point = sfm.element_point
    for query in queries:
        if reason is not None:
            results.append(
                QueryResult(query.image_id, query.name, 0, 0, 0, 0, None, None, 0.0, "none")
            )
            continue
        try:
            feats = features.features(query)
        except InputError as e:
            results.append(_featureless(query, e.problem))
            continue
        extract.append(feats.seconds)
        results.append(_localise(sfm, query, feats, descriptors, element_point, seed))
    return Utility(
        points=sfm.num_points,
        observations=int(sfm.track_offsets[-1]),
        descriptors=sfm.descriptors is not None,
        reason=reason,
        scale=scale,
        extent=extent,
        thresholds=thresholds(extent, scale),
        results=tuple(results),
        extract_seconds=float(np.mean(extract)) if extract else 0.0,
    )


def _featureless(query: Query, problem: str) -> QueryResult:
    """The result of a query that got no features (an unreadable or oversized photo)."""
    return QueryResult(
        query.image_id, query.name, 0, 0, 0, 0, None, None, 0.0, "none", None, problem
    )


# ------------------------------------------------------------------ every variant of a plan


def variant_utilities(
    sfm: SfmMap,
    variants: Sequence,
    image_ids: Sequence[int],
    *,
    scale: float | None,
    queries: int | None,
    seed: int,
) -> list[Utility]:
    """Utility of each variant (`plan.Variant`s of `sfm`) on the same queries.

    Queries: the scored cameras `image_ids`, or a seeded sample of `queries` of the map's
    registered images with a photo or stored features. One descriptor source and one feature
    source, from the unstripped map's database, serve every variant, so each query's features
    are read or extracted once.
    """
    features = QueryFeatureSource.of_map(sfm)
    chosen = queries_from_map(sfm, None, seed, features.held())
    if queries is None:
        wanted = set(image_ids)
        chosen = [q for q in chosen if q.image_id in wanted]
    elif queries < len(chosen):
        pick = np.random.default_rng(seed).choice(len(chosen), queries, replace=False)
        chosen = [chosen[i] for i in sorted(pick)]
    source = database_descriptors(sfm)
    return [
        evaluate_utility(v.sfm, chosen, source, scale=scale, seed=seed, features=features)
        for v in variants
    ]
