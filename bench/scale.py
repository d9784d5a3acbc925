"""How `sfmaudit info` and the renderer scale: load time, peak memory, render time per camera.

Builds the survey scene of bench/render.py as real COLMAP projects (binary model written with
NumPy, a COLMAP 4.x database.db with keypoints and SIFT descriptors for every keypoint, small
JPEG photos), cached under bench/out/scale/, then for each map:

* `sfmaudit info MAP` as a fresh subprocess: wall time and peak RSS (median of --runs), on
  the binary model and on a text copy (pycolmap's write_text, cached beside it);
* inside one process: the load split into model read and descriptor gather;
* render() per camera at 512² against the sort-all baseline, on the loaded map.

    python bench/scale.py [--maps 100000x100 100000x1000 1000000x1000] [--runs 3] [--views 5]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does, before numpy loads

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

import render as render_bench  # noqa: E402  (bench/render.py)

OUT = REPO / "bench" / "out" / "scale"
RESULTS = REPO / "bench" / "results" / "scale"
EXTRA_KEYPOINTS = 0.25  # untriangulated keypoints per observed one, as a real database holds
FORMAT = 3  # bump when the written maps change, so the cache is rebuilt

# Runs the child and prints its wall time and peak RSS (RUSAGE_CHILDREN covers only this child),
# and its peak anonymous memory, sampled every 5 ms: RSS also counts pages of files the child
# maps (its spilled arrays), which the kernel can drop; anonymous memory it cannot.
WRAPPER = """
import json, resource, subprocess, sys, time
start = time.perf_counter()
child = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
anon = 0
while child.poll() is None:
    try:
        with open(f"/proc/{child.pid}/status") as f:
            for line in f:
                if line.startswith("RssAnon:"):
                    anon = max(anon, int(line.split()[1]))
    except OSError:
        pass
    time.sleep(0.005)
err = child.stderr.read()
wall = time.perf_counter() - start
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
print(json.dumps({"rc": child.returncode, "wall_s": wall, "peak_mib": rss, "anon_mib": anon / 1024,
                  "err": err}))
"""


# ---------------------------------------------------------------- writing a COLMAP project


def quaternions(rotations: np.ndarray) -> np.ndarray:
    """(M, 4) unit quaternions (w, x, y, z) of (M, 3, 3) rotation matrices."""
    out = np.empty((len(rotations), 4))
    for i, r in enumerate(rotations):  # Shepperd's method, branch on the largest term
        t = np.trace(r)
        k = int(np.argmax([t, r[0, 0], r[1, 1], r[2, 2]]))
        if k == 0:
            s = np.sqrt(1 + t) * 2
            q = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif k == 1:
            s = np.sqrt(1 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            q = [(r[2, 1] - r[1, 2]) / s, s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif k == 2:
            s = np.sqrt(1 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s]
        else:
            s = np.sqrt(1 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4]
        out[i] = q
    return out


def keypoint_ranks(scene: render_bench.Scene) -> tuple[np.ndarray, np.ndarray]:
    """Each observation's keypoint index in its image, and observations per image."""
    point = np.repeat(np.arange(len(scene.xyz)), np.diff(scene.track_offsets))
    by_image = np.lexsort((point, scene.obs_image))
    counts = np.bincount(scene.obs_image, minlength=len(scene.poses))
    firsts = np.cumsum(counts) - counts
    rank = np.empty(len(point), np.int64)
    rank[by_image] = np.arange(len(point)) - firsts[scene.obs_image[by_image]]
    return rank, counts


