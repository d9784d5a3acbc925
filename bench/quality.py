"""Reconstruction quality on held-out scenes: Pittaluga et al.'s Tables 2, 3 and 4, our numbers.

On up to --max-images registered images of each validation scene (spread over the scene as
`scan --max-cameras` spreads them), the attack runs exactly as `sfmaudit scan` runs it
(`attack.make_attack`, `scan.scan_view`: same rendering, centre crop, visibility step, cascade and
scores), with the same cameras, seeds and crops in every row:

* Table 4: MAE / SSIM for inputs z, z+C, z+D, z+D+C at 20, 60 and 100 % of the points (strip's
  seeded subsample), for the interpolation baseline, CoarseNet alone and the full cascade;
* Table 2: VisibNet's accuracy on the points the SfM rule labels (train/samples.py), beside
  VisibSparse on the same points;
* Table 3: CoarseNet z+D+C at 100 % without visibility, with VisibSparse, with VisibNet;
* the paper's MegaDepth numbers beside ours, and a PASS/MISS line per target;
* with --runs, validation scores against training steps from the runs' train.log files.

Writes OUT/quality.md and OUT/quality.json (the same inputs give the same bytes, but for the
JSON's `wall_s`), prints the markdown and the wall time. Needs no torch.

    python bench/quality.py [--cache cache/] [--models models/] [--scenes a,b] [--size 256]
        [--max-images 8] [--seed 0] [--threads 0] [--runs runs/] [--out bench/results]
        [--coarse-visibility none|sparse|net]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

# As the CLI does (sfmaudit/__init__.py), before numpy loads OpenBLAS: see the note there.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit.attack import VISIB_THRESHOLD, make_attack  # noqa: E402
from sfmaudit.attack import CascadeAttack as Attack  # noqa: E402
from sfmaudit.cascade import variant_key  # noqa: E402
from sfmaudit.errors import InputError  # noqa: E402
from sfmaudit.gate import aggregate, finite  # noqa: E402
from sfmaudit.keypoints import ArrayKeypoints  # noqa: E402
from sfmaudit.models import Manifest, SessionCache, default_models_dir, load_manifest  # noqa: E402
from sfmaudit.patches import PatchAttack, PatchDecoder, load_decoder_entry  # noqa: E402
from sfmaudit.render import render  # noqa: E402
from sfmaudit.scan import CameraResult, load_view_photo, scan_view  # noqa: E402
from sfmaudit.sfmmap import SfmMap, choose_track_elements  # noqa: E402
from sfmaudit.strip import StripSpec, strip  # noqa: E402
from sfmaudit.train.keypoints import find_keypoint_set, load_keypoint_set  # noqa: E402
from sfmaudit.train.samples import OCCLUDED, VISIBLE, SampleSpec, visibility_labels  # noqa: E402
from sfmaudit.train.scene import TrainScene, load_scene  # noqa: E402
from sfmaudit.viewpoints import View, plan_views  # noqa: E402

FORMAT = 1
FRACTIONS = (0.2, 0.6, 1.0)
VARIANTS = (("z",), ("z", "C"), ("z", "D"), ("z", "D", "C"))  # the paper's Table 4 inputs
METHODS = ("interpolation", "coarse", "cascade")
VISIBILITIES = ("none", "sparse", "net")
SSIM_TARGET = 0.45
# Pittaluga et al. 2019, Table 4 (MegaDepth, 100 % of the points): variant -> (MAE, SSIM).
PAPER = {"z": (0.253, 0.250), "zC": (0.202, 0.403), "zD": (0.221, 0.438), "zDC": (0.195, 0.448)}
PAPER_SOURCE = (
    "Pittaluga et al., Revealing Scenes by Inverting Structure from Motion Reconstructions, "
    "CVPR 2019, Table 4 (MegaDepth, 100 % of the points)"
)
# SSIM must rise along each pair (and MAE fall): z < z+C, z < z+D, z+C < z+D+C, z+D < z+D+C.
ORDER = (("z", "zC"), ("z", "zD"), ("zC", "zDC"), ("zD", "zDC"))
THUMB = 16  # scan_view always makes thumbnails; the bench never shows them
CURVE_ROWS = 25  # validation rows shown per run (the last always among them)
METHOD_LABEL = {
    "interpolation": "interpolation",
    "coarse": "CoarseNet alone",
    "cascade": "cascade",
}
VISIBILITY_LABEL = {"none": "no visibility step", "sparse": "VisibSparse", "net": "VisibNet"}


def plus(variant: str) -> str:
    """'zDC' -> 'z+D+C'."""
    return "+".join(variant)


def rnd(value: float | None) -> float | None:
    """A finite value rounded for stable JSON (None for NaN/inf/absent)."""
    value = finite(value)
    return None if value is None else round(value, 6)


# ---------------------------------------------------------------- scenes and cameras


@dataclass(frozen=True)
class Case:
    """One scene's share of the bench: its map, the subsamples, the cameras and their photos."""

    scene: TrainScene
    maps: dict[float, SfmMap]  # fraction of points kept -> map
    views: list[View]
    photos: list[np.ndarray]
    skipped: list[str]  # cameras left out, and why


def attack_map(scene: TrainScene, seed: int) -> SfmMap:
    """The scene as `load_map` reads a COLMAP model: one seeded track descriptor per point."""
    chosen = choose_track_elements(scene.sfm.track_offsets, seed)
    return replace(scene.sfm, descriptors=scene.track_descriptors[chosen])


