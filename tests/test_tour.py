"""`sfmaudit tour` and `scan --tour`: the camera path, the frames, the video, the report."""

from __future__ import annotations

import importlib.util
import json
import os
import struct
import subprocess
import sys
import types
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import EXAMPLE, REPO, load, make_map, run_cli, tree_hash

from sfmaudit import path as tour_path
from sfmaudit import tour as tour_mod
from sfmaudit.sfmmap import MapImage

imageio = pytest.importorskip("imageio.v2")
pytest.importorskip("imageio_ffmpeg")

ROOM = pytest.mark.skipif(not EXAMPLE.is_dir(), reason="examples/room not generated")
FAST = ("--size", "64", "--threads", "1", "--jobs", "1", "-q")  # interpolation: no models


def _frames(video: Path) -> list[np.ndarray]:
    """Every frame of a video, decoded by imageio's ffmpeg."""
    with imageio.get_reader(str(video), "ffmpeg") as reader:
        return [np.asarray(f) for f in reader]


def _change(frames: list[np.ndarray], gap: int) -> float:
    """Mean absolute difference of frames `gap` apart, in [0, 1]."""
    pairs = zip(frames[:-gap], frames[gap:], strict=True)
    return float(np.mean([np.abs(a / 255 - b / 255).mean() for a, b in pairs]))


@pytest.fixture(scope="module")
def room_tour(tmp_path_factory) -> tuple[Path, dict, dict]:
    """A 9-frame tour of the room along its cameras: (video, tour.json, the room's hash)."""
    out = tmp_path_factory.mktemp("tour") / "tour.mp4"
    before = tree_hash(EXAMPLE)
    run = run_cli("tour", EXAMPLE, "-o", out, *FAST, "--frames", "9", "--between", "4")
    assert run.code == 0, run.err
    assert run.out.startswith(f"wrote {out}: 9 frames")
    return out, json.loads(out.with_suffix(".json").read_text()), before


# ---------------------------------------------------------------- the video


@ROOM
def test_the_room_tour_is_a_playable_video_steadier_than_its_path(room_tour):
    video, record, _ = room_tour
    frames = _frames(video)
    assert len(frames) == 9 == record["count"]
    assert frames[0].shape == (64, 86, 3)  # 640x480 at a short side of 64, whole frame
    assert record["size"] == [86, 64]
    # Consecutive frames are near each other on the path; frames far apart are not.
    assert _change(frames, 1) < _change(frames, 4)
    assert record["flicker"]["shown"]["ratio"] < 1


@ROOM
def test_registered_frames_are_scored_and_virtual_ones_are_not(room_tour):
    _, record, _ = room_tour
    kinds = [f["kind"] for f in record["frames"]]
    assert kinds == ["registered", "virtual", "virtual", "virtual"] * 2 + ["registered"]
    scored = [f for f in record["frames"] if f["leak"] is not None]
    assert [f["index"] for f in scored] == [0, 4, 8] and record["scored"] == 3
    assert [f["camera"] for f in scored] == ["view_000.jpg", "view_012.jpg", "view_023.jpg"]
    assert all(f["attack"] == "interpolation" for f in record["frames"])  # no models here
    assert all(f["camera"] is None for f in record["frames"] if f["kind"] == "virtual")


@ROOM
def test_a_tour_never_writes_its_input(room_tour):
    assert tree_hash(EXAMPLE) == room_tour[2]


@ROOM
def test_orbit_circles_the_densest_points(tmp_path):
    out = tmp_path / "orbit.mp4"
    run = run_cli("tour", EXAMPLE, "-o", out, *FAST, "--path", "orbit", "--frames", "6")
    assert run.code == 0, run.err
    frames = _frames(out)
    assert len(frames) == 6 and frames[0].shape == (64, 86, 3)
    record = json.loads((tmp_path / "orbit.json").read_text())
    assert {f["kind"] for f in record["frames"]} == {"virtual"}
    assert record["scored"] == 0
    centres = np.array([f["centre"] for f in record["frames"]])
    middle = centres.mean(axis=0)
    radii = np.linalg.norm(centres - middle, axis=1)
    assert np.ptp(radii) < 1e-3 * radii.mean()  # one circle
    assert all(f.std() > 5 for f in frames)  # the points are in view, not a blank frame


