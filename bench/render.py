"""Render time at 512²: sfmaudit's culled renderer against the reference implementation's method.

The baseline is the z-buffer of Pittaluga et al.'s code: every point projected with the pinhole
intrinsics, np.argsort by depth descending, then depth, index, SIFT and colour assigned in that
order so the nearest overwrites. Both run on the same map, camera and crop, interleaved (the
machine is shared: medians of several repeats per view). Two 1 M-point maps, both PINHOLE so the
two methods project alike:

* survey: 1,000 cameras over a town, about 3.8 observations per point (bench/scale.py writes the
  same scene as a COLMAP project): each camera sees a small part of the map, as in a real one;
* box: every point in front of one camera, the worst case for culling.

    python bench/render.py [--points 1000000] [--cameras 1000] [--size 512] [--views 9]
                           [--repeats 5] [--out bench/results/render]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does, before numpy loads

import numpy as np  # noqa: E402
import pycolmap  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit import render as rendering  # noqa: E402
from sfmaudit.render import Crop, render  # noqa: E402
from sfmaudit.sfmmap import MapImage, SfmMap  # noqa: E402

WIDTH, HEIGHT, FOCAL = 1024, 768, 700.0
SPACING = 10.0  # metres between neighbouring survey cameras
ALTITUDE = 16.0  # metres above the ground: each view covers about 3.8 camera spacings squared


# ---------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Scene:
    """Points, one PINHOLE camera model, poses and the observations that make the tracks."""

    xyz: np.ndarray  # (N, 3)
    rgb: np.ndarray  # (N, 3) uint8
    camera: pycolmap.Camera
    poses: np.ndarray  # (M, 3, 4) world-to-camera
    track_offsets: np.ndarray  # (N + 1,) CSR over the observations, by point
    obs_image: np.ndarray  # (E,) 0-based camera index of each observation
    obs_uv: np.ndarray  # (E, 2) its pixel


def pinhole() -> pycolmap.Camera:
    """The 1024x768 PINHOLE camera every scene uses."""
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", FOCAL, WIDTH, HEIGHT)
    camera.params = [FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2]
    return camera


def look(centre: np.ndarray, forward: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """World-to-camera (3, 4) for a camera at `centre` looking along `forward` (COLMAP axes)."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, heading)
    right /= np.linalg.norm(right)
    rotation = np.stack([right, np.cross(f, right), f])
    return np.hstack([rotation, (-rotation @ centre)[:, None]])


def _town(rng: np.random.Generator, n: int, extent: np.ndarray) -> np.ndarray:
    """n points on rolling ground with box buildings: ground and roofs 80 %, walls 20 %."""
    count = max(1, int(extent[0] * extent[1] / 600))
    lo = rng.uniform(0, 1, (count, 2)) * extent
    size = rng.uniform(6, 20, (count, 2))
    height = rng.uniform(2, 8, count)

    def terrain(xy: np.ndarray) -> np.ndarray:
        return 1.5 * np.sin(xy[:, 0] / 37) * np.cos(xy[:, 1] / 23)

    flat = rng.uniform(0, 1, (int(n * 0.8), 2)) * extent
    top = terrain(flat)
    for b in range(count):  # buildings are few: a loop over them is cheap
        top[((flat >= lo[b]) & (flat <= lo[b] + size[b])).all(axis=1)] += height[b]
    wall = rng.integers(0, count, n - len(flat))
    side = rng.integers(0, 4, len(wall))
    along = np.where(side[:, None] % 2 == 0, [1.0, 0.0], [0.0, 1.0])
    start = lo[wall] + np.where(side[:, None] >= 2, size[wall] * (1 - along), 0)
    wall_xy = start + along * rng.random((len(wall), 1)) * size[wall]
    wall_z = terrain(wall_xy) + rng.random(len(wall)) * height[wall]
    xyz = np.vstack([np.column_stack([flat, top]), np.column_stack([wall_xy, wall_z])])
    xyz[:, :2] -= SPACING / 2  # camera k of a row sits at k * SPACING
    return xyz


