"""The fast paths agree exactly with straightforward references.

Rendering culls chunks outside the frustum and z-buffers only the points in the window; the
loader reads one descriptor blob at a time. Both must give what the simple methods give.
"""

from __future__ import annotations

import sqlite3
import tracemalloc
import types

import numpy as np
import pycolmap
import pytest
from conftest import EXAMPLE, make_map, map_source

from sfmaudit import database as db
from sfmaudit import render as rendering
from sfmaudit.errors import InputError
from sfmaudit.render import Crop, project, render
from sfmaudit.sfmmap import SfmMap, _descriptors, choose_track_elements, load_map

MODELS = [m for name, m in pycolmap.CameraModelId.__members__.items() if name != "INVALID"]
LAYERS = ("depth", "point_index", "sift", "rgb")


@pytest.fixture(autouse=True)
def small_chunks(monkeypatch):
    """Index even test-sized maps, in chunks of 8, so culling decides at the window's edges."""
    monkeypatch.setattr(rendering, "_CHUNK", 8)
    monkeypatch.setattr(rendering, "_MIN_INDEXED", 0)
    rendering._CHUNKS.clear()
    yield
    rendering._CHUNKS.clear()


def reference_render(sfm: SfmMap, camera, pose, crop: Crop) -> dict[str, np.ndarray]:
    """Every point projected, then one lexsort: per pixel the nearest, then the lowest index."""
    index, uv, z = project(sfm.xyz, camera, pose)
    x, y, inside = crop.pixels(uv)
    index, x, y, z = index[inside], x[inside], y[inside], z[inside]
    pixel = y * crop.out_w + x
    order = np.lexsort((index, z, pixel))
    first = np.ones(len(order), bool)
    first[1:] = pixel[order][1:] != pixel[order][:-1]
    keep = order[first]
    shape = (crop.out_h, crop.out_w)
    out = {
        "depth": np.zeros(shape, np.float32),
        "point_index": np.full(shape, -1, np.int64),
        "sift": np.zeros((*shape, 128), np.uint8),
        "rgb": np.zeros((*shape, 3), np.uint8),
    }
    yk, xk, ik = y[keep], x[keep], index[keep]
    out["depth"][yk, xk] = z[keep]
    out["point_index"][yk, xk] = ik
    out["sift"][yk, xk] = sfm.descriptors[ik]
    out["rgb"][yk, xk] = sfm.rgb[ik]
    return out


def map_of(xyz: np.ndarray, seed: int) -> SfmMap:
    """`xyz` with random colours and descriptors, one observation each, no cameras."""
    rng = np.random.default_rng(seed)
    m = len(xyz)
    return SfmMap(
        point3D_ids=np.arange(1, m + 1),
        xyz=xyz,
        rgb=rng.integers(0, 256, (m, 3), dtype=np.uint8),
        track_offsets=np.arange(m + 1),
        track_image_ids=np.ones(m, np.int64),
        track_point2D_idxs=np.arange(m),
        descriptors=rng.integers(0, 256, (m, 128), dtype=np.uint8),
        cameras={},
        images={},
    )


