"""Colour with structure: the luminance of a patch attack under the chroma of a colour attack.

The decoder's patches carry structure (edges, text, texture) but little colour, so a release
attack pasted over a colour cascade comes out greyish and can lose to the same patches on
grey. An attacker holding both takes the luminance of the one and the chrominance of the
other (YCrCb, as a JPEG stores them): `composite` runs after the attacks it merges, and
`refined composite` puts the patch RefineNet's colourless output under the same colour.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


@dataclass(frozen=True)
class CompositeAttack:
    """Luminance of `structure`'s image, chrominance of `colour`'s (both run before it)."""

    structure: str  # e.g. "patches zD+K"
    colour: str  # e.g. "cascade zDC"
    family: str = "composite"
    kind: str = "attack"
    stage: str = "composite_s"

    @property
    def name(self) -> str:
        """e.g. 'patches zD+K, colour of cascade zDC'."""
        return f"{self.structure}, colour of {self.colour}"

    @property
    def setting(self) -> str:
        """The structure's setting: the release one for database shapes, else the paper's."""
        return "release" if self.structure.endswith("+K") else "paper"

    @property
    def key(self) -> tuple:
        """Its output is a function of the two images it merges."""
        return ("composite", self.structure, self.colour)

    def models(self) -> list[dict]:
        """None of its own: it merges other attacks' images."""
        return []

    def model_files(self) -> list[Path]:
        """None of its own."""
        return []

    def reconstruct(self, ctx) -> np.ndarray | None:
        """The merge, or None where either image is missing at this view."""
        structure, colour = ctx.image_of(self.structure), ctx.image_of(self.colour)
        if structure is None or colour is None:
            return None
        return merge(structure, colour)


def merge(structure: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """(H, W, 3) in [0, 1]: Y of `structure`, Cr and Cb of `colour`."""
    y = cv2.cvtColor(np.ascontiguousarray(structure, np.float32), cv2.COLOR_RGB2YCrCb)
    c = cv2.cvtColor(np.ascontiguousarray(colour, np.float32), cv2.COLOR_RGB2YCrCb)
    c[..., 0] = y[..., 0]
    return np.clip(cv2.cvtColor(c, cv2.COLOR_YCrCb2RGB), 0, 1)


def composite_attacks(ctx) -> list:
    """Each colourless patch attack of a variant with colour, under its best colour source."""
    main = ctx.main
    if "C" not in main.attrs:
        return []
    # The variant's own cascade sees colour; without a model, interpolation is the colour.
    colour = main.name
    patches = [a.name for a in ctx.planned if a.family in ("patches", "geometry")]
    return [CompositeAttack(p, colour) for p in patches if "C" not in p.split()[1]]


def refined_composite_attacks(ctx) -> list:
    """The patch RefineNet's colourless outputs (`cascade zD+G`, `+K`) of a variant with
    colour, under its own attack's colour: structure learned from the patches, colour from the
    cascade that reads it."""
    from .patch_refine import PatchRefineAttack

    main = ctx.main
    if "C" not in main.attrs:
        return []
    nets = [a.name for a in ctx.planned if isinstance(a, PatchRefineAttack) and "C" not in a.attrs]
    return [CompositeAttack(n, main.name) for n in nets]
