"""How much the visibility step matters: VisibSparse and VisibNet against labels and SSIM.

On the same cameras, seeds and crops as `bench/quality.py`, for no visibility step, VisibSparse
with a k×k neighbourhood (k = 3 is what `scan` runs) and the installed VisibNet (each variant):
agreement with the visibility labels (Table 2's rates) — the SfM rule's on the real validation
scenes, and exact ones (ray cast against the true surfaces, `train synth`) on held-out
synthetic scenes (`--exact-scenes`) — and CoarseNet z+D+C's MAE / SSIM after the step at 60 %
and 100 % of the points of the real scenes (Table 3's row, plus the subsample). Writes
OUT/visibility.md and OUT/visibility.json.

    python bench/visibility.py [--cache cache/] [--models models/] [--scenes a,b] [--size 256]
        [--max-images 4] [--kernels 3,5,7,11] [--exact-scenes synth_014,...] [--threads 0]
        [--out bench/results]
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

from sfmaudit.attack import CascadeAttack  # noqa: E402
from sfmaudit.errors import InputError  # noqa: E402
from sfmaudit.render import FeatureMap  # noqa: E402
from sfmaudit.train.samples import SampleSpec, visibility_labels  # noqa: E402
from sfmaudit.visibility import visib_sparse  # noqa: E402

FULL = ("z", "D", "C")
FRACTIONS = (0.6, 1.0)


@dataclass
@dataclass
class KernelAttack(CascadeAttack):
    """`scan`'s attack with VisibSparse at another neighbourhood (0: no visibility step)."""

    kernel: int = 3

    def visible(self, fm: FeatureMap, timings: dict[str, float]) -> np.ndarray:
        """VisibSparse at `kernel`, or (0) every point, as `scan --visibility none`."""
        return visib_sparse(fm, kernel=self.kernel) if self.kernel else super().visible(fm, timings)


def _labelled(cases, size: int) -> list:
    """(feature map, labels) of every camera of `cases` at 100 % of the points."""
    spec = SampleSpec(size=size)
    return [
        (fm, visibility_labels(c.scene, v.image_id, fm, spec))
        for c in cases
        for v in c.views
        for fm in [render(c.maps[1.0], v.camera, v.cam_from_world, v.crop(size))]
    ]


def _rates(attack: CascadeAttack, labelled: list) -> dict:
    """Table 2's rates of one visibility step on labelled feature maps."""
    counts = np.zeros(len(COUNT_KEYS), np.int64)
    for fm, labels in labelled:
        counts += label_counts(labels, attack.visible(attack.restrict(fm), {}))
    return visib_rates(counts)


def measure(
    cache_dir: Path, models_dir: Path, scenes, *, size, max_images, kernels, threads, exact=()
):
    """One row per kernel (0 first: no visibility step), then VisibNet's, JSON-ready."""
    manifest = load_manifest(models_dir)
    chosen = list(scenes or default_scenes(manifest))
    if not chosen:
        raise InputError(models_dir / "manifest.json", "no validation scenes: give --scenes")
    cases = [load_case(cache_dir, name, size, max_images, 0) for name in chosen]
    exact_cases = [load_case(cache_dir, name, size, max_images, 0) for name in exact]
    for case in exact_cases:
        if case.scene.exact is None:
            raise InputError(cache_dir / case.scene.name, "no trusted exact labels (train synth)")
    sessions = SessionCache(threads)
    labelled, labelled_exact = _labelled(cases, size), _labelled(exact_cases, size)
    # One CoarseNet for every row: only the visibility step changes.
    base, note = build_attack(
        "coarse", FULL, "sparse", manifest, sessions, size, models_dir, cases[0].maps[1.0]
    )
    if base is None:
        raise InputError(models_dir / "manifest.json", note)
    steps: list[tuple[str, CascadeAttack]] = []
    for k in (0, *kernels):
        visibility = "sparse" if k else "none"
        name = f"VisibSparse {k}×{k}" if k else "none"
        steps.append((name, KernelAttack(base.attrs, visibility, cascade=base.cascade, kernel=k)))
    for attrs in (("z",), ("z", "C"), ("z", "D"), FULL):
        net, _ = build_attack("coarse", attrs, "net", manifest, sessions, size, models_dir, None)
        if net is not None:
            steps.append((f"VisibNet {'+'.join(attrs)}", net))
    rows = []
    for name, attack in steps:
        row = {"step": name, "labels": _rates(attack, labelled)}
        if labelled_exact:
            row["exact"] = _rates(attack, labelled_exact)
        if attack.attrs == FULL:  # Table 3: what the step does to the z+D+C reconstruction
            for f in FRACTIONS:
                res = score_cases(cases, attack, f, size)
                q = quality_row("coarse", FULL, f, attack.visibility, attack, None, res)
                row[f"keep_{f:g}"] = {key: q[key] for key in ("cameras", "mae", "ssim", "psnr")}
        rows.append(row)
    settings = {
        "scenes": chosen,
        "exact_scenes": list(exact),
        "size": size,
        "max_images": max_images,
        "models": str(models_dir),
    }
    return {"settings": settings, "rows": rows}


def markdown(doc: dict) -> str:
    """Table 2 (both label sets) and Table 3."""
    s = doc["settings"]
    rates = ("accuracy", "balanced_accuracy", "occluded_precision", "occluded_recall")
    head2 = ["visibility", "labels", "labelled", "occluded", "accuracy", "balanced acc."]
    head2 += ["occluded precision", "occluded recall", "visible recall"]
    body2 = []
    for r in doc["rows"]:
        for key, what in (("labels", "SfM rule (real)"), ("exact", "exact (synthetic)")):
            lab = r.get(key)
            if lab is None:
                continue
            cells = [r["step"], what, f"{lab['labelled']:,}", f"{lab['occluded']:,}"]
            cells += [num(lab[k]) for k in rates] + [num(lab["visible_recall"])]
            body2.append(cells)
    head3 = ["visibility"] + [f"{m} {f:g}" for f in FRACTIONS for m in ("MAE", "SSIM")]
    body3 = []
    for r in doc["rows"]:
        if "keep_1" in r:
            cells = [r["step"]]
            for f in FRACTIONS:
                cells += [num(r[f"keep_{f:g}"]["mae"]), num(r[f"keep_{f:g}"]["ssim"])]
            body3.append(cells)
    cameras = next((r["keep_1"]["cameras"] for r in doc["rows"] if "keep_1" in r), 0)
    exact = ", ".join(s.get("exact_scenes") or []) or "none"
    return (
        "\n".join(
            [
                "# Visibility step: VisibSparse and VisibNet",
                "",
                f"Real scenes {', '.join(s['scenes'])} ({cameras} cameras at {s['size']}², SfM "
                f"rule labels); held-out synthetic scenes {exact} (exact labels, ray cast "
                f"against the true surfaces); models `{s['models']}`. Occluded is the positive "
                "class.",
                "",
                "## Table 2: visibility against the labels (100 % of the points)",
                "",
                *table(head2, body2),
                "",
                "## Table 3: CoarseNet z+D+C after the step, real scenes",
                "",
                *table(head3, body3),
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
    p.add_argument("--exact-scenes", help="held-out synthetic scenes with exact labels")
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
            exact=tuple(split_scenes(a.exact_scenes) or ()),
        )

    return run_bench("visibility", sweep, a.out, markdown)


if __name__ == "__main__":
    sys.exit(main())
