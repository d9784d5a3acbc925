"""One camera: render, attack and score it; and every camera of every variant in turn.

Nothing here prints or writes files; the CLI drives it and `report` writes what it returns.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Iterator

import cv2
import numpy as np

from .attack import Attack
from .errors import InputError
from .interpolate import interpolate_colours
from .leak import (
    GREY,
    Candidate,
    Reference,
    best_leak,
    reference_candidates,
    reference_of,
)
from .patches import PatchAttack, paste
from .plan import ScanPlan
from .reidentify import identify
from .render import Crop, FeatureMap, render
from .results import CameraResult, reid_metrics  # noqa: F401 (reid_metrics: re-exported)
from .scores import Scores, Target, load_photo, score
from .sfmmap import SfmMap
from .viewpoints import View
from .visibility import visib_sparse

THUMB = 192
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


def _to_size(image: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """The same window at the report's scale (the nets work at their training density)."""
    if image.shape[:2] == shape[:2]:
        return image
    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def _attack_image(
    attack: Attack, rendered: FeatureMap, shape: tuple[int, ...], timings: dict[str, float]
) -> np.ndarray:
    """One attack's reconstruction from the rendered points, at the report's size."""
    fm = attack.restrict(rendered)
    return _to_size(attack.reconstruct(fm, attack.keep(fm, timings), timings), shape)


Memo = dict[tuple, tuple[np.ndarray, Scores]]  # (points, attack) -> image, scores at one view


def scan_view(
    sfm: SfmMap,
    view: View,
    attack: Attack | tuple[Attack, ...],
    size: int,
    photo: np.ndarray | Target | None,
    note: str | None,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
    floor: bool = True,
    colour: np.ndarray | None = None,
    memo: Memo | None = None,
    points_key: object = 1.0,
    patches: tuple[PatchAttack, ...] = (),
) -> CameraResult:
    """Render, attack and score one viewpoint.

    `attack` is the variant's attack, optionally followed by attacks on subsets of its
    attributes (an attacker may ignore any). With `floor`, a cascade is also checked against
    the interpolation attack on the same points. The attack that recovers most of the photo
    (highest SSIM) is reported; every guess, and the no-information references (flat grey,
    flat `colour`), go into the camera's leak score. `memo` shares reconstructions between
    variants that hold the same points (`points_key`) and attack them the same way.
    `patches` are the release-setting attacks: at a registered camera whose keypoint shapes
    the map ships, its own decoded keypoints pasted over the named base reconstruction.
    """
    if view.kind == "unusable":  # a camera that cannot project is never rendered
        return CameraResult(view, 0, 0, None, view.note, {})
    attacks = attack if isinstance(attack, tuple) else (attack,)
    main = attacks[0]
    # A view's photo statistics serve every variant: callers may pass them prepared.
    target = photo if isinstance(photo, Target) or photo is None else Target.of(photo)
    photo = None if target is None else target.image
    step = progress or (lambda stage: None)
    timings: dict[str, float] = {}
    memo = {} if memo is None else memo
    start = time.perf_counter()
    rendered = render(sfm, view.camera, view.cam_from_world, view.crop(main.render_size(size)))
    fm = main.restrict(rendered)
    timings["render_s"] = time.perf_counter() - start
    step("render")
    keep = main.keep(fm, timings)
    report = view.crop(size)
    shape = (report.out_h, report.out_w, 3)
    key = (points_key, main.key)
    cached = memo.get(key)
    image = cached[0] if cached else _to_size(main.reconstruct(fm, keep, timings), shape)
    step("inference")
    result = CameraResult(view, int(fm.valid.sum()), int(keep.sum()), None, note, timings)
    result.attack_used = main.kind
    if photo is not None:
        start = time.perf_counter()
        images = {main.name: image}
        if key not in memo:
            memo[key] = (image, score(image, target))
        candidates = [Candidate(main.name, "attack", memo[key][1])]
        if floor and main.cascade is not None and fm.rgb is not None:
            # The fallback attack, at the nets' density: an attacker has both.
            plain = _to_size(interpolate_colours(fm, visib_sparse(fm)), shape)
            images["interpolation"] = plain
            candidates.append(Candidate("interpolation", "attack", score(plain, target)))
        timings["score_s"] = time.perf_counter() - start
        start = time.perf_counter()
        for sub in attacks[1:]:
            sub_key = (points_key, sub.key)
            if sub_key not in memo:
                sub_image = _attack_image(sub, rendered, shape, {})
                memo[sub_key] = (sub_image, score(sub_image, target))
            images[sub.name] = memo[sub_key][0]
            candidates.append(Candidate(sub.name, "attack", memo[sub_key][1]))
        if len(attacks) > 1:
            timings["subsets_s"] = time.perf_counter() - start
        if patches and view.image_id is not None and sfm.keypoints is not None:
            start = time.perf_counter()
            release = _release_candidates(
                sfm, view, patches, fm, images, report, target, memo, points_key, timings
            )
            candidates += release
            timings["patches_s"] = time.perf_counter() - start
        candidates += reference_candidates(target, colour)
        best = max((c for c in candidates if c.kind == "attack"), key=lambda c: c.scores.ssim)
        image = images[best.name]
        result.scores, result.attack_used = best.scores, _kind(best.name)
        result.candidates = candidates
        result.reference = reference_of(candidates)
        result.leak = best_leak(candidates, result.reference)
    result.thumbs = _thumbs(fm, keep, image, photo, result.reference, colour, thumb)
    result.image = image
    step("scoring")
    return result


