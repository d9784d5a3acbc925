"""Per-camera feature maps: project the points, keep the nearest per pixel, lay out channels.

Channel order is fixed for every network: depth (camera z), 128 SIFT, 3 RGB; SIFT and RGB in
[-1, 1]; empty pixels hold depth 0 and -1 elsewhere.
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pycolmap

from .sfmmap import SfmMap, spans
from .spill import CHUNK, chunks, frozen, release, spilled

_MIN_DEPTH = 1e-6
_FOLD_TOL = 1e-3  # relative slack on the frame's largest normalised radius
_CHUNK = 256  # points per culling chunk: frustum-edge chunks waste little, 1 M points make 4 k
_MIN_INDEXED = 16_384  # below this many points, projecting them all beats culling
_BORDER_SAMPLES = 257  # per window side, where the window's rays are traced back
_ROUND_TRIP_PX = 0.01  # a traced-back border ray must reproject this close to its pixel


@dataclass(frozen=True)
class Crop:
    """How a camera's full image maps to the S×S (or w×h) window a feature map covers."""

    width: int  # the camera's image size
    height: int
    resized_w: int  # after scaling so the short side is `short_side`
    resized_h: int
    x0: int  # window origin in the resized image
    y0: int
    out_w: int
    out_h: int
    flip: bool = False

    @classmethod
    def center(cls, width: int, height: int, size: int) -> Crop:
        """Scale so the short side is `size`, then take the central size×size window."""
        return cls.window(width, height, size, size, None, None)

    @classmethod
    def full(cls, width: int, height: int, size: int) -> Crop:
        """Scale so the short side is `size` and keep the whole frame (nothing cut at the sides)."""
        scale = size / min(width, height)
        rw, rh = math.ceil(width * scale - 1e-9), math.ceil(height * scale - 1e-9)
        return cls(width, height, rw, rh, 0, 0, rw, rh)

    @classmethod
    def window(
        cls,
        width: int,
        height: int,
        short_side: int,
        size: int,
        x0: int | None,
        y0: int | None,
        flip: bool = False,
    ) -> Crop:
        """Scale so the short side is `short_side`, then a size×size window at (x0, y0)."""
        scale = short_side / min(width, height)
        rw, rh = math.ceil(width * scale - 1e-9), math.ceil(height * scale - 1e-9)
        x0 = (rw - size) // 2 if x0 is None else x0
        y0 = (rh - size) // 2 if y0 is None else y0
        if size > min(rw, rh) or not (0 <= x0 <= rw - size and 0 <= y0 <= rh - size):
            raise ValueError(f"crop {size} at ({x0}, {y0}) exceeds the {rw}x{rh} image")
        return cls(width, height, rw, rh, x0, y0, size, size, flip)

    def pixels(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integer window pixel (x, y) of COLMAP image coordinates, and which fall inside."""
        x = np.floor(uv[:, 0] * (self.resized_w / self.width)).astype(np.int64) - self.x0
        y = np.floor(uv[:, 1] * (self.resized_h / self.height)).astype(np.int64) - self.y0
        inside = (x >= 0) & (x < self.out_w) & (y >= 0) & (y < self.out_h)
        if self.flip:
            x = self.out_w - 1 - x
        return x, y, inside

    def apply(self, image: np.ndarray) -> np.ndarray:
        """Scale and crop a photo of the camera's full size exactly as the points were."""
        interp = cv2.INTER_AREA if self.resized_w < image.shape[1] else cv2.INTER_LINEAR
        out = cv2.resize(image, (self.resized_w, self.resized_h), interpolation=interp)
        out = out[self.y0 : self.y0 + self.out_h, self.x0 : self.x0 + self.out_w]
        return np.ascontiguousarray(out[:, ::-1] if self.flip else out)


@dataclass(frozen=True)
class FeatureMap:
    """The points one camera sees after the z-buffer, as per-pixel layers."""

    depth: np.ndarray  # (H, W) float32, camera z, 0 where empty
    point_index: np.ndarray  # (H, W) int64 index into the SfmMap's arrays, -1 where empty
    sift: np.ndarray | None  # (H, W, 128) uint8
    rgb: np.ndarray | None  # (H, W, 3) uint8
    crop: Crop

    @property
    def valid(self) -> np.ndarray:
        """Pixels holding a point."""
        return self.point_index >= 0

    @property
    def attributes(self) -> tuple[str, ...]:
        """Attributes present: z, D (SIFT), C (colour)."""
        return ("z",) + ("D",) * (self.sift is not None) + ("C",) * (self.rgb is not None)

    def keep(self, mask: np.ndarray) -> FeatureMap:
        """The same map with only the points at `mask` pixels left."""
        mask = mask & self.valid
        return replace(
            self,
            depth=np.where(mask, self.depth, 0).astype(np.float32),
            point_index=np.where(mask, self.point_index, -1),
            sift=None if self.sift is None else np.where(mask[..., None], self.sift, 0),
            rgb=None if self.rgb is None else np.where(mask[..., None], self.rgb, 0),
        )

    def descriptor_rows(self, width: int) -> tuple[np.ndarray, np.ndarray]:
        """(N, 128) float32 SIFT of the points, scaled as `channels` lays it out, and (N,)
        their row-major pixel index in a frame `width` wide (a net's padded input)."""
        if self.sift is None:
            raise ValueError("attribute D requested but not in the map")
        rows, cols = np.nonzero(self.valid)
        scaled = self.sift[rows, cols].astype(np.float32) * np.float32(2 / 255) - 1
        return scaled, rows.astype(np.int64) * width + cols

    def channels(self, attrs: tuple[str, ...] | None = None) -> np.ndarray:
        """(C, H, W) float32 network input for `attrs` (default: all present), in fixed order."""
        attrs = self.attributes if attrs is None else attrs
        empty = ~self.valid
        layers = [self.depth[None]]
        for name, layer, width in (("D", self.sift, 128), ("C", self.rgb, 3)):
            if name not in attrs:
                continue
            if layer is None:
                raise ValueError(f"attribute {name} requested but not in the map")
            scaled = layer.astype(np.float32).transpose(2, 0, 1) * np.float32(2 / 255) - 1
            scaled[:, empty] = -1
            layers.append(scaled.reshape(width, *empty.shape))
        return np.concatenate(layers, axis=0)


def _max_normal_radius(camera: pycolmap.Camera, samples: int = 64) -> float:
    """Largest normalised-plane radius the image frame covers, from its undistorted border."""
    w, h = camera.width, camera.height
    t = np.linspace(0, 1, samples)
    border = np.concatenate(
        [
            np.column_stack([t * w, np.zeros_like(t)]),
            np.column_stack([t * w, np.full_like(t, h)]),
            np.column_stack([np.zeros_like(t), t * h]),
            np.column_stack([np.full_like(t, w), t * h]),
        ]
    )
    radius = np.linalg.norm(camera.cam_from_img(border), axis=1)
    return float(radius.max())  # NaN when the distortion cannot reach the border


def project(
    xyz: np.ndarray, camera: pycolmap.Camera, cam_from_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices, image coordinates and depths of the points the camera sees in its frame.

    Depth is camera z; for spherical cameras, which see behind themselves, it is the range.
    """
    cam = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    spherical = camera.is_spherical()
    depth = np.linalg.norm(cam, axis=1) if spherical else cam[:, 2]
    index = np.flatnonzero(depth > _MIN_DEPTH)
    cam, depth = cam[index], depth[index]
    uv = camera.img_from_cam(cam, check_cheirality=not spherical)
    ok = np.isfinite(uv).all(axis=1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    if not spherical and not camera.is_undistorted():
        # Distortion polynomials fold far-off-axis points back into the frame; a point farther
        # off-axis than any ray through the frame's border can only be in it by folding.
        limit = _max_normal_radius(camera)
        if np.isfinite(limit):
            radius = np.hypot(cam[:, 0], cam[:, 1]) / cam[:, 2]
            ok &= radius <= limit * (1 + _FOLD_TOL)
        elif ok.any():  # the model turns back inside the frame: check each point's round trip
            back = camera.cam_from_img(uv[ok])
            folded = ~(np.abs(back - cam[ok, :2] / cam[ok, 2:]).max(axis=1) <= _FOLD_TOL)
            ok[np.flatnonzero(ok)[folded]] = False
    return index[ok], uv[ok], depth[ok]


def zbuffer(x: np.ndarray, y: np.ndarray, z: np.ndarray, width: int) -> np.ndarray:
    """Positions in (x, y, z) of the nearest point at each occupied pixel."""
    return _nearest(y * width + x, z, np.arange(len(z)))


def _nearest(pixel: np.ndarray, z: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Positions of the nearest point per pixel, in pixel order; equal keys go to the lowest rank.

    The key and its tie rule are those of one stable sort over ascending rank (the renderer
    before culling): the output stays bit-identical whatever order the points arrive in.
    """
    if len(z) == 0:
        return np.zeros(0, np.int64)
    # One sort on pixel + depth/range: float64 leaves ~34 bits of depth resolution per pixel.
    key = pixel + z / (z.max() * (1 + 1e-9) + 1e-30)
    order = np.argsort(key)
    ordered = key[order]
    tie = ordered[1:] == ordered[:-1]
    if tie.any():  # rare (duplicate points): sort just the tied runs by rank
        run = np.zeros(len(order), bool)
        run[1:] |= tie
        run[:-1] |= tie
        at = np.flatnonzero(run)
        order[at] = order[at][np.lexsort((rank[order[at]], ordered[at]))]
    pixel = pixel[order]
    first = np.ones(len(order), bool)
    first[1:] = pixel[1:] != pixel[:-1]
    return order[first]


# ---------------------------------------------------------------- culling


@dataclass(frozen=True)
class _Chunks:
    """A map's points regrouped into spatially compact runs with bounding boxes, for culling."""

    order: np.ndarray  # (N,) int64 point indices, chunk after chunk, non-finite points last
    xyz: np.ndarray  # (N, 3) float64, the points in that order
    bounds: np.ndarray  # (C + 1,) where chunk c starts in `order`; bounds[-1]: finite points
    centre: np.ndarray  # (C, 3) bounding-box centres
    half: np.ndarray  # (C, 3) bounding-box half extents


_CHUNKS: dict[int, tuple[weakref.ref, _Chunks]] = {}


def _spread(v: np.ndarray) -> np.ndarray:
    """The low 21 bits of each uint64, two zero bits inserted after each (Morton interleave)."""
    v = v & np.uint64(0x1FFFFF)
    for shift, mask in (
        (32, 0x1F00000000FFFF),
        (16, 0x1F0000FF0000FF),
        (8, 0x100F00F00F00F00F),
        (4, 0x10C30C30C30C30C3),
        (2, 0x1249249249249249),
    ):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def _build_chunks(xyz: np.ndarray) -> _Chunks:
    """Runs of _CHUNK points along a Morton curve, so each run is a compact box."""
    with np.errstate(over="ignore", invalid="ignore"):  # a span past 1e308 only orders badly
        return _chunk_runs(xyz)


def _chunk_runs(xyz: np.ndarray) -> _Chunks:
    """_build_chunks without the floating-point error state; chunk by chunk into spilled
    arrays, so the index of a large map lives in the page cache, not on the heap."""
    n = len(xyz)
    lo, hi, kept = np.full(3, np.inf), np.full(3, -np.inf), 0
    for part in chunks(n):
        points = xyz[part][np.isfinite(xyz[part]).all(axis=1)]
        if len(points):
            lo, hi = np.minimum(lo, points.min(axis=0)), np.maximum(hi, points.max(axis=0))
        kept += len(points)
    if not kept:
        lo = hi = np.zeros(3)
    span = np.maximum(hi - lo, 1e-300)
    code = spilled(n, np.uint64)
    for part in chunks(n):
        points = xyz[part]
        finite = np.isfinite(points).all(axis=1)
        cells = ((np.where(finite[:, None], points, lo) - lo) * ((2**21 - 1) / span)).astype(
            np.uint64
        )
        c = _spread(cells[:, 0]) | (_spread(cells[:, 1]) << np.uint64(1))
        c |= _spread(cells[:, 2]) << np.uint64(2)
        # Non-finite points can never be kept, but stay listed (last) so nothing depends on it.
        code[part] = np.where(finite, c, np.uint64(1) << np.uint64(63))
        release(xyz[part])
    order = spilled(n, np.int64)
    order[:] = np.argsort(code, kind="stable")
    release(code)
    del code
    ordered = spilled((n, 3), np.float64)
    for part in chunks(n):
        ordered[part] = xyz[order[part]]
        for a in (ordered[part], order[part], xyz):  # xyz: read at random
            release(a)
    bounds = np.append(np.arange(0, kept, _CHUNK), kept)
    if kept == 0:
        return _Chunks(frozen(order), frozen(ordered), bounds, np.zeros((0, 3)), np.zeros((0, 3)))
    lo_c, hi_c = np.empty((len(bounds) - 1, 3)), np.empty((len(bounds) - 1, 3))
    per = max(1, CHUNK // _CHUNK)  # culling chunks per pass
    for first in range(0, len(bounds) - 1, per):
        last = min(first + per, len(bounds) - 1)
        rows = ordered[bounds[first] : bounds[last]]
        starts = bounds[first:last] - bounds[first]
        lo_c[first:last] = np.minimum.reduceat(rows, starts, axis=0)
        hi_c[first:last] = np.maximum.reduceat(rows, starts, axis=0)
        release(rows)
    return _Chunks(frozen(order), frozen(ordered), bounds, (lo_c + hi_c) / 2, (hi_c - lo_c) / 2)


def _chunks_of(xyz: np.ndarray) -> _Chunks | None:
    """The culling index of `xyz`, built once per array (maps are frozen); None when too small."""
    if len(xyz) < _MIN_INDEXED:
        return None
    key = id(xyz)
    hit = _CHUNKS.get(key)
    if hit is not None and hit[0]() is xyz:
        return hit[1]
    chunks = _build_chunks(xyz)
    _CHUNKS[key] = (weakref.ref(xyz), chunks)
    weakref.finalize(xyz, _CHUNKS.pop, key, None)
    return chunks


def _radially_monotone(camera: pycolmap.Camera, limit: float, rays: int = 32) -> bool:
    """Whether image points move away from the centre along every ray out to `limit`.

    For radial models this is exactly injectivity on the disk (tangential terms are small next
    to the padding in _normal_bounds): the window bounds rest on it.
    """
    angle = np.linspace(0, 2 * np.pi, rays, endpoint=False)
    radius = np.linspace(0, limit, 257)[1:]
    plane = radius[None, :, None] * np.stack([np.cos(angle), np.sin(angle)], 1)[:, None, :]
    uv = camera.img_from_cam(
        np.concatenate([plane.reshape(-1, 2), np.ones((plane.size // 2, 1))], 1)
    )
    centre = camera.img_from_cam(np.array([[0.0, 0.0, 1.0]]))[0]
    dist = np.linalg.norm(uv - centre, axis=1).reshape(rays, -1)
    return bool(
        np.isfinite(dist).all() and (np.diff(dist, axis=1) > 0).all() and (dist[:, 0] > 0).all()
    )


def _border(window: tuple[float, ...]) -> np.ndarray:
    """(4 * _BORDER_SAMPLES, 2) pixels around the image rectangle (u_lo, u_hi, v_lo, v_hi)."""
    u_lo, u_hi, v_lo, v_hi = window
    t = np.linspace(0, 1, _BORDER_SAMPLES)
    u, v = u_lo + t * (u_hi - u_lo), v_lo + t * (v_hi - v_lo)
    return np.concatenate(
        [
            np.column_stack([u, np.full_like(u, v_lo)]),
            np.column_stack([np.full_like(v, u_hi), v]),
            np.column_stack([u[::-1], np.full_like(u, v_hi)]),
            np.column_stack([np.full_like(v, u_lo), v[::-1]]),
        ]
    )


@functools.lru_cache(maxsize=4096)
def _normal_bounds(
    model: int, width: int, height: int, params: tuple[float, ...], window: tuple[float, ...]
) -> tuple[float, float, float, float] | None:
    """Normalised-plane box (x_lo, x_hi, y_lo, y_hi) of all points project() keeps in `window`.

    None when no box is safe (then only the plane z = 0 culls). `window` is (u_lo, u_hi, v_lo,
    v_hi) in image pixels.
    """
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId(model), 1.0, width, height
    )
    camera.params = params
    limit = math.inf
    if not camera.is_undistorted():
        # project() drops every point past this radius, so the square around it always holds.
        limit = _max_normal_radius(camera) * (1 + _FOLD_TOL) * (1 + 1e-9)
        if not math.isfinite(limit):
            return None
    disk = (-limit, limit, -limit, limit)
    fallback = None if math.isinf(limit) else disk
    if math.isfinite(limit) and not _radially_monotone(camera, limit):
        return fallback
    border = _border(window)
    plane = camera.cam_from_img(border)
    back = camera.img_from_cam(np.column_stack([plane, np.ones(len(plane))]))
    if not (
        np.isfinite(plane).all()
        and np.abs(back - border).max() <= _ROUND_TRIP_PX
        and np.hypot(plane[:, 0], plane[:, 1]).max() <= limit
    ):
        return fallback  # the border leaves the model's image circle or the fold-free disk
    # The mapping being one-to-one, the window's rays lie inside its traced-back border; pad by
    # the largest gap between border samples, which the curve between them cannot leave by more.
    pad = np.linalg.norm(np.diff(plane, axis=0), axis=1).max() + 1e-6 * (1 + np.abs(plane).max())
    lo, hi = plane.min(axis=0) - pad, plane.max(axis=0) + pad
    return (max(lo[0], disk[0]), min(hi[0], disk[1]), max(lo[1], disk[2]), min(hi[1], disk[3]))


def _frustum(camera: pycolmap.Camera, cam_from_world: np.ndarray, crop: Crop) -> np.ndarray | None:
    """World planes (P, 4), n·X + d >= 0 for every point the camera keeps in `crop`; None: all."""
    if camera.is_spherical():
        return None
    sx, sy = camera.width / crop.resized_w, camera.height / crop.resized_h
    # One image pixel of slack each side absorbs the rounding in Crop.pixels.
    window = (
        max(crop.x0 * sx - 1, 0.0),
        min((crop.x0 + crop.out_w) * sx + 1, float(camera.width)),
        max(crop.y0 * sy - 1, 0.0),
        min((crop.y0 + crop.out_h) * sy + 1, float(camera.height)),
    )
    params = tuple(float(p) for p in camera.params)
    key = (int(camera.model.value), int(camera.width), int(camera.height), params, window)
    bounds = _normal_bounds(*key)
    normals = [[0.0, 0.0, 1.0]]  # in front (spherical cameras returned above)
    if bounds is not None:
        x_lo, x_hi, y_lo, y_hi = bounds
        normals += [[1, 0, -x_lo], [-1, 0, x_hi], [0, 1, -y_lo], [0, -1, y_hi]]
    n_cam = np.array(normals, np.float64)
    rotation, translation = cam_from_world[:, :3], cam_from_world[:, 3]
    return np.column_stack([n_cam @ rotation, n_cam @ translation])


def _candidates(chunks: _Chunks, planes: np.ndarray) -> np.ndarray | None:
    """Positions in `chunks` of the points in chunks not certainly outside; None: all of them."""
    normals, offsets = planes[:, :3], planes[:, 3]
    dist = chunks.centre @ normals.T + offsets
    reach = chunks.half @ np.abs(normals).T
    # Slack for the rounding of this test itself, far below any point's distance to a plane.
    slack = 1e-9 * (np.abs(chunks.centre) @ np.abs(normals).T + np.abs(offsets) + reach)
    visible = ~(dist + reach + slack < 0).any(axis=1)  # a NaN (overflow) never culls
    if visible.all():
        return None
    ids = np.flatnonzero(visible)
    positions = spans(chunks.bounds[ids], np.diff(chunks.bounds)[ids])
    return np.concatenate([positions, np.arange(chunks.bounds[-1], len(chunks.order))])


def _project_visible(
    sfm: SfmMap,
    camera: pycolmap.Camera,
    cam_from_world: np.ndarray,
    crop: Crop,
    point_mask: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """project() of the points that can land in `crop`: only chunks in its frustum are tried."""
    chunks = _chunks_of(sfm.xyz)
    planes = None if chunks is None else _frustum(camera, cam_from_world, crop)
    positions = None if planes is None else _candidates(chunks, planes)
    if positions is None:
        xyz, ids = sfm.xyz, None
    else:
        xyz = np.take(chunks.xyz, positions, axis=0)
        ids = np.take(chunks.order, positions)
    if point_mask is not None:
        keep = point_mask if ids is None else point_mask[ids]
        xyz = xyz[keep]
        ids = np.flatnonzero(keep) if ids is None else ids[keep]
    index, uv, z = project(xyz, camera, cam_from_world)
    return (index if ids is None else ids[index]), uv, z


def render(
    sfm: SfmMap,
    camera: pycolmap.Camera,
    cam_from_world: np.ndarray,
    crop: Crop,
    point_mask: np.ndarray | None = None,
) -> FeatureMap:
    """Feature map of `sfm` seen by `camera` at `cam_from_world`, within `crop`."""
    index, uv, z = _project_visible(sfm, camera, cam_from_world, crop, point_mask)
    x, y, inside = crop.pixels(uv)
    index, z = index[inside], z[inside]
    pixel = y[inside] * crop.out_w + x[inside]
    near = _nearest(pixel, z, index)
    index, z, pixel = index[near], z[near], pixel[near]
    shape = (crop.out_h, crop.out_w)
    depth = np.zeros(crop.out_h * crop.out_w, np.float32)
    depth[pixel] = z
    point_index = np.full(crop.out_h * crop.out_w, -1, np.int64)
    point_index[pixel] = index
    out = FeatureMap(
        depth=depth.reshape(shape),
        point_index=point_index.reshape(shape),
        sift=_scatter(sfm.descriptors, index, pixel, shape),
        rgb=_scatter(sfm.rgb, index, pixel, shape),
        crop=crop,
    )
    _drop_pages(sfm)
    return out


def with_descriptors(fm: FeatureMap, points: np.ndarray, rows: np.ndarray) -> FeatureMap:
    """`fm` with the pixels that show `points` holding their `rows` of descriptors (a point
    listed twice: its first row)."""
    if fm.sift is None or not len(points):
        return fm
    order = np.argsort(points, kind="stable")
    flat = fm.point_index.ravel()
    pixels = np.flatnonzero(flat >= 0)
    at = np.searchsorted(points[order], flat[pixels]).clip(0, len(points) - 1)
    hit = points[order][at] == flat[pixels]
    sift = fm.sift.reshape(-1, fm.sift.shape[-1]).copy()
    sift[pixels[hit]] = rows[order[at[hit]]]
    return replace(fm, sift=sift.reshape(fm.sift.shape))


def _drop_pages(sfm: SfmMap) -> None:
    """Release the pages a view read of a spilled map: each row read at random maps its
    64 KiB neighbourhood, so a few views would otherwise hold most of the map again."""
    index = _chunks_of(sfm.xyz)  # built by this view's projection already: a lookup
    arrays = [sfm.xyz, sfm.descriptors, sfm.rgb]
    if index is not None:
        arrays += [index.xyz, index.order]
    for a in arrays:
        if a is not None:
            release(a)


def _scatter(
    values: np.ndarray | None, index: np.ndarray, pixel: np.ndarray, shape: tuple[int, int]
) -> np.ndarray | None:
    """Per-point rows of `values` laid onto the flat pixels `pixel`; zero elsewhere."""
    if values is None:
        return None
    rows = np.take(values, index, axis=0)  # take: twice as fast as fancy indexing on rows
    out = np.zeros((shape[0] * shape[1], values.shape[1]), values.dtype)
    _records(out)[pixel] = _records(rows)
    return out.reshape(*shape, values.shape[1])


def _records(rows: np.ndarray) -> np.ndarray:
    """A contiguous (n, w) array as n opaque records: scattering whole rows at once is faster."""
    return rows.view(np.dtype((np.void, rows.shape[1] * rows.itemsize))).ravel()


def render_image(sfm: SfmMap, image_id: int, size: int) -> FeatureMap:
    """Feature map at a registered image's own camera, centre-cropped to size×size."""
    image = sfm.images[image_id]
    camera = sfm.cameras[image.camera_id]
    crop = Crop.center(camera.width, camera.height, size)
    return render(sfm, camera, image.cam_from_world, crop)
