"""Viewpoints to attack: the registered cameras (all, or N spread over the map) and virtual ones.

Virtual viewpoints are aimed at the densest points when photos are missing or poses stripped.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .render import Crop, project
from .sfmmap import SfmMap

DEFAULT_VIRTUAL = 8
_PROBE = 64  # window side for judging candidate virtual viewpoints
_COVERAGE_SHARE = 0.6


@dataclass(frozen=True)
class View:
    """A viewpoint to attack: a registered image, or a virtual camera aimed at dense points."""

    index: int
    name: str
    kind: str  # "registered" | "virtual"
    camera: pycolmap.Camera
    cam_from_world: np.ndarray  # (3, 4)
    image_id: int | None = None
    photo: Path | None = None
    note: str | None = None  # why it cannot be scored, when known before rendering
    frame: str = "centre"  # "full": the whole image; "centre": its central square (the paper's)

    def crop(self, size: int) -> Crop:
        """The window the feature map covers, its short side `size` pixels."""
        if self.frame == "full":
            return Crop.full(self.camera.width, self.camera.height, size)
        return Crop.center(self.camera.width, self.camera.height, size)

    def describe(self) -> dict:
        """JSON-ready facts."""
        centre = -self.cam_from_world[:, :3].T @ self.cam_from_world[:, 3]
        return {
            "index": self.index,
            "name": self.name,
            "kind": self.kind,
            "image_id": self.image_id,
            "camera": f"{self.camera.model.name} {self.camera.width}x{self.camera.height}",
            "centre": [round(float(c), 6) for c in centre],
        }


def camera_centres(poses: list[np.ndarray]) -> np.ndarray:
    """(K, 3) world positions of cameras given their (3, 4) world-to-camera poses."""
    if not poses:
        return np.zeros((0, 3))
    return np.stack([-p[:, :3].T @ p[:, 3] for p in poses])


def farthest_point_sample(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    """Sorted indices of `count` points spread out greedily from a seeded first choice."""
    if count >= len(points):
        return np.arange(len(points))
    return np.sort(spread_order(points, seed)[:count])


def spread_order(points: np.ndarray, seed: int) -> np.ndarray:
    """All indices in farthest-point order from a seeded first: every prefix is spread out."""
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64)
    chosen = [int(np.random.default_rng(seed).integers(n))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    dist[chosen[0]] = -1
    for _ in range(n - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
        dist[nxt] = -1  # chosen: never again (duplicates of a camera would tie at 0)
    return np.array(chosen, np.int64)


def _main_camera(sfm: SfmMap, size: int) -> pycolmap.Camera:
    """The camera most images use (lowest id on ties); a PINHOLE of 60° if there is none."""
    counts = Counter(im.camera_id for im in sfm.images.values() if not getattr(im, "problem", None))
    if counts:
        best = min(counts, key=lambda cid: (-counts[cid], cid))
        if best in sfm.cameras:
            return sfm.cameras[best]
    focal = size / (2 * math.tan(math.radians(30)))
    return pycolmap.Camera.create_from_model_id(
        0, pycolmap.CameraModelId.PINHOLE, focal, size, size
    )


def dense_targets(xyz: np.ndarray, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to `count` (centre, normal) pairs at the densest voxels, spread apart."""
    rng = np.random.default_rng(seed)
    # 200k points pin the density down as well as millions, at a fraction of the cost.
    pts = xyz[rng.choice(len(xyz), 200_000, replace=False)] if len(xyz) > 200_000 else xyz
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    voxel = max(float((hi - lo).max()) / 16, 1e-9)
    keys = np.floor((pts - lo) / voxel).astype(np.int64)
    cells, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    alive = np.ones(len(cells), bool)
    targets = []
    while len(targets) < count and alive.any():
        best = int(np.flatnonzero(alive)[np.argmax(counts[alive])])
        near = np.abs(cells - cells[best]).max(axis=1)
        alive &= near > 2  # keep targets at least three voxels apart
        around = pts[(near <= 1)[inverse]]
        centre = around.mean(axis=0)
        if len(around) >= 3:
            # The direction of least spread is the local surface normal.
            _, vecs = np.linalg.eigh(np.cov((around - centre).T))
            normal = vecs[:, 0]
        else:
            normal = np.array([0.0, 0.0, 1.0])
        targets.append((centre, normal / np.linalg.norm(normal)))
    return targets


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 4) world-to-camera pose at `position` looking at `target`, image-up along `up`."""
    z = target - position
    z /= np.linalg.norm(z)
    if abs(float(np.dot(z, up))) > 0.95 * np.linalg.norm(up):
        up = np.roll(up, 1)  # looking along `up`: any other axis will do
    y = -(up - np.dot(up, z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    rotation = np.stack([x, y, z])
    return np.hstack([rotation, (-rotation @ position)[:, None]])


def _coverage(points: np.ndarray, camera: pycolmap.Camera, pose: np.ndarray) -> int:
    """Pixels of a coarse 64x64 window that some point lands in: how much a viewpoint sees."""
    crop = Crop.center(camera.width, camera.height, _PROBE)
    _, uv, _ = project(points, camera, pose)
    x, y, inside = crop.pixels(uv)
    return len(np.unique(y[inside] * crop.out_w + x[inside]))


def _place(
    target: np.ndarray,
    normal: np.ndarray,
    camera: pycolmap.Camera,
    up: np.ndarray,
    sample: np.ndarray,
    centres: np.ndarray,
    distances: list[float],
) -> np.ndarray:
    """Pose looking at `target` along its normal, from the open side, close but not blind."""
    middle = np.median(sample, axis=0)
    best: tuple[int, np.ndarray] | None = None
    by_distance = []
    for d in distances:
        sides = [target + normal * d, target - normal * d]
        if len(centres):
            # Points have no facing: the real cameras tell which side of a surface is open.
            sides = [min(sides, key=lambda p: np.linalg.norm(centres - p, axis=1).min())]
        # Without poses, the side that sees more wins; ties go towards the middle of the map.
        options = [(_coverage(sample, camera, look_at(p, target, up)), p) for p in sides]
        seen, position = max(options, key=lambda o: (o[0], -np.linalg.norm(o[1] - middle)))
        by_distance.append((seen, position))
        if best is None or seen > best[0]:
            best = (seen, position)
    assert best is not None
    # The closest framing that still sees most of what the widest one does.
    seen, position = next(o for o in by_distance if o[0] >= _COVERAGE_SHARE * best[0])
    return look_at(position, target, up)


def virtual_views(
    sfm: SfmMap, count: int, seed: int, size: int, start: int = 0, frame: str = "centre"
) -> list[View]:
    """`count` cameras, with the map's main intrinsics, each aimed at one dense region."""
    if count <= 0 or sfm.num_points == 0:
        return []
    camera = _main_camera(sfm, size)
    half_tan = min(camera.width, camera.height) / 2 / camera.mean_focal_length()
    poses = [im.cam_from_world for im in sfm.images.values() if im.cam_from_world is not None]
    if poses:
        # Image-up of the real cameras is the best guess at the scene's up direction.
        up = np.mean([-p[1, :3] for p in poses], axis=0)
    else:
        up = np.linalg.eigh(np.cov(sfm.xyz[:: max(1, sfm.num_points // 50_000)].T))[1][:, 0]
    up = up / (np.linalg.norm(up) or 1.0)
    lo, hi = np.percentile(sfm.xyz, 1, axis=0), np.percentile(sfm.xyz, 99, axis=0)
    extent = float((hi - lo).max())
    # Frame an eighth, a quarter or half of the scene's extent around each target.
    distances = [extent * f / max(half_tan, 1e-3) for f in (1 / 8, 1 / 4, 1 / 2)]
    sample = sfm.xyz[np.random.default_rng(seed + 1).permutation(sfm.num_points)[:100_000]]
    centres = camera_centres(poses)
    views = []
    for i, (target, normal) in enumerate(dense_targets(sfm.xyz, count, seed)):
        pose = _place(target, normal, camera, up, sample, centres, distances)
        views.append(
            View(
                start + i,
                f"virtual_{i:02d}",
                "virtual",
                camera,
                pose,
                note="virtual viewpoint: no photo",
                frame=frame,
            )
        )
    return views


def registered_view(sfm: SfmMap, im, index: int, frame: str) -> View:
    """The view of a registered camera, its photo attached when the map has one."""
    photo = sfm.photo_path(im)
    return View(
        index,
        im.name,
        "registered",
        sfm.cameras[im.camera_id],
        im.cam_from_world,
        im.image_id,
        photo,
        None if photo else "no photo",
        frame,
    )


def plan_views(
    sfm: SfmMap,
    max_cameras: int | None,
    virtual: int,
    seed: int,
    size: int,
    frame: str = "centre",
    spread: bool = False,
    only: frozenset[str] | None = None,
) -> tuple[list[View], list[str]]:
    """Registered views (all, or `max_cameras` spread out) plus virtual ones where needed.

    `only`: the names of the registered cameras to scan (a baseline's cameras and the new
    ones), in place of the spread sample.

    With `spread`, registered views come in farthest-point order of their centres, so that a
    scan cut short (a time budget) has covered the map evenly at every point.

    Images that cannot be attacked (a degenerate camera, a bad name: `MapImage.problem`) are
    kept as views that are never rendered, so the report says why each one was not scored.
    """
    images = [sfm.images[i] for i in sorted(sfm.images)]
    posed = [im for im in images if im.cam_from_world is not None]
    broken = [im for im in posed if getattr(im, "problem", None)]
    posed = [im for im in posed if not getattr(im, "problem", None)]
    notes = []
    if only is not None:
        posed = [im for im in posed if im.name in only]
        broken = [im for im in broken if im.name in only]
    elif max_cameras is not None and max_cameras < len(posed):
        centres = camera_centres([im.cam_from_world for im in posed])
        posed = [posed[i] for i in farthest_point_sample(centres, max_cameras, seed)]
        notes.append(f"{len(posed)} of {len(images)} cameras, spread over the map (seed {seed})")
    if spread and posed:
        order = spread_order(camera_centres([im.cam_from_world for im in posed]), seed)
        posed = [posed[i] for i in order]
    unposed = len(images) - sum(im.cam_from_world is not None for im in images)
    views = []
    for im in posed:
        views.append(registered_view(sfm, im, len(views), frame))
    for im in broken:
        camera = sfm.cameras.get(im.camera_id) or _main_camera(sfm, size)
        views.append(
            View(
                len(views),
                im.name,
                "unusable",
                camera,
                im.cam_from_world,
                im.image_id,
                None,
                f"not attacked: {im.problem}",
                frame,
            )
        )
    missing = sum(v.photo is None and v.kind == "registered" for v in views)
    if unposed:
        notes.append(f"{unposed} images have no pose: they cannot be rendered")
    if broken:
        notes.append(f"{len(broken)} images cannot be attacked (each camera's note says why)")
    if missing:
        notes.append(f"{missing} cameras have no photo: reconstructed, not scored")
    if (unposed or missing) and virtual > 0:
        extra = virtual_views(sfm, virtual, seed, size, start=len(views), frame=frame)
        views += extra
        notes.append(f"{len(extra)} virtual viewpoints aimed at the densest points, not scored")
    return views, notes
