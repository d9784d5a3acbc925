"""Database and model must agree: each image's stored keypoints are checked against the model's
observations (exact: used; a pure scale: rescaled, noted; anything else: refused), and the
localisation queries come from the database's own features where they pass."""

from __future__ import annotations

import io
import json
import shutil
import sqlite3
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import EXAMPLE, make_map, run_cli
from rich.console import Console

from sfmaudit import consistency as c
from sfmaudit import utility as u
from sfmaudit.keypoints import affine_frames, camera_keypoints
from sfmaudit.sfmmap import load_map
from sfmaudit.source import open_source
from sfmaudit.terminal import Ui, _print_recall_notes, _recall_cell

ORIGINALS = (970, 727)  # the originals' size in the rescaled case, for a 320x240 model


def _load(model: Path | str, database: Path | None = None, images: Path | None = None):
    """The map as `scan` loads it, from a model folder and optionally another database."""
    with open_source(str(model), database, images, progress=False) as source:
        return load_map(source)


def _edit_keypoints(src: Path, dst: Path, edit) -> None:
    """Copy the database `src` to `dst` with each image's keypoint and descriptor rows
    replaced by `edit(keypoints (R, C) float32, descriptors (R, 128) uint8)`."""
    shutil.copy(src, dst)
    conn = sqlite3.connect(dst)
    kps = dict(conn.execute("SELECT image_id, data FROM keypoints").fetchall())
    cols = dict(conn.execute("SELECT image_id, cols FROM keypoints").fetchall())
    descs = dict(conn.execute("SELECT image_id, data FROM descriptors").fetchall())
    for image_id, blob in kps.items():
        kp = np.frombuffer(blob, np.float32).reshape(-1, cols[image_id]).copy()
        desc = np.frombuffer(descs[image_id], np.uint8).reshape(-1, 128).copy()
        kp, desc = edit(kp, desc)
        conn.execute("UPDATE keypoints SET data = ? WHERE image_id = ?", (kp.tobytes(), image_id))
        conn.execute(
            "UPDATE descriptors SET data = ? WHERE image_id = ?", (desc.tobytes(), image_id)
        )
    conn.commit()
    conn.close()


def _originals(kp: np.ndarray, desc: np.ndarray):
    """Keypoints as extracted from originals of ORIGINALS size: positions and shapes scaled."""
    sx, sy = ORIGINALS[0] / 320, ORIGINALS[1] / 240
    out = kp.copy()
    out[:, 0] *= sx
    out[:, 1] *= sy
    out[:, 2:4] *= sx  # a11 a12 (rows of the affine frame: x, then y)
    out[:, 4:6] *= sy
    return out, desc


def _shuffled(kp: np.ndarray, desc: np.ndarray):
    """Keypoint rows (with their descriptors) in another order."""
    order = np.random.default_rng(0).permutation(len(kp))
    return kp[order], desc[order]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A synthetic project (model, database, photos) whose database matches its model."""
    return make_map(tmp_path_factory.mktemp("base") / "map", num_points=300, photos=True)


@pytest.fixture(scope="module")
def undistorted(tmp_path_factory) -> Path:
    """COLMAP's image_undistorter layout: dense/ (PINHOLE model, undistorted photos) beside
    the mapping database, whose keypoints are in the distorted originals' pixels."""
    root = tmp_path_factory.mktemp("undistorted")
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 6, 300
    options.camera_width, options.camera_height = 320, 240
    options.camera_model_id = pycolmap.CameraModelId.SIMPLE_RADIAL
    options.camera_params = [300.0, 160.0, 120.0, 0.15]
    database = pycolmap.Database.open(str(root / "database.db"))
    rec = pycolmap.synthesize_dataset(options, database)
    database.close()
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    (root / "images").mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, str(root / "images"))
    pycolmap.undistort_images(str(root / "dense"), str(root / "sparse" / "0"), str(root / "images"))
    return root


