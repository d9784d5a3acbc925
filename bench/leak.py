"""The leak score, measured: every compare variant on real maps, and the controls that calibrate it.

For each scene (the bundled room, and held-out scenes of the training build cache) this runs
`compare`'s pipeline on the standard what-ifs (no color, no sift, both, keep 50 %, keep 20 %)
and writes, per variant: SSIM, MAE, the no-information reference, the leak score with its
interval, re-identification rates beside chance. It checks that removing attributes never
raises the mean leak beyond its interval, and scores controls on the same cameras — the photo
itself, the photo blurred (Gaussian, sigma in pixels at the scored size), the flat references —
so the default gate can be read against images a person does or does not recognise.

    python bench/leak.py [--cache /root/sfm-cache] [--scenes kitchen,statue] [--size 256]
                         [--cameras 8] [--out bench/results/leak.md]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit.api import Request, audit  # noqa: E402
from sfmaudit.leak import (  # noqa: E402
    Candidate,
    best_leak,
    reference_candidates,
    reference_of,
)
from sfmaudit.plan import ScanOptions  # noqa: E402
from sfmaudit.reidentify import identify  # noqa: E402
from sfmaudit.results import reid_metrics  # noqa: E402
from sfmaudit.scan import load_view_photo  # noqa: E402
from sfmaudit.scores import Target, score  # noqa: E402
from sfmaudit.sfmmap import SfmMap, choose_track_elements, load_map  # noqa: E402
from sfmaudit.source import open_source  # noqa: E402
from sfmaudit.strip import StripSpec  # noqa: E402

EXAMPLE = REPO / "examples" / "room"
SPECS = [
    None,
    StripSpec(color=True),
    StripSpec(sift=True),
    StripSpec(color=True, sift=True),
    StripSpec(keep=0.5),
    StripSpec(keep=0.2),
]
BLURS = (2, 4, 8, 16)  # Gaussian sigma in pixels of the scored image (short side --size)
HELD_OUT = ("kitchen", "bedroom", "strecha_herzjesu", "statue")


def cache_map(cache: Path, name: str, seed: int) -> SfmMap:
    """A built scene as `load_map` reads a release: one descriptor per point (seeded track
    element) and, where `train keypoints` extracted them, every photo's keypoint shapes."""
    from bench.quality import scene_keypoints
    from sfmaudit.train.scene import load_scene

    scene = load_scene(cache / name)
    chosen = choose_track_elements(scene.sfm.track_offsets, seed)
    keypoints = scene_keypoints(cache, scene)
    return replace(scene.sfm, descriptors=scene.track_descriptors[chosen], keypoints=keypoints)


def controls(plan, gallery) -> list[dict]:
    """Leak and re-identification of the photo itself, blurred photos and flat guesses."""
    rows = []
    colour = plan.variants[0].colour
    for view in plan.views:
        photo, _, _ = load_view_photo(view, plan.size)
        if photo is None or view.image_id is None:
            continue
        target = Target.of(photo)
        refs = reference_candidates(target, colour)
        reference = reference_of(refs)
        guesses = {"photo": photo}
        guesses |= {f"blur {s}": cv2.GaussianBlur(photo, (0, 0), s) for s in BLURS}
        for c in refs:
            flat = colour if c.name == "mean colour" else np.full(3, 0.5)
            guesses[c.name] = np.broadcast_to(flat, photo.shape).astype(np.float32)
        for name, image in guesses.items():
            scored = score(image, target)
            leak = best_leak([Candidate(name, "attack", scored)], reference)
            row = {"camera": view.name, "guess": name, "ssim": scored.ssim, "leak": leak.ssim}
            if gallery is not None:
                emb = gallery.net.embed([image])[0]
                row["reid"] = identify(gallery, plan.sfm, view.image_id, emb)
            rows.append(row)
    return rows


def run_scene(name: str, sfm: SfmMap, options: ScanOptions) -> dict:
    """Every variant of one scene on the same cameras, and the controls."""
    start = time.perf_counter()
    # The API's compare, without localisation: the same summary `sfmaudit compare` writes.
    done = audit(Request(sfm, tuple(SPECS), options, compare=True))
    plan, records = done.plan, done.summary["variants"]
    rows = []
    for rec in records:
        cams = [c for c in rec["cameras"] if c["scores"]]
        rows.append(
            {
                "variant": rec["label"],
                "attack": f"{rec['attack']} {rec['variant']}",
                "cameras": len(cams),
                "ssim": rec["aggregate"]["mean"].get("ssim"),
                "mae": rec["aggregate"]["mean"].get("mae"),
                "ref_ssim": _mean([c["reference"]["ssim"] for c in cams]),
                "ref_mae": _mean([c["reference"]["mae"] for c in cams]),
                "leak": rec["leak"]["ssim"],
                "leak_mae": rec["leak"]["mae"],
                "reid": rec["leak"]["reid"],
                "per_camera": [
                    {"camera": c["name"], "leak": c["leak"]["ssim"], "ssim": c["scores"]["ssim"]}
                    for c in cams
                ],
            }
        )
    return {
        "scene": name,
        "points3D": sfm.num_points,
        "images": len(sfm.images),
        "variants": rows,
        "monotone": monotone(plan.variants, rows),
        "controls": controls(plan, plan.gallery),
        "seconds": time.perf_counter() - start,
    }


