"""The README gallery: the attack on the bundled example map, one PNG strip per camera.

Each strip is projected points | z+D | z+D+C | z+D+G (patches through inferred shapes) and
its patch RefineNet in the paper's setting (one descriptor per point, no keypoint geometry) |
z+D, z+D+C and z+D+C's patch RefineNet in the release setting (the camera's own keypoints,
shapes and descriptors from the database, decoded and pasted over the cascade's image) | the
original photo, made by the same code as `sfmaudit scan` (plan_views,
make_attack, scan_view) with whatever models are installed; with none, the interpolation
fallback, and the README says so. Cameras are not hand-picked: `--cameras N` of the registered
images spread over the map by farthest-point sampling from `--seed`, as `scan --max-cameras N`
picks them.

Writes docs/gallery/<camera>.png (stale PNGs there are removed) and rewrites the part of
README.md between `<!-- gallery:start -->` and `<!-- gallery:end -->` (appending a "## Gallery"
section with the markers when they are absent); nothing else in README.md changes.

    python examples/make_gallery.py [--models models/] [--cameras 4] [--size 256] [--seed 0]
        [--threads 0]
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

# As the CLI does (sfmaudit/__init__.py), before numpy loads OpenBLAS: see the note there.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit.attack import CascadeAttack as Attack  # noqa: E402
from sfmaudit.attack import make_attack  # noqa: E402
from sfmaudit.cascade import SessionCache, default_models_dir, load_manifest  # noqa: E402
from sfmaudit.errors import InputError  # noqa: E402
from sfmaudit.geometry import InferredPatchAttack, hypotheses, open_geometry  # noqa: E402
from sfmaudit.patch_refine import PatchRefineAttack, open_patch_refine  # noqa: E402
from sfmaudit.patches import PatchAttack, load_decoder_entry  # noqa: E402
from sfmaudit.scan import Memo, image_thumb, load_view_photo, scan_view  # noqa: E402
from sfmaudit.sfmmap import load_map  # noqa: E402
from sfmaudit.source import open_source  # noqa: E402
from sfmaudit.strip import StripSpec, strip  # noqa: E402
from sfmaudit.viewpoints import plan_views  # noqa: E402

EXAMPLE = REPO / "examples" / "room"
GALLERY = REPO / "docs" / "gallery"
README = REPO / "README.md"
START, END = "<!-- gallery:start -->", "<!-- gallery:end -->"
GAP = 4  # white pixels between the panels of a strip
MAX_BYTES = 2_000_000  # the gallery ships in the repository: keep it small (9 panels a strip)
NETS = {"visib": "VisibNet", "coarse": "CoarseNet", "refine": "RefineNet"}


def replace_section(text: str, body: str) -> str:
    """`text` with the lines between the gallery markers replaced by `body`.

    Without the markers, a "## Gallery" section holding them is appended at the end.
    """
    block = f"{START}\n{body.strip()}\n{END}"
    if START not in text or END not in text:
        return text.rstrip("\n") + f"\n\n## Gallery\n\n{block}\n"
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return head + block + tail


def file_stem(name: str) -> str:
    """A safe PNG name for an image name ('sub/view 1.jpg' -> 'sub_view_1')."""
    stem = Path(name).with_suffix("").as_posix()
    return re.sub(r"[^A-Za-z0-9_-]+", "_", stem).strip("_") or "camera"


def strip_png(panels: list[np.ndarray]) -> bytes:
    """The panels side by side with white gaps, as PNG bytes (maximum compression)."""
    gap = np.full((panels[0].shape[0], GAP, 3), 255, np.uint8)
    row = np.hstack([part for p in panels for part in (gap, p)][1:])
    ok, data = cv2.imencode(
        ".png", cv2.cvtColor(row, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]
    )
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def attack_text(attack: Attack, models_dir: Path) -> str:
    """Which attack and models made the reconstructions, in one line."""
    if attack.cascade is None:
        return (
            f"**interpolation fallback** (no trained model installed in `{models_dir.name}/`): "
            "the projected colours interpolated, a floor rather than what a learned attacker "
            "recovers"
        )
    parts = []
    for entry in attack.cascade.entries:
        steps = (entry.meta.get("training") or {}).get("steps")
        parts.append(f"{NETS[entry.net]} (`{entry.path.name}`, {steps} training steps)")
    vis = {"net": "VisibNet", "sparse": "VisibSparse", "none": "none"}[attack.visibility]
    text = (
        f"learned cascade, input {'+'.join(attack.attrs)}: {' → '.join(parts)}; "
        f"visibility step: {vis}"
    )
    trained_on = {
        name
        for entry in attack.cascade.entries
        for name in (entry.meta.get("training") or {}).get("scenes") or []
    }
    if EXAMPLE.name in trained_on:
        text += f" (**not held out**: `{EXAMPLE.name}` was a training scene)"
    return text


PANELS = (
    "paper z+D",
    "paper z+D+C",
    "paper z+D+G",
    "paper z+D+G, patch RefineNet",
    "release z+D",
    "release z+D+C",
    "release z+D+C, patch RefineNet",
)
PLAIN = ("paper z+D", "paper z+D+C")  # what shows without a decoder


def gallery_body(rows: list[dict], attack: Attack, models_dir: Path, args, release: bool) -> str:
    """The markdown between the markers: how it was made, then one table row per camera."""
    setting = (
        " Paper setting (the map as `--strip keypoints` writes it): z+D+G, the camera's "
        "observed points with their own descriptors, their orientation and scale inferred by "
        "`geometry.onnx` from the neighbourhood (each of the scan's hypotheses, the map-trained "
        "head through its calibration or the photo-only `geometry_photos.onnx` at its own "
        "scale, whichever the patch RefineNet scores higher at that camera, as the scan's leak "
        "takes the best), decoded and pasted over the z+D image (`sfmaudit/geometry.py`). "
        "Release setting: each camera's own keypoints (affine shape "
        "and descriptor, as the map's `database.db` ships them) decoded by `decoder.onnx` and "
        "pasted over the cascade's image (`sfmaudit/patches.py`). Patch RefineNet: "
        "`patch_refine.onnx` reading the cascade's image and those patches "
        "(`sfmaudit/patch_refine.py`)."
        if release
        else " No descriptor decoder installed: the release setting is not shown."
    )
    shown = [p for p in PANELS if release or p in PLAIN]
    lines = [
        f"The attack on the bundled synthetic map `examples/room` at {args.size}², "
        f"{len(rows)} cameras spread over the map (seed {args.seed}, not hand-picked), "
        f"made by `python examples/make_gallery.py`. Paper setting: "
        f"{attack_text(attack, models_dir)}.{setting}",
        "Each strip: the projected points the attacker holds (magenta: dropped as occluded) | "
        + " | ".join(shown)
        + " | the original photo. SSIM of each reconstruction:",
        "",
        "| camera | strip | " + " | ".join(shown) + " |",
        "|---|---|" + "---|" * len(shown),
    ]
    for r in rows:
        cells = " | ".join(f"{r['ssim'][p]:.3f}" for p in shown)
        lines.append(f"| {r['camera']} | ![{r['camera']}]({r['png']}) | {cells} |")
    return "\n".join(lines)


def _attacks(sfm, models_dir: Path, size: int, threads: int):
    """The z+D+C and z+D cascades (scan's defaults) and, with a decoder, the paper setting's
    and the release setting's patch attacks on them (each with its patch RefineNet)."""
    manifest, cache = load_manifest(models_dir), SessionCache(threads)
    full = make_attack(sfm, manifest, cache, size=size, models_dir=models_dir)
    depth_sift = make_attack(
        sfm, manifest, cache, size=size, models_dir=models_dir, attrs=("z", "D")
    )
    entry = load_decoder_entry(models_dir)
    found = open_geometry(models_dir, max(1, threads))
    refiner = open_patch_refine(models_dir, max(1, threads))
    if entry is None or sfm.keypoints is None or full.cascade is None or not found or not refiner:
        return full, depth_sift, (), ()
    head, decoder = found
    # The paper's setting: the points' descriptors, shapes inferred from context, by each of
    # the scan's hypotheses (calibrated scale; a second head, or the head's own scale).
    paper = []
    for h, calibrated, name in hypotheses(head):
        inferred = InferredPatchAttack(
            ("z", "D"), decoder, depth_sift.name, head=h, calibrated=calibrated, hypothesis=name
        )
        paper.append((inferred, PatchRefineAttack(inferred, refiner)))
    true = PatchAttack(("z", "D", "C"), decoder, full.name)
    release = (PatchAttack(("z", "D"), decoder, depth_sift.name), true)
    return full, depth_sift, paper, (*release, PatchRefineAttack(true, refiner))


def _images(sfm, view, cascades, size, photo, patches):
    """One setting's result and each attack's image, cascades first (the map as it is)."""
    memo: Memo = {}  # every attack's image and scores, by (points, attack key)
    result = scan_view(
        sfm, view, cascades, size, photo, None, thumb=size, floor=False, memo=memo,
        patches=patches,
    )  # fmt: skip
    return result, [memo[((), a.key)] for a in (*cascades[::-1], *patches)]


def _paper_images(sfm, view, cascades, size, photo, hypotheses):
    """`_images` of the scale hypothesis whose patch RefineNet scores best at this view (the
    one a scan's leak reports); the cascades alone where there is none."""
    if not hypotheses:
        return _images(sfm, view, cascades, size, photo, ())
    runs = [_images(sfm, view, cascades, size, photo, h) for h in hypotheses]
    return max(runs, key=lambda run: run[1][-1][1].ssim)


def make_gallery(
    models_dir: Path, cameras: int, size: int, seed: int, threads: int, out: Path
) -> tuple[list[dict], Attack, bool]:
    """Attack `cameras` spread-out views of the example, write their strips into `out`."""
    with open_source(EXAMPLE, progress=False) as source:
        sfm = load_map(source, seed)
        full, depth_sift, paper, release = _attacks(sfm, models_dir, size, threads)
        bare = strip(sfm, StripSpec.parse(["keypoints"]))  # what the paper's attacker holds
        views, _ = plan_views(sfm, cameras, 0, seed, size)
        out.mkdir(parents=True, exist_ok=True)
        rows, written = [], set()
        for view in views:
            photo, note, _ = load_view_photo(view, size)
            if photo is None:
                raise InputError(view.photo or EXAMPLE, f"{view.name}: {note}")
            result, shown = _paper_images(bare, view, (full, depth_sift), size, photo, paper)
            if release:
                shown += _images(sfm, view, (full, depth_sift), size, photo, release)[1][2:]
            panels = [result.thumbs["points"]]
            panels += [image_thumb(image, size) for image, _ in shown]
            panels.append(result.thumbs["photo"])
            name = f"{file_stem(view.name)}.png"
            (out / name).write_bytes(strip_png(panels))
            written.add(name)
            rel = Path(os.path.relpath(out / name, REPO)).as_posix()  # as README links it
            named = PANELS if release else PLAIN
            ssim = {p: scores.ssim for p, (_, scores) in zip(named, shown, strict=True)}
            rows.append({"camera": view.name, "png": rel, "ssim": ssim})
    for stale in out.glob("*.png"):
        if stale.name not in written:
            stale.unlink()  # a camera of an earlier run that this run did not pick
    return rows, full, bool(release)


def main(argv: list[str] | None = None) -> int:
    """Write docs/gallery/ and the README section; exit 2 on bad input."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=None, help="default: $SFMAUDIT_MODELS, models/")
    p.add_argument("--cameras", type=int, default=4)
    p.add_argument("--size", type=int, default=192)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    a = p.parse_args(argv)
    models_dir = a.models or default_models_dir()
    try:
        rows, attack, release = make_gallery(
            models_dir, a.cameras, a.size, a.seed, a.threads, GALLERY
        )
    except (InputError, ValueError) as e:
        print(f"make_gallery.py: error: {e}", file=sys.stderr)
        return 2
    body = gallery_body(rows, attack, models_dir, a, release)
    README.write_text(replace_section(README.read_text(encoding="utf-8"), body), encoding="utf-8")
    total = sum(p.stat().st_size for p in GALLERY.glob("*.png"))
    print(body)
    print(f"wrote {len(rows)} PNGs to {GALLERY} ({total / 1e6:.2f} MB) and {README}")
    if total > MAX_BYTES:
        print(f"make_gallery.py: warning: PNGs over {MAX_BYTES / 1e6:.1f} MB: use fewer --cameras")
    return 0


if __name__ == "__main__":
    sys.exit(main())
