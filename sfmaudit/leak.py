"""The leak, not the photo: no-information references and the baseline-relative leak score.

A flat photo is matched moderately well by a flat guess, so SSIM alone measures the photo as
much as the map. Every camera is therefore also scored against guesses that use no appearance
information from the map — a flat mid-grey image, and a flat image of the mean colour of the
map's points (only when the map ships colour) — and the stronger of them, per metric, is the
camera's `reference`. The leak score is the share of the gap between that reference and a
perfect reconstruction that the attack closes:

    leak_ssim = (ssim - ssim_ref) / (1 - ssim_ref)      leak_mae = (mae_ref - mae) / mae_ref

and so for every image metric that names a leak form (metrics.py), towards its `perfect` value.
0 for a no-information guess, 1 for the photo itself. An attacker may use any attack its
attributes allow, the references included, so a camera's leak is the best over all of them
(never below 0), and removing an attribute can never raise it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .metrics import IMAGE, LEAK, METRICS, Metric, of_kind
from .scores import Scores, Target, score_flat

GREY = 0.5
CI_LEVEL = 0.95
CI_RESAMPLES = 2000
SHOWN = "ssim"  # the metric that picks the reference shown beside the reconstruction


@dataclass(frozen=True)
class Candidate:
    """One guess at a camera's photo: an attack's reconstruction or a reference, scored."""

    name: str  # e.g. "cascade zDC", "interpolation", "grey", "mean colour"
    kind: str  # "attack" | "reference"
    scores: Scores


@dataclass(frozen=True)
class Reference:
    """The best no-information guesses at one camera, per metric."""

    scores: Scores  # per image metric, the best over the references (best SSIM, lowest MAE, ...)
    guess: dict[str, str]  # metric -> which reference reached it
    best: str  # the reference with the highest SSIM (shown beside the reconstruction)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {**self.scores.to_dict(), "guess": dict(self.guess), "best": self.best}


@dataclass(frozen=True)
class Leak:
    """Baseline-relative scores of one camera: the best over every allowed attack.

    Keyed by image metric (`leak.ssim` is the gate's `leak`, `leak.mae` its `leak_mae`).
    """

    values: dict[str, float]  # image metric -> its leak
    attack: dict[str, str]  # image metric -> the candidate that reached it

    def __getattr__(self, name: str) -> float:
        """The leak by one image metric, e.g. `leak.ssim`."""
        # Through __dict__: while unpickling, `values` is not set yet and must not recurse.
        try:
            return self.__dict__["values"][name]
        except KeyError:
            raise AttributeError(f"no leak by {name!r}") from None

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {**self.values, "attack": dict(self.attack)}


def raise_to(mine: Leak, theirs: Leak, label: str) -> Leak:
    """`mine`, raised per metric to `theirs` (from the variant `label` the attacker also has)."""
    values, attack = dict(mine.values), dict(mine.attack)
    for name, value in theirs.values.items():
        if value > values.get(name, -math.inf):
            values[name], attack[name] = value, f"{theirs.attack[name]} ({label})"
    return Leak(values, attack)


def better_reid(mine: dict, theirs: dict) -> dict:
    """The re-identification of whichever reconstruction ranks the true photo higher."""
    return theirs if theirs["rank"] < mine["rank"] else mine


def mean_colour(rgb: np.ndarray | None) -> np.ndarray | None:
    """Mean RGB in [0, 1] of the map's points, or None when the map ships no colour."""
    if rgb is None or len(rgb) == 0:
        return None
    return rgb.astype(np.float64).mean(axis=0) / 255


def reference_candidates(target: Target, colour: np.ndarray | None) -> list[Candidate]:
    """The flat guesses an attacker without appearance information (or with colour only) makes."""
    guesses = [("grey", np.full(3, GREY))] + [("mean colour", colour)] * (colour is not None)
    return [Candidate(name, "reference", score_flat(c, target)) for name, c in guesses]


def reference_of(candidates: list[Candidate]) -> Reference:
    """The stronger of the reference candidates, per image metric by its direction."""
    refs = [c for c in candidates if c.kind == "reference"]
    picks = {m.name: _strongest(refs, m) for m in of_kind(IMAGE)}
    best = Scores(**{name: c.scores[name] for name, c in picks.items()})
    return Reference(best, {name: c.name for name, c in picks.items()}, picks[SHOWN].name)


def _strongest(candidates: list[Candidate], metric: Metric) -> Candidate:
    """The candidate that leaks most by `metric` (the first of equals)."""
    pick = max if metric.higher_leaks else min
    return pick(candidates, key=lambda c: c.scores[metric.name])


def relative(scores: Scores, reference: Reference) -> dict[str, float]:
    """Leak of one guess per image metric with a leak form: the share of the gap closed."""
    return {
        m.of: _closed(METRICS[m.of], scores[m.of], reference.scores[m.of]) for m in of_kind(LEAK)
    }


def _closed(metric: Metric, value: float, reference: float) -> float:
    """The share of the gap from `reference` to the photo's own value that `value` closes."""
    if metric.higher_leaks:
        gap, gained = metric.perfect - reference, value - reference
    else:
        gap, gained = reference - metric.perfect, reference - value
    return float(gained / gap) if gap > 1e-12 else 0.0


def best_leak(candidates: list[Candidate], reference: Reference) -> Leak:
    """The camera's leak: the best candidate per metric (references included, so it is >= 0)."""
    rel = [(c.name, relative(c.scores, reference)) for c in candidates]
    best = {m.of: _most(rel, m.of) for m in of_kind(LEAK)}
    values = {name: max(0.0, value) for name, (_, value) in best.items()}
    return Leak(values, {name: candidate for name, (candidate, _) in best.items()})


def _most(rel: list[tuple[str, dict[str, float]]], name: str) -> tuple[str, float]:
    """The candidate with the highest leak by `name` (the first of equals), and that leak."""
    return max(((candidate, leaks[name]) for candidate, leaks in rel), key=lambda r: r[1])


def bootstrap_ci(
    values: np.ndarray,
    seed: int,
    population: int | None = None,
    level: float = CI_LEVEL,
    resamples: int = CI_RESAMPLES,
) -> tuple[float, float]:
    """Interval of the mean over cameras when `values` are a sample of `population` cameras.

    Percentile bootstrap (seeded). Every camera scored means no sampling error: the interval
    is the mean itself. Under five cameras the bootstrap is too narrow to trust, so the
    interval is the range of the values instead: a CI gate must not pass a leak because it
    looked at few cameras.
    """
    values = np.asarray(values, np.float64)
    if len(values) == 0:
        return float("nan"), float("nan")
    if population is not None and len(values) >= population:
        mean = float(values.mean())
        return mean, mean
    if len(values) < 5:
        return float(values.min()), float(values.max())
    rng = np.random.default_rng([seed, 0x1EAC])
    means = values[rng.integers(0, len(values), (resamples, len(values)))].mean(axis=1)
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return float(lo), float(hi)