def _release_candidates(
    sfm: SfmMap,
    view: View,
    patches: tuple[PatchAttack, ...],
    fm: FeatureMap,
    images: dict[str, np.ndarray],
    report: Crop,
    target: Target,
    memo: Memo,
    points_key: object,
    timings: dict[str, float],
) -> list[Candidate]:
    """The release-setting attacks at a registered camera (none if it ships no keypoints)."""
    keypoints = pasted = None
    if any((points_key, p.key) not in memo for p in patches):  # else a variant did it already
        keypoints = sfm.keypoints.read(sfm, view.image_id)
        if keypoints is None or not len(keypoints):
            return []
    out = []
    for patch in patches:
        key = (points_key, patch.key)
        if key not in memo:
            if pasted is None:  # every patch attack pastes the same decoded patches
                start = time.perf_counter()
                decoded = patch.decoder(keypoints.descriptors)
                timings["decode_s"] = time.perf_counter() - start
                start = time.perf_counter()
                pasted = paste((report.out_h, report.out_w), report, keypoints, decoded)
                timings["paste_s"] = time.perf_counter() - start
            image = patch.reconstruct(_patch_base(patch, images, fm, report), pasted)
            memo[key] = (image, score(image, target))
        images[patch.name] = memo[key][0]
        out.append(Candidate(patch.name, "attack", memo[key][1]))
    return out


def _patch_base(
    patch: PatchAttack, images: dict[str, np.ndarray], fm: FeatureMap, report: Crop
) -> np.ndarray:
    """What the patches are pasted on: the named cascade's image, else interpolation or grey."""
    if patch.base in images:
        return images[patch.base]
    shape = (report.out_h, report.out_w, 3)
    if "C" in patch.attrs and fm.rgb is not None:
        if "interpolation" not in images:
            images["interpolation"] = _to_size(interpolate_colours(fm, visib_sparse(fm)), shape)
        return images["interpolation"]
    return np.full(shape, GREY, np.float32)


def _kind(name: str) -> str:
    """'cascade', 'interpolation' or 'patches' from a candidate's name (e.g. 'cascade zD')."""
    return name.split()[0]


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


def scan_one_view(
    plan: ScanPlan,
    view: View,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
) -> list[CameraResult]:
    """Every variant's result at one view (the photo read once, reconstructions shared)."""
    photo, note, photo_s = load_view_photo(view, plan.size)
    target = None if photo is None else Target.of(photo)  # once per view, not per variant
    memo: Memo = {}  # variants holding the same points share their reconstructions
    out = []
    for variant in plan.variants:
        result = scan_view(
            variant.sfm,
            view,
            variant.attacks,
            plan.size,
            target,
            note,
            thumb,
            progress,
            colour=variant.colour,
            memo=memo,
            points_key=variant.points_key,
            patches=variant.patches,
        )
        if photo_s:
            result.timings["photo_s"] = photo_s
        if plan.gallery is not None and result.scores is not None and view.image_id is not None:
            start = time.perf_counter()
            embedding = plan.gallery.net.embed([result.image])[0]
            result.reid = identify(plan.gallery, plan.sfm, view.image_id, embedding)
            result.timings["reid_s"] = time.perf_counter() - start
        result.image = None  # 200 cameras of full-size images need not stay in memory
        out.append(result)
    return out


_WORKER_PLAN: ScanPlan | None = None  # the plan a forked worker inherited


def _worker(index: int) -> list[CameraResult]:
    """One view in a worker process; the view itself stays behind (the parent has it)."""
    assert _WORKER_PLAN is not None
    results = scan_one_view(_WORKER_PLAN, _WORKER_PLAN.views[index])
    for r in results:
        r.view = None  # pycolmap cameras need not cross the pipe
    return results


def iter_scan(
    plan: ScanPlan,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
    jobs: int = 1,
) -> Iterator[tuple[int, CameraResult]]:
    """(variant index, result) for every view and variant, in view order.

    With `jobs` > 1 the views run in forked worker processes that inherit the plan (map,
    sessions, gallery); results are the same as with one job, apart from timings. The plan's
    onnxruntime sessions must then use one thread each (`ScanOptions.threads=1`): a forked
    process has no copy of a session's thread pool.
    """
    step = progress or (lambda stage: None)
    # A time budget stops before a view is started once it is spent (views in spread order).
    deadline = None if plan.time_budget is None else time.monotonic() + plan.time_budget
    if jobs <= 1 or len(plan.views) <= 1:
        for view in plan.views:
            if deadline is not None and time.monotonic() > deadline:
                return
            yield from enumerate(scan_one_view(plan, view, thumb, progress))
        return
    global _WORKER_PLAN
    _WORKER_PLAN = plan
    try:
        with multiprocessing.get_context("fork").Pool(jobs) as pool:
            for index, results in enumerate(pool.imap(_worker, range(len(plan.views)))):
                for i, result in enumerate(results):
                    result.view = plan.views[index]
                    for stage in ("render", "inference", "scoring"):
                        step(stage)
                    yield i, result
                if deadline is not None and time.monotonic() > deadline:
                    return  # leaving the pool terminates the views still running
    finally:
        _WORKER_PLAN = None