def scene_keypoints(cache_dir: Path, scene: TrainScene) -> ArrayKeypoints | None:
    """Every keypoint (shape and descriptor) of the scene's photos, as a database would ship."""
    path = find_keypoint_set(cache_dir, scene.name)
    if path is None:
        return None
    by_name = load_keypoint_set(path)
    found = {i: by_name.get(im.name) for i, im in scene.sfm.images.items()}
    return ArrayKeypoints({i: k for i, k in found.items() if k is not None})


def load_case(cache_dir: Path, name: str, size: int, max_images: int, seed: int) -> Case:
    """Scene `name` from the build cache, with up to `max_images` cameras that have photos."""
    scene = load_scene(cache_dir / name)
    sfm = replace(attack_map(scene, seed), keypoints=scene_keypoints(cache_dir, scene))
    # Spread over the images that can be scored, exactly as `scan --max-cameras` spreads.
    with_photo = {i: im for i, im in sfm.images.items() if sfm.photo_path(im)}
    planned, _ = plan_views(replace(sfm, images=with_photo), max_images, 0, seed, size)
    views, photos, skipped = [], [], []
    for view in planned:
        photo, note, _ = load_view_photo(view, size)
        if photo is None:
            skipped.append(f"{name}/{view.name}: {note}")
            continue
        views.append(view)
        photos.append(photo)
    maps = {f: sfm if f == 1 else strip(sfm, StripSpec(keep=f, seed=seed)) for f in FRACTIONS}
    return Case(scene, maps, views, photos, skipped)


def default_scenes(manifest: Manifest | None) -> list[str]:
    """CoarseNet's and RefineNet's validation scenes from the manifest, in first-seen order.

    VisibNet's (synthetic scenes with exact labels) are benched by bench/visibility.py.
    """
    names: list[str] = []
    for entry in manifest.entries if manifest else ():
        if entry.net == "visib":
            continue
        for name in (entry.meta.get("training") or {}).get("validation_scenes") or []:
            if name not in names:
                names.append(name)
    return names


def training_scenes(manifest: Manifest | None) -> set[str]:
    """Every scene any installed net was trained on."""
    return {
        name
        for entry in (manifest.entries if manifest else ())
        for name in (entry.meta.get("training") or {}).get("scenes") or []
    }


def installed(manifest: Manifest | None) -> dict[str, list[str]]:
    """net -> variants installed."""
    nets: dict[str, list[str]] = {"visib": [], "coarse": [], "refine": []}
    for entry in manifest.entries if manifest else ():
        nets[entry.net].append(entry.variant)
    order = [variant_key(a) for a in VARIANTS]
    return {net: sorted(v, key=order.index) for net, v in nets.items()}


# ---------------------------------------------------------------- attacks


def build_attack(
    method: str,
    attrs: tuple[str, ...],
    visibility: str | None,
    manifest: Manifest | None,
    sessions: SessionCache,
    size: int,
    models_dir: Path,
    sfm: SfmMap,
) -> tuple[Attack | None, str | None]:
    """The attack `scan` would make for this row, or None and why it cannot be measured.

    interpolation: no model (scan's fallback, VisibSparse); coarse: CoarseNet only, with
    `visibility` (default none); cascade: scan's defaults (VisibNet when installed, else
    VisibSparse, then CoarseNet and RefineNet when installed).
    """
    key = variant_key(attrs)
    if method != "interpolation":
        if manifest is None:
            return None, "no models installed"
        if manifest.find("coarse", key) is None:
            return None, f"no CoarseNet for {plus(key)}"
        if visibility == "net" and manifest.find("visib", key) is None:
            return None, f"no VisibNet for {plus(key)}"
    if method == "coarse" and visibility is None:
        visibility = "none"
    attack = make_attack(
        sfm,
        None if method == "interpolation" else manifest,
        sessions,
        attrs=attrs,
        visibility=visibility,
        threshold=VISIB_THRESHOLD,
        refine=method == "cascade",
        size=size,
        models_dir=models_dir,
    )
    return attack, None


def nets_used(attack: Attack | None) -> list[str]:
    """Nets an attack runs, in cascade order."""
    if attack is None or attack.cascade is None:
        return []
    return [e.net for e in attack.cascade.entries]


def score_cases(cases: list[Case], attack: Attack, fraction: float, size: int):
    """scan_view on every camera of every case, at `fraction` of the points."""
    results: list[tuple[str, CameraResult]] = []
    for case in cases:
        sfm = case.maps[fraction]
        for view, photo in zip(case.views, case.photos, strict=True):
            result = scan_view(sfm, view, attack, size, photo, None, thumb=THUMB, floor=False)
            results.append((case.scene.name, result))
    return results


def quality_row(
    method: str,
    attrs: tuple[str, ...],
    fraction: float,
    visibility: str | None,
    attack: Attack | None,
    note: str | None,
    results: list[tuple[str, CameraResult]],
) -> dict:
    """One row of Table 3 or 4: mean scores over the cameras, and each camera's."""
    agg = aggregate([(r.view.name, r.metrics()) for _, r in results]) if results else None
    mean = agg.values.get("mean", {}) if agg else {}
    return {
        "method": method,
        "variant": variant_key(attrs),
        "keep": fraction,
        "measured": attack is not None and bool(results),
        "note": note,
        "attack": attack.family if attack else None,
        "visibility": attack.visibility if attack else visibility,
        "nets": nets_used(attack),
        "cameras": len(results),
        "mae": rnd(mean.get("mae")),
        "ssim": rnd(mean.get("ssim")),
        "psnr": rnd(mean.get("psnr")),
        "median_ssim": rnd(agg.value("median", "ssim")) if agg else None,
        "per_camera": [
            {
                "scene": scene,
                "camera": r.view.name,
                "points": r.points,
                "kept": r.kept,
                **{k: rnd(v) for k, v in r.scores.to_dict().items()},
            }
            for scene, r in results
            if r.scores is not None
        ],
    }


