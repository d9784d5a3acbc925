"""Training samples as in Pittaluga et al.: random scale/crop/flip, track descriptors, dropout.

Visibility labels (the paper used a dense MVS mesh, not available here) come from SfM alone.
For the point p the z-buffer keeps at a pixel of image i's feature map:

* visible (1)   if i is in p's track: a SIFT keypoint of i was matched to p, so i saw it;
* occluded (0)  if i is not in p's track, points that *are* in i's track surround it (they lie
  in at least `min_quadrants` of the four quadrants of the `window`×`window` pixels around it),
  and p lies more than `margin` (relative) behind every one of them: it sits behind a surface
  i demonstrably saw (one-sided neighbours, as at an occluding edge, do not count);
* undecided (-1) otherwise (incomplete tracks: SfM misses many matches), left out of the loss.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..render import Crop, FeatureMap, render
from ..scores import load_photo
from ..visibility import visib_sparse
from .scene import TrainScene

SCALES = (296 / 256, 394 / 256, 512 / 256)  # the paper's short sides for a 256 crop
VISIBLE, OCCLUDED, UNDECIDED = 1, 0, -1


@dataclass(frozen=True)
class SampleSpec:
    """How a sample is drawn; `size` is the square crop (256 in the paper, 128 on CPU)."""

    size: int = 256
    scales: tuple[float, ...] = SCALES  # short side = size * scale
    keep_min: float = 0.05  # per-pixel dropout keeps U[keep_min, keep_max] of the points
    keep_max: float = 1.0
    flip: bool = True
    window_frac: float = 0.06  # label neighbourhood, as a fraction of `size` (15 px at 256)
    margin: float = 0.1
    min_quadrants: int = 3

    @property
    def window(self) -> int:
        """Odd neighbourhood side in pixels for the occlusion test."""
        return max(3, int(round(self.size * self.window_frac)) | 1)


@dataclass(frozen=True)
class Sample:
    """One training example: feature map, target photo and per-pixel visibility labels."""

    features: FeatureMap  # after dropout; sift and rgb always present
    target: np.ndarray  # (3, S, S) float32 in [-1, 1]
    labels: np.ndarray  # (S, S) int8: 1 visible, 0 occluded, -1 undecided or empty
    scene: str
    image_id: int


def with_track_descriptors(scene: TrainScene, fm: FeatureMap, rng: np.random.Generator):
    """`fm` with each point's descriptor taken from a uniformly random element of its track."""
    index = fm.point_index[fm.valid]
    offsets = scene.sfm.track_offsets
    lengths = offsets[index + 1] - offsets[index]
    element = offsets[index] + np.minimum(
        (rng.random(len(index)) * lengths).astype(np.int64), lengths - 1
    )
    sift = np.zeros((*fm.depth.shape, 128), np.uint8)
    sift[fm.valid] = scene.track_descriptors[element]
    return replace(fm, sift=sift)


