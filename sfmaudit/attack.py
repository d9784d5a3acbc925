"""Attacks as plug-ins: every guess at a view's photo, and the per-view context they share.

An attack names itself, says which setting it belongs to (the paper's: points and their
attributes; the release's: a camera's own keypoint shapes), gives a cache key (two attacks with
one key agree on the same points) and the models it runs, and reconstructs from a `ViewContext`
— the view's render, visibility, keypoints and the other attacks' images, each computed once.
The registry (`ATTACKS`, as hloc's `confs` name extractors) holds, per family, the factory that
adds that family's attacks to a variant's plan; `scan` loops over them.

A reference (flat grey, flat mean colour) is an attack of kind "reference": it returns one
colour, scored without filtering, and it uses no appearance information of the map.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from .cascade import Cascade, Manifest, SessionCache, load_cascade, variant_key
from .errors import InputError
from .interpolate import interpolate_colours
from .keypoints import CameraKeypoints
from .leak import GREY  # the flat guess of an attacker who knows nothing of the appearance
from .render import Crop, FeatureMap, render, with_descriptors
from .scores import Scores, Target, score
from .sfmmap import SfmMap
from .viewpoints import View
from .visibility import visib_sparse

VISIB_THRESHOLD = 0.5  # VisibNet probability below which a point is dropped (scan's default)
VISIBILITY_MODES = ("net", "sparse", "none")

Memo = dict[tuple, tuple[np.ndarray, Scores]]  # (content, attack key) -> image, scores at a view


class Attack(Protocol):
    """One guess at a view's photo."""

    name: str  # how reports name it, e.g. "cascade zDC"
    family: str  # its registry entry, e.g. "cascade" (summary.json's attack_used)
    kind: str  # "attack" | "reference"
    setting: str  # "paper" | "release"
    stage: str  # the timing_s entry its time is added to (after the variant's own attack)

    @property
    def key(self) -> tuple | None:
        """What decides its output on given points (None: never shared between variants)."""

    def models(self) -> list[dict]:
        """The models it runs, as facts for the report."""

    def model_files(self) -> list[Path]:
        """The files of those models (what a Ray worker needs shipped)."""

    def reconstruct(self, ctx: ViewContext) -> np.ndarray | None:
        """(H, W, 3) image in [0, 1] at the report's size, a (3,) flat colour, or None (n/a)."""


