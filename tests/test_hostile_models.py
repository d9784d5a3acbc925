"""Hostile COLMAP models: truncation anywhere, absurd counts, degenerate cameras, bad names."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import load, make_map, tree_hash

from sfmaudit import colmap_io
from sfmaudit.cli import main
from sfmaudit.colmap_io import ImageArrays, read_images_bin, read_images_txt, read_model
from sfmaudit.errors import InputError, shorten
from sfmaudit.sfmmap import map_facts

MAX_LINE = 200
CAMERA = (1, 2, 320, 240, [300.0, 160.0, 120.0, 0.0])  # the synthetic map's SIMPLE_RADIAL
POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<i8")])


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """One binary map with photos and no database, copied by each test."""
    return make_map(tmp_path_factory.mktemp("hostile") / "project", photos=True, database=False)


@pytest.fixture
def root(base: Path, tmp_path: Path) -> Path:
    """A fresh copy of the base map."""
    return Path(shutil.copytree(base, tmp_path / "project"))


def _info(root: Path, *args: str):
    """`sfmaudit info ROOT` through click."""
    return CliRunner().invoke(main, ["info", *args, str(root)])


def _assert_one_line_error(result, named: str) -> str:
    """Exit 2, one short stderr line naming `named`, no traceback; the line."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sfmaudit: error: "), result.stderr
    assert named in lines[0] and len(lines[0]) < MAX_LINE, lines[0]
    assert "Traceback" not in result.output + result.stderr
    return lines[0]


def _cameras_bin(cameras: list[tuple]) -> bytes:
    """cameras.bin holding (camera_id, model_id, width, height, params) records."""
    out = [struct.pack("<Q", len(cameras))]
    for camera_id, model_id, width, height, params in cameras:
        out.append(struct.pack("<IiQQ", camera_id, model_id, width, height))
        out.append(np.asarray(params, "<f8").tobytes())
    return b"".join(out)


def _images_bin(images: ImageArrays) -> bytes:
    """images.bin holding `images`."""
    out = [struct.pack("<Q", len(images))]
    for k in range(len(images)):
        lo, hi = images.points2D_offsets[k : k + 2]
        pose = [*images.quaternions[k], *images.translations[k]]
        out.append(struct.pack("<I7dI", images.image_ids[k], *pose, images.camera_ids[k]))
        out.append(images.names[k] + b"\0" + struct.pack("<Q", hi - lo))
        rows = np.zeros(hi - lo, POINT2D)
        rows["x"], rows["y"] = images.points2D_xy[lo:hi].T
        rows["point3D_id"] = images.points2D_point3D_ids[lo:hi]
        out.append(rows.tobytes())
    return b"".join(out)


def _edit_images(root: Path, **changes) -> None:
    """Rewrite images.bin with some ImageArrays fields replaced."""
    path = root / "sparse/0/images.bin"
    images = read_images_bin(path)
    fields = {k: getattr(images, k) for k in ImageArrays.__dataclass_fields__}
    path.write_bytes(_images_bin(ImageArrays(**(fields | changes))))


