"""One camera: render, attack and score it; and every camera of every variant in turn.

Nothing here prints or writes files; the CLI drives it and `report` writes what it returns.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .attack import (
    Attack,
    CascadeAttack,
    Memo,
    PlanContext,
    ViewContext,
    planned_attacks,
)
from .consistency import camera_note
from .errors import InputError
from .leak import GREY, Candidate, Reference, best_leak, reference_of
from .plan import ScanPlan
from .reidentify import identify
from .render import FeatureMap
from .results import CameraResult, reid_metrics  # noqa: F401 (reid_metrics: re-exported)
from .scores import Target, load_photo
from .sfmmap import SfmMap
from .viewpoints import View

THUMB = 192


@dataclass(frozen=True)
class ViewPhoto:
    """A view's photo as every variant scores against it."""

    image: np.ndarray | None
    target: Target | None
    note: str | None  # why it cannot be scored, and what the database check said
    seconds: float


_ERROR_SCALE = 0.5  # absolute RGB error mapped to the top of the error colormap
_OCCLUDED = np.array([255, 0, 255], np.uint8)  # magenta: dropped as occluded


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


def run_attacks(
    ctx: ViewContext,
    attacks: tuple[Attack, ...],
    note: str | None,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
) -> CameraResult:
    """Run one variant's attacks at a view (its own attack first) and score every guess.

    The attack that recovers most of the photo (highest SSIM) is reported; every guess, the
    no-information references included, goes into the camera's leak score.
    """
    view = ctx.view
    if view.kind == "unusable":  # a camera that cannot project is never rendered
        return CameraResult(view, 0, 0, None, view.note, {})
    main = attacks[0]
    step = progress or (lambda stage: None)
    fm, keep = ctx.points(main)
    step("render")
    main_scores = ctx.run(main)
    step("inference")
    result = CameraResult(view, int(fm.valid.sum()), int(keep.sum()), None, note, ctx.timings)
    result.attack_used = main.family
    image = ctx.images[main.name]
    if ctx.target is not None:
        candidates = [Candidate(main.name, main.kind, main_scores)]
        for attack in attacks[1:]:
            start = time.perf_counter()
            scores = ctx.run(attack)
            ctx.timings[attack.stage] = ctx.timings.get(attack.stage, 0.0) + (
                time.perf_counter() - start
            )
            if scores is not None:
                candidates.append(Candidate(attack.name, attack.kind, scores))
        best = max((c for c in candidates if c.kind == "attack"), key=lambda c: c.scores.ssim)
        family = {a.name: a.family for a in attacks}
        image = ctx.image_of(best.name)
        result.scores, result.attack_used = best.scores, family[best.name]
        result.candidates = candidates
        result.reference = reference_of(candidates)
        result.leak = best_leak(candidates, result.reference)
    photo = None if ctx.target is None else ctx.target.image
    result.thumbs = _thumbs(fm, keep, image, photo, result.reference, ctx.colour, thumb)
    result.image = image
    step("scoring")
    return result


def scan_view(
    sfm: SfmMap,
    view: View,
    attack: CascadeAttack | tuple[CascadeAttack, ...],
    size: int,
    photo: np.ndarray | Target | None,
    note: str | None,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
    floor: bool = True,
    colour: np.ndarray | None = None,
    memo: Memo | None = None,
    content: object = (),
    patches: tuple[Attack, ...] = (),
) -> CameraResult:
    """Render, attack and score one viewpoint with `attack` (and the subset attacks after it).

    The attacks are the registry's for that attack: with `floor`, the interpolation floor;
    `patches`, the release setting's; and the flat references (grey, `colour`). `memo`
    shares reconstructions between variants that hold the same points (`content`).
    """
    attacks = attack if isinstance(attack, tuple) else (attack,)
    subsets = tuple(replace(a, stage="subsets_s") for a in attacks[1:])
    plan = PlanContext(sfm, attacks[0], subsets, None, floor=floor, patches=patches)
    # A view's photo statistics serve every variant: callers may pass them prepared.
    target = photo if isinstance(photo, Target) or photo is None else Target.of(photo)
    ctx = ViewContext(sfm, view, size, target, colour, {} if memo is None else memo, content)
    ctx.main = attacks[0]
    return run_attacks(ctx, planned_attacks(plan), note, thumb, progress)


