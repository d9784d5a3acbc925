"""Generate the bundled example map ``examples/room/`` from scratch.

A small textured room with boxes, a ball and a column is ray cast in NumPy from known
poses, then reconstructed with real COLMAP SfM (pycolmap). Textures are scikit-image's
bundled sample photos only.

    python examples/make_example.py [--out examples/room] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sqlite3
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from skimage import data

from sfmaudit.train.raycast import (
    Box,
    Cylinder,
    Material,
    Primitive,
    Quad,
    Sphere,
    cast,
    flatten,
    look_at,
    texture_transforms,
)

WIDTH, HEIGHT, FOCAL = 640, 480, 500.0
NUM_VIEWS = 24
ARC_DEG, ARC_START_DEG = 180.0, -30.0  # a partial orbit: neighbours overlap more, tracks grow
SUPERSAMPLE = 2  # rays per pixel per axis; averages away texture aliasing
LENS_BLUR = 0.9  # px sigma; real optics are soft, and finer detail only bloats the JPEGs
JPEG_PARAMS = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_OPTIMIZE, 1]
# Descriptors dominate the database size, so keep fewer, stronger features. A second
# orientation per keypoint would duplicate bytes without adding 3D points.
SIFT = {
    "max_num_features": 1200,
    "max_num_orientations": 1,
    "first_octave": 0,
    "peak_threshold": 0.013,
}
THREADS = 2  # matching and mapping only: threaded extraction numbers images in finish order
LIGHT_POS = np.array([0.3, 2.8, -0.4])


# World frame: metres, +y up, floor at y=0. Room spans x in [-4, 4], z in [-3, 3].
SCENE: list[Quad | Box | Sphere | Cylinder] = [
    Quad((-4, 0, -3), (8, 0, 0), (0, 0, 6), Material("gravel", "brick", 1.1, 1.29)),  # floor
    Quad((-4, 3, -3), (8, 0, 0), (0, 0, 6), Material("camera", "gravel", 2.5, 1.83)),  # ceiling
    Quad((-4, 0, -3), (8, 0, 0), (0, 3, 0), Material("astronaut", "brick", 2.6, 1.71)),
    Quad((-4, 0, 3), (8, 0, 0), (0, 3, 0), Material("coffee", "gravel", 2.8, 1.59)),
    Quad((-4, 0, -3), (0, 0, 6), (0, 3, 0), Material("rocket", "grass", 2.7, 1.47)),
    Quad((4, 0, -3), (0, 0, 6), (0, 3, 0), Material("chelsea", "brick", 2.4, 1.77)),
    Box((-0.8, 0.4, -0.4), (0.8, 0.8, 0.8), 20, Material("coffee", "text", 1.3, 0.93)),
    Box((-0.7, 1.0, -0.35), (0.4, 0.4, 0.4), 55, Material("camera", "grass", 0.9, 0.81)),
    Box((0.75, 0.5, 0.35), (0.9, 1.0, 0.45), -30, Material("chelsea", "gravel", 1.2, 0.99)),
    Sphere((0.5, 0.4, -0.8), 0.4, Material("astronaut", "gravel", 1.0, 0.87, (1.0, 0.9, 0.8))),
    Cylinder((0.0, 0.0), 0.15, (0.0, 3.0), Material("rocket", "text", 0.8, 0.69)),
]


def load_textures(names: set[str]) -> dict[str, np.ndarray]:
    """Sample photos as contrast-stretched float RGB, lightly blurred against aliasing."""
    out = {}
    for name in sorted(names):
        img = np.asarray(getattr(data, name)(), np.float32)
        img = np.repeat(img[..., None], 3, 2) if img.ndim == 2 else img[..., :3]
        img = (img - img.min()) / (img.max() - img.min())
        out[name] = cv2.GaussianBlur(img, (0, 0), 0.6)
    return out


def render(
    prims: list[Primitive],
    xforms: np.ndarray,
    tex: dict[str, np.ndarray],
    cam_from_world: np.ndarray,
) -> np.ndarray:
    """Ray cast one supersampled view and return it as 8-bit RGB."""
    camera = (WIDTH, HEIGHT, FOCAL)
    return cast(prims, xforms, tex, cam_from_world, camera, LIGHT_POS, SUPERSAMPLE, LENS_BLUR)[0]


def camera_path(rng: np.random.Generator) -> list[np.ndarray]:
    """Elliptical arc around the objects with gentle height and aim wobble."""
    poses = []
    for k in range(NUM_VIEWS):
        th = np.radians(ARC_START_DEG + ARC_DEG * k / (NUM_VIEWS - 1)) + rng.uniform(-0.02, 0.02)
        eye = np.array([2.8 * np.cos(th), 1.45 + 0.2 * np.sin(2 * th), 2.1 * np.sin(th)])
        aim = np.array([0.3 * np.cos(2 * th), 0.6, 0.3 * np.sin(3 * th)])
        poses.append(look_at(eye, aim + rng.uniform(-0.1, 0.1, 3)))
    return poses


def run_sfm(out: Path, names: list[str], seed: int) -> pycolmap.Reconstruction:
    """Extract, match and map with COLMAP; return the largest reconstruction."""
    db = out / "database.db"
    reader = pycolmap.ImageReaderOptions(camera_model="SIMPLE_RADIAL")
    reader.camera_params = f"{FOCAL},{WIDTH / 2},{HEIGHT / 2},0"  # focal prior, as EXIF would
    extract = pycolmap.FeatureExtractionOptions(num_threads=1)
    for key, value in SIFT.items():
        setattr(extract.sift, key, value)
    pycolmap.extract_features(
        db,
        out / "images",
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extract,
        device=pycolmap.Device.cpu,
    )
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = seed
    pycolmap.match_exhaustive(
        db,
        pycolmap.FeatureMatchingOptions(num_threads=THREADS),
        verification_options=verify,
        device=pycolmap.Device.cpu,
    )
    opts = pycolmap.IncrementalPipelineOptions(num_threads=THREADS, random_seed=seed)
    # Every keypoint's descriptor is stored anyway; keeping verified two-view tracks turns
    # more of those bytes into 3D points (reprojection error stays well under 1 px).
    opts.triangulation.ignore_two_view_tracks = False
    with tempfile.TemporaryDirectory() as tmp:
        recs = pycolmap.incremental_mapping(db, out / "images", tmp, options=opts)
    if not recs:
        raise RuntimeError("COLMAP produced no reconstruction")
    return max(recs.values(), key=lambda r: r.num_reg_images())


def center_rmse(rec: pycolmap.Reconstruction, gt: dict[str, np.ndarray]) -> float:
    """Camera-centre RMSE (metres) after a least-squares similarity alignment to truth."""
    imgs = [im for im in rec.images.values() if im.name in gt]
    est = np.array([im.projection_center() for im in imgs])
    ref = np.array([-gt[im.name][:, :3].T @ gt[im.name][:, 3] for im in imgs])
    e0, r0 = est - est.mean(0), ref - ref.mean(0)
    u, s, vt = np.linalg.svd(r0.T @ e0)  # Umeyama: rotation taking est onto ref
    fix = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rot = u @ fix @ vt
    scale = (s * np.diag(fix)).sum() / (e0**2).sum()
    return float(np.sqrt(((scale * e0 @ rot.T - r0) ** 2).sum(1).mean()))


def write_gt(path: Path, names: list[str], poses: list[np.ndarray]) -> None:
    """Ground-truth intrinsics and cam_from_world poses the views were rendered with."""
    doc = {
        "world": "metres, +y up, floor at y=0; room x in [-4, 4], z in [-3, 3], height 3",
        "camera": {
            "model": "PINHOLE",
            "width": WIDTH,
            "height": HEIGHT,
            "params": [FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2],
        },
        "images": [
            {"name": n, "cam_from_world": np.round(p, 9).tolist()}
            for n, p in zip(names, poses, strict=True)
        ],
    }
    path.write_text(json.dumps(doc, indent=1) + "\n")


def dir_size(path: Path) -> int:
    """Total bytes of the files under a folder."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main() -> None:
    """Render the views, run SfM and write the example map."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "room")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    start = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    pycolmap.set_random_seed(args.seed)
    if args.out.exists():
        if any(args.out.iterdir()) and not (args.out / "images").is_dir():
            raise SystemExit(
                f"{args.out} is not empty and not an earlier example map; not deleting"
            )
        shutil.rmtree(args.out)  # a stale database would be appended to, not replaced
    (args.out / "images").mkdir(parents=True)

    prims = flatten(SCENE)
    xforms = texture_transforms(len(prims), rng)
    tex = load_textures({n for p in prims for n in (p.material.base, p.material.detail)})
    poses = camera_path(rng)
    names = [f"view_{k:03d}.jpg" for k in range(NUM_VIEWS)]
    for name, pose in zip(names, poses, strict=True):
        img = render(prims, xforms, tex, pose)
        cv2.imwrite(str(args.out / "images" / name), img[..., ::-1], JPEG_PARAMS)
    print(f"rendered {NUM_VIEWS} views in {time.perf_counter() - start:.0f} s")

    rec = run_sfm(args.out, names, args.seed)
    (args.out / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(args.out / "sparse" / "0"))
    write_gt(args.out / "poses_gt.json", names, poses)
    con = sqlite3.connect(args.out / "database.db")
    con.execute("VACUUM")  # reclaims pages freed while matching
    con.close()
    print(f"registered images: {rec.num_reg_images()} / {NUM_VIEWS}")
    print(f"points3D: {rec.num_points3D()}")
    print(f"mean track length: {rec.compute_mean_track_length():.2f}")
    print(f"mean reprojection error: {rec.compute_mean_reprojection_error():.3f} px")
    rmse = center_rmse(rec, dict(zip(names, poses, strict=True)))
    print(f"camera-centre RMSE vs truth after similarity alignment: {rmse * 1000:.1f} mm")
    print(f"size of {args.out}: {dir_size(args.out) / 1e6:.2f} MB")
    print(f"total time: {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
