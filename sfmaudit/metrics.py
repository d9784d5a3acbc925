"""Every per-camera metric in one place: its name, which way leaks, and how it is measured.

`METRICS` maps a name to its `Metric`, one `register` line per metric (the built-in ones at the
end of this file). Whatever lists metrics reads it: `Scores`, `score` and `score_flat`
(scores.py), the references and the leak score (leak.py), the gate's names, directions and
grammar (gate.py), a camera's gate values (results.py), the report's leak block, deltas and
junit text, the terminal's and the HTML report's columns, `--fail-on`'s help.

Three kinds of metric:

* image metrics are scored on a guess against the photo: `score`, and optionally `flat`, a fast
  path for the flat one-colour guesses the references are made of (ssim, mae, psnr);
* a leak form is derived from an image metric that names one (`leak=`): the share of the gap
  between the camera's reference and the photo that the best attack closes (leak, leak_mae);
* re-identification metrics are read from a camera's ranking of its photo (reid, reid_top1,
  reid_top5).

A new image metric is a function of a `scores.Guess` (its `image` and `target.image`, both
(H, W, 3) float32 in [0, 1]) and one line, e.g.

    register(Metric("grey", higher_leaks=False, score=grey_error, leak="leak_grey", perfect=0.0))

after which `scan` and `compare` report it, `--fail-on grey<0.1` and `leak_grey>0.2` gate on it,
and the report shows it. Register it where every process imports it (a Ray worker imports
sfmaudit afresh; `--jobs` workers are forked and inherit the registry).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

from . import scores
from .scores import Guess

IMAGE, LEAK, REID = "image", "leak", "reid"
_NAME = re.compile(r"[a-z][a-z0-9_]*")
# Keys the records put beside metric values (a reference's "guess", a camera leak's re-id
# "rank", ...): a metric of that name would overwrite them in summary.json.
_RESERVED = {"attack", "best", "by", "camera", "guess", "kind", "name", "values", "rank"}
_RESERVED |= {"hit_top1", "hit_top5", "hits", "gallery", "chance_top1", "chance_top5"}


@dataclass(frozen=True)
class Metric:
    """One number per camera that the audit reports and gates on."""

    name: str  # as the gate and summary.json spell it
    higher_leaks: bool  # direction: True when a higher value means more of the scene leaked
    score: Callable[[Guess], float] | None = None  # an image metric: its value for a guess
    flat: Callable[[Guess], float] | None = None  # fast path for a flat guess; None: `score`
    leak: str | None = None  # the name of its baseline-relative leak form (ssim: "leak")
    perfect: float | None = None  # the photo's own value, where its leak form reaches 1
    of: str | None = None  # a leak form: the image metric it is derived from
    read: Callable[[dict], float] | None = None  # a re-identification metric: from the ranking
    label: str = ""  # column heading; the name when empty
    unit: str = ""
    digits: int = 3  # decimals in tables
    brief: bool = True  # also a column of the short tables (per camera, per variant)

    @property
    def kind(self) -> str:
        """IMAGE, LEAK or REID: what the value is computed from."""
        return IMAGE if self.score is not None else LEAK if self.of is not None else REID

    @property
    def heading(self) -> str:
        """The column heading of tables."""
        return self.label or self.name

    def measure(self, guess: Guess) -> float:
        """This image metric's value for `guess`, by the fast path when the guess is flat."""
        fast = self.flat if guess.colour is not None else None
        return float((fast or self.score)(guess))


METRICS: dict[str, Metric] = {}


def register(metric: Metric) -> Metric:
    """Add an image or re-identification metric, with its leak form when it names one."""
    added = [metric]
    if metric.leak is not None:
        added.append(Metric(metric.leak, higher_leaks=True, of=metric.name))
    taken = set(METRICS)
    for m in added:  # all checked before any is added: a refused metric leaves no trace
        _check(m, taken)
        taken.add(m.name)
    METRICS.update((m.name, m) for m in added)
    return metric


def unregister(name: str) -> None:
    """Remove a metric and its leak form (a plugin's, or a test's)."""
    metric = METRICS.pop(name)
    if metric.leak is not None:
        METRICS.pop(metric.leak, None)


def _check(metric: Metric, taken: set[str]) -> None:
    """Refuse a metric the gate could not spell, that clashes, or that lacks what its kind needs."""
    if not _NAME.fullmatch(metric.name) or metric.name in _RESERVED:
        raise ValueError(f"metric name {metric.name!r}: want [a-z][a-z0-9_]*, not a record key")
    if metric.name in taken:
        raise ValueError(f"metric {metric.name!r} is already registered")
    sources = [metric.score is not None, metric.of is not None, metric.read is not None]
    if sum(sources) != 1:
        raise ValueError(f"metric {metric.name!r}: give exactly one of score, of and read")
    if metric.leak is not None and (metric.score is None or metric.perfect is None):
        raise ValueError(f"metric {metric.name!r}: a leak form needs an image metric's perfect")


def of_kind(*kinds: str) -> list[Metric]:
    """The registered metrics of these kinds, kind by kind, each in registration order."""
    return [m for kind in kinds for m in METRICS.values() if m.kind == kind]


def names() -> tuple[str, ...]:
    """Every metric the gate reads, the leak first (as `--fail-on`'s help lists them)."""
    return tuple(m.name for m in of_kind(LEAK, REID, IMAGE))


def reid_lift(reid: dict) -> float:
    """A camera's top-1 re-identification above chance, rescaled like the leak score.

    1 when re-identified, -c/(1-c) when not (c: this camera's chance), so its mean over cameras
    is 0 at chance and 1 when every reconstruction finds its photo first.
    """
    chance = reid["chance_top1"]
    hit = float(reid["hit_top1"])
    return (hit - chance) / (1 - chance) if chance < 1 else 0.0


register(
    Metric(
        "ssim",
        higher_leaks=True,
        score=scores.ssim,
        flat=scores.ssim_flat,
        leak="leak",
        perfect=1.0,
        label="SSIM",
    )
)
register(
    Metric("mae", higher_leaks=False, score=scores.mae, leak="leak_mae", perfect=0.0, label="MAE")
)
# PSNR, a rescaled MSE, is in the full tables only.
register(
    Metric(
        "psnr", higher_leaks=True, score=scores.psnr, label="PSNR", unit="dB", digits=2, brief=False
    )
)
register(Metric("reid", higher_leaks=True, read=reid_lift))
register(Metric("reid_top1", higher_leaks=True, read=lambda reid: float(reid["hit_top1"])))
register(Metric("reid_top5", higher_leaks=True, read=lambda reid: float(reid["hit_top5"])))
