"""The paper's setting attacked like the release one: keypoint shapes inferred from context.

A map that ships one descriptor per point and no keypoint shapes (the paper's setting, what
`strip --strip keypoints` writes) still lets an attacker paste decoded patches: a SIFT
descriptor is computed in its keypoint's frame, and how the neighbouring descriptors sit
around it fixes that frame. The geometry head (`models/geometry.onnx`, trained by
`sfmaudit.train.orient`) predicts each visible point's orientation and scale from its
descriptor and its nearest visible neighbours' descriptors and offsets in the view; the
descriptor decoder's patches are then pasted through those frames, as in the release setting.

The head was trained on photos' full keypoint sets, where the neighbours' spacing tracks the
keypoints' scale; a map's observed points are a sparse, uneven subset, so its scale follows
that spacing too closely. Where the manifest holds a `scale_calibration` (fitted by `train
calibrate-scale` on training scenes' true shapes), the scale is instead regressed on the
spacing and the head's own estimate, both relative to the image's long side: `patches zD+G`.
The head's own scale stays as a second hypothesis (`patches zD+G, head scale`), since the
calibration, better on most real scenes, is worse on some (the bundled synthetic room).

A head fine-tuned on maps' observed keypoints, reading how sparse they are, is surer of real
maps' orientations but has learnt their scales, and errs more on maps unlike its training
scenes (the synthetic room: 0.45 -> 0.64 octaves). Where the manifest's entry also holds
the head trained on photos only (`alternative`), that one is the second hypothesis, at its
own scale: `patches zD+G, photo head`.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .keypoints import CameraKeypoints
from .models import default_models_dir, file_and_sha, manifest_object, verified_session
from .multiview import (
    ViewGuess,
    log_softmax,
    pooled_orientation,
    sharing_views,
    view_guess,
)
from .patches import PatchAttack, PatchDecoder, cascade_names, load_decoder_entry
from .render import project
from .visibility import visib_sparse

GEOMETRY_KEY = "geometry"
BATCH = 4096


@dataclass(frozen=True)
class GeometryEntry:
    """The manifest's "geometry" object."""

    path: Path
    sha256: str
    bins: int
    neighbours: int
    # log2(scale / side) = a + b log2(spacing / side) + c log2(head's scale / spacing)
    scale_calibration: tuple[float, float, float] | None = None
    meta: dict = field(default_factory=dict, compare=False, hash=False)
    alternative: GeometryEntry | None = None  # a second head, tried at its own scale

    def describe(self) -> dict:
        """Facts for the report."""
        keys = ("training", "validation", "parity_max_abs_diff", "scale_calibration")
        facts = {"file": self.path.name, "sha256": self.sha256, "neighbours": self.neighbours}
        return facts | {k: self.meta[k] for k in keys if k in self.meta}


def load_geometry_entry(models_dir: Path | None = None) -> GeometryEntry | None:
    """The validated "geometry" entry of the manifest; None when no head is installed."""
    manifest, raw, _ = manifest_object(models_dir, GEOMETRY_KEY)
    return None if raw is None else _entry(raw, GEOMETRY_KEY, manifest)


def _entry(raw: dict, key: str, manifest: Path, nested: bool = False) -> GeometryEntry:
    """One head's entry (`key` names it in errors), with its alternative unless `nested`."""
    if not isinstance(raw, dict):
        raise InputError(manifest, f'"{key}" must be an object')
    path, sha = file_and_sha(raw, key, manifest)
    bins, neighbours = raw.get("bins"), raw.get("neighbours")
    if not isinstance(bins, int) or not isinstance(neighbours, int) or bins < 4 or neighbours < 2:
        raise InputError(manifest, f'"{key}" needs integer "bins" (>= 4) and "neighbours" (>= 2)')
    found = raw.get("alternative")
    alternative = None
    if found is not None and not nested:
        alternative = _entry(found, f"{key}.alternative", manifest, nested=True)
    meta = {k: v for k, v in raw.items() if k != "alternative"}
    calibration = _calibration(raw, manifest)
    return GeometryEntry(path, sha, bins, neighbours, calibration, meta, alternative)


CALIBRATION_TERMS = ("intercept", "log_spacing", "log_head")


