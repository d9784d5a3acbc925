"""The attack on one map variant: the ONNX cascade, or colour interpolation without a model."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .cascade import Cascade, Manifest, SessionCache, load_cascade, variant_key
from .errors import InputError
from .interpolate import interpolate_colours
from .render import FeatureMap
from .sfmmap import SfmMap
from .visibility import visib_sparse

VISIB_THRESHOLD = 0.5  # VisibNet probability below which a point is dropped (scan's default)
VISIBILITY_MODES = ("net", "sparse", "none")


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
    def name(self) -> str:
        """How reports name it: 'cascade zDC', or 'interpolation' (colour only)."""
        return self.kind if self.cascade is None else f"cascade {self.variant}"

    @property
    def key(self) -> tuple:
        """What decides its output on given points: two attacks with one key agree."""
        return (self.kind, self.variant, self.visibility, self.threshold, self.refine)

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
