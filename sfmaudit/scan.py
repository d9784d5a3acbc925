"""Scanning logic: which viewpoints, which attack, per-camera scores, aggregates and the CI gate.

Nothing here prints or writes files; `scan_cli` drives it and `report` writes what it returns.
"""

from __future__ import annotations

import math
import operator
import re
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from .cascade import Cascade, Manifest, SessionCache, load_cascade, variant_key
from .errors import InputError
from .interpolate import interpolate_colours
from .render import Crop, FeatureMap, project, render
from .scores import Scores, load_photo, score
from .sfmmap import SfmMap
from .strip import StripSpec
from .visibility import visib_sparse

METRICS = ("ssim", "mae", "psnr")
AGGREGATES = ("mean", "median", "worst")
# Which direction means "more of the scene leaked": structure and signal up, error down.
LEAK_HIGH = {"ssim": True, "psnr": True, "mae": False}
# Why these defaults: Pittaluga et al.'s best z+D+C reconstructions score SSIM about 0.45 on
# MegaDepth and are recognisable scenes. A mean above 0.5 means the map leaks at least that much
# on average; 0.5 rather than 0.45 leaves a margin for flat, textureless photos, which even a grey
# guess matches moderately well. Any single view above 0.7 is close to a photograph of that place.
DEFAULT_FAIL_ON = ("ssim>0.5", "worst_ssim>0.7")
VISIB_THRESHOLD = 0.5  # VisibNet probability below which a point is dropped (scan's default)
VISIBILITY_MODES = ("net", "sparse", "none")
DEFAULT_VIRTUAL = 8
THUMB = 192
_OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": operator.ge,
    "<=": operator.le,
    ">": operator.gt,
    "<": operator.lt,
}
_EXPR = re.compile(
    r"^\s*(?:(mean|median|worst)_)?(ssim|mae|psnr)\s*(>=|<=|>|<)\s*"
    r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$"
)
_ERROR_SCALE = 0.5  # absolute RGB error mapped to the top of the error colormap
_OCCLUDED = np.array([255, 0, 255], np.uint8)  # magenta: dropped as occluded
_PROBE = 64  # window side for judging candidate virtual viewpoints
_COVERAGE_SHARE = 0.6


# ---------------------------------------------------------------- gate


@dataclass(frozen=True)
class Threshold:
    """One `--fail-on` condition, e.g. `median_ssim>0.4`: the map leaks when it holds."""

    aggregate: str
    metric: str
    op: str
    value: float

    @classmethod
    def parse(cls, text: str) -> Threshold:
        """Parse `[mean_|median_|worst_](ssim|mae|psnr)(>|>=|<|<=)NUMBER`; bare means mean."""
        match = _EXPR.match(text)
        if not match:
            raise ValueError(
                f"bad threshold {text!r}: want e.g. ssim>0.5, median_ssim>0.4, worst_mae<0.1"
            )
        agg, metric, op, value = match.groups()
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"bad threshold {text!r}: the value must be finite")
        return cls(agg or "mean", metric, op, number)

    @property
    def text(self) -> str:
        """Canonical spelling, aggregate always named."""
        return f"{self.aggregate}_{self.metric}{self.op}{self.value:g}"

    def holds(self, value: float | None) -> bool:
        """Whether `value` crosses the threshold (an absent value never does)."""
        return value is not None and not math.isnan(value) and _OPS[self.op](value, self.value)


def parse_gate(exprs: Iterable[str]) -> tuple[Threshold, ...]:
    """All thresholds of repeated and/or comma-separated `--fail-on` values."""
    parts = [p for raw in exprs for p in raw.split(",") if p.strip()]
    if not parts:
        raise ValueError("no threshold given")
    return tuple(Threshold.parse(p) for p in parts)


# ---------------------------------------------------------------- aggregates and verdict


@dataclass(frozen=True)
class Aggregate:
    """Mean, median and worst (most leaking) of each metric over the scored cameras."""

    cameras: int
    scored: int
    values: dict[str, dict[str, float]]  # aggregate -> metric -> value; empty when none scored
    worst_camera: dict[str, str]  # metric -> name of the camera that leaks most by it

    def value(self, aggregate: str, metric: str) -> float | None:
        """One aggregate value, or None when nothing was scored."""
        return self.values.get(aggregate, {}).get(metric)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "cameras": self.cameras,
            "scored": self.scored,
            **{a: {m: finite(v) for m, v in self.values.get(a, {}).items()} for a in AGGREGATES},
            "worst_camera": dict(self.worst_camera),
        }


def finite(value: float | None) -> float | None:
    """JSON has no infinity: an identical image's PSNR becomes null."""
    return None if value is None or not math.isfinite(value) else float(value)


