"""`train map-keypoints`: training maps' observed keypoints, as keypoint sets for `train orient`.

The geometry head first learnt from photos' full SIFT sets. A map keeps only the keypoints its
tracks observe: fewer, unevenly spread, biased to the distinctive ones, each with the
descriptor computed on its own photo. Those are what the scan gives the head, so the head
also trains on them: each registered image of a scene built with `--keep-project` becomes one
"photo" of the set, its observed keypoints with their true shapes from the database.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..files import atomic_path
from ..keypoints import CameraKeypoints, frame_angles, frame_scales
from ..sfmmap import load_map
from ..source import open_source
from .build import kept_project

FORMAT = 1


def observed_views(project: Path, images: Path) -> Iterator[tuple[str, float, CameraKeypoints]]:
    """(image name, long side, observed keypoints with true shapes) of each registered image
    whose database holds its keypoints' shapes, in image_id order."""
    with open_source(str(project), None, images, progress=False) as source:
        sfm = load_map(source, 0)
    for image_id in sorted(sfm.images):
        found = sfm.keypoints.read(sfm, image_id) if sfm.keypoints else None
        observed = None if found is None else found.observed(sfm, image_id)
        if observed is None or not len(observed):
            continue
        camera = sfm.cameras[sfm.images[image_id].camera_id]
        yield sfm.images[image_id].name, float(max(camera.width, camera.height)), observed


def map_keypoint_set(project: Path, images: Path, out: Path, min_count: int = 24) -> Path:
    """Write `out` (.npz, `train keypoints`' layout: names, counts, keypoints as x, y, scale,
    angle, descriptors; and each image's long side, `sides`) from a project's registered
    images."""
    names, sides, counts, kps, descs = [], [], [], [], []
    for name, side, kp in observed_views(project, images):
        if len(kp) < min_count:
            continue
        shape = np.column_stack([frame_scales(kp.frames), frame_angles(kp.frames)])
        names.append(name)
        sides.append(side)
        counts.append(len(kp))
        kps.append(np.column_stack([kp.xy, shape]).astype(np.float32))
        descs.append(kp.descriptors)
    if not kps:
        raise RuntimeError(f"{project}: no registered image with {min_count} observed keypoints")
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        np.savez(
            tmp,
            format=FORMAT,
            names=np.array(names),
            sides=np.array(sides, np.float32),
            counts=np.array(counts, np.int64),
            keypoints=np.concatenate(kps),
            descriptors=np.concatenate(descs),
        )
    return out


def write_map_keypoints(cache: Path, scenes: list[str], out_dir: Path) -> list[Path]:
    """One set per scene (CACHE/<scene>/project from `train build --keep-project`), skipping
    those already written."""
    paths = []
    for scene in scenes:
        path = out_dir / f"{scene}.npz"
        if not path.is_file():
            map_keypoint_set(*kept_project(cache, scene), path)
        paths.append(path)
    return paths
