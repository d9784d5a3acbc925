"""Synthetic training scenes with exact visibility: random textured rooms, real SfM on renders.

The paper labels visibility from dense MVS geometry; SfM alone labels 1.2 % of the points
occluded. Here the geometry is ours: each scene is a random room, corridor or hall with
occluders at many depths (boxes, stacked boxes, balls, columns, free-standing panels), textured
with single photos, ray cast from a seeded camera path (`raycast.cast`, which also gives each
view's exact depth), then reconstructed by `train build`'s pycolmap SfM. Every SfM point is
labelled in every registered view by projecting it (after a similarity alignment of the SfM
cameras to the true ones) against the true depth there: visible if it lies on the nearest
surface, occluded if it lies behind it, out of frame otherwise (`exact_labels.npz`).

    sfmaudit train synth PHOTOS_OUT CACHE --scenes 16 --textures ../shared/data/single
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .build import BuildOptions, build_scene, quiet_colmap
from .raycast import (
    Box,
    Cylinder,
    Material,
    Quad,
    Shape,
    Sphere,
    cast,
    flatten,
    look_at,
    texture_transforms,
)

WIDTH, HEIGHT, FOCAL = 640, 480, 500.0
VIEWS = 20
LABELS = "exact_labels.npz"
VISIBLE, OCCLUDED, OUTSIDE = 1, 0, -1
DEPTH_TOL = 0.03  # relative: SfM depth noise, well under the gap to an occluder behind
DEPTH_SLACK = 0.02  # metres
ALIGN_TOL = 0.05  # camera-centre RMSE over scene size above which labels are not trusted
JPEG = [cv2.IMWRITE_JPEG_QUALITY, 92]


@dataclass(frozen=True)
class SynthScene:
    """One generated scene: its shapes, camera path and light."""

    name: str
    kind: str
    shapes: list[Shape]
    poses: list[np.ndarray]
    light: np.ndarray
    textures: list[str]


def load_texture(path: Path) -> np.ndarray:
    """A photo as contrast-stretched float RGB, lightly blurred against aliasing."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(path, "not a readable image")
    img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32)
    img = (img - img.min()) / max(float(img.max() - img.min()), 1e-6)
    return cv2.GaussianBlur(img, (0, 0), 0.6)


def _material(rng: np.random.Generator, names: list[str], scale: float) -> Material:
    """A random base photo modulated by a random detail photo, tiled at random scales."""
    base, detail = rng.choice(len(names), 2, replace=False)
    tint = tuple(float(t) for t in rng.uniform(0.8, 1.1, 3))
    return Material(
        names[base], names[detail], scale * rng.uniform(0.7, 1.6), rng.uniform(0.5, 1.5), tint
    )


def _walls(w: float, d: float, h: float, rng, names) -> list[Shape]:
    """Floor, ceiling and four walls of a w×d×h box centred on the origin."""
    x0, z0 = -w / 2, -d / 2
    m = lambda: _material(rng, names, 2.0)  # noqa: E731
    return [
        Quad((x0, 0, z0), (w, 0, 0), (0, 0, d), m()),
        Quad((x0, h, z0), (w, 0, 0), (0, 0, d), m()),
        Quad((x0, 0, z0), (w, 0, 0), (0, h, 0), m()),
        Quad((x0, 0, -z0), (w, 0, 0), (0, h, 0), m()),
        Quad((x0, 0, z0), (0, 0, d), (0, h, 0), m()),
        Quad((-x0, 0, z0), (0, 0, d), (0, h, 0), m()),
    ]


