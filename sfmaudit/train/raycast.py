"""Ray casting textured rooms in NumPy: the bundled example's renderer, shared with the
synthetic training scenes (`synth.py`), which also need each view's exact depth.

World frame: metres, +y up. Cameras: COLMAP's cam_from_world (x right, y down, z forward).
No torch here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

Vec = tuple[float, float, float]


@dataclass(frozen=True)
class Material:
    """A photo modulated by a grey detail photo, each tiled at its own scale."""

    base: str  # name of a skimage.data loader
    detail: str
    base_tile_m: float  # metres covered by one repeat of the base photo
    detail_tile_m: float
    tint: Vec = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Quad:
    """Rectangle spanned by two orthogonal edges from a corner."""

    corner: Vec
    edge_u: Vec
    edge_v: Vec
    material: Material


@dataclass(frozen=True)
class Box:
    """Box resting on its bottom face, rotated about the vertical axis."""

    center: Vec
    size: Vec
    yaw_deg: float
    material: Material


@dataclass(frozen=True)
class Sphere:
    """Textured ball."""

    center: Vec
    radius: float
    material: Material


@dataclass(frozen=True)
class Cylinder:
    """Vertical column between two heights (uncapped: it spans floor to ceiling)."""

    center_xz: tuple[float, float]
    radius: float
    y_range: tuple[float, float]
    material: Material


Primitive = Quad | Sphere | Cylinder
Shape = Quad | Box | Sphere | Cylinder


def box_faces(box: Box) -> list[Quad]:
    """Split a box into its five visible faces (the bottom rests on something)."""
    a = np.radians(box.yaw_deg)
    axes = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    half = np.asarray(box.size) / 2
    c = np.asarray(box.center)
    faces = []
    for i in range(3):
        j, k = [m for m in range(3) if m != i]
        for sign in (-1, 1) if i != 1 else (1,):
            corner = c + sign * half[i] * axes[i] - half[j] * axes[j] - half[k] * axes[k]
            edges = 2 * half[j] * axes[j], 2 * half[k] * axes[k]
            faces.append(Quad(*(tuple(e) for e in (corner, *edges)), box.material))
    return faces


def flatten(scene: list[Shape]) -> list[Primitive]:
    """Expand composite shapes into ray-castable primitives."""
    return [f for s in scene for f in (box_faces(s) if isinstance(s, Box) else [s])]


def intersect(prim: Primitive, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray distance to a primitive for every ray (inf where missed)."""
    if isinstance(prim, Quad):
        p0, eu, ev = (np.asarray(x, np.float32) for x in (prim.corner, prim.edge_u, prim.edge_v))
        n = np.cross(eu, ev)
        t = ((p0 - o) @ n) / (d @ n)
        rel = o - p0 + t[:, None] * d
        u, v = rel @ eu / (eu @ eu), rel @ ev / (ev @ ev)
        hit = (t > 1e-4) & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
        return np.where(hit, t, np.inf)
    if isinstance(prim, Sphere):
        oc = o - np.asarray(prim.center, np.float32)
        b = d @ oc
        disc = b * b - (d * d).sum(1) * (oc @ oc - prim.radius**2)
        t = (-b - np.sqrt(disc)) / (d * d).sum(1)
        return np.where((disc > 0) & (t > 1e-4), t, np.inf)
    oc = o[[0, 2]] - np.asarray(prim.center_xz, np.float32)
    dxz = d[:, [0, 2]]
    a, b = (dxz * dxz).sum(1), dxz @ oc
    disc = b * b - a * (oc @ oc - prim.radius**2)
    t = (-b - np.sqrt(disc)) / a
    y = o[1] + t * d[:, 1]
    hit = (disc > 0) & (t > 1e-4) & (y >= prim.y_range[0]) & (y <= prim.y_range[1])
    return np.where(hit, t, np.inf)