def _thumbs(
    fm: FeatureMap,
    keep: np.ndarray,
    image: np.ndarray,
    photo: np.ndarray | None,
    reference: Reference | None,
    colour: np.ndarray | None,
    size: int,
) -> dict[str, np.ndarray]:
    """Thumbnails of the points, the reconstruction, and with a photo, it, the error, the guess."""
    thumbs = {"points": points_thumb(fm, keep, size), "recon": image_thumb(image, size)}
    if photo is not None:
        thumbs["photo"] = image_thumb(photo, size)
        thumbs["error"] = error_thumb(image, photo, size)
    if reference is not None:
        flat = colour if reference.best == "mean colour" and colour is not None else GREY
        thumbs["reference"] = image_thumb(np.full(photo.shape, flat, np.float32), size)
    return thumbs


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


def view_photo(plan: ScanPlan, view: View) -> ViewPhoto:
    """The view's photo read once for every variant: image, statistics, note, seconds."""
    photo, note, photo_s = load_view_photo(view, plan.size)
    if view.image_id is not None and getattr(plan.sfm, "keypoint_checks", None):
        # A database refused or rescaled for this image says so beside the camera's scores.
        checked = camera_note(plan.sfm.keypoint_checks, view.image_id)
        note = "; ".join(n for n in (note, checked) if n) or None
    target = None if photo is None else Target.of(photo)  # once per view, not per variant
    return ViewPhoto(photo, target, note, photo_s)


def scan_one_view(
    plan: ScanPlan,
    view: View,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
) -> list[CameraResult]:
    """Every variant's result at one view (the photo read once, reconstructions shared)."""
    photo = view_photo(plan, view)
    memo: Memo = {}  # variants holding the same points share their reconstructions
    return [scan_variant(plan, v, view, photo, memo, thumb, progress) for v in plan.variants]


def scan_variant(
    plan: ScanPlan,
    variant,
    view: View,
    photo: ViewPhoto,
    memo: Memo,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
) -> CameraResult:
    """One variant at one view: its attacks (sharing `memo`), then re-identification."""
    ctx = ViewContext(
        variant.sfm, view, plan.size, photo.target, variant.colour, memo, variant.content
    )
    ctx.main = variant.attack
    result = run_attacks(ctx, variant.attacks, photo.note, thumb, progress)
    if photo.seconds:
        result.timings["photo_s"] = photo.seconds
    if plan.gallery is not None and result.scores is not None and view.image_id is not None:
        start = time.perf_counter()
        embedding = plan.gallery.net.embed([result.image])[0]
        result.reid = identify(plan.gallery, plan.sfm, view.image_id, embedding)
        result.timings["reid_s"] = time.perf_counter() - start
    if plan.full_size:  # the report links each thumbnail to these (written, then dropped)
        result.full = _full_size(result, photo.image, variant.colour)
    result.image = None  # 200 cameras of full-size images need not stay in memory
    return result


def _full_size(
    result: CameraResult, photo: np.ndarray | None, colour: np.ndarray | None
) -> dict[str, np.ndarray]:
    """The reconstruction, the photo and the best flat guess at the scan's size, RGB u8."""
    if result.image is None:
        return {}
    full = {"recon": to_u8(result.image)}
    if photo is not None:
        full["photo"] = to_u8(photo)
    if result.reference is not None and photo is not None:
        flat = colour if result.reference.best == "mean colour" and colour is not None else GREY
        full["reference"] = to_u8(np.full(photo.shape, flat, np.float32))
    return full


def to_u8(image: np.ndarray) -> np.ndarray:
    """An image in [0, 1] as RGB u8."""
    return np.clip(np.asarray(image) * 255 + 0.5, 0, 255).astype(np.uint8)
