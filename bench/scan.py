"""Seconds per camera of `sfmaudit scan`, split by stage, at 256² and 512², with peak memory.

Two maps: the bundled example (examples/room) and a synthetic 1 M-point, 200-camera room.
Networks come from the installed models/manifest.json; with none installed, random-weight
stand-ins of the paper's architecture are exported first (in a child process, so the timed
process never imports torch), which times the same graphs a trained model would run.

    python bench/scan.py [--cameras 3] [--sizes 256 512] [--threads 0] [--width 1.0]
                         [--models DIR] [--no-example] [--no-synthetic] [--json OUT]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

# As the CLI does (sfmaudit/__init__.py), before numpy loads OpenBLAS: see the note there.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pycolmap  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit.attack import CascadeAttack as Attack  # noqa: E402
from sfmaudit.attack import make_attack  # noqa: E402
from sfmaudit.models import SessionCache, default_models_dir, load_manifest  # noqa: E402
from sfmaudit.scan import load_view_photo, scan_view  # noqa: E402
from sfmaudit.sfmmap import MapImage, SfmMap, load_map  # noqa: E402
from sfmaudit.source import open_source  # noqa: E402
from sfmaudit.viewpoints import plan_views  # noqa: E402

STAGES = ("render_s", "visib_s", "coarse_s", "refine_s", "score_s")
EXAMPLE = REPO / "examples" / "room"
ROOM = np.array([10.0, 3.0, 8.0])  # synthetic room size in metres (x, y up, z)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ---------------------------------------------------------------- the synthetic map


def _on_boxes(rng: np.random.Generator, n: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """n points uniform by area on the surfaces of axis-aligned boxes [lo, hi] (arrays (B, 3))."""
    size = hi - lo
    faces = np.stack([size[:, 1] * size[:, 2], size[:, 0] * size[:, 2], size[:, 0] * size[:, 1]], 1)
    weights = np.repeat(faces, 2, axis=1).reshape(-1)  # (B * 6,)
    pick = rng.choice(len(weights), n, p=weights / weights.sum())
    box, face = pick // 6, pick % 6
    axis, side = face // 2, face % 2
    pts = lo[box] + rng.random((n, 3)) * size[box]
    pts[np.arange(n), axis] = np.where(side == 1, hi[box, axis], lo[box, axis])
    return pts


def synthetic_map(num_points: int = 1_000_000, num_cameras: int = 200, seed: int = 0) -> SfmMap:
    """A room with furniture: 70 % of the points on the walls, 30 % on 12 boxes, 200 cameras."""
    rng = np.random.default_rng(seed)
    walls = _on_boxes(rng, int(num_points * 0.7), np.zeros((1, 3)), ROOM[None])
    lo = rng.uniform([0.5, 0, 0.5], ROOM - [2, 2, 2], (12, 3))
    lo[:, 1] = 0
    hi = lo + rng.uniform([0.4, 0.4, 0.4], [1.5, 1.8, 1.5], (12, 3))
    xyz = np.vstack([walls, _on_boxes(rng, num_points - len(walls), lo, hi)])
    # Smooth colours, so interpolation has structure to spread, plus per-point noise.
    rgb = 127 + 100 * np.sin(xyz[:, [0, 1, 2]] * [1.3, 2.1, 0.7]) + rng.normal(0, 20, xyz.shape)
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.PINHOLE, 700.0, 1024, 768
    )
    from sfmaudit.viewpoints import look_at

    images = {}
    for i in range(1, num_cameras + 1):
        position = rng.uniform([1, 1.2, 1], [ROOM[0] - 1, 1.8, ROOM[2] - 1])
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.2, 0.2)
        direction = np.array([np.cos(yaw) * np.cos(pitch), np.sin(pitch), np.sin(yaw)])
        pose = look_at(position, position + direction, np.array([0.0, 1.0, 0.0]))
        images[i] = MapImage(i, f"synthetic_{i:03d}.jpg", 1, pose)
    n = len(xyz)
    return SfmMap(
        point3D_ids=np.arange(1, n + 1, dtype=np.int64),
        xyz=xyz,
        rgb=np.clip(rgb, 0, 255).astype(np.uint8),
        track_offsets=np.arange(0, 2 * n + 1, 2, dtype=np.int64),
        track_image_ids=rng.integers(1, num_cameras + 1, 2 * n).astype(np.int64),
        track_point2D_idxs=np.arange(2 * n, dtype=np.int64),
        descriptors=rng.integers(0, 256, (n, 128), dtype=np.uint8),
        cameras={1: camera},
        images=images,
    )


# ---------------------------------------------------------------- stand-in models


def make_standins(folder: Path, width: float) -> None:
    """Random-weight nets of the paper's architecture for zDC, exported with a manifest."""
    from sfmaudit.train.export import Exported, export_onnx
    from sfmaudit.train.nets import SIZE_MULTIPLE, InversionNet, in_channels

    attrs = ("z", "D", "C")
    entries = []
    for net in ("visib", "coarse", "refine"):
        path = folder / f"{net}_zDC.onnx"
        export_onnx(Exported(InversionNet(net, attrs, width=width).eval(), attrs), path, net)
        entries.append(
            {
                "net": net,
                "variant": "zDC",
                "file": path.name,
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                "inputs": {"features": f"1x{in_channels(attrs)}xHxW"},
                "output": "out",
                "size_multiple": SIZE_MULTIPLE,
                "training": {"stand_in": "random weights, for timing only", "width": width},
            }
        )
    (folder / "manifest.json").write_text(json.dumps({"format": 1, "models": entries}, indent=2))