def test_the_room_and_a_synthetic_map_match_exactly(base):
    for sfm in (_load(EXAMPLE), _load(base)):
        assert sfm.keypoint_checks and all(
            k.status == c.EXACT for k in sfm.keypoint_checks.values()
        )
        assert not [n for n in sfm.notes if "database keypoints" in n]
        image_id = min(sfm.images)
        found = sfm.keypoints.read(sfm, image_id)
        image = sfm.images[image_id]
        observed = image.points2D_point3D_ids >= 0
        at = np.isin(found.rows, np.flatnonzero(observed))
        assert np.allclose(found.xy[at], image.points2D_xy[found.rows[at]], atol=1e-3)


def test_an_undistorted_model_refuses_the_distorted_database(undistorted):
    sfm = _load(undistorted / "dense", undistorted / "database.db")
    assert sfm.cameras[1].model.name == "PINHOLE"  # the undistorter's camera
    checks = sfm.keypoint_checks
    assert len(checks) == len(sfm.images)
    assert all(k.status == c.REFUSED and c.GEOMETRY in k.reason for k in checks.values())
    # The release attack gets nothing from it: every image reads as None.
    assert all(sfm.keypoints.read(sfm, i) is None for i in sfm.images)
    (note,) = [n for n in sfm.notes if c.GEOMETRY in n]
    assert note.startswith(f"{len(sfm.images)} of {len(sfm.images)} images:")
    assert "release attack" in note
    assert c.camera_note(checks, 1).startswith("release attack refused: " + c.GEOMETRY)
    # Queries fall back to the (undistorted) photos and say why.
    source = u.QueryFeatureSource.of_map(sfm)
    assert source.held() == set()
    query = u.queries_from_map(sfm, 1)[0]
    feats = source.features(query)
    assert feats.origin == "extracted" and "database features refused" in feats.note
    # info shows the check, as text and JSON; the input is not touched.
    run = run_cli("info", undistorted / "dense", "--database", undistorted / "database.db")
    assert run.code == 0 and "refused" in run.out and "distorted originals?" in run.out
    doc = json.loads(
        run_cli(
            "info", undistorted / "dense", "--database", undistorted / "database.db", "--json"
        ).out
    )
    assert doc["database_check"]["refused"] == len(sfm.images)
    assert doc["database_check"]["images"][0]["status"] == "refused"


def test_a_database_of_originals_of_another_size_is_rescaled_and_used(base, tmp_path):
    _edit_keypoints(base / "database.db", tmp_path / "originals.db", _originals)
    exact, sfm = _load(base), _load(base, tmp_path / "originals.db")
    checks = sfm.keypoint_checks
    assert all(k.status == c.SCALED for k in checks.values())
    sx, sy = next(iter(checks.values())).scale
    assert sx == pytest.approx(320 / ORIGINALS[0], rel=1e-5)
    assert sy == pytest.approx(240 / ORIGINALS[1], rel=1e-5)
    (note,) = [n for n in sfm.notes if "rescaled" in n]
    assert "×0.33" in note and f"{len(sfm.images)} of {len(sfm.images)} images" in note
    assert c.camera_note(checks, 1).startswith("database keypoints rescaled ×0.33")
    for image_id in sfm.images:
        want, got = exact.keypoints.read(exact, image_id), sfm.keypoints.read(sfm, image_id)
        assert np.allclose(got.xy, want.xy, atol=1e-3)
        assert np.allclose(got.frames, want.frames, atol=1e-5)  # shapes rescaled too
    # Queries use the rescaled database features and localise as on the exact database.
    features = u.QueryFeatureSource.of_map(sfm)
    query = u.queries_from_map(sfm, 1)[0]
    feats = features.features(query)
    assert feats.origin == "database" and "rescaled ×0.33" in feats.note
    result = _utility(sfm)
    assert result.recall == (1.0, 1.0, 1.0) and result.to_dict()["features"] == {"database": 6}
    doc = json.loads(run_cli("info", base, "--database", tmp_path / "originals.db", "--json").out)
    assert doc["database_check"]["scaled"] == len(sfm.images)


