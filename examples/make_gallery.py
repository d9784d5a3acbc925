"""The README gallery: the attack on the bundled example map, one PNG strip per camera.

Each strip is projected points | reconstruction | original photo at 256², made by the same code
as `sfmaudit scan` (plan_views, make_attack, scan_view and its thumbnails) with whatever models
are installed; with none, the interpolation fallback, and the README says so. Cameras are not
hand-picked: `--cameras N` of the registered images spread over the map by farthest-point
sampling from `--seed`, as `scan --max-cameras N` picks them.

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

from sfmaudit.attack import Attack, make_attack  # noqa: E402
from sfmaudit.cascade import SessionCache, default_models_dir, load_manifest  # noqa: E402
from sfmaudit.errors import InputError  # noqa: E402
from sfmaudit.scan import load_view_photo, scan_view  # noqa: E402
from sfmaudit.sfmmap import load_map  # noqa: E402
from sfmaudit.source import open_source  # noqa: E402
from sfmaudit.viewpoints import plan_views  # noqa: E402

EXAMPLE = REPO / "examples" / "room"
GALLERY = REPO / "docs" / "gallery"
README = REPO / "README.md"
START, END = "<!-- gallery:start -->", "<!-- gallery:end -->"
GAP = 4  # white pixels between the panels of a strip
MAX_BYTES = 1_500_000  # the gallery ships in the repository: keep it small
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


def strip_png(thumbs: dict[str, np.ndarray]) -> bytes:
    """points | reconstruction | photo side by side, as PNG bytes (maximum compression)."""
    panels = [thumbs["points"], thumbs["recon"], thumbs["photo"]]
    gap = np.full((panels[0].shape[0], GAP, 3), 255, np.uint8)
    row = np.hstack([panels[0], gap, panels[1], gap, panels[2]])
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


def gallery_body(
    rows: list[dict], attack: Attack, models_dir: Path, args: argparse.Namespace
) -> str:
    """The markdown between the markers: how it was made, then one table row per camera."""
    kind = "interpolation (fallback)" if attack.cascade is None else f"cascade {attack.variant}"
    lines = [
        f"The attack on the bundled synthetic map `examples/room` at {args.size}², "
        f"{len(rows)} cameras spread over the map (seed {args.seed}, not hand-picked), "
        f"made by `python examples/make_gallery.py`. Attack: {attack_text(attack, models_dir)}.",
        "Each strip: the projected points the attacker holds (magenta: dropped as occluded) | "
        "the reconstruction | the original photo.",
        "",
        "| camera | points · reconstruction · photo | MAE | SSIM | PSNR | attack |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['camera']} | ![{r['camera']}]({r['png']}) | {r['mae']:.3f} | "
            f"{r['ssim']:.3f} | {r['psnr']:.2f} dB | {kind} |"
        )
    return "\n".join(lines)


def make_gallery(
    models_dir: Path, cameras: int, size: int, seed: int, threads: int, out: Path
) -> tuple[list[dict], Attack]:
    """Attack `cameras` spread-out views of the example, write their strips into `out`."""
    with open_source(EXAMPLE, progress=False) as source:
        sfm = load_map(source, seed)
        attack = make_attack(
            sfm, load_manifest(models_dir), SessionCache(threads), size=size, models_dir=models_dir
        )  # scan's defaults
        views, _ = plan_views(sfm, cameras, 0, seed, size)
        out.mkdir(parents=True, exist_ok=True)
        rows, written = [], set()
        for view in views:
            photo, note, _ = load_view_photo(view, size)
            if photo is None:
                raise InputError(view.photo or EXAMPLE, f"{view.name}: {note}")
            # The gallery shows what the attack itself makes, not the scan's per-camera floor.
            result = scan_view(sfm, view, attack, size, photo, None, thumb=size, floor=False)
            name = f"{file_stem(view.name)}.png"
            (out / name).write_bytes(strip_png(result.thumbs))
            written.add(name)
            s = result.scores
            rel = Path(os.path.relpath(out / name, REPO)).as_posix()  # as README links it
            rows.append(
                {"camera": view.name, "png": rel, "mae": s.mae, "ssim": s.ssim, "psnr": s.psnr}
            )
    for stale in out.glob("*.png"):
        if stale.name not in written:
            stale.unlink()  # a camera of an earlier run that this run did not pick
    return rows, attack


def main(argv: list[str] | None = None) -> int:
    """Write docs/gallery/ and the README section; exit 2 on bad input."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=None, help="default: $SFMAUDIT_MODELS, models/")
    p.add_argument("--cameras", type=int, default=4)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    a = p.parse_args(argv)
    models_dir = a.models or default_models_dir()
    try:
        rows, attack = make_gallery(models_dir, a.cameras, a.size, a.seed, a.threads, GALLERY)
    except (InputError, ValueError) as e:
        print(f"make_gallery.py: error: {e}", file=sys.stderr)
        return 2
    body = gallery_body(rows, attack, models_dir, a)
    README.write_text(replace_section(README.read_text(encoding="utf-8"), body), encoding="utf-8")
    total = sum(p.stat().st_size for p in GALLERY.glob("*.png"))
    print(body)
    print(f"wrote {len(rows)} PNGs to {GALLERY} ({total / 1e6:.2f} MB) and {README}")
    if total > MAX_BYTES:
        print(f"make_gallery.py: warning: PNGs over {MAX_BYTES / 1e6:.1f} MB: use fewer --cameras")
    return 0


if __name__ == "__main__":
    sys.exit(main())
