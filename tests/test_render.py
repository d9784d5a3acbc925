"""Feature maps: projection, z-buffer, channel layout, crop geometry."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from conftest import make_map, map_source

from sfmaudit.render import Crop, FeatureMap, project, render, render_image, zbuffer
from sfmaudit.sfmmap import load_map

MODELS = [m for name, m in pycolmap.CameraModelId.__members__.items() if name != "INVALID"]


def _distorted(model: pycolmap.CameraModelId) -> pycolmap.Camera:
    """A 640x480 camera of `model` with small non-zero distortion terms."""
    camera = pycolmap.Camera.create_from_model_id(1, model, 400.0, 640, 480)
    params = np.array(camera.params)
    extra = list(camera.extra_params_idxs())
    if model.name != "EQUIRECTANGULAR" and extra:
        params[extra] += 0.02 * (-1.0) ** np.arange(len(extra))
    camera.params = params
    return camera


def _pose(seed: int) -> np.ndarray:
    """A random world-to-camera pose."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    rotation = pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix()
    return np.hstack([rotation, rng.normal(size=(3, 1))])


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_projection_agrees_with_pycolmap_image_projection(model):
    camera = _distorted(model)
    pose = _pose(1)
    rng = np.random.default_rng(0)
    cam_points = np.column_stack([rng.uniform(-1.2, 1.2, (2000, 2)), np.ones(2000)])
    cam_points *= rng.uniform(0.5, 8, (2000, 1))
    world = (cam_points - pose[:, 3]) @ pose[:, :3]  # invert cam = R X + t
    index, uv, depth = project(world, camera, pose)
    assert len(index) > 100

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    rec.add_image_with_trivial_frame(
        pycolmap.Image(name="a.jpg", camera_id=1, image_id=1), pycolmap.Rigid3d(pose)
    )
    image = rec.images[1]
    expected = np.array([image.project_point(world[i]) for i in index])
    np.testing.assert_allclose(uv, expected, atol=1e-6)
    expected_depth = np.linalg.norm if camera.is_spherical() else (lambda p, axis: p[:, 2])
    np.testing.assert_allclose(depth, expected_depth(cam_points[index], axis=1), rtol=1e-9)
    # Every accepted point lies in the frame; no in-frame point of pycolmap's is lost silently
    # unless distortion folded it (its undistortion does not return to the same ray).
    assert ((uv >= 0) & (uv < [camera.width, camera.height])).all()


def test_zbuffer_keeps_the_nearest_point_per_pixel():
    x = np.array([5, 5, 5, 6])
    y = np.array([2, 2, 2, 2])
    z = np.array([3.0, 1.0, 2.0, 9.0])
    kept = zbuffer(x, y, z, width=10)
    assert sorted(kept.tolist()) == [1, 3]


def test_render_shows_the_near_point_over_the_far_one(tmp_path):
    sfm = load_map(map_source(make_map(tmp_path / "m")))
    image = next(iter(sfm.images.values()))
    camera = sfm.cameras[image.camera_id]
    fm = render(sfm, camera, image.cam_from_world, Crop.center(camera.width, camera.height, 128))
    pixel = np.argwhere(fm.valid)[0]
    i = fm.point_index[tuple(pixel)]
    # Put a copy of that point twice as far along the same ray, listed first.
    centre = np.linalg.inv(np.vstack([image.cam_from_world, [0, 0, 0, 1]]))[:3, 3]
    far = centre + 2 * (sfm.xyz[i] - centre)
    crowded = type(sfm)(**{**sfm.__dict__, "xyz": np.vstack([far, sfm.xyz])[: sfm.num_points]})
    fm2 = render(crowded, camera, image.cam_from_world, fm.crop)
    assert fm2.depth[tuple(pixel)] <= fm.depth[tuple(pixel)] + 1e-6


def test_channels_follow_the_fixed_layout_and_ranges(tmp_path):
    sfm = load_map(map_source(make_map(tmp_path / "m")))
    fm = render_image(sfm, next(iter(sfm.images)), 128)
    x = fm.channels()
    assert x.shape == (132, 128, 128) and x.dtype == np.float32
    empty = ~fm.valid
    assert (x[0][empty] == 0).all() and (x[1:][:, empty] == -1).all()
    assert x[1:].min() >= -1 and x[1:].max() <= 1
    r, c = np.argwhere(fm.valid)[0]
    i = fm.point_index[r, c]
    np.testing.assert_allclose(x[1:129, r, c], sfm.descriptors[i] / 127.5 - 1, atol=1e-6)
    np.testing.assert_allclose(x[129:, r, c], sfm.rgb[i] / 127.5 - 1, atol=1e-6)
    assert fm.channels(("z", "C")).shape == (4, 128, 128)
    assert fm.channels(("z",)).shape == (1, 128, 128)


