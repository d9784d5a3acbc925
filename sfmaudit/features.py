"""Feature stores: where a map's keypoints and descriptors are read, one class per file format.

A store answers by its own image ids (`image_ids` maps the model's image names to them) and
reads one image at a time where it can, so a caller holds one image's rows, not the store's.
A store never writes its file. To add a format: a class with the `FeatureStore` members and one
line in `STORES`; `open_store` picks the first store whose `detect` accepts a file.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np
import pycolmap

from . import database as db
from .features_h5 import HlocFeatures
from .opensfm import OpenSfmFeatures

if TYPE_CHECKING:
    from .source import MapSource

_BASE_MIN_SCALE = 0.8  # smallest SIFT scale (px) at COLMAP's defaults: first_octave -1, full size
_SQLITE_MAGIC = b"SQLite format 3\x00"


@dataclass(frozen=True)
class SiftSettings:
    """The SIFT options that decide which keypoints a query shares with the map."""

    max_num_features: int = 8192
    max_image_size: int = 3200
    first_octave: int = -1
    max_num_orientations: int = 2
    peak_threshold: float = 0.02 / 3
    upright: bool = False
    estimate_affine_shape: bool = False

    def options(self, max_keypoints: int) -> pycolmap.FeatureExtractionOptions:
        """pycolmap options, one thread, at most `max_keypoints` features."""
        opts = pycolmap.FeatureExtractionOptions(num_threads=1)
        opts.max_image_size = self.max_image_size
        sift = opts.sift
        sift.max_num_features = min(self.max_num_features, max_keypoints)
        sift.first_octave = self.first_octave
        sift.max_num_orientations = self.max_num_orientations
        sift.peak_threshold = self.peak_threshold
        sift.upright = self.upright
        sift.estimate_affine_shape = self.estimate_affine_shape
        return opts


class FeatureStore(Protocol):
    """What the map, the release attack and localisation read of a map's features."""

    name: ClassVar[str]  # its key in STORES
    path: Path  # the file it reads (errors name it)

    @classmethod
    def detect(cls, path: Path) -> bool:
        """Whether `path` is a file of this store's format (a cheap look, no full read)."""

    def image_ids(self) -> dict[str, int]:
        """Image name -> the store's id of that image."""

    def descriptor_counts(self, ids: set[int] | None = None) -> dict[int, int]:
        """Store id -> number of descriptors, each image's checked, without reading them."""

    def iter_descriptors(self, ids: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
        """(id, uint8 (rows, 128) descriptors) of each of `ids` that has them, one at a time."""

    def element_descriptors(self, ids: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """uint8 (E, 128) descriptors of the keypoints (store id, keypoint index)."""

    def keypoint_counts(self) -> dict[int, int]:
        """Store id -> number of keypoints stored."""

    def keypoints(self, ids: set[int]) -> dict[int, np.ndarray]:
        """Store id -> float32 (rows, 2 | 4 | 6): positions and, with 4 or 6 columns, shapes."""

    def image_features(self, image_id: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """One image's keypoints and descriptors (None where absent)."""

    def has_shapes(self) -> bool:
        """Whether the keypoints carry a shape (scale and orientation, or an affine frame)."""

    def extraction_settings(self, sample: int = 8) -> SiftSettings:
        """The SIFT options the stored features reveal, COLMAP's defaults for the rest."""


@dataclass(frozen=True)
class ColmapDatabase:
    """COLMAP's database.db, read strictly read-only and immutable (database.py)."""

    path: Path
    name: ClassVar[str] = "colmap"

    @classmethod
    def detect(cls, path: Path) -> bool:
        """Whether `path` starts with SQLite's header."""
        try:
            with open(path, "rb") as f:
                return f.read(len(_SQLITE_MAGIC)) == _SQLITE_MAGIC
        except OSError:
            return False

    def image_ids(self) -> dict[str, int]:
        """Image name -> database image_id."""
        return {name: row.image_id for name, row in db.read_images(self.path).items()}

    def descriptor_counts(self, ids: set[int] | None = None) -> dict[int, int]:
        """image_id -> SIFT descriptors, from the blobs' sizes (no descriptor byte read)."""
        return db.read_descriptor_counts(self.path, ids)

    def iter_descriptors(self, ids: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
        """(image_id, SIFT descriptors), one blob fetched per step."""
        return db.iter_descriptors(self.path, ids)

    def element_descriptors(self, ids: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """SIFT descriptors of (image_id, keypoint index) pairs."""
        return db.read_keypoint_descriptors(self.path, ids, keypoints)

    def keypoint_counts(self) -> dict[int, int]:
        """image_id -> rows of the keypoints table."""
        return db.keypoint_counts(self.path)

    def keypoints(self, ids: set[int]) -> dict[int, np.ndarray]:
        """image_id -> keypoints as COLMAP stores them (2, 4 or 6 columns)."""
        return db.read_keypoints(self.path, ids)

    def image_features(self, image_id: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """One image's keypoints and SIFT descriptors, on one connection."""
        return db.read_image_features(self.path, image_id)

    def has_shapes(self) -> bool:
        """Whether the keypoints table stores 4 or 6 columns (2: positions only)."""
        return db.keypoint_columns(self.path) in (4, 6)

    def extraction_settings(self, sample: int = 8) -> SiftSettings:
        """SIFT options read off the keypoints of the `sample` images with the most."""
        return settings_from_keypoints(self, sample)


# The stores `open_store` tries, in order (hloc-style: one line per format).
STORES: dict[str, type[FeatureStore]] = {
    ColmapDatabase.name: ColmapDatabase,
    HlocFeatures.name: HlocFeatures,
    OpenSfmFeatures.name: OpenSfmFeatures,
}


def open_store(path: Path | None) -> FeatureStore | None:
    """The store that reads `path` (None without one).

    A file no store recognises goes to the COLMAP database, as before stores existed: its
    reading then says why the file is not a database.
    """
    if path is None:
        return None
    path = Path(path)
    found = next((store for store in STORES.values() if store.detect(path)), ColmapDatabase)
    return found(path)


def as_store(features: FeatureStore | Path) -> FeatureStore:
    """`features` itself if it is a store, else the store of that file."""
    return open_store(features) if isinstance(features, str | Path) else features


def source_store(source: MapSource | None) -> FeatureStore | None:
    """The store of a resolved map: its features file, else its database (None: neither)."""
    if source is None:
        return None
    features = getattr(source, "features", None)  # MapSource-like views (tests) may lack it
    return open_store(features if features is not None else source.database)


def _scales_angles(kps: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Scale and orientation of COLMAP keypoints, None for bare (x, y) rows."""
    if kps.shape[1] == 4:
        return kps[:, 2], kps[:, 3]
    if kps.shape[1] == 6:
        return np.hypot(kps[:, 2], kps[:, 4]), np.arctan2(kps[:, 4], kps[:, 2])
    return None


def settings_from_keypoints(store: FeatureStore, sample: int = 8) -> SiftSettings:
    """COLMAP defaults, corrected by what the stored keypoints of `sample` images reveal."""
    counts = store.keypoint_counts()
    ids = sorted(counts, key=lambda i: -counts[i])[:sample]
    kps = [k for k in store.keypoints(set(ids)).values() if len(k)]
    info = [(k, _scales_angles(k)) for k in kps]
    info = [(k, sa) for k, sa in info if sa is not None]
    if not info:
        return SiftSettings()
    scale = np.concatenate([sa[0] for _, sa in info])
    angle = np.concatenate([sa[1] for _, sa in info])
    # Each octave up (or halving of the image) doubles the smallest scale found.
    level = int(np.clip(np.round(np.log2(max(scale.min(), 1e-6) / _BASE_MIN_SCALE)), 0, 4))
    # A second orientation repeats a keypoint's position; one per keypoint repeats almost none.
    repeats = np.mean([1 - len(np.unique(k[:, :2], axis=0)) / len(k) for k, _ in info])
    # A similarity keeps a11 = a22 and a12 = -a21; affine shapes break that.
    affine = any(
        k.shape[1] == 6
        and (np.abs(k[:, [2, 3]] - k[:, [5, 4]] * [1, -1]).max(1) > 1e-3 * sa[0]).any()
        for k, sa in info
    )
    # A cap shows as many images stopping at exactly the same count.
    top = max(counts.values())
    capped = sum(c == top for c in counts.values()) >= max(2, len(counts) // 5)
    return SiftSettings(
        max_num_features=top if capped else SiftSettings.max_num_features,
        first_octave=-1 + level,
        max_num_orientations=2 if repeats > 0.05 else 1,
        upright=bool(np.abs(angle).max() < 1e-6),
        estimate_affine_shape=affine,
    )
