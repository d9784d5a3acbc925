"""The paper's setting on held-out scenes, attacked as `sfmaudit compare` attacks it.

For each validation scene built with `sfmaudit train build --keep-project` (a COLMAP project:
model, database, photos), one `compare` (the Python API, so every attack, plan and score is
the tool's own) of the map as it is (release setting: keypoint shapes) beside the paper's
inputs: z+D+C (`--strip keypoints`), z+D (`color,keypoints`), z+C (`sift`), z (`color,sift`)
and z+D+C at 20 % of the points. Per variant the camera's best attack's SSIM, three ways:

* cascades: the best cascade or interpolation (the paper's attack; no patches);
* + inferred patches: also the decoded patches pasted through guessed shapes (`patches zD+G`);
* all: also the patch RefineNet over them (`cascade zD+G`), i.e. what `compare` reports.

It checks issue 23's targets and counts how often the attack that reads all of a variant's
attributes is beaten by one reading fewer, or by a flat guess. Writes OUT/paper_setting.md
and .json.

    python bench/paper_setting.py [--cache cache/] [--scenes kitchen,strecha_herzjesu,statue]
        [--size 256] [--max-cameras 12] [--frame centre] [--out bench/results]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does, before numpy loads

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit.api import Request, audit  # noqa: E402
from sfmaudit.gate import Gate  # noqa: E402
from sfmaudit.plan import ScanOptions  # noqa: E402
from sfmaudit.strip import StripSpec  # noqa: E402
from sfmaudit.train.build import kept_project  # noqa: E402

VARIANTS = {  # label -> (strip items, keep)
    "release z+D+C+K": ((), 1.0),
    "z+D+C": (("keypoints",), 1.0),
    "z+D": (("color", "keypoints"), 1.0),
    "z+C": (("sift",), 1.0),
    "z": (("color", "sift"), 1.0),
    "z+D+C 20 %": (("keypoints",), 0.2),
    "bound z+D+C+K observed": (("unmatched",), 1.0),
    "bound z+D+K observed": (("color", "unmatched"), 1.0),
    "bound z+D+C+K observed 20 %": (("unmatched",), 0.2),
}
LEVELS = ("cascades", "+ inferred patches", "all")


def level_of(name: str) -> int:
    """0 for cascades and interpolation, 1 for patches pasted on guesses, 2 for the net."""
    first = name.split(",")[0]  # a composite: the level of the structure it keeps
    if first.startswith("cascade ") and first.endswith(("+G", "+K")):
        return 2
    return 1 if first.startswith("patches") else 0


def reads(name: str, inferred: bool = False) -> set[str]:
    """The map attributes an attack reads, from its name ('cascade zD+G' -> z, D; a composite
    'patches zD+G, colour of cascade zDC' also reads C). G, keypoint geometry inferred from
    the descriptors and their layout, is computed from D, not read from the map: it counts
    only with `inferred` (the stricter count, which also asks the inferred-geometry attack
    to beat the plain cascade reading the same attributes)."""
    word = name.split(",")[0].split()[-1] if name != "interpolation" else "zC"
    found = set(word.replace("+", "")) | ({"C"} if ", colour of " in name else set())
    return found if inferred else found - {"G"}


def camera_rows(summary: dict) -> dict[str, list[dict]]:
    """Per variant label, each scored camera's candidates by name (attacks) and references."""
    rows: dict[str, list[dict]] = {}
    for label, variant in zip(VARIANTS, summary["variants"], strict=True):
        for cam in variant["cameras"]:
            if not cam.get("candidates"):
                continue
            attacks = {c["name"]: c["ssim"] for c in cam["candidates"] if c["kind"] == "attack"}
            flat = max(c["ssim"] for c in cam["candidates"] if c["kind"] != "attack")
            rows.setdefault(label, []).append(
                {"name": cam["name"], "attacks": attacks, "flat": flat}
            )
    return rows


def best(attacks: dict[str, float], level: int) -> float:
    """The best SSIM among attacks up to `level`."""
    return max(v for k, v in attacks.items() if level_of(k) <= level)


def beaten(cam: dict, inferred: bool = False) -> tuple[bool, bool]:
    """Whether the best attack reading every attribute of the variant loses to one reading
    fewer, and whether a flat guess beats every attack."""
    attacks = cam["attacks"]
    most = max((reads(k, inferred) for k in attacks), key=len)
    full = max(v for k, v in attacks.items() if reads(k, inferred) == most)
    subsets = [v for k, v in attacks.items() if reads(k, inferred) < most]
    return bool(subsets) and max(subsets) > full, cam["flat"] > max(attacks.values())


