"""The reference attack without a network: interpolate the projected colours into an image.

It is the floor the learned cascade must beat, and what scans fall back to with no model.
"""

from __future__ import annotations

import numpy as np

from .render import FeatureMap

GRAY = 0.5  # with no colour to spread, the honest guess is mid-grey


def interpolate_colours(fm: FeatureMap, keep: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) float32 image in [0, 1] from the colours at the kept valid pixels."""
    # Deferred: scipy.interpolate costs half a second at every `sfmaudit` start.
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator
    from scipy.spatial import QhullError

    h, w = fm.depth.shape
    mask = fm.valid if keep is None else fm.valid & keep
    if fm.rgb is None or not mask.any():
        return np.full((h, w, 3), GRAY, np.float32)
    ys, xs = np.nonzero(mask)
    sites = np.column_stack([xs, ys]).astype(np.float64) + 0.5
    colours = fm.rgb[ys, xs].astype(np.float32) / 255
    grid = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), axis=-1).reshape(-1, 2)
    try:
        out = LinearNDInterpolator(sites, colours)(grid)
        outside = np.isnan(out).any(axis=1)  # beyond the points' convex hull
    except (QhullError, ValueError):  # collinear or too few points: no triangulation exists
        out, outside = np.empty((len(grid), 3)), np.ones(len(grid), bool)
    if outside.any():  # only there is the nearest colour needed
        out[outside] = NearestNDInterpolator(sites, colours)(grid[outside])
    return np.clip(out, 0, 1).reshape(h, w, 3).astype(np.float32)