def _occluders(w: float, d: float, h: float, rng, names, count: int) -> list[Shape]:
    """Boxes (some stacked), balls, columns and panels spread over the inner floor."""
    out: list[Shape] = []
    for _ in range(count):
        x, z = rng.uniform(-0.35, 0.35) * w, rng.uniform(-0.35, 0.35) * d
        kind = rng.choice(["box", "box", "stack", "ball", "column", "panel"])
        mat = _material(rng, names, 1.0)
        if kind in ("box", "stack"):
            size = tuple(float(s) for s in rng.uniform(0.3, 1.1, 3))
            yaw = float(rng.uniform(0, 90))
            out.append(Box((x, size[1] / 2, z), size, yaw, mat))
            if kind == "stack":
                top = tuple(float(s) * 0.6 for s in size)
                centre = (x, size[1] + top[1] / 2, z)
                out.append(Box(centre, top, yaw + 25, _material(rng, names, 1.0)))
        elif kind == "ball":
            r = float(rng.uniform(0.2, 0.5))
            out.append(Sphere((x, r + rng.uniform(0, 0.6), z), r, mat))
        elif kind == "column":
            out.append(Cylinder((x, z), float(rng.uniform(0.08, 0.25)), (0.0, h), mat))
        else:
            a = rng.uniform(0, np.pi)
            length, tall = rng.uniform(0.6, 1.6), rng.uniform(0.8, 1.8)
            edge = (float(np.cos(a) * length), 0.0, float(np.sin(a) * length))
            out.append(Quad((x, 0.0, z), edge, (0.0, float(tall), 0.0), mat))
    return out


def _path(kind: str, w: float, d: float, h: float, rng) -> list[np.ndarray]:
    """Cameras inside the room looking across it: an arc (rooms, halls) or a walk (corridor)."""
    poses = []
    for k in range(VIEWS):
        f = k / (VIEWS - 1)
        if kind == "corridor":
            eye = np.array([rng.uniform(-0.2, 0.2) * w, 1.5, (-0.4 + 0.5 * f) * d])
            aim = eye + np.array([rng.uniform(-1, 1), rng.uniform(-0.3, 0.1), 3.0])
        else:
            th = np.radians(-40 + 200 * f)
            eye = np.array([0.4 * w * np.cos(th), 1.3 + 0.3 * np.sin(3 * th), 0.4 * d * np.sin(th)])
            aim = rng.uniform(-0.15, 0.15, 3) * np.array([w, 0, d]) + np.array([0, 0.7, 0])
        eye[1] = np.clip(eye[1] + rng.uniform(-0.1, 0.1), 0.4, h - 0.4)
        poses.append(look_at(eye, aim))
    return poses


def random_scene(name: str, seed: int, textures: list[Path]) -> SynthScene:
    """A seeded random scene textured with `textures` (photo files)."""
    rng = np.random.default_rng([seed, 1609])
    kind = str(rng.choice(["room", "room", "hall", "corridor"]))
    if kind == "corridor":
        w, d, h = rng.uniform(2.2, 3.2), rng.uniform(9, 14), rng.uniform(2.5, 3.2)
    elif kind == "hall":
        w, d, h = rng.uniform(8, 12), rng.uniform(7, 10), rng.uniform(3.2, 4.5)
    else:
        w, d, h = rng.uniform(4.5, 8), rng.uniform(4, 7), rng.uniform(2.6, 3.2)
    picks = rng.choice(len(textures), min(14, len(textures)), replace=False)
    names = [str(textures[i]) for i in picks]
    count = int(rng.integers(3, 6) if kind == "corridor" else rng.integers(5, 11))
    shapes = _walls(w, d, h, rng, names) + _occluders(w, d, h, rng, names, count)
    light = np.array([rng.uniform(-0.3, 0.3) * w, h - 0.2, rng.uniform(-0.3, 0.3) * d])
    return SynthScene(name, kind, shapes, _path(kind, w, d, h, rng), light, names)


