"""The leak score: its zero and one ends, the references, the interval, and monotonicity."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_map, run_summary
from test_cascade import build_models

from sfmaudit.leak import (
    Candidate,
    best_leak,
    bootstrap_ci,
    mean_colour,
    reference_candidates,
    reference_of,
    relative,
)
from sfmaudit.plan import attribute_subsets
from sfmaudit.scores import Target, score, score_flat


def _photo(seed: int = 0) -> np.ndarray:
    """A textured test photo in [0, 1]."""
    rng = np.random.default_rng(seed)
    base = np.linspace(0, 1, 96)[None, :, None] * np.array([0.9, 0.5, 0.2])
    return np.clip(base + rng.normal(0, 0.1, (64, 96, 3)), 0, 1).astype(np.float32)


def test_the_photo_itself_leaks_one_and_a_flat_guess_zero():
    photo = _photo()
    target = Target.of(photo)
    refs = reference_candidates(target, mean_colour((photo.reshape(-1, 3) * 255).astype(np.uint8)))
    reference = reference_of(refs)
    assert relative(score(photo, target), reference) == pytest.approx({"ssim": 1.0, "mae": 1.0})
    for ref in refs:
        ssim, mae = relative(ref.scores, reference).values()
        assert ssim <= 1e-12 and mae <= 1e-12  # no reference beats the best reference
    leak = best_leak([*refs, Candidate("grey guess", "attack", refs[0].scores)], reference)
    assert leak.ssim == 0 and leak.mae == 0


def test_a_blurred_photo_leaks_in_between_and_less_as_it_blurs():
    import cv2

    photo = _photo(1)
    target = Target.of(photo)
    reference = reference_of(reference_candidates(target, None))
    leaks = [
        relative(score(cv2.GaussianBlur(photo, (0, 0), s), target), reference)["ssim"]
        for s in (1, 3, 8)
    ]
    assert 0 < leaks[2] < leaks[1] < leaks[0] < 1


def test_flat_scores_match_scoring_a_flat_image():
    photo = _photo(2)
    target = Target.of(photo)
    colour = np.array([0.2, 0.4, 0.6])
    flat = score_flat(colour, target)
    full = score(np.broadcast_to(colour, photo.shape).astype(np.float32), target)
    assert flat.ssim == pytest.approx(full.ssim, abs=1e-7)  # box filters round a flat image
    assert flat.mae == pytest.approx(full.mae, abs=1e-7)


def test_fast_ssim_matches_scikit_image():
    from skimage.metrics import structural_similarity

    a, b = _photo(3), _photo(4)
    want = structural_similarity(
        a.astype(np.float64), b.astype(np.float64), channel_axis=2, data_range=1.0
    )
    # float32 filtering with float64 sums (scores.Target): within 1e-7 of the float64 figure.
    assert score(a, b).ssim == pytest.approx(want, abs=1e-7)


def test_best_leak_takes_each_metric_from_its_best_candidate():
    target = Target.of(_photo(5))
    reference = reference_of(reference_candidates(target, None))
    good_ssim = Candidate("a", "attack", score(_photo(5) * 0.5 + 0.25, target))
    other = Candidate("b", "attack", score(np.clip(_photo(5) + 0.3, 0, 1), target))
    leak = best_leak([good_ssim, other], reference)
    ssims = [relative(c.scores, reference)["ssim"] for c in (good_ssim, other)]
    assert leak.ssim == pytest.approx(max(ssims))


def test_interval_is_the_mean_when_every_camera_was_scored_and_wide_when_few_were():
    values = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    assert bootstrap_ci(values, 0, population=6) == pytest.approx((0.35, 0.35))
    assert bootstrap_ci(values[:3], 0, population=100) == (0.1, 0.3)
    lo, hi = bootstrap_ci(values, 0, population=100)
    assert lo < values.mean() < hi and bootstrap_ci(values, 0, population=100) == (lo, hi)


def test_attribute_subsets_keep_depth_and_go_largest_first():
    assert attribute_subsets(("z", "D", "C")) == [("z", "D"), ("z", "C"), ("z",)]
    assert attribute_subsets(("z", "C")) == [("z",)]
    assert attribute_subsets(("z",)) == []


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """compare on a small map with tiny random-weight models for every variant."""
    base = tmp_path_factory.mktemp("leak")
    root = make_map(base / "map", num_points=500, photos=True)
    models = build_models(base / "models", ("z", "zC", "zD", "zDC"), ("coarse",))
    fast = ("--size", "64", "--threads", "1", "-q", "--models", models, "--no-reid")
    strips = ("--strip", "color", "--strip", "sift", "--strip", "color,sift")
    keeps = ("--keep", "0.5", "--keep", "0.2")
    return run_summary("compare", root, "-o", base / "report", *fast, *strips, *keeps, codes=(0,))


def test_removing_attributes_never_raises_a_cameras_leak(compared):
    by_label = {v["label"]: v for v in compared["variants"]}
    held = {
        "unstripped": ["no color", "no sift", "no color, no sift", "keep 50%", "keep 20%"],
        "no color": ["no color, no sift"],
        "no sift": ["no color, no sift"],
        "keep 50%": ["keep 20%"],
    }
    for holder, smaller in held.items():
        for label in smaller:
            for mine, theirs in zip(
                by_label[holder]["cameras"], by_label[label]["cameras"], strict=True
            ):
                if mine["leak"] and theirs["leak"]:
                    assert mine["leak"]["ssim"] >= theirs["leak"]["ssim"] - 1e-12


def test_every_camera_carries_its_reference_and_candidates(compared):
    base = compared["variants"][0]
    assert base["subset_attacks"] == ["cascade zD", "cascade zC", "cascade z"]
    for cam in base["cameras"]:
        if not cam["scored"]:
            continue
        names = {c["name"] for c in cam["candidates"]}
        assert {"grey", "mean colour", "cascade zDC", "cascade z"} <= names
        assert cam["reference"]["best"] in ("grey", "mean colour")
        assert 0 <= cam["leak"]["ssim"] <= 1
    no_colour = next(v for v in compared["variants"] if v["label"] == "no color")
    for cam in no_colour["cameras"]:
        if cam["scored"]:  # an attacker without colour cannot make the mean-colour guess
            assert "mean colour" not in {c["name"] for c in cam["candidates"]}
    assert compared["next_step"].startswith("sfmaudit strip ")