def models_for_bench(given: Path | None, width: float, scratch: Path) -> tuple[Path, str]:
    """Folder of models to time, and what they are."""
    folder = given or default_models_dir()
    if load_manifest(folder) is not None:
        return folder, f"installed models ({folder})"
    code = (
        f"import runpy; from pathlib import Path; bench = runpy.run_path({__file__!r}); "
        f"bench['make_standins'](Path({str(scratch)!r}), {width!r})"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
    return scratch, f"stand-in random-weight U-Nets (paper architecture, width {width:g})"


# ---------------------------------------------------------------- timing


def time_map(
    name: str,
    sfm: SfmMap,
    sizes: list[int],
    cameras: int,
    models: Path | None,
    threads: int,
) -> list[dict]:
    """Per-camera stage times of the cascade and of the interpolation fallback, per size."""
    rows = []
    cache = SessionCache(threads)
    manifest = load_manifest(models) if models else None
    for size in sizes:
        start = time.perf_counter()
        views, _ = plan_views(sfm, cameras, 0, 0, size)
        select_s = time.perf_counter() - start
        cascade = None
        if models is not None:
            cascade = make_attack(sfm, manifest, cache, size=size, models_dir=models)
        fallback = Attack(sfm.attributes, "sparse")
        rng = np.random.default_rng(0)
        for label, attack in (("cascade", cascade), ("interpolation", fallback)):
            if attack is None or attack.family != label:
                continue
            totals: dict[str, float] = {}
            for view in views:
                photo, note, photo_s = load_view_photo(view, size)
                if photo is None:  # no photo on disk: score against noise, which costs the same
                    photo, note = rng.random((size, size, 3), dtype=np.float32), None
                result = scan_view(sfm, view, attack, size, photo, note)
                result.timings["photo_s"] = photo_s
                for key, value in result.timings.items():
                    totals[key] = totals.get(key, 0.0) + value
            per = {k: v / len(views) for k, v in totals.items()}
            rows.append(
                {
                    "map": name,
                    "points": sfm.num_points,
                    "images": len(sfm.images),
                    "size": size,
                    "attack": label,
                    "cameras": len(views),
                    "select_s": select_s,
                    "per_camera_s": per,
                    "total_per_camera_s": sum(per.values()),
                    "peak_rss_mib": peak_rss_mb(),
                }
            )
            print(_row(rows[-1]), flush=True)
    return rows


def leak_cost(sfm: SfmMap, size: int, cameras: int, models: Path, threads: int) -> dict:
    """What the leak score adds per camera, timed in one run on the same cameras.

    The scan before the leak score: render, attack, interpolation floor, two SSIMs. Added: the
    flat references (scored without filtering), re-identification (one embedding per
    reconstruction, plus the gallery of the map's photos shared by all cameras), and the
    subset attacks (z+D, z+C, z for a z+D+C map), which `--no-subsets` leaves out.
    """
    from sfmaudit.leak import reference_candidates
    from sfmaudit.plan import Gate, ScanOptions, build_plan
    from sfmaudit.reidentify import open_gallery
    from sfmaudit.scores import Target

    options = ScanOptions(size=size, max_cameras=cameras, threads=threads, models_dir=models)
    plan = build_plan(sfm, [None], replace(options, reid=False), Gate.parse(()))
    variant = plan.variants[0]
    start = time.perf_counter()
    gallery, _ = open_gallery(sfm, models, threads)
    gallery_s = time.perf_counter() - start
    sums = {"scan_s": 0.0, "references_s": 0.0, "reid_query_s": 0.0, "subsets_s": 0.0}
    views = [v for v in plan.views if v.photo is not None]
    for view in views:
        photo, note, _ = load_view_photo(view, size)
        result = scan_view(variant.sfm, view, variant.attack, size, photo, note)
        sums["scan_s"] += sum(result.timings.values())
        start = time.perf_counter()
        reference_candidates(Target.of(photo), variant.colour)
        sums["references_s"] += time.perf_counter() - start
        if gallery is not None:
            start = time.perf_counter()
            gallery.net.embed([photo])
            sums["reid_query_s"] += time.perf_counter() - start
        full = scan_view(variant.sfm, view, variant.attacks, size, photo, note)
        sums["subsets_s"] += full.timings.get("subsets_s", 0.0)
    per = {k: v / max(len(views), 1) for k, v in sums.items()}
    # Each camera's share of the gallery when every registered camera is scanned.
    per["reid_gallery_s"] = gallery_s / max(len(sfm.images), 1)
    before = per["scan_s"] - per["references_s"]
    added = per["references_s"] + per["reid_query_s"] + per["reid_gallery_s"]
    return {
        "size": size,
        "cameras": len(views),
        "per_camera_s": per,
        "ratio_references_reid": (before + added) / before,
        "ratio_with_subsets": (before + added + per["subsets_s"]) / before,
    }


def utility_cost(sfm: SfmMap, queries: int, seed: int = 0) -> dict:
    """Seconds per query of compare's localisation: SIFT once per photo, then per variant."""
    from sfmaudit.utility import (
        database_descriptors,
        evaluate_utility,
        queries_from_map,
        sift_settings_from_database,
    )

    chosen = queries_from_map(sfm, queries, seed)
    settings = sift_settings_from_database(sfm.source.database)
    start = time.perf_counter()
    util = evaluate_utility(
        sfm, chosen, database_descriptors(sfm), scale=None, seed=seed, sift=settings
    )
    first = (time.perf_counter() - start) / max(len(chosen), 1)
    start = time.perf_counter()  # a second variant: the query photos' SIFT is cached
    evaluate_utility(sfm, chosen, database_descriptors(sfm), scale=None, seed=seed, sift=settings)
    again = (time.perf_counter() - start) / max(len(chosen), 1)
    return {
        "queries": len(chosen),
        "localised": util.localised,
        "first_variant_s_per_query": first,
        "next_variant_s_per_query": again,
    }


def _row(r: dict) -> str:
    """One table line."""
    p = r["per_camera_s"]
    cells = [f"{p[k]:8.3f}" if k in p else "       –" for k in (*STAGES, "interpolate_s")]
    return (
        f"{r['map']:<22} {r['size']:>4} {r['attack']:<13} {r['cameras']:>4} "
        + " ".join(cells)
        + f" {r['total_per_camera_s']:9.3f} {r['peak_rss_mib']:9.0f}"
    )


HEADER = (
    f"{'map':<22} {'size':>4} {'attack':<13} {'cams':>4} "
    + " ".join(f"{h:>8}" for h in ("render", "visib", "coarse", "refine", "score", "interp"))
    + f" {'s/camera':>9} {'peak MiB':>9}"
)


def main() -> None:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=3, help="cameras timed per map and size")
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    ap.add_argument("--width", type=float, default=1.0, help="stand-in U-Net width multiplier")
    ap.add_argument("--models", type=Path, default=None)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--no-example", action="store_true")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--no-cascade", action="store_true", help="time the interpolation only")
    ap.add_argument("--json", type=Path, default=REPO / "bench" / "out" / "scan.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="sfmaudit-bench-") as scratch:
        models, what = None, "none (--no-cascade)"
        if not args.no_cascade:
            models, what = models_for_bench(args.models, args.width, Path(scratch))
        print(f"networks: {what}; onnxruntime threads: {args.threads or 'all cores'}")
        print(f"peak memory after loading models' code: {peak_rss_mb():.0f} MiB\n")
        print(HEADER)
        rows, leak_rows = [], []
        if not args.no_example and EXAMPLE.is_dir():
            start = time.perf_counter()
            with open_source(str(EXAMPLE), progress=False) as source:
                sfm = load_map(source)
                print(
                    f"# example: {sfm.num_points:,} points, {len(sfm.images)} images, "
                    f"loaded in {time.perf_counter() - start:.2f} s"
                )
                rows += time_map(
                    "example room", sfm, args.sizes, args.cameras, models, args.threads
                )
                cost = utility_cost(sfm, args.cameras)
                leak_rows.append({"utility": cost})
                print(
                    f"# localisation (compare): {cost['localised']} of {cost['queries']} queries,"
                    f" {cost['first_variant_s_per_query']:.3f} s per query for the first variant "
                    f"(SIFT included), {cost['next_variant_s_per_query']:.3f} s for each next one"
                )
                if models is not None:
                    for size in args.sizes:
                        cost = leak_cost(sfm, size, args.cameras, models, args.threads)
                        leak_rows.append(cost)
                        p = cost["per_camera_s"]
                        print(
                            f"# leak score at {size}: scan {p['scan_s']:.3f} s/camera, of it "
                            f"references {p['references_s']:.4f}; re-id {p['reid_query_s']:.3f}"
                            f" + gallery {p['reid_gallery_s']:.3f}; subsets {p['subsets_s']:.3f}"
                            f" -> cost x{cost['ratio_references_reid']:.3f} (references + re-id),"
                            f" x{cost['ratio_with_subsets']:.3f} with subset attacks"
                        )
        if not args.no_synthetic:
            start = time.perf_counter()
            sfm = synthetic_map(args.points, 200)
            print(
                f"# synthetic: {sfm.num_points:,} points, {len(sfm.images)} cameras, built in "
                f"{time.perf_counter() - start:.2f} s, arrays "
                f"{(sfm.xyz.nbytes + sfm.descriptors.nbytes + sfm.rgb.nbytes) / 2**20:.0f} MiB"
            )
            rows += time_map(
                f"synthetic {sfm.num_points / 1e6:g}M",
                sfm,
                args.sizes,
                args.cameras,
                models,
                args.threads,
            )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps(
            {"networks": what, "threads": args.threads, "rows": rows, "leak_cost": leak_rows},
            indent=2,
        )
    )
    print(
        f"\nseconds per camera, averaged over the timed cameras; peak MiB is the process peak "
        f"so far (ru_maxrss). JSON: {args.json}"
    )


if __name__ == "__main__":
    main()