def render_scene(scene: SynthScene, out: Path, seed: int) -> np.ndarray:
    """Write the views to out/images/ and truth.json; return the (V, H, W) true depths."""
    prims = flatten(scene.shapes)
    xforms = texture_transforms(len(prims), np.random.default_rng([seed, 7]))
    tex = {n: load_texture(Path(n)) for n in scene.textures}
    (out / "images").mkdir(parents=True, exist_ok=True)
    depths = []
    for k, pose in enumerate(scene.poses):
        rgb, depth = cast(prims, xforms, tex, pose, (WIDTH, HEIGHT, FOCAL), scene.light, 1, 0.7)
        cv2.imwrite(str(out / "images" / f"view_{k:03d}.jpg"), rgb[..., ::-1], JPEG)
        depths.append(depth.astype(np.float32))
    truth = {
        "kind": scene.kind,
        "camera": {"width": WIDTH, "height": HEIGHT, "focal": FOCAL},
        "poses": {f"view_{k:03d}.jpg": p.tolist() for k, p in enumerate(scene.poses)},
    }
    (out / "truth.json").write_text(json.dumps(truth))
    return np.stack(depths)


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: scale, rotation, translation taking `src` points onto `dst` (least squares)."""
    ms, md = src.mean(0), dst.mean(0)
    s0, d0 = src - ms, dst - md
    u, sv, vt = np.linalg.svd(d0.T @ s0)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ fix @ vt
    scale = float((sv * np.diag(fix)).sum() / (s0**2).sum())
    return scale, rot, md - scale * rot @ ms


def exact_labels(cache_scene: Path, truth_dir: Path, depths: np.ndarray) -> dict:
    """Label every SfM point in every registered view against the true depth; save them."""
    from .scene import load_scene

    scene = load_scene(cache_scene)
    truth = json.loads((truth_dir / "truth.json").read_text())
    names = list(truth["poses"])
    poses = {n: np.asarray(p) for n, p in truth["poses"].items()}
    ids = sorted(i for i, im in scene.sfm.images.items() if im.name in poses)
    est = np.array(
        [
            -scene.sfm.images[i].cam_from_world[:, :3].T @ scene.sfm.images[i].cam_from_world[:, 3]
            for i in ids
        ]
    )
    ref = np.array(
        [
            -poses[scene.sfm.images[i].name][:, :3].T @ poses[scene.sfm.images[i].name][:, 3]
            for i in ids
        ]
    )
    scale, rot, trans = similarity(est, ref)
    rmse = float(np.sqrt(((scale * est @ rot.T + trans - ref) ** 2).sum(1).mean()))
    extent = float(np.linalg.norm(ref.max(0) - ref.min(0)))
    world = scale * scene.sfm.xyz @ rot.T + trans
    labels = np.full((len(ids), scene.sfm.num_points), OUTSIDE, np.int8)
    for row, image_id in enumerate(ids):
        name = scene.sfm.images[image_id].name
        pose = poses[name]
        cam = world @ pose[:, :3].T + pose[:, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(cam[:, 0] / z * FOCAL + WIDTH / 2).astype(np.int64)
            v = np.floor(cam[:, 1] / z * FOCAL + HEIGHT / 2).astype(np.int64)
        inside = (z > 0) & (u >= 0) & (u < WIDTH) & (v >= 0) & (v < HEIGHT)
        surface = depths[names.index(name)][v[inside], u[inside]]
        behind = z[inside] > surface * (1 + DEPTH_TOL) + DEPTH_SLACK
        labels[row, inside] = np.where(behind, OCCLUDED, VISIBLE)
    trusted = rmse <= ALIGN_TOL * extent
    np.savez_compressed(
        cache_scene / LABELS, image_ids=np.array(ids), labels=labels, trusted=trusted
    )
    decided = labels >= 0
    return {
        "scene": cache_scene.name,
        "registered": len(ids),
        "points": scene.sfm.num_points,
        "align_rmse_m": rmse,
        "extent_m": extent,
        "trusted": bool(trusted),
        "in_frame": int(decided.sum()),
        "occluded_share": float((labels == OCCLUDED).sum() / max(decided.sum(), 1)),
    }


def build_synth(
    photos_dir: Path, cache_dir: Path, count: int, textures_dir: Path, seed: int = 0, start: int = 0
) -> list[dict]:
    """Generate, render, reconstruct and label `count` scenes (each cached, skipped if built)."""
    textures = sorted(p for p in textures_dir.rglob("*") if p.suffix.lower() in (".jpg", ".png"))
    if len(textures) < 4:
        raise InputError(textures_dir, "need at least 4 photos to texture synthetic scenes")
    report = []
    opts = BuildOptions(max_features=2048, seed=seed)
    for index in range(start, start + count):
        name = f"synth_{index:03d}"
        scene_dir = photos_dir / name
        scene = random_scene(name, seed * 100_003 + index, textures)
        depth_file = scene_dir / "depth.npy"
        if depth_file.is_file():
            depths = np.load(depth_file)
        else:
            depths = render_scene(scene, scene_dir, seed * 100_003 + index)
            np.save(depth_file, depths.astype(np.float16))
        with quiet_colmap():
            result = build_scene(scene_dir, cache_dir, opts)
        facts = exact_labels(cache_dir / name, scene_dir, depths.astype(np.float32))
        report.append(facts | {"kind": scene.kind, "build_s": round(result.seconds, 1)})
    return report
