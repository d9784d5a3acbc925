"""Hostile photos: a decompression bomb beside a good map costs that photo only, with one line,
and photos are decoded at the size they are scored at."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import make_map, run_cli, run_summary

from sfmaudit import scores
from sfmaudit import utility as u
from sfmaudit.errors import InputError
from sfmaudit.render import Crop

BOMB = 20_000  # pixels a side: 400 megapixels, 1.2 GB as BGR, 4.5 GiB as float32


@pytest.fixture(scope="module")
def bomb(tmp_path_factory) -> Path:
    """A valid 20,000 x 20,000 grey JPEG (4.7 MB at quality 5, written in about 1.5 s)."""
    path = tmp_path_factory.mktemp("bomb") / "bomb.jpg"
    ok, data = cv2.imencode(
        ".jpg", np.full((BOMB, BOMB), 128, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 5]
    )
    assert ok
    path.write_bytes(data.tobytes())
    return path


def test_photo_sizes_come_from_the_header(tmp_path, bomb):
    image = np.zeros((30, 50, 3), np.uint8)
    for ext in (".jpg", ".png"):
        cv2.imwrite(str(tmp_path / f"a{ext}"), image)
        assert scores.photo_size(tmp_path / f"a{ext}") == (50, 30)
    assert scores.photo_size(bomb) == (BOMB, BOMB)
    cv2.imwrite(str(tmp_path / "a.bmp"), image)  # no header parser: Pillow's, where installed
    assert scores.photo_size(tmp_path / "a.bmp") in (None, (50, 30))
    (tmp_path / "b.bmp").write_bytes(b"BM not really")
    assert scores.photo_size(tmp_path / "b.bmp") is None


def test_a_bomb_is_refused_before_it_is_decoded(bomb, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("the bomb was decoded")

    monkeypatch.setattr(scores.cv2, "imdecode", never)
    monkeypatch.setattr(scores.np, "fromfile", never)  # nor read whole
    with pytest.raises(InputError, match=r"20000x20000 \(400 megapixels\), over the 134"):
        scores.read_bgr(bomb)
    crop = Crop.center(BOMB, BOMB, 64)
    with pytest.raises(InputError, match="megapixel limit"):
        scores.load_photo(bomb, crop)
    with pytest.raises(InputError, match="megapixel limit"):
        u.extract_query_features(bomb)


def test_a_png_bomb_header_is_refused_too(tmp_path):
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((4, 4, 3), np.uint8))
    data = bytearray((tmp_path / "small.png").read_bytes())
    data[16:24] = (30_000).to_bytes(4, "big") + (30_000).to_bytes(4, "big")  # IHDR width, height
    (tmp_path / "big.png").write_bytes(bytes(data))
    with pytest.raises(InputError, match="30000x30000"):
        scores.read_bgr(tmp_path / "big.png")


def test_large_jpegs_decode_reduced_to_the_scored_size(tmp_path):
    rng = np.random.default_rng(0)
    photo = cv2.resize(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (2000, 1500))
    cv2.imwrite(str(tmp_path / "p.jpg"), photo)
    cv2.imwrite(str(tmp_path / "p.png"), photo)
    assert scores.read_bgr(tmp_path / "p.jpg").shape == (1500, 2000, 3)
    assert scores.read_bgr(tmp_path / "p.jpg", (160, 120)).shape == (375, 500, 3)  # 1/4
    assert scores.read_bgr(tmp_path / "p.jpg", (640, 480)).shape == (1500, 2000, 3)
    assert scores.read_bgr(tmp_path / "p.png", (160, 120)).shape == (1500, 2000, 3)  # not JPEG
    crop = Crop.center(2000, 1500, 120)
    reduced = scores.load_photo(tmp_path / "p.jpg", crop)
    full = cv2.cvtColor(photo, cv2.COLOR_BGR2RGB)
    assert reduced.shape == crop.apply(full).shape
    assert np.abs(reduced - crop.apply(full) / 255).mean() < 0.02  # the same picture


def test_a_bomb_beside_a_good_map_costs_that_photo_only(tmp_path, bomb):
    root = make_map(tmp_path / "map", num_points=200, photos=True)
    victim = sorted((root / "images").iterdir())[0]
    shutil.copy(bomb, victim)  # a JPEG under the photo's .png name: read by content
    run = run_cli("scan", root, "-o", tmp_path / "r", "--size", "64", "-q", "--no-reid")
    assert run.code in (0, 1), run.out + run.err
    assert "Traceback" not in run.err and "allocate" not in run.err
    summary = run_summary(
        "compare", root, "-o", tmp_path / "c", "--size", "64", "-q", "--no-reid",
        "--strip", "color",
    )  # fmt: skip
    base = summary["variants"][0]
    notes = {cam["name"]: cam["note"] for cam in base["cameras"]}
    assert "megapixel limit" in notes[victim.name]
    scored = [cam for cam in base["cameras"] if cam["scored"]]
    assert len(scored) == len(base["cameras"]) - 1
    # Its query still localises: the features come from the database, not the photo.
    util = base["utility"]
    assert util["queries_tried"] == util["queries_localised"] == len(base["cameras"])
    assert util["features"] == {"database": len(base["cameras"])}