class Bench:
    """Rows measured once each (Table 3 shares a row with Table 4's CoarseNet rows)."""

    def __init__(
        self,
        cases: list[Case],
        manifest: Manifest | None,
        sessions: SessionCache,
        size: int,
        models_dir: Path,
        coarse_visibility: str = "none",
    ):
        self.cases, self.manifest, self.sessions = cases, manifest, sessions
        self.size, self.models_dir = size, models_dir
        self.coarse_visibility = coarse_visibility  # Table 4's "CoarseNet alone"
        self._rows: dict[tuple, dict] = {}

    def row(
        self, method: str, attrs: tuple[str, ...], fraction: float, visibility: str | None = None
    ) -> dict:
        """The row for (method, inputs, fraction, visibility), measured on first use."""
        if method == "coarse" and visibility is None:
            visibility = self.coarse_visibility
        key = (method, attrs, fraction, visibility)
        if key not in self._rows:
            sfm = self.cases[0].maps[fraction] if self.cases else None
            attack, note = build_attack(
                method,
                attrs,
                visibility,
                self.manifest,
                self.sessions,
                self.size,
                self.models_dir,
                sfm,
            )
            results = score_cases(self.cases, attack, fraction, self.size) if attack else []
            self._rows[key] = quality_row(
                method, attrs, fraction, visibility, attack, note, results
            )
        return self._rows[key]

    def table4(self) -> list[dict]:
        """Every method x input x fraction."""
        return [self.row(m, a, f) for m in METHODS for a in VARIANTS for f in FRACTIONS]

    def release(self) -> list[dict]:
        """z+D and z+D+C in both settings: the paper's cascade, the release's patches, the
        stronger of the two per camera (what the audit reports), and `--strip keypoints`."""
        entry = load_decoder_entry(self.models_dir)
        decoder = PatchDecoder(entry, max(1, self.sessions.threads)) if entry else None
        rows = []
        for attrs in (("z", "D"), ("z", "D", "C")):
            attack, note = build_attack(
                "cascade",
                attrs,
                None,
                self.manifest,
                self.sessions,
                self.size,
                self.models_dir,
                self.cases[0].maps[1.0] if self.cases else None,
            )
            if decoder is None:
                note = note or f"no descriptor decoder in {self.models_dir}"
            per: dict[str, list[tuple[str, CameraResult]]] = {
                "paper": [],
                "release": [],
                "stronger": [],
                "strip keypoints": [],
            }
            if attack is not None and decoder is not None:
                patch = PatchAttack(attrs, decoder, attack.name)
                for case in self.cases:
                    sfm = case.maps[1.0]
                    if sfm.keypoints is None:
                        note = f"no keypoint set for {case.scene.name} (train keypoints)"
                        continue
                    for view, photo in zip(case.views, case.photos, strict=True):
                        r = scan_view(
                            sfm,
                            view,
                            attack,
                            self.size,
                            photo,
                            None,
                            thumb=THUMB,
                            floor=False,
                            patches=(patch,),
                        )
                        by = {c.name: c.scores for c in r.candidates}
                        name = case.scene.name
                        if patch.name not in by:
                            continue
                        per["paper"].append((name, replace(r, scores=by[attack.name])))
                        per["release"].append((name, replace(r, scores=by[patch.name])))
                        per["stronger"].append((name, r))
                        per["strip keypoints"].append((name, replace(r, scores=by[attack.name])))
            for setting, results in per.items():
                row = quality_row(setting, attrs, 1.0, None, attack, note, results)
                row["setting"] = setting
                rows.append(row)
        return rows

    def table3(self) -> list[dict]:
        """CoarseNet z+D+C on all points, for each visibility step."""
        return [self.row("coarse", VARIANTS[-1], 1.0, v) for v in VISIBILITIES]

    def table2(self) -> list[dict]:
        """VisibNet (each installed input) and VisibSparse against the SfM labels."""
        masks: dict[str, Callable] = {"sparse": Attack(("z",), "sparse").visible}
        rows: dict[str, dict] = {"sparse": visib_row("VisibSparse", None)}
        for attrs in VARIANTS:
            key = variant_key(attrs)
            attack, note = build_attack(
                "coarse",
                attrs,
                "net",
                self.manifest,
                self.sessions,
                self.size,
                self.models_dir,
                self.cases[0].maps[1.0] if self.cases else None,
            )
            rows[key] = visib_row("VisibNet", key, note)
            if attack is not None:
                masks[key] = lambda fm, t, a=attack: a.visible(a.restrict(fm), t)
        counts = {k: np.zeros(len(COUNT_KEYS), np.int64) for k in masks}
        spec = SampleSpec(size=self.size)
        for case in self.cases:
            sfm = case.maps[1.0]
            for view in case.views:
                fm = render(sfm, view.camera, view.cam_from_world, view.crop(self.size))
                labels = visibility_labels(case.scene, view.image_id, fm, spec)
                for k, mask in masks.items():
                    counts[k] += label_counts(labels, mask(fm, {}))
        for k, c in counts.items():
            rows[k] |= visib_rates(c) | {"measured": True, "cameras": self.cameras}
        return list(rows.values())

    @property
    def cameras(self) -> int:
        """Cameras in the bench."""
        return sum(len(c.views) for c in self.cases)


# ---------------------------------------------------------------- visibility (Table 2)

COUNT_KEYS = ("labelled", "visible", "occluded", "correct", "kept_visible", "dropped", "hit")


