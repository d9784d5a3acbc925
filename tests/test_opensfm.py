"""OpenSfM / Mapillary projects: each camera model projects where OpenSfM's own formulas put
points, HAHOG descriptors become COLMAP's, a synthetic project is the map of its COLMAP twin,
`strip` writes OpenSfM back, hostile files are one line and exit 2, and the bathtub project
(../shared, skipped when absent) works through info, scan, compare and strip."""

from __future__ import annotations

import json
import re
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import make_map, run_cli, tree_hash

from sfmaudit.errors import InputError
from sfmaudit.features import open_store
from sfmaudit.keypoints import affine_frames
from sfmaudit.opensfm import (
    CROP_YAWS,
    OpenSfmFeatures,
    colmap_camera,
    colmap_descriptors,
    crop_camera,
    crop_name,
    descriptor_kind,
    panorama_bearings,
)
from sfmaudit.readers import READERS
from sfmaudit.sfmmap import choose_track_elements, load_map
from sfmaudit.source import open_source

BATHTUB = Path(__file__).resolve().parents[2] / "shared" / "data" / "opensfm" / "bathtub"
W, H = 640, 480
S = max(W, H)
_UBC = [0, 7, 6, 5, 4, 3, 2, 1]


# ---------------------------------------------------------------- OpenSfM's formulas
# From OpenSfM's doc/source/geometry.rst ("Camera Models"): camera coordinates (x, y, z) to
# normalised image coordinates (u, v); pixels are u * max(w, h) + (w - 1) / 2 in OpenCV's
# convention, so + w / 2 in COLMAP's. Two corrections to the page, from OpenSfM's code
# (camera_distortions_functions.h, io.py): brown's tangential terms use x^2 and y^2 (the page
# prints "2x"), and fisheye_opencv has k1..k4 and no tangential terms.


def _perspective(X, c):
    xn, yn = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
    r2 = xn**2 + yn**2
    d = 1 + c["k1"] * r2 + c["k2"] * r2**2
    return c["focal"] * d * xn, c["focal"] * d * yn


def _radial(X, c, k2=True):
    xn, yn = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
    r2 = xn**2 + yn**2
    d = 1 + c["k1"] * r2 + (c["k2"] * r2**2 if k2 else 0)
    return c["focal_x"] * d * xn + c["c_x"], c["focal_y"] * d * yn + c["c_y"]


def _brown(X, c):
    xn, yn = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
    r2 = xn**2 + yn**2
    dr = 1 + c["k1"] * r2 + c["k2"] * r2**2 + c["k3"] * r2**3
    dtx = 2 * c["p1"] * xn * yn + c["p2"] * (r2 + 2 * xn**2)
    dty = 2 * c["p2"] * xn * yn + c["p1"] * (r2 + 2 * yn**2)
    return c["focal_x"] * (dr * xn + dtx) + c["c_x"], c["focal_y"] * (dr * yn + dty) + c["c_y"]


def _theta(X):
    r = np.hypot(X[:, 0], X[:, 1])
    return np.arctan(r / X[:, 2]), r


def _fisheye(X, c):
    th, r = _theta(X)
    d = 1 + c["k1"] * th**2 + c["k2"] * th**4
    return c["focal"] * d * th * X[:, 0] / r, c["focal"] * d * th * X[:, 1] / r


def _fisheye_opencv(X, c):
    th, r = _theta(X)
    d = 1 + c["k1"] * th**2 + c["k2"] * th**4 + c["k3"] * th**6 + c["k4"] * th**8
    u = c["focal_x"] * d * th * X[:, 0] / r + c["c_x"]
    return u, c["focal_y"] * d * th * X[:, 1] / r + c["c_y"]


def _dual(X, c):
    """Dual: l * perspective + (1 - l) * fisheye, then the radial term of the blend."""
    th, r = _theta(X)
    l = c["transition"]  # noqa: E741
    xb = l * X[:, 0] / X[:, 2] + (1 - l) * th * X[:, 0] / r
    yb = l * X[:, 1] / X[:, 2] + (1 - l) * th * X[:, 1] / r
    r2 = xb**2 + yb**2
    d = 1 + c["k1"] * r2 + c["k2"] * r2**2
    return c["focal"] * d * xb, c["focal"] * d * yb


def _spherical(X):
    lon = np.arctan2(X[:, 0], X[:, 2])
    lat = np.arctan2(-X[:, 1], np.hypot(X[:, 0], X[:, 2]))
    return lon / (2 * np.pi), -lat / (2 * np.pi)