@ROOM
def test_side_by_side_shows_each_variant_and_the_photo(tmp_path):
    out = tmp_path / "sbs.mp4"
    run = run_cli(
        "tour", EXAMPLE, "-o", out, *FAST, "--frames", "5", "--compare-strips", "color,keypoints"
    )
    assert run.code == 0, run.err
    frames = _frames(out)
    # Baseline, no colour, no keypoints, the photo: four panels under an 18-pixel label band.
    assert len(frames) == 5 and frames[0].shape == (64 + 18, 4 * 86, 3)
    record = json.loads((tmp_path / "sbs.json").read_text())
    assert record["variants"] == ["unstripped", "no color", "no keypoints"]
    first = record["frames"][0]
    assert [v["label"] for v in first["variants"]] == record["variants"]
    assert all(v["leak"] is not None for v in first["variants"])
    # The photo panel of a registered frame is the photo; a virtual frame's is a dark panel.
    photo = cv2.cvtColor(cv2.imread(str(EXAMPLE / "images" / "view_000.jpg")), cv2.COLOR_BGR2RGB)
    photo = cv2.resize(photo, (86, 64), interpolation=cv2.INTER_AREA)
    assert np.abs(frames[0][18:, 3 * 86 :].astype(float) - photo).mean() < 12
    assert frames[1][18:, 3 * 86 :].mean() < 45
    # Without colour the variant's panel differs from the baseline's.
    assert np.abs(frames[1][18:, :86].astype(float) - frames[1][18:, 86:172]).mean() > 3


@ROOM
def test_gif_and_webp_are_written_when_asked(tmp_path):
    pytest.importorskip("PIL")
    for name in ("tour.gif", "tour.webp"):
        out = tmp_path / name
        assert run_cli("tour", EXAMPLE, "-o", out, *FAST, "--frames", "3").code == 0
        from PIL import Image

        with Image.open(out) as image:
            assert image.n_frames == 3 and image.size == (86, 64)


@ROOM
def test_without_ffmpeg_an_mp4_falls_back_to_gif_or_names_the_extra(tmp_path, monkeypatch):
    have = {"PIL": True, "imageio_ffmpeg": False}
    pillow = importlib.util.find_spec("PIL") is not None
    monkeypatch.setattr(tour_mod, "_has", lambda module: have[module])
    if pillow:
        run = run_cli("tour", EXAMPLE, "-o", tmp_path / "t.mp4", *FAST, "--frames", "2")
        assert run.code == 0, run.err
        assert (tmp_path / "t.gif").is_file() and not (tmp_path / "t.mp4").exists()
    have["PIL"] = False
    run = run_cli("tour", EXAMPLE, "-o", tmp_path / "u.mp4", *FAST, "--frames", "2")
    assert run.code == 2
    assert (run.out + run.err).strip().splitlines() == [
        f"sfmaudit: error: {tmp_path / 'u.mp4'}: writing .mp4 needs ffmpeg (imageio-ffmpeg): "
        'pip install -e ".[tour]"'
    ]


# ---------------------------------------------------------------- bounds and bad input


def _many_cameras(root: Path, cameras: int) -> Path:
    """A project of `cameras` registered images (synthetic poses), no photos or database."""
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_points3D, options.num_rigs, options.num_frames_per_rig = 400, 1, cameras
    options.camera_width, options.camera_height = 320, 240
    rec = pycolmap.synthesize_dataset(options, None)
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    return root


def test_frames_bound_a_map_of_many_cameras(tmp_path):
    root = _many_cameras(tmp_path / "many", 400)
    out = tmp_path / "t.mp4"
    run = run_cli("tour", root, "-o", out, *FAST, "--frames", "5")
    assert run.code == 0, run.err
    assert len(_frames(out)) == 5
    record = json.loads(out.with_suffix(".json").read_text())
    # Five frames cannot stop at 400 cameras: the first and last in capture order, between.
    cameras = [f["camera"] for f in record["frames"] if f["kind"] == "registered"]
    assert cameras == ["camera000001_frame000000.png", "camera000001_frame000399.png"]


