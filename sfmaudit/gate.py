"""The CI gate: `--fail-on` thresholds, aggregates over the scored cameras, and the verdict."""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import cache

import numpy as np

from .leak import bootstrap_ci
from .metrics import METRICS, names

# upper/lower: the bounds of the confidence interval of the mean over the sampled cameras.
AGGREGATES = ("mean", "median", "worst", "upper", "lower")
# What a threshold may name: lower is reported, not gated on (the gate reads the leaking side).
GATED = ("mean", "median", "worst", "upper")
# The default gate is on the leak, not on the photo, calibrated in bench/results/leak.md
# against controls on 40 real and synthetic cameras: a photo blurred by sigma 8 px (at 256 px,
# the scene's layout and colours still recognisable) leaks 0.18 on average, sigma 16 (barely
# recognisable) 0.12, the paper's recognisable reconstructions about 0.2 (SSIM .45 over
# references near .3); depth-only reconstructions of every bench map stay under 0.03. A single
# camera above 0.5 is a photo blurred by about 2 px. Re-identification above chance (`reid`,
# 0 at chance, 1 always first): sigma-8 blur 0.34, sigma 4 0.71; depth-only maps up to 0.46
# (statue, 9 photos), the bundled room unstripped 0.56.
DEFAULT_FAIL_ON = ("leak>0.15", "worst_leak>0.5", "reid>0.5")
_OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": operator.ge,
    "<=": operator.le,
    ">": operator.gt,
    "<": operator.lt,
}
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


@cache
def _grammar(metrics: tuple[str, ...]) -> re.Pattern:
    """`[mean_|median_|worst_|upper_]METRIC(>|>=|<|<=)NUMBER` over these metric names."""
    prefix = "|".join(GATED)
    metric = "|".join(re.escape(m) for m in metrics)
    return re.compile(
        rf"^\s*(delta_)?(?:({prefix})_)?({metric})\s*(>=|<=|>|<)\s*({_NUMBER})\s*$",
        re.IGNORECASE,  # `SSIM>0.5` is how people write it
    )


@dataclass(frozen=True)
class Threshold:
    """One `--fail-on` condition, e.g. `median_ssim>0.4`: the map leaks when it holds."""

    aggregate: str
    metric: str
    op: str
    value: float
    delta: bool = False  # on the change since a baseline (`delta_leak>0.02`)

    @classmethod
    def parse(cls, text: str) -> Threshold:
        """Parse `[delta_][mean_|median_|worst_|upper_]METRIC(>|>=|<|<=)NUMBER`; bare means
        mean; `delta_` reads the change since the `--baseline` summary."""
        match = _grammar(names()).match(text)
        if not match:
            raise ValueError(
                f"bad threshold {text!r}: want e.g. leak>0.15, upper_leak>0.15, reid>0.5, "
                "ssim>0.5, worst_mae<0.1"
            )
        delta, agg, metric, op, value = match.groups()
        agg, metric = (agg or "mean").lower(), metric.lower()
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"bad threshold {text!r}: the value must be finite")
        return cls(agg, metric, op, number, delta is not None)

    @property
    def text(self) -> str:
        """Canonical spelling, aggregate always named."""
        change = "delta_" if self.delta else ""
        return f"{change}{self.aggregate}_{self.metric}{self.op}{self.value:g}"

    def value_in(self, agg: Aggregate, delta: dict | None = None) -> float | None:
        """The value it reads: an aggregate, or with `delta_` the change since the baseline."""
        if self.delta:
            return None if delta is None else delta.get(self.aggregate, {}).get(self.metric)
        return agg.value(self.aggregate, self.metric)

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
class Gate:
    """The `--fail-on` thresholds in force, and whether they are the defaults."""

    thresholds: tuple[Threshold, ...]
    defaults: bool

    @classmethod
    def parse(cls, values: tuple[str, ...]) -> Gate:
        """The gate of `--fail-on` values (the defaults when none); ValueError if malformed."""
        return cls(parse_gate(values or DEFAULT_FAIL_ON), not values)

    def to_dict(self) -> dict:
        """The gate as given, for summary.json."""
        return {"fail_on": [t.text for t in self.thresholds], "defaults": self.defaults}