BASE = {"width": W, "height": H}
CAMERAS = {
    "perspective": ({"focal": 0.9, "k1": -0.08, "k2": 0.01}, _perspective),
    "simple_radial": (
        {"focal_x": 0.9, "focal_y": 0.88, "c_x": 0.01, "c_y": -0.02, "k1": -0.05},
        lambda X, c: _radial(X, c, k2=False),
    ),
    "radial": (
        {"focal_x": 0.9, "focal_y": 0.91, "c_x": -0.01, "c_y": 0.02, "k1": -0.05, "k2": 0.01},
        _radial,
    ),
    "brown": (
        {
            "focal_x": 0.85,
            "focal_y": 0.86,
            "c_x": 0.012,
            "c_y": -0.007,
            "k1": -0.1,
            "k2": 0.02,
            "k3": -0.003,
            "p1": 0.002,
            "p2": -0.0015,
        },
        _brown,
    ),
    "fisheye": ({"focal": 0.4, "k1": -0.02, "k2": 0.003}, _fisheye),
    "fisheye_opencv": (
        {
            "focal_x": 0.4,
            "focal_y": 0.41,
            "c_x": 0.01,
            "c_y": 0.0,
            "k1": -0.02,
            "k2": 0.003,
            "k3": -0.0004,
            "k4": 0.00005,
        },
        _fisheye_opencv,
    ),
    "dual_perspective_end": ({"focal": 0.9, "k1": -0.08, "k2": 0.01, "transition": 1.0}, _dual),
    "dual_fisheye_end": ({"focal": 0.4, "k1": -0.02, "k2": 0.003, "transition": 0.0}, _dual),
}


def _front_points(n=200, seed=0, spread=0.6):
    """Points in front of a camera, inside a wide field of view."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-spread, spread, (n, 3))
    X[:, 2] = rng.uniform(0.8, 4.0, n)
    X[:, :2] *= X[:, 2:]
    return X


@pytest.mark.parametrize("name", list(CAMERAS))
def test_each_camera_model_projects_where_opensfm_puts_points(name):
    params, formula = CAMERAS[name]
    kind = "dual" if name.startswith("dual") else name
    cam = {"projection_type": kind, **BASE, **params}
    camera = colmap_camera("c", cam, 1, Path("reconstruction.json"))
    assert isinstance(camera, pycolmap.Camera), camera
    X = _front_points()
    u, v = formula(X, params)
    want = np.column_stack([u * S + W / 2, v * S + H / 2])
    got = np.asarray(camera.img_from_cam(X))
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_a_dual_blend_and_fisheye62_say_why_they_are_not_mapped():
    dual = {"projection_type": "dual", **BASE, "focal": 0.5, "transition": 0.5}
    assert "dual projection (transition 0.5)" in colmap_camera("d", dual, 1, Path("r"))
    f62 = {"projection_type": "fisheye62", **BASE, "focal_x": 0.5, "focal_y": 0.5}
    assert "no exact COLMAP model" in colmap_camera("f", f62, 1, Path("r"))


def test_spherical_bearings_and_crops_follow_the_equirectangular_formula():
    X = np.random.default_rng(1).normal(size=(300, 3))
    uv = np.column_stack(_spherical(X))
    rays = X / np.linalg.norm(X, axis=1, keepdims=True)
    np.testing.assert_allclose(panorama_bearings(uv), rays, atol=1e-9)
    crop = crop_camera({"width": 2048, "height": 1024}, 7)
    assert (crop.width, crop.height, crop.model.name) == (512, 512, "PINHOLE")
    # The 90° crop straight ahead sees exactly the rays within 45° of z, as a pinhole.
    ahead = rays[(rays[:, 2] > 0) & (np.abs(rays[:, :2] / rays[:, 2:]).max(1) < 1)]
    px = np.asarray(crop.img_from_cam(ahead))
    np.testing.assert_allclose(px, ahead[:, :2] / ahead[:, 2:] * 256 + 256, atol=1e-6)
    assert ((px >= 0) & (px < 512)).all()


# ---------------------------------------------------------------- descriptors


def _sift_histograms(n, seed=0):
    """SIFT-like histograms as VLFeat makes them: unit L2, clipped at 0.2, renormalised."""
    x = np.random.default_rng(seed).gamma(0.6, 1.0, (n, 128))
    for _ in range(2):
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        x = np.minimum(x, 0.2)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _hahog(x):
    """OpenSfM's HAHOG uint8 with feature_root: round(362 sqrt(x)), VLFeat's bin order."""
    return np.clip(np.round(362 * np.sqrt(x)), 0, 255).astype(np.uint8)


def _colmap_u8(x):
    """COLMAP's uint8 of the same histogram: round(512 RootSIFT), UBC bin order."""
    u8 = np.clip(np.round(512 * np.sqrt(x / x.sum(1, keepdims=True))), 0, 255).astype(np.uint8)
    out = np.empty_like(u8)
    out.reshape(-1, 16, 8)[:, :, _UBC] = u8.reshape(-1, 16, 8)
    return out