def survey_scene(num_points: int, num_cameras: int, seed: int = 0) -> Scene:
    """A town seen from a grid of slightly tilted nadir cameras; tracks are the cameras whose
    frame each point falls in (points seen by fewer than two are dropped)."""
    rng = np.random.default_rng(seed)
    cols = int(round(np.sqrt(num_cameras * 1.6)))
    rows = -(-num_cameras // cols)
    extent = np.array([cols, rows]) * SPACING
    cell = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1).reshape(-1, 2)[:num_cameras]
    centres = np.column_stack(
        [cell * SPACING + rng.normal(0, 1, (num_cameras, 2)), np.full(num_cameras, ALTITUDE)]
    )
    poses = np.empty((num_cameras, 3, 4))
    for i in range(num_cameras):
        tilt = rng.normal(0, 0.12, 2)
        yaw = rng.uniform(0, 2 * np.pi)
        forward = np.array([tilt[0], tilt[1], -1.0])
        poses[i] = look(centres[i], forward, np.array([np.cos(yaw), np.sin(yaw), 0.0]))
    xyz = _town(rng, int(num_points * 1.5), extent)
    camera = pinhole()
    grid = np.full((rows + 4, cols + 4), -1)
    grid[cell[:, 1] + 2, cell[:, 0] + 2] = np.arange(num_cameras)
    home = np.clip(np.floor((xyz[:, :2] + SPACING / 2) / SPACING).astype(int), -2, None)
    points, images, uvs = [], [], []
    for dx in range(-2, 3):
        for dy in range(-2, 3):
            gx = np.clip(home[:, 0] + dx + 2, 0, cols + 3)
            gy = np.clip(home[:, 1] + dy + 2, 0, rows + 3)
            cam = grid[gy, gx]
            have = np.flatnonzero(cam >= 0)
            pose = poses[cam[have]]
            local = np.einsum("nij,nj->ni", pose[:, :, :3], xyz[have]) + pose[:, :, 3]
            uv = local[:, :2] / local[:, 2:] * FOCAL + [WIDTH / 2, HEIGHT / 2]
            seen = (local[:, 2] > 0) & (uv >= 0).all(1) & (uv < [WIDTH, HEIGHT]).all(1)
            points.append(have[seen])
            images.append(cam[have][seen])
            uvs.append(uv[seen])
    point, image, uv = np.concatenate(points), np.concatenate(images), np.concatenate(uvs)
    count = np.bincount(point, minlength=len(xyz))
    keep = np.flatnonzero(count >= 2)
    if len(keep) < num_points:
        raise RuntimeError(f"only {len(keep)} points are seen twice; raise the oversampling")
    keep = np.sort(rng.choice(keep, num_points, replace=False))
    # File order: by track length (records of one length are one block), random within.
    keep = keep[np.argsort(count[keep], kind="stable")]
    new_id = np.full(len(xyz), -1)
    new_id[keep] = np.arange(num_points)
    mine = new_id[point] >= 0
    point, image, uv = new_id[point[mine]], image[mine], uv[mine]
    order = np.lexsort((image, point))
    offsets = np.zeros(num_points + 1, np.int64)
    np.cumsum(np.bincount(point, minlength=num_points), out=offsets[1:])
    xyz = xyz[keep]
    shade = 127 + 90 * np.sin(xyz[:, [0, 1, 2]] * [0.21, 0.17, 0.9])
    rgb = np.clip(shade + rng.normal(0, 25, xyz.shape), 0, 255).astype(np.uint8)
    return Scene(xyz, rgb, camera, poses, offsets, image[order], uv[order])


def scene_map(scene: Scene, seed: int = 0) -> SfmMap:
    """The scene as an in-memory SfmMap with random descriptors, one per point."""
    rng = np.random.default_rng(seed)
    n = len(scene.xyz)
    return SfmMap(
        point3D_ids=np.arange(1, n + 1),
        xyz=scene.xyz,
        rgb=scene.rgb,
        track_offsets=scene.track_offsets,
        track_image_ids=scene.obs_image + 1,
        track_point2D_idxs=np.zeros(len(scene.obs_image), np.int64),
        descriptors=rng.integers(0, 256, (n, 128), dtype=np.uint8),
        cameras={1: scene.camera},
        images={
            i + 1: MapImage(i + 1, f"survey_{i + 1:04d}.jpg", 1, pose)
            for i, pose in enumerate(scene.poses)
        },
    )