def _calibration(raw: dict, manifest: Path) -> tuple[float, float, float] | None:
    """The entry's scale calibration coefficients, None where it has none."""
    found = raw.get("scale_calibration")
    if found is None:
        return None
    values = [found.get(k) if isinstance(found, dict) else None for k in CALIBRATION_TERMS]
    if not all(isinstance(v, int | float) and np.isfinite(v) for v in values):
        raise InputError(
            manifest, f'"scale_calibration" needs finite {", ".join(CALIBRATION_TERMS)}'
        )
    return tuple(float(v) for v in values)


def neighbourhoods(xy: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point's k nearest others (indices), their offsets over the radius, and the radius
    (the median neighbour distance): the head's scale-free view of a neighbourhood."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(xy).query(xy, k + 1)
    idx = idx[:, 1:]
    off = xy[idx] - xy[:, None]
    radius = np.median(np.linalg.norm(off, axis=-1), axis=1).clip(1e-3)
    return idx, (off / radius[:, None, None]).astype(np.float32), radius


def decode_angles(logits: np.ndarray, confidence: bool = False):
    """Angle of the circular mean over the three bins around each row's argmax (and, with
    `confidence`, those bins' probability)."""
    bins = logits.shape[1]
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    near = (p.argmax(1)[:, None] + np.arange(-1, 2)) % bins
    w = np.take_along_axis(p, near, 1)
    angle = near * (2 * np.pi / bins)
    mean = np.arctan2((w * np.sin(angle)).sum(1), (w * np.cos(angle)).sum(1))
    return (mean, w.sum(1)) if confidence else mean


class GeometryHead:
    """The geometry head in one onnxruntime session, checked against its sha256."""

    def __init__(self, entry: GeometryEntry, threads: int = 1):
        self.entry = entry
        self.session = verified_session(entry.path, entry.sha256, threads, "geometry model")
        # A head fine-tuned on maps also reads how sparse its neighbourhood is in the image.
        self.reads_spacing = "spacing" in {i.name for i in self.session.get_inputs()}
        second = entry.alternative
        self.alternative = None if second is None else GeometryHead(second, threads)

    def frames(
        self, xy: np.ndarray, descriptors: np.ndarray, side: float, calibrate: bool = True
    ) -> np.ndarray:
        """(N, 2, 2) COLMAP keypoint shapes for points at `xy` (pixels) with `descriptors` in
        an image whose long side is `side` pixels; the scale through the entry's calibration
        where one ships and `calibrate`, else the head's own."""
        return self.guess(xy, descriptors, side, calibrate)[0]

    def guess(
        self, xy: np.ndarray, descriptors: np.ndarray, side: float, calibrate: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """`frames` and how sure the head is of each orientation (the probability of the
        three bins its angle is read from)."""
        log_probs, log2_scale = self.raw(xy, descriptors, side, calibrate)
        return shapes(log_probs, log2_scale)

    def raw(
        self, xy: np.ndarray, descriptors: np.ndarray, side: float, calibrate: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """(N, bins) log-probabilities of the orientation bins and (N,) log2 scales (pixels):
        the head's guess before decoding (`shapes`), the scale as `frames` has it."""
        k = self.entry.neighbours
        idx, offsets, radius = neighbourhoods(xy, k)
        d = descriptors.astype(np.float32)
        spacing = np.log2(radius / side).astype(np.float32)
        logits, log_scale = [], []
        for i in range(0, len(xy), BATCH):
            rows = slice(i, i + BATCH)
            feeds = {"centre": d[rows], "neighbours": d[idx[rows]], "offsets": offsets[rows]}
            if self.reads_spacing:
                feeds["spacing"] = spacing[rows]
            out = self.session.run(None, feeds)
            logits.append(out[0])
            log_scale.append(out[1])
        relative = np.exp(np.concatenate(log_scale))
        scale = calibrated(relative, radius, side if calibrate else None, self.entry)
        return log_softmax(np.concatenate(logits)), np.log2(scale)


def shapes(scores: np.ndarray, log2_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2, 2) keypoint shapes from orientation-bin scores and log2 scales, and each
    angle's confidence (`decode_angles`)."""
    angle, sure = decode_angles(scores, confidence=True)
    scale = np.exp2(log2_scale)
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    return np.stack([np.stack([c, -s], 1), np.stack([s, c], 1)], 1), sure


def calibrated(
    relative: np.ndarray, radius: np.ndarray, side: float | None, entry: GeometryEntry
) -> np.ndarray:
    """Scales in pixels from the head's (`relative` to the spacing `radius`): as the head has
    it, or through the entry's calibration where it has one and the image's side is known."""
    if entry.scale_calibration is None or not side:
        return relative * radius
    a, b, c = entry.scale_calibration
    log2 = a + b * np.log2(radius / side) + c * np.log2(relative)
    return np.exp2(log2) * side


_OPEN: dict[tuple, object] = {}  # (what, file, sha256, threads) -> session: one per process


def open_geometry(
    models_dir: Path | None, threads: int
) -> tuple[GeometryHead, PatchDecoder] | None:
    """The installed head and decoder, or None when either is missing."""
    models_dir = models_dir or default_models_dir()
    head_entry = load_geometry_entry(models_dir)
    decoder_entry = load_decoder_entry(models_dir)
    if head_entry is None or decoder_entry is None:
        return None
    key = (head_entry.path, head_entry.sha256, decoder_entry.path, decoder_entry.sha256, threads)
    if key not in _OPEN:
        _OPEN[key] = GeometryHead(head_entry, threads), PatchDecoder(decoder_entry, threads)
    return _OPEN[key]


@dataclass
class InferredPatchAttack(PatchAttack):
    """Decoded patches of the visible points' descriptors, pasted through inferred shapes."""

    head: GeometryHead | None = None
    calibrated: bool = True  # the manifest's scale calibration (where it has none: the head's)
    hypothesis: str = ""  # which of the scan's guesses: "" (the first), "head scale", ...
    family: str = "geometry"
    setting: str = "paper"
    stage: str = "geometry_s"

    @property
    def name(self) -> str:
        """e.g. 'patches zD+G' (G: keypoint geometry inferred from the neighbourhood), or
        'patches zD+G, head scale' (the head's own scale, beside a calibrated one)."""
        return f"patches {''.join(self.attrs)}+G" + (f", {self.hypothesis}" * bool(self.hypothesis))

    @property
    def key(self) -> tuple:
        """What decides its output on given points."""
        return ("geometry", self.attrs, self.base, self.head.entry.sha256, self.calibrated)

    def models(self) -> list[dict]:
        """The head and the decoder."""
        return [self.head.entry.describe(), self.decoder.entry.describe()]

    def model_files(self) -> list[Path]:
        """Their ONNX files (and the second head's, which opening the head opens too)."""
        second = [] if self.head.alternative is None else [self.head.entry.alternative.path]
        return [self.head.entry.path, *second, self.decoder.entry.path]

    def pasted(self, ctx):
        """The visible points' patches pasted through their inferred shapes (once per view)."""
        tag = (self.head.entry.sha256, self.calibrated)
        keypoints = ctx.shared(("inferred", *tag), lambda: _inferred(ctx, self))
        if keypoints is None:
            return None
        return ctx.shared(("pasted-inferred", *tag), lambda: self.paste_all(ctx, keypoints))


def _inferred(ctx, attack: InferredPatchAttack) -> CameraKeypoints | None:
    """The points the view shows as keypoints: their positions, the map's descriptors, shapes
    inferred from the neighbourhood, each orientation checked against the point's other
    views (`multiview.pooled_orientation`). At a registered camera, its own observations (exact
    positions, every observed point); elsewhere, the points the z-buffer and the sparse
    visibility test keep at the report's size, projected. None where the camera's own
    keypoints (true shapes) ship."""
    sfm = ctx.sfm
    if sfm.descriptors is None or (ctx.keypoints() is not None and not ctx.guess_shapes):
        # Where the camera ships its keypoints' true shapes, the release attack pastes them:
        # guessing them adds nothing (on the room, never the best of 24 cameras by any
        # metric) and would cost the scan a third of its time (bench/results/scale.md).
        return None
    found = None if ctx.view.image_id is None else observed_points(sfm, ctx.view.image_id, ctx)
    if found is None:
        found = _projected(ctx)
    points, xy, descriptors = found
    if len(points) <= attack.head.entry.neighbours:
        return None
    side = max(ctx.view.camera.width, ctx.view.camera.height)
    log_probs, log2_scale = attack.head.raw(xy, descriptors, side, attack.calibrated)
    # Each point's other views check the view's guess at its orientation (multiview.py).
    own = view_guess(sfm, points, log_probs, ctx.view.camera, ctx.view.cam_from_world)
    others = [
        other_view(sfm, attack.head, image_id)
        for image_id in sharing_views(sfm, points, ctx.view.image_id)
    ]
    others = [o for o in others if o is not None]
    frames, sure = shapes(pooled_orientation(own, others), log2_scale)
    # A patch turned the wrong way is worse than none (bench/decoder.py: random orientation
    # .427 against .491 for the colours alone), so each weighs what the head is sure of its
    # angle: on compare's held-out cameras the blend z+D rose .343 -> .352 (squared: .353).
    return CameraKeypoints(xy, frames, descriptors, weights=sure)


_OTHERS: OrderedDict = OrderedDict()  # (map, head, image) -> (map ref, ViewGuess or None)
OTHERS_CACHED = 48  # views' guesses kept: a compare's neighbouring cameras share most of them


def other_view(sfm, head: GeometryHead, image_id: int) -> ViewGuess | None:
    """The head's orientation guess at every observation of another registered image (made
    once per process for the map and head, while among the last OTHERS_CACHED used)."""
    key = (id(sfm), head.entry.sha256, image_id)
    hit = _OTHERS.get(key)
    if hit is not None and hit[0]() is sfm:
        _OTHERS.move_to_end(key)
        return hit[1]
    found = observed_points(sfm, image_id)
    guess = None
    if found is not None and len(found[0]) > head.entry.neighbours:
        points, xy, descriptors = found
        image = sfm.images[image_id]
        camera = sfm.cameras[image.camera_id]
        side = max(camera.width, camera.height)
        log_probs, _ = head.raw(xy, descriptors, side)
        guess = view_guess(sfm, points, log_probs, camera, image.cam_from_world)
    _OTHERS[key] = (weakref.ref(sfm), guess)
    while len(_OTHERS) > OTHERS_CACHED:
        _OTHERS.popitem(last=False)
    return guess


def observed_points(sfm, image_id: int, ctx=None) -> tuple[np.ndarray, ...] | None:
    """(point indices, observed positions, descriptors) of a registered image's observations
    (`SfmMap.observations`: each observation's own descriptor where the release ships it; read
    once per view through `ctx`), or None."""
    image = sfm.images.get(image_id)
    if image is None or image.points2D_xy is None:
        return None
    points, idx, descriptors = sfm.observations(image_id) if ctx is None else ctx.observations()
    if not len(points):
        return None
    return points, np.asarray(image.points2D_xy, np.float64)[idx], descriptors


def _projected(ctx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point indices, projections, descriptors) of the points a view shows at the report's
    size."""
    fm = ctx.rendered(ctx.size)
    keep = visib_sparse(fm) & fm.valid
    points = np.unique(fm.point_index[keep])
    index, uv, _ = project(ctx.sfm.xyz[points], ctx.view.camera, ctx.view.cam_from_world)
    points = points[index]
    return points, np.asarray(uv, np.float64), np.ascontiguousarray(ctx.sfm.descriptors[points])


def inferred_attacks(ctx) -> list:
    """The paper-setting patch attacks a variant allows, when a head and decoder are installed."""
    main = ctx.main
    if "D" not in main.attrs or ctx.target.descriptors is None:
        return []
    found = open_geometry(ctx.models_dir, max(1, ctx.threads))
    if found is None:
        return []
    head, decoder = found
    cascades = cascade_names((main, *ctx.subsets))
    wanted = [a for a in (("z", "D", "C"), ("z", "D")) if set(a) <= set(main.attrs)]
    return [
        InferredPatchAttack(a, decoder, cascades.get(a), head=h, calibrated=c, hypothesis=name)
        for h, c, name in hypotheses(head)
        for a in wanted
    ]


def hypotheses(head: GeometryHead) -> list[tuple[GeometryHead, bool, str]]:
    """The shapes a scan guesses, as (head, calibrated, name): the head through its
    calibration, then the alternative head at its own scale where one ships, else the head's
    own scale where a calibration ships."""
    found = [(head, True, "")]
    if head.alternative is not None:
        found.append((head.alternative, False, "photo head"))
    elif head.entry.scale_calibration is not None:
        found.append((head, False, "head scale"))
    return found
