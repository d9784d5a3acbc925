"""The seams: a new attack or strip is one definition plus one registry line, and the API is
the CLI without a terminal."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from conftest import make_map, run_summary, stable

from sfmaudit import api
from sfmaudit.attack import ATTACKS, ViewContext
from sfmaudit.sfmmap import SfmMap
from sfmaudit.strip import STRIPS, StripSpec

FAST = ("--size", "64", "--threads", "1", "-q", "--no-reid", "--max-cameras", "3")


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    """A small colour + SIFT map with photos."""
    return make_map(tmp_path_factory.mktemp("seams") / "project", photos=True)


# ---------------------------------------------------------------- a toy attack


@dataclass(frozen=True)
class Oracle:
    """An attack that 'recovers' the photo itself: whatever it scores, it must be reported."""

    name: str = "oracle"
    family: str = "oracle"
    kind: str = "attack"
    setting: str = "paper"
    stage: str = "oracle_s"

    @property
    def key(self) -> tuple:
        return ("oracle",)

    def models(self) -> list[dict]:
        return []

    def model_files(self) -> list[Path]:
        return []

    def reconstruct(self, ctx: ViewContext) -> np.ndarray | None:
        return None if ctx.target is None else ctx.target.image.copy()


@pytest.fixture
def oracle():
    """The toy attack registered for one test: its one registry line."""
    ATTACKS["oracle"] = lambda plan: [Oracle()]
    yield
    del ATTACKS["oracle"]


def test_a_registered_attack_runs_everywhere_and_wins_when_it_is_best(project, tmp_path, oracle):
    out = tmp_path / "r"
    summary = run_summary("scan", project, "-o", out, *FAST)
    cameras = [c for c in summary["cameras"] if c["scored"]]
    assert cameras and all("oracle" in [d["name"] for d in c["candidates"]] for c in cameras)
    assert all(c["attack_used"] == "oracle" and c["leak"]["ssim"] > 0.999 for c in cameras)
    assert summary["verdict"] == "leak"  # the photo itself crosses the default gate
    assert "oracle" in (out / "report.html").read_text()
    assert all("oracle_s" in c["timing_s"] for c in cameras)
    compared = run_summary("compare", project, "-o", tmp_path / "c", *FAST, "--strip", "color")
    for variant in compared["variants"]:
        assert {c["attack_used"] for c in variant["cameras"] if c["scored"]} == {"oracle"}


# ---------------------------------------------------------------- a toy strip


@dataclass(frozen=True)
class Jitter:
    """Moves every point by seeded noise: same points, same attributes, other values."""

    sigma: float = 0.5
    token: str = "jitter"
    label: str = "jittered"
    removes: frozenset[str] = frozenset()
    alters: bool = True
    order: int = 2

    @property
    def fingerprint(self) -> str:
        return f"jitter={self.sigma!r}"

    def covers(self, other) -> bool:
        return other == self

    def apply(self, sfm: SfmMap) -> SfmMap:
        noise = np.random.default_rng(0).normal(0, self.sigma, sfm.xyz.shape)
        return replace(sfm, xyz=sfm.xyz + noise)


@pytest.fixture
def jitter():
    """The toy strip registered for one test: its one registry line."""
    STRIPS["jitter"] = Jitter()
    yield
    del STRIPS["jitter"]


def test_a_strip_that_moves_points_gets_its_own_images_and_no_borrowed_leak(
    project, tmp_path, jitter
):
    summary = run_summary(
        "compare", project, "-o", tmp_path / "r", *FAST, "--strip", "jitter", "--no-utility"
    )
    base, moved = summary["variants"]
    assert moved["label"] == "jittered"
    pairs = [(a, b) for a, b in zip(base["cameras"], moved["cameras"], strict=True) if a["scored"]]
    assert pairs
    for a, b in pairs:
        own = {c["name"]: c["ssim"] for c in a["candidates"] if c["kind"] == "attack"}
        theirs = {c["name"]: c["ssim"] for c in b["candidates"] if c["kind"] == "attack"}
        # Same attacks, other points: not one reconstruction of the baseline's is reused ...
        assert own.keys() == theirs.keys() and all(theirs[n] != own[n] for n in own)
        # ... and the baseline's leak is not handed to a variant that does not hold it.
        assert b["leak"]["attack"]["ssim"].find("(unstripped)") < 0
    assert "jittered" in (tmp_path / "r" / "report.html").read_text()


def test_strip_specs_compose_by_fingerprint_and_cover_what_they_strip(jitter):
    a = StripSpec.parse(["color,jitter"])
    assert a == StripSpec.parse(["jitter", "colour"]) and a.label == "no color, jittered"
    assert a.content == ("jitter=0.5",) and StripSpec(color=True).content == ()
    assert a.covers(StripSpec(color=True)) and not StripSpec(color=True).covers(a)
    assert StripSpec(sift=True).covers(StripSpec(keypoints=True))
    assert StripSpec(keep=0.2).covers(StripSpec(keep=0.5))
    assert not StripSpec(keep=0.2, seed=1).covers(StripSpec(keep=0.5))
    with pytest.raises(ValueError, match="jitter"):
        StripSpec.parse(["noise"])


# ---------------------------------------------------------------- the API


def test_the_api_gives_the_summary_the_cli_writes(project, tmp_path):
    cli = run_summary("compare", project, "-o", tmp_path / "cli", *FAST, "--strip", "color")
    summary = api.compare(
        project,
        tmp_path / "api",
        strips=["color"],
        size=64,
        threads=1,
        reid=False,
        max_cameras=3,
    )
    assert stable(summary) == stable(cli)
    assert (tmp_path / "api" / "report.html").is_file()
    alone = api.scan(project, size=64, threads=1, reid=False, max_cameras=2)
    assert alone["exit_code"] in (0, 1) and len(alone["cameras"]) == 2


def test_the_api_refuses_what_the_cli_refuses(project):
    with pytest.raises(ValueError, match="strips nothing"):
        api.compare(project, keeps=[1.0], size=64)
    with pytest.raises(api.OptionError):
        api.scan(project, size=64, attrs="z,Q")
