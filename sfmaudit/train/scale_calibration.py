"""`train calibrate-scale`: the geometry head's keypoint scale, recalibrated for maps.

The head predicts a scale relative to the median spacing of a keypoint's 16 nearest
neighbours. It learnt that from photos' full keypoint sets; in a map only the observed
keypoints are left, a sparse and uneven subset whose spacing says less about the scale
(on the held-out scenes the head is 0.47 octaves too small on strecha_herzjesu and 0.60 too
large on statue). This fits, on training scenes' observed keypoints and their true shapes
from the database, log2(scale / side) = a + b log2(spacing / side) + c log2(head's relative
scale) by least absolute deviations (side: the image's long side, so the fit does not depend
on the resolution), and records a, b, c as the manifest's `geometry.scale_calibration`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..geometry import CALIBRATION_TERMS, GeometryHead, neighbourhoods, open_geometry
from ..keypoints import frame_scales
from .build import kept_project
from .map_keypoints import observed_views


def scene_rows(project: Path, images: Path, head: GeometryHead, cameras: int) -> np.ndarray:
    """(n, 3) per observed keypoint of the first `cameras` cameras holding true shapes:
    log2(true scale / side), log2(spacing / side), log2(head's scale / spacing)."""
    rows = []
    for _, side, observed in observed_views(project, images):
        if len(observed) <= 2 * head.entry.neighbours:
            continue
        _, _, spacing = neighbourhoods(observed.xy, head.entry.neighbours)
        guessed = frame_scales(head.frames(observed.xy, observed.descriptors, side, False))
        true = frame_scales(observed.frames)
        rows.append(np.column_stack([true / side, spacing / side, guessed / spacing]))
        if len(rows) == cameras:
            break
    return np.log2(np.concatenate(rows)) if rows else np.zeros((0, 3))


def fit_lad(rows: np.ndarray, iterations: int = 30) -> np.ndarray:
    """(a, b, c) minimising the absolute error of the calibration (reweighted least squares)."""
    x = np.column_stack([np.ones(len(rows)), rows[:, 1], rows[:, 2]])
    weight = np.ones(len(rows))
    for _ in range(iterations):
        coef, *_ = np.linalg.lstsq(x * weight[:, None], rows[:, 0] * weight, rcond=None)
        weight = 1 / np.sqrt(np.maximum(np.abs(rows[:, 0] - x @ coef), 1e-3))
    return coef


def errors(rows: np.ndarray, coef: np.ndarray | None) -> dict[str, float]:
    """Median absolute and median signed error (octaves) of the head or of the calibration."""
    guess = rows[:, 1] + rows[:, 2] if coef is None else coef[0] + rows[:, 1:] @ coef[1:]
    diff = guess - rows[:, 0]
    return {"median_abs_octaves": float(np.median(np.abs(diff))), "bias": float(np.median(diff))}


def calibrate(
    cache: Path, train: list[str], val: list[str], models_dir: Path, cameras: int = 10
) -> dict:
    """Fit on `train`, measure on `val` (scenes built with --keep-project), and record the
    calibration in models_dir's manifest; the recorded object."""
    from .export_reid import write_manifest_key

    found = open_geometry(models_dir, 2)
    if found is None:
        raise RuntimeError(f"no geometry head in {models_dir}")
    head = found[0]

    def rows_of(name: str) -> np.ndarray:
        return scene_rows(*kept_project(cache, name), head, cameras)

    fitted = np.concatenate([rows_of(n) for n in train])
    coef = fit_lad(fitted)
    held = {n: rows_of(n) for n in val}
    record = dict(zip(CALIBRATION_TERMS, map(float, coef), strict=True)) | {
        "fit": f"least absolute deviations on {len(fitted)} observed keypoints of up to "
        f"{cameras} cameras of each training scene",
        "scenes": train,
        "validation": {
            n: {"head": errors(r, None), "calibrated": errors(r, coef), "keypoints": len(r)}
            for n, r in held.items()
        },
    }
    entry = json.loads((models_dir / "manifest.json").read_text())["geometry"]
    write_manifest_key(models_dir, "geometry", entry | {"scale_calibration": record})
    return record
