"""Single photos as flat point maps: SIFT inversion pretraining data (the paper's §4.1).

Ten SfM scenes teach CoarseNet their own look and little else: on new crops of the training
scenes it beats the pull-push fill while it falls behind on the held-out ones. Single photos
(BSDS500 here) add variety: every SIFT keypoint becomes a point with the photo's colour under
it, COLMAP's own SIFT descriptor (same extractor and L1-root normalisation as `train build`) and
a constant depth (a fronto-parallel plane: a photo has no geometry), drawn through the same
crop, flip and dropout as the SfM samples.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..files import atomic_path
from ..render import FeatureMap, zbuffer
from ..scores import load_photo
from .keypoints import extract, sift_extractor
from .samples import UNDECIDED, VISIBLE, Sample, SampleSpec, random_window

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class SinglePhoto:
    """One photo's keypoints as points: positions (COLMAP pixel convention), SIFT, colour."""

    path: Path
    width: int
    height: int
    uv: np.ndarray  # (N, 2) float32
    descriptors: np.ndarray  # (N, 128) uint8
    rgb: np.ndarray  # (N, 3) uint8


def extract_photo(path: Path, sift) -> SinglePhoto:
    """Keypoints, descriptors (uint8 as COLMAP stores them) and colours of one photo."""
    keypoints, desc, rgb = extract(path, sift)
    uv = keypoints[:, :2]
    h, w = rgb.shape[:2]
    col = np.clip(uv[:, 0].astype(int), 0, w - 1)
    row = np.clip(uv[:, 1].astype(int), 0, h - 1)
    return SinglePhoto(path, w, h, uv, desc, rgb[row, col].copy())


def load_singles(folder: Path, cache_dir: Path, max_features: int = 2048) -> list[SinglePhoto]:
    """Every photo under `folder`, its SIFT cached in `cache_dir/_single/<folder>-<hash>.npz`."""
    photos = sorted(p for p in folder.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES)
    if not photos:
        raise InputError(folder, "no photos (.jpg/.png) for single-image samples")
    key = hashlib.sha256(
        json.dumps([max_features, *(f"{p}:{p.stat().st_size}" for p in photos)]).encode()
    ).hexdigest()[:16]
    cache = cache_dir / "_single" / f"{folder.name}-{key}.npz"
    if not cache.is_file():
        sift = sift_extractor(max_features, one_orientation=False)  # as first cached
        items = [extract_photo(p, sift) for p in photos]
        cache.parent.mkdir(parents=True, exist_ok=True)
        counts = np.array([len(i.uv) for i in items])
        with atomic_path(cache) as tmp:
            np.savez(
                tmp,
                sizes=np.array([(i.width, i.height) for i in items]),
                counts=counts,
                uv=np.concatenate([i.uv for i in items]),
                descriptors=np.concatenate([i.descriptors for i in items]),
                rgb=np.concatenate([i.rgb for i in items]),
            )
    with np.load(cache) as npz:  # each npz[key] reads the whole array again: read once
        data = {k: npz[k] for k in npz.files}
    ends = np.cumsum(data["counts"])
    starts = ends - data["counts"]
    return [
        SinglePhoto(p, int(w), int(h), *(data[k][a:b] for k in ("uv", "descriptors", "rgb")))
        for p, (w, h), a, b in zip(photos, data["sizes"], starts, ends, strict=True)
    ]


def single_sample(photo: SinglePhoto, index: int, spec: SampleSpec, rng) -> Sample:
    """A training sample of a single photo; every random choice comes from `rng`."""
    crop = random_window(photo.width, photo.height, spec, rng)
    x, y, inside = crop.pixels(photo.uv)
    points = np.flatnonzero(inside)
    x, y = x[inside], y[inside]
    # One keypoint per pixel, a random one: a constant depth leaves nothing to prefer.
    first = zbuffer(x, y, rng.random(len(points)) + 1.0, crop.out_w)
    points, x, y = points[first], x[first], y[first]
    shape = (crop.out_h, crop.out_w)
    depth = np.zeros(shape, np.float32)
    depth[y, x] = 1.0
    index_map = np.full(shape, -1, np.int64)
    index_map[y, x] = points
    sift = np.zeros((*shape, 128), np.uint8)
    sift[y, x] = photo.descriptors[points]
    rgb = np.zeros((*shape, 3), np.uint8)
    rgb[y, x] = photo.rgb[points]
    fm = FeatureMap(depth=depth, point_index=index_map, sift=sift, rgb=rgb, crop=crop)
    fm = fm.keep(rng.random(shape) < rng.uniform(spec.keep_min, spec.keep_max))
    labels = np.where(fm.valid, VISIBLE, UNDECIDED).astype(np.int8)  # each keypoint was seen
    target = load_photo(photo.path, crop).transpose(2, 0, 1) * 2 - 1
    return Sample(fm, np.ascontiguousarray(target, np.float32), labels, "single", index)