def test_bad_input_is_one_line(tmp_path):
    root = make_map(tmp_path / "map", num_points=200, database=False)
    cases = [
        (root / "sparse" / "tour.mp4", "the tour must not be written inside the input map"),
        (tmp_path, "is a folder: give the video's file name, e.g. tour.mp4"),
        (tmp_path / "tour.avi", "a tour is written as .mp4, .webm, .gif, .webp; got '.avi'"),
    ]
    for out, problem in cases:
        run = run_cli("tour", root, "-o", out, *FAST, "--frames", "2")
        assert run.code == 2
        assert (run.out + run.err).strip().splitlines() == [f"sfmaudit: error: {out}: {problem}"]
    run = run_cli("tour", root, "-o", tmp_path / "t.mp4", *FAST, "--compare-strips", "colr")
    assert run.code == 2 and "unknown strip 'colr'" in run.err


def test_a_map_without_poses_tours_only_as_an_orbit(tmp_path):
    from sfmaudit import api
    from sfmaudit.errors import InputError

    sfm = load(make_map(tmp_path / "map", num_points=200, database=False))
    images = {i: replace(im, cam_from_world=None) for i, im in sfm.images.items()}
    unposed = replace(sfm, images=images)
    with pytest.raises(InputError, match="no registered camera to follow.*--path orbit"):
        api.tour(unposed, tmp_path / "t.mp4", frames=2, size=64, threads=1)
    record = api.tour(unposed, tmp_path / "o.mp4", frames=2, size=64, threads=1, path="orbit")
    assert record["count"] == 2


# ---------------------------------------------------------------- the path


def test_keyframes_spread_over_the_cameras_and_land_on_frames():
    assert tour_path.keyframes(24, 93, 4).tolist() == list(range(24))
    assert tour_path.keyframes(1000, 5, 4).tolist() == [0, 999]
    # 21 frames, 4 per step: six cameras spread over the thousand, one every fourth frame.
    assert tour_path.keyframes(1000, 21, 4).tolist() == [0, 200, 400, 599, 799, 999]
    assert tour_path.key_frames(6, 21).tolist() == [0, 4, 8, 12, 16, 20]
    assert tour_path.key_frames(7, 21).tolist() == [0, 3, 7, 10, 13, 17, 20]
    assert tour_path.keyframes(1, 5).tolist() == [0]


def test_the_path_passes_through_its_cameras_and_stays_smooth(tmp_path):
    sfm = load(make_map(tmp_path / "map", num_points=300, database=False))
    views, note = tour_path.camera_path(sfm, None, between=5)
    images = sorted(sfm.images.values(), key=lambda im: im.name)
    assert len(views) == (len(images) - 1) * 5 + 1 and "6 of 6 registered cameras" in note
    for k, im in enumerate(images):
        assert views[5 * k].image_id == im.image_id
        assert np.array_equal(views[5 * k].cam_from_world, im.cam_from_world)
    centres = np.array([v.describe()["centre"] for v in views])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert steps.max() < 3 * np.median(steps)  # no jump along the way
    for v in views:
        rotation = v.cam_from_world[:, :3]
        assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
        assert np.isclose(np.linalg.det(rotation), 1)


def _with_exif(jpeg: bytes, when: str) -> bytes:
    """A JPEG with an APP1 Exif block holding DateTimeOriginal `when` (little-endian TIFF)."""
    value = when.encode() + b"\x00"
    exif_at = 8 + 2 + 12 + 4  # after the header and IFD0's one entry
    ifd0 = struct.pack("<HHHII", 1, 0x8769, 4, 1, exif_at) + struct.pack("<I", 0)
    exif = struct.pack("<HHHII", 1, 0x9003, 2, len(value), exif_at + 18) + struct.pack("<I", 0)
    app1 = b"Exif\x00\x00II*\x00" + struct.pack("<I", 8) + ifd0 + exif + value
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def test_capture_order_is_exif_time_when_every_photo_has_it(tmp_path):
    ok, jpeg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    times = {"a.jpg": "2024:05:01 10:00:02", "b.jpg": "2024:05:01 10:00:01", "c.jpg": None}
    for name, when in times.items():
        data = jpeg.tobytes()
        (tmp_path / name).write_bytes(data if when is None else _with_exif(data, when))
    assert tour_path.exif_time(tmp_path / "a.jpg") == "2024:05:01 10:00:02"
    assert tour_path.exif_time(tmp_path / "c.jpg") is None
    pose = np.hstack([np.eye(3), np.zeros((3, 1))])

    def fake(names):
        images = {i: MapImage(i, n, 1, pose) for i, n in enumerate(names)}
        return types.SimpleNamespace(images=images, photo_path=lambda im: tmp_path / im.name)

    order, how = tour_path.capture_order(fake(["a.jpg", "b.jpg"]))
    assert [im.name for im in order] == ["b.jpg", "a.jpg"] and how == "EXIF DateTimeOriginal"
    order, how = tour_path.capture_order(fake(["a.jpg", "c.jpg", "b.jpg"]))
    assert [im.name for im in order] == ["a.jpg", "b.jpg", "c.jpg"] and how == "name"
    assert tour_path._natural("view_10") > tour_path._natural("view_9")


