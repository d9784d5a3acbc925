"""The CI gate: `--fail-on` thresholds, aggregates over the scored cameras, and the verdict."""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from .scores import Scores

METRICS = ("ssim", "mae", "psnr")
AGGREGATES = ("mean", "median", "worst")
# Which direction means "more of the scene leaked": structure and signal up, error down.
LEAK_HIGH = {"ssim": True, "psnr": True, "mae": False}
# Why these defaults: Pittaluga et al.'s best z+D+C reconstructions score SSIM about 0.45 on
# MegaDepth and are recognisable scenes. A mean above 0.5 means the map leaks at least that much
# on average; 0.5 rather than 0.45 leaves a margin for flat, textureless photos, which even a grey
# guess matches moderately well. Any single view above 0.7 is close to a photograph of that place.
DEFAULT_FAIL_ON = ("ssim>0.5", "worst_ssim>0.7")
_OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": operator.ge,
    "<=": operator.le,
    ">": operator.gt,
    "<": operator.lt,
}
_EXPR = re.compile(
    r"^\s*(?:(mean|median|worst)_)?(ssim|mae|psnr)\s*(>=|<=|>|<)\s*"
    r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$",
    re.IGNORECASE,  # `SSIM>0.5` is how people write it
)


@dataclass(frozen=True)
class Threshold:
    """One `--fail-on` condition, e.g. `median_ssim>0.4`: the map leaks when it holds."""

    aggregate: str
    metric: str
    op: str
    value: float

    @classmethod
    def parse(cls, text: str) -> Threshold:
        """Parse `[mean_|median_|worst_](ssim|mae|psnr)(>|>=|<|<=)NUMBER`; bare means mean."""
        match = _EXPR.match(text)
        if not match:
            raise ValueError(
                f"bad threshold {text!r}: want e.g. ssim>0.5, median_ssim>0.4, worst_mae<0.1"
            )
        agg, metric, op, value = match.groups()
        agg, metric = (agg or "mean").lower(), metric.lower()
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"bad threshold {text!r}: the value must be finite")
        return cls(agg, metric, op, number)

    @property
    def text(self) -> str:
        """Canonical spelling, aggregate always named."""
        return f"{self.aggregate}_{self.metric}{self.op}{self.value:g}"

    def holds(self, value: float | None) -> bool:
        """Whether `value` crosses the threshold (an absent value never does)."""
        return value is not None and not math.isnan(value) and _OPS[self.op](value, self.value)


def parse_gate(exprs: Iterable[str]) -> tuple[Threshold, ...]:
    """All thresholds of repeated and/or comma-separated `--fail-on` values."""
    parts = [p for raw in exprs for p in raw.split(",") if p.strip()]
    if not parts:
        raise ValueError("no threshold given")
    return tuple(Threshold.parse(p) for p in parts)


@dataclass(frozen=True)
class Aggregate:
    """Mean, median and worst (most leaking) of each metric over the scored cameras."""

    cameras: int
    scored: int
    values: dict[str, dict[str, float]]  # aggregate -> metric -> value; empty when none scored
    worst_camera: dict[str, str]  # metric -> name of the camera that leaks most by it

    def value(self, aggregate: str, metric: str) -> float | None:
        """One aggregate value, or None when nothing was scored."""
        return self.values.get(aggregate, {}).get(metric)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "cameras": self.cameras,
            "scored": self.scored,
            **{a: {m: finite(v) for m, v in self.values.get(a, {}).items()} for a in AGGREGATES},
            "worst_camera": dict(self.worst_camera),
        }


def finite(value: float | None) -> float | None:
    """JSON has no infinity: an identical image's PSNR becomes null."""
    return None if value is None or not math.isfinite(value) else float(value)


def aggregate(results: list[tuple[str, Scores | None]]) -> Aggregate:
    """Aggregates over the (camera name, scores) pairs that have scores."""
    scored = [(name, s) for name, s in results if s is not None]
    values: dict[str, dict[str, float]] = {}
    worst_camera: dict[str, str] = {}
    if scored:
        values = {a: {} for a in AGGREGATES}
        for metric in METRICS:
            column = np.array([getattr(s, metric) for _, s in scored], np.float64)
            pick = int(np.argmax(column) if LEAK_HIGH[metric] else np.argmin(column))
            values["mean"][metric] = float(column.mean())
            values["median"][metric] = float(np.median(column))
            values["worst"][metric] = float(column[pick])
            worst_camera[metric] = scored[pick][0]
    return Aggregate(len(results), len(scored), values, worst_camera)


@dataclass(frozen=True)
class Verdict:
    """leak (a threshold holds), pass (none does) or unscored (no photo to compare with)."""

    status: str
    triggered: tuple[str, ...] = ()  # e.g. "mean_ssim>0.5 (0.62)"

    @property
    def exit_code(self) -> int:
        """0 pass, 1 leak, 2 nothing could be measured (an input problem)."""
        return {"pass": 0, "leak": 1}.get(self.status, 2)


def judge(agg: Aggregate, thresholds: tuple[Threshold, ...]) -> Verdict:
    """The verdict of the gate on these aggregates."""
    if agg.scored == 0:
        return Verdict("unscored")
    hits = tuple(
        f"{t.text} ({agg.value(t.aggregate, t.metric):.4g})"
        for t in thresholds
        if t.holds(agg.value(t.aggregate, t.metric))
    )
    return Verdict("leak" if hits else "pass", hits)


def camera_failures(scores: Scores | None, thresholds: tuple[Threshold, ...]) -> list[str]:
    """Thresholds this camera crosses on its own values (the aggregate prefix does not apply)."""
    if scores is None:
        return []
    out = []
    for t in thresholds:
        value = getattr(scores, t.metric)
        if t.holds(value):
            out.append(f"{t.metric}{t.op}{t.value:g} ({value:.4g}; gate {t.text})")
    return out