def test_hahog_descriptors_become_colmap_rootsift_in_ubc_order():
    x = _sift_histograms(500)
    hahog = _hahog(x)
    assert descriptor_kind(hahog) == "root362"
    got = colmap_descriptors(hahog, "root362").astype(int)
    assert np.abs(got - _colmap_u8(x)).max() <= 2  # HAHOG's 362 steps against COLMAP's 512
    plain = np.clip(np.round(512 * x), 0, 255).astype(np.uint8)  # feature_root: no
    assert descriptor_kind(plain) == "plain512"
    off = np.abs(colmap_descriptors(plain, "plain512").astype(int) - _colmap_u8(x))
    assert off.mean() < 0.5 and off.max() <= 8  # the root of a 512-step value: coarse near 0
    assert descriptor_kind(np.zeros((4, 64), np.uint8)) is None  # AKAZE / ORB sizes: not SIFT
    assert descriptor_kind(-np.ones((4, 128), np.float32)) is None


# ---------------------------------------------------------------- a synthetic project


def write_opensfm(project: Path, out: Path, *, photos: bool = True) -> Path:
    """The COLMAP project `project` (conftest.make_map) as an OpenSfM project: cameras as
    perspective, poses as axis-angles, tracks.csv v1 and HAHOG-style features files."""
    rec = pycolmap.Reconstruction(str(project / "sparse" / "0"))
    cameras, shots, points = {}, {}, {}
    for camera_id, cam in rec.cameras.items():
        f, cx, cy, k = cam.params
        assert (cx, cy) == (cam.width / 2, cam.height / 2)
        size = max(cam.width, cam.height)
        cameras[f"cam{camera_id}"] = {
            "projection_type": "perspective",
            "width": cam.width,
            "height": cam.height,
            "focal": f / size,
            "k1": k,
            "k2": 0.0,
        }
    rng = np.random.default_rng(0)
    out.mkdir(parents=True)
    (out / "features").mkdir()
    lines = ["OPENSFM_TRACKS_VERSION_v1"]
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        size = max(cam.width, cam.height)
        pose = image.cam_from_world().matrix()
        shots[image.name] = {
            "rotation": cv2.Rodrigues(pose[:, :3])[0].ravel().tolist(),
            "translation": pose[:, 3].tolist(),
            "camera": f"cam{image.camera_id}",
        }
        xy = np.array([p.xy for p in image.points2D])
        norm = (xy - [cam.width / 2, cam.height / 2]) / size
        n = len(norm)
        pts = np.column_stack([norm, rng.uniform(2, 6, n) / size, rng.uniform(-180, 180, n)])
        colours = rng.integers(0, 256, (n, 3)).astype(np.uint8)
        np.savez_compressed(
            out / "features" / f"{image.name}.features.npz",
            points=pts.astype(np.float32),
            descriptors=_hahog(_sift_histograms(n, seed=image.image_id)),
            colors=colours,
            segmentations=[],
            instances=[],
            segmentation_labels=[],
            OPENSFM_FEATURES_VERSION=3,
        )
        for k, p in enumerate(image.points2D):
            if p.has_point3D():
                x, y, s = pts[k, 0], pts[k, 1], pts[k, 2]
                r, g, b = colours[k]
                lines.append(f"{image.name}\t{p.point3D_id}\t{k}\t{x}\t{y}\t{s}\t{r}\t{g}\t{b}")
    for point_id, point in rec.points3D.items():
        points[str(point_id)] = {"color": point.color.tolist(), "coordinates": point.xyz.tolist()}
    doc = [{"cameras": cameras, "shots": shots, "points": points}]
    (out / "reconstruction.json").write_text(json.dumps(doc))
    (out / "tracks.csv").write_text("\n".join(lines) + "\n")
    if photos:
        shutil.copytree(project / "images", out / "images")
    return out


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    """A COLMAP project with photos and the same map as an OpenSfM project."""
    root = tmp_path_factory.mktemp("twin")
    project = make_map(root / "colmap", num_points=300, photos=True)
    return project, write_opensfm(project, root / "opensfm")