# ---------------------------------------------------------------- frames


def _attack(name, family, setting, attrs=()):
    """A stand-in attack: only what `preference` reads."""
    return types.SimpleNamespace(
        name=name, family=family, setting=setting, kind="attack", attrs=attrs
    )


def test_frames_without_a_photo_prefer_patches_then_the_own_cascade():
    own = _attack("cascade zDC", "cascade", "paper", ("z", "D", "C"))
    attacks_source = _attack("patches zDC+K", "patches", "release", ("z", "D", "C"))
    attacks = (
        own,
        _attack("interpolation", "interpolation", "paper"),
        _attack("cascade zD", "cascade", "paper", ("z", "D")),
        attacks_source,
        _attack("patches zD+K", "patches", "release", ("z", "D")),
        _attack("patches zD+K, colour of cascade zDC", "composite", "release"),
        _attack("patches zD+G", "geometry", "paper", ("z", "D")),
        types.SimpleNamespace(name="grey", family="grey", setting="paper", kind="reference"),
        # The patch RefineNet over the first release attack: it goes before what it reads.
        types.SimpleNamespace(
            name="cascade zDC+K", family="patches", setting="release", kind="attack",
            attrs=("z", "D", "C"), source=attacks_source,
        ),
    )  # fmt: skip
    names = [a.name for a in tour_mod.preference(attacks, registered=True)]
    assert names == [
        "cascade zDC+K",
        "patches zDC+K",
        "patches zD+K",
        "patches zD+K, colour of cascade zDC",
        "patches zD+G",
        "cascade zDC",
    ]
    names = [a.name for a in tour_mod.preference(attacks, registered=False)]
    assert names == ["patches zD+G", "cascade zDC"]  # a virtual frame has no keypoints


def _flicker(images: list[np.ndarray], blend: float) -> float:
    """Mean change between consecutive frames shown with `blend`."""
    steady, flicker = tour_mod.Steady(blend), tour_mod.Flicker(4)
    for image in images:
        flicker.add(steady(0, image))
    return flicker.result()["consecutive"]


def test_steady_damps_flicker_and_keeps_motion():
    rng = np.random.default_rng(0)
    scene = rng.integers(60, 200, (32, 32, 3)).astype(np.float32)
    noisy = [
        np.clip(scene + rng.normal(0, 4, scene.shape), 0, 255).astype(np.uint8) for _ in range(12)
    ]
    assert _flicker(noisy, 0.5) < 0.8 * _flicker(noisy, 0.0)
    # A jump (the scene moved) is shown as it is, not smeared with the frame before.
    steady = tour_mod.Steady(0.5)
    steady(0, np.zeros((8, 8, 3), np.uint8))
    assert steady(0, np.full((8, 8, 3), 200, np.uint8)).min() >= 199


