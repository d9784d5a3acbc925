"""How much the visibility step matters: VisibSparse's neighbourhood against labels and SSIM.

On the same cameras, seeds and crops as `bench/quality.py`, for no visibility step and for
VisibSparse with a k×k neighbourhood (k = 3 is what `scan` runs): agreement with the SfM
visibility labels (Table 2's rates) and CoarseNet z+D+C's MAE / SSIM at 60 % and 100 % of the
points (Table 3's row, plus the subsample). Writes OUT/visibility.md and OUT/visibility.json.

    python bench/visibility.py [--cache cache/] [--models models/] [--scenes a,b] [--size 256]
        [--max-images 4] [--kernels 3,5,7,11] [--threads 0] [--out bench/results]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from quality import (  # noqa: E402  (also puts the repo on sys.path)
    COUNT_KEYS,
    REPO,
    SessionCache,
    build_attack,
    default_models_dir,
    default_scenes,
    label_counts,
    load_case,
    load_manifest,
    num,
    quality_row,
    render,
    run_bench,
    score_cases,
    split_scenes,
    table,
    visib_rates,
)

from sfmaudit.attack import Attack  # noqa: E402
from sfmaudit.errors import InputError  # noqa: E402
from sfmaudit.render import FeatureMap  # noqa: E402
from sfmaudit.train.samples import SampleSpec, visibility_labels  # noqa: E402
from sfmaudit.visibility import visib_sparse  # noqa: E402

FULL = ("z", "D", "C")
FRACTIONS = (0.6, 1.0)


@dataclass
class KernelAttack(Attack):
    """`scan`'s attack with VisibSparse at another neighbourhood (0: no visibility step)."""

    kernel: int = 3

    def keep(self, fm: FeatureMap, timings: dict[str, float]) -> np.ndarray:
        """VisibSparse at `kernel`, or (0) every point, as `scan --visibility none`."""
        return visib_sparse(fm, kernel=self.kernel) if self.kernel else super().keep(fm, timings)


def measure(cache_dir: Path, models_dir: Path, scenes, *, size, max_images, kernels, threads):
    """One row per kernel (0 first: no visibility step), JSON-ready."""
    manifest = load_manifest(models_dir)
    chosen = list(scenes or default_scenes(manifest))
    if not chosen:
        raise InputError(models_dir / "manifest.json", "no validation scenes: give --scenes")
    cases = [load_case(cache_dir, name, size, max_images, 0) for name in chosen]
    sessions = SessionCache(threads)
    spec = SampleSpec(size=size)
    labelled = [
        (fm, visibility_labels(c.scene, v.image_id, fm, spec))
        for c in cases
        for v in c.views
        for fm in [render(c.maps[1.0], v.camera, v.cam_from_world, v.crop(size))]
    ]
    # One CoarseNet for every row: only the visibility step changes.
    base, note = build_attack(
        "coarse", FULL, "sparse", manifest, sessions, size, models_dir, cases[0].maps[1.0]
    )
    if base is None:
        raise InputError(models_dir / "manifest.json", note)
    rows = []
    for k in (0, *kernels):
        visibility = "sparse" if k else "none"
        attack = KernelAttack(base.attrs, visibility, cascade=base.cascade, kernel=k)
        counts = np.zeros(len(COUNT_KEYS), np.int64)
        for fm, labels in labelled:
            counts += label_counts(labels, attack.keep(fm, {}))
        row = {"kernel": k, "labels": visib_rates(counts)}
        for f in FRACTIONS:
            res = score_cases(cases, attack, f, size)
            q = quality_row("coarse", FULL, f, attack.visibility, attack, None, res)
            row[f"keep_{f:g}"] = {key: q[key] for key in ("cameras", "mae", "ssim", "psnr")}
        rows.append(row)
    settings = {"scenes": chosen, "size": size, "max_images": max_images, "models": str(models_dir)}
    return {"settings": settings, "rows": rows}


def markdown(doc: dict) -> str:
    """The sweep as one table."""
    s = doc["settings"]
    head = ["visibility", "balanced acc.", "occluded recall", "visible recall"]
    head += [f"{m} {f:g}" for f in FRACTIONS for m in ("MAE", "SSIM")]
    body = []
    for r in doc["rows"]:
        name = f"VisibSparse {r['kernel']}×{r['kernel']}" if r["kernel"] else "none"
        lab = r["labels"]
        cells = [name, num(lab["balanced_accuracy"]), num(lab["occluded_recall"])]
        cells.append(num(lab["visible_recall"]))
        for f in FRACTIONS:
            cells += [num(r[f"keep_{f:g}"]["mae"]), num(r[f"keep_{f:g}"]["ssim"])]
        body.append(cells)
    cameras = doc["rows"][0]["keep_1"]["cameras"] if doc["rows"] else 0
    return (
        "\n".join(
            [
                "# Visibility step: VisibSparse's neighbourhood",
                "",
                f"Scenes {', '.join(s['scenes'])}; {cameras} cameras at {s['size']}²; models "
                f"`{s['models']}`. Label rates on the SfM-labelled points at 100 % (occluded "
                "is the positive class); MAE / SSIM of CoarseNet z+D+C after the step, at 60 % "
                "and 100 % of the points.",
                "",
                *table(head, body),
            ]
        )
        + "\n"
    )


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; exit 2 on bad input."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", type=Path, default=Path("cache"))
    p.add_argument("--models", type=Path, default=None)
    p.add_argument("--scenes", help="comma-separated (default: the manifest's validation scenes)")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--max-images", type=int, default=4)
    p.add_argument("--kernels", default="3,5,7,11")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    a = p.parse_args(argv)

    def sweep() -> dict:
        kernels = [int(k) for k in a.kernels.split(",")]
        if any(k < 1 or k % 2 == 0 for k in kernels):
            raise ValueError(f"--kernels {a.kernels}: odd sizes ≥ 1")
        return measure(
            a.cache,
            a.models or default_models_dir(),
            split_scenes(a.scenes),
            size=a.size,
            max_images=a.max_images,
            kernels=kernels,
            threads=a.threads,
        )

    return run_bench("visibility", sweep, a.out, markdown)


if __name__ == "__main__":
    sys.exit(main())
