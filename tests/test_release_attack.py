"""The release setting: keypoint shapes read, patches pasted through them, `--strip keypoints`."""

from __future__ import annotations

import shutil
import sqlite3
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    EXAMPLE,
    REPO,
    load,
    make_map,
    map_source,
    run_summary,
    scan_plan,
    tree_hash,
)

from sfmaudit import database as db
from sfmaudit.keypoints import (
    ArrayKeypoints,
    CameraKeypoints,
    affine_frames,
    camera_keypoints,
    database_keypoints,
    paste_patches,
    paste_pyramid,
    to_window,
)
from sfmaudit.patches import load_decoder_entry, paste_onto
from sfmaudit.render import Crop
from sfmaudit.scores import Target, score
from sfmaudit.sfmmap import load_map
from sfmaudit.strip import StripSpec, strip
from sfmaudit.train.keypoints import sample_patches


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """A smooth random colour texture, uint8 RGB."""
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8, 3)).astype(np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _keypoints(n: int, h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random positions (COLMAP pixels) and 4-column shapes: scale 1-4 px, any orientation."""
    rng = np.random.default_rng(seed)
    kp = np.column_stack(
        [
            rng.uniform(0, w, n),
            rng.uniform(0, h, n),
            rng.uniform(1, 4, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
    ).astype(np.float32)
    return kp[:, :2].astype(np.float64), affine_frames(kp)


def test_four_and_six_column_shapes_give_one_frame():
    kp4 = np.array([[10, 20, 2.0, 0.3]], np.float32)
    c, s = 2 * np.cos(0.3), 2 * np.sin(0.3)
    kp6 = np.array([[10, 20, c, -s, s, c]], np.float32)
    assert np.allclose(affine_frames(kp4), affine_frames(kp6), atol=1e-6)
    with pytest.raises(ValueError, match="4 or 6 columns"):
        affine_frames(np.zeros((3, 2)))


def test_pasting_true_patches_recovers_the_photo():
    rgb = _texture()
    h, w = rgb.shape[:2]
    xy, frames = _keypoints(1500, h, w)
    crop = Crop.center(w, h, 128)
    target = Target.of(crop.apply(rgb).astype(np.float32) / 255)
    grey = np.full((128, 128, 3), 0.5, np.float32)
    true = sample_patches(rgb, xy, frames).astype(np.float32) / 255
    kp = CameraKeypoints(xy, frames, np.zeros((len(xy), 128), np.uint8))
    pasted = score(paste_onto(grey, crop, kp, true), target)
    shuffled = score(paste_onto(grey, crop, kp, true[::-1]), target)
    assert pasted.ssim > 0.6 and pasted.mae < 0.06
    assert pasted.ssim > shuffled.ssim + 0.3  # the patches must land where they were taken


def test_pasting_through_a_flipped_window_flips_the_result():
    rgb = _texture(seed=1)
    h, w = rgb.shape[:2]
    xy, frames = _keypoints(400, h, w, seed=1)
    patches = sample_patches(rgb, xy, frames).astype(np.float32) / 255
    plain = Crop.window(w, h, 200, 160, 10, 5)
    flipped = replace(plain, flip=True)
    a = paste_patches((160, 160), *to_window(xy, frames, plain), patches)
    b = paste_patches((160, 160), *to_window(xy, frames, flipped), patches)
    assert np.allclose(a[1], b[1][:, ::-1], atol=1e-4)
    assert np.allclose(a[0], b[0][:, ::-1], atol=1e-3)


def test_zeroed_descriptor_rows_are_not_shipped_keypoints():
    kp = np.array([[1, 1, 1, 0], [2, 2, 1, 0], [3, 3, 1, 0]], np.float32)
    desc = np.ones((3, 128), np.uint8)
    desc[1] = 0  # `strip --keep` zeroes the rows of dropped keypoints
    found = camera_keypoints(kp, desc)
    assert found.rows.tolist() == [0, 2]
    assert found.xy[:, 0].tolist() == [1, 3]


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    return make_map(tmp_path_factory.mktemp("release") / "proj", num_points=300)


def test_a_database_with_shapes_ships_every_keypoint_of_an_image(synthetic):
    sfm = load(synthetic)
    if db.keypoint_columns(synthetic / "database.db") not in (4, 6):
        assert sfm.keypoints is None
        pytest.skip("this pycolmap synthesises keypoints without shapes")
    image_id = next(iter(sfm.images))
    every = sfm.keypoints.read(sfm, image_id)
    observed = replace(sfm.keypoints, observed_only=True).read(sfm, image_id)
    tracked = set(sfm.track_point2D_idxs[sfm.track_image_ids == image_id].tolist())
    assert set(observed.rows.tolist()) == tracked
    assert len(every) >= len(observed)


def test_the_room_ships_keypoint_shapes_and_strip_keypoints_removes_them():
    sfm = load(EXAMPLE)
    assert sfm.keypoints is not None and sfm.keypoints.db_ids
    image_id = next(iter(sfm.images))
    kp = sfm.keypoints.read(sfm, image_id)
    assert len(kp) > 100 and np.all(np.abs(np.linalg.det(kp.frames)) > 0)
    assert strip(sfm, StripSpec.parse(["keypoints"])).keypoints is None
    assert strip(sfm, StripSpec.parse(["sift"])).keypoints is None
    kept = strip(sfm, StripSpec(keep=0.5))
    assert kept.keypoints.observed_only
    assert len(kept.keypoints.read(kept, image_id)) < len(kp)
    assert StripSpec.parse(["keypoints"]).label == "no keypoints"
    assert StripSpec.parse(["sift", "keypoints"]).label == "no sift"


def test_no_database_means_no_keypoints(tmp_path):
    root = make_map(tmp_path / "p", num_points=100, database=False)
    assert load(root).keypoints is None


def _positions_only(database: Path, image_ids: set[int]) -> None:
    """Rewrite these images' keypoints as positions only (x, y: 2 columns, no shape)."""
    conn = sqlite3.connect(database)
    for image_id, rows, cols, data in conn.execute(
        "SELECT image_id, rows, cols, data FROM keypoints"
    ).fetchall():
        if image_id in image_ids:
            xy = np.frombuffer(data, np.float32).reshape(rows, cols)[:, :2].copy()
            conn.execute(
                "UPDATE keypoints SET cols = 2, data = ? WHERE image_id = ?",
                (xy.tobytes(), image_id),
            )
    conn.commit()
    conn.close()


@pytest.fixture
def shaped(synthetic: Path, tmp_path: Path) -> tuple[Path, object, int, int]:
    """A copy of the synthetic map whose database has shapes: (root, map, first, second image)."""
    root = Path(shutil.copytree(synthetic, tmp_path / "p"))
    if db.keypoint_columns(root / "database.db") not in (4, 6):
        pytest.skip("this pycolmap synthesises keypoints without shapes")
    sfm = load(root)
    first, second = sorted(sfm.images)[:2]  # synthetic: database ids equal the model's
    return root, sfm, first, second


def test_database_keypoints_need_shapes(shaped):
    root, sfm, first, second = shaped
    path = root / "database.db"
    _positions_only(path, {second})
    names = {i: im.name for i, im in sfm.images.items()}
    found = database_keypoints(path, names)
    assert found is not None and found.db_ids[second] == second  # the database has the image,
    assert found.read(sfm, second) is None  # but no shape to paste a patch through
    kept = found.read(sfm, first)
    assert len(kept) and np.all(np.abs(np.linalg.det(kept.frames)) > 0)
    assert load(root).keypoints.read(sfm, second) is None  # as `scan` loads it

    # Positions only everywhere (what `strip --strip keypoints` ships): no keypoint store at all,
    # while the descriptors that localisation needs still load.
    db.copy_database(path, root / "positions.db", drop_shapes=True)
    assert db.keypoint_columns(root / "positions.db") == 2
    assert database_keypoints(root / "positions.db", names) is None
    shipped = load_map(map_source(root, database=root / "positions.db"))
    assert shipped.keypoints is None and shipped.descriptors is not None


def test_one_image_without_shapes_does_not_hide_the_others(shaped):
    root, sfm, first, second = shaped
    _positions_only(root / "database.db", {first})
    found = load(root).keypoints
    assert found is not None and found.read(sfm, second) is not None
    assert found.read(sfm, first) is None  # that image's own rows have no shapes


def test_array_keypoints_without_a_map_image_are_unknown():
    kp = CameraKeypoints(
        np.zeros((3, 2)), np.tile(np.eye(2), (3, 1, 1)), np.ones((3, 128), np.uint8)
    )
    store = ArrayKeypoints({1: kp})
    assert store.read(None, 1) is kp and store.read(None, 2) is None


@pytest.mark.skipif(load_decoder_entry(REPO / "models") is None, reason="no decoder shipped")
def test_the_shipped_decoder_recovers_patch_structure(tmp_path):
    import cv2

    from sfmaudit.patches import PatchDecoder
    from sfmaudit.train.keypoints import extract, sift_extractor

    rgb = _texture(480, 640, seed=3)
    path = tmp_path / "decoder_probe.png"
    cv2.imwrite(str(path), rgb[:, :, ::-1])
    kp, desc, photo = extract(path, sift_extractor(2048))
    frames = affine_frames(kp)
    true = sample_patches(photo, kp[:, :2], frames).astype(np.float32).mean(-1)
    decoded = PatchDecoder(load_decoder_entry(REPO / "models"))(desc).mean(-1)
    a = decoded.reshape(len(kp), -1)
    b = true.reshape(len(kp), -1)
    a, b = a - a.mean(1, keepdims=True), b - b.mean(1, keepdims=True)
    corr = (a * b).sum(1) / np.sqrt((a**2).sum(1) * (b**2).sum(1) + 1e-9)
    shuffled = (a * b[::-1]).sum(1) / np.sqrt((a**2).sum(1) * (b[::-1] ** 2).sum(1) + 1e-9)
    assert np.nanmean(corr) > 0.4 > np.nanmean(shuffled) + 0.3


def test_strip_keypoints_writes_positions_and_observed_descriptors_only(tmp_path):
    from sfmaudit.strip import write_stripped

    before = tree_hash(EXAMPLE)
    sfm = load(EXAMPLE)
    out = tmp_path / "release"
    write_stripped(sfm, StripSpec.parse(["keypoints"]), out)
    assert tree_hash(EXAMPLE) == before
    assert db.keypoint_columns(out / "database.db") == 2
    shipped = load(out)
    assert shipped.keypoints is None and shipped.descriptors is not None
    assert np.array_equal(shipped.descriptors, sfm.descriptors)  # localisation still works
    image_id = next(iter(sfm.images))
    db_id = sfm.keypoints.db_ids[image_id]
    desc = dict(db.iter_descriptors(out / "database.db", [db_id]))[db_id]
    observed = set(sfm.track_point2D_idxs[sfm.track_image_ids == image_id].tolist())
    assert set(np.flatnonzero(desc.any(1)).tolist()) <= observed
    assert len(sfm.keypoints.read(sfm, image_id)) > len(observed)  # the original shipped more


def _own_rows(sfm, image_id: int) -> tuple[np.ndarray, np.ndarray]:
    """The image's observed keypoint indices and the database's descriptors at them."""
    idx = sfm.track_point2D_idxs[sfm.track_image_ids == image_id]
    db_id = sfm.keypoints.db_ids[image_id]
    table = dict(db.iter_descriptors(sfm.source.database, [db_id]))[db_id]
    return idx, table[idx]


def test_own_descriptors_survive_strip_keypoints_in_memory_and_in_the_written_release(tmp_path):
    from sfmaudit.strip import write_stripped

    sfm = load(EXAMPLE)
    image_id = next(iter(sfm.images))
    idx, want = _own_rows(sfm, image_id)
    assert np.array_equal(sfm.own_descriptors.read(image_id, idx), want)
    stripped = strip(sfm, StripSpec.parse(["keypoints"]))
    assert stripped.keypoints is None  # no shapes, but each observation's own descriptor
    assert np.array_equal(stripped.own_descriptors.read(image_id, idx), want)
    write_stripped(sfm, StripSpec.parse(["keypoints"]), tmp_path / "release")
    shipped = load(tmp_path / "release")
    assert shipped.keypoints is None
    assert np.array_equal(shipped.own_descriptors.read(image_id, idx), want)
    assert strip(sfm, StripSpec.parse(["sift"])).own_descriptors is None


def test_paper_setting_guesses_shapes_for_each_observations_own_descriptor():
    from sfmaudit.geometry import observed_points

    sfm = strip(load(EXAMPLE), StripSpec.parse(["keypoints"]))
    image_id = next(iter(sfm.images))
    points, _, descriptors = observed_points(sfm, image_id)
    _, want = _own_rows(load(EXAMPLE), image_id)
    assert np.array_equal(descriptors, want)
    # A point seen by several cameras holds one descriptor; the camera's own differ from it.
    assert (descriptors != sfm.descriptors[points]).any(1).mean() > 0.3
    _, _, per_point = observed_points(replace(sfm, own_descriptors=None), image_id)
    assert np.array_equal(per_point, sfm.descriptors[points])


def test_a_registered_cameras_feature_map_holds_its_own_observations_descriptors():
    from sfmaudit.attack import ViewContext
    from sfmaudit.render import render_image
    from sfmaudit.viewpoints import View

    sfm = strip(load(EXAMPLE), StripSpec.parse(["keypoints"]))
    image_id = next(iter(sfm.images))
    image = sfm.images[image_id]
    camera = sfm.cameras[image.camera_id]
    view = View(0, image.name, "registered", camera, image.cam_from_world, image_id)
    rendered = lambda v: ViewContext(sfm, v, 128, None, None, {}, ()).rendered(128)  # noqa: E731
    plain = render_image(sfm, image_id, 128)
    fm = rendered(view)
    _, want = _own_rows(load(EXAMPLE), image_id)
    points = sfm.element_point[sfm.track_image_ids == image_id]
    seen = fm.point_index[fm.valid]
    observed = np.isin(seen, points)
    assert observed.mean() > 0.1  # a room's camera observes a fifth of the points it shows
    rows = fm.sift[fm.valid][observed]
    # One of the point's observations in this image (a point may be observed twice in one).
    own = [(want[points == p] == r).all(1).any() for p, r in zip(seen[observed], rows, strict=True)]
    assert all(own)
    # Points the camera did not observe keep their point's descriptor.
    assert np.array_equal(fm.sift[fm.valid][~observed], plain.sift[plain.valid][~observed])
    # The same pose as a virtual view: no observations, the render as it is.
    virtual = rendered(replace(view, kind="virtual", image_id=None))
    assert np.array_equal(virtual.sift, plain.sift)


@pytest.mark.skipif(load_decoder_entry(REPO / "models") is None, reason="no decoder shipped")
def test_compare_runs_the_release_setting_and_strip_keypoints_removes_it(tmp_path):
    out = tmp_path / "c"
    args = ["compare", str(EXAMPLE), "--strip", "keypoints", "--max-cameras", "1", "--size", "128"]
    args += ["--jobs", "1", "--no-utility", "--no-reid", "-q", "-o", str(out)]
    args += ["--models", str(REPO / "models")]  # the tests default to no models
    summary = run_summary(*args)
    base, stripped = summary["variants"]
    assert base["release_attacks"][:2] == ["patches zDC+K", "patches zD+K"]
    assert stripped["release_attacks"] == [] and stripped["strip"]["keypoints"] is True
    names = {c["name"] for c in base["cameras"][0]["candidates"]}
    assert {"patches zDC+K", "patches zD+K"} <= names
    camera = base["cameras"][0]
    best = max(c["ssim"] for c in camera["candidates"] if c["kind"] == "attack")
    assert camera["scores"]["ssim"] == best
    assert camera["setting"] == ("release" if camera["attack_used"] == "patches" else "paper")
    assert all(c["setting"] == "paper" for c in stripped["cameras"])
    assert stripped["leak"]["ssim"]["mean"] <= base["leak"]["ssim"]["mean"]


@pytest.mark.skipif(load_decoder_entry(REPO / "models") is None, reason="no decoder shipped")
def test_no_release_plans_no_patch_attacks_and_no_sift_plans_none_either():
    sfm = load(EXAMPLE)
    opts = {"models_dir": REPO / "models", "max_cameras": 1, "reid": False}
    specs = [None, StripSpec(sift=True), StripSpec(color=True)]
    plan, _ = scan_plan(sfm, specs, **opts)
    names = [[p.name for p in v.patches] for v in plan.variants]
    both = ["patches zDC+K", "patches zD+K", "patches zD+K, colour of cascade zDC"]
    both += ["cascade zDC+K", "cascade zD+K"]  # the patch RefineNet over each
    both += ["cascade zD+K, colour of cascade zDC"]  # its colourless output under colour
    # The composite merges the colourless one.
    assert names == [both, [], ["patches zD+K", "cascade zD+K"]]
    assert plan.variants[0].holds(plan.variants[2]) and not plan.variants[1].holds(plan.variants[0])
    off, _ = scan_plan(sfm, specs, **opts, release=False)
    assert all(not v.patches for v in off.variants)


def test_unaligned_keypoints_are_restricted_by_projection_as_aligned_ones_by_index():
    sfm = load(EXAMPLE)
    image_id = next(iter(sfm.images))
    every = sfm.keypoints.read(sfm, image_id)
    aligned = every.observed(sfm, image_id)
    unaligned = ArrayKeypoints({image_id: replace(every, rows=None)}, observed_only=True)
    near = unaligned.read(sfm, image_id)
    shared = {tuple(p) for p in near.xy.round(3)} & {tuple(p) for p in aligned.xy.round(3)}
    assert len(shared) >= 0.95 * len(aligned) and len(near) <= 1.1 * len(aligned)


@pytest.mark.skipif(load_decoder_entry(REPO / "models") is None, reason="no decoder shipped")
@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"sha256": "0" * 64}, "sha256 mismatch"),
        ({"file": "../decoder.onnx"}, "plain file name"),
        ({"support": 8.0}, "patches over 12 scales"),
        ("not an object", "must be an object"),
    ],
)
def test_a_bad_decoder_entry_is_one_line_and_exit_2(tmp_path, entry, message):
    import json

    from click.testing import CliRunner

    from sfmaudit.cli import main

    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(REPO / "models" / "decoder.onnx", models)
    good = json.loads((REPO / "models" / "manifest.json").read_text())["decoder"]
    bad = good | entry if isinstance(entry, dict) else entry
    doc = {"format": 1, "models": [], "decoder": bad}
    (models / "manifest.json").write_text(json.dumps(doc))
    args = ["scan", str(EXAMPLE), "--models", str(models), "--max-cameras", "1", "--size", "128"]
    result = CliRunner().invoke(main, [*args, "--no-reid", "-o", str(tmp_path / "r")])
    assert result.exit_code == 2 and message in result.output
    assert "Traceback" not in result.output and not (tmp_path / "r").exists()


