"""Whether a feature store's keypoints belong to the model's images.

A COLMAP model keeps where each image observes its points (`images.bin`: point2D_idx -> xy) and
the database keeps the keypoints those observations came from, under the same index; both are
written from the same rows, so they agree to float32 rounding. A database from another stage of
the project does not: the distorted originals beside an undistorted model (`image_undistorter`,
hloc, NeRF and splatting pipelines), originals of another size, keypoints in another order.
Pasting its keypoints' patches into the model's views, or matching them as a query, would work
on the wrong pixels, so each image gets a verdict (`check_image`):

* exact: the sampled observations sit on the database's keypoints; use them;
* scaled: they do after one scale per axis (originals of another size); use them rescaled;
* refused: anything else; the release attack and database queries skip the image.

The check reads each image's keypoint rows (never a descriptor) and compares SAMPLE of its
observations, spread over its keypoint indices, in one vectorised step: on a map of 1,000
images of 8,192 keypoints it reads 200 MB of keypoint rows, 0.3 s from the page cache.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from .errors import InputError, shorten

SAMPLE = 64  # observations compared per image
QUANTILE = 0.9  # the distance that most of the sample must stay within
EXACT_PX = 0.5  # the same keypoint: float32 rounding, a text model's printed digits
FIT_PX = 1.0  # model pixels left after the per-axis scale (half-pixel conventions included)
ASPECT_TOL = 0.02  # a pure scale keeps the aspect ratio within this
_BATCH = 64  # images whose keypoint rows are read at once

EXACT, SCALED, REFUSED, UNCHECKED = "exact", "scaled", "refused", "unchecked"
GEOMETRY = "database keypoints are in another image geometry: distorted originals?"
ORDER = "database keypoints are in another order than the model's observations"
NOT_HELD = "the database holds no keypoints for it"


@dataclass(frozen=True)
class KeypointCheck:
    """One image's verdict: whether (and how rescaled) its database keypoints are the model's."""

    status: str  # EXACT, SCALED, REFUSED or UNCHECKED
    scale: tuple[float, float] = (1.0, 1.0)  # model pixels per database pixel, x and y
    error_px: float = 0.0  # QUANTILE distance of the sample once rescaled (model pixels)
    samples: int = 0
    reason: str | None = None  # why refused or unchecked

    @property
    def usable(self) -> bool:
        """Whether the database's keypoints of this image may be used (rescaled by `scale`)."""
        return self.status != REFUSED

    def to_dict(self) -> dict:
        """JSON-ready facts."""
        return {
            "status": self.status,
            "scale": [round(s, 6) for s in self.scale],
            "error_px": round(self.error_px, 3),
            "samples": self.samples,
            "reason": self.reason,
        }


def _sample(point3D_ids: np.ndarray) -> np.ndarray:
    """Up to SAMPLE keypoint indices spread over the image's observed ones (all if none is)."""
    observed = np.flatnonzero(np.asarray(point3D_ids) >= 0)
    if not len(observed):
        observed = np.arange(len(point3D_ids))
    if len(observed) <= SAMPLE:
        return observed
    return observed[np.unique(np.linspace(0, len(observed) - 1, SAMPLE).round().astype(np.int64))]


def _axis_scale(model: np.ndarray, stored: np.ndarray) -> float:
    """Median ratio of model to database coordinates (robust to a few stray keypoints)."""
    away = np.abs(stored) > 1.0  # ratios near the origin say nothing
    return float(np.median(model[away] / stored[away])) if away.any() else 1.0


def check_image(
    xy: np.ndarray | None, point3D_ids: np.ndarray | None, keypoints: np.ndarray | None
) -> KeypointCheck:
    """The verdict on one image: the model's keypoints `xy` (K, 2) with their `point3D_ids`
    (K,), against the database's keypoint rows (R, 2 | 4 | 6) of the same image."""
    if xy is None or point3D_ids is None or not len(xy):
        return KeypointCheck(UNCHECKED, reason="the model holds no keypoints of this image")
    if keypoints is None or not len(keypoints):
        return KeypointCheck(REFUSED, reason=NOT_HELD)
    pick = _sample(point3D_ids)
    if pick[-1] >= len(keypoints):
        return KeypointCheck(
            REFUSED,
            samples=len(pick),
            reason=f"the model observes keypoint {int(pick[-1])}, the database holds "
            f"{len(keypoints)}: its keypoints are of other images",
        )
    model = np.asarray(xy[pick], np.float64)
    stored = np.asarray(keypoints[pick, :2], np.float64)
    if not (np.isfinite(model).all() and np.isfinite(stored).all()):
        return KeypointCheck(REFUSED, samples=len(pick), reason="keypoint positions not finite")
    error = float(np.quantile(np.linalg.norm(model - stored, axis=1), QUANTILE))
    if error <= EXACT_PX:
        return KeypointCheck(EXACT, error_px=error, samples=len(pick))
    scale = (_axis_scale(model[:, 0], stored[:, 0]), _axis_scale(model[:, 1], stored[:, 1]))
    fitted = float(np.quantile(np.linalg.norm(model - stored * scale, axis=1), QUANTILE))
    if fitted <= FIT_PX and min(scale) > 0 and abs(scale[0] / scale[1] - 1) <= ASPECT_TOL:
        return KeypointCheck(SCALED, scale, fitted, len(pick))
    return KeypointCheck(REFUSED, scale, fitted, len(pick), _refusal(model, stored, keypoints))