def test_a_database_in_another_order_is_refused(base, tmp_path):
    _edit_keypoints(base / "database.db", tmp_path / "shuffled.db", _shuffled)
    sfm = _load(base, tmp_path / "shuffled.db")
    assert all(
        k.status == c.REFUSED and k.reason.startswith(c.ORDER) for k in sfm.keypoint_checks.values()
    )
    assert all(sfm.keypoints.read(sfm, i) is None for i in sfm.images)
    assert [n for n in sfm.notes if c.ORDER in n]
    source = u.QueryFeatureSource.of_map(sfm)
    assert source.held() == set()
    run = run_cli("info", base, "--database", tmp_path / "shuffled.db")
    assert run.code == 0 and "refused" in run.out


def _rig(root: Path) -> Path:
    """A two-camera rig over four frames, as COLMAP 3.12+ writes it (rigs.bin, frames.bin)."""
    pycolmap.set_random_seed(1)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 2, 4
    options.num_points3D = 300
    options.camera_width, options.camera_height = 320, 240
    options.camera_model_id = pycolmap.CameraModelId.SIMPLE_PINHOLE
    options.camera_params = [300.0, 160.0, 120.0]
    root.mkdir(parents=True)
    database = pycolmap.Database.open(str(root / "database.db"))
    rec = pycolmap.synthesize_dataset(options, database)
    database.close()
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    return root


def test_a_rig_loads_with_its_frames_and_is_checked(tmp_path):
    root = _rig(tmp_path / "rig")
    model = root / "sparse" / "0"
    assert (model / "rigs.bin").is_file() and (model / "frames.bin").is_file()
    rec = pycolmap.Reconstruction(str(model))
    assert len(rec.rigs) == 1 and len(rec.frames) == 4 and len(rec.cameras) == 2
    sfm = _load(root)
    assert len(sfm.images) == 8
    for image_id, image in sfm.images.items():
        truth = rec.images[image_id].cam_from_world().matrix()
        assert np.allclose(image.cam_from_world, truth, atol=1e-9)  # rig and frame composed
    checks = sfm.keypoint_checks
    assert len(checks) == 8 and all(k.status == c.EXACT and k.samples for k in checks.values())
    _edit_keypoints(root / "database.db", tmp_path / "shuffled.db", _shuffled)
    refused = _load(root, tmp_path / "shuffled.db").keypoint_checks
    assert all(k.status == c.REFUSED for k in refused.values())


def test_the_check_on_arrays():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, [320, 240], (500, 2)).astype(np.float32)
    ids = np.where(rng.random(500) < 0.6, np.arange(500), -1)
    stored = np.column_stack([xy, np.ones((500, 1)), np.zeros((500, 1))]).astype(np.float32)
    exact = c.check_image(xy, ids, stored)
    assert exact.status == c.EXACT and exact.samples == c.SAMPLE
    twice = stored.copy()
    twice[:, :2] *= 2
    assert c.check_image(xy, ids, twice).scale == pytest.approx((0.5, 0.5))
    squashed = stored.copy()
    squashed[:, 0] *= 2  # not a pure scale: the aspect ratio changed
    assert c.check_image(xy, ids, squashed).status == c.REFUSED
    assert c.check_image(xy, ids, stored[:100]).status == c.REFUSED  # fewer keypoints
    assert c.check_image(xy, ids, None).reason == c.NOT_HELD
    assert c.check_image(None, None, stored).status == c.UNCHECKED
    broken = stored.copy()
    broken[ids >= 0, 0] = np.nan  # a hostile database: refused, not a crash
    assert c.check_image(xy, ids, broken).status == c.REFUSED
    # A few stray observations (1 in 20 moved) still pass: the check is on the 90th percentile.
    stray = stored.copy()
    stray[np.flatnonzero(ids >= 0)[::20], :2] += 40
    assert c.check_image(xy, ids, stray).status == c.EXACT
    stray[np.flatnonzero(ids >= 0)[::4], :2] += 40  # one in four: refused
    assert c.check_image(xy, ids, stray).status == c.REFUSED


