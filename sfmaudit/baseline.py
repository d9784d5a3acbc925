"""Release to release: scan the cameras of the last release's summary and gate on the change.

A map grows between releases. `--baseline PREVIOUS/summary.json` scans the same cameras (by
name) with the same settings and models, plus the cameras the map gained; the summary then
says, per camera and overall, how the leak and re-identification moved, with an interval
(paired bootstrap over the cameras both scanned), and the gate reads `delta_` thresholds on it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .leak import bootstrap_ci
from .metrics import IMAGE, LEAK, REID, of_kind

# The settings a summary records that decide its numbers: a baseline must share them all.
SETTINGS = (
    "size",
    "seed",
    "frame",
    "visibility",
    "visib_threshold",
    "refine",
    "subsets",
    "release",
    "reid",
    "virtual",
    "attrs",
)


@dataclass(frozen=True)
class Baseline:
    """The previous release's summary: its settings, models and cameras."""

    path: Path
    settings: dict
    models: dict[str, str]  # variant label -> fingerprint of the models that scored it
    map_images: frozenset[str]  # every registered image of the previous map
    cameras: dict[str, dict]  # scored camera name -> its record (the baseline variant's)
    record: dict  # the baseline variant's record (scan: the summary itself)

    @classmethod
    def load(cls, path: Path) -> Baseline:
        """The baseline at `path`; InputError when it is not a summary.json that can be one."""
        try:
            doc = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(path, f"not a readable summary.json ({_why(e)})") from None
        if not isinstance(doc, dict) or not str(doc.get("schema", "")).startswith("sfmaudit"):
            raise InputError(path, "not an sfmaudit summary.json (no sfmaudit schema)")
        settings = doc.get("settings")
        if not isinstance(settings, dict) or not isinstance(settings.get("map_images"), list):
            raise InputError(
                path, "made by an sfmaudit that did not record its settings: rescan the baseline"
            )
        record = doc["variants"][0] if "variants" in doc else doc
        variants = doc.get("variants") or [doc]
        cameras = {c["name"]: c for c in record.get("cameras", []) if c.get("kind") == "registered"}
        return cls(
            Path(path),
            {k: settings.get(k) for k in SETTINGS},
            {v["label"]: models_fingerprint(v) for v in variants},
            frozenset(settings["map_images"]),
            cameras,
            record,
        )

    def check(self, settings: dict, models: dict[str, str]) -> None:
        """Refuse a scan made with other settings or models than the baseline (say which)."""
        differ = [
            f"{k} {self.settings.get(k)!r} (this scan: {settings.get(k)!r})"
            for k in SETTINGS
            if self.settings.get(k) != settings.get(k)
        ]
        if differ:
            raise InputError(self.path, "baseline made with other settings: " + "; ".join(differ))
        base = self.models.get("unstripped")
        now = models.get("unstripped")
        if base is not None and now is not None and base != now:
            raise InputError(
                self.path,
                "baseline made with other models (manifest sha256s differ): rescan the "
                "baseline with these models, or pass the baseline's --models",
            )

    def cameras_to_scan(self, names: set[str]) -> tuple[frozenset[str], list[str], list[str]]:
        """(names to scan, new cameras, cameras gone) against the current map's `names`."""
        kept = set(self.cameras) & names
        new = sorted(names - self.map_images)
        gone = sorted(set(self.cameras) - names)
        return frozenset(kept | set(new)), new, gone


def models_fingerprint(record: dict) -> str:
    """The sha256s of every model that scored a variant, as one string."""
    shas = sorted({m.get("sha256", "") for m in record.get("models") or []})
    return ",".join(shas)


def _why(error: Exception) -> str:
    """A short reason for a read or parse failure."""
    if isinstance(error, OSError):
        return error.strerror or type(error).__name__
    return str(error).split("\n")[0]