def write_model(
    folder: Path, scene: render_bench.Scene, rank: np.ndarray, counts: np.ndarray
) -> list[np.ndarray]:
    """cameras.bin, images.bin and points3D.bin, byte for byte as COLMAP writes them; returns
    each image's keypoint positions (observed ones first), for the database."""
    folder.mkdir(parents=True, exist_ok=True)
    cam = scene.camera
    head = np.array([1], "<u8").tobytes() + np.array([1, 1], "<i4").tobytes()
    head += np.array([cam.width, cam.height], "<u8").tobytes()
    (folder / "cameras.bin").write_bytes(head + np.asarray(cam.params, "<f8").tobytes())

    rng = np.random.default_rng(1)
    point = np.repeat(np.arange(len(scene.xyz)), np.diff(scene.track_offsets))
    by_image = np.lexsort((point, scene.obs_image))
    quats = quaternions(scene.poses[:, :, :3])
    kp_dtype = np.dtype([("xy", "<f8", 2), ("id", "<i8")])
    parts, start, positions = [np.array([len(scene.poses)], "<u8").tobytes()], 0, []
    for i in range(len(scene.poses)):
        mine = by_image[start : start + counts[i]]
        start += counts[i]
        extra = int(counts[i] * EXTRA_KEYPOINTS)
        kps = np.zeros(counts[i] + extra, kp_dtype)
        kps["xy"][: counts[i]] = scene.obs_uv[mine]
        kps["id"][: counts[i]] = point[mine] + 1
        kps["xy"][counts[i] :] = rng.uniform(0, 1, (extra, 2)) * [cam.width, cam.height]
        kps["id"][counts[i] :] = -1
        positions.append(kps["xy"].astype(np.float32))
        parts += [
            np.array([i + 1], "<i4").tobytes(),
            np.concatenate([quats[i], scene.poses[i, :, 3]]).astype("<f8").tobytes(),
            np.array([1], "<i4").tobytes(),
            f"survey_{i + 1:04d}.jpg".encode() + b"\0",
            np.array([len(kps)], "<u8").tobytes(),
            kps.tobytes(),
        ]
    (folder / "images.bin").write_bytes(b"".join(parts))

    lengths = np.diff(scene.track_offsets)
    parts = [np.array([len(scene.xyz)], "<u8").tobytes()]
    # Points are in blocks of one track length (survey_scene orders them so): fixed-size records.
    for length in np.unique(lengths):
        ids = np.flatnonzero(lengths == length)
        record = np.dtype(
            [
                ("id", "<u8"),
                ("xyz", "<f8", 3),
                ("rgb", "u1", 3),
                ("error", "<f8"),
                ("length", "<u8"),
                ("track", "<u4", (int(length), 2)),
            ]
        )
        block = np.zeros(len(ids), record)
        block["id"], block["xyz"], block["rgb"] = ids + 1, scene.xyz[ids], scene.rgb[ids]
        block["error"], block["length"] = 0.5, length
        elements = scene.track_offsets[ids][:, None] + np.arange(length)
        block["track"][:, :, 0] = scene.obs_image[elements] + 1
        block["track"][:, :, 1] = rank[elements]
        assert ids[0] + len(ids) - 1 == ids[-1], "points must be in blocks of one track length"
        parts.append(block.tobytes())
    (folder / "points3D.bin").write_bytes(b"".join(parts))
    return positions


def write_database(
    path: Path, scene: render_bench.Scene, positions: list[np.ndarray], seed: int
) -> None:
    """A COLMAP 4.x database (schema copied from the bundled example): every image's keypoints
    at the model's positions with affine shapes (so the release setting runs), and SIFT."""
    example = REPO / "examples" / "room" / "database.db"
    src = sqlite3.connect(f"file:{example}?mode=ro&immutable=1", uri=True)
    schema = [r[0] for r in src.execute("SELECT sql FROM sqlite_master WHERE sql IS NOT NULL")]
    src.close()
    path.unlink(missing_ok=True)
    conn = sqlite3.connect(path)
    for sql in schema:
        if "sqlite_sequence" not in sql:
            conn.execute(sql)
    cam = scene.camera
    conn.execute(
        "INSERT INTO cameras VALUES (1, 1, ?, ?, ?, 0)",
        (cam.width, cam.height, np.asarray(cam.params, "<f8").tobytes()),
    )
    for i in range(len(scene.poses)):
        rows = len(positions[i])
        rng = np.random.default_rng([seed, i])
        conn.execute("INSERT INTO images VALUES (?, ?, 1)", (i + 1, f"survey_{i + 1:04d}.jpg"))
        angle, scale = rng.uniform(-np.pi, np.pi, rows), 2 ** rng.uniform(1, 3, rows)
        c, s = np.cos(angle) * scale, np.sin(angle) * scale
        shapes = np.stack([positions[i][:, 0], positions[i][:, 1], c, -s, s, c], 1)
        blob = shapes.astype(np.float32).tobytes()
        conn.execute("INSERT INTO keypoints VALUES (?, ?, 6, ?)", (i + 1, rows, blob))
        sift = rng.integers(0, 256, (rows, 128), dtype=np.uint8)
        conn.execute("INSERT INTO descriptors VALUES (?, 0, ?, 128, ?)", (i + 1, rows, sift.data))
    conn.commit()
    conn.close()