def scene_summary(project: Path, images: Path, args) -> dict:
    """One compare of the map and the paper-setting variants."""
    specs = [
        StripSpec.parse(list(items), keep=keep, seed=args.seed) if items or keep < 1 else None
        for items, keep in VARIANTS.values()
    ]
    options = ScanOptions(
        size=args.size,
        seed=args.seed,
        max_cameras=args.max_cameras,
        virtual=0,
        reid=False,
        frame=args.frame,
        threads=1,
    )
    with tempfile.TemporaryDirectory() as out:
        request = Request(
            project, tuple(specs), options, Gate.parse(()), compare=True,
            out=Path(out) / "r", images=images,
        )  # fmt: skip
        return audit(request).summary


def report(per_scene: dict[str, dict[str, list[dict]]], args, wall: float) -> tuple[str, dict]:
    """The markdown and the JSON of every scene's rows."""

    def mean(label: str, level: int, scenes=None) -> float:
        cams = [c for s, rows in per_scene.items() if scenes in (None, s) for c in rows[label]]
        return float(np.mean([best(c["attacks"], level) for c in cams]))

    lines = [
        "# The paper's setting on held-out scenes, as `compare` attacks it",
        "",
        f"`python bench/paper_setting.py`: scenes {', '.join(per_scene)} (held out of every "
        f"training run), at most {args.max_cameras} cameras each, {args.size}² "
        f"({args.frame} frame), seed {args.seed}; mean over cameras of the best attack's SSIM. "
        f"Wall {wall:.0f} s on the shared 2-core machine.",
        "",
        "| variant | " + " | ".join(LEVELS) + " |",
        "|---|" + "---|" * len(LEVELS),
    ]
    for label in VARIANTS:
        lines.append(f"| {label} | " + " | ".join(f"{mean(label, i):.3f}" for i in range(3)) + " |")
    lines += ["", "By scene (all attacks):", "", "| scene | " + " | ".join(VARIANTS) + " |"]
    lines.append("|---|" + "---|" * len(VARIANTS))
    for scene in per_scene:
        vals = " | ".join(f"{mean(label, 2, scene):.3f}" for label in VARIANTS)
        lines.append(f"| {scene} | {vals} |")
    zd, zdc, zc = mean("z+D", 2), mean("z+D+C", 2), mean("z+C", 2)
    low = mean("z+D+C 20 %", 2)
    targets = [
        (f"z+D >= 0.40 SSIM: {zd:.3f}", zd >= 0.40),
        (f"z+D >= z+C: {zd:.3f} vs {zc:.3f}", zd >= zc),
        (f"z+D within 0.02 of z+D+C: {zd:.3f} vs {zdc:.3f}", zdc - zd <= 0.02),
        (f"z+D+C at 20 % within 0.04 of 100 %: {low:.3f} vs {zdc:.3f}", zdc - low <= 0.04),
    ]
    paper = [c for label in ("z+D+C", "z+D") for rows in per_scene.values() for c in rows[label]]
    subset = [beaten(c)[0] for c in paper]
    flat = [beaten(c)[1] for c in paper]
    share = 1 - float(np.mean(subset))
    strict = 1 - float(np.mean([beaten(c, inferred=True)[0] for c in paper]))
    targets.append(
        (f"the best attack reading all of a variant's attributes beats every attack reading "
         f"fewer of them (z+D, z+C, z) on >= 90 % of paper-setting cameras: {share:.0%} "
         f"({len(paper)} camera-variants; counting inferred geometry as an attribute too, "
         f"so that the plain cascade z+D+C is a subset of the one with patches: {strict:.0%})",
         share >= 0.9)
    )  # fmt: skip
    lines += ["", "## Targets (issue 23)", ""]
    lines += [f"- **{'PASS' if ok else 'MISS'}** {text}" for text, ok in targets]
    lines.append(
        f"- a flat grey or mean colour beat every attack on {sum(flat)} of {len(paper)} "
        "paper-setting camera-variants"
    )
    doc = {"scenes": per_scene, "targets": [{"text": t, "pass": ok} for t, ok in targets]}
    return "\n".join(lines) + "\n", doc


def main() -> None:
    """Run every scene, write the report."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=REPO / "cache")
    ap.add_argument("--scenes", default="kitchen,strecha_herzjesu,statue")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--max-cameras", type=int, default=12)
    ap.add_argument("--frame", default="centre", choices=["centre", "full"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = ap.parse_args()
    start, per_scene = time.perf_counter(), {}
    for scene in args.scenes.split(","):
        summary = scene_summary(*kept_project(args.cache, scene), args)
        per_scene[scene] = camera_rows(summary)
        print(scene, "done", flush=True)
    text, doc = report(per_scene, args, time.perf_counter() - start)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "paper_setting.md").write_text(text)
    (args.out / "paper_setting.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(text)


if __name__ == "__main__":
    main()