def _load(spec, **kwargs):
    with open_source(spec, progress=False) as source:
        return source, load_map(source, **kwargs)


def test_a_synthetic_project_is_the_map_of_its_colmap_twin(twin):
    project, folder = twin
    source, sfm = _load(folder)
    assert (source.reader, source.model_format) == ("opensfm", "json")
    assert source.features == (folder / "features").absolute()
    _, ref = _load(project)
    assert sfm.attributes == ("z", "D", "C") and sfm.keypoints is not None
    keys = json.loads((folder / "reconstruction.json").read_text())[0]["points"]
    at = {int(p): i for i, p in enumerate(ref.point3D_ids.tolist())}
    order = np.array([at[int(k)] for k in keys])  # OpenSfM's points, in its file's order
    np.testing.assert_allclose(sfm.xyz, ref.xyz[order])
    np.testing.assert_array_equal(sfm.rgb, ref.rgb[order])
    np.testing.assert_array_equal(sfm.track_lengths, ref.track_lengths[order])
    by_name = {im.name: im for im in ref.images.values()}
    for image in sfm.images.values():
        want = by_name[image.name]
        np.testing.assert_allclose(image.cam_from_world, want.cam_from_world, atol=1e-9)
        cam, ref_cam = sfm.cameras[image.camera_id], ref.cameras[want.camera_id]
        X = sfm.xyz @ image.cam_from_world[:, :3].T + image.cam_from_world[:, 3]
        X = X[X[:, 2] > 0.1]
        np.testing.assert_allclose(cam.img_from_cam(X), ref_cam.img_from_cam(X), atol=1e-6)
    assert sfm.mean_reprojection_error < 1e-3  # the observations are the model's points2D
    # One descriptor per point: the store's converted row of its seeded track element.
    store = OpenSfmFeatures(source.features)
    chosen = choose_track_elements(sfm.track_offsets, 0)
    ids = store.image_ids()
    db_ids = np.array([ids[sfm.images[i].name] for i in sfm.track_image_ids[chosen].tolist()])
    expect = store.element_descriptors(db_ids, sfm.track_point2D_idxs[chosen])
    np.testing.assert_array_equal(sfm.descriptors, expect)


def test_hahog_keypoints_are_colmap_pixels_with_the_descriptor_frame(twin):
    _, folder = twin
    source, sfm = _load(folder)
    image_id = next(iter(sfm.images))
    image = sfm.images[image_id]
    found = sfm.keypoints.read(sfm, image_id)
    raw = np.load(folder / "features" / f"{image.name}.features.npz")["points"]
    xy = raw[:, :2] * 320 + [320 / 2, 240 / 2]  # make_map's cameras are 320 x 240
    np.testing.assert_allclose(found.xy, xy, atol=1e-3)
    frames = affine_frames(np.column_stack([xy, raw[:, 2] * 320, np.deg2rad(raw[:, 3] + 90)]))
    np.testing.assert_allclose(found.frames, frames, atol=1e-3)


def test_info_scan_and_strip_work_on_a_synthetic_project(twin, tmp_path):
    _, folder = twin
    before = tree_hash(folder)
    info = json.loads(run_cli("info", str(folder), "--json").out)
    assert info["format"] == "OpenSfM reconstruction.json"
    assert info["reconstructions"][0] | {"projections": None} == {
        "index": 0,
        "shots": 6,
        "points": 300,
        "projections": None,
        "loaded": True,
    }
    assert info["tracks"]["version"] == 1 and info["features"]["keypoint_shapes"]
    assert info["attributes"]["photos"] == 6
    scan = run_cli("scan", str(folder), "-o", str(tmp_path / "r"), "--size", "64", "-j", "1")
    assert scan.code in (0, 1), scan.out + scan.err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["map"]["format"] == "OpenSfM reconstruction.json"
    assert all(c["scored"] for c in summary["cameras"])
    out = tmp_path / "release"
    assert run_cli("strip", str(folder), str(out), "--strip", "color", "--keep", "0.5").code == 0
    assert tree_hash(folder) == before  # the input is never written
    _, back = _load(out)
    assert back.num_points == 150 and back.rgb is None and back.descriptors is not None