def build(points: int, cameras: int, seed: int = 0) -> Path:
    """The project folder of the survey map of this size, built once and cached."""
    root = OUT / f"survey_{points}x{cameras}"
    stamp = root / "built.json"
    want = {"points": points, "cameras": cameras, "seed": seed, "format": FORMAT}
    if stamp.is_file() and json.loads(stamp.read_text()) == want:
        return root
    start = time.perf_counter()
    scene = render_bench.survey_scene(points, cameras, seed)
    rank, counts = keypoint_ranks(scene)
    positions = write_model(root / "sparse" / "0", scene, rank, counts)
    write_database(root / "database.db", scene, positions, seed)
    photos = root / "images"
    photos.mkdir(exist_ok=True)
    grey = np.full((48, 64, 3), 128, np.uint8)
    jpeg = cv2.imencode(".jpg", grey)[1].tobytes()
    for i in range(cameras):
        (photos / f"survey_{i + 1:04d}.jpg").write_bytes(jpeg)
    stamp.write_text(json.dumps(want))
    print(f"built {root.name} in {time.perf_counter() - start:.1f} s", flush=True)
    return root


def text_copy(root: Path) -> Path:
    """The same project with its model in COLMAP's text format (pycolmap), made once."""
    import pycolmap

    text = OUT / f"{root.name}_txt"
    model = text / "sparse" / "0"
    stamp = text / "built.json"
    want = json.loads((root / "built.json").read_text())
    if stamp.is_file() and json.loads(stamp.read_text()) == want:
        return text
    model.mkdir(parents=True, exist_ok=True)
    pycolmap.Reconstruction(str(root / "sparse" / "0")).write_text(str(model))
    for name in ("database.db", "images"):  # shared with the binary project
        link = text / name
        if not link.is_symlink():
            link.symlink_to((root / name).resolve())
    stamp.write_text(json.dumps(want))
    return text


# ---------------------------------------------------------------- measuring


def info_run(root: Path) -> dict:
    """Wall time and peak RSS of one `sfmaudit info MAP` in a fresh process."""
    return cli_run(["info", str(root)])


def cli_run(args: list[str], ok: tuple[int, ...] = (0,)) -> dict:
    """Wall time, peak RSS and peak anonymous memory of one `sfmaudit ARGS`, fresh process."""
    cli = [sys.executable, "-c", "from sfmaudit.cli import main; main()", *args]
    done = subprocess.run(
        [sys.executable, "-c", WRAPPER, *cli], capture_output=True, text=True, check=True
    )
    result = json.loads(done.stdout)
    if result["rc"] not in ok:
        raise RuntimeError(f"sfmaudit {' '.join(args)} failed: {result['err']}")
    return result


def first_camera_run(root: Path) -> dict:
    """`cli_run` of a scan of one camera: the start of a scan (load, descriptors, plan, the
    nets' sessions) and one camera, at the defaults but re-identification."""
    with tempfile.TemporaryDirectory(prefix="scale-start-") as out:
        args = ["scan", str(root), "-o", f"{out}/r", "-q", "--max-cameras", "1", "--no-reid"]
        return cli_run(args, ok=(0, 1))


def load_split(root: Path) -> dict:
    """Seconds of load_map, and of its descriptor gather alone, in this process."""
    from sfmaudit import colmap_io
    from sfmaudit.sfmmap import _descriptors, load_map
    from sfmaudit.source import open_source

    with open_source(str(root), progress=False) as source:
        start = time.perf_counter()
        sfm = load_map(source)
        total = time.perf_counter() - start
        points = colmap_io.read_points3D(source.model_dir, source.model_format)
        names = {i: im.name for i, im in sfm.images.items()}
        start = time.perf_counter()
        _descriptors(source.database, points, names, 0)
        gather = time.perf_counter() - start
    return {"load_map_s": total, "descriptors_s": gather, "model_read_s": total - gather}, sfm