def _image_boundaries(data: bytes) -> list[tuple[int, str]]:
    """Offsets of every field boundary of images.bin (and one inside each variable field)."""
    (n,) = struct.unpack_from("<Q", data)
    cuts, off = [(0, "count"), (4, "count"), (8, "image 1")], 8
    for i in range(n):
        name_end = data.index(b"\0", off + 64)
        (count,) = struct.unpack_from("<Q", data, name_end + 1)
        points = name_end + 9
        where = f"image {i + 1} of {n}"
        cuts += [(off + d, where) for d in (1, 4, 20, 36, 60, 62, 64)]
        cuts += [((off + 64 + name_end) // 2, where), (name_end, where), (name_end + 1, where)]
        cuts += [(name_end + 5, where), (points, where), (points + 24 * (count // 2) + 7, where)]
        off = points + 24 * count
        cuts += [(off - 1, where)]
    return cuts


def test_readers_agree_with_pycolmap(base):
    rec = pycolmap.Reconstruction(str(base / "sparse/0"))
    sfm = load(base)
    assert set(sfm.images) == set(rec.images)
    for image_id, image in rec.images.items():
        mine = sfm.images[image_id]
        assert (mine.name, mine.camera_id, mine.problem) == (image.name, image.camera_id, None)
        np.testing.assert_allclose(mine.cam_from_world, image.cam_from_world().matrix(), atol=1e-12)
        xy = np.array([p.xy for p in image.points2D])
        ids = [p.point3D_id if p.has_point3D() else -1 for p in image.points2D]
        np.testing.assert_allclose(mine.points2D_xy, xy, atol=1e-3)
        assert mine.points2D_xy.dtype == np.float32 and mine.points2D_point3D_ids.tolist() == ids
    assert {str(c) for c in sfm.cameras.values()} == {str(c) for c in rec.cameras.values()}


@pytest.mark.parametrize("batch", [7, 1 << 15])  # points3D.txt lines parsed at once
def test_text_and_binary_models_read_the_same(tmp_path, monkeypatch, batch):
    monkeypatch.setattr(colmap_io, "_TEXT_BATCH", batch)
    binary = read_model(make_map(tmp_path / "b", database=False) / "sparse/0", "bin")
    text = read_model(make_map(tmp_path / "t", database=False, fmt="txt") / "sparse/0", "txt")
    assert {str(c) for c in binary.cameras.values()} == {str(c) for c in text.cameras.values()}
    for field in ("image_ids", "camera_ids", "points2D_offsets", "points2D_point3D_ids"):
        assert np.array_equal(getattr(binary.images, field), getattr(text.images, field))
    np.testing.assert_allclose(binary.images.quaternions, text.images.quaternions, atol=1e-12)
    np.testing.assert_allclose(binary.images.points2D_xy, text.images.points2D_xy, atol=1e-3)
    assert binary.images.names == text.images.names
    points = [
        colmap_io.read_points3D(tmp_path / d / "sparse/0", f)
        for d, f in [("b", "bin"), ("t", "txt")]
    ]
    assert len(points[0].point3D_ids) > 3 * batch or batch > 1000  # several batches
    for field in ("point3D_ids", "rgb", "track_offsets", "track_image_ids", "track_point2D_idxs"):
        assert np.array_equal(getattr(points[0], field), getattr(points[1], field)), field
    np.testing.assert_allclose(points[0].xyz, points[1].xyz, rtol=1e-9)


def test_info_reports_the_new_facts(root):
    result = _info(root, "--json")
    assert result.exit_code == 0, result.output
    facts = json.loads(result.stdout)
    assert facts["model_format"] == "bin" and facts["unusable_images"] == 0
    assert facts["mean_observations_per_image"] == pytest.approx(400.0)
    assert facts["mean_reprojection_error"] == pytest.approx(0.0, abs=1e-6)


def test_cameras_bin_cut_at_every_byte_is_refused(root):
    path = root / "sparse/0/cameras.bin"
    path.write_bytes(_cameras_bin([CAMERA, (2, 1, 640, 480, [500.0, 500.0, 320.0, 240.0])]))
    data = path.read_bytes()
    for cut in range(len(data)):
        path.write_bytes(data[:cut])
        line = _assert_one_line_error(_info(root), "cameras.bin")
        assert "truncated" in line, (cut, line)
    assert "camera 2 of 2 (parameters)" in line


def test_images_bin_cut_at_every_boundary_is_refused(root):
    path = root / "sparse/0/images.bin"
    data = path.read_bytes()
    before = tree_hash(root / "images")
    for cut, where in _image_boundaries(data):
        path.write_bytes(data[:cut])
        start = time.perf_counter()
        line = _assert_one_line_error(_info(root), "images.bin")
        # a file too short for its image count is refused before any record is read
        assert "truncated" in line and (where in line or "room for" in line), (cut, line)
        assert time.perf_counter() - start < 2, cut
    assert tree_hash(root / "images") == before


def _one_image(images: ImageArrays, name: bytes) -> ImageArrays:
    """The first image of `images` alone, renamed."""
    n = int(images.points2D_offsets[1])
    return ImageArrays(
        images.image_ids[:1],
        images.camera_ids[:1],
        images.quaternions[:1],
        images.translations[:1],
        [name],
        images.points2D_offsets[:2],
        images.points2D_xy[:n],
        images.points2D_point3D_ids[:n],
    )


@pytest.mark.parametrize("count", [6, 1])
def test_a_cut_inside_the_first_name_is_refused_at_once(root, count):
    path = root / "sparse/0/images.bin"
    if count == 1:  # room for the one record announced: the terminator check must catch it
        path.write_bytes(_images_bin(_one_image(read_images_bin(path), b"n" * 200)))
    path.write_bytes(path.read_bytes()[: 8 + 64 + (5 if count == 6 else 100)])
    tracemalloc.start()
    start = time.perf_counter()
    line = _assert_one_line_error(_info(root), "images.bin")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert "truncated" in line and ("image 1 of 1 (name" in line or count == 6)
    assert time.perf_counter() - start < 2 and peak < 20 * 2**20


def _set_u64(path: Path, offset: int, value: int) -> None:
    """Overwrite the uint64 at `offset` of `path`."""
    data = bytearray(path.read_bytes())
    struct.pack_into("<Q", data, offset, value)
    path.write_bytes(bytes(data))


def _first_points2D_count(root: Path) -> int:
    """Offset of the points2D count of the first image in images.bin."""
    return (root / "sparse/0/images.bin").read_bytes().index(b"\0", 8 + 64) + 1


@pytest.mark.parametrize(
    "file,offset",
    [
        ("images.bin", _first_points2D_count),
        ("images.bin", 0),
        ("cameras.bin", 0),
        ("points3D.bin", 0),
        ("points3D.bin", 8 + 43),  # the first point's track length
    ],
    ids=["points2D", "images", "cameras", "points3D", "track"],
)
@pytest.mark.parametrize("value", [2**40, 2**64 - 1])
def test_absurd_counts_are_refused_without_allocating(root, file, offset, value):
    at = offset(root) if callable(offset) else offset
    _set_u64(root / "sparse/0" / file, at, value)
    tracemalloc.start()
    start = time.perf_counter()
    _assert_one_line_error(_info(root), file)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert time.perf_counter() - start < 2 and peak < 20 * 2**20


@pytest.mark.parametrize("model_id", [99, -1, 2**31 - 1])
def test_an_unknown_camera_model_is_refused(root, model_id):
    (root / "sparse/0/cameras.bin").write_bytes(_cameras_bin([(1, model_id, 320, 240, [])]))
    line = _assert_one_line_error(_info(root), "cameras.bin")
    assert f"unknown camera model id {model_id}" in line


@pytest.mark.parametrize("file", ["cameras.bin", "images.bin", "points3D.bin"])
def test_trailing_bytes_are_refused(root, file):
    path = root / "sparse/0" / file
    path.write_bytes(path.read_bytes() + b"\0" * 3)
    assert "3 trailing bytes" in _assert_one_line_error(_info(root), file)


def test_duplicate_and_dangling_ids_are_refused(root):
    cameras = root / "sparse/0/cameras.bin"
    cameras.write_bytes(_cameras_bin([CAMERA, CAMERA]))
    assert "duplicate camera_id 1" in _assert_one_line_error(_info(root), "cameras.bin")
    cameras.write_bytes(_cameras_bin([CAMERA]))
    ids = read_images_bin(root / "sparse/0/images.bin").image_ids
    _edit_images(root, image_ids=np.r_[ids[:-1], ids[0]])
    assert "duplicate image_id" in _assert_one_line_error(_info(root), "images.bin")
    _edit_images(root, image_ids=ids, camera_ids=np.r_[ids[:-1] * 0 + 1, 7])
    line = _assert_one_line_error(_info(root), "images.bin")
    assert "camera_id 7, absent from cameras.bin" in line


def test_a_track_to_a_missing_keypoint_is_refused(root):
    images = read_images_bin(root / "sparse/0/images.bin")
    offsets = images.points2D_offsets.copy()
    offsets[1:] = offsets[1:] - np.arange(1, len(offsets))  # every image loses its last keypoint
    keep = np.ones(offsets[-1] + len(images), bool)
    keep[images.points2D_offsets[1:] - 1] = False
    _edit_images(
        root,
        points2D_offsets=offsets,
        points2D_xy=images.points2D_xy[keep],
        points2D_point3D_ids=images.points2D_point3D_ids[keep],
    )
    assert "a track refers to keypoint" in _assert_one_line_error(_info(root), "points3D.bin")


BAD_CAMERAS = {
    "width 0": (1, 2, 0, 240, CAMERA[4]),
    "height 0": (1, 2, 320, 0, CAMERA[4]),
    "huge": (1, 2, 2**62, 240, CAMERA[4]),
    "focal 0": (1, 2, 320, 240, [0.0, 160.0, 120.0, 0.0]),
    "focal -1": (1, 2, 320, 240, [-1.0, 160.0, 120.0, 0.0]),
    "focal nan": (1, 2, 320, 240, [np.nan, 160.0, 120.0, 0.0]),
    "focal inf": (1, 2, 320, 240, [np.inf, 160.0, 120.0, 0.0]),
    "distortion nan": (1, 2, 320, 240, [300.0, 160.0, 120.0, np.nan]),
    "pinhole fy 0": (1, 1, 320, 240, [300.0, 0.0, 160.0, 120.0]),
}


@pytest.mark.parametrize("camera", BAD_CAMERAS.values(), ids=BAD_CAMERAS.keys())
def test_a_camera_that_cannot_project_costs_its_images(root, camera):
    (root / "sparse/0/cameras.bin").write_bytes(_cameras_bin([camera]))
    result = _info(root, "--json")
    assert result.exit_code == 0, result.output
    facts = json.loads(result.stdout)
    assert facts["unusable_images"] == 6 == facts["registered_images"]
    assert facts["attributes"]["photos"] == 0
    (note,) = [n for n in facts["notes"] if "cannot be attacked" in n]
    assert "6 of 6" in note and "camera 1" in note and len(note) < MAX_LINE
    sfm = load(root)
    assert all(im.problem and "camera 1" in im.problem for im in sfm.images.values())


@pytest.mark.parametrize("camera", ["width 0", "focal 0", "focal nan", "focal -1"])
def test_a_scan_of_a_map_whose_cameras_cannot_project_never_passes(root, tmp_path, camera):
    (root / "sparse/0/cameras.bin").write_bytes(_cameras_bin([BAD_CAMERAS[camera]]))
    out = tmp_path / "report"
    args = ["scan", str(root), "-o", str(out), "--size", "64", "-q", "--jobs", "1", "--no-reid"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["verdict"] == "unscored" and summary["aggregate"]["scored"] == 0
    registered = [c for c in summary["cameras"] if c["kind"] != "virtual"]
    assert registered and all(c["kind"] == "unusable" for c in registered)
    assert all("camera 1" in c["note"] for c in registered)


def test_one_bad_camera_costs_only_its_images(root):
    bad = (2, 1, 640, 480, [0.0, 500.0, 320.0, 240.0])
    (root / "sparse/0/cameras.bin").write_bytes(_cameras_bin([CAMERA, bad]))
    images = read_images_bin(root / "sparse/0/images.bin")
    _edit_images(root, camera_ids=np.r_[2, images.camera_ids[1:]])
    sfm = load(root)
    first = min(sfm.images)
    assert sfm.images[first].problem == "camera 2 has focal length 0"
    assert sfm.photo_path(sfm.images[first]) is None
    assert all(im.problem is None for i, im in sfm.images.items() if i != first)
    assert map_facts(sfm)["attributes"]["photos"] == 5


def test_a_non_finite_pose_costs_its_image(root):
    images = read_images_bin(root / "sparse/0/images.bin")
    quaternions, translations = images.quaternions.copy(), images.translations.copy()
    quaternions[0] = 0.0
    translations[1, 2] = np.nan
    _edit_images(root, quaternions=quaternions, translations=translations)
    sfm = load(root)
    bad = [sfm.images[i] for i in images.image_ids[:2]]
    assert all(im.problem == "pose is not finite" and im.cam_from_world is None for im in bad)
    assert sum(im.problem is None for im in sfm.images.values()) == 4


HOSTILE_NAMES = {
    "x" * 5000 + ".jpg": "name of 5004 bytes",
    b"\xff\xfe photo.jpg": "not valid UTF-8",
    "../../../etc/passwd": "leaves the photo folder",
    "/etc/passwd": "leaves the photo folder",
    "": "empty name",
}


def test_hostile_names_cost_only_their_image(root):
    images = read_images_bin(root / "sparse/0/images.bin")
    raw = [n if isinstance(n, bytes) else n.encode() for n in HOSTILE_NAMES]
    _edit_images(root, names=raw + images.names[len(raw) :])
    result = _info(root, "--json")
    assert result.exit_code == 0, result.output
    facts = json.loads(result.stdout)
    assert facts["unusable_images"] == len(raw) and facts["attributes"]["photos"] == 6 - len(raw)
    assert all(len(note) < MAX_LINE and "\n" not in note for note in facts["notes"])
    plain = _info(root)
    assert plain.exit_code == 0 and max(map(len, plain.output.splitlines())) < MAX_LINE
    sfm = load(root)
    for image_id, want in zip(images.image_ids, HOSTILE_NAMES.values(), strict=False):
        image = sfm.images[int(image_id)]
        assert want in image.problem and sfm.photo_path(image) is None
    assert sfm.images[int(images.image_ids[1])].name == "\ufffd\ufffd photo.jpg"


def test_a_name_with_control_characters_is_a_legal_file_name_and_is_attacked(root):
    images = read_images_bin(root / "sparse/0/images.bin")
    _edit_images(root, names=[b"two\nlines \x1b[31m.jpg", *images.names[1:]])
    sfm = load(root)
    assert sfm.images[int(images.image_ids[0])].problem is None
    plain = _info(root)  # printed escaped: a name must not steer the terminal
    assert plain.exit_code == 0 and "\x1b" not in plain.output


def test_a_map_with_no_usable_image_still_loads(root):
    images = read_images_bin(root / "sparse/0/images.bin")
    _edit_images(root, names=[b"\xff"] * len(images))
    result = _info(root, "--json")
    assert result.exit_code == 0 and json.loads(result.stdout)["unusable_images"] == 6


def test_error_lines_stay_short_whatever_the_input():
    name = "n" * 5000
    err = InputError("/data/map/database.db", f"image '{name}' of the model is not in the database")
    assert len(str(err)) < MAX_LINE and str(err).endswith("of the model is not in the database")
    long_path = "/data/" + "d" * 400 + "/images.bin"
    err = InputError(long_path, f"image '{name}' of the model is not in the database")
    assert len(str(err)) < 250 and err.path == long_path and "/images.bin: image 'nn" in str(err)
    assert "\n" not in str(InputError("a\nb", "c\nd"))
    assert shorten("abcdefghij", 5) == "ab…ij" and shorten("short") == "short"


def _text_map(tmp_path: Path) -> Path:
    """A text-format map without a database."""
    return make_map(tmp_path / "text", database=False, fmt="txt")


def test_text_models_name_the_bad_line(tmp_path):
    root = _text_map(tmp_path)
    cameras, images = root / "sparse/0/cameras.txt", root / "sparse/0/images.txt"
    original = cameras.read_text()
    cameras.write_text(original.replace("SIMPLE_RADIAL 320 240 300", "SIMPLE_RADIAL 320 240 x"))
    assert "line 4" in _assert_one_line_error(_info(root), "cameras.txt")
    cameras.write_text(original.replace("SIMPLE_RADIAL", "NO_SUCH_MODEL"))
    assert "unknown camera model" in _assert_one_line_error(_info(root), "cameras.txt")
    cameras.write_text(original.replace(" 0\n", "\n"))
    assert "takes 4 parameters, got 3" in _assert_one_line_error(_info(root), "cameras.txt")
    cameras.write_text(original)
    lines = images.read_bytes().splitlines(keepends=True)
    images.write_bytes(b"".join(lines[:-2]))  # the last image gone: the header says 6
    assert "header says 6 images, found 5" in _assert_one_line_error(_info(root), "images.txt")
    images.write_bytes(b"".join(lines[:-1]))  # a pose line without its POINTS2D line
    assert "no POINTS2D line" in _assert_one_line_error(_info(root), "images.txt")
    images.write_bytes(b"".join(lines[:-1]) + lines[-1][:-9] + b"\n")
    assert "not (X, Y, POINT3D_ID) triples" in _assert_one_line_error(_info(root), "images.txt")


def test_a_bad_points3D_line_is_named_in_any_batch(tmp_path, monkeypatch):
    monkeypatch.setattr(colmap_io, "_TEXT_BATCH", 5)
    path = _text_map(tmp_path) / "sparse/0/points3D.txt"
    lines = path.read_bytes().splitlines(keepends=True)
    first = next(i for i, line in enumerate(lines) if not line.startswith(b"#"))
    n = len(lines) - first
    assert n > 12
    k = first + 11  # in the third batch
    fields = lines[k].split()
    for bad, problem in [
        (fields[:7], "wrong number of fields"),
        ([fields[0], b"x", *fields[2:]], "could not convert"),
        ([b"9" * 30, *fields[1:]], "out of range"),
    ]:
        path.write_bytes(b"".join([*lines[:k], b" ".join(bad) + b"\n", *lines[k + 1 :]]))
        with pytest.raises(InputError, match=f"line {k + 1}: .*{problem}"):
            colmap_io.read_points3D_txt(path)
    # Runs of spaces and Windows line ends parse as COLMAP's own output does.
    spaced = [line.replace(b" ", b"  ").replace(b"\n", b"\r\n") for line in lines]
    path.write_bytes(b"".join(spaced))
    assert len(colmap_io.read_points3D_txt(path).point3D_ids) == n


def test_text_models_mark_bad_names_and_cameras(tmp_path):
    root = _text_map(tmp_path)
    images = root / "sparse/0/images.txt"
    data = images.read_bytes()
    images.write_bytes(data.replace(b"camera000001_frame000000.png", b"\xff\xfe.png"))
    cameras = root / "sparse/0/cameras.txt"
    cameras.write_text(cameras.read_text().replace("320 240 300", "320 240 nan"))
    sfm = load(root)
    problems = [im.problem for _, im in sorted(sfm.images.items())]
    assert problems[0] == "name is not valid UTF-8"
    assert problems[1:] == ["camera 1 has non-finite parameters"] * 5
    parsed = read_images_txt(images)
    assert parsed.names[0] == b"\xff\xfe.png" and len(parsed) == 6


def test_onnxruntime_sessions_leave_no_telemetry_files(tmp_path):
    onnx = pytest.importorskip("onnx")
    helper, tensor = onnx.helper, onnx.TensorProto
    graph = helper.make_graph(
        [helper.make_node("Relu", ["x"], ["y"])],
        "tiny",
        [helper.make_tensor_value_info("x", tensor.FLOAT, [1, 2])],
        [helper.make_tensor_value_info("y", tensor.FLOAT, [1, 2])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, tmp_path / "tiny.onnx")
    tmp, home = tmp_path / "tmp", tmp_path / "home"
    tmp.mkdir(), home.mkdir()
    code = (
        "import sys, numpy as np; from pathlib import Path; "
        "from sfmaudit.cascade import ort_session; "
        "s = ort_session(Path(sys.argv[1]), 1); "
        "print(s.run(None, {'x': np.array([[-1.0, 2.0]], np.float32)})[0].tolist())"
    )
    env = {k: v for k, v in os.environ.items() if k != "ORT_DISABLE_TELEMETRY"}
    env |= {"TMPDIR": str(tmp), "HOME": str(home), "XDG_CACHE_HOME": str(home / ".cache")}
    done = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "tiny.onnx")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[[0.0, 2.0]]"
    assert list(tmp.iterdir()) == [] and list(home.iterdir()) == []


@pytest.mark.parametrize(
    "args",
    [["fit", "{d}/cache", "{d}/run"], ["export", "{d}/x.pt"], ["compact", "{d}/x.pt", "{d}/y.pt"]],
    ids=lambda a: a[0],
)
def test_train_commands_without_torch_exit_2_with_one_line(tmp_path, monkeypatch, args):
    (tmp_path / "x.pt").write_bytes(b"not a checkpoint")
    for name in [
        m for m in sys.modules if m.startswith("sfmaudit.train.") and m != "sfmaudit.train.cli"
    ]:
        monkeypatch.delitem(sys.modules, name)  # imported by earlier tests: make them import again
    monkeypatch.setitem(sys.modules, "torch", None)
    result = CliRunner().invoke(main, ["train", *[a.format(d=tmp_path) for a in args]])
    line = _assert_one_line_error(result, "torch")
    assert f"sfmaudit train {args[0]}" in line and "pip install" in line


def test_a_bad_name_missing_from_the_database_costs_only_that_image(tmp_path):
    root = make_map(tmp_path / "db", num_points=300, photos=True)
    images = read_images_bin(root / "sparse/0/images.bin")
    _edit_images(root, names=[b"\xff\xfe bad.jpg", *images.names[1:]])
    sfm = load(root)
    assert sfm.descriptors is not None
    assert sfm.images[int(images.image_ids[0])].problem == "name is not valid UTF-8"
