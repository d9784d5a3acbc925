"""Single-image SIFT inversion with the descriptor decoder: what keypoint geometry is worth.

On held-out photos (default: kodak24, which no decoder run trains on), every COLMAP SIFT keypoint
of the photo (`sfmaudit train keypoints`) is decoded by the installed decoder and pasted
through its affine shape (`sfmaudit.keypoints.paste_patches`) at a `--size`² centre crop.
Rows: the no-information references; the true colours at the keypoints interpolated (what a
map's colour gives); those plus decoded patches; decoded patches on grey (no colour); decoded
patches with the geometry destroyed (random orientation, median scale); the true patches (an
upper bound for pasting). Prints and writes OUT/decoder.md and OUT/decoder.json. Needs no torch.

    python bench/decoder.py [--cache cache/] [--set kodak24] [--size 256] [--out bench/results]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.quality import num, run_bench, table  # noqa: E402
from sfmaudit.errors import InputError  # noqa: E402
from sfmaudit.interpolate import interpolate_colours  # noqa: E402
from sfmaudit.keypoints import CameraKeypoints, affine_frames, frame_scales  # noqa: E402
from sfmaudit.leak import GREY  # noqa: E402
from sfmaudit.patches import PatchDecoder, load_decoder_entry, paste_onto  # noqa: E402
from sfmaudit.render import Crop, FeatureMap  # noqa: E402
from sfmaudit.scores import Target, read_bgr, score, score_flat  # noqa: E402
from sfmaudit.train.keypoints import find_keypoint_set, sample_patches  # noqa: E402

ROWS = (
    ("grey", "flat mid-grey"),
    ("mean", "flat mean colour"),
    ("interp", "true colours at keypoints, interpolated"),
    ("decoded", "true colours + decoded patches"),
    ("decoded_grey", "decoded patches on grey (no colour)"),
    ("random_orientation", "true colours + decoded patches, random orientation"),
    ("median_scale", "true colours + decoded patches, median scale"),
    ("true_patches", "true colours + true patches (upper bound)"),
)


def keypoint_map(kp: CameraKeypoints, rgb: np.ndarray, crop: Crop) -> FeatureMap:
    """The keypoints' true colours as a feature map (depth 1): what a map's colour gives."""
    x, y, inside = crop.pixels(kp.xy)
    shape = (crop.out_h, crop.out_w)
    index = np.full(shape, -1, np.int64)
    index[y[inside], x[inside]] = np.flatnonzero(inside)
    h, w = rgb.shape[:2]
    col = np.clip(kp.xy[:, 0].astype(int), 0, w - 1)
    row = np.clip(kp.xy[:, 1].astype(int), 0, h - 1)
    colours = np.zeros((*shape, 3), np.uint8)
    colours[y[inside], x[inside]] = rgb[row[inside], col[inside]]
    depth = (index >= 0).astype(np.float32)
    return FeatureMap(depth, index, None, colours, crop)


def photo_rows(
    kp: CameraKeypoints, rgb: np.ndarray, decoder: PatchDecoder, size: int, seed: int
) -> dict[str, dict]:
    """Every row's scores on one photo."""
    h, w = rgb.shape[:2]
    crop = Crop.center(w, h, size)
    target = Target.of(crop.apply(rgb).astype(np.float32) / 255)
    base = interpolate_colours(keypoint_map(kp, rgb, crop))
    grey = np.full_like(base, GREY)
    decoded = decoder(kp.descriptors)
    rng = np.random.default_rng(seed)
    angle = rng.uniform(-np.pi, np.pi, len(kp))
    c, s = np.cos(angle), np.sin(angle)
    rotate = np.stack([np.stack([c, -s], 1), np.stack([s, c], 1)], 1)
    scales = frame_scales(kp.frames)
    median = kp.frames / scales[:, None, None] * np.median(scales)
    true = sample_patches(rgb, kp.xy, kp.frames).astype(np.float32) / 255
    with_frames = lambda frames: CameraKeypoints(kp.xy, frames, kp.descriptors)  # noqa: E731
    images = {
        "interp": base,
        "decoded": paste_onto(base, crop, kp, decoded),
        "decoded_grey": paste_onto(grey, crop, kp, decoded),
        "random_orientation": paste_onto(base, crop, with_frames(rotate @ kp.frames), decoded),
        "median_scale": paste_onto(base, crop, with_frames(median), decoded),
        "true_patches": paste_onto(base, crop, kp, true),
    }
    out = {k: score(v, target).to_dict() for k, v in images.items()}
    out["grey"] = score_flat(np.full(3, GREY), target).to_dict()
    out["mean"] = score_flat(target.image.reshape(-1, 3).mean(0), target).to_dict()
    return out


def measure(cache: Path, name: str, models: Path, size: int, limit: int, seed: int) -> dict:
    """The bench document."""
    entry = load_decoder_entry(models)
    if entry is None:
        raise InputError(models / "manifest.json", "no descriptor decoder installed")
    path = find_keypoint_set(cache, name)
    if path is None:
        raise InputError(cache, f"no keypoint set {name} (run `sfmaudit train keypoints`)")
    decoder = PatchDecoder(entry, 1)
    folder = REPO.parent / "shared" / "data" / "single" / name / "images"
    per_photo = []
    with np.load(path) as z:
        names, counts = z["names"], z["counts"]
        kps, descs = z["keypoints"], z["descriptors"]
    ends = np.cumsum(counts)
    for i, (n, a, b) in enumerate(zip(names[:limit], ends - counts, ends, strict=False)):
        photo = folder / str(n)
        if not photo.is_file():
            photo = Path(str(n))
        rgb = cv2.cvtColor(read_bgr(photo), cv2.COLOR_BGR2RGB)
        kp = CameraKeypoints(kps[a:b, :2].astype(np.float64), affine_frames(kps[a:b]), descs[a:b])
        per_photo.append(
            {"photo": str(n), "keypoints": int(b - a)}
            | photo_rows(kp, rgb, decoder, size, seed + i)
        )
    mean = {
        k: {m: float(np.mean([p[k][m] for p in per_photo])) for m in ("ssim", "mae")}
        for k, _ in ROWS
    }
    return {
        "settings": {"set": name, "size": size, "photos": len(per_photo), "seed": seed},
        "decoder": entry.describe(),
        "mean": mean,
        "per_photo": per_photo,
    }


def markdown(doc: dict) -> str:
    """The table."""
    s = doc["settings"]
    rows = [[label, num(doc["mean"][k]["ssim"]), num(doc["mean"][k]["mae"])] for k, label in ROWS]
    return (
        "\n".join(
            [
                "# Single-image SIFT inversion with the descriptor decoder",
                "",
                f"{s['photos']} held-out photos of {s['set']}, {s['size']}² centre crops, every "
                "COLMAP SIFT keypoint of the photo decoded and pasted through its shape "
                f"(decoder {doc['decoder']['file']}, support "
                f"{doc['decoder']['support']:g} scales).",
                "",
                *table(["reconstruction", "SSIM", "MAE"], rows),
            ]
        )
        + "\n"
    )


def main(argv: list[str] | None = None) -> int:
    """Run the bench."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", type=Path, default=Path("cache"))
    p.add_argument("--set", default="kodak24", help="keypoint set (photo folder name)")
    p.add_argument("--models", type=Path, default=REPO / "models")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--limit", type=int, default=24, help="photos")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    a = p.parse_args(argv)
    return run_bench(
        "decoder",
        lambda: measure(a.cache, a.set, a.models, a.size, a.limit, a.seed),
        a.out,
        markdown,
    )


if __name__ == "__main__":
    sys.exit(main())