def measure(points: int, cameras: int, runs: int, views: int, size: int) -> dict:
    """Everything this bench reports for one map."""
    root = build(points, cameras)
    infos = [info_run(root) for _ in range(runs)]
    texts = [info_run(text_copy(root)) for _ in range(runs)]
    starts = [first_camera_run(root) for _ in range(runs)]
    split, sfm = load_split(root)
    timing = render_bench.time_views(sfm, render_bench.spread_views(sfm, views), size, 3)
    obs = int(sfm.track_lengths.sum())
    db_mib = (root / "database.db").stat().st_size / 2**20
    del sfm
    return {
        "map": root.name,
        "points": points,
        "cameras": cameras,
        "observations": obs,
        "database_mib": db_mib,
        "info_wall_s": float(np.median([r["wall_s"] for r in infos])),
        "info_wall_runs_s": [r["wall_s"] for r in infos],
        "info_peak_mib": float(max(r["peak_mib"] for r in infos)),
        "info_anon_mib": float(max(r["anon_mib"] for r in infos)),
        "text_info_wall_s": float(np.median([r["wall_s"] for r in texts])),
        "text_info_peak_mib": float(max(r["peak_mib"] for r in texts)),
        "text_info_anon_mib": float(max(r["anon_mib"] for r in texts)),
        "text_mib": text_mib(root.name),
        "scan1_wall_s": float(np.median([r["wall_s"] for r in starts])),
        "scan1_peak_mib": float(max(r["peak_mib"] for r in starts)),
        "scan1_anon_mib": float(max(r["anon_mib"] for r in starts)),
        **split,
        "render": timing,
    }


SCAN_STAGES = ("render_s", "visib_s", "coarse_s", "refine_s", "score_s", "subsets_s", "reid_s")
# The release and paper-setting attacks' stages (decode_s and paste_s are inside patches_s and
# geometry_s), shown for the default scans.
ATTACK_STAGES = ("patches_s", "decode_s", "paste_s", "geometry_s", "composite_s", "patch_refine_s")
DEFAULTS_BUDGET = 1.5  # CPU s per camera for the default scan (issue 25)


def scan_wall(root: Path, args: list[str]) -> dict:
    """Wall time and CPU seconds (with children) of one `sfmaudit scan` in a fresh process."""
    with tempfile.TemporaryDirectory(prefix="scale-scan-") as out:
        cli = [sys.executable, "-c", "from sfmaudit.cli import main; main()", "scan", str(root)]
        cli += ["-o", f"{out}/r", "-q", *args]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        done = subprocess.run(cli, capture_output=True, text=True)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if done.returncode not in (0, 1):
            raise RuntimeError(f"scan failed: {done.stderr.strip()[-400:]}")
        summary = json.loads(Path(f"{out}/r/summary.json").read_text())
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    stages: dict[str, float] = {}
    for cam in summary["cameras"]:
        for key in SCAN_STAGES + ATTACK_STAGES:
            stages[key] = stages.get(key, 0.0) + cam["timing_s"].get(key, 0.0)
    cameras = max(len(summary["cameras"]), 1)
    return {
        "args": args,
        "cameras": len(summary["cameras"]),
        "wall_s": wall,
        "cpu_s": cpu,
        "stage_s_per_camera": {k: v / cameras for k, v in stages.items()},
    }


def scan_costs(
    points: int, cameras: int, sample: int, size: int, full: bool, full_defaults: bool = False
) -> dict:
    """Per-camera stage costs, --jobs 1 against --jobs 2 on one sample, and the full scan."""
    root = build(points, cameras)
    common = ["--size", str(size), "--no-reid"]
    sampled = [*common, "--max-cameras", str(sample)]
    out = {
        "map": root.name,
        "jobs1": scan_wall(root, [*sampled, "--jobs", "1", "--threads", "1", "--no-subsets"]),
        "jobs2": scan_wall(root, [*sampled, "--jobs", "2", "--no-subsets"]),
        "subsets": scan_wall(root, [*sampled, "--jobs", "2"]),
    }
    # The defaults as a CI user runs them: subsets, release setting, re-identification, one
    # worker per core; four times the sample as well, so start-up and per-camera cost separate.
    defaults = ["--size", str(size), "--max-cameras"]
    out["defaults"] = scan_wall(root, [*defaults, str(sample)])
    out["defaults_x4"] = scan_wall(root, [*defaults, str(4 * sample)])
    if full_defaults:  # every camera of the map, as a release's CI scan runs it
        out["full_defaults"] = scan_wall(root, ["--size", str(size)])
    if full:
        out["full"] = scan_wall(root, [*common, "--jobs", "2", "--no-subsets"])
    return out


