"""`train patchdata`: what the patch-reading RefineNet sees at each registered camera of a scene.

The net's inputs come from the scan's own attacks, so training sees exactly what scanning
feeds it: for the paper setting (`--strip keypoints`, colour kept) the cascade z+D and z+D+C
images and the decoded patches pasted through the geometry head's inferred shapes; for the
release setting the same patches pasted through the database's true shapes. One .npz per
camera, u8 throughout: photo, the two cascade images, and per paste the patch mean and the
coverage w / (w + PRIOR) that `patches.blend` weighs the base with.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..attack import ViewContext
from ..gate import Gate
from ..geometry import InferredPatchAttack, open_geometry
from ..patch_refine import mean_and_cover
from ..patches import Pasted, paste
from ..plan import ScanOptions, build_plan
from ..scan import run_attacks, to_u8, view_photo
from ..sfmmap import load_map
from ..source import open_source
from ..strip import StripSpec, strip

FORMAT = 1
PASTES = ("G", "K")  # inferred shapes (paper setting), true shapes (release setting)


def u8_mean_and_cover(pasted: Pasted) -> tuple[np.ndarray, np.ndarray]:
    """The pasted patches' mean colour and their blend weight against the base, both u8."""
    mean, cover = mean_and_cover(pasted)
    return to_u8(mean), to_u8(cover)


def scene_views(
    project: Path,
    images: Path,
    size: int,
    seed: int = 0,
    models_dir: Path | None = None,
    keep: float = 1.0,
) -> Iterator[dict]:
    """Each scorable registered camera's arrays (see the module doc) and its scan scores;
    `keep` < 1: of the map subsampled to that share of its points (as `--keep` does)."""
    with open_source(str(project), None, images, progress=False) as source:
        sfm = load_map(source, seed)
    found = open_geometry(models_dir, 1)  # one thread per net: run one process per core
    if found is None:
        raise RuntimeError("patchdata needs the geometry head and the decoder in models/")
    _, decoder = found
    options = ScanOptions(
        size=size, seed=seed, virtual=0, models_dir=models_dir, reid=False, frame="full", threads=1
    )
    spec = StripSpec.parse(["keypoints"], keep=keep, seed=seed)
    plan = build_plan(sfm, [spec], options, Gate.parse(()))
    # The release setting of the same points: a subsample ships only their keypoints.
    shapes = strip(sfm, StripSpec.parse([], keep=keep, seed=seed)) if keep < 1 else sfm
    variant = plan.variants[0]
    for view in plan.views:
        photo = view_photo(plan, view)
        if view.image_id is None or photo.target is None:
            continue
        ctx = ViewContext(variant.sfm, view, size, photo.target, variant.colour, {}, ())
        ctx.main = variant.attack
        run_attacks(ctx, [a for a in variant.attacks if _needed(a)], None)
        # The shapes `patches zD+G` pastes (calibrated where a calibration ships).
        found = {k[-1]: v for k, v in ctx._pasted.items() if k[0] == "pasted-inferred"}
        inferred = found.get(True)
        keypoints = shapes.keypoints.read(shapes, view.image_id) if shapes.keypoints else None
        if inferred is None or keypoints is None or "cascade zD" not in ctx.images:
            continue
        crop = ctx.report
        true = paste((crop.out_h, crop.out_w), crop, keypoints, decoder(keypoints.descriptors))
        out = {"photo": to_u8(photo.image), "base_zD": to_u8(ctx.images["cascade zD"])}
        out["base_zDC"] = to_u8(ctx.images["cascade zDC"])
        for tag, pasted in zip(PASTES, (inferred, true), strict=True):
            out[f"mean_{tag}"], out[f"cover_{tag}"] = u8_mean_and_cover(pasted)
        scores = {name: s.ssim for name, s in ctx.scores.items()}
        yield {"name": view.name, "arrays": out, "ssim": scores}


def _needed(attack) -> bool:
    """The attacks whose images the arrays hold: the cascades, `patches zD+G` (the first
    hypothesis: calibrated where a calibration ships) and the flat references the scores
    need; not the nets and merges over them."""
    if isinstance(attack, InferredPatchAttack):
        return not attack.hypothesis
    return attack.kind != "attack" or attack.family in ("cascade", "interpolation")


def write_scene(
    project: Path, images: Path, out: Path, size: int, seed: int = 0, keep: float = 1.0
) -> int:
    """Write every camera's arrays under `out/` (index.json last); the number written. A scene
    whose index.json exists is kept as it is."""
    if (out / "index.json").is_file():
        return len(json.loads((out / "index.json").read_text())["views"])
    out.mkdir(parents=True, exist_ok=True)
    index = []
    for i, view in enumerate(scene_views(project, images, size, seed, keep=keep)):
        np.savez_compressed(out / f"{i:04d}.npz", **view["arrays"])
        index.append({"file": f"{i:04d}.npz", "name": view["name"], "ssim": view["ssim"]})
    meta = {"format": FORMAT, "size": size, "seed": seed, "keep": keep, "views": index}
    (out / "index.json").write_text(json.dumps(meta, indent=1) + "\n")
    return len(index)
