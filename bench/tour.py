"""Memory of `sfmaudit tour` on a 1,000-camera map: flat in the number of frames.

Builds a synthetic COLMAP project (pycolmap's synthesizer: 1,000 registered images, 20,000
points, a database with keypoints and SIFT descriptors, 320x240 photos) under bench/out/tour/,
then runs the tour (`sfmaudit.api.tour`, as `sfmaudit tour MAP --frames N` does) in a fresh
process for each N and prints its wall time, frames per second, its RSS after the first and
the last frame and its peak RSS. Frames are written as they are made, so the RSS between frames
should not grow with N (the peak is the heaviest frame's transient); `--frames` bounds the work
whatever the number of cameras.

    python bench/tour.py [--cameras 1000] [--frames 10 40] [--size 256] [--models DIR|none]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does, before numpy loads

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out" / "tour"

# The tour in a fresh process through the API, its RSS read after every frame (the bar's
# callback): the peak alone may be one heavy frame's transient, the trend is what must be flat.
CHILD = """
import contextlib, json, resource, sys, time
from pathlib import Path
from sfmaudit import api

def rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) // 1024

after = []

@contextlib.contextmanager
def bar(total):
    yield lambda: after.append(rss())

project, video, frames, size, models = sys.argv[1:6]
options = {} if models == "-" else {"models_dir": Path(models)}
start = time.perf_counter()
record = api.tour(project, video, frames=int(frames), size=int(size), threads=1, bar=bar, **options)
print(json.dumps({"seconds": time.perf_counter() - start, "after": after,
                  "peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024,
                  "count": record["count"], "scored": record["scored"]}))
"""


def build_map(root: Path, cameras: int, points: int) -> Path:
    """A project of `cameras` registered images with photos and a database (cached)."""
    import pycolmap

    done = root / "done.json"
    if done.is_file() and json.loads(done.read_text()) == {"cameras": cameras, "points": points}:
        return root
    if root.exists():
        import shutil

        shutil.rmtree(root)
    root.mkdir(parents=True)
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_points3D, options.num_rigs, options.num_frames_per_rig = points, 1, cameras
    options.camera_width, options.camera_height = 320, 240
    db = pycolmap.Database.open(str(root / "database.db"))
    rec = pycolmap.synthesize_dataset(options, db)
    db.close()
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    (root / "images").mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, str(root / "images"))
    done.write_text(json.dumps({"cameras": cameras, "points": points}))
    return root


def run_tour(project: Path, frames: int, size: int, models: str | None) -> dict:
    """One tour in a fresh process: its time, RSS after each frame (MiB) and peak RSS."""
    with tempfile.TemporaryDirectory() as tmp:
        video = Path(tmp) / "tour.mp4"
        args = [str(project), str(video), str(frames), str(size), models or "-"]
        done = subprocess.run(
            [sys.executable, "-c", CHILD, *args], capture_output=True, text=True, check=True
        )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    """Build the map and print one line per frame count."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=1000)
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--frames", type=int, nargs="+", default=[10, 40])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--models", default=None, help="models folder, or 'none' [shipped]")
    args = parser.parse_args()
    models = None
    if args.models == "none":
        models = tempfile.mkdtemp(prefix="no-models-")  # no manifest: interpolation only
    elif args.models:
        models = args.models
    project = build_map(OUT / f"{args.cameras}x{args.points}", args.cameras, args.points)
    print(f"map: {args.cameras} registered cameras, {args.points} points ({project})")
    print("frames  scored  seconds  frames/s  RSS after frame 1 / last (MiB)  peak RSS (MiB)")
    for frames in args.frames:
        r = run_tour(project, frames, args.size, models)
        assert r["count"] == frames, r["count"]
        rss = f"{r['after'][0]} / {r['after'][-1]}"
        print(
            f"{frames:6d}  {r['scored']:6d}  {r['seconds']:7.1f}  {frames / r['seconds']:8.2f}  "
            f"{rss:>30}  {r['peak']:14d}"
        )


if __name__ == "__main__":
    main()