def aggregate(results: list[CameraResult]) -> Aggregate:
    """Aggregates over the results that have scores."""
    scored = [r for r in results if r.scores is not None]
    values: dict[str, dict[str, float]] = {}
    worst_camera: dict[str, str] = {}
    if scored:
        values = {a: {} for a in AGGREGATES}
        for metric in METRICS:
            column = np.array([getattr(r.scores, metric) for r in scored], np.float64)
            pick = int(np.argmax(column) if LEAK_HIGH[metric] else np.argmin(column))
            values["mean"][metric] = float(column.mean())
            values["median"][metric] = float(np.median(column))
            values["worst"][metric] = float(column[pick])
            worst_camera[metric] = scored[pick].view.name
    return Aggregate(len(results), len(scored), values, worst_camera)


@dataclass(frozen=True)
class Verdict:
    """leak (a threshold holds), pass (none does) or unscored (no photo to compare with)."""

    status: str
    triggered: tuple[str, ...] = ()  # e.g. "mean_ssim>0.5 (0.62)"

    @property
    def exit_code(self) -> int:
        """0 pass, 1 leak, 2 nothing could be measured (an input problem)."""
        return {"pass": 0, "leak": 1}.get(self.status, 2)


def judge(agg: Aggregate, thresholds: tuple[Threshold, ...]) -> Verdict:
    """The verdict of the gate on these aggregates."""
    if agg.scored == 0:
        return Verdict("unscored")
    hits = tuple(
        f"{t.text} ({agg.value(t.aggregate, t.metric):.4g})"
        for t in thresholds
        if t.holds(agg.value(t.aggregate, t.metric))
    )
    return Verdict("leak" if hits else "pass", hits)


def camera_failures(scores: Scores | None, thresholds: tuple[Threshold, ...]) -> list[str]:
    """Thresholds this camera crosses on its own values (the aggregate prefix does not apply)."""
    if scores is None:
        return []
    out = []
    for t in thresholds:
        value = getattr(scores, t.metric)
        if t.holds(value):
            out.append(f"{t.metric}{t.op}{t.value:g} ({value:.4g}; gate {t.text})")
    return out


# ---------------------------------------------------------------- viewpoints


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

    def crop(self, size: int) -> Crop:
        """The centre window the feature map covers."""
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
    n = len(points)
    if count >= n:
        return np.arange(n)
    chosen = [int(np.random.default_rng(seed).integers(n))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.sort(np.array(chosen))


def _main_camera(sfm: SfmMap, size: int) -> pycolmap.Camera:
    """The camera most images use (lowest id on ties); a PINHOLE of 60° if there is none."""
    counts = Counter(im.camera_id for im in sfm.images.values())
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


def virtual_views(sfm: SfmMap, count: int, seed: int, size: int, start: int = 0) -> list[View]:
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
            )
        )
    return views


def plan_views(
    sfm: SfmMap, max_cameras: int | None, virtual: int, seed: int, size: int
) -> tuple[list[View], list[str]]:
    """Registered views (all, or `max_cameras` spread out) plus virtual ones where needed."""
    images = [sfm.images[i] for i in sorted(sfm.images)]
    posed = [im for im in images if im.cam_from_world is not None]
    notes = []
    if max_cameras is not None and max_cameras < len(posed):
        centres = camera_centres([im.cam_from_world for im in posed])
        posed = [posed[i] for i in farthest_point_sample(centres, max_cameras, seed)]
        notes.append(f"{len(posed)} of {len(images)} cameras, spread over the map (seed {seed})")
    unposed = len(images) - sum(im.cam_from_world is not None for im in images)
    views = []
    for im in posed:
        photo = sfm.photo_path(im)
        views.append(
            View(
                len(views),
                im.name,
                "registered",
                sfm.cameras[im.camera_id],
                im.cam_from_world,
                im.image_id,
                photo,
                None if photo else "no photo",
            )
        )
    missing = sum(v.photo is None for v in views)
    if unposed:
        notes.append(f"{unposed} images have no pose: they cannot be rendered")
    if missing:
        notes.append(f"{missing} cameras have no photo: reconstructed, not scored")
    if (unposed or missing) and virtual > 0:
        extra = virtual_views(sfm, virtual, seed, size, start=len(views))
        views += extra
        notes.append(f"{len(extra)} virtual viewpoints aimed at the densest points, not scored")
    return views, notes


# ---------------------------------------------------------------- attack


