"""A built training scene loaded from the cache: an SfmMap plus every track descriptor."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import InputError
from ..sfmmap import MapImage, SfmMap
from ..source import MapSource
from .build import is_built


@dataclass(frozen=True)
class TrainScene:
    """One cached scene; `sfm.descriptors` is None: samples draw them from `track_descriptors`."""

    name: str
    sfm: SfmMap
    track_descriptors: np.ndarray  # (E, 128) uint8, aligned with sfm.track_image_ids
    # Exact visibility of every point in every registered view (synthetic scenes, synth.py):
    # image_id -> (N,) int8, 1 visible, 0 occluded, -1 out of frame.
    exact: dict[int, np.ndarray] | None = None

    @property
    def element_point(self) -> np.ndarray:
        """Point index of every track element."""
        return self.sfm.element_point

    def observed(self, image_id: int) -> np.ndarray:
        """(N,) bool: points whose track contains `image_id`."""
        out = np.zeros(self.sfm.num_points, bool)
        out[self.element_point[self.sfm.track_image_ids == image_id]] = True
        return out

    @cached_property
    def photo_ids(self) -> list[int]:
        """Registered images whose photo is present."""
        return [i for i, im in sorted(self.sfm.images.items()) if self.sfm.photo_path(im)]


def _camera(entry: dict) -> pycolmap.Camera:
    """A pycolmap camera from its cache entry."""
    return pycolmap.Camera(
        camera_id=entry["camera_id"],
        model=entry["model"],
        width=entry["width"],
        height=entry["height"],
        params=entry["params"],
    )


def load_scene(path: Path) -> TrainScene:
    """Read `path/scene.npz` + `scene.json` written by `train build`."""
    if not is_built(path):
        raise InputError(path, "not a built training scene (run `sfmaudit train build`)")
    meta = json.loads((path / "scene.json").read_text())
    with np.load(path / "scene.npz") as z:
        arrays = {k: z[k] for k in z.files}
    poses = dict(zip(arrays["image_ids"].tolist(), arrays["cam_from_world"], strict=True))
    images = {
        e["image_id"]: MapImage(e["image_id"], e["name"], e["camera_id"], poses[e["image_id"]])
        for e in meta["images"]
    }
    images_dir = Path(meta["images_dir"])
    source = MapSource(str(path), path, "npz", None, images_dir)
    sfm = SfmMap(
        point3D_ids=arrays["point3D_ids"],
        xyz=arrays["xyz"],
        rgb=arrays["rgb"],
        track_offsets=arrays["track_offsets"],
        track_image_ids=arrays["track_image_ids"].astype(np.int64),
        track_point2D_idxs=arrays["track_point2D_idxs"].astype(np.int64),
        descriptors=None,
        cameras={e["camera_id"]: _camera(e) for e in meta["cameras"]},
        images=images,
        source=source,
    )
    return TrainScene(path.name, sfm, arrays["track_descriptors"], _exact_labels(path))


def _exact_labels(path: Path) -> dict[int, np.ndarray] | None:
    """`synth.py`'s exact labels of a scene, when it has trusted ones."""
    file = path / "exact_labels.npz"
    if not file.is_file():
        return None
    with np.load(file) as z:
        if not bool(z["trusted"]):
            return None
        return dict(zip(z["image_ids"].tolist(), z["labels"], strict=True))


def list_scenes(cache_dir: Path) -> list[str]:
    """Names of the built scenes in `cache_dir`."""
    if not cache_dir.is_dir():
        raise InputError(cache_dir, "no such cache folder")
    return sorted(p.name for p in cache_dir.iterdir() if p.is_dir() and is_built(p))
