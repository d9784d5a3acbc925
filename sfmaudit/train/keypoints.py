"""Keypoint patches: what each SIFT descriptor describes, as training data for its decoder.

Every photo's COLMAP SIFT keypoints (the options of `train build`) with their descriptors and
the colour patch each one covers: a `PATCH`×`PATCH` grid over a square of `SUPPORT` keypoint
scales, rotated by the keypoint's orientation, sampled from the pyramid level whose pixels are
about one grid step wide (no aliasing at large scales). The frame of a patch is the keypoint's
affine shape exactly as COLMAP stores it in `database.db`, so a decoder trained here pastes its
patches back through the same matrix at scan time (`sfmaudit.keypoints`).
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..files import atomic_path
from ..keypoints import PATCH, SUPPORT, CameraKeypoints, affine_frames, camera_keypoints
from ..scores import read_bgr

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
FORMAT = 1


def sift_extractor(max_features: int, one_orientation: bool = True):
    """pycolmap's CPU SIFT with `train build`'s options (one orientation per keypoint)."""
    import pycolmap

    options = pycolmap.FeatureExtractionOptions(num_threads=1)
    options.sift.max_num_features = max_features
    if one_orientation:
        options.sift.max_num_orientations = 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return pycolmap.Sift(options, pycolmap.Device.cpu)


def sample_patches(
    rgb: np.ndarray,
    xy: np.ndarray,
    frames: np.ndarray,
    support: float = SUPPORT,
    patch: int = PATCH,
) -> np.ndarray:
    """(N, patch, patch, 3) uint8 colour patches under keypoints (COLMAP pixel convention)."""
    n = len(xy)
    out = np.zeros((n, patch, patch, 3), np.uint8)
    if not n:
        return out
    grid = ((np.arange(patch) + 0.5) / patch - 0.5) * support
    u, v = np.meshgrid(grid, grid)  # u along x (columns), v along y (rows)
    canon = np.stack([u.ravel(), v.ravel()])  # (2, P*P)
    pts = xy[:, :, None] + frames @ canon  # (N, 2, P*P) in COLMAP pixels (centre at +0.5)
    step = np.sqrt(np.abs(np.linalg.det(frames))) * support / patch  # source px per sample
    level = np.clip(np.floor(np.log2(np.maximum(step, 1.0))), 0, 8).astype(int)
    image = rgb
    for lv in range(int(level.max()) + 1):
        if lv:
            image = cv2.pyrDown(image)
        # cv2.remap takes maps of fewer than 2**15 rows: a few thousand patches at a time.
        for rows in np.array_split(np.flatnonzero(level == lv), 1 + n * patch // 30_000):
            if not len(rows):
                continue
            # Pyramid level lv: pixel centre c at level 0 sits at (c + 0.5) / 2**lv - 0.5.
            p = pts[rows] / 2**lv - 0.5
            mx = p[:, 0].reshape(-1, patch).astype(np.float32)
            my = p[:, 1].reshape(-1, patch).astype(np.float32)
            warped = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
            out[rows] = warped.reshape(len(rows), patch, patch, 3)
    return out


def extract(path: Path, sift) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints (N, 4: x, y, scale, orientation), uint8 descriptors and the RGB photo."""
    bgr = read_bgr(path)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255
    keypoints, descriptors = sift.extract(grey)
    desc = np.clip(np.round(np.asarray(descriptors) * 512), 0, 255).astype(np.uint8)
    return np.asarray(keypoints, np.float32), desc, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def photos_in(folder: Path) -> list[Path]:
    """Photos directly in or under `folder`, sorted."""
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES)


def build_keypoint_set(
    folder: Path, out_dir: Path, *, max_features: int, per_photo: int, seed: int = 0
) -> Path:
    """Extract every photo of `folder` once into `out_dir/<name>-<hash>.npz` (cached).

    Holds all keypoints and descriptors (aligned with COLMAP's point2D indices when the options
    match the build's) and, for `per_photo` random keypoints of each photo, their patches.
    """
    photos = photos_in(folder)
    if not photos:
        raise InputError(folder, "no photos (.jpg/.png)")
    key = hashlib.sha256(
        json.dumps(
            [FORMAT, SUPPORT, PATCH, max_features, per_photo, seed]
            + [f"{p.name}:{p.stat().st_size}" for p in photos]
        ).encode()
    ).hexdigest()[:12]
    path = out_dir / f"{folder.parent.name}-{key}.npz"
    if path.is_file():
        return path
    sift = sift_extractor(max_features)
    kps, descs, counts, picks, patches, sizes = [], [], [], [], [], []
    for index, photo in enumerate(photos):
        kp, desc, rgb = extract(photo, sift)
        rng = np.random.default_rng([seed, index])
        pick = np.sort(rng.permutation(len(kp))[:per_photo])
        patches.append(sample_patches(rgb, kp[pick, :2], affine_frames(kp[pick])))
        kps.append(kp)
        descs.append(desc)
        counts.append(len(kp))
        picks.append(pick)
        sizes.append(rgb.shape[1::-1])
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        np.savez(
            tmp,
            names=np.array([p.relative_to(folder).as_posix() for p in photos]),
            sizes=np.array(sizes, np.int32),
            counts=np.array(counts, np.int64),
            keypoints=np.concatenate(kps),
            descriptors=np.concatenate(descs),
            patch_counts=np.array([len(p) for p in picks], np.int64),
            patch_index=np.concatenate(picks).astype(np.int32),
            patches=np.concatenate(patches),
        )
    return path


def load_keypoint_set(path: Path) -> dict[str, CameraKeypoints]:
    """Photo name (relative to its folder) -> all its keypoints, from a keypoint set."""
    with np.load(path) as z:
        names, counts = z["names"], z["counts"]
        kps, descs = z["keypoints"], z["descriptors"]
    ends = np.cumsum(counts)
    return {
        str(n): camera_keypoints(kps[a:b], descs[a:b], aligned=False)
        for n, a, b in zip(names, ends - counts, ends, strict=True)
    }


def find_keypoint_set(cache_dir: Path, name: str) -> Path | None:
    """The newest keypoint set of folder `name` in `cache_dir/_keypoints`, if built."""
    found = sorted(
        (cache_dir / "_keypoints").glob(f"{name}-*.npz"), key=lambda p: p.stat().st_mtime
    )
    return found[-1] if found else None