@dataclass
class Attack:
    """How one variant is attacked: the cascade, or interpolation when no model is installed."""

    attrs: tuple[str, ...]
    visibility: str  # net | sparse | none
    threshold: float = VISIB_THRESHOLD
    cascade: Cascade | None = None
    fallback: str | None = None  # why the interpolation attack is used

    @property
    def kind(self) -> str:
        """'cascade' or 'interpolation'."""
        return "interpolation" if self.cascade is None else "cascade"

    @property
    def variant(self) -> str:
        """Variant key, e.g. zDC."""
        return variant_key(self.attrs)

    @property
    def refine(self) -> bool:
        """Whether RefineNet runs."""
        return self.cascade is not None and self.cascade.refine is not None

    def render_size(self, size: int) -> int:
        """Side of the feature map the attack works on; its output is resized to `size`."""
        return size if self.cascade is None else self.cascade.render_size(size)

    def describe(self) -> dict:
        """JSON-ready facts about the attack."""
        return {
            "attack": self.kind,
            "fallback_reason": self.fallback,
            "variant": self.variant,
            "attrs": list(self.attrs),
            "visibility": self.visibility,
            "visib_threshold": self.threshold if self.visibility == "net" else None,
            "refine": self.refine,
            "models": [e.describe() for e in (self.cascade.entries if self.cascade else [])],
        }

    def restrict(self, fm: FeatureMap) -> FeatureMap:
        """The feature map with only the attributes this attack may use (`--attrs`)."""
        return replace(
            fm,
            sift=fm.sift if "D" in self.attrs else None,
            rgb=fm.rgb if "C" in self.attrs else None,
        )

    def keep(self, fm: FeatureMap, timings: dict[str, float]) -> np.ndarray:
        """Pixels whose point survives the visibility step."""
        start = time.perf_counter()
        if self.visibility == "net":
            assert self.cascade is not None
            mask = fm.valid & (self.cascade.visibility(fm) >= self.threshold)
            timings["visib_s"] = time.perf_counter() - start
        elif self.visibility == "sparse":
            mask = visib_sparse(fm)
            timings["visib_s"] = time.perf_counter() - start
        else:
            mask = fm.valid
        return mask

    def reconstruct(self, fm: FeatureMap, keep: np.ndarray, timings: dict[str, float]):
        """(H, W, 3) image in [0, 1] from the points at `keep`."""
        if self.cascade is None:
            start = time.perf_counter()
            image = interpolate_colours(fm, keep)
            timings["interpolate_s"] = time.perf_counter() - start
            return image
        # Unlike the reference code, which multiplies its mask by 0 and adds 1, apply it.
        return self.cascade.reconstruct(fm.keep(keep), timings)


def make_attack(
    sfm: SfmMap,
    manifest: Manifest | None,
    cache: SessionCache,
    *,
    size: int,
    models_dir: Path,
    attrs: tuple[str, ...] | None = None,
    visibility: str | None = None,
    threshold: float = VISIB_THRESHOLD,
    refine: bool = True,
) -> Attack:
    """The cascade for the map's attributes (or `attrs`), else the interpolation fallback.

    `visibility=None` means VisibNet when installed, else VisibSparse. The defaults are
    `sfmaudit scan`'s.
    """
    attrs = sfm.attributes if attrs is None else attrs
    key = variant_key(attrs)
    if manifest is None:
        fallback = f"no models installed ({models_dir / 'manifest.json'} not found)"
        cascade = None
    else:
        want_visib = visibility == "net" or (
            visibility is None and manifest.find("visib", key) is not None
        )
        cascade = load_cascade(manifest, attrs, cache, visib=want_visib, refine=refine)
        fallback = None
        if cascade is None:
            have = ", ".join(manifest.variants()) or "none"
            fallback = f"no model for variant {key} in {manifest.path} (installed: {have})"
        else:
            for entry in cascade.entries:
                if size % entry.size_multiple:
                    raise InputError(
                        entry.path, f"--size {size} is not a multiple of {entry.size_multiple}"
                    )
    if cascade is None and visibility == "net":
        raise InputError(models_dir, f"--visibility net needs a visib model: {fallback}")
    if visibility is None:
        visibility = "net" if cascade is not None and cascade.visib is not None else "sparse"
    return Attack(attrs, visibility, threshold, cascade, fallback)


# ---------------------------------------------------------------- one camera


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


@dataclass(frozen=True)
class Variant:
    """One version of the map to attack: the baseline, or a what-if strip of it."""

    label: str
    spec: StripSpec | None
    sfm: SfmMap
    attack: Attack


def iter_scan(
    views: list[View],
    variants: list[Variant],
    size: int,
    thumb: int = THUMB,
    progress: Callable[[str], None] | None = None,
) -> Iterator[tuple[int, CameraResult]]:
    """(variant index, result) for every view and variant; each photo is read once per view."""
    for view in views:
        photo, note, photo_s = load_view_photo(view, size)
        for i, variant in enumerate(variants):
            result = scan_view(
                variant.sfm, view, variant.attack, size, photo, note, thumb, progress
            )
            if photo_s:
                result.timings["photo_s"] = photo_s
            yield i, result