@pytest.mark.skipif(load_decoder_entry(REPO / "models") is None, reason="no models shipped")
def test_a_depth_visibnet_runs_once_per_view_for_every_variant():
    from sfmaudit.cascade import SessionCache, load_cascade, load_manifest
    from sfmaudit.render import render_image

    manifest = load_manifest(REPO / "models")
    if manifest.find("visib", "zDC") is None:
        pytest.skip("no VisibNet shipped")
    cache = SessionCache(1)
    full = load_cascade(manifest, ("z", "D", "C"), cache, visib=True, refine=False)
    depth = load_cascade(manifest, ("z",), cache, visib=True, refine=False)
    sfm = load(EXAMPLE)
    fm = render_image(sfm, next(iter(sfm.images)), 128)
    first = full.visibility(fm)
    assert depth.visibility(replace(fm, sift=None, rgb=None)) is first  # reused, not rerun
    other = render_image(sfm, list(sfm.images)[5], 128)
    assert full.visibility(other) is not first
    cache.get(manifest.find("visib", "zDC")).memo.clear()
    assert np.array_equal(depth.visibility(replace(fm, sift=None, rgb=None)), first)


def test_paste_weights_scale_each_patchs_share_and_zero_removes_it():
    xy, frames = _keypoints(40, 64, 64)
    patches = np.random.default_rng(1).uniform(0, 1, (40, 12, 12, 3)).astype(np.float32)
    acc, weight = paste_pyramid((64, 64), xy, frames, patches)
    half_acc, half_weight = paste_pyramid((64, 64), xy, frames, patches, weights=np.full(40, 0.5))
    np.testing.assert_allclose(half_acc, acc / 2, atol=1e-5)
    np.testing.assert_allclose(half_weight, weight / 2, atol=1e-5)
    _, none = paste_pyramid((64, 64), xy, frames, patches, weights=np.zeros(40))
    assert not none.any()
    keep = (np.arange(40) < 20).astype(float)
    _, some = paste_pyramid((64, 64), xy, frames, patches, weights=keep)
    assert 0 < some.sum() < weight.sum()