def camera_values(camera: dict) -> dict[str, float]:
    """A camera record's leak and re-identification values (the gate's names)."""
    out: dict[str, float] = {}
    leak = camera.get("leak") or {}
    for metric in of_kind(LEAK):
        value = leak.get(metric.of)  # a camera's leak record keys each form by its metric
        if isinstance(value, int | float):
            out[metric.name] = float(value)
    scores = camera.get("scores") or {}
    for metric in of_kind(IMAGE):
        if isinstance(scores.get(metric.name), int | float):
            out[metric.name] = float(scores[metric.name])
    for metric in of_kind(REID):
        if metric.read is not None and leak.get("chance_top1") is not None:
            value = metric.read(leak)
            if value is not None:
                out[metric.name] = float(value)
    return out


def change(record: dict, baseline: Baseline, seed: int, new: list[str], gone: list[str]) -> dict:
    """The change since the baseline: per camera, and the mean, worst and interval per metric."""
    now = {c["name"]: c for c in record["cameras"] if c.get("kind") == "registered"}
    common = [n for n in baseline.cameras if n in now]
    per_camera, deltas = [], {}
    for name in common:
        a, b = camera_values(now[name]), camera_values(baseline.cameras[name])
        diff = {m: a[m] - b[m] for m in a if m in b}
        per_camera.append({"camera": name, "delta": diff, "now": a, "before": b})
        for m, v in diff.items():
            deltas.setdefault(m, []).append(v)
    overall = {}
    for metric, values in deltas.items():
        column = np.asarray(values, np.float64)
        lo, hi = bootstrap_ci(column, seed)
        overall[metric] = {
            "mean": float(column.mean()),
            "ci": [lo, hi],
            "worst": _worst_change(record, baseline.record, metric),
        }
    return {
        "baseline": str(baseline.path),
        "cameras_compared": len(common),
        "new_cameras": new,
        "gone_cameras": gone,
        "cameras": sorted(per_camera, key=lambda c: -c["delta"].get("leak", 0.0)),
        "overall": overall,
    }


def _worst_change(record: dict, before: dict, metric: str) -> float | None:
    """How the variant's worst camera value of `metric` moved."""
    a = (record.get("aggregate") or {}).get("worst", {}).get(metric)
    b = (before.get("aggregate") or {}).get("worst", {}).get(metric)
    return None if a is None or b is None else float(a) - float(b)


def delta_values(block: dict | None) -> dict[str, dict[str, float]]:
    """aggregate -> metric -> value of a change block, as the gate reads `delta_` thresholds."""
    out: dict[str, dict[str, float]] = {"mean": {}, "worst": {}, "upper": {}, "lower": {}}
    for metric, v in ((block or {}).get("overall") or {}).items():
        out["mean"][metric] = v["mean"]
        if v.get("worst") is not None:
            out["worst"][metric] = v["worst"]
        lo, hi = v["ci"]
        out["upper"][metric], out["lower"][metric] = hi, lo
    return out


def apply(summary: dict, baseline: Baseline, thresholds, new: list[str], gone: list[str]) -> None:
    """Add the change since `baseline` to a finished summary and gate its `delta_` thresholds.

    The baseline variant (a scan's map, a compare's unstripped one) is compared camera by
    camera; its verdict, triggered thresholds and gate results then include the change.
    """
    record = summary["variants"][0] if "variants" in summary else summary
    block = change(record, baseline, summary.get("seed", 0), new, gone)
    record["change"] = block
    values = delta_values(block)
    results = {r["threshold"]: r for r in record.get("gate_results", [])}
    hits = []
    for t in thresholds:
        if not t.delta:
            continue
        value = t.value_in(None, values)
        crossed = t.holds(value)
        results.get(t.text, {}).update({"value": value, "crossed": crossed})
        if crossed:
            hits.append(f"{t.text} ({value:.4g})")
    if hits and record.get("verdict") in ("pass", "leak"):
        record["triggered"] = [*record.get("triggered", []), *hits]
        record["verdict"] = "leak"
        if "exit_code" in summary and "variants" not in summary:
            summary["exit_code"] = 1