def test_strip_writes_the_opensfm_release_without_what_was_stripped(twin, tmp_path):
    _, folder = twin
    _, sfm = _load(folder)
    out = tmp_path / "keypoints"
    assert run_cli("strip", str(folder), str(out), "--strip", "keypoints").code == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "features",
        "reconstruction.json",
        "tracks.csv",
    ]
    _, back = _load(out)
    assert back.keypoints is None and back.descriptors is not None  # positions only
    np.testing.assert_array_equal(back.descriptors, sfm.descriptors)  # localisation still works
    name = next(iter(sfm.images.values())).name
    kept = np.load(out / "features" / f"{name}.features.npz")
    assert not kept["points"][:, 2:].any()
    image_id = next(i for i, im in sfm.images.items() if im.name == name)
    observed = set(sfm.track_point2D_idxs[sfm.track_image_ids == image_id].tolist())
    assert set(np.flatnonzero(kept["descriptors"].any(1)).tolist()) == observed
    lines = (out / "tracks.csv").read_text().splitlines()
    assert lines[0] == "OPENSFM_TRACKS_VERSION_v1" and all(
        ln.split("\t")[5] == "0" for ln in lines[1:]
    )
    sift = tmp_path / "sift"
    assert run_cli("strip", str(folder), str(sift), "--strip", "sift,color").code == 0
    assert "descriptors" not in np.load(sift / "features" / f"{name}.features.npz").files
    assert all(
        ln.split("\t")[6:] == ["0", "0", "0"]
        for ln in (sift / "tracks.csv").read_text().splitlines()[1:]
    )
    _, bare = _load(sift)
    assert bare.attributes == ("z",)
    doc = json.loads((sift / "reconstruction.json").read_text())
    assert {tuple(p["color"]) for p in doc[0]["points"].values()} == {(0, 0, 0)}


def test_a_zipped_reconstruction_json_is_a_map_without_observations(twin, tmp_path):
    _, folder = twin
    archive = tmp_path / "mapillary.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.write(folder / "reconstruction.json", "cluster_1/reconstruction.json")
    info = json.loads(run_cli("info", str(archive), "--json").out)
    assert info["format"] == "OpenSfM reconstruction.json" and info["points3D"] == 300
    assert not info["attributes"]["descriptors"] and info["observations"] == 0
    assert any("no tracks.csv" in n for n in info["notes"])


def test_every_reconstruction_is_listed_and_one_is_chosen(twin, tmp_path):
    _, folder = twin
    doc = json.loads((folder / "reconstruction.json").read_text())
    small = {
        "cameras": doc[0]["cameras"],
        "shots": dict(list(doc[0]["shots"].items())[:2]),
        "points": dict(list(doc[0]["points"].items())[:10]),
    }
    two = tmp_path / "two"
    shutil.copytree(folder, two)
    (two / "reconstruction.json").write_text(json.dumps([small, doc[0]]))  # largest second
    info = json.loads(run_cli("info", str(two), "--json").out)
    assert [(r["shots"], r["points"], r["loaded"]) for r in info["reconstructions"]] == [
        (6, 300, True),
        (2, 10, False),
    ]
    with open_source(two, progress=False) as source:
        other = load_map(replace(source, reconstruction=1))
        assert other.num_points == 10 and len(other.images) == 2
        with pytest.raises(InputError, match="has 2 reconstructions, no reconstruction 2"):
            load_map(replace(source, reconstruction=2))
    chosen = json.loads(run_cli("info", str(two), "--json", "--reconstruction", "1").out)
    assert chosen["points3D"] == 10
    run = run_cli("scan", str(two), "-o", str(tmp_path / "r"), "--reconstruction", "2", "-q")
    assert run.code == 2 and "no reconstruction 2" in run.err


