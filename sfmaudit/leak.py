"""The leak, not the photo: no-information references and the baseline-relative leak score.

A flat photo is matched moderately well by a flat guess, so SSIM alone measures the photo as
much as the map. Every camera is therefore also scored against guesses that use no appearance
information from the map — a flat mid-grey image, and a flat image of the mean colour of the
map's points (only when the map ships colour) — and the stronger of them, per metric, is the
camera's `reference`. The leak score is the share of the gap between that reference and a
perfect reconstruction that the attack closes:

    leak_ssim = (ssim - ssim_ref) / (1 - ssim_ref)      leak_mae = (mae_ref - mae) / mae_ref

0 for a no-information guess, 1 for the photo itself. An attacker may use any attack its
attributes allow, the references included, so a camera's leak is the best over all of them
(never below 0), and removing an attribute can never raise it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scores import Scores, Target, score_flat

GREY = 0.5
CI_LEVEL = 0.95
CI_RESAMPLES = 2000


@dataclass(frozen=True)
class Candidate:
    """One guess at a camera's photo: an attack's reconstruction or a reference, scored."""

    name: str  # e.g. "cascade zDC", "interpolation", "grey", "mean colour"
    kind: str  # "attack" | "reference"
    scores: Scores


@dataclass(frozen=True)
class Reference:
    """The best no-information guesses at one camera, per metric."""

    scores: Scores  # best SSIM, best (lowest) MAE, best PSNR over the references
    guess: dict[str, str]  # metric -> which reference reached it
    best: str  # the reference with the highest SSIM (shown beside the reconstruction)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {**self.scores.to_dict(), "guess": dict(self.guess), "best": self.best}


@dataclass(frozen=True)
class Leak:
    """Baseline-relative scores of one camera: the best over every allowed attack."""

    ssim: float
    mae: float
    attack: dict[str, str]  # metric -> the candidate that reached it

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {"ssim": self.ssim, "mae": self.mae, "attack": dict(self.attack)}


def raise_to(mine: Leak, theirs: Leak, label: str) -> Leak:
    """`mine`, raised per metric to `theirs` (from the variant `label` the attacker also has)."""
    ssim, mae, attack = mine.ssim, mine.mae, dict(mine.attack)
    if theirs.ssim > ssim:
        ssim, attack["ssim"] = theirs.ssim, f"{theirs.attack['ssim']} ({label})"
    if theirs.mae > mae:
        mae, attack["mae"] = theirs.mae, f"{theirs.attack['mae']} ({label})"
    return Leak(ssim, mae, attack)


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
    """The stronger of the reference candidates, per metric."""
    refs = [c for c in candidates if c.kind == "reference"]
    by_ssim = max(refs, key=lambda c: c.scores.ssim)
    by_mae = min(refs, key=lambda c: c.scores.mae)
    by_psnr = max(refs, key=lambda c: c.scores.psnr)
    best = Scores(mae=by_mae.scores.mae, ssim=by_ssim.scores.ssim, psnr=by_psnr.scores.psnr)
    guess = {"ssim": by_ssim.name, "mae": by_mae.name, "psnr": by_psnr.name}
    return Reference(best, guess, by_ssim.name)


def relative(scores: Scores, reference: Reference) -> tuple[float, float]:
    """(leak_ssim, leak_mae) of one guess: the share of the reference's gap to the photo closed."""
    ssim_gap = 1 - reference.scores.ssim
    ssim = (scores.ssim - reference.scores.ssim) / ssim_gap if ssim_gap > 1e-12 else 0.0
    mae_gap = reference.scores.mae
    mae = (mae_gap - scores.mae) / mae_gap if mae_gap > 1e-12 else 0.0
    return float(ssim), float(mae)


def best_leak(candidates: list[Candidate], reference: Reference) -> Leak:
    """The camera's leak: the best candidate per metric (references included, so it is >= 0)."""
    rel = [(c.name, *relative(c.scores, reference)) for c in candidates]
    by_ssim = max(rel, key=lambda r: r[1])
    by_mae = max(rel, key=lambda r: r[2])
    return Leak(max(0.0, by_ssim[1]), max(0.0, by_mae[2]), {"ssim": by_ssim[0], "mae": by_mae[0]})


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
