"""What more training data buys: CoarseNet trained on nested subsets of the scenes, one bench.

Each `--models NAME=DIR` is an exported model set (`sfmaudit train export`) whose CoarseNet was
trained with the same recipe on a different set of training scenes. On the same cameras, seeds
and crops as `bench/quality.py` (its "CoarseNet alone" rows), every set is scored for z, z+C,
z+D, z+D+C at 20 %, 60 % and 100 % of the points. The z+D+C SSIM at 100 % is then fitted
against log10(training photos); the fit says how many photos the 0.45 target would take if the
trend held, which is an extrapolation, not a promise. Writes OUT/data_scaling.{md,json}.

    python bench/data_scaling.py --cache cache/ --models a=DIR --models b=DIR [...]
        [--scenes a,b] [--size 256] [--max-images 4] [--threads 0] [--out bench/results]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from quality import (  # noqa: E402  (also puts the repo on sys.path)
    FRACTIONS,
    REPO,
    SSIM_TARGET,
    VARIANTS,
    Bench,
    default_scenes,
    load_case,
    num,
    plus,
    run_bench,
    split_scenes,
    table,
)

from sfmaudit.cascade import variant_key  # noqa: E402
from sfmaudit.errors import InputError  # noqa: E402
from sfmaudit.models import Manifest, SessionCache, load_manifest  # noqa: E402
from sfmaudit.train.scene import load_scene  # noqa: E402

FULL = VARIANTS[-1]
# Training settings that must match across the sets for the comparison to mean anything.
RECIPE_KEYS = ("size", "steps", "width", "batch", "shared", "fill", "embed", "seed")


def coarse_meta(manifest: Manifest | None, models_dir: Path) -> dict:
    """The z+D+C CoarseNet's manifest metadata (training settings, the trainer's validation)."""
    entry = manifest.find("coarse", variant_key(FULL)) if manifest else None
    if entry is None:
        raise InputError(models_dir / "manifest.json", "no CoarseNet for z+D+C")
    return entry.meta


def photo_counts(cache_dir: Path, scenes: list[str]) -> dict[str, int]:
    """Registered images with a photo, per training scene of the cache."""
    return {name: len(load_scene(cache_dir / name).photo_ids) for name in scenes}


def recipe_differences(trainings: list[dict]) -> list[str]:
    """Recipe keys whose values differ between the sets."""
    return [k for k in RECIPE_KEYS if len({json.dumps(t.get(k)) for t in trainings}) > 1]


def log_fit(photos: list[int], ssim: list[float]) -> dict | None:
    """Least-squares SSIM = a + b·log10(photos), and the photos at which it reaches the target."""
    if len(set(photos)) < 2:
        return None
    b, a = (float(v) for v in np.polyfit(np.log10(photos), ssim, 1))
    rises = b > 1e-6  # a flat or falling trend never reaches the target
    decades = (SSIM_TARGET - a) / b if rises else None
    return {
        "intercept": round(a, 4),
        "slope_per_decade": round(b, 4),
        "log10_photos_for_target": None if decades is None else round(decades, 2),
    }


def paired(rows: list[dict], base: list[dict]) -> dict:
    """Mean per-camera SSIM difference of `rows` over `base`, its standard error and wins."""
    ref = {(c["scene"], c["camera"]): c["ssim"] for c in base}
    d = np.array([c["ssim"] - ref[(c["scene"], c["camera"])] for c in rows])
    se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else None
    return {
        "mean": round(float(d.mean()), 4),
        "se": None if se is None else round(se, 4),
        "better": int((d > 0).sum()),
        "cameras": len(d),
    }


def measure(cache_dir: Path, sets: list[tuple[str, Path]], scenes, *, size, max_images, threads):
    """One entry per model set (fewest photos first), plus the fit; JSON-ready."""
    manifests = [load_manifest(d) for _, d in sets]
    metas = [coarse_meta(m, d) for m, (_, d) in zip(manifests, sets, strict=True)]
    trainings = [m.get("training") or {} for m in metas]
    chosen = list(scenes or default_scenes(manifests[0]))
    if not chosen:
        raise InputError(sets[0][1] / "manifest.json", "no validation scenes: give --scenes")
    overlap = sorted({s for t in trainings for s in t.get("scenes") or []} & set(chosen))
    if overlap:
        raise InputError(sets[0][1], f"validation scenes also trained on: {', '.join(overlap)}")
    cases = [load_case(cache_dir, name, size, max_images, 0) for name in chosen]
    sessions = SessionCache(threads)
    entries = []
    for (name, models_dir), manifest, meta, training in zip(
        sets, manifests, metas, trainings, strict=True
    ):
        counts = photo_counts(cache_dir, training.get("scenes") or [])
        bench = Bench(cases, manifest, sessions, size, models_dir)
        rows = {
            f"{variant_key(a)}@{f:g}": bench.row("coarse", a, f)
            for a in VARIANTS
            for f in FRACTIONS
        }
        entries.append(
            {
                "name": name,
                "models": str(models_dir),
                "scenes": sorted(counts),
                "photos": sum(counts.values()),
                "training": {k: training.get(k) for k in RECIPE_KEYS},
                "trainer_validation": meta.get("validation"),
                "rows": {
                    k: {key: r[key] for key in ("cameras", "mae", "ssim", "per_camera")}
                    for k, r in rows.items()
                },
            }
        )
    entries.sort(key=lambda e: e["photos"])
    top = f"{variant_key(FULL)}@1"
    largest = entries[-1]["rows"][top]["per_camera"]
    for e in entries:
        e["vs_largest"] = paired(e["rows"][top]["per_camera"], largest)
    fit = log_fit([e["photos"] for e in entries], [e["rows"][top]["ssim"] for e in entries])
    settings = {"scenes": chosen, "size": size, "max_images": max_images, "crop": "as scan"}
    return {
        "settings": settings,
        "recipe_differs": recipe_differences(trainings),
        "sets": entries,
        "fit": fit,
        "target": SSIM_TARGET,
    }


def _power(decades: float) -> str:
    """10**decades as a readable count (an exponent once it is too long to write out)."""
    return f"{10**decades:,.0f}" if decades < 9 else f"10^{decades:.1f}"


def _fit_lines(doc: dict) -> list[str]:
    """What the log-linear fit says, in words."""
    fit = doc["fit"]
    if fit is None:
        return ["Too few distinct photo counts to fit a trend."]
    line = (
        f"Fit of z+D+C SSIM at 100 % against training photos: {fit['intercept']:.3f} + "
        f"{fit['slope_per_decade']:.3f} per tenfold more photos."
    )
    decades = fit["log10_photos_for_target"]
    if decades is None:
        return [line + f" SSIM does not rise with data here: no amount reaches {doc['target']}."]
    most = doc["sets"][-1]["photos"]
    return [
        line + f" If that held, SSIM {doc['target']} would take about {_power(decades)} photos "
        f"({_power(decades - math.log10(most))}× the {most} of the largest set). "
        "This extrapolates far beyond the measured sets; read it as an order of magnitude."
    ]


def markdown(doc: dict) -> str:
    """The sets as two tables and the fit."""
    s = doc["settings"]
    cameras = doc["sets"][0]["rows"][f"{variant_key(FULL)}@1"]["cameras"] if doc["sets"] else 0
    head = ["set", "scenes", "photos"] + [f"SSIM {plus(variant_key(a))}" for a in VARIANTS]
    head += ["MAE z+D+C", "Δ SSIM vs largest (± s.e.)", "cameras better", "trainer's SSIM"]
    body = []
    for e in doc["sets"]:
        r = e["rows"]
        d = e["vs_largest"]
        body.append(
            [e["name"], str(len(e["scenes"])), str(e["photos"])]
            + [num(r[f"{variant_key(a)}@1"]["ssim"]) for a in VARIANTS]
            + [
                num(r[f"{variant_key(FULL)}@1"]["mae"]),
                f"{d['mean']:+.3f} ± {num(d['se'])}",
                f"{d['better']} of {d['cameras']}",
                num((e["trainer_validation"] or {}).get("ssim")),
            ]
        )
    dens_head = ["set"] + [f"SSIM z+D+C {f:.0%}" for f in FRACTIONS]
    dens = [
        [e["name"]] + [num(e["rows"][f"{variant_key(FULL)}@{f:g}"]["ssim"]) for f in FRACTIONS]
        for e in doc["sets"]
    ]
    warn = (
        [f"**Recipes differ** in {', '.join(doc['recipe_differs'])}: not a data-only comparison."]
        if doc["recipe_differs"]
        else [
            "Every set has the same recipe (size, steps, width, batch, seed); only the scenes "
            "differ."
        ]
    )
    lines = [
        "# Training data against reconstruction quality",
        "",
        f"CoarseNet alone (no visibility step, as `bench/quality.py`'s Table 4 rows) on "
        f"{', '.join(s['scenes'])}: {cameras} cameras at {s['size']}², the same cameras, seeds "
        "and crops for every set. Scores are means over the cameras at 100 % of the points; "
        "Δ is the per-camera paired SSIM difference from the largest set. The trainer's SSIM "
        "is z+D+C on its own validation crops at the exported step (from the manifest). One "
        "training seed per set: seed-to-seed spread is not measured.",
        "",
        *warn,
        "",
        *table(head, body),
        "",
        *table(dens_head, dens),
        "",
        *_fit_lines(doc),
        "",
        "Sets: " + "; ".join(f"{e['name']}: {', '.join(e['scenes'])}" for e in doc["sets"]) + ".",
    ]
    return "\n".join(lines) + "\n"


def parse_set(text: str) -> tuple[str, Path]:
    """NAME=DIR."""
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise ValueError(f"--models {text}: expected NAME=DIR")
    return name, Path(path)


def main(argv: list[str] | None = None) -> int:
    """Run the comparison; exit 2 on bad input."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", type=Path, default=Path("cache"))
    p.add_argument("--models", action="append", default=[], help="NAME=DIR, one per set")
    p.add_argument("--scenes", help="comma-separated (default: the first set's validation scenes)")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--max-images", type=int, default=4)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    a = p.parse_args(argv)

    def compare() -> dict:
        sets = [parse_set(t) for t in a.models]
        if len(sets) < 2:
            raise ValueError("give at least two --models NAME=DIR sets")
        return measure(
            a.cache,
            sets,
            split_scenes(a.scenes),
            size=a.size,
            max_images=a.max_images,
            threads=a.threads,
        )

    return run_bench("data_scaling", compare, a.out, markdown)


if __name__ == "__main__":
    sys.exit(main())
