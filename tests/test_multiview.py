"""Keypoint shapes pooled over the views that observe each point (multiview.py)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pycolmap

from sfmaudit.keypoints import angular_error_deg
from sfmaudit.multiview import (
    ViewGuess,
    jacobians,
    log_softmax,
    pooled_orientation,
    sharing_views,
)

BINS = 36


def _camera(focal: float = 400.0) -> pycolmap.Camera:
    return pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, focal, 640, 480)


def _pose(yaw: float, roll: float, centre: np.ndarray) -> np.ndarray:
    """cam_from_world of a camera turned by `yaw` about world y and `roll` about its axis."""
    cy, sy, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(roll), np.sin(roll)
    yaw_m = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]])
    roll_m = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    R = roll_m @ yaw_m
    return np.hstack([R, (-R @ centre)[:, None]])


def _angle_in(jac: np.ndarray, direction: np.ndarray) -> np.ndarray:
    d = jac @ direction
    return np.arctan2(d[:, 1], d[:, 0])


def _peaked(angle: np.ndarray, sharpness: float = 6.0) -> np.ndarray:
    bins = np.arange(BINS) * 2 * np.pi / BINS
    return log_softmax(sharpness * np.cos(bins[None] - angle[:, None]))


def _guess(points, log_probs, xyz, camera, pose) -> ViewGuess:
    return ViewGuess(points, log_probs, jacobians(xyz, camera, pose))


def test_the_jacobian_is_the_pinholes():
    camera = _camera(400.0)
    pose = _pose(0.0, 0.0, np.zeros(3))
    xyz = np.array([[0.0, 0.0, 4.0], [1.0, -0.5, 2.0]])
    jac = jacobians(xyz, camera, pose)
    x, y, z = xyz.T
    want = np.zeros((2, 2, 3))
    want[:, 0, 0], want[:, 0, 2] = 400 / z, -400 * x / z**2
    want[:, 1, 1], want[:, 1, 2] = 400 / z, -400 * y / z**2
    np.testing.assert_allclose(jac, want, rtol=1e-3, atol=1e-6)


def _scene(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points in front of the origin camera and a random unit 3D direction at each."""
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(4, 6, n)])
    direction = rng.normal(size=(n, 3))
    return xyz, direction / np.linalg.norm(direction, axis=1, keepdims=True)


def _angles(xyz: np.ndarray, direction: np.ndarray, camera, pose) -> np.ndarray:
    """The angle each point's direction projects to in the view."""
    jac = jacobians(xyz, camera, pose)
    return np.array([_angle_in(jac[i : i + 1], direction[i])[0] for i in range(len(xyz))])


def test_a_point_behind_the_camera_has_no_jacobian():
    jac = jacobians(np.array([[0.0, 0.0, -3.0]]), _camera(), _pose(0, 0, np.zeros(3)))
    assert not np.isfinite(jac).any()


def test_an_equirectangular_camera_has_a_jacobian_behind_itself():
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.EQUIRECTANGULAR, 0.0, 2000, 1000
    )
    jac = jacobians(np.array([[0.0, 0.0, -3.0], [1.0, 0.2, 3.0]]), camera, np.eye(3, 4))
    assert np.isfinite(jac).all() and (np.abs(jac).sum((1, 2)) > 0).all()


def test_another_view_sure_of_an_orientation_turns_a_view_that_is_not():
    n = 40
    xyz, direction = _scene(n, 0)
    camera = _camera()
    mine, theirs = _pose(0.0, 0.0, np.zeros(3)), _pose(0.4, 0.7, np.array([-2.0, 0.3, 0.5]))
    truth, seen = (_angles(xyz, direction, camera, p) for p in (mine, theirs))
    points = np.arange(n)
    flat = log_softmax(np.zeros((n, BINS)))
    own = _guess(points, flat, xyz, camera, mine)
    other = _guess(points[::-1], _peaked(seen)[::-1], xyz[::-1], camera, theirs)
    scores = pooled_orientation(own, [other, other, other])
    # Alone the other view cannot fix a tilt along this view's ray; the bins it allows must
    # hold the true angle: the best bin within two bins of it for most points.
    best = scores.argmax(1) * 2 * np.pi / BINS
    assert np.median(angular_error_deg(best, truth)) < 20
    np.testing.assert_allclose(pooled_orientation(own, []), flat)  # alone: unchanged


def test_two_other_views_fix_the_orientation_to_a_bin():
    n = 60
    xyz, direction = _scene(n, 1)
    camera = _camera()
    poses = [
        _pose(0.0, 0.0, np.zeros(3)),
        _pose(0.5, 0.3, np.array([-2.5, 0.0, 0.8])),
        _pose(-0.5, -0.6, np.array([2.5, 1.0, 0.8])),
    ]
    guesses = []
    for k, pose in enumerate(poses):
        angle = _angles(xyz, direction, camera, pose)
        if k == 0:
            truth, lp = angle, log_softmax(np.zeros((n, BINS)))
        else:
            lp = _peaked(angle, 10.0)
        guesses.append(_guess(np.arange(n), lp, xyz, camera, pose))
    best = pooled_orientation(guesses[0], guesses[1:]).argmax(1) * 2 * np.pi / BINS
    error = angular_error_deg(best, truth)
    # A direction near this view's ray has an angle here that barely any tilt pins down.
    ray = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    clear = np.abs((ray * direction).sum(1)) < np.cos(np.radians(30))
    assert np.median(error) < 5 and (error[clear] <= 10).mean() > 0.9


def test_sharing_views_are_those_observing_most_of_the_points_with_a_pose():
    # Point tracks over images 1..4; image 4 has no pose.
    tracks = [[1, 2, 3], [1, 2], [1, 2, 4], [1, 3, 4], [1, 4]]
    offsets = np.cumsum([0] + [len(t) for t in tracks])
    images = {
        i: SimpleNamespace(
            problem=None,
            cam_from_world=None if i == 4 else np.eye(3, 4),
            points2D_xy=np.zeros((1, 2)),
        )
        for i in (1, 2, 3, 4)
    }
    sfm = SimpleNamespace(
        track_offsets=offsets, track_image_ids=np.concatenate(tracks), images=images
    )
    assert sharing_views(sfm, np.arange(5), 1) == [2, 3]
    assert sharing_views(sfm, np.arange(5), 1, most=1) == [2]
    assert sharing_views(sfm, np.array([3, 4]), None) == [1, 3]