def scan_table(cost: dict, size: int) -> str:
    """The scan part of the report."""
    j1, j2, sub = cost["jobs1"], cost["jobs2"], cost["subsets"]
    stages = j1["stage_s_per_camera"]
    lines = [
        "",
        f"## Scanning {cost['map']} at {size}² (short side, whole frame)",
        "",
        "Fresh `sfmaudit scan` processes, `--no-reid`; CPU seconds include every worker. "
        f"{j1['cameras']} cameras spread over the map (`--max-cameras`).",
        "",
        "| run | cameras | wall s | CPU s | CPU s / camera | wall s / camera |",
        "|---|---|---|---|---|---|",
    ]
    runs = [("--jobs 1 --threads 1 --no-subsets", j1), ("--jobs 2 --no-subsets", j2)]
    runs.append(("--jobs 2 (subset attacks)", sub))
    if "defaults" in cost:
        runs += [("defaults", cost["defaults"]), ("defaults", cost["defaults_x4"])]
    if "full_defaults" in cost:
        runs.append(("full map, defaults", cost["full_defaults"]))
    if "full" in cost:
        runs.append(("full map, --jobs 2 --no-subsets", cost["full"]))
    for label, r in runs:
        lines.append(
            f"| `{label}` | {r['cameras']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
            f"{r['cpu_s'] / r['cameras']:.2f} | {r['wall_s'] / r['cameras']:.2f} |"
        )
    lines += [
        "",
        f"`--jobs 2` against `--jobs 1`: wall ×{j1['wall_s'] / j2['wall_s']:.2f} faster (one run "
        "each, same cameras).",
        "",
        "Seconds per camera by stage (`--jobs 1`, one thread, so wall ≈ CPU): "
        + ", ".join(f"{k[:-2]} {v:.3f}" for k, v in stages.items() if k in SCAN_STAGES)
        + ".",
    ]
    if "defaults" in cost:
        lines += defaults_lines(cost["defaults"], cost["defaults_x4"], cost.get("full_defaults"))
    return "\n".join(lines) + "\n"


def defaults_lines(small: dict, large: dict, whole: dict | None = None) -> list[str]:
    """The default scan against its budget: CPU s per camera, start-up split off; judged on
    the whole map's scan when there is one, else on the larger sample."""
    per_camera = (large["cpu_s"] - small["cpu_s"]) / max(large["cameras"] - small["cameras"], 1)
    start = small["cpu_s"] - per_camera * small["cameras"]
    judged = whole or large
    overall = judged["cpu_s"] / judged["cameras"]
    verdict = "meets" if overall <= DEFAULTS_BUDGET else "misses"
    stages = large["stage_s_per_camera"]
    return [
        "",
        f"**Defaults** (no options but `--size` and `--max-cameras`: subset attacks, the release "
        f"setting with every camera's keypoint shapes, re-identification, one worker per core): "
        f"{overall:.2f} CPU s per camera over {judged['cameras']} cameras, start-up included, "
        f"which {verdict} the {DEFAULTS_BUDGET} CPU s budget. From the two sampled runs, "
        f"{per_camera:.2f} CPU s per further camera after {start:.1f} CPU s of start-up (map, "
        "models, the re-identification gallery of every photo), so a sample of "
        f"{small['cameras']} pays {small['cpu_s'] / small['cameras']:.2f} per camera. Each "
        "worker's seconds per camera by stage (wall, two workers on two cores): "
        + ", ".join(f"{k[:-2]} {v:.3f}" for k, v in stages.items() if v)
        + ".",
    ]


def text_mib(name: str) -> list[float]:
    """MiB of the text copy's points3D.txt and images.txt."""
    model = OUT / f"{name}_txt" / "sparse" / "0"
    return [(model / f).stat().st_size / 2**20 for f in ("points3D.txt", "images.txt")]