def surface_coords(prim: Primitive, p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
    """Surface coordinates in metres and the viewer-facing normal at hit points."""
    if isinstance(prim, Quad):
        eu, ev = np.asarray(prim.edge_u), np.asarray(prim.edge_v)
        eu, ev = eu / np.linalg.norm(eu), ev / np.linalg.norm(ev)
        rel = p - np.asarray(prim.corner)
        n = np.cross(eu, ev)
        n = np.where((d @ n < 0)[:, None], n, -n)  # walls are seen from either side
        return rel @ eu, rel @ ev, n
    if isinstance(prim, Sphere):
        q = (p - np.asarray(prim.center)) / prim.radius
        lon, lat = np.arctan2(q[:, 2], q[:, 0]), np.arcsin(np.clip(q[:, 1], -1, 1))
        return lon * prim.radius, lat * prim.radius, q
    q = p[:, [0, 2]] - np.asarray(prim.center_xz)
    n = np.stack([q[:, 0], np.zeros(len(q)), q[:, 1]], 1) / prim.radius
    return np.arctan2(q[:, 1], q[:, 0]) * prim.radius, p[:, 1], n


def sample(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup with wrap-around tiling."""
    h, w = tex.shape[:2]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64) % w, y0.astype(np.int64) % h
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    return (tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx) * (1 - fy) + (
        tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    ) * fy


def texture_transforms(n: int, rng: np.random.Generator) -> np.ndarray:
    """Random rotation and offset per surface and layer, so repeated photos never align."""
    return np.stack([rng.uniform(0, 2 * np.pi, (n, 2)), rng.uniform(0, 512, (n, 2))], -1)


def textured(
    u: np.ndarray, v: np.ndarray, mat: Material, xf: np.ndarray, tex: dict[str, np.ndarray]
) -> np.ndarray:
    """Albedo of a material at surface coordinates (metres)."""
    layers = []
    for (ang, off), name, tile in zip(
        xf, (mat.base, mat.detail), (mat.base_tile_m, mat.detail_tile_m), strict=True
    ):
        img = tex[name]
        s = img.shape[1] / tile
        x = (np.cos(ang) * u - np.sin(ang) * v) * s + off
        y = (np.sin(ang) * u + np.cos(ang) * v) * s + off
        layers.append(sample(img, x, y))
    # multiplying in the detail keeps high-frequency contrast even on dark, flat photos
    return layers[0] * (0.4 + 1.2 * layers[1].mean(1, keepdims=True)) * np.asarray(mat.tint)


def cast(
    prims: list[Primitive],
    xforms: np.ndarray,
    tex: dict[str, np.ndarray],
    cam_from_world: np.ndarray,
    camera: tuple[int, int, float],
    light: np.ndarray,
    supersample: int = 2,
    blur: float = 0.9,
) -> tuple[np.ndarray, np.ndarray]:
    """One view as 8-bit RGB and its camera-z depth per pixel (the nearest sample's), inf: none.

    `camera` is (width, height, focal) of a pinhole with the principal point at the centre.
    """
    width, height, focal = camera
    ss = supersample
    xs, ys = np.meshgrid((np.arange(width * ss) + 0.5) / ss, (np.arange(height * ss) + 0.5) / ss)
    rays = np.stack([(xs - width / 2) / focal, (ys - height / 2) / focal, np.ones_like(xs)], -1)
    rot, trans = cam_from_world[:, :3], cam_from_world[:, 3]
    d = (rays.reshape(-1, 3) @ rot).astype(np.float32)  # row-vector form of R^T x
    o = (-rot.T @ trans).astype(np.float32)
    depth = np.full(len(d), np.inf, np.float32)
    owner = np.full(len(d), -1)
    for i, prim in enumerate(prims):
        with np.errstate(divide="ignore", invalid="ignore"):  # misses become nan/inf
            t = intersect(prim, o, d)
        closer = t < depth
        depth[closer], owner[closer] = t[closer], i
    rgb = np.zeros((len(d), 3), np.float32)
    for i, prim in enumerate(prims):
        sel = np.flatnonzero(owner == i)
        if sel.size == 0:
            continue
        p = o + depth[sel, None] * d[sel]
        u, v, n = surface_coords(prim, p, d[sel])
        to_light = light - p
        dist = np.linalg.norm(to_light, axis=1)
        lambert = np.clip((n * to_light).sum(1) / dist, 0, 1)
        shade = 0.35 + 0.9 * lambert * 9 / (9 + dist**2)  # soft falloff keeps corners visible
        rgb[sel] = textured(u, v, prim.material, xforms[i], tex) * shade[:, None]
    img = cv2.GaussianBlur(rgb.reshape(height, ss, width, ss, 3).mean((1, 3)), (0, 0), blur)
    # The rays have camera z = 1, so the ray parameter is the depth; a pixel keeps its nearest.
    z = depth.reshape(height, ss, width, ss).min((1, 3))
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8), z


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """COLMAP cam_from_world (x right, y down, z forward) for a camera at eye."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(z, x), z])
    return np.hstack([rot, (-rot @ eye)[:, None]])