def label_counts(labels: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """How a keep-mask agrees with the labels: counts in the order of COUNT_KEYS."""
    vis, occ = labels == VISIBLE, labels == OCCLUDED
    drop = ~keep
    return np.array(
        [
            (vis | occ).sum(),
            vis.sum(),
            occ.sum(),
            (vis & keep).sum() + (occ & drop).sum(),
            (vis & keep).sum(),
            ((vis | occ) & drop).sum(),
            (occ & drop).sum(),
        ],
        np.int64,
    )


def ratio(a: int, b: int) -> float | None:
    """a / b rounded, None for an empty denominator."""
    return rnd(a / b) if b else None


def visib_row(method: str, variant: str | None, note: str | None = None) -> dict:
    """An unmeasured Table 2 row."""
    keys = ("accuracy", "balanced_accuracy", "visible_recall")
    keys += ("occluded_precision", "occluded_recall")
    return {
        "method": method,
        "variant": variant,
        "measured": False,
        "note": note,
        "cameras": 0,
        **dict.fromkeys(COUNT_KEYS[:3], 0),
        **dict.fromkeys(keys),
    }


def visib_rates(c: np.ndarray) -> dict:
    """Rates of one row's counts; 'occluded' is the positive class."""
    n = dict(zip(COUNT_KEYS, map(int, c), strict=True))
    recall_v = ratio(n["kept_visible"], n["visible"])
    recall_o = ratio(n["hit"], n["occluded"])
    both = None if recall_v is None or recall_o is None else rnd((recall_v + recall_o) / 2)
    return {
        "labelled": n["labelled"],
        "visible": n["visible"],
        "occluded": n["occluded"],
        "accuracy": ratio(n["correct"], n["labelled"]),
        "balanced_accuracy": both,
        "visible_recall": recall_v,
        "occluded_precision": ratio(n["hit"], n["dropped"]),
        "occluded_recall": recall_o,
    }


# ---------------------------------------------------------------- targets


def _find(rows: list[dict], method: str, variant: str, keep: float = 1.0) -> dict | None:
    """The measured Table 4 row, or None."""
    row = next(
        (r for r in rows if (r["method"], r["variant"], r["keep"]) == (method, variant, keep)),
        None,
    )
    return row if row and row["measured"] else None


def _verdict(name: str, ok: bool, detail: str) -> dict:
    """One target line."""
    return {"target": name, "status": "PASS" if ok else "MISS", "detail": detail}


def _cell_name(variant: str, fraction: float) -> str:
    """'z+D+C 20%'."""
    return f"{plus(variant)} {fraction:.0%}"


def beats_interpolation(rows: list[dict]) -> dict:
    """Target 1: lower MAE and higher SSIM than interpolation in every cell, for both nets."""
    cells, parts = [], []
    for method in ("coarse", "cascade"):
        lost, unmeasured, won = [], [], []
        for attrs in VARIANTS:
            v = variant_key(attrs)
            for f in FRACTIONS:
                ours, base = _find(rows, method, v, f), _find(rows, "interpolation", v, f)
                beats = None
                if ours is not None and base is not None:
                    beats = ours["mae"] < base["mae"] and ours["ssim"] > base["ssim"]
                cells.append({"method": method, "variant": v, "keep": f, "beats": beats})
                {None: unmeasured, True: won, False: lost}[beats].append(_cell_name(v, f))
        total = len(VARIANTS) * len(FRACTIONS)
        text = f"{METHOD_LABEL[method]} beats it in {len(won)} of {total} cells"
        # Name the shorter list: the cells it loses, or the few it wins.
        if lost and len(lost) <= len(won):
            text += f" (loses {', '.join(lost)})"
        elif lost and won:
            text += f" (wins only {', '.join(won)})"
        if unmeasured:
            text += f"; {len(unmeasured)} not measured (no model)"
        parts.append(text)
    ok = all(c["beats"] for c in cells)
    detail = "; ".join(parts) + " (beats: lower MAE and higher SSIM)"
    return _verdict("every learned variant beats interpolation", ok, detail) | {"cells": cells}


def targets(rows: list[dict]) -> list[dict]:
    """The paper's claims checked on our rows: PASS or MISS, with the numbers behind it."""
    out = [beats_interpolation(rows)]

    best = _find(rows, "cascade", "zDC")
    if best is None:
        out.append(
            _verdict(f"z+D+C reaches SSIM >= {SSIM_TARGET}", False, "not measured: no model")
        )
    else:
        ok = best["ssim"] >= SSIM_TARGET
        detail = f"cascade z+D+C, 100 %: SSIM {best['ssim']:.3f} (paper {PAPER['zDC'][1]:.3f})"
        scenes = [r for r in by_scene([best]) if r["keep"] == 1.0]
        if len(scenes) > 1:
            detail += "; by scene: " + ", ".join(
                f"{r['scene']} {r['ssim']:.3f} ({r['points']:,.0f} points per camera)"
                for r in scenes
            )
        out.append(_verdict(f"z+D+C reaches SSIM >= {SSIM_TARGET}", ok, detail))

    for metric, better in (("ssim", "higher"), ("mae", "lower")):
        name = f"ordering z < z+C, z+D < z+D+C by {metric.upper()} ({better} is better)"
        cells = {v: _find(rows, "cascade", v) for v in PAPER}
        absent = [plus(v) for v, r in cells.items() if r is None]
        if absent:
            out.append(_verdict(name, False, "not measured: no cascade for " + ", ".join(absent)))
            continue
        sign = 1 if metric == "ssim" else -1
        broken = [
            f"{plus(a)} {cells[a][metric]:.3f} vs {plus(b)} {cells[b][metric]:.3f}"
            for a, b in ORDER
            if not sign * cells[b][metric] > sign * cells[a][metric]
        ]
        values = ", ".join(f"{plus(v)} {cells[v][metric]:.3f}" for v in PAPER)
        detail = f"cascade, 100 %: {values}" + ("; broken: " + "; ".join(broken) if broken else "")
        out.append(_verdict(name, not broken, detail))
    return out + descriptor_targets(rows)


def descriptor_targets(rows: list[dict]) -> list[dict]:
    """Issue 12's paper-setting targets: descriptors leak almost as much as colour."""
    c = {(v, f): _find(rows, "cascade", v, f) for v in PAPER for f in (0.2, 1.0)}
    if any(r is None for r in c.values()):
        return [_verdict("paper setting: z+D targets", False, "not measured: no cascade")]
    s = {k: r["ssim"] for k, r in c.items()}
    zd, zc, zdc, z = s["zD", 1.0], s["zC", 1.0], s["zDC", 1.0], s["z", 1.0]
    drop = s["zDC", 1.0] - s["zDC", 0.2]
    checks = [
        ("z+D SSIM >= z+C SSIM (100 %)", zd >= zc, f"z+D {zd:.3f}, z+C {zc:.3f}: {zd - zc:+.3f}"),
        (
            "z+D within 0.02 of z+D+C (100 %)",
            zdc - zd <= 0.02,
            f"z+D {zd:.3f}, z+D+C {zdc:.3f}: {zdc - zd:.3f} below",
        ),
        (
            "z+D at least 0.10 above z (100 %)",
            zd - z >= 0.10,
            f"z+D {zd:.3f}, z {z:.3f}: {zd - z:+.3f}",
        ),
        ("z+D+C SSIM >= 0.342 (no regression)", zdc >= 0.342, f"z+D+C {zdc:.3f}"),
        (
            "z+D+C at 20 % within 0.04 of 100 %",
            drop <= 0.04,
            f"{s['zDC', 0.2]:.3f} at 20 %, {zdc:.3f} at 100 %: {drop:.3f} lower",
        ),
    ]
    return [_verdict(f"paper setting: {name}", ok, detail) for name, ok, detail in checks]


def by_scene(rows: list[dict], variant: str = "zDC") -> list[dict]:
    """Table 4's `variant` rows split by scene: mean points per camera, MAE and SSIM."""
    out = []
    for r in rows:
        if r["variant"] != variant or not r["measured"]:
            continue
        scenes: dict[str, list[dict]] = {}
        for c in r.get("per_camera") or []:
            scenes.setdefault(c["scene"], []).append(c)
        for scene, cams in scenes.items():
            out.append(
                {
                    "scene": scene,
                    "method": r["method"],
                    "keep": r["keep"],
                    "cameras": len(cams),
                    "points": rnd(float(np.mean([c["points"] for c in cams]))),
                    **{k: rnd(float(np.mean([c[k] for c in cams]))) for k in ("mae", "ssim")},
                }
            )
    return out


# ---------------------------------------------------------------- training logs


def read_log(path: Path) -> dict | None:
    """One run's validation history from its train.log (JSON lines), or None without any."""
    config, steps, seconds = {}, {}, {}
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by a killed run
        if not isinstance(record, dict):
            continue
        if record.get("event") == "start":
            config = record.get("config") or {}
        elif record.get("event") == "validation" and "step" in record:
            steps[int(record["step"])] = record  # a resumed run repeats steps: the last wins
        elif "step" in record and "s" in record:
            seconds[int(record["step"])] = float(record["s"])
    if not steps:
        return None
    order = sorted(seconds)
    cumulative = dict(zip(order, np.cumsum([seconds[s] for s in order]).tolist(), strict=True))
    rows = []
    for step in sorted(steps):
        record = steps[step]
        upto = [s for s in order if s <= step]
        row = {"step": step, "train_s": rnd(cumulative[upto[-1]]) if upto else None}
        row |= {k: rnd(v) for k, v in record.items() if isinstance(v, float)}
        if isinstance(record.get("variants"), dict):
            row["variants"] = {
                v: {k: rnd(x) for k, x in m.items() if isinstance(x, float)}
                for v, m in record["variants"].items()
            }
        rows.append(row)
    return {
        "net": config.get("net"),
        "shared": config.get("shared"),
        "variant": variant_key(tuple(config.get("attrs") or ())),
        "size": config.get("size"),
        "width": config.get("width"),
        "batch": config.get("batch"),
        "rows": rows,
    }


def read_runs(runs_dir: Path | None) -> list[dict]:
    """Validation histories of every train.log under `runs_dir`."""
    if runs_dir is None:
        return []
    if not runs_dir.is_dir():
        raise InputError(runs_dir, "--runs: no such folder")
    out = []
    for log in sorted(runs_dir.rglob("train.log")):
        history = read_log(log)
        if history is not None:
            out.append({"run": log.parent.relative_to(runs_dir).as_posix() or "."} | history)
    return out


# ---------------------------------------------------------------- the whole bench


def measure(
    cache_dir: Path,
    models_dir: Path,
    scenes: list[str] | None = None,
    *,
    size: int = 256,
    max_images: int = 8,
    seed: int = 0,
    threads: int = 0,
    runs_dir: Path | None = None,
    coarse_visibility: str = "none",
) -> dict:
    """Every table as one JSON-ready document (without `wall_s`)."""
    if coarse_visibility not in VISIBILITIES:
        raise ValueError(f"coarse visibility must be one of {', '.join(VISIBILITIES)}")
    if size < 64 or size % 64:
        raise ValueError(f"--size {size} is not a positive multiple of 64")
    manifest = load_manifest(models_dir)
    chosen = list(scenes or default_scenes(manifest))
    if not chosen:
        raise InputError(
            models_dir / "manifest.json",
            "no validation scenes recorded (no models installed?): give --scenes",
        )
    cases = [load_case(cache_dir, name, size, max_images, seed) for name in chosen]
    sessions = SessionCache(threads)
    bench = Bench(cases, manifest, sessions, size, models_dir, coarse_visibility)
    table4 = bench.table4()
    trained_on = training_scenes(manifest)
    return {
        "format": FORMAT,
        "settings": {
            "cache": str(cache_dir),
            "models": str(models_dir),
            "scenes": chosen,
            "scenes_from": "--scenes" if scenes else "manifest validation_scenes",
            "size": size,
            "max_images": max_images,
            "seed": seed,
            "fractions": list(FRACTIONS),
            "variants": [variant_key(a) for a in VARIANTS],
            "visib_threshold": VISIB_THRESHOLD,
            "coarse_visibility": coarse_visibility,
            "crop": "centre, short side = size (as sfmaudit scan)",
        },
        "models": {
            "manifest": str(manifest.path) if manifest else None,
            "installed": installed(manifest),
            "entries": [e.describe() for e in manifest.entries] if manifest else [],
            "not_held_out": sorted(set(chosen) & trained_on),
        },
        "cameras": [
            {"scene": c.scene.name, "camera": v.name, "image_id": v.image_id}
            for c in cases
            for v in c.views
        ],
        "skipped": [s for c in cases for s in c.skipped],
        "table4": table4,
        "by_scene": by_scene(table4),
        "table2": bench.table2(),
        "table3": bench.table3(),
        "release": bench.release(),
        "reference": {
            "source": PAPER_SOURCE,
            "rows": {v: {"mae": m, "ssim": s} for v, (m, s) in PAPER.items()},
        },
        "targets": targets(table4),
        "validation_curves": read_runs(runs_dir),
    }


# ---------------------------------------------------------------- markdown


def num(value: float | None, digits: int = 3) -> str:
    """Table cell of a number ('–' when absent)."""
    return "–" if value is None else f"{value:.{digits}f}"


def table(head: list[str], rows: list[list[str]]) -> list[str]:
    """Markdown table lines."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def _method_text(doc: dict, method: str) -> str:
    """How a Table 4 method ran, from its rows."""
    rows = [r for r in doc["table4"] if r["method"] == method and r["measured"]]
    if not rows:
        return "not measured (no models)"
    nets = sorted({" → ".join(r["nets"]) or "no network" for r in rows})
    vis = sorted({VISIBILITY_LABEL[r["visibility"]] for r in rows})
    return f"{'; '.join(nets)}; visibility: {', '.join(vis)}"


def _models_lines(doc: dict) -> list[str]:
    """What models were installed and how they were trained."""
    models = doc["models"]
    if models["manifest"] is None:
        return [
            f"No models installed ({doc['settings']['models']}/manifest.json not found): only "
            "the interpolation baseline is measured, and every learned target is a MISS.",
        ]
    have = models["installed"]
    names = {"visib": "VisibNet", "coarse": "CoarseNet", "refine": "RefineNet"}
    parts = [f"{names[n]} {', '.join(map(plus, v)) or 'none'}" for n, v in have.items()]
    lines = [f"Models: `{models['manifest']}`: {'; '.join(parts)}."]
    for e in models["entries"]:
        t = e.get("training") or {}
        if e["variant"] == "zDC" or len(have[e["net"]]) == 1:
            lines.append(
                f"- {names[e['net']]} ({e['variant']}): {t.get('steps', '?')} steps at "
                f"{t.get('size', '?')}², width {t.get('width', '?')}, batch "
                f"{t.get('batch', '?')}, {'shared net' if t.get('shared') else 'one variant'}, "
                f"trained on {', '.join(t.get('scenes') or []) or '?'}"
            )
    if models["not_held_out"]:
        lines.append(
            f"**Not held out**: {', '.join(models['not_held_out'])} were also training scenes, "
            "so these numbers overstate what the attack recovers on a new map."
        )
    return lines


def _table4_lines(doc: dict) -> list[str]:
    """Table 4: methods x inputs, MAE and SSIM at each fraction."""
    head = ["method", "input"]
    head += [f"MAE {f:.0%}" for f in FRACTIONS] + [f"SSIM {f:.0%}" for f in FRACTIONS]
    rows = []
    for method in METHODS:
        for attrs in VARIANTS:
            v = variant_key(attrs)
            cells = [_find(doc["table4"], method, v, f) for f in FRACTIONS]
            label = METHOD_LABEL[method]
            if method == "interpolation" and "C" not in v:
                label += " (no colour: flat grey)"
            rows.append(
                [label, plus(v)]
                + [num(c["mae"] if c else None) for c in cells]
                + [num(c["ssim"] if c else None) for c in cells]
            )
    return table(head, rows)


def _scene_lines(doc: dict) -> list[str]:
    """z+D+C by scene: points per camera and SSIM at each fraction, for every method."""
    rows = doc["by_scene"]
    head = ["scene", "method"] + [f"points {f:.0%}" for f in FRACTIONS]
    head += [f"SSIM {f:.0%}" for f in FRACTIONS]
    body = []
    for scene in doc["settings"]["scenes"]:
        for method in METHODS:
            cells = {r["keep"]: r for r in rows if (r["scene"], r["method"]) == (scene, method)}
            if not cells:
                continue
            body.append(
                [scene, METHOD_LABEL[method]]
                + [num((cells.get(f) or {}).get("points"), 0) for f in FRACTIONS]
                + [num((cells.get(f) or {}).get("ssim")) for f in FRACTIONS]
            )
    return table(head, body)


def _paper_lines(doc: dict) -> list[str]:
    """Our 100 % numbers beside the paper's."""
    head = ["input", "paper MAE", "paper SSIM", "cascade MAE", "cascade SSIM"]
    head += ["CoarseNet MAE", "CoarseNet SSIM", "interp. MAE", "interp. SSIM"]
    rows = []
    for v, (mae, ssim) in PAPER.items():
        row = [plus(v), f"{mae:.3f}", f"{ssim:.3f}"]
        for method in ("cascade", "coarse", "interpolation"):
            r = _find(doc["table4"], method, v)
            row += [num(r["mae"] if r else None), num(r["ssim"] if r else None)]
        rows.append(row)
    return table(head, rows)


def _table2_lines(doc: dict) -> list[str]:
    """Table 2: visibility against the SfM labels."""
    head = ["method", "input", "labelled", "occluded", "accuracy", "balanced acc."]
    head += ["occluded precision", "occluded recall", "visible recall"]
    rows = []
    for r in doc["table2"]:
        name = r["method"] + ("" if r["measured"] else f" (not measured: {r['note']})")
        rows.append(
            [name, plus(r["variant"]) if r["variant"] else "any"]
            + ([f"{r['labelled']:,}", f"{r['occluded']:,}"] if r["measured"] else ["–", "–"])
            + [num(r[k]) for k in ("accuracy", "balanced_accuracy", "occluded_precision")]
            + [num(r[k]) for k in ("occluded_recall", "visible_recall")]
        )
    return table(head, rows)


def _release_lines(doc: dict) -> list[str]:
    """Both settings for z+D and z+D+C."""
    rows = []
    for r in doc.get("release", []):
        name = r["setting"] + ("" if r["measured"] and r["cameras"] else f" ({r['note']})")
        rows.append([name, plus(r["variant"]), str(r["cameras"]), num(r["mae"]), num(r["ssim"])])
    return table(["setting", "input", "cameras", "MAE", "SSIM"], rows)


def _table3_lines(doc: dict) -> list[str]:
    """Table 3: CoarseNet z+D+C under each visibility step."""
    rows = []
    for r in doc["table3"]:
        name = VISIBILITY_LABEL[r["visibility"]]
        name += "" if r["measured"] else f" (not measured: {r['note']})"
        rows.append([name, num(r["mae"]), num(r["ssim"]), num(r["psnr"], 2)])
    return table(["visibility", "MAE", "SSIM", "PSNR (dB)"], rows)


def _shown(rows: list[dict]) -> list[dict]:
    """At most CURVE_ROWS validation rows, evenly spaced, the last one always kept."""
    if len(rows) <= CURVE_ROWS:
        return rows
    picks = np.unique(np.linspace(0, len(rows) - 1, CURVE_ROWS).round().astype(int))
    return [rows[i] for i in picks]


def _curve_lines(run: dict) -> list[str]:
    """One run's validation scores against steps."""
    title = (
        f"### `{run['run']}`: {run['net']} "
        f"{'shared' if run['shared'] else plus(run['variant'])}, {run['size']}², "
        f"width {run['width']}, batch {run['batch']}"
    )
    time_col = "train time (s)"
    if run["net"] == "visib":
        keys = ("accuracy", "visible_recall", "occluded_recall")
        head = ["step", time_col, "accuracy", "visible recall", "occluded recall"]
        rows = [
            [str(r["step"]), num(r["train_s"], 0)] + [num(r.get(k)) for k in keys]
            for r in _shown(run["rows"])
        ]
    elif run["shared"]:
        head = ["step", time_col] + [f"SSIM {plus(v)}" for v in PAPER] + ["MAE z+D+C"]
        rows = []
        for r in _shown(run["rows"]):
            per = r.get("variants") or {}
            rows.append(
                [str(r["step"]), num(r["train_s"], 0)]
                + [num((per.get(v) or {}).get("ssim")) for v in PAPER]
                + [num((per.get("zDC") or {}).get("mae", r.get("mae")))]
            )
    else:
        head = ["step", time_col, "SSIM", "MAE"]
        rows = [
            [str(r["step"]), num(r["train_s"], 0), num(r.get("ssim")), num(r.get("mae"))]
            for r in _shown(run["rows"])
        ]
    return [title, "", *table(head, rows), ""]


def markdown(doc: dict) -> str:
    """The report as markdown."""
    s = doc["settings"]
    cams: dict[str, int] = {}
    for c in doc["cameras"]:
        cams[c["scene"]] = cams.get(c["scene"], 0) + 1
    where = ", ".join(f"{n} ({cams.get(n, 0)} cameras)" for n in s["scenes"])
    lines = [
        "# Reconstruction quality: Pittaluga et al. Tables 2–4 on our validation scenes",
        "",
        f"Scenes ({s['scenes_from']}): {where}. Feature maps {s['size']}², centre crop with "
        f"the short side scaled to {s['size']} (as `sfmaudit scan`), seed {s['seed']}, at most "
        f"{s['max_images']} cameras per scene spread as `scan --max-cameras` spreads them. "
        "Every row uses the same cameras, seeds and crops; subsamples are strip's seeded "
        "`--keep`. Scores are means over the cameras (MAE and SSIM on RGB in [0, 1]).",
        "",
        *_models_lines(doc),
        "",
    ]
    if doc["skipped"]:
        lines += ["Skipped cameras: " + "; ".join(doc["skipped"]), ""]
    lines += ["## Targets", ""]
    for t in doc["targets"]:
        lines.append(f"- **{t['status']}** {t['target']}: {t['detail']}")
    misses = [t["target"] for t in doc["targets"] if t["status"] == "MISS"]
    lines.append("")
    if misses:
        lines.append(
            f"**{len(misses)} of {len(doc['targets'])} targets missed** "
            f"({'; '.join(misses)}). These models do not reproduce the paper's result."
        )
    else:
        lines.append("All targets met.")
    lines += [
        "",
        "## Table 4: input attributes and point density",
        "",
        *(f"- {METHOD_LABEL[m]}: {_method_text(doc, m)}" for m in METHODS),
        "",
        *_table4_lines(doc),
        "",
        "## z+D+C by scene and point density",
        "",
        "Table 4's z+D+C rows split by scene. Points: the mean number of pixels holding a "
        "point in a camera's window, before the visibility step, at the feature-map size "
        "each attack renders (the nets render at their training scale, so a few points "
        "share a pixel). The scenes differ in how dense their maps are and in what they "
        "show; SSIM differs far more between scenes than between the inputs.",
        "",
        *_scene_lines(doc),
        "",
        "## Beside the paper (100 % of the points)",
        "",
        f"Paper: {doc['reference']['source']}. MegaDepth's points are denser and its nets "
        "trained far longer, so this is a reference, not a like-for-like comparison.",
        "",
        *_paper_lines(doc),
        "",
        "## Paper setting against release setting (100 % of the points)",
        "",
        "Paper: one random track element's descriptor per point, no keypoint geometry (the "
        "cascade). Release: at each registered camera, every keypoint the database ships for "
        "that image (position, affine shape, descriptor; matched or not), each descriptor "
        "decoded into its patch (`models/decoder.onnx`) and pasted through its shape over "
        "the cascade's reconstruction (`sfmaudit/patches.py`). Stronger: the better of the "
        "two per camera by SSIM, which is what `scan` reports. `--strip keypoints` removes "
        "the shapes and unmatched keypoints, leaving the paper setting. Keypoints here are "
        "`sfmaudit train keypoints`' COLMAP SIFT of each photo, as a database holds them.",
        "",
        *_release_lines(doc),
        "",
        "## Table 2: visibility on SfM-labelled points",
        "",
        "Labels from the SfM rule of `sfmaudit/train/samples.py` (visible: the camera is in "
        "the point's track; occluded: behind points the camera saw on three sides; the rest "
        "undecided and left out) at 100 % of the points. Occluded is the positive class; "
        f"VisibNet drops a point below probability {s['visib_threshold']}. The occluded rule, "
        "like VisibSparse, is a depth test against nearer points, so these labels favour "
        "VisibSparse; few points get the occluded label, so its rates are noisy.",
        "",
        *_table2_lines(doc),
        "",
        "## Table 3: CoarseNet z+D+C, 100 % of the points, by visibility step",
        "",
        *_table3_lines(doc),
        "",
    ]
    if doc["validation_curves"]:
        lines += [
            "## Validation against training steps",
            "",
            "From the runs' `train.log` (the trainer's validation: middle-scale centre crops "
            "of the validation scenes, not the crops above). Train time is the summed step "
            "time.",
            "",
        ]
        for run in doc["validation_curves"]:
            lines += _curve_lines(run)
    return "\n".join(lines).rstrip() + "\n"


def write_bench(
    doc: dict, out_dir: Path, name: str, to_markdown: Callable[[dict], str]
) -> tuple[Path, Path]:
    """OUT/name.md (`to_markdown(doc)`) and OUT/name.json."""
    out_dir.mkdir(parents=True, exist_ok=True)
    md, js = out_dir / f"{name}.md", out_dir / f"{name}.json"
    md.write_text(to_markdown(doc), encoding="utf-8")
    js.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return md, js


def write_results(doc: dict, out_dir: Path) -> tuple[Path, Path]:
    """quality.md and quality.json in `out_dir`."""
    return write_bench(doc, out_dir, "quality", markdown)


def split_scenes(text: str | None) -> list[str] | None:
    """--scenes a,b as a list (None: the default scenes)."""
    return [s for s in (text or "").split(",") if s] or None


def run_bench(
    name: str, measure_doc: Callable[[], dict], out_dir: Path, to_markdown: Callable[[dict], str]
) -> int:
    """A bench script's main: measure (timed), write OUT/name.{md,json}, print; 2 on bad input."""
    start = time.perf_counter()
    try:
        doc = measure_doc()
    except (InputError, ValueError) as e:
        print(f"{name}.py: error: {e}", file=sys.stderr)
        return 2
    doc["wall_s"] = round(time.perf_counter() - start, 1)
    md, js = write_bench(doc, out_dir, name, to_markdown)
    print(to_markdown(doc))
    print(f"wrote {md} and {js}; wall time {doc['wall_s']:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the bench; exit 2 on bad input."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", type=Path, default=Path("cache"), help="build cache (train build)")
    p.add_argument(
        "--models", type=Path, default=None, help="default: $SFMAUDIT_MODELS, else models/"
    )
    p.add_argument("--scenes", help="comma-separated (default: the manifest's validation scenes)")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--max-images", type=int, default=8, help="cameras per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    p.add_argument("--runs", type=Path, help="folder of training runs (train.log files)")
    p.add_argument(
        "--curves-from",
        type=Path,
        help="an earlier quality.json whose validation curves to keep (the runs are gone)",
    )
    p.add_argument(
        "--coarse-visibility",
        choices=VISIBILITIES,
        default="none",
        help="visibility step of Table 4's CoarseNet-alone rows",
    )
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    a = p.parse_args(argv)

    def doc() -> dict:
        out = measure(
            a.cache,
            a.models or default_models_dir(),
            split_scenes(a.scenes),
            size=a.size,
            max_images=a.max_images,
            seed=a.seed,
            threads=a.threads,
            runs_dir=a.runs,
            coarse_visibility=a.coarse_visibility,
        )
        if a.curves_from is not None and not out["validation_curves"]:
            out["validation_curves"] = json.loads(a.curves_from.read_text())["validation_curves"]
        return out

    return run_bench("quality", doc, a.out, markdown)


if __name__ == "__main__":
    sys.exit(main())