def test_the_heads_confidence_is_the_mass_of_the_bins_its_angle_is_read_from():
    from sfmaudit.geometry import decode_angles

    logits = np.zeros((2, 36))
    logits[0, 9] = 50.0  # sure: bin 9, 90 degrees
    angle, sure = decode_angles(logits, confidence=True)
    assert angle[0] == pytest.approx(np.pi / 2) and sure[0] == pytest.approx(1.0)
    assert sure[1] == pytest.approx(3 / 36)  # uniform: the three bins' share
    assert np.array_equal(decode_angles(logits), angle)


@pytest.mark.skipif(not (REPO / "models" / "geometry.onnx").is_file(), reason="no geometry head")
def test_the_head_is_surer_of_some_observations_than_of_others():
    from sfmaudit.geometry import observed_points, open_geometry

    head, _ = open_geometry(REPO / "models", 1)
    sfm = strip(load(EXAMPLE), StripSpec.parse(["keypoints"]))
    image_id = next(iter(sfm.images))
    _, xy, descriptors = observed_points(sfm, image_id)
    camera = sfm.cameras[sfm.images[image_id].camera_id]
    side = max(camera.width, camera.height)
    frames, sure = head.guess(xy, descriptors, side)
    assert frames.shape == (len(xy), 2, 2) and np.all((sure > 3 / 36 - 1e-6) & (sure < 1 + 1e-6))
    assert sure.std() > 0.05
    np.testing.assert_array_equal(head.frames(xy, descriptors, side), frames)