def test_keypoints_read_refuse_without_a_load_time_check(base, tmp_path):
    """A keypoint store built without the map's verdicts checks each image as it reads it."""
    from dataclasses import replace

    _edit_keypoints(base / "database.db", tmp_path / "shuffled.db", _shuffled)
    sfm = _load(base, tmp_path / "shuffled.db")
    bare = replace(sfm, keypoint_checks={}, keypoints=replace(sfm.keypoints, checks={}))
    assert all(bare.keypoints.read(bare, i) is None for i in bare.images)
    kp, desc = bare.keypoints.store.image_features(1)
    assert len(camera_keypoints(kp, desc)) == len(kp)  # the rows are there; the check refuses


def _utility(sfm, seed: int = 0) -> u.Utility:
    """compare's utility of the unstripped map on every registered image."""
    (result,) = u.variant_utilities(
        sfm, [SimpleNamespace(sfm=sfm)], sorted(sfm.images), scale=None, queries=None, seed=seed
    )
    return result


def test_recall_does_not_depend_on_how_the_photos_were_resized(base, tmp_path):
    small = tmp_path / "small"
    shutil.copytree(base, small)
    for photo in (small / "images").iterdir():
        image = cv2.imread(str(photo))
        cv2.imwrite(str(photo), cv2.resize(image, (80, 60), interpolation=cv2.INTER_AREA))
    full, resized = _utility(_load(base)), _utility(_load(small))
    assert full.recall == resized.recall == (1.0, 1.0, 1.0)
    assert [r.inliers for r in full.results] == [r.inliers for r in resized.results]
    assert all(r.features == "database" for r in resized.results)
    assert full.extract_seconds < 0.05  # read, not extracted


def test_queries_extract_only_what_the_database_does_not_hold(base):
    sfm = _load(base)
    source = u.QueryFeatureSource.of_map(sfm)
    assert source.held() == set(sfm.images)
    query = u.queries_from_map(sfm, 1)[0]
    stored = source.features(query)
    kp, desc = source.store.image_features(source.db_ids[query.image_id])
    assert stored.origin == "database" and np.array_equal(stored.descriptors, desc)
    assert np.allclose(stored.keypoints, kp[:, :2])
    # Without a photo a held image is still a query; an unheld one without a photo is not.
    assert len(u.queries_from_map(sfm, None, 0, held=source.held())) == len(sfm.images)
    blind = SimpleNamespace(**{**vars(query), "photo": None})
    with pytest.raises(Exception, match="no photo and no stored features"):
        u.QueryFeatureSource.extracting(sfm).features(blind)


def test_an_extraction_unlike_the_database_says_so():
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, 300, 1000, 660)
    stats = u.StoreStats(keypoints=4800, scale_low=1.2)
    few = u.QueryFeatures(
        np.zeros((80, 2)), np.zeros((80, 128), np.uint8), 1000, 660, 0.1, np.full(80, 9.0)
    )
    note = u.disagreement(few, camera, stats, 8192)
    assert "80 keypoints against the database's 4,800" in note and "smallest scales" in note
    alike = u.QueryFeatures(
        np.zeros((4000, 2)), np.zeros((4000, 128), np.uint8), 1000, 660, 0.1, np.full(4000, 1.5)
    )
    assert u.disagreement(alike, camera, stats, 8192) is None
    assert u.disagreement(alike, camera, None, 8192) is None


def _result(**kw) -> u.QueryResult:
    """A localised query, with `kw` overriding its counts and errors."""
    values = dict(
        image_id=1, name="a.jpg", points=900, keypoints=1800, matches=300, inliers=250,
        rotation_deg=0.1, translation=0.001, seconds=0.01, features="database",
    )  # fmt: skip
    return u.QueryResult(**{**values, **kw})