def to_size(image: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """The same window at the report's scale (the nets work at their training density)."""
    if image.shape[:2] == shape[:2]:
        return image
    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


@dataclass
class ViewContext:
    """One view of one variant: what its attacks share, each computed at most once."""

    sfm: SfmMap
    view: View
    size: int
    target: Target | None  # the photo's statistics (None: nothing to score against)
    colour: np.ndarray | None = None  # the variant's mean colour, when it ships colour
    memo: Memo = field(default_factory=dict)  # shared by the variants of one view
    content: object = ()  # which points and values the variant holds (its strips' fingerprint)
    main: CascadeAttack | None = None  # the variant's own attack
    timings: dict[str, float] = field(default_factory=dict)
    images: dict[str, np.ndarray] = field(default_factory=dict)  # attack name -> image
    scores: dict[str, Scores] = field(default_factory=dict)  # attack name -> scores
    guess_shapes: bool = False  # guess keypoint shapes where true ones ship (steady tours)
    _renders: dict[int, FeatureMap] = field(default_factory=dict)
    _points: dict[tuple, tuple[FeatureMap, np.ndarray]] = field(default_factory=dict)
    _keypoints: list = field(default_factory=list)  # [] unread, [None | CameraKeypoints] read
    _observations: list = field(default_factory=list)  # [] unread, [SfmMap.observations] read
    _pasted: dict[str, object] = field(default_factory=dict)

    @property
    def report(self) -> Crop:
        """The window at the report's size."""
        return self.view.crop(self.size)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(H, W, 3) of the report's images."""
        crop = self.report
        return (crop.out_h, crop.out_w, 3)

    def rendered(self, side: int) -> FeatureMap:
        """The variant's points projected into the view at feature-map side `side`."""
        if side not in self._renders:
            start = time.perf_counter()
            fm = render(self.sfm, self.view.camera, self.view.cam_from_world, self.view.crop(side))
            if self.sfm.own_descriptors is not None and self.view.image_id is not None:
                points, _, descriptors = self.observations()
                fm = with_descriptors(fm, points, descriptors)  # each observation's own
            self._renders[side] = fm
            self.timings["render_s"] = self.timings.get("render_s", 0.0) + (
                time.perf_counter() - start
            )
        return self._renders[side]

    def points(self, attack: CascadeAttack) -> tuple[FeatureMap, np.ndarray]:
        """The feature map `attack` may read and the pixels its visibility step keeps."""
        key = (attack.render_size(self.size), attack.attrs, attack.visibility, attack.threshold)
        if key not in self._points:
            fm = attack.restrict(self.rendered(key[0]))
            timings = self.timings if attack.stage == "main" else {}
            self._points[key] = fm, attack.visible(fm, timings)
        return self._points[key]

    def keypoints(self) -> CameraKeypoints | None:
        """The camera's own keypoints (positions, shapes, descriptors), read once."""
        if not self._keypoints:
            found = None
            if self.view.image_id is not None and self.sfm.keypoints is not None:
                found = self.sfm.keypoints.read(self.sfm, self.view.image_id)
            self._keypoints.append(found if found is not None and len(found) else None)
        return self._keypoints[0]

    def observations(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """`SfmMap.observations` of the view's registered image, read once."""
        if not self._observations:
            self._observations.append(self.sfm.observations(self.view.image_id))
        return self._observations[0]

    def shared(self, name: str, make: Callable[[], object]) -> object:
        """A per-view intermediate (e.g. pasted patches) made once for every attack using it."""
        if name not in self._pasted:
            self._pasted[name] = make()
        return self._pasted[name]

    def run(self, attack: Attack) -> Scores | None:
        """`attack`'s image at this view (memoised by content and key), scored when possible."""
        key = None if attack.key is None else (self.content, attack.key)
        if key is not None and key in self.memo:
            image, scores = self.memo[key]
        else:
            image = attack.reconstruct(self)
            if image is None:
                return None
            scores = None if self.target is None else score_guess(image, self.target)
            if key is not None and scores is not None:
                self.memo[key] = (image, scores)
        self.images[attack.name] = image
        if scores is not None:
            self.scores[attack.name] = scores
        return scores

    def floor_image(self) -> np.ndarray:
        """Interpolated colours at the variant's attack's density (the floor), made once."""
        if "interpolation" not in self.images:
            assert self.main is not None
            image = InterpolationFloor(self.main).reconstruct(self)
            grey = np.full(self.shape, GREY, np.float32)
            self.images["interpolation"] = grey if image is None else image
        return self.images["interpolation"]

    def image_of(self, name: str) -> np.ndarray | None:
        """An attack's image at the report's size (a flat colour filled in), if it ran."""
        image = self.images.get(name)
        if image is not None and image.ndim == 1:
            return np.broadcast_to(image.astype(np.float32), self.shape).copy()
        return image


def score_guess(image: np.ndarray, target: Target) -> Scores:
    """Scores of an image, or of a flat colour without filtering it."""
    from .scores import score_flat

    return score_flat(image, target) if image.ndim == 1 else score(image, target)


# ---------------------------------------------------------------- the paper's setting


@dataclass
class CascadeAttack:
    """VisibNet -> CoarseNet -> RefineNet on the variant's attributes (or a subset of them);
    colour interpolation when no model is installed for them."""

    attrs: tuple[str, ...]
    visibility: str  # net | sparse | none
    threshold: float = VISIB_THRESHOLD
    cascade: Cascade | None = None
    fallback: str | None = None  # why the interpolation attack is used
    stage: str = "main"  # "main": the variant's own attack; "subsets_s": one on a subset
    kind: str = "attack"
    setting: str = "paper"

    @property
    def family(self) -> str:
        """'cascade' or 'interpolation' (no model for these attributes)."""
        return "interpolation" if self.cascade is None else "cascade"

    @property
    def variant(self) -> str:
        """Variant key, e.g. zDC."""
        return variant_key(self.attrs)

    @property
    def name(self) -> str:
        """How reports name it: 'cascade zDC', or 'interpolation' (colour only)."""
        return self.family if self.cascade is None else f"cascade {self.variant}"

    @property
    def key(self) -> tuple:
        """What decides its output on given points: two attacks with one key agree."""
        return (self.family, self.variant, self.visibility, self.threshold, self.refine)

    @property
    def refine(self) -> bool:
        """Whether RefineNet runs."""
        return self.cascade is not None and self.cascade.refine is not None

    def render_size(self, size: int) -> int:
        """Side of the feature map the attack works on; its output is resized to `size`."""
        return size if self.cascade is None else self.cascade.render_size(size)

    def models(self) -> list[dict]:
        """The manifest rows it runs."""
        return [e.describe() for e in (self.cascade.entries if self.cascade else [])]

    def model_files(self) -> list[Path]:
        """Its networks' ONNX files."""
        return [e.path for e in (self.cascade.entries if self.cascade else [])]

    def describe(self) -> dict:
        """JSON-ready facts about the attack."""
        return {
            "attack": self.family,
            "fallback_reason": self.fallback,
            "variant": self.variant,
            "attrs": list(self.attrs),
            "visibility": self.visibility,
            "visib_threshold": self.threshold if self.visibility == "net" else None,
            "refine": self.refine,
            "models": self.models(),
        }

    def restrict(self, fm: FeatureMap) -> FeatureMap:
        """The feature map with only the attributes this attack may use (`--attrs`)."""
        return replace(
            fm,
            sift=fm.sift if "D" in self.attrs else None,
            rgb=fm.rgb if "C" in self.attrs else None,
        )

    def visible(self, fm: FeatureMap, timings: dict[str, float]) -> np.ndarray:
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

    def run_on(self, fm: FeatureMap, keep: np.ndarray, timings: dict[str, float]) -> np.ndarray:
        """(H, W, 3) image in [0, 1] from the points of `fm` at `keep`."""
        if self.cascade is None:
            start = time.perf_counter()
            image = interpolate_colours(fm, keep)
            timings["interpolate_s"] = time.perf_counter() - start
            return image
        # Unlike the reference code, which multiplies its mask by 0 and adds 1, apply it.
        return self.cascade.reconstruct(fm.keep(keep), timings)

    def reconstruct(self, ctx: ViewContext) -> np.ndarray:
        """Its image of the view at the report's size."""
        fm, keep = ctx.points(self)
        timings = ctx.timings if self.stage == "main" else {}
        return to_size(self.run_on(fm, keep, timings), ctx.shape)


@dataclass
class InterpolationFloor:
    """Colour interpolation on the points a cascade sees, at its density: an attacker has both."""

    over: CascadeAttack  # whose render and attributes it reads
    name: str = "interpolation"
    family: str = "interpolation"
    kind: str = "attack"
    setting: str = "paper"
    stage: str = "score_s"

    @property
    def key(self) -> tuple:
        """Its output depends on the points' colours at the cascade's render size only."""
        # render_size(0): the trained density, or 0 for "the scan's own size" when untrained.
        return ("floor", self.over.render_size(0), "C" in self.over.attrs)

    def models(self) -> list[dict]:
        """None: it runs no network."""
        return []

    def model_files(self) -> list[Path]:
        """None: it runs no network."""
        return []

    def reconstruct(self, ctx: ViewContext) -> np.ndarray | None:
        """Interpolated colours of the sparse-visible points (None without colour)."""
        fm = self.over.restrict(ctx.rendered(self.over.render_size(ctx.size)))
        if fm.rgb is None:
            return None
        return to_size(interpolate_colours(fm, visib_sparse(fm)), ctx.shape)


@dataclass(frozen=True)
class FlatReference:
    """A flat guess that uses no appearance information: mid-grey, or the points' mean colour."""

    name: str  # "grey" | "mean colour"
    kind: str = "reference"
    setting: str = "paper"
    stage: str = "score_s"

    @property
    def family(self) -> str:
        """Its registry name."""
        return self.name

    @property
    def key(self) -> None:
        """Scored per variant: cheap, and the mean colour is the variant's own."""
        return None

    def models(self) -> list[dict]:
        """None: it runs no network."""
        return []

    def model_files(self) -> list[Path]:
        """None: it runs no network."""
        return []

    def reconstruct(self, ctx: ViewContext) -> np.ndarray | None:
        """The flat colour (None: mean colour of a variant without colour)."""
        if self.name == "grey":
            return np.full(3, GREY)
        return None if ctx.colour is None else np.asarray(ctx.colour, np.float64)


# ---------------------------------------------------------------- the registry


@dataclass
class PlanContext:
    """What an attack family's factory may read when it adds attacks to a variant."""

    target: SfmMap  # the variant's map
    main: CascadeAttack  # the variant's own attack
    subsets: tuple[CascadeAttack, ...]  # attacks on subsets of its attributes
    decoder: object | None  # the descriptor decoder, when installed and the map has keypoints
    floor: bool = True  # check a cascade against interpolation
    patches: tuple[Attack, ...] | None = None  # release attacks given as they are (scan_view)
    models_dir: Path | None = None  # where a family finds its models (None: the installed ones)
    threads: int = 1  # onnxruntime threads of the sessions a family opens
    planned: list[Attack] = field(default_factory=list)  # the attacks of the families before


def _floor(ctx: PlanContext) -> list[Attack]:
    """The interpolation floor beside a cascade, when the variant has colour."""
    main = ctx.main
    return [InterpolationFloor(main)] if ctx.floor and main.cascade is not None else []


def _subsets(ctx: PlanContext) -> list[Attack]:
    """The attacks on subsets of the variant's attributes."""
    return list(ctx.subsets)


def _patches(ctx: PlanContext) -> list[Attack]:
    """The release setting: decoded keypoint patches (see patches.py)."""
    from .patches import patch_attacks

    if ctx.patches is not None:
        return list(ctx.patches)
    return list(patch_attacks(ctx.target, ctx.main, ctx.subsets, ctx.decoder))


def _geometry(ctx: PlanContext) -> list[Attack]:
    """The paper's setting: decoded patches through keypoint shapes inferred from context."""
    from .geometry import inferred_attacks

    return [] if ctx.patches is not None else inferred_attacks(ctx)


def _composite(ctx: PlanContext) -> list[Attack]:
    """Colourless patch attacks under the variant's colour (luminance / chroma merge)."""
    from .composite import composite_attacks

    return composite_attacks(ctx)


def _patch_refine(ctx: PlanContext) -> list[Attack]:
    """The patch RefineNet over each patch attack that pastes on a cascade."""
    from .patch_refine import patch_refine_attacks

    return [] if ctx.patches is not None else patch_refine_attacks(ctx)


def _refined_composite(ctx: PlanContext) -> list[Attack]:
    """The patch RefineNet's colourless outputs under the variant's colour."""
    from .composite import refined_composite_attacks

    return [] if ctx.patches is not None else refined_composite_attacks(ctx)


def _references(ctx: PlanContext) -> list[Attack]:
    """The flat no-information references."""
    return [FlatReference("grey"), FlatReference("mean colour")]


# family -> factory adding that family's attacks to a variant, in the order they run (the
# release attacks paste over the images of the cascades before them).
ATTACKS: dict[str, Callable[[PlanContext], list[Attack]]] = {
    "interpolation": _floor,
    "cascade": _subsets,
    "patches": _patches,
    "geometry": _geometry,
    "composite": _composite,
    "patch_refine": _patch_refine,
    "refined composite": _refined_composite,
    "references": _references,
}


def planned_attacks(ctx: PlanContext) -> tuple[Attack, ...]:
    """The variant's own attack, then every registered family's attacks on it, in order (a
    family sees those before it in `ctx.planned`)."""
    ctx.planned[:] = [ctx.main]
    for factory in ATTACKS.values():
        ctx.planned += factory(ctx)
    return tuple(ctx.planned)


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
) -> CascadeAttack:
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
    return CascadeAttack(attrs, visibility, threshold, cascade, fallback)