def test_a_spherical_shot_is_attacked_through_named_perspective_crops(twin, tmp_path):
    _, folder = twin
    pano = tmp_path / "pano"
    shutil.copytree(folder, pano)
    doc = json.loads((pano / "reconstruction.json").read_text())
    rec = doc[0]
    rec["cameras"]["pano"] = {"projection_type": "spherical", "width": 2048, "height": 1024}
    shot = sorted(rec["shots"])[0]
    rec["shots"][shot]["camera"] = "pano"
    R, _ = cv2.Rodrigues(np.array(rec["shots"][shot]["rotation"]))
    t = np.array(rec["shots"][shot]["translation"])
    # Its observations become the panorama's: where the spherical formula puts each point.
    by_key = {k: np.array(p["coordinates"]) for k, p in rec["points"].items()}
    lines = (pano / "tracks.csv").read_text().splitlines()
    out, rows = [lines[0]], {}
    for line in lines[1:]:
        parts = line.split("\t")
        if parts[0] == shot:
            u, v = _spherical((R @ by_key[parts[1]] + t)[None])
            parts[3], parts[4] = str(u[0]), str(v[0])
            rows[int(parts[2])] = (u[0], v[0])
        out.append("\t".join(parts))
    (pano / "tracks.csv").write_text("\n".join(out) + "\n")
    npz = pano / "features" / f"{shot}.features.npz"
    arrays = dict(np.load(npz))
    for k, (u, v) in rows.items():
        arrays["points"][k, :2] = (u, v)
    np.savez_compressed(npz, **arrays)
    (pano / "reconstruction.json").write_text(json.dumps(doc))
    _, sfm = _load(pano)
    crops = {im.name: im for im in sfm.images.values() if im.name.startswith(f"{shot}#")}
    assert sorted(crops) == [crop_name(shot, yaw) for yaw in CROP_YAWS]
    assert any("spherical shots attacked through 4 perspective crops" in n for n in sfm.notes)
    seen = 0
    for image in crops.values():
        mine = sfm.element_point[sfm.track_image_ids == image.image_id]
        X = sfm.xyz[mine] @ image.cam_from_world[:, :3].T + image.cam_from_world[:, 3]
        assert (X[:, 2] > 0).all()  # a crop observes only points in front of it
        seen += len(mine)
        assert sfm.photo_path(image) is None  # reconstructed, not scored
    assert seen == len(rows)  # every observation lands in exactly one crop
    assert sfm.mean_reprojection_error < 1e-3
    assert sfm.keypoints.read(sfm, next(iter(crops.values())).image_id) is None


# ---------------------------------------------------------------- hostile files


def _shot0(doc):
    return doc[0]["shots"][sorted(doc[0]["shots"])[0]]


HOSTILE = {
    "truncated": (lambda text: text[: len(text) // 2], "not valid JSON"),
    "not a list": (lambda text: json.dumps({"shots": {}}), "not a list of reconstructions"),
    "empty": (lambda text: "[]", "holds no reconstruction"),
    "NaN pose": (lambda text: text.replace('"rotation": [', '"rotation": [NaN, ', 1), "NaN"),
    "infinite translation": (
        lambda text: re.sub(r'("translation": \[\s*)[-0-9.e]+', r"\g<1>1e999", text, count=1),
        "translation[0] is not finite",
    ),
}


def _edited(key):
    """Edits of the parsed file: (edit, message)."""

    def shots_list(doc):
        doc[0]["shots"] = list(doc[0]["shots"])

    def rotation_text(doc):
        _shot0(doc)["rotation"] = "0 0 0"

    def absurd_width(doc):
        next(iter(doc[0]["cameras"].values()))["width"] = 10**12

    def unknown_projection(doc):
        next(iter(doc[0]["cameras"].values()))["projection_type"] = "mystery"

    def missing_camera(doc):
        _shot0(doc)["camera"] = "nobody"

    def short_point(doc):
        next(iter(doc[0]["points"].values()))["coordinates"] = [1, 2]

    def no_focal(doc):
        next(iter(doc[0]["cameras"].values())).pop("focal")

    return {
        "shots as a list": (shots_list, "shots is list, not an object"),
        "rotation as text": (rotation_text, "rotation must be a list of 3 numbers"),
        "absurd width": (absurd_width, "has width 1000000000000"),
        "unknown projection": (unknown_projection, "projection_type 'mystery'"),
        "missing camera": (missing_camera, "refers to camera 'nobody'"),
        "short point": (short_point, "coordinates must be a list of 3 numbers"),
        "no focal": (no_focal, "has no focal"),
    }[key]


def _exit_2(folder: Path, message: str, file: str = "reconstruction.json") -> None:
    result = run_cli("info", str(folder))
    assert result.code == 2, result.out + result.err
    lines = result.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.out + result.err, result.out + result.err
    assert lines[0].startswith("sfmaudit: error: ") and file in lines[0] and message in lines[0]


@pytest.mark.parametrize("case", list(HOSTILE))
def test_a_hostile_reconstruction_text_is_one_line_and_exit_2(twin, tmp_path, case):
    _, folder = twin
    edit, message = HOSTILE[case]
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad, ignore=shutil.ignore_patterns("images"))
    path = bad / "reconstruction.json"
    path.write_text(edit(json.dumps(json.loads(path.read_text()), indent=1)))
    _exit_2(bad, message)


@pytest.mark.parametrize(
    "case",
    [
        "shots as a list",
        "rotation as text",
        "absurd width",
        "unknown projection",
        "missing camera",
        "short point",
        "no focal",
    ],
)
def test_a_hostile_reconstruction_is_one_line_and_exit_2(twin, tmp_path, case):
    _, folder = twin
    edit, message = _edited(case)
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad, ignore=shutil.ignore_patterns("images"))
    doc = json.loads((bad / "reconstruction.json").read_text())
    edit(doc)
    (bad / "reconstruction.json").write_text(json.dumps(doc))
    _exit_2(bad, message)