def _refusal(model: np.ndarray, stored: np.ndarray, keypoints: np.ndarray) -> str:
    """Why the sample does not fit: the model's positions are database keypoints at other
    indices (another order), or no keypoint's (another geometry), with the distances."""
    from scipy.spatial import cKDTree

    away = float(np.median(np.linalg.norm(model - stored, axis=1)))
    rows = np.asarray(keypoints[:, :2], np.float64)
    tree = cKDTree(rows[np.isfinite(rows).all(1)])
    found, _ = tree.query(model, distance_upper_bound=EXACT_PX)
    if np.isfinite(found).mean() >= 0.5:
        return f"{ORDER} (median {away:.1f} px from the keypoint of the same index)"
    return f"{GEOMETRY} (observations a median {away:.1f} px from their keypoints)"


def _batches(ids: list[int]) -> Iterator[list[int]]:
    """`ids` in slices of _BATCH."""
    for start in range(0, len(ids), _BATCH):
        yield ids[start : start + _BATCH]


def check_store(
    store, images: Mapping, names_to_ids: Mapping[str, int]
) -> dict[int, KeypointCheck]:
    """Map image id -> verdict for each of `images` (MapImage by id) that the store names,
    reading a batch of images' keypoint rows at a time (no descriptor)."""
    try:
        held = store.keypoint_counts()
    except InputError:  # no keypoints table: the store serves no keypoints to check
        return {}
    db_ids = {i: names_to_ids[im.name] for i, im in images.items() if im.name in names_to_ids}
    out = {}
    for batch in _batches(sorted(db_ids)):
        wanted = {db_ids[i] for i in batch if held.get(db_ids[i])}
        rows = store.keypoints(wanted) if wanted else {}
        for image_id in batch:
            image = images[image_id]
            kp = rows.get(db_ids[image_id])
            out[image_id] = check_image(image.points2D_xy, image.points2D_point3D_ids, kp)
    return out


def _scales(checks: list[KeypointCheck]) -> str:
    """'×0.33' or '×0.33–0.35': the scales of rescaled images."""
    values = [c.scale[0] for c in checks]
    lo, hi = min(values), max(values)
    return f"×{lo:.3g}" if f"{lo:.3g}" == f"{hi:.3g}" else f"×{lo:.3g}–{hi:.3g}"


def check_notes(checks: Mapping[int, KeypointCheck], images: Mapping) -> list[str]:
    """One line per kind of disagreement between database and model (none when they agree)."""
    total = len(checks)
    scaled = [c for c in checks.values() if c.status == SCALED]
    lines = []
    if scaled:
        lines.append(
            f"database keypoints of {len(scaled)} of {total} images are in pixels of another "
            f"size (originals?): rescaled {_scales(scaled)} to the model's"
        )
    refused: dict[str, list[int]] = {}
    for image_id, check in sorted(checks.items()):
        if check.status == REFUSED:
            refused.setdefault(_head(check.reason), []).append(image_id)
    for head, ids in refused.items():
        first = ids[0]
        detail = checks[first].reason[len(head) :].strip(" ()")
        lines.append(
            f"{len(ids)} of {total} images: {head} (first: image {first} "
            f"'{shorten(images[first].name, 40)}'{', ' + detail if detail else ''}); the "
            "release attack and database queries skip them"
        )
    return lines


def _head(reason: str) -> str:
    """A refusal's kind: its text before the numbers in brackets."""
    return reason.split(" (")[0]


def check_facts(checks: Mapping[int, KeypointCheck], images: Mapping) -> dict:
    """What `info` shows: counts per verdict and every image's (JSON)."""
    counts = {s: 0 for s in (EXACT, SCALED, REFUSED, UNCHECKED)}
    for check in checks.values():
        counts[check.status] += 1
    return {
        "checked": len(checks),
        **counts,
        "images": [
            {"image_id": i, "name": images[i].name, **c.to_dict()}
            for i, c in sorted(checks.items())
        ],
    }


def camera_note(checks: Mapping[int, KeypointCheck], image_id: int) -> str | None:
    """The note a camera of `image_id` carries: why its database keypoints were refused or
    rescaled (None: used as stored, or not checked)."""
    check = checks.get(image_id)
    if check is None or check.status in (EXACT, UNCHECKED):
        return None
    if check.status == SCALED:
        return f"database keypoints rescaled ×{check.scale[0]:.3g} (originals of another size)"
    return f"release attack refused: {check.reason}"
