"""Keypoint orientations pooled over the views that observe each point (the paper's setting).

The geometry head guesses a keypoint's orientation from one image's neighbourhood. A map point
is observed in several images, and its keypoints there are one surface patch seen from several
poses: its orientation in each image is the projection of one 3D direction on the surface. On
the held-out scenes' true shapes that holds to 3-5° (each view's angle from the others', leave
one out), so each view's guess can be checked against the others'.

Every candidate angle in the view (the head's bins) and every tilt of it along the viewing ray
is a 3D direction; it is scored by the head's log-probability in the view plus the
log-probabilities of the angles it projects to in up to `OTHERS` other views, the tilt
marginalised. The pooled scores take the head's logits' place: the same decoding, the same
confidence. Scales are not pooled: the mean physical size over the views (scale · depth /
focal) erred less (0.530 -> 0.519 octaves) but pasted worse (SSIM .3379 -> .3369).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sfmmap import dense_index, spans

OTHERS = 3  # other views pooled at most: those sharing the most points with the view
OTHERS_WEIGHT = 1.0  # each other view's log-probabilities, relative to the view's own
TILTS = 12  # tilts of each candidate along the viewing ray, over (-90°, 90°)
TILT_ANGLES = (np.arange(TILTS) + 0.5) / TILTS * np.pi - np.pi / 2


@dataclass(frozen=True)
class ViewGuess:
    """The head's guess at some observations of one view, in that view's pixels."""

    points: np.ndarray  # (N,) point indices
    log_probs: np.ndarray  # (N, B) log-probabilities of the orientation bins
    jacobian: np.ndarray  # (N, 2, 3) pixels per world unit at each point (NaN: not seen)


def jacobians(xyz: np.ndarray, camera, cam_from_world: np.ndarray) -> np.ndarray:
    """(N, 2, 3) derivatives of the pixel position by world position, numerically through the
    camera model (distortion and spherical cameras included); NaN where a point does not
    project."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    cam = xyz @ R.T + t
    h = 1e-4 * np.maximum(np.linalg.norm(cam, axis=1), 1e-12)[:, None]
    behind = camera.is_spherical()  # an equirectangular camera sees behind itself
    image = lambda c: camera.img_from_cam(c, check_cheirality=not behind)  # noqa: E731
    base = image(cam)
    cols = [(image(cam + h * e) - base) / h for e in np.eye(3)]
    return np.stack(cols, 2) @ R  # camera-frame derivatives turned to world


def view_guess(sfm, points: np.ndarray, log_probs: np.ndarray, camera, pose) -> ViewGuess:
    """The head's guess at `points` in a view with this camera and pose (cam_from_world)."""
    return ViewGuess(points, log_probs, jacobians(np.asarray(sfm.xyz)[points], camera, pose))


def log_softmax(logits: np.ndarray) -> np.ndarray:
    """Row-wise log-probabilities."""
    top = logits.max(1, keepdims=True)
    return logits - top - np.log(np.exp(logits - top).sum(1, keepdims=True))


def _angle_log_probs(log_probs: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Each row's log-probability at `angle` (N, K) radians, linear between bin centres."""
    bins = log_probs.shape[1]
    pos = (angle % (2 * np.pi)) / (2 * np.pi / bins)
    low = np.floor(pos).astype(np.int64)
    frac = pos - low
    low %= bins
    a = np.take_along_axis(log_probs, low, 1)
    b = np.take_along_axis(log_probs, (low + 1) % bins, 1)
    return (1 - frac) * a + frac * b


def candidate_directions(jacobian: np.ndarray, bins: int) -> np.ndarray:
    """(N, bins, tilts, 3) world directions at each point that project to bin b's angle in
    the view, tilted along its viewing ray (the Jacobian's null direction)."""
    angles = np.arange(bins) * (2 * np.pi / bins)
    image_dirs = np.stack([np.cos(angles), np.sin(angles)], 1)  # (B, 2)
    pinv = np.linalg.pinv(jacobian)  # (N, 3, 2)
    flat = np.einsum("nij,bj->nbi", pinv, image_dirs)
    flat /= np.linalg.norm(flat, axis=-1, keepdims=True)
    ray = np.cross(jacobian[:, 0], jacobian[:, 1])
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    return (
        np.cos(TILT_ANGLES)[None, None, :, None] * flat[:, :, None]
        + np.sin(TILT_ANGLES)[None, None, :, None] * ray[:, None, None]
    )


def pooled_orientation(own: ViewGuess, others: list[ViewGuess]) -> np.ndarray:
    """(N, B) scores of the view's orientation bins, its own log-probabilities plus the other
    views' at the angles each candidate direction projects to there (marginalised over the
    tilt, each tilt weighted by its share of the sphere)."""
    n, bins = own.log_probs.shape
    extra = np.zeros((n, bins, TILTS))
    # Sorted rows of the view's points; where an image observes a point twice, its last row
    # takes the other views' scores.
    order = len(own.points) - 1 - np.argsort(own.points[::-1], kind="stable")
    prior = np.log(np.cos(TILT_ANGLES))
    for other in others:
        at, ok = dense_index(own.points[order], other.points)
        mine = order[at]
        ok &= np.isfinite(other.jacobian).all((1, 2))
        ok[ok] &= np.isfinite(own.jacobian[mine[ok]]).all((1, 2))
        if not ok.any():
            continue
        here, there = mine[ok], np.flatnonzero(ok)
        dirs = candidate_directions(own.jacobian[here], bins)  # (M, B, T, 3)
        proj = np.einsum("mij,mbtj->mbti", other.jacobian[there], dirs)
        angle = np.arctan2(proj[..., 1], proj[..., 0]).reshape(len(here), -1)
        lp = _angle_log_probs(other.log_probs[there], angle).reshape(len(here), bins, TILTS)
        extra[here] += OTHERS_WEIGHT * lp
    marginal = extra + prior
    top = marginal.max(2, keepdims=True)
    pooled = top[..., 0] + np.log(np.exp(marginal - top).sum(2))
    return own.log_probs + pooled - pooled.max(1, keepdims=True)


def sharing_views(sfm, points: np.ndarray, image_id: int | None, most: int = OTHERS) -> list[int]:
    """The registered images (with a pose and keypoint positions) that observe the most of
    `points`, besides `image_id`; ties by image id."""
    offsets = np.asarray(sfm.track_offsets)
    starts = offsets[points]
    seen = np.asarray(sfm.track_image_ids)[spans(starts, offsets[points + 1] - starts)]
    ids, counts = np.unique(seen, return_counts=True)
    order = np.lexsort((ids, -counts))
    found = []
    for i in order:
        image = sfm.images.get(int(ids[i]))
        if int(ids[i]) == image_id or image is None or image.problem is not None:
            continue
        if image.cam_from_world is None or image.points2D_xy is None:
            continue
        found.append(int(ids[i]))
        if len(found) == most:
            break
    return found