@ROOM
def test_forked_workers_give_the_frames_of_one_job(tmp_path):
    one, two = tmp_path / "one.gif", tmp_path / "two.gif"
    args = ("--size", "64", "--threads", "1", "-q", "--frames", "4", "--blend", "0")
    assert run_cli("tour", EXAMPLE, "-o", one, *args, "--jobs", "1").code == 0
    # Forked workers only in a real process (click's runner would fork the test process).
    code = "from sfmaudit.cli import main; main()"
    done = subprocess.run(
        [sys.executable, "-c", code, "tour", str(EXAMPLE), "-o", str(two), *args, "--jobs", "2"],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert done.returncode == 0, done.stderr
    a, b = (json.loads(p.with_suffix(".json").read_text())["frames"] for p in (one, two))
    strip = [{k: v for k, v in f.items() if k != "seconds"} for f in a]
    assert strip == [{k: v for k, v in f.items() if k != "seconds"} for f in b]
    assert one.read_bytes() == two.read_bytes()


def test_the_api_returns_what_tour_json_holds(tmp_path):
    from sfmaudit import api

    root = make_map(tmp_path / "map", num_points=300, photos=True)
    record = api.tour(root, tmp_path / "t.webm", frames=3, size=64, threads=1)
    assert record == json.loads((tmp_path / "t.json").read_text())
    assert record["count"] == 3 and len(_frames(tmp_path / "t.webm")) == 3


# ---------------------------------------------------------------- in the scan report


CHROMIUM = Path(os.environ.get("CHROMIUM") or "/usr/bin/chromium")


@pytest.fixture(scope="module")
def toured(tmp_path_factory) -> Path:
    """A scan report of a small map with --tour."""
    base = tmp_path_factory.mktemp("toured")
    root = make_map(base / "map", num_points=300, photos=True)
    out = base / "report"
    run = run_cli("scan", root, "-o", out, "--size", "64", "--threads", "1", "-q", "--tour")
    assert run.code in (0, 1), run.err
    return out


def test_scan_tour_puts_a_video_and_full_size_images_in_the_report(toured):
    from test_report import _local_refs, _parse

    html = (toured / "report.html").read_text(encoding="utf-8")
    checker = _parse(html)
    assert checker.handlers == [] and "script" not in checker.tags
    assert 'src="tour.mp4"' in html and "<video" in html
    assert len(_frames(toured / "tour.mp4")) == tour_mod.REPORT_FRAMES
    record = json.loads((toured / "tour.json").read_text())
    assert record["fps"] == tour_mod.REPORT_FPS and record["size"][1] == tour_mod.SIZE
    assert record["scored"] == 6  # every camera of the map, each scored
    paths = {p.name for p in _local_refs(toured, checker)}
    summary = json.loads((toured / "summary.json").read_text())
    for camera in summary["cameras"]:
        thumbs = camera["thumbs"]
        for kind in ("recon", "photo", "reference"):
            full = toured / thumbs[f"{kind}_full"]
            assert full.name in paths  # linked from its thumbnail
            image = cv2.imread(str(full))
            assert image.shape[0] == 64 and image.shape[1] == 86  # the scan's size, whole frame
    assert f'href="{summary["cameras"][0]["thumbs"]["recon_full"]}"' in html


def test_full_size_images_are_off_without_tour(tmp_path):
    root = make_map(tmp_path / "map", num_points=200, photos=True)
    out = tmp_path / "r"
    run = run_cli("scan", root, "-o", out, "--size", "64", "--threads", "1", "-q")
    assert run.code in (0, 1), run.err
    assert not list((out / "thumbs").glob("*_full.png")) and not (out / "tour.mp4").exists()
    assert "<video" not in (out / "report.html").read_text(encoding="utf-8")


def _chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """Headless Chromium on local files only, as tests/test_report.py drives it."""
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--autoplay-policy=no-user-gesture-required",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--enable-logging=stderr",
        "--v=0",
    ]
    return subprocess.run(
        [str(CHROMIUM), *flags, *args], capture_output=True, text=True, timeout=120
    )