def test_every_failed_query_says_why():
    def utility(results):
        return u.Utility(10, 20, True, None, None, 1.0, u.thresholds(1.0, None), results, 0.0)

    cases = {
        "keypoints": _result(keypoints=8, matches=3, inliers=0, rotation_deg=None),
        "matches": _result(matches=3, inliers=0, rotation_deg=None),
        "inliers": _result(matches=40, inliers=7, rotation_deg=None),
        "pose": _result(inliers=45, rotation_deg=27.3, translation=0.4),
        "features": u.QueryResult(1, "b.jpg", 0, 0, 0, 0, None, None, 0.0, "none", None, "bad"),
    }
    for kind, result in cases.items():
        ((found, why),) = utility((result,)).failures
        assert found == kind, why
    assert "too few matches (3 of 1,800 keypoints)" in utility((cases["matches"],)).failures[0][1]
    pose_why = utility((cases["pose"],)).failures[0][1]
    assert "despite 45 inliers" in pose_why and "27°" in pose_why and "40.0% of extent" in pose_why
    mostly = utility((cases["matches"], cases["matches"], _result()))
    assert mostly.failure_note.startswith("2 of 3 queries: too few matches (median 3 matches")
    doc = mostly.to_dict()
    json.dumps(doc, allow_nan=False)
    assert doc["failures"] == {"matches": 2} and doc["failure_reason"] == "too few matches"
    assert doc["per_query"][0]["failure"]["kind"] == "matches"
    assert doc["per_query"][2]["failure"] is None
    split = utility((cases["matches"], cases["inliers"], _result(), _result()))
    assert split.failure_note is None and split.to_dict()["failures"] == {
        "inliers": 1,
        "matches": 1,
    }
    # The compare table's recall cell and footnote say it.
    record = {"label": "keep 20%", "utility": doc}
    assert _recall_cell(record) == "33% (too few matches)"
    ui = Ui(quiet=False, as_json=False)
    ui.human = Console(file=io.StringIO(), width=200)
    _print_recall_notes(ui, {"variants": [record]})
    _print_recall_notes(ui, {"variants": [{"label": "split", "utility": split.to_dict()}]})
    text = ui.human.file.getvalue()
    assert "query features 3 database" in text
    assert "recall, keep 20%: 2 of 3 queries: too few matches (median 3 matches of 1,800" in text
    assert "recall, split: 2 of 4 queries failed (too few inliers: 1, too few matches: 1)" in text
    assert "a.jpg: too few inliers (7 of 40 matches, 12 needed)" in text


def test_the_check_is_cheap(base):
    """It reads keypoint rows only: a map's worth of checks costs no descriptor read."""
    sfm = _load(base)
    store = sfm.keypoints.store
    calls = []
    spy = SimpleNamespace(
        keypoint_counts=store.keypoint_counts,
        keypoints=lambda ids: calls.append(len(ids)) or store.keypoints(ids),
    )
    usable = {i: im for i, im in sfm.images.items()}
    checks = c.check_store(spy, usable, store.image_ids())  # no descriptor method to call
    assert len(checks) == len(sfm.images) and sum(calls) == len(sfm.images)
    assert affine_frames(store.keypoints({1})[1]).shape[1:] == (2, 2)


def test_an_image_in_another_order_lends_no_point_its_descriptors(base, tmp_path):
    seen = []

    def first_only(kp, desc):
        seen.append(len(seen))
        return _shuffled(kp, desc) if len(seen) == 1 else (kp, desc)

    _edit_keypoints(base / "database.db", tmp_path / "one.db", first_only)
    sfm = _load(base, tmp_path / "one.db")
    refused = {i for i, k in sfm.keypoint_checks.items() if not k.usable}
    assert len(refused) == 1
    # The true descriptor of every observation, from the intact database, by image name.
    conn = sqlite3.connect(base / "database.db")
    ids = dict(conn.execute("SELECT name, image_id FROM images").fetchall())
    rows = dict(conn.execute("SELECT image_id, data FROM descriptors").fetchall())
    true = {n: np.frombuffer(rows[i], np.uint8).reshape(-1, 128) for n, i in ids.items()}
    starts, ends = sfm.track_offsets[:-1], sfm.track_offsets[1:]
    for point in range(sfm.num_points):
        elements = range(starts[point], ends[point])
        others = [e for e in elements if sfm.track_image_ids[e] not in refused]
        if not others:
            continue
        # Its descriptor is an observation's own, and not the misordered image's row.
        assert any(
            (
                true[sfm.images[sfm.track_image_ids[e]].name][sfm.track_point2D_idxs[e]]
                == sfm.descriptors[point]
            ).all()
            for e in others
        )