def test_synthetic_map_renders_each_point_at_its_observed_keypoint(tmp_path):
    root = make_map(tmp_path / "m", camera_model=pycolmap.CameraModelId.OPENCV)
    sfm = load_map(map_source(root))
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    for image_id in sfm.images:
        fm = render_image(sfm, image_id, 128)
        observed = {p.point3D_id: p.xy for p in rec.images[image_id].points2D if p.has_point3D()}
        rows, cols = np.nonzero(fm.valid)
        hits = 0
        for r, c in zip(rows, cols, strict=True):
            point3D_id = int(sfm.point3D_ids[fm.point_index[r, c]])
            if point3D_id in observed:
                ox, oy, inside = fm.crop.pixels(observed[point3D_id][None])
                assert inside[0] and (ox[0], oy[0]) == (c, r)
                hits += 1
        assert hits > 0.5 * len(rows)


def test_text_and_binary_models_load_the_same_map(tmp_path):
    a = load_map(map_source(make_map(tmp_path / "b", fmt="bin")))
    b = load_map(map_source(make_map(tmp_path / "t", fmt="txt"), fmt="txt"))
    np.testing.assert_array_equal(a.point3D_ids, b.point3D_ids)
    np.testing.assert_allclose(a.xyz, b.xyz, rtol=1e-12)
    np.testing.assert_array_equal(a.track_image_ids, b.track_image_ids)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


def test_crop_scales_the_short_side_and_centres_like_the_reference():
    crop = Crop.center(640, 480, 256)
    assert (crop.resized_w, crop.resized_h, crop.x0, crop.y0) == (342, 256, 43, 0)
    x, y, inside = crop.pixels(np.array([[320.0, 240.0], [0.0, 0.0], [639.9, 479.9]]))
    assert (x[0], y[0]) == (128, 128) and inside.tolist() == [True, False, False]
    photo = np.zeros((480, 640, 3), np.uint8)
    photo[:, 320:] = 255
    out = crop.apply(photo)
    assert out.shape == (256, 256, 3) and out[:, :127].max() == 0 and out[:, 129:].min() == 255


def test_flipped_crop_mirrors_points_and_photo_alike():
    crop = Crop.window(640, 480, 256, 128, 10, 20, flip=True)
    uv = np.array([[(10 + 3.5) * 480 / 256, (20 + 7.5) * 480 / 256]])
    x, y, _ = crop.pixels(uv)
    assert (x[0], y[0]) == (127 - 3, 7)
    photo = np.zeros((480, 640, 3), np.uint8)
    photo[:, :320] = 255
    out = crop.apply(photo)
    assert out[:, -1].min() == 255 and out[:, 0].max() == 255


def test_keep_removes_points_from_every_layer(tmp_path):
    sfm = load_map(map_source(make_map(tmp_path / "m")))
    fm = render_image(sfm, next(iter(sfm.images)), 128)
    mask = np.zeros_like(fm.valid)
    mask[:, :64] = True
    kept = fm.keep(mask)
    assert isinstance(kept, FeatureMap)
    assert not kept.valid[:, 64:].any() and (kept.depth[:, 64:] == 0).all()
    assert kept.valid[:, :64].sum() == fm.valid[:, :64].sum()


# k = -0.3 turns back before the frame's border (r ~ 1.05), k = -0.1 beyond it (r ~ 1.8).
@pytest.mark.parametrize("k, far", [(-0.3, 1.6), (-0.1, 3.0)])
def test_points_folded_into_the_frame_by_distortion_are_dropped(k, far):
    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 300.0, 640, 480)
    camera.params = [300.0, 320.0, 240.0, k]
    far_off_axis = np.array([[far, 0.0, 1.0], [0.0, -far, 1.0]])  # fold back inside the frame
    assert ((camera.img_from_cam(far_off_axis) >= 0).all(axis=1)).all()
    near_axis = np.array([[0.2, 0.1, 1.0]])
    index, _, _ = project(np.vstack([far_off_axis, near_axis]), camera, np.eye(3, 4))
    assert index.tolist() == [2]


def test_photo_path_never_leaves_the_photo_folder(tmp_path):
    root = make_map(tmp_path / "m", photos=True)
    (tmp_path / "secret.png").write_bytes(b"x")
    sfm = load_map(map_source(root, photos=True))
    image = next(iter(sfm.images.values()))
    assert sfm.photo_path(image) == (root / "images" / image.name).resolve()
    hostile = type(image)(image.image_id, "../../secret.png", image.camera_id, None)
    assert sfm.photo_path(hostile) is None