def test_full_size_views_and_the_video_open_in_headless_chromium(toured, tmp_path):
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail("chromium must be installed in CI (.ci/run installs it)")
        pytest.skip("chromium not installed")
    # The report with its <video> opens with no console line at all (it runs no script).
    shot = tmp_path / "report.png"
    page = (toured / "report.html").resolve().as_uri()
    done = _chromium(tmp_path, f"--screenshot={shot}", "--window-size=1280,1600", page)
    assert done.returncode == 0 and shot.stat().st_size > 20_000, done.stderr[-2000:]
    console = [
        line
        for line in done.stderr.splitlines()
        if ":CONSOLE" in line or "Uncaught" in line or "Refused to" in line
    ]
    assert console == []
    summary = json.loads((toured / "summary.json").read_text())
    thumbs = summary["cameras"][0]["thumbs"]
    # Each full-size image opens from disk as its thumbnail's link points (no script, no server).
    for kind in ("recon_full", "photo_full", "reference_full"):
        shot = tmp_path / f"{kind}.png"
        url = (toured / thumbs[kind]).resolve().as_uri()
        done = _chromium(tmp_path, f"--screenshot={shot}", "--window-size=200,200", url)
        assert done.returncode == 0, done.stderr[-2000:]
        seen = cv2.imread(str(shot))
        assert seen is not None and seen.shape[:2] == (200, 200)
        image = cv2.imread(str(toured / thumbs[kind]))
        # The browser shows the image at its own size (86x64), centred on its dark backdrop.
        match = cv2.matchTemplate(seen, image, cv2.TM_SQDIFF_NORMED)
        assert match.min() < 0.02, kind
        assert np.unravel_index(match.argmin(), match.shape) == ((200 - 64) // 2, (200 - 86) // 2)
    # The report's <video> decodes in the browser: a page beside it (not the report, which
    # runs no script) reads the video's size and length once its metadata has loaded.
    probe = toured / "probe.html"
    probe.write_text(
        '<video id="v" src="tour.mp4" muted></video><pre id="o">waiting</pre><script>'
        'const v = document.getElementById("v");'
        'v.addEventListener("loadeddata", () => { document.getElementById("o").textContent ='
        " `${v.videoWidth}x${v.videoHeight} ${v.duration.toFixed(1)}s`; });"
        'v.addEventListener("error", () => { document.getElementById("o").textContent ='
        ' "error " + v.error.code; });</script>'
    )
    try:
        done = _chromium(tmp_path, "--virtual-time-budget=10000", "--dump-dom", probe.as_uri())
    finally:
        probe.unlink()
    assert done.returncode == 0, done.stderr[-2000:]
    width, height = json.loads((toured / "tour.json").read_text())["size"]
    seconds = tour_mod.REPORT_FRAMES / tour_mod.REPORT_FPS
    assert f"{width}x{height} {seconds:.1f}s" in done.stdout


@pytest.mark.slow
@ROOM
def test_ray_gives_the_frames_of_one_job(tmp_path):
    ray = pytest.importorskip("ray")
    one = tmp_path / "one.gif"
    args = ("--size", "64", "--threads", "1", "-q", "--frames", "3", "--blend", "0")
    assert run_cli("tour", EXAMPLE, "-o", one, *args, "--jobs", "1").code == 0
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        two = tmp_path / "two.gif"
        run = run_cli("tour", EXAMPLE, "-o", two, *args, "--ray", "auto")
        assert run.code == 0, run.err
    finally:
        ray.shutdown()
    a, b = (json.loads(p.with_suffix(".json").read_text())["frames"] for p in (one, two))
    assert [f["attack"] for f in a] == [f["attack"] for f in b]
    assert [f["leak"] for f in a] == [f["leak"] for f in b]
    assert one.read_bytes() == two.read_bytes()


def test_shipped_models_make_patch_frames_at_registered_cameras(tmp_path):
    if not (REPO / "models" / "decoder.onnx").is_file():
        pytest.skip("no shipped models")
    out = tmp_path / "t.gif"
    run = run_cli(
        "tour",
        EXAMPLE,
        "-o",
        out,
        *FAST,
        "--frames",
        "3",
        "--models",
        REPO / "models",
        "--no-subsets",
    )
    assert run.code == 0, run.err
    frames = json.loads(out.with_suffix(".json").read_text())["frames"]
    assert "+K" in frames[0]["attack"] and frames[0]["leak"] > 0.1  # the camera's own shapes
    # Between cameras no keypoints to paste: the paper setting's patches (inferred shapes),
    # through the patch RefineNet where it ships, where the geometry head ships; else the
    # variant's own cascade.
    from sfmaudit.geometry import load_geometry_entry
    from sfmaudit.patch_refine import load_patch_refine_entry

    inferred = load_geometry_entry(REPO / "models") is not None
    refined = load_patch_refine_entry(REPO / "models") is not None
    want = ("cascade zDC+G" if refined else "patches zDC+G") if inferred else "cascade zDC"
    assert frames[1]["attack"] == want
    # --show steady: that same attack at the registered frames too, their leak still scan's.
    run = run_cli(
        "tour",
        EXAMPLE,
        "-o",
        out,
        *FAST,
        "--frames",
        "3",
        "--models",
        REPO / "models",
        "--no-subsets",
        "--show",
        "steady",
    )
    assert run.code == 0, run.err
    steady = json.loads(out.with_suffix(".json").read_text())["frames"]
    assert {f["attack"] for f in steady} == {frames[1]["attack"]}
    assert [f["leak"] for f in steady] == [f["leak"] for f in frames]
