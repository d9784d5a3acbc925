"""Keypoint geometry as COLMAP stores it, and pasting decoded patches through it.

A COLMAP database keeps each keypoint's affine shape (6 columns: x, y, a11, a12, a21, a22; the
older 4-column form: x, y, scale, orientation). The 2×2 matrix maps the descriptor's canonical
frame (in keypoint scales) into image pixels; the descriptor decoder was trained on patches
sampled through exactly this matrix, so pasting its output back needs nothing else.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .consistency import KeypointCheck, check_image
from .errors import InputError
from .features import FeatureStore, as_store

SUPPORT = 12.0  # patch side in keypoint scales: SIFT's 4×4 bins of 3 scales each
PATCH = 12  # decoded patch samples per side
FALLOFF = 0.35  # paste weight: a Gaussian of this share of the support (bench/decoder.py)
SCALE_POWER = 1.0  # and (scale / median scale) ** -SCALE_POWER: fine keypoints win overlaps
MAX_SIDE = 2.5 * PATCH  # px a patch spans at most where it is pasted (paste_pyramid)


def affine_frames(keypoints: np.ndarray) -> np.ndarray:
    """(N, 2, 2) affine shape of COLMAP keypoints with 4 or 6 columns."""
    kp = np.asarray(keypoints, np.float64)
    if kp.ndim != 2 or kp.shape[1] not in (4, 6):
        raise ValueError(f"keypoints need 4 or 6 columns, got shape {kp.shape}")
    if kp.shape[1] == 6:
        return kp[:, 2:6].reshape(-1, 2, 2)
    scale, angle = kp[:, 2], kp[:, 3]
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    return np.stack([np.stack([c, -s], 1), np.stack([s, c], 1)], 1)


def frame_scales(frames: np.ndarray) -> np.ndarray:
    """Isotropic scale of each frame (sqrt |det|), in pixels."""
    return np.sqrt(np.abs(np.linalg.det(frames)))


def frame_angles(frames: np.ndarray) -> np.ndarray:
    """COLMAP orientation (radians) of each frame: the turn of its x axis."""
    return np.arctan2(frames[:, 1, 0], frames[:, 0, 0])


def angular_error_deg(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Absolute angular difference in degrees, in [0, 180]."""
    return np.degrees(np.abs((pred - true + np.pi) % (2 * np.pi) - np.pi))


def to_window(xy: np.ndarray, frames: np.ndarray, crop) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint positions (continuous, corner origin) and frames in a feature map's window."""
    sx, sy = crop.resized_w / crop.width, crop.resized_h / crop.height
    pos = np.column_stack([xy[:, 0] * sx - crop.x0, xy[:, 1] * sy - crop.y0])
    flip = -1.0 if crop.flip else 1.0
    if crop.flip:
        pos[:, 0] = crop.out_w - pos[:, 0]
    return pos, np.diag([flip * sx, sy]) @ frames


TEMPLATE = 16  # weight template samples per patch sample: its edge is 1/16 sample soft


def _weight_template(p: int, support: float, falloff: float) -> np.ndarray:
    """The paste weight (SIFT-window Gaussian) over a patch's square, TEMPLATE× finer."""
    grid = (np.arange(TEMPLATE * p) + 0.5) / TEMPLATE - 0.5  # patch sample coordinates
    q = (grid - (p - 1) / 2) * support / p  # keypoint scales from the centre
    g = np.exp(-(q**2) / (2 * (falloff * support) ** 2))
    return np.outer(g, g).astype(np.float32)