def box_map(num_points: int, seed: int = 0) -> SfmMap:
    """Points in a box that fills one camera's view: culling can drop nothing."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-4, -3, 2], [4, 3, 12], (num_points, 3))
    return SfmMap(
        point3D_ids=np.arange(1, num_points + 1),
        xyz=xyz,
        rgb=rng.integers(0, 256, (num_points, 3), dtype=np.uint8),
        track_offsets=np.arange(num_points + 1, dtype=np.int64),
        track_image_ids=np.ones(num_points, np.int64),
        track_point2D_idxs=np.arange(num_points),
        descriptors=rng.integers(0, 256, (num_points, 128), dtype=np.uint8),
        cameras={1: pinhole()},
        images={1: MapImage(1, "a.jpg", 1, np.hstack([np.eye(3), np.zeros((3, 1))]))},
    )


# ---------------------------------------------------------------- the baseline


def baseline_render(sfm: SfmMap, camera: pycolmap.Camera, pose: np.ndarray, crop: Crop) -> dict:
    """The reference implementation's z-buffer: project all, sort by depth, nearest overwrites."""
    fx, fy, cx, cy = np.asarray(camera.calibration_matrix())[[0, 1, 0, 1], [0, 1, 2, 2]]
    cam = sfm.xyz @ pose[:, :3].T + pose[:, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.column_stack([fx * cam[:, 0] / z + cx, fy * cam[:, 1] / z + cy])
    order = np.argsort(z)[::-1]  # farthest first, so the nearest is written last
    x, y, inside = crop.pixels(uv[order])
    keep = inside & (z[order] > 0)
    x, y, index = x[keep], y[keep], order[keep]
    shape = (crop.out_h, crop.out_w)
    depth = np.zeros(shape, np.float32)
    depth[y, x] = z[index]
    point_index = np.full(shape, -1, np.int64)
    point_index[y, x] = index
    sift = np.zeros((*shape, 128), np.uint8)
    sift[y, x] = sfm.descriptors[index]
    rgb = np.zeros((*shape, 3), np.uint8)
    rgb[y, x] = sfm.rgb[index]
    return {"depth": depth, "point_index": point_index, "sift": sift, "rgb": rgb}


# ---------------------------------------------------------------- timing


def spread_views(sfm: SfmMap, count: int) -> list[int]:
    """`count` image ids spread evenly over the map's images."""
    ids = sorted(sfm.images)
    return [ids[int(k)] for k in np.linspace(0, len(ids) - 1, min(count, len(ids)))]


def time_views(sfm: SfmMap, views: list[int], size: int, repeats: int) -> dict:
    """Per view: median seconds of render() and of the baseline, timed alternately."""
    camera = sfm.cameras[1]
    crop = Crop.center(camera.width, camera.height, size)
    rendering._CHUNKS.clear()
    start = time.perf_counter()
    rendering._chunks_of(sfm.xyz)
    index_s = time.perf_counter() - start
    rows = []
    for image_id in views:
        pose = sfm.images[image_id].cam_from_world
        ours, base = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            fm = render(sfm, camera, pose, crop)
            ours.append(time.perf_counter() - t)
            t = time.perf_counter()
            ref = baseline_render(sfm, camera, pose, crop)
            base.append(time.perf_counter() - t)
        both = fm.valid & (ref["point_index"] >= 0)
        rows.append(
            {
                "image_id": image_id,
                "ours_s": float(np.median(ours)),
                "baseline_s": float(np.median(base)),
                "ratio": float(np.median(base) / np.median(ours)),
                "filled_pixels": int(fm.valid.sum()),
                # Same nearest point where both fill a pixel (projections differ in rounding).
                "agreement": float((fm.point_index[both] == ref["point_index"][both]).mean()),
            }
        )
    return {
        "index_build_s": index_s,
        "views": rows,
        "median_ours_s": float(np.median([r["ours_s"] for r in rows])),
        "median_baseline_s": float(np.median([r["baseline_s"] for r in rows])),
        "median_ratio": float(np.median([r["ratio"] for r in rows])),
        "min_ratio": float(min(r["ratio"] for r in rows)),
    }


def report(name: str, sfm: SfmMap, result: dict) -> str:
    """Markdown lines for one map."""
    lines = [
        f"### {name}: {sfm.num_points:,} points, {len(sfm.images):,} cameras",
        "",
        f"index built once in {result['index_build_s']:.3f} s; median over views: ours "
        f"{result['median_ours_s'] * 1e3:.1f} ms, baseline {result['median_baseline_s'] * 1e3:.1f}"
        f" ms, ratio **{result['median_ratio']:.1f}×** (worst view {result['min_ratio']:.1f}×)",
        "",
        "| image | ours ms | baseline ms | ratio | pixels filled | same point |",
        "|---|---|---|---|---|---|",
    ]
    for r in result["views"]:
        lines.append(
            f"| {r['image_id']} | {r['ours_s'] * 1e3:.1f} | {r['baseline_s'] * 1e3:.1f} | "
            f"{r['ratio']:.1f}× | {r['filled_pixels']:,} | {r['agreement']:.4f} |"
        )
    return "\n".join(lines + [""])


def main() -> None:
    """Time both renderers on the survey and the box map and write render.md / render.json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--cameras", type=int, default=1000)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, default=9, help="survey cameras timed")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "render")
    args = ap.parse_args()
    results, text = {}, []
    start = time.perf_counter()
    survey = scene_map(survey_scene(args.points, args.cameras))
    print(f"survey scene built in {time.perf_counter() - start:.1f} s", flush=True)
    for name, sfm, views in (
        ("survey", survey, spread_views(survey, args.views)),
        ("box", box_map(args.points), [1]),
    ):
        results[name] = time_views(sfm, views, args.size, args.repeats)
        text.append(report(name, sfm, results[name]))
        print(text[-1], flush=True)
    header = (
        f"# Render at {args.size}²: culled renderer vs the sort-all z-buffer\n\n"
        "`python bench/render.py` (PINHOLE 1024x768, centre crop; medians of "
        f"{args.repeats} alternating repeats per view, on a shared 2-core machine). "
        "Baseline: project every point, np.argsort by depth descending, assign depth, index, "
        "SIFT and colour so the nearest overwrites. 'same point': share of pixels both fill "
        "where both keep the same point.\n"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text("\n".join([header, *text]))
    args.out.with_suffix(".json").write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