@dataclass(frozen=True)
class Aggregate:
    """Mean, median, worst (most leaking) and the mean's interval, per metric, over the cameras."""

    cameras: int
    scored: int
    values: dict[str, dict[str, float]]  # aggregate -> metric -> value; empty when none scored
    worst_camera: dict[str, str]  # metric -> name of the camera that leaks most by it
    most_leaking: dict | None = None  # the camera with the highest leak, with its own values

    def value(self, aggregate: str, metric: str) -> float | None:
        """One aggregate value, or None when nothing was scored (or the metric is absent)."""
        return self.values.get(aggregate, {}).get(metric)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "cameras": self.cameras,
            "scored": self.scored,
            **{a: {m: finite(v) for m, v in self.values.get(a, {}).items()} for a in AGGREGATES},
            "worst_camera": dict(self.worst_camera),
            "most_leaking": self.most_leaking,
        }


def finite(value: float | None) -> float | None:
    """JSON has no infinity: an identical image's PSNR becomes null."""
    return None if value is None or not math.isfinite(value) else float(value)


def aggregate(
    results: list[tuple[str, dict[str, float] | None]],
    seed: int = 0,
    population: int | None = None,
) -> Aggregate:
    """Aggregates over the (camera name, metrics) pairs that were scored.

    `population`: how many cameras the scored ones were drawn from, for the interval.
    """
    scored = [(name, m) for name, m in results if m is not None]
    values: dict[str, dict[str, float]] = {}
    worst_camera: dict[str, str] = {}
    if not scored:
        return Aggregate(len(results), 0, values, worst_camera)
    values = {a: {} for a in AGGREGATES}
    for metric in names():
        have = [(name, m[metric]) for name, m in scored if m.get(metric) is not None]
        if not have:
            continue
        column = np.array([v for _, v in have], np.float64)
        higher_leaks = METRICS[metric].higher_leaks
        pick = int(np.argmax(column) if higher_leaks else np.argmin(column))
        lo, hi = bootstrap_ci(column, seed, population)
        values["mean"][metric] = float(column.mean())
        values["median"][metric] = float(np.median(column))
        values["worst"][metric] = float(column[pick])
        # The bound on the leaking side: an error metric leaks more when it is lower.
        values["upper"][metric], values["lower"][metric] = (hi, lo) if higher_leaks else (lo, hi)
        worst_camera[metric] = have[pick][0]
    key = "leak" if "leak" in worst_camera else "ssim"
    name = worst_camera[key]
    own = next(m for n, m in scored if n == name)
    most = {"camera": name, "by": key, **{k: finite(v) for k, v in own.items()}}
    return Aggregate(len(results), len(scored), values, worst_camera, most)


@dataclass(frozen=True)
class Verdict:
    """leak (a threshold holds), pass (none does) or unscored (no photo to compare with)."""

    status: str
    triggered: tuple[str, ...] = ()  # e.g. "mean_ssim>0.5 (0.62)"

    @property
    def exit_code(self) -> int:
        """0 pass, 1 leak, 2 nothing could be measured (an input problem)."""
        return {"pass": 0, "leak": 1}.get(self.status, 2)


def judge(agg: Aggregate, thresholds: tuple[Threshold, ...], delta: dict | None = None) -> Verdict:
    """The verdict of the gate on these aggregates (and the change since a baseline)."""
    if agg.scored == 0:
        return Verdict("unscored")
    hits = tuple(
        f"{t.text} ({t.value_in(agg, delta):.4g})"
        for t in thresholds
        if t.holds(t.value_in(agg, delta))
    )
    return Verdict("leak" if hits else "pass", hits)


def camera_failures(
    metrics: dict[str, float] | None, thresholds: tuple[Threshold, ...]
) -> list[str]:
    """Thresholds this camera crosses on its own values (the aggregate prefix does not apply)."""
    if metrics is None:
        return []
    out = []
    for t in thresholds:
        if t.delta:  # a change is gated over the map, not camera by camera
            continue
        value = metrics.get(t.metric)
        if t.holds(value):
            out.append(f"{t.metric}{t.op}{t.value:g} ({value:.4g}; gate {t.text})")
    return out