def monotone(variants, rows: list[dict]) -> list[dict]:
    """For each pair (holder, held): mean leak of the held within the holder's interval."""
    out = []
    for a, ra in zip(variants, rows, strict=True):
        for b, rb in zip(variants, rows, strict=True):
            if a is b or not a.holds(b) or not ra["leak"] or not rb["leak"]:
                continue
            ok = rb["leak"]["mean"] <= ra["leak"]["ci"][1] + 1e-12
            out.append({"holder": a.label, "held": b.label, "ok": ok})
    return out


def _mean(values: list[float]) -> float | None:
    """Mean, None for no values."""
    return float(np.mean(values)) if values else None


def _f(value: float | None, digits: int = 3) -> str:
    """Table cell."""
    return "–" if value is None else f"{value:.{digits}f}"


def _pct(value: float | None) -> str:
    """Percent cell."""
    return "–" if value is None else f"{value:.0%}"


def write_md(out: Path, scenes: list[dict], options: ScanOptions, seconds: float) -> None:
    """bench/results/leak.md from the per-scene results."""
    lines = [
        "# The leak score on real maps (bench/leak.py)",
        "",
        f"Size {options.size} (short side, whole frame), up to {options.max_cameras} cameras per "
        f"scene spread over the map, seed {options.seed}, the shipped cascade with subset "
        "attacks; leak = (SSIM − SSIM_ref) / (1 − SSIM_ref), best over every attack a variant "
        "allows and every variant it holds; interval: 95 % bootstrap over cameras (the range "
        "under five cameras). Re-identification: rank of the true photo (or a photo seeing half "
        "of its points) among all the map's photos; chance per camera from its hits. "
        f"Wall time {seconds:.0f} s.",
        "",
    ]
    for sc in scenes:
        lines += [
            f"## {sc['scene']} ({sc['points3D']:,} points, {sc['images']} images)",
            "",
            "| variant | attack | cameras | SSIM | MAE | ref SSIM | ref MAE | leak [95 % CI] | "
            "leak (MAE) | re-id top-1 (chance) | top-5 (chance) | re-id above chance |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in sc["variants"]:
            leak, reid = r["leak"], r["reid"] or {}
            ci = f"{_f(leak['mean'])} [{_f(leak['ci'][0])}, {_f(leak['ci'][1])}]" if leak else "–"
            lines.append(
                f"| {r['variant']} | {r['attack']} | {r['cameras']} | {_f(r['ssim'])} | "
                f"{_f(r['mae'])} | {_f(r['ref_ssim'])} | {_f(r['ref_mae'])} | {ci} | "
                f"{_f((r['leak_mae'] or {}).get('mean'))} | "
                f"{_pct(reid.get('top1'))} ({_pct(reid.get('chance_top1'))}) | "
                f"{_pct(reid.get('top5'))} ({_pct(reid.get('chance_top5'))}) | "
                f"{_f(reid.get('lift'), 2)} |"
            )
        bad = [m for m in sc["monotone"] if not m["ok"]]
        lines += [
            "",
            f"Monotone: {len(sc['monotone']) - len(bad)} of {len(sc['monotone'])} "
            "(holder, held) pairs have the held variant's mean leak within the holder's "
            "interval"
            + (": " + ", ".join(f"{m['held']} > {m['holder']}" for m in bad) if bad else "."),
            "",
        ]
    lines += _controls_md(scenes)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _controls_md(scenes: list[dict]) -> list[str]:
    """The calibration table: controls' leak and re-identification over every scene's cameras."""
    rows: dict[str, list[dict]] = {}
    for sc in scenes:
        for c in sc["controls"]:
            rows.setdefault(c["guess"], []).append(c)
    lines = [
        "## Controls (every scene's cameras pooled)",
        "",
        "| guess | cameras | SSIM | leak (mean, min–max) | re-id top-1 | top-5 | chance top-1 | "
        "re-id above chance |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for guess, cs in rows.items():
        leaks = [c["leak"] for c in cs]
        reids = [c["reid"] for c in cs if c.get("reid")]
        top1 = _mean([r["hit_top1"] for r in reids]) if reids else None
        top5 = _mean([r["hit_top5"] for r in reids]) if reids else None
        chance = _mean([r["chance_top1"] for r in reids]) if reids else None
        lift = _mean([reid_metrics(r)["reid"] for r in reids]) if reids else None
        lines.append(
            f"| {guess} | {len(cs)} | {_f(_mean([c['ssim'] for c in cs]))} | "
            f"{_f(_mean(leaks))} ({_f(min(leaks))}–{_f(max(leaks))}) | {_pct(top1)} | "
            f"{_pct(top5)} | {_pct(chance)} | {_f(lift, 2)} |"
        )
    return [*lines, ""]


def main() -> None:
    """Run the bench and write its Markdown and JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/root/sfm-cache"))
    ap.add_argument("--scenes", default=",".join(HELD_OUT))
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "leak.md")
    args = ap.parse_args()
    options = ScanOptions(
        size=args.size,
        seed=args.seed,
        max_cameras=args.cameras,
        threads=args.threads,
        models_dir=REPO / "models",
    )
    start = time.perf_counter()
    scenes = []
    with open_source(str(EXAMPLE), progress=False) as source:
        scenes.append(run_scene("examples/room", load_map(source, args.seed), options))
    for name in [s for s in args.scenes.split(",") if s]:
        if (args.cache / name / "scene.npz").is_file():
            scenes.append(run_scene(name, cache_map(args.cache, name, args.seed), options))
        else:
            print(f"skipping {name}: not built in {args.cache}", file=sys.stderr)
    seconds = time.perf_counter() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_md(args.out, scenes, options, seconds)
    args.out.with_suffix(".json").write_text(json.dumps(scenes, indent=1) + "\n")
    print(args.out.read_text())


if __name__ == "__main__":
    main()
