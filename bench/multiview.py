"""Orientations pooled over a point's views against one view's guess, on held-out maps.

    python bench/multiview.py [--scenes kitchen,statue,strecha_herzjesu] [--cameras 8]
        [--cache cache] [--out bench/results]

For up to `--cameras` registered images of each scene (built with `train build
--keep-project`, so the database holds the true shapes), the shipped head's guess at the
image's observations is decoded alone and pooled with the views sharing its points
(`sfmaudit.multiview`, as the scan does). Reported: median orientation error, share within
22.5°, and the SSIM (grey, 256 px long side) of the decoded patches pasted confidence-weighted
through each guess onto mid-grey, against the photo.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from skimage.metrics import structural_similarity

from sfmaudit.geometry import (
    GeometryHead,
    load_geometry_entry,
    observed_points,
    other_view,
    shapes,
)
from sfmaudit.keypoints import angular_error_deg, frame_angles, paste_pyramid
from sfmaudit.leak import GREY
from sfmaudit.multiview import pooled_orientation, sharing_views, view_guess
from sfmaudit.patches import PRIOR, PatchDecoder, load_decoder_entry
from sfmaudit.sfmmap import load_map
from sfmaudit.source import open_source
from sfmaudit.train.build import kept_project

ROOT = Path(__file__).resolve().parent.parent
LONG = 256


def camera_rows(sfm, images: Path, image_id: int, head, decoder) -> dict | None:
    """Errors and SSIM of the head's guess and of the pooled one at one registered image."""
    image = sfm.images[image_id]
    found = observed_points(sfm, image_id)
    true = sfm.keypoints.read(sfm, image_id) if sfm.keypoints else None
    if found is None or true is None or len(found[0]) <= head.entry.neighbours:
        return None
    points, xy, descriptors = found
    rows = {int(r): i for i, r in enumerate(true.rows)}
    idx = sfm.observations(image_id)[1]
    truth = frame_angles(true.frames[[rows[int(r)] for r in idx]])
    camera = sfm.cameras[image.camera_id]
    side = max(camera.width, camera.height)
    log_probs, log2_scale = head.raw(xy, descriptors, side)
    own = view_guess(sfm, points, log_probs, camera, image.cam_from_world)
    others = [other_view(sfm, head, i) for i in sharing_views(sfm, points, image_id)]
    pooled = pooled_orientation(own, [o for o in others if o is not None])
    f = LONG / side
    shape = (round(camera.height * f), round(camera.width * f))
    photo = cv2.imread(str(images / image.name))[..., ::-1].astype(np.float32) / 255
    photo = cv2.resize(photo, shape[::-1], interpolation=cv2.INTER_AREA).mean(-1)
    patches = decoder(descriptors)
    out = {}
    for name, scores in (("head", log_probs), ("pooled", pooled)):
        frames, sure = shapes(scores, log2_scale)
        acc, weight = paste_pyramid(shape, xy * f, frames * f, patches, weights=sure)
        grey = ((acc + PRIOR * GREY) / (weight + PRIOR)[..., None]).mean(-1)
        err = angular_error_deg(frame_angles(frames), truth)
        out[name] = {
            "median_deg": float(np.median(err)),
            "within_22_5": float((err <= 22.5).mean()),
            "ssim": float(structural_similarity(grey, photo, data_range=1.0)),
        }
    return out


def main() -> None:
    """Run the scenes and write multiview.json / multiview.md."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="kitchen,statue,strecha_herzjesu")
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--cache", type=Path, default=ROOT / "cache")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results")
    args = ap.parse_args()
    head = GeometryHead(load_geometry_entry(ROOT / "models"), 2)
    decoder = PatchDecoder(load_decoder_entry(ROOT / "models"), 2)
    start, results = time.perf_counter(), {}
    for scene in args.scenes.split(","):
        project, images = kept_project(args.cache, scene)
        with open_source(str(project), None, images, progress=False) as source:
            sfm = load_map(source, 0)
        ids = sorted(sfm.images)
        picked = ids[:: max(1, len(ids) // args.cameras)][: args.cameras]
        found = [camera_rows(sfm, images, i, head, decoder) for i in picked]
        results[scene] = [r for r in found if r is not None]
    wall = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "multiview.json").write_text(json.dumps(results, indent=1))
    lines = [
        "# Orientations pooled over each point's views (`sfmaudit.multiview`)",
        "",
        f"`python bench/multiview.py`: {args.cameras} registered images per held-out scene, "
        f"their observed keypoints; the shipped head alone against its guesses pooled over up "
        f"to 3 views sharing the points; patches pasted confidence-weighted onto grey, SSIM at "
        f"{LONG} px. Wall {wall:.0f} s.",
        "",
        "| scene | cameras | median error, head | pooled | within 22.5°, head | pooled "
        "| paste SSIM, head | pooled |",
        "|---|---|---|---|---|---|---|---|",
    ]
    every = [r for rows in results.values() for r in rows]
    for scene, rows in [*results.items(), ("all", every)]:
        mean = {g: {k: np.mean([r[g][k] for r in rows]) for k in rows[0][g]} for g in rows[0]}
        h, p = mean["head"], mean["pooled"]
        lines.append(
            f"| {scene} | {len(rows)} | {h['median_deg']:.1f}° | {p['median_deg']:.1f}° "
            f"| {h['within_22_5']:.0%} | {p['within_22_5']:.0%} | {h['ssim']:.3f} "
            f"| {p['ssim']:.3f} |"
        )
    (args.out / "multiview.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