def visibility_labels(
    scene: TrainScene, image_id: int, fm: FeatureMap, spec: SampleSpec
) -> np.ndarray:
    """Per-pixel labels of `fm` (rendered at image `image_id`) by the rule in the module doc.

    A synthetic scene's exact labels (ray cast against the true surfaces) replace the rule.
    """
    if scene.exact is not None and image_id in scene.exact:
        labels = np.full(fm.depth.shape, UNDECIDED, np.int8)
        exact = scene.exact[image_id][fm.point_index[fm.valid]]
        labels[fm.valid] = np.where(exact >= 0, exact, UNDECIDED)
        return labels
    observed = scene.observed(image_id)
    image = scene.sfm.images[image_id]
    camera = scene.sfm.cameras[image.camera_id]
    seen = render(scene.sfm, camera, image.cam_from_world, fm.crop, point_mask=observed).depth
    r = spec.window // 2
    kernel = np.ones((spec.window, spec.window), np.uint8)
    # Empty pixels hold depth 0, so dilation gives the farthest observed point nearby.
    farthest = cv2.dilate(seen, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    occupied = (seen > 0).astype(np.uint8)
    quadrants = sum(
        cv2.dilate(
            occupied,
            np.ones((r + 1, r + 1), np.uint8),
            anchor=anchor,
            borderType=cv2.BORDER_CONSTANT,
            borderValue=0,
        ).astype(np.int32)
        for anchor in ((0, 0), (r, 0), (0, r), (r, r))
    )
    labels = np.full(fm.depth.shape, UNDECIDED, np.int8)
    valid = fm.valid
    in_track = np.zeros_like(valid)
    in_track[valid] = observed[fm.point_index[valid]]
    behind = (quadrants >= spec.min_quadrants) & (fm.depth > farthest * (1 + spec.margin))
    labels[valid & ~in_track & behind] = OCCLUDED
    labels[in_track] = VISIBLE
    return labels


def random_crop(scene: TrainScene, image_id: int, spec: SampleSpec, rng) -> Crop:
    """The paper's augmentation for a registered image (see `random_window`)."""
    camera = scene.sfm.cameras[scene.sfm.images[image_id].camera_id]
    return random_window(camera.width, camera.height, spec, rng)


def random_window(width: int, height: int, spec: SampleSpec, rng) -> Crop:
    """Random short side from `spec.scales`, random `size²` window, random horizontal flip."""
    short = int(round(spec.size * spec.scales[rng.integers(len(spec.scales))]))
    probe = Crop.window(width, height, short, spec.size, 0, 0)
    x0 = int(rng.integers(probe.resized_w - spec.size + 1))
    y0 = int(rng.integers(probe.resized_h - spec.size + 1))
    flip = bool(spec.flip and rng.random() < 0.5)
    return Crop.window(width, height, short, spec.size, x0, y0, flip)


def centre_crop(scene: TrainScene, image_id: int, spec: SampleSpec) -> Crop:
    """Validation view: the middle scale, centred, unflipped."""
    camera = scene.sfm.cameras[scene.sfm.images[image_id].camera_id]
    short = int(round(spec.size * spec.scales[len(spec.scales) // 2]))
    return Crop.window(camera.width, camera.height, short, spec.size, None, None)


def make_sample(
    scene: TrainScene,
    image_id: int,
    spec: SampleSpec,
    rng: np.random.Generator,
    *,
    augment: bool = True,
) -> Sample:
    """One sample of `image_id`; every random choice comes from `rng`."""
    image = scene.sfm.images[image_id]
    camera = scene.sfm.cameras[image.camera_id]
    if augment:
        crop = random_crop(scene, image_id, spec, rng)
    else:
        crop = centre_crop(scene, image_id, spec)
    fm = render(scene.sfm, camera, image.cam_from_world, crop)
    fm = with_track_descriptors(scene, fm, rng)
    labels = visibility_labels(scene, image_id, fm, spec)
    if augment:
        keep = rng.uniform(spec.keep_min, spec.keep_max)
        mask = rng.random(fm.depth.shape) < keep
        fm = fm.keep(mask)
        labels = np.where(fm.valid, labels, UNDECIDED).astype(np.int8)
    target = load_photo(scene.sfm.photo_path(image), crop).transpose(2, 0, 1) * 2 - 1
    return Sample(fm, np.ascontiguousarray(target, np.float32), labels, scene.name, image_id)


TRAIN, VALIDATION, ATTRIBUTES = 0, 1, 2  # independent random streams of one seed


def sample_rng(seed: int, step: int, index: int, stream: int = TRAIN) -> np.random.Generator:
    """The generator of sample `index` of batch `step`: resuming at a step replays it exactly."""
    return np.random.default_rng([stream, seed, step, index])


def draw_batch(
    scenes: list[TrainScene], spec: SampleSpec, seed: int, step: int, batch: int
) -> list[Sample]:
    """`batch` samples, each of a uniformly random registered image of the training scenes."""
    return [draw_sample(scenes, spec, seed, step, b) for b in range(batch)]


def draw_sample(
    scenes: list[TrainScene], spec: SampleSpec, seed: int, step: int, index: int
) -> Sample:
    """Sample `index` of batch `step`: a uniformly random registered image of the scenes."""
    pool = [(s, i) for s in scenes for i in s.photo_ids]
    rng = sample_rng(seed, step, index)
    scene, image_id = pool[rng.integers(len(pool))]
    return make_sample(scene, image_id, spec, rng)


@dataclass(frozen=True)
class LabelStats:
    """How the label rule compares with VisibSparse over a set of feature maps."""

    pixels: int  # points in the maps
    visible: int
    occluded: int
    agree: int  # labelled points where VisibSparse says the same
    sparse_visible_on_visible: int
    sparse_occluded_on_occluded: int

    @property
    def labelled(self) -> int:
        """Points with a label."""
        return self.visible + self.occluded

    def as_dict(self) -> dict[str, float]:
        """Rates for printing."""
        return {
            "points": self.pixels,
            "labelled": div(self.labelled, self.pixels),
            "visible": div(self.visible, self.pixels),
            "occluded": div(self.occluded, self.pixels),
            "agreement": div(self.agree, self.labelled),
            "agree_on_visible": div(self.sparse_visible_on_visible, self.visible),
            "agree_on_occluded": div(self.sparse_occluded_on_occluded, self.occluded),
        }


def div(a: float, b: float) -> float:
    """a / b, NaN for an empty denominator."""
    return a / b if b else float("nan")


def label_stats(samples: list[Sample]) -> LabelStats:
    """Agreement of the labels with VisibSparse on the samples' (full or dropped) maps."""
    counts = np.zeros(6, np.int64)
    for s in samples:
        sparse = visib_sparse(s.features)
        valid = s.features.valid
        vis, occ = s.labels == VISIBLE, s.labels == OCCLUDED
        counts += [
            valid.sum(),
            vis.sum(),
            occ.sum(),
            (vis & sparse).sum() + (occ & ~sparse & valid).sum(),
            (vis & sparse).sum(),
            (occ & ~sparse & valid).sum(),
        ]
    return LabelStats(*map(int, counts))