def test_hostile_tracks_and_features_are_one_line_and_exit_2(twin, tmp_path):
    _, folder = twin
    bad = tmp_path / "tracks"
    shutil.copytree(folder, bad, ignore=shutil.ignore_patterns("images"))
    lines = (bad / "tracks.csv").read_text().splitlines()
    (bad / "tracks.csv").write_text("OPENSFM_TRACKS_VERSION_v102\n")
    _exit_2(bad, "only the text versions v0 to v2 are read", "tracks.csv")
    parts = lines[1].split("\t")
    (bad / "tracks.csv").write_text("\n".join([lines[0], "\t".join(parts[:5])]) + "\n")
    _exit_2(bad, "line 2 has 5 fields, v1 has 9", "tracks.csv")
    parts[2] = str(10**9)
    (bad / "tracks.csv").write_text("\n".join([lines[0], "\t".join(parts)]) + "\n")
    _exit_2(bad, f"feature {10**9}", "tracks.csv")
    (bad / "tracks.csv").write_text("\n".join(lines) + "\n")
    npz = next((bad / "features").glob("*.npz"))
    npz.write_bytes(npz.read_bytes()[:100])
    _exit_2(bad, "not a readable .npz", npz.name)
    # A header claiming a billion rows is refused before anything is read.
    header = np.lib.format.header_data_from_array_1_0(np.zeros((2, 4), np.float32))
    header["shape"] = (10**9, 4)
    with zipfile.ZipFile(npz, "w") as zf, zf.open("points.npy", "w") as f:
        np.lib.format.write_array_header_1_0(f, header)
    _exit_2(bad, "points has shape (1000000000, 4)", npz.name)


def test_the_opensfm_reader_is_registered_after_colmap():
    assert list(READERS) == ["colmap", "opensfm"]


# ---------------------------------------------------------------- the bathtub project


needs_bathtub = pytest.mark.skipif(not BATHTUB.is_dir(), reason="../shared bathtub absent")