def random_map(seed: int, n: int = 6000) -> SfmMap:
    """A cloud around the origin: occluders, points behind every camera, exact duplicates."""
    rng = np.random.default_rng(seed)
    far = rng.uniform(-8, 8, (n, 3))
    near = far[: n // 3] * rng.uniform(0.3, 0.9, (n // 3, 1))  # on the same rays, in front
    dupes = far[rng.choice(n, n // 20, replace=False)]  # identical depths: the tie rule decides
    xyz = np.vstack([far, near, dupes])
    return map_of(xyz[rng.permutation(len(xyz))], seed)


def random_camera(model: pycolmap.CameraModelId, rng: np.random.Generator, wide: bool):
    """A 320x240 camera of `model`, wide-angle or not, with random distortion terms."""
    focal = 60.0 if wide else 250.0
    camera = pycolmap.Camera.create_from_model_id(1, model, focal, 320, 240)
    params = np.array(camera.params)
    extra = list(camera.extra_params_idxs())
    if model.name != "EQUIRECTANGULAR" and extra:
        params[extra] = rng.choice([0.01, 0.05, 0.15]) * rng.uniform(-1, 1, len(extra))
    centre = list(camera.principal_point_idxs())
    params[centre] += rng.uniform(-15, 15, len(centre))
    camera.params = params
    return camera


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A world-to-camera pose with its centre near the origin."""
    q = rng.normal(size=4)
    rotation = pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix()
    centre = rng.uniform(-1, 1, 3)
    return np.hstack([rotation, (-rotation @ centre)[:, None]])


def random_crop(rng: np.random.Generator, k: int) -> Crop:
    """Centre crops and off-centre, flipped windows."""
    if k % 3 == 0:
        return Crop.center(320, 240, 96)
    size = int(rng.integers(40, 120))
    x0 = int(rng.integers(0, 160 - size + 1))
    y0 = int(rng.integers(0, 120 - size + 1))
    return Crop.window(320, 240, 120, size, x0, y0, flip=bool(k % 2))


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_culled_render_equals_the_all_points_reference(model):
    sfm = random_map(int(model.value))
    rng = np.random.default_rng(100 + int(model.value))
    culled = 0
    for k in range(6):
        camera = random_camera(model, rng, wide=k % 2 == 1)
        pose, crop = random_pose(rng), random_crop(rng, k)
        fm = render(sfm, camera, pose, crop)
        expected = reference_render(sfm, camera, pose, crop)
        for layer in LAYERS:
            np.testing.assert_array_equal(getattr(fm, layer), expected[layer], err_msg=layer)
        planes = rendering._frustum(camera, pose, crop)
        chunks = rendering._chunks_of(sfm.xyz)
        culled += planes is not None and rendering._candidates(chunks, planes) is not None
    assert culled > 0 or model.name == "EQUIRECTANGULAR"


def test_point_mask_selects_the_same_points_as_a_smaller_map():
    sfm = random_map(7)
    rng = np.random.default_rng(7)
    mask = rng.random(sfm.num_points) < 0.4
    camera = random_camera(pycolmap.CameraModelId.OPENCV, rng, wide=False)
    pose, crop = random_pose(rng), Crop.center(320, 240, 128)
    fm = render(sfm, camera, pose, crop, point_mask=mask)
    rendering._CHUNKS.clear()
    small = type(sfm)(
        **{
            **sfm.__dict__,
            "xyz": sfm.xyz[mask],
            "rgb": sfm.rgb[mask],
            "descriptors": sfm.descriptors[mask],
        }
    )
    expected = reference_render(small, camera, pose, crop)
    expected["point_index"] = np.where(
        expected["point_index"] >= 0, np.flatnonzero(mask)[expected["point_index"]], -1
    )
    for layer in LAYERS:
        np.testing.assert_array_equal(getattr(fm, layer), expected[layer], err_msg=layer)


def test_duplicate_points_go_to_the_lowest_index_in_any_chunk_order():
    rng = np.random.default_rng(3)
    base = rng.uniform([-2, -2, 2], [2, 2, 6], (3000, 3))
    xyz = np.vstack([base[::-1], base])  # every point twice: same pixel, same depth
    sfm = map_of(xyz, 3)
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 200.0, 320, 240)
    fm = render(sfm, camera, np.eye(3, 4), Crop.center(320, 240, 240))
    shown = fm.point_index[fm.valid]
    assert len(shown) > 1000 and (shown < 3000).all()  # base[::-1] holds the lower indices


def _near_border_points(camera, crop: Crop, rng: np.random.Generator, n: int) -> np.ndarray:
    """Camera-frame points whose pixels lie within 3 px of the crop window's border (or inside)."""
    sx, sy = camera.width / crop.resized_w, camera.height / crop.resized_h
    u0, u1 = crop.x0 * sx, (crop.x0 + crop.out_w) * sx
    v0, v1 = crop.y0 * sy, (crop.y0 + crop.out_h) * sy
    t = rng.random(n)
    side = rng.integers(0, 5, n)
    jitter = rng.uniform(-3, 3, n)
    u = np.select([side == 0, side == 1], [u0 + jitter, u1 + jitter], u0 + t * (u1 - u0))
    v = np.select([side == 2, side == 3], [v0 + jitter, v1 + jitter], v0 + t * (v1 - v0))
    interior = side == 4
    u[interior] = rng.uniform(u0, u1, interior.sum())
    v[interior] = rng.uniform(v0, v1, interior.sum())
    plane = camera.cam_from_img(np.column_stack([u, v]))
    plane = plane[np.isfinite(plane).all(axis=1)]
    depth = rng.uniform(0.01, 20, (len(plane), 1))
    return np.column_stack([plane, np.ones(len(plane))]) * depth


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_culling_never_drops_a_point_that_lands_in_the_window(model):
    rng = np.random.default_rng(int(model.value))
    for k in range(8):
        camera = random_camera(model, rng, wide=k % 2 == 0)
        if k >= 6:  # strong distortion: the bounds must fall back, never cut
            params = np.array(camera.params)
            extra = list(camera.extra_params_idxs())
            params[extra] = rng.uniform(-0.8, 0.8, len(extra))
            camera.params = params
        pose, crop = random_pose(rng), random_crop(rng, k)
        cam_points = _near_border_points(camera, crop, rng, 4000)
        world = (cam_points - pose[:, 3]) @ pose[:, :3]
        xyz = np.vstack([world, rng.uniform(-10, 10, (4000, 3))])
        index, uv, _ = project(xyz, camera, pose)
        _, _, inside = crop.pixels(uv)
        landed = index[inside]
        chunks = rendering._build_chunks(xyz)
        planes = rendering._frustum(camera, pose, crop)
        if planes is None:
            continue
        positions = rendering._candidates(chunks, planes)
        kept = chunks.order if positions is None else chunks.order[positions]
        assert np.isin(landed, kept).all(), (k, len(np.setdiff1d(landed, kept)))


def test_pinhole_culling_keeps_close_to_the_window():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-10, 10, (200_000, 3))
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 300.0, 640, 480)
    crop = Crop.center(640, 480, 128)
    chunks = rendering._build_chunks(xyz)
    positions = rendering._candidates(chunks, rendering._frustum(camera, np.eye(3, 4), crop))
    index, uv, _ = project(xyz, camera, np.eye(3, 4))
    landed = int(crop.pixels(uv)[2].sum())
    assert landed <= len(positions) < 1.5 * landed  # of 200 k points, half in front


def old_loader(path, sfm: SfmMap, seed: int) -> np.ndarray:
    """The loader before streaming: every image's table in memory, a loop over images."""
    by_name = db.read_images(path)
    to_db = {i: by_name[im.name].image_id for i, im in sfm.images.items()}
    tables = db.read_descriptors(path, set(to_db.values()))
    chosen = choose_track_elements(sfm.track_offsets, seed)
    out = np.zeros((len(chosen), 128), np.uint8)
    has_track = np.diff(sfm.track_offsets) > 0
    image_ids = sfm.track_image_ids[chosen[has_track]]
    kp_idxs = sfm.track_point2D_idxs[chosen[has_track]]
    rows = np.flatnonzero(has_track)
    for image_id in np.unique(image_ids):
        sel = image_ids == image_id
        out[rows[sel]] = tables[to_db[int(image_id)]][kp_idxs[sel]]
    return out


@pytest.mark.parametrize("seed", [0, 3])
def test_streamed_descriptors_equal_the_old_loader_on_the_example(seed, monkeypatch):
    expected = old_loader(EXAMPLE / "database.db", load_map(map_source(EXAMPLE), seed), seed)

    def refuse(*args, **kwargs):
        raise AssertionError("the loader must not read every table at once")

    monkeypatch.setattr(db, "read_descriptors", refuse)
    sfm = load_map(map_source(EXAMPLE), seed=seed)
    assert sfm.descriptors is not None and sfm.descriptors.any()
    np.testing.assert_array_equal(sfm.descriptors, expected)


def test_loader_holds_one_image_table_at_a_time(tmp_path):
    path = tmp_path / "database.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE images (image_id INTEGER PRIMARY KEY, name TEXT, camera_id INT)")
    conn.execute(
        "CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY, rows INT, cols INT, data BLOB)"
    )
    rng = np.random.default_rng(0)
    images, per_image = 40, 4000
    tables = rng.integers(0, 256, (images, per_image, 128), dtype=np.uint8)
    for i in range(images):
        conn.execute("INSERT INTO images VALUES (?, ?, 1)", (i + 1, f"{i}.jpg"))
        conn.execute(
            "INSERT INTO descriptors VALUES (?, ?, 128, ?)", (i + 1, per_image, tables[i].tobytes())
        )
    conn.commit()
    conn.close()
    n = 2000
    points = types.SimpleNamespace(
        track_offsets=np.arange(0, 2 * n + 1, 2),
        track_image_ids=rng.integers(1, images + 1, 2 * n),
        track_point2D_idxs=rng.integers(0, per_image, 2 * n),
    )
    names = {i + 1: f"{i}.jpg" for i in range(images)}
    tracemalloc.start()
    out, note = _descriptors(path, points, names, seed=4)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert note is None
    chosen = choose_track_elements(points.track_offsets, 4)
    expected = tables[points.track_image_ids[chosen] - 1, points.track_point2D_idxs[chosen]]
    np.testing.assert_array_equal(out, expected)
    # All tables: 20 MB. One table is 0.5 MB; the output and the grouping need well under 1 MB.
    assert peak < 4 * tables[0].nbytes, peak


@pytest.mark.parametrize(
    "sql, message",
    [
        ("UPDATE descriptors SET cols = 64 WHERE image_id = 2", "are not uint8 SIFT: "),
        ("DELETE FROM descriptors WHERE image_id = 2", "no descriptors for image '"),
        ("UPDATE descriptors SET rows = 3, data = substr(data, 1, 384)", "references keypoint"),
    ],
)
def test_streamed_loader_keeps_the_old_errors(tmp_path, sql, message):
    root = make_map(tmp_path / "m")
    conn = sqlite3.connect(root / "database.db")
    conn.execute(sql)
    conn.commit()
    conn.close()
    source = types.SimpleNamespace(
        origin=str(root),
        model_dir=root / "sparse" / "0",
        model_format="bin",
        database=root / "database.db",
        images_dir=None,
    )
    with pytest.raises(InputError, match=message):
        load_map(source)
