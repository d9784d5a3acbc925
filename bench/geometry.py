"""What the geometry head's inferred shapes buy at a registered camera's observed keypoints.

For each of `--cameras` cameras spread over MAP: its own observed keypoints (positions and
descriptors from the database) are decoded and pasted over the cascade z+D image through the
true shapes (what `--strip unmatched` ships: the bound), the inferred ones (each hypothesis the
scan tries, weighted by the head's confidence as the scan pastes them), or one of each; it
prints SSIM at `--size` and each hypothesis' median angle and scale errors on those keypoints
(bench/results/geometry.md).

    python bench/geometry.py examples/room [--images DIR] [--models models] [--size 256]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit.attack import ViewContext, make_attack  # noqa: E402
from sfmaudit.geometry import hypotheses, open_geometry  # noqa: E402
from sfmaudit.keypoints import (  # noqa: E402
    CameraKeypoints,
    angular_error_deg,
    frame_angles,
    frame_scales,
)
from sfmaudit.models import SessionCache, load_manifest  # noqa: E402
from sfmaudit.patches import blend, paste  # noqa: E402
from sfmaudit.scan import load_view_photo  # noqa: E402
from sfmaudit.scores import Target, score  # noqa: E402
from sfmaudit.sfmmap import load_map  # noqa: E402
from sfmaudit.source import open_source  # noqa: E402
from sfmaudit.viewpoints import plan_views  # noqa: E402


def frames(angle: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(N, 2, 2) COLMAP keypoint shapes of angles and scales."""
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    return np.stack([np.stack([c, -s], 1), np.stack([s, c], 1)], 1)


def angle_scale(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angle and isotropic scale of shapes."""
    return frame_angles(f), frame_scales(f)


def _ssim(
    kp, shapes: np.ndarray, crop, decoded, base: np.ndarray, target: Target, weights=None
) -> float:
    """SSIM of `base` under the keypoints' decoded patches pasted through `shapes`."""
    keys = CameraKeypoints(kp.xy, shapes, kp.descriptors, weights=weights)
    pasted = paste((crop.out_h, crop.out_w), crop, keys, decoded)
    return score(blend(base, pasted), target).ssim


def main() -> None:
    """One row per camera."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("map")
    ap.add_argument("--images", type=Path, default=None)
    ap.add_argument("--models", type=Path, default=REPO / "models")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--cameras", type=int, default=4)
    args = ap.parse_args()
    with open_source(args.map, None, args.images, progress=False) as source:
        sfm = load_map(source, 0)
        found = open_geometry(args.models, 2)
        if found is None or sfm.keypoints is None:
            sys.exit("bench/geometry.py: needs a geometry head, a decoder and keypoint shapes")
        head, decoder = found
        views, _ = plan_views(sfm, args.cameras, 0, 0, args.size)
        manifest = load_manifest(args.models)
        cascade = make_attack(
            sfm, manifest, SessionCache(2), size=args.size, models_dir=args.models, attrs=("z", "D")
        )
        guesses = hypotheses(head)
        names = [f"inferred ({name or 'first'})" for _, _, name in guesses]
        errs = [f"{n.split(' ', 1)[1]}: angle, scale error" for n in names]
        cols = ["camera", "keypoints", "cascade z+D", *names, "true angle, inferred scale"]
        cols += ["inferred angle, true scale", "true shapes", *errs]
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
        for view in views:
            photo, _, _ = load_view_photo(view, args.size)
            target = Target.of(photo)
            ctx = ViewContext(sfm, view, args.size, target)
            ctx.main = cascade
            base = cascade.reconstruct(ctx)
            kp = sfm.keypoints.read(sfm, view.image_id).observed(sfm, view.image_id)
            crop = view.crop(args.size)

            paste_ssim = (crop, decoder(kp.descriptors), base, target)
            true_a, true_s = angle_scale(kp.frames)
            side = max(view.camera.width, view.camera.height)
            inferred, errors = [], []
            for h, calibrated, _ in guesses:
                shapes, sure = h.guess(kp.xy, kp.descriptors, side, calibrated)
                inferred.append(_ssim(kp, shapes, *paste_ssim, weights=sure))
                pred_a, pred_s = angle_scale(shapes)
                error = angular_error_deg(pred_a, true_a)
                octaves = np.median(np.abs(np.log2(pred_s / true_s)))
                errors.append(f"{np.median(error):.1f}°, {octaves:.2f}")
            pred_a, pred_s = angle_scale(guesses[0][0].frames(kp.xy, kp.descriptors, side))
            cells = [
                score(base, target).ssim,
                *inferred,
                _ssim(kp, frames(true_a, pred_s), *paste_ssim),
                _ssim(kp, frames(pred_a, true_s), *paste_ssim),
                _ssim(kp, kp.frames, *paste_ssim),
            ]
            print(
                f"| {view.name} | {len(kp)} | "
                + " | ".join(f"{c:.3f}" for c in cells)
                + " | "
                + " | ".join(errors)
                + " |"
            )


if __name__ == "__main__":
    main()