def table(rows: list[dict], size: int) -> str:
    """The markdown report."""
    out = [
        "# Scale: `sfmaudit info` and render() on synthetic survey maps",
        "",
        "`python bench/scale.py`: the survey scene of bench/render.py (a town under a grid of "
        "nadir PINHOLE 1024x768 cameras, tracks = the cameras whose frame holds the point), "
        "written as a COLMAP project with a 4.x database (SIFT for every keypoint, 25 % of "
        "them untriangulated) and small JPEGs. `info`: fresh subprocess, median wall of the "
        "runs, peak RSS and peak anonymous memory (sampled every 5 ms; RSS also counts the "
        "pages of the unlinked files that hold a map's bulk arrays, `sfmaudit/spill.py`, which "
        "the kernel can drop and re-read). *1-camera scan*: `scan --max-cameras 1 --no-reid` "
        "the same way: the start of a scan (load with the descriptors, plan, the nets' "
        "sessions) and one camera at 512². Load split measured in-process. Render: centre crop "
        f"{size}², median of 3 alternating repeats per view, ours vs the sort-all baseline. "
        "Shared, noisy 2-core machine.",
        "",
        "| map | points | cameras | observations | db MiB | info s | info peak RSS MiB | "
        "info peak anon MiB | 1-camera scan s | its peak RSS MiB | its peak anon MiB | "
        "model read s | descriptors s | µs/point (info) | render ms | baseline ms | ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        t = r["render"]
        out.append(
            f"| {r['map']} | {r['points']:,} | {r['cameras']:,} | {r['observations']:,} | "
            f"{r['database_mib']:.0f} | {r['info_wall_s']:.2f} | {r['info_peak_mib']:.0f} | "
            f"{r.get('info_anon_mib', float('nan')):.0f} | "
            f"{r.get('scan1_wall_s', float('nan')):.1f} | "
            f"{r.get('scan1_peak_mib', float('nan')):.0f} | "
            f"{r.get('scan1_anon_mib', float('nan')):.0f} | "
            f"{r['model_read_s']:.2f} | {r['descriptors_s']:.2f} | "
            f"{r['info_wall_s'] / r['points'] * 1e6:.2f} | {t['median_ours_s'] * 1e3:.1f} | "
            f"{t['median_baseline_s'] * 1e3:.1f} | {t['median_ratio']:.1f}× |"
        )
    texts = [r for r in rows if "text_info_wall_s" in r]
    if texts:
        out += [
            "",
            "The same maps with the model in COLMAP's text format (written by pycolmap; same "
            "database and photos), `info` measured the same way:",
            "",
            "| map | points3D.txt MiB | images.txt MiB | info s | info peak RSS MiB | "
            "info peak anon MiB |",
            "|---|---|---|---|---|---|",
        ]
        for r in texts:
            mib = r.get("text_mib") or text_mib(r["map"])
            out.append(
                f"| {r['map']} | {mib[0]:.0f} | {mib[1]:.0f} | {r['text_info_wall_s']:.2f} | "
                f"{r['text_info_peak_mib']:.0f} | {r['text_info_anon_mib']:.0f} |"
            )
    return "\n".join(out) + "\n"


def main() -> None:
    """Build (or reuse) the maps, measure them, write bench/results/scale.md and .json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="+", default=["100000x100", "100000x1000", "1000000x1000"])
    ap.add_argument("--runs", type=int, default=3, help="info runs per map")
    ap.add_argument("--views", type=int, default=5, help="cameras timed per map")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--build-only", action="store_true")
    ap.add_argument(
        "--scan", default=None, metavar="PxC", help="also time scans of this map, e.g. 1000000x1000"
    )
    ap.add_argument("--scan-cameras", type=int, default=16, help="cameras of the sampled scans")
    ap.add_argument("--full", action="store_true", help="and the full scan of every camera")
    ap.add_argument(
        "--full-defaults", action="store_true", help="and the default scan of every camera"
    )
    ap.add_argument("--scan-only", action="store_true", help="only the scan part (reuse the rest)")
    ap.add_argument(
        "--keep-scan", action="store_true", help="remeasure the maps, keep the saved scan part"
    )
    args = ap.parse_args()
    sizes = [tuple(int(v) for v in spec.split("x")) for spec in args.maps]
    if args.build_only:
        for points, cameras in sizes:
            build(points, cameras)
        return
    if args.scan_only and RESULTS.with_suffix(".json").is_file():
        saved = json.loads(RESULTS.with_suffix(".json").read_text())
        rows = saved["maps"] if isinstance(saved, dict) else saved
    else:
        rows = []
        for points, cameras in sizes:
            rows.append(measure(points, cameras, args.runs, args.views, args.size))
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "render"}), flush=True)
    text, doc = table(rows, args.size), {"maps": rows}
    saved_scan = None
    if args.keep_scan and RESULTS.with_suffix(".json").is_file():
        saved_scan = json.loads(RESULTS.with_suffix(".json").read_text()).get("scan")
    if saved_scan and not args.scan:
        doc["scan"] = saved_scan
        text += scan_table(saved_scan, args.size)
    elif args.scan:
        points, cameras = (int(v) for v in args.scan.split("x"))
        doc["scan"] = scan_costs(
            points, cameras, args.scan_cameras, args.size, args.full, args.full_defaults
        )
        text += scan_table(doc["scan"], args.size)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.with_suffix(".md").write_text(text)
    RESULTS.with_suffix(".json").write_text(json.dumps(doc, indent=2))
    print(text)


if __name__ == "__main__":
    main()