def paste_patches(
    shape: tuple[int, int],
    pos: np.ndarray,
    frames: np.ndarray,
    patches: np.ndarray,
    *,
    support: float = SUPPORT,
    falloff: float = FALLOFF,
    gain: np.ndarray | None = None,
    max_pairs: int = 8_000_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted sum (H, W, C) of patches pasted through their frames, and the weights (H, W).

    Each patch covers `support` keypoint scales; its weight is a Gaussian of `falloff`·support
    (SIFT's window is about this wide), times `gain` (N,) per keypoint if given. Each patch is
    resampled bilinearly (edges clamped) into its bounding box by one affine warp; boxes whose
    pixels would pass `max_pairs` in all are dropped, the largest first.
    """
    h, w = shape
    c = patches.shape[-1]
    acc, weight = np.zeros((h, w, c), np.float32), np.zeros((h, w), np.float32)
    if not len(pos):
        return acc, weight
    inv = np.linalg.inv(frames)
    half = np.abs(frames).sum(2) * support / 2  # (N, 2) bounding half-extent in x, y
    x0 = np.clip(np.floor(pos[:, 0] - half[:, 0]), 0, w).astype(np.int64)
    x1 = np.clip(np.ceil(pos[:, 0] + half[:, 0]), 0, w).astype(np.int64)
    y0 = np.clip(np.floor(pos[:, 1] - half[:, 1]), 0, h).astype(np.int64)
    y1 = np.clip(np.ceil(pos[:, 1] + half[:, 1]), 0, h).astype(np.int64)
    area = np.maximum(x1 - x0, 0) * np.maximum(y1 - y0, 0)
    order = np.argsort(area)  # the largest go last, so a too-large set drops them first
    keep = order[(np.cumsum(area[order]) <= max_pairs) & (area[order] > 0)]
    p = patches.shape[1]
    # A box pixel (x, y) maps to patch sample (col, row) = A (x, y) + t, at its pixel centre.
    lin = inv * (p / support)
    corner = np.stack([x0 + 0.5, y0 + 0.5], 1) - pos
    shift = np.einsum("nij,nj->ni", lin, corner) + (p - 1) / 2
    maps = np.concatenate([lin, shift[:, :, None]], 2).astype(np.float32)
    # The weight template's own coordinates: TEMPLATE× finer, zero outside the square.
    tmaps = maps * TEMPLATE
    tmaps[:, :, 2] += (TEMPLATE - 1) / 2
    template = _weight_template(p, support, falloff)
    gains = np.ones(len(pos), np.float32) if gain is None else np.asarray(gain, np.float32)
    patches = np.ascontiguousarray(patches, np.float32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for i in keep:
        size = (int(x1[i] - x0[i]), int(y1[i] - y0[i]))
        value = cv2.warpAffine(
            patches[i], maps[i], size, flags=flags, borderMode=cv2.BORDER_REPLICATE
        )
        wt = cv2.warpAffine(template, tmaps[i], size, flags=flags, borderMode=cv2.BORDER_CONSTANT)
        wt *= gains[i]
        box = (slice(y0[i], y1[i]), slice(x0[i], x1[i]))
        acc[box] += value.reshape(size[1], size[0], c) * wt[..., None]
        weight[box] += wt
    return acc, weight


@dataclass(frozen=True)
class CameraKeypoints:
    """One image's keypoints as an attacker reads them: position, affine shape, descriptor."""

    xy: np.ndarray  # (N, 2) float64, COLMAP pixels (corner origin)
    frames: np.ndarray  # (N, 2, 2) float64
    descriptors: np.ndarray  # (N, 128) uint8
    rows: np.ndarray | None = None  # (N,) keypoint (point2D) indices, when aligned with the model
    weights: np.ndarray | None = None  # (N,) paste weights: how sure inferred shapes are

    def __len__(self) -> int:
        return len(self.xy)

    def select(self, keep: np.ndarray) -> CameraKeypoints:
        """The keypoints at `keep` (indices or a mask)."""
        rows = None if self.rows is None else self.rows[keep]
        weights = None if self.weights is None else self.weights[keep]
        return CameraKeypoints(
            self.xy[keep], self.frames[keep], self.descriptors[keep], rows, weights
        )

    def observed(self, sfm, image_id: int) -> CameraKeypoints:
        """Only the keypoints that the map's tracks observe in `image_id`: by point2D index
        where aligned, else by distance to the observed points' projections (keypoints
        re-extracted from a training scene's photos)."""
        if self.rows is None:
            return self.select(near_observations(self.xy, sfm, image_id))
        wanted = sfm.track_point2D_idxs[sfm.track_image_ids == image_id]
        return self.select(np.isin(self.rows, wanted))


def camera_keypoints(
    keypoints: np.ndarray, descriptors: np.ndarray, aligned: bool = True
) -> CameraKeypoints:
    """CameraKeypoints of database rows (4 or 6 columns), dropping rows zeroed by a strip."""
    shipped = descriptors.any(1)  # `strip --keep` zeroes the descriptors of dropped keypoints
    kp = keypoints[shipped]
    rows = np.flatnonzero(shipped) if aligned else None
    return CameraKeypoints(
        kp[:, :2].astype(np.float64),
        affine_frames(kp),
        np.ascontiguousarray(descriptors[shipped]),
        rows,
    )


def rescaled(keypoints: CameraKeypoints, scale: tuple[float, float]) -> CameraKeypoints:
    """`keypoints` in pixels `scale` (x, y) times larger: positions and shapes."""
    if scale == (1.0, 1.0):
        return keypoints
    s = np.asarray(scale, np.float64)
    frames = s[None, :, None] * keypoints.frames  # diag(scale) @ frame
    return replace(keypoints, xy=keypoints.xy * s, frames=frames)


def image_check(sfm, image_id: int, keypoints: np.ndarray, checks: Mapping) -> KeypointCheck:
    """The consistency verdict on `image_id`'s stored keypoint rows: the one made at load,
    else made now (a store built without the map's checks is checked all the same)."""
    found = checks.get(image_id)
    if found is not None:
        return found
    image = sfm.images.get(image_id)
    xy = None if image is None else image.points2D_xy
    return check_image(xy, None if image is None else image.points2D_point3D_ids, keypoints)


@dataclass(frozen=True)
class StoreKeypoints:
    """Where the release's keypoint shapes are: a feature store, read one image at a time.

    `observed_only`: only keypoints that the map's tracks observe (a subsampled release ships
    no others); otherwise every keypoint the store holds, matched or not. An image whose stored
    keypoints are not the model's (consistency.py) reads as None, or rescaled to its pixels.
    """

    store: FeatureStore
    db_ids: dict[int, int]  # map image_id -> the store's image id
    observed_only: bool = False
    checks: Mapping[int, KeypointCheck] = field(default_factory=dict, compare=False)

    def read(self, sfm, image_id: int) -> CameraKeypoints | None:
        """The keypoints of map image `image_id` in the model's pixels, or None when the store
        has none or they belong to another image geometry."""
        db_id = self.db_ids.get(image_id)
        if db_id is None:
            return None
        kp, desc = self.store.image_features(db_id)
        if kp is None or desc is None or kp.shape[1] < 4 or not len(kp):
            return None
        if len(kp) != len(desc):
            raise InputError(
                self.store.path,
                f"image_id {db_id} has {len(kp)} keypoints but {len(desc)} descriptors",
            )
        check = image_check(sfm, image_id, kp, self.checks)
        if not check.usable:
            return None
        found = rescaled(camera_keypoints(kp, desc), check.scale)
        return found.observed(sfm, image_id) if self.observed_only else found


DatabaseKeypoints = StoreKeypoints  # its name before feature stores


@dataclass(frozen=True)
class ArrayKeypoints:
    """Keypoints held in memory per image (training scenes and benches: no database)."""

    by_image: dict[int, CameraKeypoints]
    observed_only: bool = False

    def read(self, sfm, image_id: int) -> CameraKeypoints | None:
        """The keypoints of `image_id`, None if unknown (`observed_only`: the observed ones)."""
        found = self.by_image.get(image_id)
        return found.observed(sfm, image_id) if found and self.observed_only else found


@dataclass(frozen=True)
class OwnDescriptors:
    """Each image's own observations' descriptors, as the feature store ships them (with or
    without keypoint shapes): what a release that keeps one descriptor per observation leaks
    beyond `SfmMap.descriptors` (one per point, from one element of its track)."""

    store: FeatureStore
    db_ids: dict[int, int]  # map image_id -> store id, where the rows are the model's keypoints

    def read(self, image_id: int, point2D_idxs: np.ndarray) -> np.ndarray | None:
        """(E, 128) u8 descriptors of `image_id`'s keypoints `point2D_idxs` (zero rows where
        the release zeroed them), or None when the store does not serve this image."""
        db_id = self.db_ids.get(image_id)
        if db_id is None or not len(point2D_idxs):
            return None
        ids = np.full(len(point2D_idxs), db_id, np.int64)
        return self.store.element_descriptors(ids, np.asarray(point2D_idxs, np.int64))


NEAR_PX = 2.0  # an unaligned keypoint is an observation's if it lies this close to one


def near_observations(xy: np.ndarray, sfm, image_id: int) -> np.ndarray:
    """Mask of keypoints within NEAR_PX of a projection of a point observed in `image_id`."""
    from scipy.spatial import cKDTree

    image = sfm.images[image_id]
    points = sfm.element_point[sfm.track_image_ids == image_id]
    if not len(points) or not len(xy):
        return np.zeros(len(xy), bool)
    cam = sfm.xyz[points] @ image.cam_from_world[:, :3].T + image.cam_from_world[:, 3]
    uv = np.asarray(sfm.cameras[image.camera_id].img_from_cam(cam), np.float64)
    dist, _ = cKDTree(uv[np.isfinite(uv).all(1)]).query(xy, distance_upper_bound=NEAR_PX)
    return np.isfinite(dist)


def store_keypoints(
    store: FeatureStore, names: dict[int, str], checks: Mapping[int, KeypointCheck] | None = None
) -> StoreKeypoints | None:
    """The store's keypoint shapes of the images `names` (map id -> name), None if it has none;
    `checks`: the map's consistency verdicts (made on each read where absent)."""
    if not store.has_shapes():
        return None
    by_name = store.image_ids()
    ids = {i: by_name[n] for i, n in names.items() if n in by_name}
    return StoreKeypoints(store, ids, checks=dict(checks or {})) if ids else None


def database_keypoints(
    database: FeatureStore | Path, names: dict[int, str]
) -> StoreKeypoints | None:
    """`store_keypoints` of a database file (or store)."""
    return store_keypoints(as_store(database), names)


def paste_pyramid(
    shape: tuple[int, int],
    pos: np.ndarray,
    frames: np.ndarray,
    patches: np.ndarray,
    *,
    support: float = SUPPORT,
    scale_power: float = SCALE_POWER,
    max_side: float = MAX_SIDE,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """`paste_patches`, each patch pasted at the coarsest level where it spans <= `max_side` px.

    A coarse keypoint's patch holds PATCH² samples however many pixels it covers: pasting it at
    full resolution costs its area and adds nothing that upsampling a coarser paste would not.
    Weights also take (scale / median scale) ** -scale_power, relative so zoom does not matter,
    and `weights` (N,) where given (how sure the shapes are).
    """
    h, w = shape
    acc = np.zeros((h, w, patches.shape[-1]), np.float32)
    weight = np.zeros((h, w), np.float32)
    if not len(pos):
        return acc, weight
    scales = frame_scales(frames)
    gain = (scales / np.median(scales)) ** -scale_power
    if weights is not None:
        gain = gain * weights
    level = np.ceil(np.log2(np.maximum(scales * support / max_side, 1.0))).astype(int)
    level = np.minimum(level, 8)
    for lv in np.unique(level):
        rows = np.flatnonzero(level == lv)
        f = 2 ** int(lv)
        small = (-(-h // f), -(-w // f))  # ceil: the coarse grid covers the whole image
        a, wt = paste_patches(
            small, pos[rows] / f, frames[rows] / f, patches[rows], support=support, gain=gain[rows]
        )
        if lv:  # back onto the full grid: pixel centres line up as in the pyramid's scaling
            full = (int(small[1] * f), int(small[0] * f))
            a = cv2.resize(a, full)[:h, :w].reshape(h, w, -1)
            wt = cv2.resize(wt, full)[:h, :w]
        acc += a
        weight += wt
    return acc, weight