@pytest.fixture(scope="module")
def bathtub(tmp_path_factory) -> Path:
    """A small copy of the bathtub project: its first 6 shots (by name), their points,
    tracks, features and photos."""
    out = tmp_path_factory.mktemp("bathtub") / "bathtub"
    (out / "features").mkdir(parents=True)
    (out / "images").mkdir()
    doc = json.loads((BATHTUB / "reconstruction.json").read_text())
    rec = doc[0]
    shots = sorted(n for n in rec["shots"] if (BATHTUB / "images" / n).is_file())[:6]
    rec["shots"] = {n: rec["shots"][n] for n in shots}
    lines = (BATHTUB / "tracks.csv").read_text().splitlines()
    rows = [ln for ln in lines[1:] if ln.split("\t")[0] in rec["shots"]]
    seen: dict[str, int] = {}
    for ln in rows:
        key = ln.split("\t")[1]
        seen[key] = seen.get(key, 0) + 1
    rec["points"] = {k: p for k, p in rec["points"].items() if seen.get(k, 0) >= 2}
    (out / "reconstruction.json").write_text(json.dumps([rec]))
    (out / "tracks.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    shutil.copy(BATHTUB / "config.yaml", out / "config.yaml")
    for name in shots:
        shutil.copy(BATHTUB / "features" / f"{name}.features.npz", out / "features")
        shutil.copy(BATHTUB / "images" / name, out / "images")
    return out


@needs_bathtub
def test_info_scan_and_strip_work_on_the_bathtub_project(bathtub, tmp_path):
    before = tree_hash(bathtub)
    info = json.loads(run_cli("info", str(bathtub), "--json").out)
    assert info["registered_images"] == 6 and info["camera_models"] == {"RADIAL 2880x2160": 1}
    assert info["attributes"] == {
        "color": True,
        "descriptors": True,
        "keypoint_shapes": True,
        "photos": 6,
    }
    assert info["features"]["descriptor_form"] == "root362"
    assert info["mean_reprojection_error"] < 5  # pixels at 2880 x 2160
    # The 1024 px photos are scaled to the 2880 x 2160 cameras.
    scan = run_cli(
        "scan", str(bathtub), "-o", str(tmp_path / "r"), "--size", "64", "--max-cameras", "2",
        "-j", "1",
    )  # fmt: skip
    assert scan.code in (0, 1), scan.out + scan.err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert [c["scored"] for c in summary["cameras"]] == [True, True]
    assert {c["setting"] for c in summary["cameras"]} <= {"paper", "release"}
    out = tmp_path / "release"
    assert run_cli("strip", str(bathtub), str(out), "--strip", "keypoints").code == 0
    assert tree_hash(bathtub) == before
    shipped = json.loads(run_cli("info", str(out), "--json").out)
    assert not shipped["attributes"]["keypoint_shapes"] and shipped["attributes"]["descriptors"]


@needs_bathtub
def test_compare_localises_bathtub_photos_against_converted_hahog(bathtub, tmp_path):
    result = run_cli(
        "compare", str(bathtub), "-o", str(tmp_path / "c"), "--size", "64", "--max-cameras",
        "3", "-j", "1", "--strip", "sift",
    )  # fmt: skip
    assert result.code in (0, 1), result.out + result.err
    summary = json.loads((tmp_path / "c" / "summary.json").read_text())
    base, no_sift = summary["variants"][:2]
    assert base["utility"]["queries_localised"] >= 2  # COLMAP SIFT of a photo matches HAHOG
    assert no_sift["utility"]["queries_localised"] == 0


def _patch_correlation(decoded, true):
    """Mean per-patch correlation of decoded and true grey patches."""
    a, b = decoded.reshape(len(decoded), -1), true.reshape(len(true), -1)
    a, b = a - a.mean(1, keepdims=True), b - b.mean(1, keepdims=True)
    return float(np.nanmean((a * b).sum(1) / np.sqrt((a**2).sum(1) * (b**2).sum(1) + 1e-9)))


def decoder_reads_hahog(project: Path, shots: int = 6) -> dict[str, float]:
    """Correlation of the shipped decoder's patches with the photo's true patches, for the
    converted HAHOG features and for COLMAP's SIFT of the same photos (and shuffled pairs)."""
    from sfmaudit.patches import PatchDecoder, load_decoder_entry
    from sfmaudit.scores import read_bgr
    from sfmaudit.train.keypoints import extract, sample_patches, sift_extractor

    decoder = PatchDecoder(load_decoder_entry(Path(__file__).parents[1] / "models"))
    with open_source(project, progress=False) as source:
        sfm = load_map(source)
        store = open_store(source.features)
        ids = store.image_ids()
        found = {"hahog": [], "hahog shuffled": [], "colmap sift": [], "colmap shuffled": []}
        for image in sorted(sfm.images.values(), key=lambda im: im.name)[:shots]:
            path = sfm.photo_path(image)
            rgb = read_bgr(path)[:, :, ::-1]
            kp, desc = store.image_features(ids[image.name])
            scale = rgb.shape[1] / sfm.cameras[image.camera_id].width  # photo px per camera px
            big = kp[:, 2] * scale > 1.5  # keypoints the 1024 px photo resolves
            xy, frames = kp[big, :2] * scale, affine_frames(kp[big]) * scale
            true = sample_patches(np.ascontiguousarray(rgb), xy, frames).astype(np.float32)
            out = decoder(desc[big]).mean(-1)
            found["hahog"].append(_patch_correlation(out, true.mean(-1)))
            found["hahog shuffled"].append(_patch_correlation(out, true.mean(-1)[::-1]))
            skp, sdesc, photo = extract(path, sift_extractor(2048))
            strue = sample_patches(photo, skp[:, :2], affine_frames(skp)).astype(np.float32)
            sout = decoder(sdesc).mean(-1)
            found["colmap sift"].append(_patch_correlation(sout, strue.mean(-1)))
            found["colmap shuffled"].append(_patch_correlation(sout, strue.mean(-1)[::-1]))
    return {k: float(np.mean(v)) for k, v in found.items()}


@needs_bathtub
@pytest.mark.slow
def test_the_shipped_decoder_reads_converted_hahog_as_well_as_colmap_sift(bathtub):
    got = decoder_reads_hahog(bathtub)
    print({k: round(v, 3) for k, v in got.items()})
    hahog = got["hahog"] - got["hahog shuffled"]
    sift = got["colmap sift"] - got["colmap shuffled"]
    assert hahog > 0.25 and hahog > 0.6 * sift  # the claim behind opensfm.HAHOG_RELEASE
