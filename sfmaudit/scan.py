"""One camera: render, attack and score it; and every camera of every variant in turn.

Nothing here prints or writes files; the CLI drives it and `report` writes what it returns.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from .attack import Attack
from .errors import InputError
from .gate import Threshold, camera_failures, finite
from .interpolate import interpolate_colours
from .plan import ScanPlan
from .render import FeatureMap, render
from .scores import Scores, load_photo, score
from .sfmmap import SfmMap
from .viewpoints import View
from .visibility import visib_sparse

THUMB = 192
_ERROR_SCALE = 0.5  # absolute RGB error mapped to the top of the error colormap
_OCCLUDED = np.array([255, 0, 255], np.uint8)  # magenta: dropped as occluded


@dataclass
class CameraResult:
    """What the attack recovered at one viewpoint, and how close it came to the photo."""

    view: View
    points: int  # points in the window after the z-buffer
    kept: int  # of those, left after the visibility step
    scores: Scores | None
    note: str | None  # why unscored
    timings: dict[str, float]
    thumbs: dict[str, np.ndarray] = field(default_factory=dict)  # RGB u8, THUMB px
    attack_used: str = "interpolation"  # which attack produced the reported reconstruction

    def to_dict(self, thresholds: tuple[Threshold, ...]) -> dict:
        """JSON-ready record (thumbnail paths are added by the report)."""
        return {
            **self.view.describe(),
            "scored": self.scores is not None,
            "attack_used": self.attack_used,
            "note": self.note,
            "points": self.points,
            "visible_points": self.kept,
            "scores": None
            if self.scores is None
            else {k: finite(v) for k, v in self.scores.to_dict().items()},
            "gate_failures": camera_failures(self.scores, thresholds),
            "timing_s": {k: round(v, 6) for k, v in self.timings.items()},
        }


def load_view_photo(view: View, size: int) -> tuple[np.ndarray | None, str | None, float]:
    """The view's photo cropped like its feature map, or None and why; plus seconds taken."""
    if view.photo is None:
        return None, view.note or "no photo", 0.0
    start = time.perf_counter()
    try:
        photo = load_photo(view.photo, view.crop(size))
    except InputError as e:
        return None, f"photo unusable: {e.problem}", time.perf_counter() - start
    return photo, None, time.perf_counter() - start


def scan_view(
    sfm: SfmMap,
    view: View,
    attack: Attack,
    size: int,
    photo: np.ndarray | None,
    note: str | None,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
    floor: bool = True,
) -> CameraResult:
    """Render, attack and score one viewpoint.

    With `floor`, a cascade result is also checked against the interpolation attack on the
    same points, and the one that recovers more of the photo (higher SSIM) is reported: an
    attacker has both, so an undertrained model must never make the audit report less.
    """
    step = progress or (lambda stage: None)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    attack_size = attack.render_size(size)
    fm = attack.restrict(render(sfm, view.camera, view.cam_from_world, view.crop(attack_size)))
    timings["render_s"] = time.perf_counter() - start
    step("render")
    keep = attack.keep(fm, timings)
    image = attack.reconstruct(fm, keep, timings)
    if attack_size != size:  # same window at another scale: score at the report's size
        image = cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR)
    step("inference")
    scores = None
    used = attack.kind
    if photo is not None:
        start = time.perf_counter()
        scores = score(image, photo)
        if floor and attack.cascade is not None and fm.rgb is not None:
            # Exactly the fallback attack (VisibSparse, interpolation at the report's size).
            full = (
                fm
                if attack_size == size
                else attack.restrict(render(sfm, view.camera, view.cam_from_world, view.crop(size)))
            )
            plain = interpolate_colours(full, visib_sparse(full))
            plain_scores = score(plain, photo)
            if plain_scores.ssim > scores.ssim:
                image, scores, used = plain, plain_scores, "interpolation"
        timings["score_s"] = time.perf_counter() - start
    thumbs = {"points": points_thumb(fm, keep, thumb), "recon": image_thumb(image, thumb)}
    if photo is not None:
        thumbs["photo"] = image_thumb(photo, thumb)
        thumbs["error"] = error_thumb(image, photo, thumb)
    step("scoring")
    return CameraResult(
        view, int(fm.valid.sum()), int(keep.sum()), scores, note, timings, thumbs, used
    )


# ---------------------------------------------------------------- thumbnails


def image_thumb(image: np.ndarray, size: int) -> np.ndarray:
    """An (H, W, 3) image in [0, 1] as a size×size RGB u8 thumbnail."""
    small = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    return np.clip(small * 255 + 0.5, 0, 255).astype(np.uint8)


def error_thumb(pred: np.ndarray, target: np.ndarray, size: int) -> np.ndarray:
    """Per-pixel mean absolute error, inferno-coloured (black: exact, yellow: >= 0.5 off)."""
    error = np.abs(pred - target).mean(axis=2)
    level = np.clip(error / _ERROR_SCALE * 255, 0, 255).astype(np.uint8)
    coloured = cv2.applyColorMap(level, cv2.COLORMAP_INFERNO)
    small = cv2.resize(coloured, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(small, cv2.COLOR_BGR2RGB)


def points_thumb(fm: FeatureMap, keep: np.ndarray, size: int) -> np.ndarray:
    """The projected points on black: own colour (or depth hue), occluded ones magenta."""
    h, w = fm.depth.shape
    out = np.zeros((size, size, 3), np.uint8)
    ys, xs = np.nonzero(fm.valid)
    if len(ys) == 0:
        return out
    if fm.rgb is not None:
        colours = fm.rgb[ys, xs]
    else:
        inv = 1 / fm.depth[ys, xs]
        level = (inv - inv.min()) / max(float(inv.max() - inv.min()), 1e-12) * 255
        lut = cv2.applyColorMap(level.astype(np.uint8)[None], cv2.COLORMAP_TURBO)[0]
        colours = cv2.cvtColor(lut[None], cv2.COLOR_BGR2RGB)[0]
    tx, ty = xs * size // w, ys * size // h
    kept = keep[ys, xs]
    # 2x2 dots: single pixels of a sparse map all but vanish at thumbnail size.
    for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)):
        yy, xx = np.minimum(ty + dy, size - 1), np.minimum(tx + dx, size - 1)
        out[yy[kept], xx[kept]] = colours[kept]
    for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)):
        # Drawn last so that a dropped point is never hidden under a kept neighbour.
        yy, xx = np.minimum(ty + dy, size - 1), np.minimum(tx + dx, size - 1)
        out[yy[~kept], xx[~kept]] = _OCCLUDED
    return out


# ---------------------------------------------------------------- many cameras, many variants


def iter_scan(
    plan: ScanPlan,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
) -> Iterator[tuple[int, CameraResult]]:
    """(variant index, result) for every view and variant; each photo is read once per view."""
    for view in plan.views:
        photo, note, photo_s = load_view_photo(view, plan.size)
        for i, variant in enumerate(plan.variants):
            result = scan_view(
                variant.sfm, view, variant.attack, plan.size, photo, note, thumb, progress
            )
            if photo_s:
                result.timings["photo_s"] = photo_s
            yield i, result
